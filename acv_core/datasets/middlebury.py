"""Middlebury 2014 / 2021 and ETH3D two-view stereo in their published layouts: a folder of
scene folders (or one scene folder).

* Middlebury: ``<scene>/im0.png``, ``im1.png``, ``disp0.pfm`` (left-view disparity, inf =
  unknown) and ``calib.txt`` whose ``ndisp=`` bounds the scene's disparities;
* ETH3D: ``<scene>/im0.png``, ``im1.png``, ``disp0GT.pfm`` (inf = unknown) and
  ``mask0nocc.png`` (255 = visible in both views, 128 = occluded, 0 = no ground truth).

Neither publishes a validation split of its training scenes: ``val`` is scenes 0, 5, 10, ...
in name order (:func:`acv_core.datasets.record.every_fifth`).
"""

from __future__ import annotations

import re
from pathlib import Path

from acv_core.datasets.record import PairFiles
from acv_core.errors import InputError

__all__ = [
    'eth3d_pairs',
    'is_eth3d',
    'is_middlebury',
    'middlebury_pairs',
    'read_ndisp',
]

_NDISP = re.compile(r'^\s*ndisp\s*=\s*([0-9.]+)\s*$', re.MULTILINE)


def read_ndisp(calib: Path) -> float | None:
    """``ndisp`` of a Middlebury ``calib.txt``; None when it has none."""
    try:
        text = calib.read_text(errors='replace')
    except OSError as exc:
        raise InputError(f'{calib}: cannot read ({exc.strerror or exc})') from None
    match = _NDISP.search(text)
    return float(match.group(1)) if match else None


def _scene_dirs(root: Path, marker: str) -> list[Path]:
    if (root / marker).is_file():
        return [root]
    return sorted(d for d in root.iterdir() if d.is_dir() and (d / marker).is_file())


def _every_scene(root: Path, markers: tuple[str, ...]) -> bool:
    """``root`` is one scene with ``markers``, or every folder in it is."""
    if all((root / m).is_file() for m in markers):
        return True
    subs = [d for d in root.iterdir() if d.is_dir()]
    return bool(subs) and all(all((d / m).is_file() for m in markers) for d in subs)


def is_middlebury(root: Path) -> bool:
    return _every_scene(root, ('im0.png', 'im1.png', 'disp0.pfm', 'calib.txt'))


def is_eth3d(root: Path) -> bool:
    return _every_scene(root, ('im0.png', 'im1.png', 'disp0GT.pfm'))


def _images(scene: Path) -> tuple[Path, Path]:
    left, right = scene / 'im0.png', scene / 'im1.png'
    for image in (left, right):
        if not image.is_file():
            raise InputError(f'{scene}: no {image.name}')
    return left, right


def middlebury_pairs(root: Path) -> list[PairFiles]:
    """The scenes of a Middlebury 2014 / 2021 folder, sorted by name."""
    pairs = []
    for scene in _scene_dirs(root, 'disp0.pfm'):
        left, right = _images(scene)
        calib = scene / 'calib.txt'
        pairs.append(PairFiles(name=scene.name, left=left, right=right,
                               disparity=scene / 'disp0.pfm',
                               max_disparity_px=read_ndisp(calib) if calib.is_file() else None))
    if not pairs:
        raise InputError(f'{root}: no Middlebury scenes (<scene>/im0.png, im1.png, disp0.pfm)')
    return pairs


def eth3d_pairs(root: Path, *, non_occluded: bool = True) -> list[PairFiles]:
    """The scenes of an ETH3D two-view folder, sorted by name; ``non_occluded`` keeps the
    ground truth where ``mask0nocc.png`` is 255 (where the mask is there)."""
    pairs = []
    for scene in _scene_dirs(root, 'disp0GT.pfm'):
        left, right = _images(scene)
        mask = scene / 'mask0nocc.png'
        pairs.append(PairFiles(name=scene.name, left=left, right=right,
                               disparity=scene / 'disp0GT.pfm',
                               mask=mask if non_occluded and mask.is_file() else None))
    if not pairs:
        raise InputError(f'{root}: no ETH3D scenes (<scene>/im0.png, im1.png, disp0GT.pfm)')
    return pairs
