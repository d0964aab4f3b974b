"""Regression and confidence: upsampling of the aggregated logits, soft-argmin regression
(over the whole range or near the distribution's peak) and the per-pixel confidence, and
the eval-mode output of both networks (:class:`DisparityPrediction`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from acv_core.errors import InputError
from acv_core.nets.layers import Triple
from acv_core.nets.volumes import exporting

__all__ = [
    'DisparityPrediction',
    'binned_confidence',
    'peak_disparity',
    'regress_disparity',
    'upsample_disparity',
    'upsample_logits',
    'upsample_map',
    'window_mass',
]

class DisparityPrediction(NamedTuple):
    """Eval-mode output of both networks, at the (padded) input resolution."""

    disparity: Tensor
    """(B, H, W) disparity in input pixels."""
    confidence: Tensor
    """(B, H, W) in [0, 1], see :func:`binned_confidence` / :func:`window_mass`."""


# --------------------------------------------------------------------------------------
# Regression and confidence


def upsample_logits(logits: Tensor, size: Triple) -> Tensor:
    """Trilinear upsampling of (B, 1, D, H, W) logits to ``size`` = (D', H', W').

    align_corners=False, as the official code (which calls the deprecated ``upsample`` alias
    without the argument). Runs in float32; returns (B, D', H', W').
    """
    logits = logits.float()
    if exporting():
        return _upsample_separably(logits, size)
    upsampled = F.interpolate(logits, size=size, mode='trilinear', align_corners=False)
    return upsampled.squeeze(1)


def _upsample_separably(logits: Tensor, size: Triple) -> Tensor:
    """:func:`upsample_logits`' export form: the same trilinear weights (float rounding
    aside) as a linear interpolation along the disparities, then a bilinear one of the
    planes; the runtimes' 4D interpolation is about 2.7x faster than their 5D one (OpenVINO,
    (48, 96, 312) to (96, 192, 624): 33 against 88 ms on 2 cores)."""
    batch, _one, depth, height, width = logits.shape
    bins, rows, columns = size
    along = F.interpolate(logits.reshape(batch, 1, depth, height * width),
                          size=(bins, height * width), mode='bilinear', align_corners=False)
    return F.interpolate(along.reshape(batch, bins, height, width), size=(rows, columns),
                         mode='bilinear', align_corners=False)


def regress_disparity(logits: Tensor, values: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Soft-argmin: softmax over axis 1 of (B, D, H, W) logits, expectation of the values.

    Args:
        values: per-bin disparities broadcastable to the logits; None means 0..D-1.
    Returns:
        (disparity (B, H, W), probabilities (B, D, H, W)).
    """
    prob = F.softmax(logits, dim=1)
    if values is None:
        bins = logits.shape[1]
        values = torch.arange(0, bins, dtype=prob.dtype, device=prob.device).view(1, bins, 1, 1)
    return torch.sum(prob * values, 1), prob


def _bins_near(prob: Tensor, center: Tensor, radius: float) -> tuple[Tensor, Tensor, Tensor]:
    """The bins of a (B, D, H, W) distribution around a (B, H, W) centre that can lie within
    ``radius`` of it: (their probabilities, their signed distance k - c, inside 0..D-1), each
    (B, K, H, W). Only these K bins are gathered, not the whole distribution."""
    bins = prob.shape[1]
    reach = math.ceil(radius) + 1
    offsets = torch.arange(-reach, reach + 1, device=prob.device).view(1, -1, 1, 1)
    index = center.detach().floor().long().unsqueeze(1) + offsets
    inside = (index >= 0) & (index < bins)
    mass = torch.gather(prob, 1, index.clamp(0, bins - 1))
    return mass, index.to(prob.dtype) - center.unsqueeze(1), inside


def peak_disparity(prob: Tensor, radius: int) -> Tensor:
    """Soft-argmin about the peak: the expectation of a (B, D, H, W) distribution over
    integer bins 0..D-1 within ``radius`` bins of its most probable bin, renormalised.

    Where the distribution has one mode this is the soft-argmin. Where it has several (a
    repetitive or faint texture matches at more than one disparity) the soft-argmin falls
    between them, on no surface, while this stays on the most probable one. Only the bins
    of the window (and one beyond each end) are gathered; no gradient flows through the
    choice of the peak.

    Returns:
        (B, H, W) in bins.
    """
    if radius < 0:
        raise InputError(f'peak radius must be >= 0 bins, got {radius}')
    peak = prob.detach().argmax(1).to(prob.dtype)
    mass, distance, inside = _bins_near(prob, peak, radius)
    weight = mass * (inside & (distance.abs() <= radius))
    # The window holds the peak, whose probability is at least 1/D: the sum is positive.
    return (weight * (peak.unsqueeze(1) + distance)).sum(1) / weight.sum(1)


def binned_confidence(prob: Tensor, disparity: Tensor, radius: float) -> Tensor:
    """Confidence from a distribution over integer disparity bins 0..D-1.

    ``sum_k P[k] * max(0, 1 - |k - d| / radius)``: the probability mass near the estimate,
    weighted by a triangle of half-width ``radius`` (in bins). It is 1 when all the mass
    sits at the estimate and falls towards 0 for flat or multi-modal distributions. Only
    the bins inside the triangle are gathered.

    Args:
        prob: (B, D, H, W), sums to 1 over D.
        disparity: (B, H, W) estimate in bins.
    Returns:
        (B, H, W) in [0, 1].
    """
    mass, distance, inside = _bins_near(prob, disparity, radius)
    weight = (1.0 - distance.abs() / radius).clamp(min=0)
    return (mass * weight * inside).sum(1).clamp(0.0, 1.0)


def window_mass(prob: Tensor, center: Tensor, radius: float) -> Tensor:
    """Probability mass of a distribution over integer bins 0..D-1 within ``radius`` bins
    of ``center``: ``sum_{|k - c| <= radius} P[k]``. Only the bins of the window are gathered.

    Args:
        prob: (B, D, H, W), sums to 1 over D.
        center: (B, H, W) in bins.
    Returns:
        (B, H, W) in [0, 1].
    """
    mass, distance, inside = _bins_near(prob, center.detach(), radius)
    return (mass * (inside & (distance.abs() <= radius))).sum(1).clamp(0.0, 1.0)


def upsample_disparity(disparity: Tensor, size: tuple[int, int]) -> Tensor:
    """Bilinear upsampling of a (B, h, w) disparity map to ``size``, rescaled with width.

    align_corners=False; values are multiplied by ``size[1] / w`` (2 for 1/2 -> 1).
    """
    scale = size[1] / disparity.shape[-1]
    upsampled = F.interpolate(
        disparity.unsqueeze(1), size=size, mode='bilinear', align_corners=False
    )
    return upsampled.squeeze(1) * scale


def upsample_map(values: Tensor, size: tuple[int, int]) -> Tensor:
    """Bilinear upsampling of a (B, h, w) map (for example a confidence) without rescaling."""
    upsampled = F.interpolate(values.unsqueeze(1), size=size, mode='bilinear', align_corners=False)
    return upsampled.squeeze(1)
