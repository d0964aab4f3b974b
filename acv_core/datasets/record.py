"""One stereo pair of a dataset on disk, as file paths (:class:`PairFiles`), and reading it.

The dataset families (:mod:`acv_core.datasets.kitti`, :mod:`acv_core.datasets.middlebury`,
:mod:`acv_core.datasets.sceneflow`) list their pairs as :class:`PairFiles`; training reads
one per sample, evaluation all of a split at once.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from acv_core.datasets.files import read_disparity, read_image
from acv_core.errors import InputError
from acv_core.types import FloatImage, Image

__all__ = [
    'PairFiles',
    'every_fifth',
    'read_pair',
]

#: Of a family without a published split, every ``VAL_EVERY``-th pair is held out (``val``).
VAL_EVERY = 5



@dataclass(frozen=True)
class PairFiles:
    """A rectified pair and its left-view ground truth on disk.

    ``mask``: an image whose pixels equal ``mask_value`` where the ground truth counts
    (ETH3D's ``mask0nocc.png``: 255 = visible in both views); ``max_disparity_px``: the
    dataset's own bound on the pair's disparities where it gives one (Middlebury's
    ``ndisp``).
    """

    name: str
    left: Path
    right: Path
    disparity: Path
    mask: Path | None = None
    mask_value: int = 255
    max_disparity_px: float | None = None


def read_pair(files: PairFiles, *, use_mask: bool = True) -> tuple[Image, Image, FloatImage]:
    """(left, right, disparity) of ``files``: images as stored (RGB or grey, 8 or 16 bit),
    the disparity float32 in pixels with every unknown pixel (inf, nan, <= 0, or outside the
    mask when ``use_mask``) set to 0."""
    left = read_image(files.left)
    right = read_image(files.right)
    disparity = np.array(read_disparity(files.disparity), dtype=np.float32, copy=True)
    disparity[~np.isfinite(disparity) | (disparity < 0)] = 0.0
    if use_mask and files.mask is not None:
        mask = read_image(files.mask)
        if mask.ndim == 3:
            mask = mask[:, :, 0]
        if mask.shape != disparity.shape:
            raise InputError(f'{files.mask}: mask is {mask.shape[0]}x{mask.shape[1]} but the '
                             f'ground truth is {disparity.shape[0]}x{disparity.shape[1]}')
        disparity[mask != files.mask_value] = 0.0
    if left.shape != right.shape:
        raise InputError(f'{files.left}: left and right differ in shape: {left.shape} vs '
                         f'{right.shape}')
    if disparity.shape != left.shape[:2]:
        raise InputError(f'{files.disparity}: ground truth is {disparity.shape[0]}x'
                         f'{disparity.shape[1]} but the images are {left.shape[0]}x'
                         f'{left.shape[1]}')
    return left, right, disparity


def every_fifth(pairs: Sequence[PairFiles], split: str) -> list[PairFiles]:
    """The ``split`` of a family without a published one: ``val`` is pairs 0, 5, 10, ... of
    the sorted list, ``train`` the others, ``all`` every pair."""
    if split == 'all':
        return list(pairs)
    held = [i % VAL_EVERY == 0 for i in range(len(pairs))]
    return [p for p, h in zip(pairs, held, strict=True) if h == (split == 'val')]
