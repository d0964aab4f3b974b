"""The ``acv-stereo`` command: one entry point, one module per sub-command.

Each sub-command module exposes ``configure_parser(parser)`` and ``run(args) -> int``.
Modules are imported only when their command runs, so ``acv-stereo --help`` stays fast.
Every :class:`~acv_core.errors.AcvError` (and a missing or unreadable file) becomes one
line on stderr and exit code 2; no traceback reaches the user. A reader that closes the
pipe early (``acv-stereo info | head``) ends the command quietly with exit code 141, as a
shell tool killed by SIGPIPE would; a broken pipe other than stdout is an error line.
:func:`dispatch` is the same machinery for any such command (``acv-bag`` uses it too).
"""

from __future__ import annotations

import argparse
import importlib
import os
import select
import signal
import sys
from collections.abc import Mapping, Sequence

from acv_core import __version__
from acv_core.errors import AcvError

__all__ = [
    'COMMANDS',
    'EXIT_BROKEN_PIPE',
    'EXIT_INTERRUPTED',
    'EXIT_USAGE_OR_INPUT',
    'dispatch',
    'main',
]

#: Sub-command name -> (module, one-line help).
COMMANDS: dict[str, tuple[str, str]] = {
    'infer': ('acv_core.cli.infer', 'compute a disparity map for one stereo pair'),
    'info': ('acv_core.cli.info', 'list variants, parameter counts and default weights'),
    'eval': ('acv_core.cli.eval', 'score a network and OpenCV SGBM against ground truth'),
    'train': ('acv_core.cli.train', 'train a network on synthetic stereo scenes'),
    'train-refinement': ('acv_core.cli.train_refinement',
                         "train the full-resolution refinement on a network's output"),
    'train-fusion': ('acv_core.cli.train_fusion',
                     "fit the choice between the network's disparity and SGBM's"),
    'bench': ('acv_core.cli.bench', 'measure inference latency per stage against SGBM'),
    'export': ('acv_core.cli.export', 'write the network as an ONNX or OpenVINO model'),
    'cache': ('acv_core.cli.cache',
              'list the export cache; --prune removes what is never read again'),
}

EXIT_USAGE_OR_INPUT = 2
EXIT_INTERRUPTED = 130
EXIT_BROKEN_PIPE = 128 + signal.SIGPIPE


def _top_parser(
    prog: str, description: str, commands: Mapping[str, tuple[str, str]]
) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument('--version', action='version', version=f'%(prog)s {__version__}')
    subparsers = parser.add_subparsers(dest='command', metavar='COMMAND', required=True)
    for name, (_module, help_text) in commands.items():
        subparsers.add_parser(name, help=help_text, description=help_text)
    return parser


def dispatch(
    prog: str,
    description: str,
    commands: Mapping[str, tuple[str, str]],
    argv: Sequence[str] | None = None,
) -> int:
    """Run the sub-command named by ``argv[0]``; return the process exit code."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    if not args_list or args_list[0] not in commands:
        _top_parser(prog, description, commands).parse_args(args_list)  # usage, help, exit
        return EXIT_USAGE_OR_INPUT
    name = args_list[0]
    module_name, help_text = commands[name]
    module = importlib.import_module(module_name)
    sub = argparse.ArgumentParser(prog=f'{prog} {name}', description=help_text)
    module.configure_parser(sub)
    args = sub.parse_args(args_list[1:])
    try:
        code = int(module.run(args))
        sys.stdout.flush()  # a closed pipe shows here, not at interpreter exit
        return code
    except BrokenPipeError as exc:
        if not _stdout_reader_gone():  # another pipe's: an error like any other
            print(f'{prog} {name}: error: {exc}', file=sys.stderr)
            return EXIT_USAGE_OR_INPUT
        _discard_stdout()
        return EXIT_BROKEN_PIPE
    except (AcvError, OSError) as exc:
        print(f'{prog} {name}: error: {exc}', file=sys.stderr)
        return EXIT_USAGE_OR_INPUT
    except KeyboardInterrupt:
        print(f'{prog} {name}: interrupted', file=sys.stderr)
        return EXIT_INTERRUPTED


def _stdout_reader_gone() -> bool:
    """Whether stdout is a pipe (or socket) whose reading end has closed."""
    try:
        fd = sys.stdout.fileno()
    except (OSError, ValueError):  # not a file (captured): its writes cannot break a pipe
        return False
    poller = select.poll()
    poller.register(fd, select.POLLOUT)
    return any(events & select.POLLERR for _fd, events in poller.poll(0))


def _discard_stdout() -> None:
    """Point stdout at the null device, so the final flush at exit cannot fail again."""
    try:
        fd = sys.stdout.fileno()
    except (OSError, ValueError):  # not a file (captured): nothing will flush to a pipe
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
    finally:
        os.close(devnull)


def main(argv: Sequence[str] | None = None) -> int:
    return dispatch('acv-stereo', 'ACVNet-Fast / ACVNet stereo matching.', COMMANDS, argv)


if __name__ == '__main__':
    sys.exit(main())
