"""``acv-stereo eval``: score a network and OpenCV SGBM against ground truth, in one table.

Both methods are scored on the same pixels: every pixel with valid ground truth (finite and
> 0). The network gives a disparity everywhere; SGBM leaves holes (occlusions, the left
border, speckles, unsure matches), which are filled from their row neighbours the way the
KITTI development kit does (each gap takes the smaller, i.e. farther, of the two nearest
valid disparities on its row), so that no method is excused from hard pixels.

Datasets (``--dataset``):

* ``synthetic-val``: the fixed held-out synthetic set (:func:`acv_core.synthetic.validation_set`).
* ``motorcycle``: Middlebury 2014 "Motorcycle" (real photographs, structured-light ground
  truth) at the reduced size that scikit-image ships in its data folder, where installed.
* a folder ``DIR`` in one of these layouts:

  - one pair: ``left.*`` and ``right.*`` images (or Middlebury's ``im0.*`` / ``im1.*``) and a
    ground-truth disparity ``disp.*`` / ``disparity.*`` / ``gt.*`` (or Middlebury's
    ``disp0GT.pfm`` / ``disp0.pfm``);
  - several pairs: sub-folders of that form (sorted by name);
  - KITTI: ``image_2/``, ``image_3/`` and ``disp_occ_0/`` (or ``disp_noc_0/``, ``disp_occ/``,
    ``disp_noc/``) with the same file names.

  Images: PNG, JPEG, PPM, BMP or TIFF, 8 or 16 bit, colour or grey. Ground truth: ``.pfm``
  (float; inf or 0 = unknown), ``.png`` (KITTI uint16, disparity x 256; 0 = unknown) or
  ``.npy`` (float32). Disparities are in pixels of the left image.
"""

from __future__ import annotations

import argparse
import importlib.util
import itertools
import json
import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np
import numpy.typing as npt

from acv_core.errors import InputError
from acv_core.io_utils import colorize_disparity, read_disparity, read_image
from acv_core.metrics import disparity_metrics, valid_mask

__all__ = [
    'DATASET_NAMES',
    'REGION_NAMES',
    'ConfidenceScore',
    'EvalPair',
    'MethodScore',
    'PairScore',
    'Prediction',
    'RangeScore',
    'RegionScore',
    'as_uint8',
    'comparison_picture',
    'configure_parser',
    'depth_edges',
    'evaluate',
    'fill_row_holes',
    'format_confidence_table',
    'format_pair_table',
    'format_range_table',
    'format_region_table',
    'format_table',
    'load_dataset',
    'number_list',
    'parse_ranges',
    'parse_size',
    'parse_thresholds',
    'range_bounds',
    'range_label',
    'ranges_json',
    'region_labels',
    'run',
    'sgbm_disparity',
]

DATASET_NAMES = ('synthetic-val', 'motorcycle')
IMAGE_SUFFIXES = ('.png', '.jpg', '.jpeg', '.ppm', '.pgm', '.bmp', '.tif', '.tiff')
GT_SUFFIXES = ('.pfm', '.png', '.npy')
LEFT_NAMES = ('left', 'im0')
RIGHT_NAMES = ('right', 'im1')
GT_NAMES = ('disp', 'disparity', 'gt', 'disp0GT', 'disp0')
KITTI_GT_DIRS = ('disp_occ_0', 'disp_noc_0', 'disp_occ', 'disp_noc')
#: SGBM settings: OpenCV's recommended penalties; a 3x3 block scored best on both the
#: training-distribution scenes and the Motorcycle pair among 3, 5, 7 and 9.
SGBM_BLOCK_SIZE = 3
SGBM_UNIQUENESS = 10
SGBM_SPECKLE_WINDOW = 100
SGBM_SPECKLE_RANGE = 2
SGBM_DISP12_MAX_DIFF = 1
SGBM_PREFILTER_CAP = 63

#: ``--help`` text for DIR datasets.
FOLDER_LAYOUTS = """DIR layouts:
  one pair:     left.* + right.* (or im0.* + im1.*) + disp.* / disparity.* / gt.*
                (or disp0GT.pfm / disp0.pfm)
  many pairs:   sub-folders of that form, sorted by name
  KITTI:        image_2/, image_3/ and disp_occ_0/ (or disp_noc_0/, disp_occ/, disp_noc/)
                with the same file names
images: PNG, JPEG, PPM, BMP or TIFF, 8 or 16 bit, colour or grey
ground truth (left-view disparity in px): .pfm (float, inf or 0 = unknown),
  .png (KITTI uint16, disparity x 256, 0 = unknown) or .npy (float32)"""

Image = npt.NDArray[Any]
Number = TypeVar('Number', int, float)
FloatImage = npt.NDArray[np.float32]


@dataclass(frozen=True)
class EvalPair:
    """One rectified pair with ground truth (left-view disparity, 0 / inf / nan = unknown)."""

    name: str
    left: Image
    right: Image
    disparity: FloatImage


@dataclass(frozen=True)
class RangeScore:
    """Metrics of one method on the pixels whose ground truth lies in ``(low, high]`` px."""

    low: float
    high: float
    pixels: int
    metrics: dict[str, float]


@dataclass(frozen=True)
class RegionScore:
    """Metrics of one method on the pixels of one region of the ground truth
    (:data:`REGION_NAMES`, :func:`region_labels`)."""

    name: str
    pixels: int
    metrics: dict[str, float]


@dataclass(frozen=True)
class ConfidenceScore:
    """Metrics of one method on the scored pixels whose confidence is at least
    ``threshold``, and the share of the scored pixels that kept (``density``, %)."""

    threshold: float
    pixels: int
    density: float
    metrics: dict[str, float]


@dataclass(frozen=True)
class Prediction:
    """What a method gives for a pair: a dense disparity and, where it has one, a
    confidence in [0, 1] of the same shape (the network's; SGBM's is 1 where it matched
    and 0 where the hole filling set the value)."""

    disparity: FloatImage
    confidence: FloatImage | None = None


@dataclass(frozen=True)
class PairScore:
    """Metrics of one method on one pair's valid ground-truth pixels (NaN where none)."""

    name: str
    pixels: int
    metrics: dict[str, float]


@dataclass(frozen=True)
class MethodScore:
    """Metrics of one method over a dataset (rates in %), its mean time per pair, the same
    metrics by ground-truth disparity range where ranges were asked for, and per pair."""

    method: str
    metrics: dict[str, float]
    ms_per_pair: float
    pixels: int
    ranges: tuple[RangeScore, ...] = ()
    pairs: tuple[PairScore, ...] = ()
    confidence: tuple[ConfidenceScore, ...] = ()
    regions: tuple[RegionScore, ...] = ()


# --------------------------------------------------------------------------------------
# SGBM


def fill_row_holes(disparity: npt.ArrayLike, valid: npt.ArrayLike) -> FloatImage:
    """Fill invalid pixels from the nearest valid pixels on the same row.

    A gap between two valid pixels takes the smaller of their disparities (background);
    a gap at either end of a row takes its one neighbour; rows with no valid pixel are 0.
    """
    disp = np.asarray(disparity, dtype=np.float32)
    ok = np.asarray(valid, dtype=bool) & np.isfinite(disp)
    if disp.ndim != 2 or ok.shape != disp.shape:
        raise InputError(f'expected two H x W arrays, got {disp.shape} and {ok.shape}')
    h, w = disp.shape
    cols = np.broadcast_to(np.arange(w), (h, w))
    left_idx = np.maximum.accumulate(np.where(ok, cols, -1), axis=1)
    right_idx = np.minimum.accumulate(np.where(ok, cols, w)[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(h)[:, None]
    safe = np.where(ok, disp, 0.0)
    from_left = np.where(left_idx >= 0, safe[rows, np.clip(left_idx, 0, w - 1)], np.inf)
    from_right = np.where(right_idx < w, safe[rows, np.clip(right_idx, 0, w - 1)], np.inf)
    filled = np.minimum(from_left, from_right)
    filled = np.where(np.isfinite(filled), filled, 0.0)
    return np.where(ok, disp, filled).astype(np.float32)


def as_uint8(image: npt.NDArray[Any]) -> npt.NDArray[np.uint8]:
    """An image of any dtype :class:`~acv_core.session.StereoMatcher` takes (uint8, uint16,
    float in [0, 1]) as uint8, H x W or H x W x 3, as SGBM takes it."""
    if image.dtype == np.uint8:
        out = image
    elif image.dtype == np.uint16:
        out = (image // 257).astype(np.uint8)
    elif np.issubdtype(image.dtype, np.floating):
        out = np.rint(np.clip(np.asarray(image, np.float32), 0.0, 1.0) * 255.0).astype(np.uint8)
    else:
        raise InputError(f'expected a uint8, uint16 or float image, got {image.dtype}')
    if out.ndim == 3 and out.shape[2] == 1:
        out = out[:, :, 0]
    return np.ascontiguousarray(out)


def sgbm_disparity(left: Image, right: Image, *, max_disparity_px: int,
                   block_size: int = SGBM_BLOCK_SIZE) -> tuple[FloatImage, npt.NDArray[np.bool_]]:
    """OpenCV semi-global block matching (3-way mode) with holes filled from row neighbours.

    Returns the dense disparity (input pixels) and the mask of pixels SGBM itself judged
    valid (before filling).
    """
    lu, ru = as_uint8(left), as_uint8(right)
    channels = 1 if lu.ndim == 2 else lu.shape[2]
    num_disp = max(16, math.ceil(max_disparity_px / 16) * 16)
    matcher = cv2.StereoSGBM.create(
        minDisparity=0, numDisparities=num_disp, blockSize=block_size,
        P1=8 * channels * block_size**2, P2=32 * channels * block_size**2,
        disp12MaxDiff=SGBM_DISP12_MAX_DIFF, preFilterCap=SGBM_PREFILTER_CAP,
        uniquenessRatio=SGBM_UNIQUENESS, speckleWindowSize=SGBM_SPECKLE_WINDOW,
        speckleRange=SGBM_SPECKLE_RANGE, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    # OpenCV computes nothing in the leftmost numDisparities columns: pad both views with
    # black on the left so that those pixels can match whatever their disparity allows.
    pad = ((0, 0), (num_disp, 0)) + (((0, 0),) if lu.ndim == 3 else ())
    raw = matcher.compute(np.pad(lu, pad), np.pad(ru, pad))[:, num_disp:]
    disparity = raw.astype(np.float32) / 16.0
    valid = disparity >= 0.0
    return fill_row_holes(disparity, valid), valid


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


def load_dataset(name_or_dir: str | Path, *, pairs: int = 16, size: tuple[int, int] = (256, 512),
                 max_disparity_px: int = 192) -> list[EvalPair]:
    """The pairs of a named dataset (:data:`DATASET_NAMES`) or of a folder (module docstring)."""
    if str(name_or_dir) == 'synthetic-val':
        from acv_core.synthetic import validation_set

        return [EvalPair(f'synthetic-val-{i}', p.left, p.right, p.disparity)
                for i, p in enumerate(validation_set(pairs, height=size[0], width=size[1],
                                                     max_disparity_px=float(max_disparity_px)))]
    if str(name_or_dir) == 'motorcycle':
        return _motorcycle()
    root = Path(name_or_dir)
    if not root.is_dir():
        raise InputError(f'dataset {str(name_or_dir)!r}: not one of {", ".join(DATASET_NAMES)} '
                         'and not a folder')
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
    return found


# --------------------------------------------------------------------------------------
# Scoring


Method = Callable[[EvalPair], 'npt.NDArray[np.float32] | Prediction']


# --------------------------------------------------------------------------------------
# Regions of the ground truth

#: The regions :func:`region_labels` sorts the scored pixels into, in its label order. Each
#: scored pixel is in exactly one: out of frame (its match lies left of the right image),
#: occluded (hidden in the right view), and of the pixels visible in both views, those at
#: depth edges, those on textured surfaces and the rest (flat).
REGION_NAMES: tuple[str, ...] = ('out of frame', 'occluded', 'depth edges', 'textured', 'flat')
#: Label of the pixels without valid ground truth.
NO_REGION = 255
#: A pixel is hidden in the right view when a pixel this much nearer (px) lands within
#: half a pixel of it there.
OCCLUSION_MARGIN_PX = 1.0
#: Depth edge: the truth varies by more than ``EDGE_STEP_PX`` within the square window.
EDGE_WINDOW_PX = 9
EDGE_STEP_PX = 4.0
#: Textured: the mean absolute horizontal Sobel (3x3) of the grey left image over the same
#: window exceeds this many 8-bit levels.
TEXTURE_LEVELS = 8.0


def depth_edges(disparity: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """The pixels where the valid ground truth ``disparity`` varies by more than
    :data:`EDGE_STEP_PX` within the :data:`EDGE_WINDOW_PX` square about them."""
    gt = np.asarray(disparity, dtype=np.float32)
    valid = valid_mask(gt)
    window = np.ones((EDGE_WINDOW_PX, EDGE_WINDOW_PX), np.uint8)
    highest = cv2.dilate(np.where(valid, gt, -1e9).astype(np.float32), window)
    lowest = cv2.erode(np.where(valid, gt, 1e9).astype(np.float32), window)
    return np.asarray((highest - lowest) > EDGE_STEP_PX)


def region_labels(left: Image, disparity: npt.ArrayLike) -> npt.NDArray[np.uint8]:
    """Each pixel's index into :data:`REGION_NAMES` (:data:`NO_REGION` where the ground truth
    ``disparity`` is unknown), from the left image and the left-view ground truth alone."""
    gt = np.asarray(disparity, dtype=np.float32)
    height, width = gt.shape
    valid = valid_mask(gt)
    labels = np.full(gt.shape, NO_REGION, dtype=np.uint8)
    match_x = np.arange(width, dtype=np.float32)[None, :] - np.where(valid, gt, 0.0)
    out_of_frame = valid & (match_x < 0)
    target = np.rint(match_x)
    lands = valid & (target >= 0) & (target < width)
    # the largest disparity landing on each pixel of the right view, row by row
    flat_target = (np.arange(height)[:, None] * width
                   + np.where(lands, target, 0)).astype(np.int64)
    nearest = np.full(height * width, -np.inf, dtype=np.float32)
    np.maximum.at(nearest, flat_target[lands], gt[lands])
    occluded = lands & (nearest[flat_target] > gt + OCCLUSION_MARGIN_PX)
    edges = depth_edges(gt)
    grey = as_uint8(left).astype(np.float32)
    if grey.ndim == 3:
        grey = grey.mean(axis=2)
    sobel = np.abs(cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3))
    textured = cv2.blur(sobel, (EDGE_WINDOW_PX, EDGE_WINDOW_PX)) > TEXTURE_LEVELS
    visible = valid & ~out_of_frame & ~occluded
    labels[visible] = REGION_NAMES.index('flat')
    labels[visible & textured & ~edges] = REGION_NAMES.index('textured')
    labels[visible & edges] = REGION_NAMES.index('depth edges')
    labels[valid & occluded & ~out_of_frame] = REGION_NAMES.index('occluded')
    labels[out_of_frame] = REGION_NAMES.index('out of frame')
    return labels


def evaluate(pairs: Sequence[EvalPair], methods: dict[str, Method], *,
             range_edges: Sequence[float] = (),
             confidence_thresholds: Sequence[float] = (),
             regions: bool = False) -> list[MethodScore]:
    """Score every method on the valid ground-truth pixels of all pairs together, and on
    each pair alone (:attr:`MethodScore.pairs`).

    ``range_edges`` (increasing, px) also scores each method on the pixels whose ground
    truth lies in ``(0, e1]``, ``(e1, e2]``, ... and ``(en, inf)``. ``confidence_thresholds``
    also scores each method that gives a confidence (a :class:`Prediction` with one) on the
    scored pixels whose confidence is at least each threshold: what a confidence threshold
    keeps, and how good that is. ``regions`` also scores each method in each region of the
    ground truth (:func:`region_labels`).
    """
    if not pairs:
        raise InputError('no pairs to evaluate')
    gt = np.concatenate([p.disparity.ravel() for p in pairs])
    valid = int(valid_mask(gt).sum())
    inside = [(low, high, valid_mask(gt, (gt > low) & (gt <= high)))
              for low, high in range_bounds(range_edges)]
    in_region: list[tuple[str, npt.NDArray[np.bool_]]] = []
    if regions:
        labels = np.concatenate([region_labels(p.left, p.disparity).ravel() for p in pairs])
        in_region = [(name, labels == index) for index, name in enumerate(REGION_NAMES)]
    scores = []
    for name, method in methods.items():
        preds = []
        confidences: list[FloatImage] | None = []
        elapsed = 0.0
        for pair in pairs:
            start = time.perf_counter()
            given = method(pair)
            elapsed += time.perf_counter() - start
            out = given if isinstance(given, Prediction) else Prediction(given)
            pred = np.asarray(out.disparity, dtype=np.float32)
            if pred.shape != pair.disparity.shape:
                raise InputError(f'{name}: prediction {pred.shape} for {pair.name} does not '
                                 f'match its ground truth {pair.disparity.shape}')
            preds.append(pred.ravel())
            if out.confidence is None or confidences is None:
                confidences = None
            else:
                conf = np.asarray(out.confidence, dtype=np.float32)
                if conf.shape != pred.shape:
                    raise InputError(f'{name}: confidence {conf.shape} for {pair.name} does '
                                     f'not match its prediction {pred.shape}')
                confidences.append(conf.ravel())
        elapsed_ms = elapsed * 1000.0 / len(pairs)
        per_pair = tuple(
            PairScore(pair.name, int(valid_mask(pair.disparity).sum()),
                      disparity_metrics(pred, pair.disparity.ravel()))
            for pair, pred in zip(pairs, preds, strict=True))
        pred_all = np.concatenate(preds)
        metrics = disparity_metrics(pred_all, gt)
        ranges = []
        for low, high, mask in inside:
            ranges.append(RangeScore(low, high, int(mask.sum()),
                                     disparity_metrics(pred_all, gt, mask)))
        kept = []
        if confidence_thresholds and confidences is not None:
            conf_all = np.concatenate(confidences)
            for threshold in confidence_thresholds:
                mask = valid_mask(gt, conf_all >= np.float32(threshold))
                count = int(mask.sum())
                kept.append(ConfidenceScore(float(threshold), count,
                                            100.0 * count / valid if valid else math.nan,
                                            disparity_metrics(pred_all, gt, mask)))
        by_region = tuple(RegionScore(region, int(mask.sum()),
                                      disparity_metrics(pred_all, gt, mask))
                          for region, mask in in_region)
        scores.append(MethodScore(name, metrics, elapsed_ms, valid, tuple(ranges), per_pair,
                                  tuple(kept), by_region))
    return scores


def format_table(scores: Sequence[MethodScore], *, title: str) -> str:
    """A Markdown table of the scores."""
    lines = [title, '',
             '| method | EPE (px) | D1 (%) | bad-1 (%) | bad-2 (%) | bad-3 (%) | ms / pair |',
             '|---|---:|---:|---:|---:|---:|---:|']
    for s in scores:
        m = s.metrics
        lines.append(f'| {s.method} | {m["epe"]:.3f} | {m["d1"]:.2f} | {m["bad1"]:.2f} | '
                     f'{m["bad2"]:.2f} | {m["bad3"]:.2f} | {s.ms_per_pair:.0f} |')
    return '\n'.join(lines)


def range_bounds(range_edges: Sequence[float]) -> list[tuple[float, float]]:
    """``(low, high]`` ground-truth ranges split at ``range_edges``: (0, e1], ..., (en, inf);
    none for no edges."""
    if not range_edges:
        return []
    return list(itertools.pairwise([0.0, *(float(e) for e in range_edges), math.inf]))


def range_label(low: float, high: float) -> str:
    """``'24-48 px'``, or ``'> 96 px'`` for the open end."""
    return f'> {low:g} px' if math.isinf(high) else f'{low:g}-{high:g} px'


def ranges_json(ranges: Sequence[RangeScore]) -> list[dict[str, Any]]:
    """Range scores for JSON, which has no NaN or infinity: an empty range's metrics and
    the open end are null."""
    return [{'low_px': r.low, 'high_px': None if math.isinf(r.high) else r.high,
             'pixels': r.pixels,
             **_finite(r.metrics)}
            for r in ranges]


def _split_table(scores: Sequence[MethodScore], field: str, *, by: str, needs: str,
                 label: Callable[[Any], str]) -> str:
    """A Markdown table of EPE / bad-3 in each part of a split of the scored pixels (the
    scores' ``field``), with each part's share of them; empty parts show -."""
    if not scores or not getattr(scores[0], field):
        raise InputError(f'no scores by {field[:-1]}: evaluate with {needs}')
    parts: Sequence[RangeScore | RegionScore] = getattr(scores[0], field)
    total = max(1, sum(p.pixels for p in parts))
    lines = [f'EPE (px) / bad-3 (%) by {by}', '',
             '| method | ' + ' | '.join(label(p) for p in parts) + ' |',
             '|---|' + '---:|' * len(parts),
             '| share of pixels | ' + ' | '.join(f'{100.0 * p.pixels / total:.1f} %'
                                                for p in parts) + ' |']
    for s in scores:
        cells = [f'{p.metrics["epe"]:.2f} / {p.metrics["bad3"]:.1f}' if p.pixels else '-'
                 for p in getattr(s, field)]
        lines.append(f'| {s.method} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


def format_range_table(scores: Sequence[MethodScore]) -> str:
    """A Markdown table of EPE / bad-3 by ground-truth disparity range (``evaluate`` with
    ``range_edges``), with each range's share of the scored pixels; empty ranges show -."""
    return _split_table(scores, 'ranges', by='ground-truth disparity', needs='range_edges',
                        label=lambda r: range_label(r.low, r.high))


def format_region_table(scores: Sequence[MethodScore]) -> str:
    """A Markdown table of EPE / bad-3 by region of the ground truth (``evaluate`` with
    ``regions``), with each region's share of the scored pixels; empty regions show -."""
    return _split_table(scores, 'regions', by='region of the ground truth',
                        needs='regions=True', label=lambda r: r.name)


def comparison_picture(pair: EvalPair, predictions: dict[str, npt.NDArray[np.float32]], *,
                       max_width_px: int = 1000) -> npt.NDArray[np.uint8]:
    """A BGR grid, two tiles a row: the left image, each prediction, then the ground truth.

    Every disparity is coloured on the same scale (0 to the largest ground-truth disparity)
    and labelled; unknown ground truth is black. Tiles are shrunk so that a row fits in
    ``max_width_px``.
    """
    gt = pair.disparity
    known = np.isfinite(gt) & (gt > 0)
    top = float(gt[known].max()) if known.any() else None
    tiles = [('left', cv2.cvtColor(pair.left, cv2.COLOR_RGB2BGR))]
    tiles += [(name, colorize_disparity(d, max_disparity_px=top))
              for name, d in predictions.items()]
    tiles.append(('ground truth', colorize_disparity(np.where(known, gt, 0.0), known,
                                                     max_disparity_px=top)))
    if len(tiles) % 2:
        tiles.append(('', np.zeros_like(tiles[0][1])))
    h, w = gt.shape
    scale = min(1.0, max_width_px / (2 * w))
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    shown = []
    for label, tile in tiles:
        small = cv2.resize(tile, size, interpolation=cv2.INTER_AREA) if scale < 1.0 else tile
        small = np.ascontiguousarray(small)
        if label:
            for colour, thickness in (((0, 0, 0), 4), ((255, 255, 255), 1)):
                cv2.putText(small, label, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, colour,
                            thickness, cv2.LINE_AA)
        shown.append(small)
    rows = [np.concatenate(shown[i:i + 2], axis=1) for i in range(0, len(shown), 2)]
    return np.concatenate(rows, axis=0)


# --------------------------------------------------------------------------------------
# Command line


def parse_size(text: str) -> tuple[int, int]:
    """``'HxW'`` -> (H, W), for command-line options."""
    h, sep, w = text.lower().partition('x')
    if not sep or not h.isdigit() or not w.isdigit():
        raise argparse.ArgumentTypeError(f'expected HxW, e.g. 256x512, got {text!r}')
    return int(h), int(w)


def number_list(text: str, kind: Callable[[str], Number]) -> tuple[Number, ...]:
    """``'1,2, 3'`` -> its comma-separated numbers converted by ``kind`` (``int`` or
    ``float``); () when any of them does not convert, for the option parsers to reject."""
    try:
        return tuple(kind(part) for part in text.split(','))
    except ValueError:
        return ()


def parse_ranges(text: str) -> tuple[float, ...]:
    """``'24,48,96'`` -> (24.0, 48.0, 96.0): increasing positive disparities (px)."""
    edges = number_list(text, float)
    if (not edges or any(not math.isfinite(e) or e <= 0 for e in edges)
            or any(b <= a for a, b in itertools.pairwise(edges))):
        raise argparse.ArgumentTypeError(
            f'expected increasing positive disparities in px, e.g. 24,48,96, got {text!r}')
    return edges


def parse_thresholds(text: str) -> tuple[float, ...]:
    """``'0.5,0.9'`` -> (0.5, 0.9): distinct confidence thresholds in [0, 1], sorted."""
    values = number_list(text, float)
    if not values or any(not 0.0 <= v <= 1.0 for v in values) or len(set(values)) < len(values):
        raise argparse.ArgumentTypeError(
            f'expected distinct confidence thresholds in [0, 1], e.g. 0.5,0.9, got {text!r}')
    return tuple(sorted(values))


def format_confidence_table(scores: Sequence[MethodScore]) -> str:
    """A Markdown table of what each confidence threshold keeps (the share of the scored
    pixels) and its EPE / bad-3 there, for the methods that give a confidence."""
    rated = [s for s in scores if s.confidence]
    if not rated:
        raise InputError('no scores by confidence: evaluate with confidence_thresholds and '
                         'methods that give a confidence')
    thresholds = [c.threshold for c in rated[0].confidence]
    lines = ['kept pixels (%): EPE (px) / bad-3 (%) by confidence threshold', '',
             '| method | ' + ' | '.join(f'>= {t:g}' for t in thresholds) + ' |',
             '|---|' + '---:|' * len(thresholds)]
    for s in rated:
        cells = [f'{c.density:.1f}: {c.metrics["epe"]:.2f} / {c.metrics["bad3"]:.1f}'
                 if c.pixels else f'{c.density:.1f}: -' for c in s.confidence]
        lines.append(f'| {s.method} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


def format_pair_table(scores: Sequence[MethodScore]) -> str:
    """A Markdown table of EPE / bad-3 of each method on each pair, with its scored pixels;
    pairs without valid ground truth show -."""
    if not scores:
        raise InputError('no scores to show')
    lines = ['EPE (px) / bad-3 (%) per pair', '',
             '| pair | scored pixels | ' + ' | '.join(s.method for s in scores) + ' |',
             '|---|---:|' + '---:|' * len(scores)]
    for row in zip(*(s.pairs for s in scores), strict=True):
        cells = [f'{p.metrics["epe"]:.2f} / {p.metrics["bad3"]:.1f}' if p.pixels else '-'
                 for p in row]
        lines.append(f'| {row[0].name} | {row[0].pixels} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = FOLDER_LAYOUTS
    parser.add_argument('--dataset', default='synthetic-val', metavar='NAME|DIR',
                        help=f'{" or ".join(DATASET_NAMES)}, or a folder of pairs with ground '
                             'truth (default: synthetic-val)')
    parser.add_argument('--model', choices=('acvnet_fast', 'acvnet'), default='acvnet_fast',
                        help='network variant (default: acvnet_fast)')
    parser.add_argument('--weights', type=Path, default=None,
                        help='weights file (default: the weights shipped for --model)')
    parser.add_argument('--max-disparity', type=int, default=192, metavar='PX',
                        help='largest disparity searched by both methods (default: 192)')
    parser.add_argument('--device', default='auto', help="'auto', 'cpu', 'cuda' or 'cuda:N'")
    parser.add_argument('--precision', default='auto',
                        help="network arithmetic: 'auto', 'fp32', 'bf16' or 'fp16'")
    parser.add_argument('--threads', type=int, default=None, help='torch CPU threads')
    parser.add_argument('--no-sgbm-fusion', action='store_true',
                        help="the network alone, without the choice of SGBM's disparity the "
                             'weights may hold (acv_core.fusion)')
    parser.add_argument('--pairs', type=int, default=16,
                        help='synthetic-val: number of pairs (default: 16)')
    parser.add_argument('--size', type=parse_size, default=(256, 512),
                        help='synthetic-val: image size HxW (default: 256x512)')
    parser.add_argument('--methods', default='network,sgbm',
                        help='comma-separated: network, sgbm (default: both)')
    parser.add_argument('--ranges', type=parse_ranges, default=(), metavar='PX,PX,...',
                        help='also score each method by ground-truth disparity range, split '
                             'at these values (e.g. 24,48,96: 0-24, 24-48, 48-96, > 96 px)')
    parser.add_argument('--regions', action='store_true',
                        help='also score each method by region of the ground truth: out of '
                             'frame, occluded, depth edges, textured and flat')
    parser.add_argument('--confidence', type=parse_thresholds, default=(), metavar='T,T,...',
                        help='also score the pixels whose confidence is at least each '
                             'threshold (and how many are kept), as confidence_threshold '
                             "does in the node; SGBM's confidence is 1 where it matched, 0 "
                             'where filled')
    parser.add_argument('--per-pair', action='store_true',
                        help="also show (and write to --json) each pair's EPE and bad-3")
    parser.add_argument('--json', type=Path, default=None, help='also write the scores as JSON')
    parser.add_argument('--picture', type=Path, default=None, metavar='PNG',
                        help='also write the first pair: left image, each method and the '
                             'ground truth, coloured on one scale')


def _finite(metrics: dict[str, float]) -> dict[str, float | None]:
    """Metrics for JSON, which has no NaN: undefined ones are null."""
    return {k: (v if math.isfinite(v) else None) for k, v in metrics.items()}


def _score_json(score: MethodScore, *, per_pair: bool = False) -> dict[str, Any]:
    out: dict[str, Any] = {'method': score.method, **score.metrics,
                           'ms_per_pair': score.ms_per_pair}
    if score.ranges:
        out['ranges'] = ranges_json(score.ranges)
    if score.regions:
        out['regions'] = [{'name': r.name, 'pixels': r.pixels, **_finite(r.metrics)}
                          for r in score.regions]
    if score.confidence:
        out['confidence'] = [{'threshold': c.threshold, 'pixels': c.pixels,
                              'density': c.density if math.isfinite(c.density) else None,
                              **_finite(c.metrics)}
                             for c in score.confidence]
    if per_pair:
        out['pairs'] = [{'name': p.name, 'pixels': p.pixels, **_finite(p.metrics)}
                        for p in score.pairs]
    return out


def run(args: argparse.Namespace) -> int:
    wanted = [m.strip() for m in str(args.methods).split(',') if m.strip()]
    unknown = sorted(set(wanted) - {'network', 'sgbm'})
    if unknown or not wanted:
        raise InputError(f'--methods: expected network and/or sgbm, got {args.methods!r}')
    if args.pairs < 1:
        raise InputError(f'--pairs must be >= 1, got {args.pairs}')
    pairs = load_dataset(args.dataset, pairs=args.pairs, size=args.size,
                         max_disparity_px=args.max_disparity)
    methods: dict[str, Method] = {}
    label = args.model
    if 'network' in wanted:
        from acv_core.fusion import METADATA_KEY as FUSION_METADATA_KEY
        from acv_core.session import StereoMatcher

        matcher = StereoMatcher(args.model, weights=args.weights, device=args.device,
                                precision=args.precision, max_disparity_px=args.max_disparity,
                                threads=args.threads, sgbm_fusion=not args.no_sgbm_fusion)
        if matcher.metadata is not None:
            fusion_off = (args.no_sgbm_fusion
                          and FUSION_METADATA_KEY in matcher.metadata.extra)
            label = (f'{args.model} ({matcher.metadata.version}'
                     f'{", without SGBM fusion" if fusion_off else ""})')

        def network(pair: EvalPair) -> Prediction:
            result = matcher.match(pair.left, pair.right)
            return Prediction(result.disparity, result.confidence)

        methods[label] = network
    if 'sgbm' in wanted:
        def sgbm(pair: EvalPair) -> Prediction:
            disparity, matched = sgbm_disparity(pair.left, pair.right,
                                                max_disparity_px=args.max_disparity)
            return Prediction(disparity, matched.astype(np.float32))

        methods['OpenCV SGBM (3-way, filled)'] = sgbm
    first: dict[str, npt.NDArray[np.float32]] = {}

    def remembered(name: str, method: Method) -> Method:
        def call(pair: EvalPair) -> npt.NDArray[np.float32] | Prediction:
            out = method(pair)
            if pair is pairs[0]:
                disparity = out.disparity if isinstance(out, Prediction) else out
                first[name] = np.asarray(disparity, dtype=np.float32)
            return out
        return call

    scores = evaluate(pairs, {name: remembered(name, m) for name, m in methods.items()},
                      range_edges=args.ranges, confidence_thresholds=args.confidence,
                      regions=args.regions)
    if args.picture is not None:
        picture = comparison_picture(pairs[0], {name.split(' (')[0]: first[name]
                                                for name in methods})
        args.picture.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(args.picture), picture):
            raise InputError(f'{args.picture}: cannot write the picture (use .png or .jpg)')
    h, w = pairs[0].disparity.shape
    title = (f'dataset: {args.dataset} ({len(pairs)} pair{"s" if len(pairs) > 1 else ""}, '
             f'first {h}x{w}), max disparity {args.max_disparity} px, '
             f'{scores[0].pixels} scored pixels')
    print(format_table(scores, title=title))
    if args.ranges:
        print()
        print(format_range_table(scores))
    if args.regions:
        print()
        print(format_region_table(scores))
    if args.confidence:
        print()
        print(format_confidence_table(scores))
    if args.per_pair:
        print()
        print(format_pair_table(scores))
    if args.json is not None:
        args.json.write_text(json.dumps({
            'dataset': str(args.dataset), 'pairs': len(pairs),
            'scores': [_score_json(s, per_pair=args.per_pair) for s in scores]},
            indent=2) + '\n')
    return 0
