"""The ``acv-bag`` command: rosbag2 tools that need neither ``ros2 bag`` nor rosbag2's Python API.

Each sub-command module exposes ``configure_parser(parser)`` and ``run(args) -> int`` and is
imported only when its command runs. Every :class:`~acv_core.errors.AcvError` (and a missing
or unreadable file) becomes one line on stderr and exit code 2; no traceback reaches the user.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from acv_core import __version__
from acv_core.errors import AcvError

__all__ = ['COMMANDS', 'main']

#: Sub-command name -> (module, one-line help).
COMMANDS: dict[str, tuple[str, str]] = {
    'process': ('acv_ros.bag_process', 'compute disparity for every stereo pair of a bag'),
    'play': ('acv_ros.bag_play', 'publish a bag through rclpy with its original timing'),
    'record': ('acv_ros.bag_record', 'record topics to a bag through rclpy'),
    'sample': ('acv_ros.bag_sample', 'write a synthetic stereo bag with ground-truth disparity'),
    'eval': ('acv_ros.bag_eval', 'score /disparity against /gt/disparity in a bag'),
    'info': ('acv_ros.bag_info', 'list the topics, types, counts and duration of a bag'),
}

EXIT_USAGE_OR_INPUT = 2
EXIT_INTERRUPTED = 130


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='acv-bag', description='rosbag2 tools for the ACVNet stereo node.'
    )
    parser.add_argument('--version', action='version', version=f'%(prog)s {__version__}')
    subparsers = parser.add_subparsers(dest='command', metavar='COMMAND', required=True)
    for name, (_module, help_text) in COMMANDS.items():
        subparsers.add_parser(name, help=help_text, description=help_text)
    return parser


def build_command_parser(name: str) -> tuple[argparse.ArgumentParser, object]:
    """The argument parser of one sub-command, and its module."""
    module = importlib.import_module(COMMANDS[name][0])
    sub = argparse.ArgumentParser(prog=f'acv-bag {name}', description=COMMANDS[name][1])
    module.configure_parser(sub)
    return sub, module


def main(argv: Sequence[str] | None = None) -> int:
    args_list = list(sys.argv[1:] if argv is None else argv)
    if not args_list or args_list[0] not in COMMANDS:
        build_parser().parse_args(args_list)  # prints usage or help and exits
        return EXIT_USAGE_OR_INPUT
    name = args_list[0]
    sub, module = build_command_parser(name)
    args = sub.parse_args(args_list[1:])
    try:
        return int(module.run(args))  # type: ignore[attr-defined]
    except (AcvError, OSError) as exc:
        print(f'acv-bag {name}: error: {exc}', file=sys.stderr)
        return EXIT_USAGE_OR_INPUT
    except KeyboardInterrupt:
        print(f'acv-bag {name}: interrupted', file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == '__main__':
    sys.exit(main())
