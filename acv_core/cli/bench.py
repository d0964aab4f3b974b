"""``acv-stereo bench``: the command line of :mod:`acv_core.evaluation.bench` (described
there). The ROS pipeline, DDS and bag processing are timed by ``acv-bag bench``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from acv_core.evaluation.bench import format_report, run_benchmark
from acv_core.inference.session import PRECISIONS
from acv_core.nets.builder import VARIANTS

__all__ = [
    'configure_parser',
    'quiet_stdout',
    'run',
]

_SWITCHES = (
    ('--no-optimize', 'run the network as loaded (no BatchNorm folding or fused kernels)'),
    ('--no-channels-last', 'keep contiguous (NCHW / NCDHW) convolution weights'),
    ('--compile', 'torch.compile the network (it compiles during the warm-up)'),
    ('--no-sgbm', 'skip OpenCV SGBM'),
    ('--no-flops', 'skip the FLOP count'),
)


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--model', choices=VARIANTS, default='acvnet_fast', help='network')
    parser.add_argument(
        '--weights', type=Path, default=None,
        help='weights file (default: the shipped weights, else random weights)',
    )
    parser.add_argument('--height', type=int, default=384, help='image height (384)')
    parser.add_argument('--width', type=int, default=1248, help='image width (1248)')
    parser.add_argument('--precision', choices=PRECISIONS, default='auto', help='(auto)')
    parser.add_argument('--device', default='auto', help="'auto', 'cpu', 'cuda' or 'cuda:N'")
    parser.add_argument(
        '--threads', type=int, default=None,
        help="CPU threads for PyTorch and OpenCV (default: PyTorch's)",
    )
    parser.add_argument('--runs', type=int, default=5, help='timed runs (5)')
    parser.add_argument('--warmup', type=int, default=1, help='untimed runs first (1)')
    parser.add_argument(
        '--max-disparity', type=int, default=192, metavar='PX', help='(192)'
    )
    for flag, help_text in _SWITCHES:
        parser.add_argument(flag, action='store_true', help=help_text)
    parser.add_argument('--json', action='store_true', help='print one JSON object')


@contextmanager
def quiet_stdout(enabled: bool) -> Iterator[None]:
    """Keep stray prints of libraries out of the JSON on stdout."""
    if not enabled:
        yield
        return
    saved = sys.stdout
    sys.stdout = sys.stderr
    try:
        yield
    finally:
        sys.stdout = saved


def run(args: argparse.Namespace) -> int:
    with quiet_stdout(args.json):
        report = run_benchmark(args)
    if args.json:
        print(json.dumps(report, sort_keys=False))
    else:
        print(format_report(report))
    return 0
