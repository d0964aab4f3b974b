"""Fitting the SGBM fusion (:mod:`acv_core.inference.fusion`): the pixels of a pair the choice
considers, with both methods' errors, and the logistic regression fitted on them.

``acv-stereo train-fusion`` (:mod:`acv_core.cli.train_fusion`) runs the weights on synthetic
scenes, fits the choice and writes it into the weights' metadata.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F

from acv_core.errors import InputError
from acv_core.inference.fusion import _WEIGHT_CAP_PX, FEATURE_NAMES, MIN_GAP_PX, SgbmFusion, _Sgbm
from acv_core.types import FloatImage

__all__ = [
    'PHOTOGRAPHIC_SEED_OFFSET',
    'VERSION_SUFFIX',
    'FusionSample',
    'fit_fusion',
    'fusion_sample',
]


@dataclass(frozen=True)
class FusionSample:
    """What :func:`fit_fusion` learns from, for the pixels of a pair that it considers: their
    features, and how far the network's and SGBM's disparities are from the truth (px)."""

    features: FloatImage
    network_error: FloatImage
    sgbm_error: FloatImage


def fusion_sample(left: npt.NDArray[Any], right: npt.NDArray[Any], disparity: FloatImage,
                  confidence: FloatImage, truth: FloatImage, *,
                  max_disparity_px: int) -> FusionSample:
    """The pixels of one pair with ground truth that the choice considers (SGBM matched,
    :data:`MIN_GAP_PX` or more from the network) and whose truth is valid."""
    from acv_core.evaluation.metrics import valid_mask

    sgbm = _Sgbm.of(left, right, disparity, max_disparity_px, MIN_GAP_PX)
    chosen = sgbm.considered & valid_mask(truth)
    return FusionSample(sgbm.features(disparity, confidence)[chosen],
                        np.abs(disparity - truth)[chosen].astype(np.float32),
                        np.abs(sgbm.disparity - truth)[chosen].astype(np.float32))


def fit_fusion(samples: Sequence[FusionSample], *, iterations: int = 200) -> SgbmFusion:
    """Fit the choice: a logistic regression telling whether SGBM's disparity is the closer,
    each pixel weighted by how much closer (px, at most 32), by L-BFGS from zero weights on
    standardised features (samples from :func:`fusion_sample`, so its gap is
    :data:`MIN_GAP_PX`). Deterministic for the same samples."""
    features = np.concatenate([s.features for s in samples]) if samples else np.zeros((0,))
    if features.ndim != 2 or len(features) < 2 * len(FEATURE_NAMES):
        raise InputError(f'too few pixels to fit the fusion on: {len(features)} (the scenes '
                         'give too few where SGBM matched and differs from the network)')
    x = torch.from_numpy(features.astype(np.float32))
    sgbm_error = torch.from_numpy(np.concatenate([s.sgbm_error for s in samples]))
    network_error = torch.from_numpy(np.concatenate([s.network_error for s in samples]))
    target = (sgbm_error < network_error).float()
    weight = (sgbm_error - network_error).abs().clamp_max(_WEIGHT_CAP_PX)
    mean = x.mean(0)
    scale = x.std(0).clamp_min(1e-6)
    x = (x - mean) / scale
    w = torch.zeros(x.shape[1], requires_grad=True)
    b = torch.zeros(1, requires_grad=True)
    optimizer = torch.optim.LBFGS([w, b], max_iter=iterations, line_search_fn='strong_wolfe')

    def closure() -> torch.Tensor:
        optimizer.zero_grad()
        loss = F.binary_cross_entropy_with_logits(x @ w + b, target, weight=weight)
        loss.backward()  # type: ignore[no-untyped-call]
        return loss

    optimizer.step(closure)  # type: ignore[no-untyped-call]
    return SgbmFusion(tuple(float(v) for v in w.detach()), float(b.detach()[0]),
                      tuple(float(v) for v in mean), tuple(float(v) for v in scale),
                      MIN_GAP_PX)


#: Added to ``--seed`` for the photograph-like scenes.
PHOTOGRAPHIC_SEED_OFFSET = 1_000_000
#: Appended to the version of the weights the fusion is fitted for.
VERSION_SUFFIX = '+sgbm-fusion'
