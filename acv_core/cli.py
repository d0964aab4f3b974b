"""The ``acv-stereo`` command: one entry point, one module per sub-command.

Each sub-command module exposes ``configure_parser(parser)`` and ``run(args) -> int``.
Modules are imported only when their command runs, so ``acv-stereo --help`` stays fast.
Every :class:`~acv_core.errors.AcvError` (and a missing or unreadable file) becomes one
line on stderr and exit code 2; no traceback reaches the user.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from acv_core import __version__
from acv_core.errors import AcvError

__all__ = ['main']

#: Sub-command name -> (module, one-line help).
COMMANDS: dict[str, tuple[str, str]] = {
    'infer': ('acv_core.commands.infer', 'compute a disparity map for one stereo pair'),
    'info': ('acv_core.commands.info', 'list variants, parameter counts and default weights'),
    'eval': ('acv_core.evaluate', 'score a network and OpenCV SGBM against ground truth'),
    'train': ('acv_core.train', 'train a network on synthetic stereo scenes'),
    'bench': ('acv_core.bench', 'measure inference latency per stage against SGBM'),
}

EXIT_USAGE_OR_INPUT = 2


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='acv-stereo', description='ACVNet-Fast / ACVNet stereo matching.'
    )
    parser.add_argument('--version', action='version', version=f'%(prog)s {__version__}')
    subparsers = parser.add_subparsers(dest='command', metavar='COMMAND', required=True)
    for name, (_module, help_text) in COMMANDS.items():
        subparsers.add_parser(name, help=help_text, description=help_text)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args_list = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    # Parse the command name first, then let its module add its own arguments.
    if not args_list or args_list[0] not in COMMANDS:
        parser.parse_args(args_list)  # prints usage or help and exits
        return EXIT_USAGE_OR_INPUT
    name = args_list[0]
    module = importlib.import_module(COMMANDS[name][0])
    sub = argparse.ArgumentParser(prog=f'acv-stereo {name}', description=COMMANDS[name][1])
    module.configure_parser(sub)
    args = sub.parse_args(args_list[1:])
    try:
        return int(module.run(args))
    except (AcvError, OSError) as exc:
        print(f'acv-stereo {name}: error: {exc}', file=sys.stderr)
        return EXIT_USAGE_OR_INPUT
    except KeyboardInterrupt:
        print(f'acv-stereo {name}: interrupted', file=sys.stderr)
        return 130


if __name__ == '__main__':
    sys.exit(main())
