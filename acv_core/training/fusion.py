"""Fitting the SGBM fusion (:mod:`acv_core.inference.fusion`): the pixels of a pair where SGBM
matched, with both methods' errors, and the two logistic regressions fitted on them (the far
choice where the two differ by :data:`~acv_core.inference.fusion.MIN_GAP_PX` or more, the near
blend where they differ by less).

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
from acv_core.inference.fusion import (
    _WEIGHT_CAP_PX,
    FEATURE_NAMES,
    MIN_GAP_PX,
    LogisticChoice,
    SgbmFusion,
    _Sgbm,
)
from acv_core.types import FloatImage

__all__ = [
    'PHOTOGRAPHIC_SEED_OFFSET',
    'FusionSample',
    'fit_fusion',
    'fusion_sample',
]


@dataclass(frozen=True)
class FusionSample:
    """What :func:`fit_fusion` learns from, for the pixels of a pair where SGBM matched: their
    features, how far the network's and SGBM's disparities are from the truth (px), and which
    of them are near pixels (the two within :data:`MIN_GAP_PX`; None: none of them)."""

    features: FloatImage
    network_error: FloatImage
    sgbm_error: FloatImage
    near: npt.NDArray[np.bool_] | None = None

    def part(self, near: bool) -> tuple[FloatImage, FloatImage, FloatImage]:
        """(features, network_error, sgbm_error) of the near or of the far pixels."""
        chosen = (np.zeros(len(self.features), dtype=bool) if self.near is None
                  else np.asarray(self.near, dtype=bool))
        if not near:
            chosen = ~chosen
        return self.features[chosen], self.network_error[chosen], self.sgbm_error[chosen]


def fusion_sample(left: npt.NDArray[Any], right: npt.NDArray[Any], disparity: FloatImage,
                  confidence: FloatImage, truth: FloatImage, *,
                  max_disparity_px: int) -> FusionSample:
    """The pixels of one pair with ground truth where SGBM matched; those within
    :data:`MIN_GAP_PX` of the network are marked near."""
    from acv_core.evaluation.metrics import valid_mask

    sgbm = _Sgbm.of(left, right, disparity, max_disparity_px, MIN_GAP_PX)
    chosen = sgbm.matched & valid_mask(truth)
    return FusionSample(sgbm.features(disparity, confidence)[chosen],
                        np.abs(disparity - truth)[chosen].astype(np.float32),
                        np.abs(sgbm.disparity - truth)[chosen].astype(np.float32),
                        ~sgbm.considered[chosen])


def _fit_logistic(features: FloatImage, network_error: FloatImage, sgbm_error: FloatImage,
                  iterations: int) -> LogisticChoice:
    """A logistic regression telling whether SGBM's disparity is the closer, each pixel
    weighted by how much closer (px, at most 32), by L-BFGS from zero weights on standardised
    features."""
    x = torch.from_numpy(features.astype(np.float32))
    sgbm_t = torch.from_numpy(sgbm_error.astype(np.float32))
    network_t = torch.from_numpy(network_error.astype(np.float32))
    target = (sgbm_t < network_t).float()
    weight = (sgbm_t - network_t).abs().clamp_max(_WEIGHT_CAP_PX)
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
    return LogisticChoice(tuple(float(v) for v in w.detach()), float(b.detach()[0]),
                          tuple(float(v) for v in mean), tuple(float(v) for v in scale))


def _joined(samples: Sequence[FusionSample], near: bool
            ) -> tuple[FloatImage, FloatImage, FloatImage]:
    parts = [s.part(near) for s in samples]
    if not parts:
        empty = np.zeros((0,), np.float32)
        return np.zeros((0, len(FEATURE_NAMES)), np.float32), empty, empty
    return (np.concatenate([part[0] for part in parts]),
            np.concatenate([part[1] for part in parts]),
            np.concatenate([part[2] for part in parts]))


def fit_fusion(samples: Sequence[FusionSample], *, iterations: int = 200) -> SgbmFusion:
    """Fit the far choice on the far pixels of ``samples`` (from :func:`fusion_sample`, so its
    gap is :data:`MIN_GAP_PX`) and the near blend on the near ones (none when the samples
    have too few of them). Deterministic for the same samples."""
    minimum = 2 * len(FEATURE_NAMES)
    far = _joined(samples, near=False)
    if len(far[0]) < minimum:
        raise InputError(f'too few pixels to fit the fusion on: {len(far[0])} (the scenes '
                         'give too few where SGBM matched and differs from the network)')
    choice = _fit_logistic(*far, iterations)
    near = _joined(samples, near=True)
    blend = _fit_logistic(*near, iterations) if len(near[0]) >= minimum else None
    return SgbmFusion(choice.weight, choice.bias, choice.mean, choice.scale, MIN_GAP_PX, blend,
                      FEATURE_NAMES)


#: Added to ``--seed`` for the photograph-like scenes.
PHOTOGRAPHIC_SEED_OFFSET = 1_000_000
