"""Dataset pairs for ``acv-stereo train-refinement --data`` and ``--val-data``.

A source (:mod:`acv_core.datasets.sources`, e.g. ``kitti2012-train=DIR:1``) is read in its
published layout, each pair run once through the frozen network at its own size, and kept
in the run directory as ``cache/data/<KIND[-SPLIT]>/<pair name>.npz`` with the fields of a
synthetic scene (images as uint8 RGB, grey ones replicated; disparity float16; confidence
uint8 in 1/255 steps; truth float16, 0 where unknown), one leading axis of length 1. A
stopped run keeps the pairs it finished. ``cache/manifest.json`` records each source's
resolved folder and pair names; a cache made from another folder or other pairs is
refused.

Training crops of a pair are placed where the truth is known
(:func:`acv_core.training.data.crop_origin`, as ``acv-stereo train`` places real crops):
the pairs' sizes differ and their ground truth may be sparse (KITTI's LiDAR), and the loss
counts only pixels with truth. Each crop's source is drawn by the sources' weights, the
synthetic scenes weighing ``--synthetic-weight``.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, NamedTuple, cast

import numpy as np
import numpy.typing as npt

from acv_core.datasets.sources import SourceSpec, parse_source
from acv_core.errors import InputError

__all__ = [
    'DATA_DIR',
    'RealPair',
    'cache_sources',
    'check_crop_fits',
    'check_data_manifest',
    'data_manifest',
    'load_sources',
    'parse_sources',
    'real_crop',
]

DATA_DIR = 'data'
MANIFEST_NAME = 'manifest.json'  # the run cache's record (acv_core.training.refinement)
_SAFE_NAME = re.compile(r'[^A-Za-z0-9._-]+')
Arrays = dict[str, npt.NDArray[Any]]


class RealPair(NamedTuple):
    """A dataset pair as the network takes it (:func:`cache_sources`)."""

    left: npt.NDArray[np.uint8]
    right: npt.NDArray[np.uint8]
    disparity: npt.NDArray[np.float32]


def parse_sources(texts: Sequence[str], option: str) -> list[SourceSpec]:
    """The dataset sources of ``--data`` / ``--val-data`` (``option``): no synthetic source
    (the synthetic scenes are ``--scenes``), each name once."""
    specs = [parse_source(text) for text in texts]
    names: set[str] = set()
    for text, spec in zip(texts, specs, strict=True):
        if spec.root is None:
            raise InputError(f'{option} {text}: name a dataset folder (the synthetic scenes '
                             'are --scenes)')
        if spec.name in names:
            raise InputError(f'{option} {text}: {spec.name} is given twice')
        names.add(spec.name)
    return specs


def _pairs(spec: SourceSpec, *, training: bool) -> list[Any]:
    from acv_core.datasets.sources import list_pairs

    return list_pairs(spec.family(), Path(str(spec.root)), spec.split, for_training=training)


def _file_name(name: str) -> str:
    return _SAFE_NAME.sub('_', name) + '.npz'


def data_manifest(specs: Sequence[SourceSpec], *, training: Sequence[bool]
                  ) -> dict[str, dict[str, Any]]:
    """What ``cache/manifest.json`` records of the sources: resolved folder and pair names."""
    return {spec.name: {'root': str(Path(str(spec.root)).resolve()),
                        'pairs': [p.name for p in _pairs(spec, training=train)]}
            for spec, train in zip(specs, training, strict=True)}


def check_data_manifest(found: dict[str, Any], wanted: dict[str, dict[str, Any]],
                        cache: Path) -> None:
    """Refuse a cache whose pairs of a source came from another folder or pair list."""
    for name, entry in wanted.items():
        known = found.get(name)
        if known is not None and known != entry:
            what = 'folder' if known.get('root') != entry['root'] else 'list of pairs'
            raise InputError(f'{cache}: its {name} pairs come from another {what} than '
                             'this run; delete it or use a new --run-dir')


def _as_rgb8(image: npt.NDArray[Any]) -> npt.NDArray[np.uint8]:
    from acv_core.training.data import as_float_rgb

    return np.round(as_float_rgb(image) * 255.0).astype(np.uint8)


def cache_sources(specs: Sequence[SourceSpec], cache: Path, *, training: Sequence[bool],
                  outputs_of: Callable[[Iterator[RealPair]], Arrays],
                  quiet: bool = False) -> None:
    """Write the network's output for every pair of ``specs`` not cached yet (module
    docstring); ``outputs_of`` runs the network on pairs and returns the cached fields."""
    from tqdm import tqdm

    from acv_core.datasets.record import read_pair

    for spec, train in zip(specs, training, strict=True):
        folder = cache / DATA_DIR / spec.name
        folder.mkdir(parents=True, exist_ok=True)
        pairs = _pairs(spec, training=train)
        missing = [p for p in pairs if not (folder / _file_name(p.name)).is_file()]
        with tqdm(total=len(pairs), initial=len(pairs) - len(missing), unit='pair',
                  disable=quiet, desc=spec.name) as progress:
            for files in missing:
                left, right, truth = read_pair(files)
                arrays = outputs_of(iter([RealPair(_as_rgb8(left), _as_rgb8(right), truth)]))
                path = folder / _file_name(files.name)
                tmp = path.with_suffix('.tmp.npz')
                np.savez(tmp, **cast(dict[str, Any], arrays))
                tmp.replace(path)
                progress.update(1)


def load_sources(sources: Sequence[tuple[SourceSpec, bool]], cache: Path
                 ) -> tuple[list[list[Arrays]], dict[str, list[Arrays]]]:
    """The cached pairs of each source trained on (in order) and of each one only validated
    on (by name), in the order of the manifest's pair names; each field has a leading axis of
    length 1."""
    manifest = json.loads((cache / MANIFEST_NAME).read_text()).get('data', {})
    train: list[list[Arrays]] = []
    val: dict[str, list[Arrays]] = {}
    for spec, training in sources:
        pairs = []
        for name in manifest[spec.name]['pairs']:
            with np.load(cache / DATA_DIR / spec.name / _file_name(name)) as archive:
                pairs.append({k: archive[k] for k in archive.files})
        if training:
            train.append(pairs)
        else:
            val[spec.name] = pairs
    return train, val


def check_crop_fits(pools: Sequence[Sequence[Arrays]], crop: tuple[int, int]) -> None:
    """Refuse a --crop larger than a pair trained on, before training starts."""
    for pairs in pools:
        for pair in pairs:
            height, width = pair['g'].shape[1:]
            if height < crop[0] or width < crop[1]:
                raise InputError(f'a --data pair of {height}x{width} is smaller than --crop '
                                 f'{crop[0]}x{crop[1]}')


def real_crop(rng: np.random.Generator, pair: Arrays, crop: tuple[int, int]
              ) -> tuple[npt.NDArray[Any], ...]:
    """A ``crop`` of a cached pair (left, right, disparity, confidence, truth) placed where
    its truth is known; a pair smaller than the crop is refused."""
    from acv_core.training.data import crop_origin

    check_crop_fits([[pair]], crop)
    truth = pair['g'][0]
    y0, x0 = crop_origin(rng, truth > 0, crop)
    return tuple(pair[k][0, y0:y0 + crop[0], x0:x0 + crop[1]] for k in
                 ('left', 'right', 'd', 'c', 'g'))
