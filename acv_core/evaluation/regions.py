"""Regions of the ground truth: out of frame, occluded, depth edges, textured and flat."""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

from acv_core.evaluation.metrics import valid_mask
from acv_core.inference.sgbm import as_uint8
from acv_core.types import Image

__all__ = [
    'REGION_NAMES',
    'depth_edges',
    'region_labels',
]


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
