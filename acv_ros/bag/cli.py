"""The ``acv-bag`` command: rosbag2 tools that need neither ``ros2 bag`` nor rosbag2's Python API.

Each sub-command module exposes ``configure_parser(parser)`` and ``run(args) -> int`` and is
imported only when its command runs (see :func:`acv_core.cli.dispatch`). Every
:class:`~acv_core.errors.AcvError` (and a missing or unreadable file) becomes one line on
stderr and exit code 2; no traceback reaches the user.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from acv_core.cli import dispatch

__all__ = ['COMMANDS', 'main']

#: Sub-command name -> (module, one-line help).
COMMANDS: dict[str, tuple[str, str]] = {
    'process': ('acv_ros.bag.process', 'compute disparity for every stereo pair of a bag'),
    'play': ('acv_ros.bag.play', 'publish a bag through rclpy with its original timing'),
    'record': ('acv_ros.bag.record', 'record topics to a bag through rclpy'),
    'sample': ('acv_ros.bag.sample', 'write a synthetic stereo bag with ground-truth disparity'),
    'eval': ('acv_ros.bag.eval', 'score /disparity against /gt/disparity in a bag'),
    'info': ('acv_ros.bag.info', 'list the topics, types, counts and duration of a bag'),
    'bench': ('acv_ros.bag.bench',
              'time the node pipeline, DDS and bag processing around the network'),
}


def main(argv: Sequence[str] | None = None) -> int:
    return dispatch('acv-bag', 'rosbag2 tools for the ACVNet stereo node.', COMMANDS, argv)


if __name__ == '__main__':
    sys.exit(main())
