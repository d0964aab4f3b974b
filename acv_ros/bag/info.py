"""``acv-bag info``: what a bag holds (storage, duration, topics, types and counts)."""

from __future__ import annotations

import argparse
from pathlib import Path

from acv_ros.bag.io import BagReader

__all__ = ['configure_parser', 'describe', 'run']


def describe(path: str | Path) -> str:
    """A human-readable summary of the bag at ``path``."""
    with BagReader(path) as bag:
        counts = bag.message_counts
        lines = [f'bag:       {bag.path}']
        if bag.message_count:
            duration_s = (bag.end_time_ns - bag.start_time_ns) / 1e9
            sec, nsec = divmod(bag.start_time_ns, 1_000_000_000)
            lines.append(f'start:     {sec}.{nsec:09d} s')
            lines.append(f'duration:  {duration_s:.3f} s')
        lines.append(f'messages:  {bag.message_count}')
        width = max((len(t) for t in bag.topics), default=0)
        lines.append('topics:')
        for topic, msgtype in bag.topics.items():
            lines.append(f'  {topic:<{width}}  {counts.get(topic, 0):>7}  {msgtype}')
    return '\n'.join(lines)


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('bag', type=Path, help='rosbag2 directory, .mcap or .db3 file')


def run(args: argparse.Namespace) -> int:
    print(describe(args.bag))
    return 0
