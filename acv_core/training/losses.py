"""Training losses: the paper's smooth-L1 over the pixels with ``0 < gt < max_disparity``,
weighted per output and stage, and the optional two-hot cross-entropy on the attention
distribution (not in the paper).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from acv_core.errors import InputError
from acv_core.training.config import STAGE_FLAGS, STAGE_KINDS

__all__ = [
    'stage_loss_weights',
    'stereo_loss',
]

def stage_loss_weights(variant: str, kind: str, attention_ce: float = 0.0) -> dict[str, float]:
    """Loss weight of each training output in a stage (paper and official schedule).

    ``attention_ce`` > 0 adds :func:`attention_cross_entropy` (key ``attention_logits``)
    with that weight in the stages that train the attention branch.
    """
    from acv_core.nets.builder import ATTENTION_ONLY_LOSS_WEIGHTS, LOSS_WEIGHTS

    if kind not in STAGE_FLAGS:
        raise InputError(f'unknown stage {kind!r}; expected one of {STAGE_KINDS}')
    if kind == 'attention':
        full = dict(ATTENTION_ONLY_LOSS_WEIGHTS)
    else:
        full = dict(LOSS_WEIGHTS[variant])
    if kind == 'refine':
        full.pop('d_att')
    elif attention_ce > 0:
        full['attention_logits'] = attention_ce
    return full


def attention_cross_entropy(logits: Tensor, gt: Tensor, max_disparity_px: float) -> Tensor:
    """Cross-entropy of the attention distribution against a two-hot target.

    ``logits`` (B, D', H', W') over the disparity bins 0..D'-1 of a 1/s-resolution grid
    (s = H / H'); ``gt`` (B, H, W) in input pixels. Each grid cell takes the ground truth of
    its top-left input pixel, divided by s; its target puts 1 - f on bin floor(g) and f on
    the next (g = floor(g) + f), a distribution whose expectation is g, so it sharpens what
    soft-argmin regresses without biasing it. Mean over the cells with
    ``0 < gt < max_disparity_px`` and g < D' - 1; 0 (with a gradient path) when none is.
    """
    scale = gt.shape[-2] // logits.shape[-2]
    cells = gt[:, ::scale, ::scale][:, :logits.shape[-2], :logits.shape[-1]]
    target = cells / scale
    mask = (torch.isfinite(cells) & (cells > 0) & (cells < max_disparity_px)
            & (target < logits.shape[1] - 1))
    log_prob = F.log_softmax(logits.float(), dim=1)
    if not bool(mask.any()):
        return 0.0 * log_prob.sum()
    target = torch.where(mask, target, torch.zeros_like(target))  # no NaN / inf indices
    low = target.floor().long()
    frac = (target - low).unsqueeze(1)
    picked = torch.cat([log_prob.gather(1, low.unsqueeze(1)),
                        log_prob.gather(1, (low + 1).unsqueeze(1))],
                       dim=1)  # (B, 2, H', W')
    nll = -((1 - frac) * picked[:, :1] + frac * picked[:, 1:]).squeeze(1)
    return nll[mask].mean()


def _masked_smooth_l1(pred: Tensor, gt: Tensor, mask: Tensor, per_sample: bool) -> Tensor:
    """Smooth-L1 over the ``mask`` pixels: their mean, or with ``per_sample`` the mean over
    the samples that have any of each sample's mean."""
    if not per_sample:
        return F.smooth_l1_loss(pred[mask], gt[mask], reduction='mean', beta=1.0)
    safe_gt = torch.where(mask, gt, pred.detach())  # no NaN / inf where unknown
    each = F.smooth_l1_loss(pred, safe_gt, reduction='none', beta=1.0) * mask
    counts = mask.flatten(1).sum(1)
    has = counts > 0
    return (each.flatten(1).sum(1)[has] / counts[has]).mean()


def stereo_loss(output: Any, gt: Tensor, weights: Mapping[str, float], max_disparity_px: float,
                *, d_span_px: float = 0.0,
                per_sample: bool = False) -> tuple[Tensor, dict[str, float]]:
    """Weighted Smooth-L1 (beta 1, mean) over pixels with ``0 < gt < max_disparity_px``
    (finite): unknown ground truth (0, inf or nan: sparse LiDAR, holes) never counts.

    ``per_sample`` averages each sample's pixels first, then the samples with any, so that
    a sample with sparse ground truth (KITTI: about a fifth of the pixels) weighs as much as
    a dense synthetic one in a mixed batch; otherwise every valid pixel of the batch weighs
    the same (the paper's mean).

    ``d_span_px`` > 0 restricts d's term to the pixels whose truth lies within that many
    pixels of the refinement's centre (the output's ``d_att_peak``): where the attention
    branch is further off, no hypothesis is near the truth and d's gradient only pushes
    the refinement towards the edge of its span. d's loss and EPE parts are then over
    those pixels, and ``d_span_share`` is their share of the valid pixels.

    Returns the loss and, per output, its unweighted loss and EPE on those pixels.
    """
    valid = torch.isfinite(gt) & (gt > 0) & (gt < max_disparity_px)
    total = gt.new_zeros(())
    parts: dict[str, float] = {}
    for name, weight in weights.items():
        pred = getattr(output, name, None)
        if pred is None:
            raise InputError(f'the network gave no {name!r} in this stage')
        if name == 'attention_logits':
            ce = attention_cross_entropy(pred, gt, max_disparity_px)
            total = total + weight * ce
            parts['loss_attention_ce'] = float(ce.detach())
            continue
        pred = pred.float()
        mask = valid
        if name == 'd' and d_span_px > 0:
            centre = getattr(output, 'd_att_peak', None)
            if centre is None:
                raise InputError('--d-loss-span needs the refinement centre (d_att_peak) in '
                                 'the train output')
            mask = valid & ((gt - centre.detach().float()).abs() <= d_span_px)
            parts['d_span_share'] = float(mask.sum()) / max(int(valid.sum()), 1)
        if not bool(mask.any()):
            total = total + 0.0 * pred.sum()
            continue
        loss = _masked_smooth_l1(pred, gt, mask, per_sample)
        total = total + weight * loss
        parts[f'loss_{name}'] = float(loss.detach())
        parts[f'epe_{name}'] = float((pred.detach()[mask] - gt[mask]).abs().mean())
    return total, parts
