"""KITTI stereo 2012 and 2015 in their published layouts (training folders).

* KITTI 2012: ``image_0/`` and ``image_1/`` (grey) or ``colored_0/`` and ``colored_1/``,
  ground truth ``disp_occ/`` (all pixels) or ``disp_noc/`` (non-occluded only);
* KITTI 2015: ``image_2/`` and ``image_3/`` (colour), ground truth ``disp_occ_0/`` or
  ``disp_noc_0/``.

Files are ``NNNNNN_10.png``; the ground truth is uint16 disparity x 256, 0 = unknown (sparse
LiDAR, about 20-30 % of the pixels). Only frames ``_10`` carry ground truth.

The validation split (:func:`kitti_split`) is fixed by the frame number, not the position in
the folder, so the same frames are held out of any copy of the dataset: ``val`` is every frame
whose number is a multiple of 5 (``000000``, ``000005``, ...: 39 of KITTI 2012's 194 training
frames, 33 of the 160-frame subset the shipped weights were fine-tuned on; 40 of KITTI 2015's
200), ``train`` the others.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from acv_core.datasets.record import VAL_EVERY, PairFiles
from acv_core.errors import InputError

__all__ = [
    'KITTI2012_GT_DIRS',
    'KITTI2012_IMAGE_DIRS',
    'KITTI2015_GT_DIRS',
    'is_kitti2012',
    'is_kitti2015',
    'kitti_pairs',
    'kitti_split',
]

#: (left, right) image folders of KITTI 2012, in order of preference.
KITTI2012_IMAGE_DIRS = (('colored_0', 'colored_1'), ('image_0', 'image_1'))
KITTI2012_GT_DIRS = ('disp_occ', 'disp_noc')
KITTI2015_IMAGE_DIRS = (('image_2', 'image_3'),)
KITTI2015_GT_DIRS = ('disp_occ_0', 'disp_noc_0')


def _has(root: Path, images: Sequence[tuple[str, str]], gts: Sequence[str]) -> bool:
    return (any((root / left).is_dir() and (root / right).is_dir() for left, right in images)
            and any((root / gt).is_dir() for gt in gts))


def is_kitti2012(root: Path) -> bool:
    return _has(root, KITTI2012_IMAGE_DIRS, KITTI2012_GT_DIRS)


def is_kitti2015(root: Path) -> bool:
    return _has(root, KITTI2015_IMAGE_DIRS, KITTI2015_GT_DIRS)


def frame_number(name: str) -> int | None:
    """``'000005_10'`` -> 5; None for a name that is not a KITTI frame."""
    head = name.split('_', maxsplit=1)[0]
    return int(head) if head.isdigit() else None


def kitti_split(pairs: Sequence[PairFiles], split: str) -> list[PairFiles]:
    """``val``: the frames whose number is a multiple of :data:`VAL_EVERY`; ``train``: the
    others; ``all``: every pair."""
    if split == 'all':
        return list(pairs)
    out = []
    for pair in pairs:
        number = frame_number(pair.name)
        if number is None:
            raise InputError(f'{pair.left}: not a KITTI frame name (NNNNNN_10.png)')
        if (number % VAL_EVERY == 0) == (split == 'val'):
            out.append(pair)
    return out


def kitti_pairs(root: Path, year: int, *, occluded: bool = True) -> list[PairFiles]:
    """The pairs of a KITTI ``year`` (2012 or 2015) training folder with ground truth, sorted
    by name; ``occluded`` prefers the all-pixel ground truth (``disp_occ*``) where both are
    there."""
    images, gts = ((KITTI2012_IMAGE_DIRS, KITTI2012_GT_DIRS) if year == 2012
                   else (KITTI2015_IMAGE_DIRS, KITTI2015_GT_DIRS))
    order = gts if occluded else tuple(reversed(gts))
    gt_dir = next((root / g for g in order if (root / g).is_dir()), None)
    dirs = next(((root / a, root / b) for a, b in images
                 if (root / a).is_dir() and (root / b).is_dir()), None)
    if gt_dir is None or dirs is None:
        raise InputError(f'{root}: not a KITTI {year} folder (expected '
                         f'{" or ".join("/".join(d) for d in images)} and '
                         f'{" or ".join(gts)})')
    left_dir, right_dir = dirs
    pairs = []
    for gt_file in sorted(gt_dir.glob('*.png')):
        left = left_dir / gt_file.name
        right = right_dir / gt_file.name
        if not left.is_file() or not right.is_file():
            raise InputError(f'{gt_file}: no {"left" if not left.is_file() else "right"} image '
                             f'{left if not left.is_file() else right}')
        pairs.append(PairFiles(name=gt_file.stem, left=left, right=right, disparity=gt_file))
    return pairs
