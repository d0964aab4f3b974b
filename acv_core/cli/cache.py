"""``acv-stereo cache``: the export cache's files, and the removal of those never read again.

The ONNX Runtime and OpenVINO backends cache one export per weights and range
(:func:`acv_core.inference.backends.cache_path`). A new graph revision, int8 recipe or
PyTorch, package or runtime version makes new files and leaves the old ones, tens of MB each;
``--prune`` removes those (and the fixed-size exports of earlier versions), nothing else.
``--prepare`` makes the files a backend will load (the export, its OpenVINO or int8 form)
before the first pair needs them, for example while a robot's software is installed.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from acv_core.errors import InputError
from acv_core.inference.backends import BACKENDS, cache_dir, cache_files, prune_cache
from acv_core.nets.builder import VARIANTS

__all__ = ['configure_parser', 'run']


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--prune', action='store_true',
                        help='remove the files this installation never reads again')
    parser.add_argument('--folder', type=Path, default=None,
                        help='the cache folder (default: $ACV_ROS_CACHE_DIR, else '
                             '$XDG_CACHE_HOME/acv_stereo, else ~/.cache/acv_stereo)')
    parser.add_argument('--json', action='store_true', help='print one JSON object instead')
    prepare = parser.add_argument_group('--prepare: make the files a backend will load now')
    prepare.add_argument('--prepare', action='store_true',
                         help="export (and quantise) the network for --backend's first pair")
    prepare.add_argument('--backend', choices=BACKENDS, default='auto',
                         help='the backend to prepare for (default: auto)')
    prepare.add_argument('--model', choices=VARIANTS, default='acvnet_fast')
    prepare.add_argument('--weights', type=Path, default=None,
                         help='weights (default: the weights shipped for --model)')
    prepare.add_argument('--max-disparity', type=int, default=192, metavar='PX')
    prepare.add_argument('--input-scale', type=float, default=1.0, metavar='S')
    prepare.add_argument('--precision', default='auto',
                         help='as the node and StereoMatcher take it (default: auto)')


def _megabytes(size_bytes: int) -> str:
    return f'{size_bytes / 1e6:.1f} MB'


def _prepare(args: argparse.Namespace, folder: Path) -> str:
    """Make the export ``args`` describe; the line that says what was done."""
    from acv_core.inference.session import StereoMatcher

    matcher = StereoMatcher(args.model, weights=args.weights, precision=args.precision,
                            max_disparity_px=args.max_disparity, input_scale=args.input_scale,
                            backend=args.backend, cache_dir=folder, sgbm_fusion=False)
    seconds = matcher.prepare()
    if seconds is None:
        return f'backend {matcher.backend}: nothing to prepare (it exports nothing)'
    done = f'made in {seconds:.1f} s' if seconds > 0 else 'already there'
    return f'backend {matcher.backend}, {args.model}, max disparity {args.max_disparity}: {done}'


def run(args: argparse.Namespace) -> int:
    folder = cache_dir() if args.folder is None else args.folder
    if folder.exists() and not folder.is_dir():
        raise NotADirectoryError(f'{folder}: not a folder')
    prepared = None
    if args.prepare:
        if args.prune:
            raise InputError('--prepare and --prune: one at a time')
        prepared = _prepare(args, folder)
        if not args.json:
            print(prepared)
    entries = cache_files(folder)
    removed = {entry.path for entry in prune_cache(folder)} if args.prune else set()
    kept = [e for e in entries if e.current]
    stale = [e for e in entries if not e.current and e.path not in removed]
    if args.json:
        print(json.dumps({
            'folder': str(folder),
            **({'prepared': prepared} if prepared is not None else {}),
            'current': [{'name': e.path.name, 'bytes': e.size_bytes} for e in kept],
            'stale': [{'name': e.path.name, 'bytes': e.size_bytes} for e in stale],
            'removed': [{'name': e.path.name, 'bytes': e.size_bytes}
                        for e in entries if e.path in removed],
        }, indent=2))
        return 0
    for entry in entries:
        state = ('removed' if entry.path in removed
                 else 'current' if entry.current else 'stale')
        print(f'{state:8} {_megabytes(entry.size_bytes):>10}  {entry.path.name}')
    gone = [e for e in entries if e.path in removed]
    summary = (f'{folder}: {len(kept)} current ({_megabytes(sum(e.size_bytes for e in kept))})')
    if args.prune:
        summary += f', {len(gone)} removed ({_megabytes(sum(e.size_bytes for e in gone))})'
    else:
        summary += (f', {len(stale)} never read again '
                    f'({_megabytes(sum(e.size_bytes for e in stale))}; --prune removes them)')
    print(summary if entries else f'{folder}: no exports')
    return 0
