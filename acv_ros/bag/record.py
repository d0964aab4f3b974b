"""``acv-bag record``: write topics to a rosbag2 through raw rclpy subscriptions.

Messages are stored as received (serialized CDR, ``raw=True`` subscriptions), stamped with
their reception time like ``ros2 bag record``. A topic's type comes from ``TOPIC=TYPE`` on
the command line or from the ROS graph once a publisher appears. Recording ends on SIGINT
or SIGTERM, after ``--duration`` seconds or ``--max-messages`` messages; the bag is closed
properly in every case.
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

from acv_ros.bag.io import STORAGES, BagError, BagWriter, qos_profile
from acv_ros.bag.ros import message_class, rclpy_qos, ros_node

__all__ = ['RecordStats', 'configure_parser', 'parse_topic_specs', 'record', 'run']

#: Subscription history depth: generous, so that writing never loses a burst.
RECORD_DEPTH = 100
#: How often (s) the graph is checked for topics still waiting for a publisher.
GRAPH_POLL_S = 0.1
#: spin_once timeout (s).
SPIN_TIMEOUT_S = 0.05


@dataclass
class RecordStats:
    """What one ``record`` call stored."""

    counts: dict[str, int] = field(default_factory=dict)
    types: dict[str, str] = field(default_factory=dict)
    qos: dict[str, str] = field(default_factory=dict)
    never_seen: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)
    stop_reason: str = ''
    elapsed_s: float = 0.0

    @property
    def total(self) -> int:
        return sum(self.counts.values())


def parse_topic_specs(specs: Sequence[str]) -> dict[str, str | None]:
    """``['/a', '/b=pkg/msg/T']`` -> ``{'/a': None, '/b': 'pkg/msg/T'}``."""
    topics: dict[str, str | None] = {}
    for spec in specs:
        topic, sep, msgtype = spec.partition('=')
        topic = topic.strip()
        if not topic.startswith('/'):
            raise BagError(f'{spec!r}: topic names must be absolute (start with /)')
        if sep and not msgtype.strip():
            raise BagError(f'{spec!r}: empty message type after =')
        topics[topic] = msgtype.strip() or None
    return topics


def _choose_qos(node: Any, topic: str, mode: str) -> tuple[str, bool] | None:
    """(profile name, publishers reliable) for ``topic``, or None while no publisher exists."""
    from rclpy.qos import ReliabilityPolicy

    infos = node.get_publishers_info_by_topic(topic)
    if not infos:
        # A forced profile subscribes before any publisher exists; auto waits for one.
        return None if mode == 'auto' else (mode, mode == 'reliable')
    reliable = all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
    if mode == 'auto':
        mode = 'reliable' if reliable else 'sensor'
    return mode, reliable


def record(
    out: str | Path,
    *,
    node: Any,
    topics: dict[str, str | None],
    storage: str = 'mcap',
    overwrite: bool = False,
    duration_s: float | None = None,
    max_messages: int | None = None,
    qos: str = 'auto',
    log: Callable[[str], None] | None = None,
    stop: threading.Event | None = None,
) -> RecordStats:
    """Record ``topics`` (name -> type or None to take it from the graph) into ``out``.

    ``qos='auto'`` subscribes best effort when any publisher of the topic is best effort
    and reliable otherwise (waiting for a publisher to decide); ``sensor`` / ``reliable``
    force it. Setting ``stop`` (from a signal handler or another thread) ends the recording.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException

    if not topics:
        raise BagError('no topics to record')
    if qos not in ('auto', 'sensor', 'reliable'):
        raise BagError(f'unknown QoS {qos!r}; expected auto, sensor or reliable')
    say = log or (lambda text: None)
    stats = RecordStats()
    pending = dict(topics)
    subscriptions: list[Any] = []
    started = time.monotonic()

    with BagWriter(out, storage=storage, overwrite=overwrite) as writer:
        stop_event = stop if stop is not None else threading.Event()
        reasons: list[str] = []

        def make_callback(topic: str) -> Callable[[bytes, Any], None]:
            def on_message(raw: bytes, info: Any) -> None:
                if reasons or not writer.is_open:
                    return
                stamp_ns = int(info.get('received_timestamp', 0) or 0) if info else 0
                if stamp_ns <= 0:
                    stamp_ns = time.time_ns()
                writer.write_raw(topic, stamp_ns, raw)
                stats.counts[topic] += 1
                if max_messages is not None and stats.total >= max_messages:
                    reasons.append(f'{max_messages} messages recorded')

            return on_message

        def subscribe_ready() -> None:
            graph = dict(node.get_topic_names_and_types())
            for topic, given_type in list(pending.items()):
                msgtype = given_type or (graph.get(topic) or [None])[0]
                if msgtype is None:
                    continue
                choice = _choose_qos(node, topic, qos)
                if choice is None:
                    continue
                profile_name, offered_reliable = choice
                del pending[topic]
                try:
                    cls = message_class(msgtype)
                    writer.add_topic(
                        topic, msgtype, qos=[qos_profile(reliable=offered_reliable,
                                                         depth=RECORD_DEPTH)]
                    )
                except BagError as exc:
                    stats.skipped[topic] = str(exc)
                    say(f'not recording {topic}: {exc}')
                    continue
                subscriptions.append(
                    node.create_subscription(
                        cls, topic, make_callback(topic),
                        rclpy_qos(profile_name, depth=RECORD_DEPTH), raw=True,
                    )
                )
                stats.counts[topic] = 0
                stats.types[topic] = msgtype
                stats.qos[topic] = profile_name
                say(f'recording {topic} ({msgtype}, {profile_name} QoS)')

        next_poll = 0.0
        try:
            while not reasons:
                if stop_event.is_set():
                    reasons.append('interrupted')
                    break
                now = time.monotonic()
                if pending and now >= next_poll:
                    subscribe_ready()
                    next_poll = now + GRAPH_POLL_S
                if duration_s is not None and now - started >= duration_s:
                    reasons.append(f'duration of {duration_s:g} s reached')
                    break
                rclpy.spin_once(node, timeout_sec=SPIN_TIMEOUT_S)
        except (KeyboardInterrupt, ExternalShutdownException):
            reasons.append('interrupted')
        stats.stop_reason = reasons[0] if reasons else 'interrupted'
        for sub in subscriptions:
            node.destroy_subscription(sub)
    stats.never_seen = sorted(pending)
    stats.elapsed_s = time.monotonic() - started
    return stats


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('out', type=Path, help='rosbag2 directory to create')
    parser.add_argument(
        '--topics', nargs='+', required=True, metavar='TOPIC[=TYPE]',
        help='topics to record; TYPE (pkg/msg/Name) if it should not be taken from the graph',
    )
    parser.add_argument('--storage', choices=tuple(STORAGES), default='mcap')
    parser.add_argument('--duration', type=float, metavar='SECONDS', help='stop after SECONDS')
    parser.add_argument(
        '--max-messages', type=int, metavar='N', help='stop after N messages in total',
    )
    parser.add_argument(
        '--qos', choices=('auto', 'sensor', 'reliable'), default='auto',
        help='subscription QoS: auto (match the publishers: best effort if any is) or forced',
    )
    parser.add_argument('--overwrite', action='store_true', help='replace an existing bag')


def run(args: argparse.Namespace) -> int:
    topics = parse_topic_specs(args.topics)
    if args.duration is not None and args.duration <= 0:
        raise BagError(f'--duration must be > 0, got {args.duration}')
    if args.max_messages is not None and args.max_messages <= 0:
        raise BagError(f'--max-messages must be > 0, got {args.max_messages}')
    with ros_node('acv_bag_recorder') as (node, stop):
        stats = record(
            args.out,
            node=node,
            topics=topics,
            storage=args.storage,
            overwrite=args.overwrite,
            duration_s=args.duration,
            max_messages=args.max_messages,
            qos=args.qos,
            log=lambda text: print(f'acv-bag record: {text}', file=sys.stderr),
            stop=stop,
        )
    counts = ', '.join(f'{t}: {n}' for t, n in stats.counts.items()) or 'nothing'
    print(
        f'acv-bag record: {stats.stop_reason}; wrote {stats.total} messages to {args.out} '
        f'in {stats.elapsed_s:.1f} s ({counts})',
        file=sys.stderr,
    )
    if stats.never_seen:
        print(f'acv-bag record: never published: {", ".join(stats.never_seen)}', file=sys.stderr)
    return 0
