"""Evaluation pairs with ground truth: the synthetic validation set, Middlebury's Motorcycle
(shipped by scikit-image) and folders in the layouts of :data:`FOLDER_LAYOUTS`.
"""

from __future__ import annotations

import contextlib
import importlib.util
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from acv_core.datasets.files import read_disparity, read_image
from acv_core.datasets.record import VAL_EVERY, read_pair
from acv_core.datasets.sources import SPLITS, detect_family, list_pairs, parse_source
from acv_core.errors import InputError
from acv_core.types import FloatImage, Image

__all__ = [
    'DATASET_NAMES',
    'EvalPair',
    'load_dataset',
]

DATASET_NAMES = ('synthetic-val', 'motorcycle')
IMAGE_SUFFIXES = ('.png', '.jpg', '.jpeg', '.ppm', '.pgm', '.bmp', '.tif', '.tiff')
GT_SUFFIXES = ('.pfm', '.png', '.npy')
LEFT_NAMES = ('left', 'im0')
RIGHT_NAMES = ('right', 'im1')
GT_NAMES = ('disp', 'disparity', 'gt', 'disp0GT', 'disp0')
KITTI_GT_DIRS = ('disp_occ_0', 'disp_noc_0', 'disp_occ', 'disp_noc')


#: ``--help`` text for DIR datasets.
FOLDER_LAYOUTS = """DIR layouts (published datasets, detected; or name one: KIND[-SPLIT]=DIR, KIND
kitti2012, kitti2015, middlebury, eth3d, sceneflow; SPLIT all, train or val):
  KITTI 2012:   image_0/ + image_1/ (grey) or colored_0/ + colored_1/, disp_occ/ or disp_noc/
  KITTI 2015:   image_2/ + image_3/, disp_occ_0/ or disp_noc_0/
  Middlebury:   <scene>/im0.png, im1.png, disp0.pfm, calib.txt (2014, 2021)
  ETH3D:        <scene>/im0.png, im1.png, disp0GT.pfm, mask0nocc.png (non-occluded pixels)
  SceneFlow:    frames_finalpass/ or frames_cleanpass/ + disparity/ (FlyingThings3D, Driving,
                Monkaa; or a folder of those); val = FlyingThings3D TEST
  val split of the others: KITTI frames whose number is a multiple of 5; every 5th scene
other layouts:
  one pair:     left.* + right.* (or im0.* + im1.*) + disp.* / disparity.* / gt.*
                (or disp0GT.pfm / disp0.pfm)
  many pairs:   sub-folders of that form, sorted by name
  KITTI:        image_2/, image_3/ and disp_occ_0/ (or disp_noc_0/, disp_occ/, disp_noc/)
                with the same file names
images: PNG, JPEG, PPM, BMP or TIFF, 8 or 16 bit, colour or grey
ground truth (left-view disparity in px): .pfm (float, inf or 0 = unknown),
  .png (KITTI uint16, disparity x 256, 0 = unknown) or .npy (float32)"""



@dataclass(frozen=True)
class EvalPair:
    """One rectified pair with ground truth (left-view disparity, 0 / inf / nan = unknown)."""

    name: str
    left: Image
    right: Image
    disparity: FloatImage


# --------------------------------------------------------------------------------------
# Datasets


def _find(folder: Path, stems: Sequence[str], suffixes: Sequence[str]) -> Path | None:
    for stem in stems:
        for suffix in suffixes:
            for candidate in (folder / f'{stem}{suffix}', folder / f'{stem}{suffix.upper()}'):
                if candidate.is_file():
                    return candidate
    return None


def _pair_from_folder(folder: Path) -> EvalPair | None:
    left = _find(folder, LEFT_NAMES, IMAGE_SUFFIXES)
    right = _find(folder, RIGHT_NAMES, IMAGE_SUFFIXES)
    gt = _find(folder, GT_NAMES, GT_SUFFIXES)
    if left is None and right is None and gt is None:
        return None
    missing = [what for what, path in (('left image', left), ('right image', right),
                                       ('ground-truth disparity', gt)) if path is None]
    if missing:
        raise InputError(f'{folder}: no {" and no ".join(missing)} found '
                         '(expected left.*/right.*/disp.*, see acv-stereo eval --help)')
    assert left is not None and right is not None and gt is not None
    return _checked_pair(folder.name, read_image(left), read_image(right), read_disparity(gt),
                         str(folder))


def _checked_pair(name: str, left: Image, right: Image, gt: FloatImage, where: str) -> EvalPair:
    if left.shape != right.shape:
        raise InputError(f'{where}: left and right differ in shape: {left.shape} vs {right.shape}')
    if gt.shape != left.shape[:2]:
        raise InputError(f'{where}: ground truth is {gt.shape[0]}x{gt.shape[1]} but the images '
                         f'are {left.shape[0]}x{left.shape[1]}')
    return EvalPair(name=name, left=left, right=right, disparity=gt.astype(np.float32))


def _kitti_pairs(root: Path) -> Iterator[EvalPair]:
    gt_dir = next(root / d for d in KITTI_GT_DIRS if (root / d).is_dir())
    for left_file in sorted((root / 'image_2').iterdir()):
        gt_file = gt_dir / left_file.name
        right_file = root / 'image_3' / left_file.name
        if left_file.suffix.lower() != '.png' or not gt_file.is_file():
            continue
        if not right_file.is_file():
            raise InputError(f'{right_file}: missing right image')
        yield _checked_pair(left_file.stem, read_image(left_file), read_image(right_file),
                            read_disparity(gt_file), str(left_file))


def _motorcycle() -> list[EvalPair]:
    spec = importlib.util.find_spec('skimage')
    folder = None if spec is None or spec.origin is None else Path(spec.origin).parent / 'data'
    if folder is None or not (folder / 'motorcycle_disp.npz').is_file():
        raise InputError("dataset 'motorcycle' needs scikit-image installed "
                         '(it ships the pair in its data folder)')
    left = read_image(folder / 'motorcycle_left.png')
    right = read_image(folder / 'motorcycle_right.png')
    with np.load(folder / 'motorcycle_disp.npz') as archive:
        gt = np.asarray(archive[archive.files[0]], dtype=np.float32)
    return [_checked_pair('motorcycle', left, right, gt, str(folder))]


def _family_pairs(family: str, root: Path, split: str) -> list[EvalPair]:
    found = []
    for files in list_pairs(family, root, split):
        left, right, gt = read_pair(files)
        found.append(EvalPair(name=files.name, left=left, right=right, disparity=gt))
    return found


def load_dataset(name_or_dir: str | Path, *, pairs: int = 16, size: tuple[int, int] = (256, 512),
                 max_disparity_px: int = 192, split: str = 'all') -> list[EvalPair]:
    """The pairs of a named dataset (:data:`DATASET_NAMES`), of a source
    ``KIND[-SPLIT]=DIR`` (:mod:`acv_core.datasets.sources`) or of a folder (module docstring,
    :data:`FOLDER_LAYOUTS`); ``split`` (``all``, ``train``, ``val``) applies to folders."""
    if split not in SPLITS:
        raise InputError(f'split {split!r}: expected one of {", ".join(SPLITS)}')
    text = str(name_or_dir)
    if '=' in text and not Path(text).is_dir():
        spec = parse_source(text)
        if spec.kind == 'synthetic':
            raise InputError("dataset 'synthetic': evaluate on synthetic-val")
        assert spec.root is not None
        return _family_pairs(spec.family(), Path(spec.root),
                             spec.split if spec.split != 'all' else split)
    if str(name_or_dir) == 'synthetic-val':
        from acv_core.datasets.synthetic import validation_set

        return [EvalPair(f'synthetic-val-{i}', p.left, p.right, p.disparity)
                for i, p in enumerate(validation_set(pairs, height=size[0], width=size[1],
                                                     max_disparity_px=float(max_disparity_px)))]
    if str(name_or_dir) == 'motorcycle':
        return _motorcycle()
    root = Path(name_or_dir)
    if not root.is_dir():
        raise InputError(f'dataset {str(name_or_dir)!r}: not one of {", ".join(DATASET_NAMES)} '
                         'and not a folder')
    family = None
    with contextlib.suppress(InputError):  # not a published layout: the generic ones below
        family = detect_family(root)
    if family is not None:
        return _family_pairs(family, root, split)
    if (root / 'image_2').is_dir() and any((root / d).is_dir() for d in KITTI_GT_DIRS):
        found = list(_kitti_pairs(root))
    else:
        single = _pair_from_folder(root)
        if single is not None:
            found = [single]
        else:
            found = [p for sub in sorted(root.iterdir()) if sub.is_dir()
                     if (p := _pair_from_folder(sub)) is not None]
    if not found:
        raise InputError(f'{root}: no stereo pairs with ground truth found '
                         '(expected left.*/right.*/disp.*, see acv-stereo eval --help)')
    if split != 'all':  # as every_fifth
        found = [p for i, p in enumerate(found) if (i % VAL_EVERY == 0) == (split == 'val')]
    return found
