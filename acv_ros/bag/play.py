"""``acv-bag play``: publish a bag's serialized messages through rclpy, as ``ros2 bag play``.

Each message goes out as the CDR bytes stored in the bag (``Publisher.publish(bytes)``, no
per-message conversion), spaced by the recorded log times divided by ``--rate``: raw and
compressed images alike, unchanged. Headers are untouched, so stamps are those of the
recording; with ``--loop`` they repeat (consumers see time jump back at each pass).

``--clock [HZ]`` also publishes ``rosgraph_msgs/Clock`` on ``/clock`` at HZ (40 by default),
as ``ros2 bag play --clock`` does: the recording's log time, advancing with the playback
(``--rate`` included), so that nodes with ``use_sim_time`` run on the bag's clock.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from acv_ros.bag.io import BagError, BagReader
from acv_ros.bag.ros import message_class, rclpy_qos, ros_node

__all__ = ['DEFAULT_CLOCK_HZ', 'PlayStats', 'configure_parser', 'play', 'run']

#: The player's publisher history depth.
PUBLISH_DEPTH = 10
#: Longest single sleep, so that shutdown is noticed promptly.
MAX_SLEEP_S = 0.05
#: After --wait-for-subscribers found every subscriber: time for their side of the match.
DISCOVERY_GRACE_S = 0.5
#: How long the player waits at the end for reliable subscribers to acknowledge.
DRAIN_TIMEOUT_S = 2.0
#: ``--clock`` without a rate: ros2 bag play's usual 40 Hz.
DEFAULT_CLOCK_HZ = 40.0
MAX_CLOCK_HZ = 1000.0
CLOCK_TOPIC = '/clock'


@dataclass
class PlayStats:
    """What one ``play`` call published."""

    published: dict[str, int] = field(default_factory=dict)
    loops: int = 0
    skipped_topics: dict[str, str] = field(default_factory=dict)
    interrupted: bool = False
    #: ``/clock`` messages published (``clock_hz``).
    clock_ticks: int = 0

    @property
    def total(self) -> int:
        return sum(self.published.values())


class _BagClock:
    """Publishes the bag time on ``/clock`` every ``1 / hz`` seconds of wall time.

    The bag time is ``start_ns`` at wall time ``start_wall`` (:meth:`start`, at each pass) and
    runs ``rate`` times as fast as the wall clock.
    """

    def __init__(self, node: Any, hz: float, rate: float, stats: PlayStats) -> None:
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock

        self._message = Clock()
        # Reliable depth 1 reaches the best-effort /clock subscription of every node too.
        self._publisher = node.create_publisher(Clock, CLOCK_TOPIC, QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE))
        self._period_s = 1.0 / hz
        self._rate = rate
        self._stats = stats
        self._origin: tuple[int, float] | None = None
        self._next_s = 0.0

    def start(self, start_ns: int, start_wall: float) -> None:
        self._origin = (start_ns, start_wall)
        self._next_s = start_wall
        self.tick()

    def tick(self) -> float:
        """Publish if a tick is due; seconds until the next one (inf before :meth:`start`)."""
        if self._origin is None:
            return float('inf')
        now = time.monotonic()
        if now >= self._next_s:
            start_ns, start_wall = self._origin
            bag_ns = start_ns + round((now - start_wall) * self._rate * 1e9)
            self._message.clock.sec, self._message.clock.nanosec = divmod(bag_ns, 1_000_000_000)
            self._publisher.publish(self._message)
            self._stats.clock_ticks += 1
            # Ticks missed while a message was being published are not caught up.
            self._next_s += self._period_s
            if self._next_s <= now:
                self._next_s = now + self._period_s
        return self._next_s - now


def _sleep_until(deadline: float, running: Callable[[], bool],
                 clock: _BagClock | None = None) -> bool:
    """Sleep until ``time.monotonic() >= deadline``, ticking ``clock``; False if asked to stop."""
    while True:
        if not running():
            return False
        until_tick = clock.tick() if clock is not None else float('inf')
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return True
        time.sleep(max(0.0, min(remaining, MAX_SLEEP_S, until_tick)))


def play(
    bag_path: str | Path,
    *,
    node: Any,
    rate: float = 1.0,
    loop: bool = False,
    topics: Sequence[str] | None = None,
    qos: str = 'reliable',
    wait_for_subscribers: float = 0.0,
    start_offset_s: float = 0.0,
    log: Callable[[str], None] | None = None,
    stop: threading.Event | None = None,
    clock_hz: float | None = None,
) -> PlayStats:
    """Publish the bag through ``node`` (an rclpy Node); returns what was published.

    ``wait_for_subscribers`` > 0 waits up to that many seconds for every played topic to
    have a subscriber before the first message (so nothing is lost to discovery).
    Setting ``stop`` (or shutting rclpy down) ends playback after the current message.
    ``clock_hz`` publishes the bag time on ``/clock`` at that rate during playback.
    """
    if rate <= 0:
        raise BagError(f'--rate must be > 0, got {rate}')
    if clock_hz is not None and not 0 < clock_hz <= MAX_CLOCK_HZ:
        raise BagError(f'--clock must be in (0, {MAX_CLOCK_HZ:g}] Hz, got {clock_hz:g}')
    stats = PlayStats()
    say = log or (lambda text: None)
    with BagReader(bag_path) as bag:
        have = bag.topics
        wanted = list(have) if not topics else list(dict.fromkeys(topics))
        bag.require_topics(wanted)
        publishers: dict[str, Any] = {}
        profile = rclpy_qos(qos, depth=PUBLISH_DEPTH)
        for topic in wanted:
            try:
                cls = message_class(have[topic])
            except BagError as exc:
                stats.skipped_topics[topic] = str(exc)
                say(f'skipping {topic}: {exc}')
                continue
            publishers[topic] = node.create_publisher(cls, topic, profile)
            stats.published[topic] = 0
        if not publishers:
            raise BagError(f'{bag_path}: none of the topics can be published')
        clock = _BagClock(node, clock_hz, rate, stats) if clock_hz is not None else None
        context = node.context
        stop_event = stop if stop is not None else threading.Event()

        def running() -> bool:
            return context.ok() and not stop_event.is_set()

        if wait_for_subscribers > 0:
            deadline = time.monotonic() + wait_for_subscribers
            while time.monotonic() < deadline and running():
                if all(p.get_subscription_count() > 0 for p in publishers.values()):
                    break
                time.sleep(MAX_SLEEP_S)
            waiting = [t for t, p in publishers.items() if p.get_subscription_count() == 0]
            if waiting:
                say(f'no subscriber after {wait_for_subscribers:g} s on: {", ".join(waiting)}')
            else:
                # This side has matched the subscribers; a best-effort subscriber drops what
                # arrives before it has matched this publisher in turn.
                _sleep_until(time.monotonic() + DISCOVERY_GRACE_S, running)
        if not running():  # stopped while waiting for subscribers
            stats.interrupted = True
            return stats
        start_ns = bag.start_time_ns + int(start_offset_s * 1e9)
        while running():
            t0_wall = time.monotonic()
            first_ns: int | None = None
            for msg in bag.messages(list(publishers)):
                if msg.log_time_ns < start_ns:
                    continue
                if first_ns is None:
                    first_ns = msg.log_time_ns
                    if clock is not None:
                        clock.start(first_ns, t0_wall)
                due = t0_wall + (msg.log_time_ns - first_ns) / 1e9 / rate
                if not _sleep_until(due, running, clock):
                    stats.interrupted = True
                    return stats
                try:
                    publishers[msg.topic].publish(msg.raw)
                except Exception:
                    if running():
                        raise
                    stats.interrupted = True
                    return stats
                stats.published[msg.topic] += 1
            stats.loops += 1
            if not loop or first_ns is None:
                break
        _drain(publishers.values(), running)
    return stats


def _drain(publishers: Any, running: Callable[[], bool]) -> None:
    """Give reliable subscribers the chance to acknowledge the last messages."""
    from rclpy.duration import Duration

    for publisher in publishers:
        if not running():
            return
        publisher.wait_for_all_acked(Duration(seconds=DRAIN_TIMEOUT_S))


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('bag', type=Path, help='rosbag2 directory, .mcap or .db3 file')
    parser.add_argument('--rate', type=float, default=1.0, help='playback speed factor (1.0)')
    parser.add_argument('--loop', action='store_true', help='play again from the start at the end')
    parser.add_argument('--topics', nargs='+', metavar='TOPIC', help='only these topics')
    parser.add_argument(
        '--qos',
        choices=('sensor', 'reliable'),
        default='reliable',
        help='publisher QoS: reliable (default; reaches reliable and best-effort subscribers) '
        'or sensor (best effort)',
    )
    parser.add_argument(
        '--wait-for-subscribers',
        type=float,
        default=0.0,
        metavar='SECONDS',
        help='wait up to SECONDS for every topic to have a subscriber before starting',
    )
    parser.add_argument(
        '--start-offset', type=float, default=0.0, metavar='SECONDS',
        help='skip the first SECONDS of the bag',
    )
    parser.add_argument(
        '--clock', type=float, nargs='?', const=DEFAULT_CLOCK_HZ, metavar='HZ',
        help=f'publish the bag time on /clock at HZ ({DEFAULT_CLOCK_HZ:g} if omitted), as ros2 '
        'bag play --clock, for nodes with use_sim_time',
    )


def run(args: argparse.Namespace) -> int:
    with ros_node('acv_bag_player') as (node, stop):
        stats = play(
            args.bag,
            node=node,
            rate=args.rate,
            loop=args.loop,
            topics=args.topics,
            qos=args.qos,
            wait_for_subscribers=args.wait_for_subscribers,
            start_offset_s=args.start_offset,
            log=lambda text: print(f'acv-bag play: {text}', file=sys.stderr),
            stop=stop,
            clock_hz=args.clock,
        )
    counts = ', '.join(f'{t}: {n}' for t, n in stats.published.items())
    state = 'interrupted' if stats.interrupted else 'done'
    print(f'acv-bag play: {state}, published {stats.total} messages ({counts})', file=sys.stderr)
    if args.clock is not None:
        print(f'acv-bag play: published the bag time {stats.clock_ticks} times on {CLOCK_TOPIC} '
              f'at {args.clock:g} Hz', file=sys.stderr)
    return 0
