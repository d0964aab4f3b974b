"""OpenCV semi-global block matching (3-way mode), the classical baseline and the SGBM
fusion's second opinion, with its holes filled from row neighbours the way the KITTI
development kit does (each gap takes the smaller, i.e. farther, of the two nearest valid
disparities on its row).
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from acv_core.errors import InputError
from acv_core.types import FloatImage, Image

__all__ = [
    'as_uint8',
    'fill_row_holes',
    'sgbm_disparity',
]


#: SGBM settings: OpenCV's recommended penalties; a 3x3 block scored best on both the
#: training-distribution scenes and the Motorcycle pair among 3, 5, 7 and 9.
SGBM_BLOCK_SIZE = 3
SGBM_UNIQUENESS = 10
SGBM_SPECKLE_WINDOW = 100
SGBM_SPECKLE_RANGE = 2
SGBM_DISP12_MAX_DIFF = 1
SGBM_PREFILTER_CAP = 63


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
    """An image of any dtype :class:`~acv_core.inference.session.StereoMatcher` takes (uint8,
    uint16,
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
                   block_size: int = SGBM_BLOCK_SIZE,
                   input_scale: float = 1.0) -> tuple[FloatImage, npt.NDArray[np.bool_]]:
    """OpenCV semi-global block matching (3-way mode) with holes filled from row neighbours.

    Returns the dense disparity (input pixels) and the mask of pixels SGBM itself judged
    valid (before filling). ``input_scale`` other than 1 matches copies of the views resized
    by that factor (bicubic; area averaging when shrinking) over ``max_disparity_px`` times
    it, and resizes both results back (the disparity bilinearly, divided by the factor the
    width changed by; the mask by nearest neighbour), as the network's ``input_scale`` does.
    """
    if not (math.isfinite(input_scale) and input_scale > 0.0):
        raise InputError(f'input_scale must be a positive number: got {input_scale!r}')
    height, width = left.shape[:2]
    size = (max(1, round(width * input_scale)), max(1, round(height * input_scale)))
    if size == (width, height):
        return _sgbm(left, right, max_disparity_px, block_size)
    interpolation = cv2.INTER_AREA if input_scale < 1.0 else cv2.INTER_CUBIC
    ratio = size[0] / width
    disparity, valid = _sgbm(cv2.resize(as_uint8(left), size, interpolation=interpolation),
                             cv2.resize(as_uint8(right), size, interpolation=interpolation),
                             max(1, math.ceil(max_disparity_px * ratio)), block_size)
    back = cv2.resize(disparity, (width, height), interpolation=cv2.INTER_LINEAR) / ratio
    valid = cv2.resize(valid.astype(np.uint8), (width, height),
                       interpolation=cv2.INTER_NEAREST) > 0
    return back.astype(np.float32), valid


def _sgbm(left: Image, right: Image, max_disparity_px: int,
          block_size: int) -> tuple[FloatImage, npt.NDArray[np.bool_]]:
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
