"""rclpy helpers shared by ``acv-bag play`` and ``acv-bag record``.

rclpy is imported inside the functions, so the offline tools (process, sample, eval) run
without a ROS middleware being loaded.
"""

from __future__ import annotations

import importlib
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Any

from acv_ros.bag.io import BagError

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
def ros_node(name: str) -> Iterator[tuple[Any, threading.Event]]:
    """rclpy initialised with one node, and an event that SIGINT or SIGTERM set.

    rclpy's own signal handlers are not installed: the caller's loop sees the event, stops
    cleanly (closing its bag) and the command exits 0, with no KeyboardInterrupt.
    """
    import rclpy
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions

    stop = threading.Event()

    def request_stop(signum: int, _frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    node = None
    try:
        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        node = Node(name)
        yield node, stop
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
