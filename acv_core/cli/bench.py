"""``acv-stereo bench``: the command line of :mod:`acv_core.evaluation.bench` (described
there). The ROS pipeline, DDS and bag processing are timed by ``acv-bag bench``.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from acv_core.evaluation.bench import format_report, run_benchmark
from acv_core.inference.backends import BACKENDS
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
    ('--no-reference', 'skip the official Fast-ACVNet timing reference'),
    ('--against-cpu', "compare the output with PyTorch fp32 on the CPU (a GPU's, a reduced "
                      "precision's or a runtime's equality check)"),
)
#: The rows of ``--markdown`` (the README's performance table): height, width, input scale.
MARKDOWN_ROWS = ((384, 1248, 1.0), (480, 640, 1.0), (384, 1248, 0.5))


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
    parser.add_argument('--backend', choices=(*BACKENDS, 'all'), default='all',
                        help="where the network's forward runs; all (default): every "
                             "installed backend side by side, headline: what auto picks")
    parser.add_argument('--input-scale', type=float, default=1.0, metavar='S',
                        help='run the network on images resized by S in (0, 2] (1)')
    parser.add_argument('--json', action='store_true', help='print one JSON object')
    parser.add_argument('--markdown', action='store_true',
                        help='the README performance table: 384x1248, 640x480 and 384x1248 '
                             'at input scale 0.5, each one run (overrides the size options)')
    parser.add_argument('--from-json', type=Path, nargs='+', default=None, metavar='FILE',
                        help='with --markdown: the table of saved --json reports instead of '
                             'new runs (one row set per report)')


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


def _ms(value: float) -> str:
    return f'{value / 1e3:.2f} s' if value >= 1e3 else f'{value:.0f} ms'


def markdown_table(reports: list[dict[str, Any]]) -> str:
    """The README's performance table of ``--markdown`` reports: a row per report (input
    size), a column per backend, then the official Fast-ACVNet reference of the same run and
    SGBM. Each cell is the fastest pass (the least disturbed where other work shares the CPU)
    and, for the backends, its ratio to the reference's fastest pass; medians are in
    ``--json``."""
    backends = list(dict.fromkeys(name for r in reports for name in r['backends']))
    chosen = {r['backend'] for r in reports}
    titles = []
    for name in backends:
        # the arithmetic where it is not fp32 (PyTorch's bf16 under precision auto on CPUs
        # with native bf16; int8 says so in its name), from reports that record it
        kinds = {r['backends'][name].get('precision', 'fp32') for r in reports
                 if name in r['backends']}
        shown = sorted(kinds - {'fp32'})
        titles.append(f'`{name}`' + ''.join(f' {k}' for k in shown)
                      + (' (`auto`)' if name in chosen else ''))
    lines = ['| Input | ' + ' | '.join(titles) + ' | official Fast-ACVNet fp32 | OpenCV SGBM |',
             '|---|' + '---:|' * (len(backends) + 2)]
    for report in reports:
        size = f'{report["height"]}×{report["width"]}'
        if report['input_scale'] != 1.0:
            size += f', input_scale {report["input_scale"]:g}'
        ref_min = report['reference']['min_ms'] if 'reference' in report else float('nan')
        cells = []
        for name in backends:
            entry = report['backends'].get(name)
            cells.append('' if entry is None else
                         f'{_ms(entry["min_ms"])} ({entry["min_ms"] / ref_min:.2f}×)')
        cells.append(_ms(ref_min) if 'reference' in report else '')
        cells.append(_ms(report['sgbm_min_ms']) if 'sgbm_min_ms' in report else '')
        lines.append(f'| {size} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


def run(args: argparse.Namespace) -> int:
    args.reference = not args.no_reference
    if args.markdown and args.from_json:
        saved: list[dict[str, Any]] = []
        for file in args.from_json:
            data = json.loads(file.read_text(encoding='utf-8'))
            saved += data if isinstance(data, list) else [data]
        print(markdown_table(saved))
        return 0
    if args.markdown:
        reports = []
        with quiet_stdout(True):
            for height, width, scale in MARKDOWN_ROWS:
                row = copy.copy(args)
                row.height, row.width, row.input_scale = height, width, scale
                reports.append(run_benchmark(row))
        print(markdown_table(reports))
        if args.json:
            print(json.dumps(reports), file=sys.stderr)
        return 0
    with quiet_stdout(args.json):
        report = run_benchmark(args)
    if args.json:
        print(json.dumps(report, sort_keys=False))
    else:
        print(format_report(report))
    return 0
