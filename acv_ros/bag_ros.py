"""rclpy helpers shared by ``acv-bag play`` and ``acv-bag record``.

rclpy is imported inside the functions, so the offline tools (process, sample, eval) run
without a ROS middleware being loaded.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from acv_ros.bag_io import BagError

__all__ = ['message_class', 'rclpy_qos', 'ros_node']


def message_class(msgtype: str) -> Any:
    """The generated rclpy Python class for ``pkg/msg/Name``; BagError if not installed."""
    parts = msgtype.split('/')
    if len(parts) == 2:  # ROS 1 style 'pkg/Name'
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3 or not all(parts):
        raise BagError(f'{msgtype}: not a message type name (expected pkg/msg/Name)')
    package, kind, name = parts
    try:
        module = importlib.import_module(f'{package}.{kind}')
        return getattr(module, name)
    except (ImportError, AttributeError):
        raise BagError(
            f'{msgtype}: the Python package for this message type is not installed'
        ) from None


def rclpy_qos(kind: str, *, depth: int) -> Any:
    """``sensor`` (best effort) or ``reliable`` volatile keep-last QoS for rclpy endpoints."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    if kind not in ('sensor', 'reliable'):
        raise BagError(f'unknown QoS {kind!r}; expected sensor or reliable')
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=(
            ReliabilityPolicy.BEST_EFFORT if kind == 'sensor' else ReliabilityPolicy.RELIABLE
        ),
        durability=DurabilityPolicy.VOLATILE,
    )


@contextmanager
def ros_node(name: str) -> Iterator[Any]:
    """rclpy initialised (with its SIGINT/SIGTERM handling) and one node, shut down at exit."""
    import rclpy
    from rclpy.node import Node

    rclpy.init()
    node = None
    try:
        node = Node(name)
        yield node
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
