"""``acv-bag play``: publish a bag's serialized messages through rclpy, as ``ros2 bag play``.

Each message goes out as the CDR bytes stored in the bag (``Publisher.publish(bytes)``, no
per-message conversion), spaced by the recorded log times divided by ``--rate``.
Headers are untouched, so stamps are those of the recording; with ``--loop`` they repeat
(consumers see time jump back at each pass).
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

__all__ = ['PlayStats', 'configure_parser', 'play', 'run']

#: The player's publisher history depth.
PUBLISH_DEPTH = 10
#: Longest single sleep, so that shutdown is noticed promptly.
MAX_SLEEP_S = 0.05
#: After --wait-for-subscribers found every subscriber: time for their side of the match.
DISCOVERY_GRACE_S = 0.5
#: How long the player waits at the end for reliable subscribers to acknowledge.
DRAIN_TIMEOUT_S = 2.0


@dataclass
class PlayStats:
    """What one ``play`` call published."""

    published: dict[str, int] = field(default_factory=dict)
    loops: int = 0
    skipped_topics: dict[str, str] = field(default_factory=dict)
    interrupted: bool = False

    @property
    def total(self) -> int:
        return sum(self.published.values())


def _sleep_until(deadline: float, running: Callable[[], bool]) -> bool:
    """Sleep until ``time.monotonic() >= deadline``; False if asked to stop meanwhile."""
    while True:
        if not running():
            return False
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return True
        time.sleep(min(remaining, MAX_SLEEP_S))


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
) -> PlayStats:
    """Publish the bag through ``node`` (an rclpy Node); returns what was published.

    ``wait_for_subscribers`` > 0 waits up to that many seconds for every played topic to
    have a subscriber before the first message (so nothing is lost to discovery).
    Setting ``stop`` (or shutting rclpy down) ends playback after the current message.
    """
    if rate <= 0:
        raise BagError(f'--rate must be > 0, got {rate}')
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
                due = t0_wall + (msg.log_time_ns - first_ns) / 1e9 / rate
                if not _sleep_until(due, running):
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
        )
    counts = ', '.join(f'{t}: {n}' for t, n in stats.published.items())
    state = 'interrupted' if stats.interrupted else 'done'
    print(f'acv-bag play: {state}, published {stats.total} messages ({counts})', file=sys.stderr)
    return 0
