"""``acv-stereo cache``: the export cache's files, and the removal of those never read again.

The ONNX Runtime and OpenVINO backends cache one export per weights and range
(:func:`acv_core.inference.backends.cache_path`). A new graph revision, int8 recipe or
PyTorch, package or runtime version makes new files and leaves the old ones, tens of MB each;
``--prune`` removes those (and the fixed-size exports of earlier versions), nothing else.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from acv_core.inference.backends import cache_dir, cache_files, prune_cache

__all__ = ['configure_parser', 'run']


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--prune', action='store_true',
                        help='remove the files this installation never reads again')
    parser.add_argument('--folder', type=Path, default=None,
                        help='the cache folder (default: $ACV_ROS_CACHE_DIR, else '
                             '$XDG_CACHE_HOME/acv_stereo, else ~/.cache/acv_stereo)')
    parser.add_argument('--json', action='store_true', help='print one JSON object instead')


def _megabytes(size_bytes: int) -> str:
    return f'{size_bytes / 1e6:.1f} MB'


def run(args: argparse.Namespace) -> int:
    folder = cache_dir() if args.folder is None else args.folder
    if folder.exists() and not folder.is_dir():
        raise NotADirectoryError(f'{folder}: not a folder')
    entries = cache_files(folder)
    removed = {entry.path for entry in prune_cache(folder)} if args.prune else set()
    kept = [e for e in entries if e.current]
    stale = [e for e in entries if not e.current and e.path not in removed]
    if args.json:
        print(json.dumps({
            'folder': str(folder),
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
