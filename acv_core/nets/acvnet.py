"""ACVNet (Xu et al., "Attention Concatenation Volume for Accurate and Efficient Stereo
Matching", CVPR 2022), compatible with the official checkpoints.

Module names, registration order and parameter shapes equal the official model's, so
``state_dict()`` has exactly the 561 entries of an official checkpoint (after removing the
``module.`` prefix DataParallel adds), and the same weights give the same outputs. The
behaviour follows the official code, including its quirks:

* left and right images go through separate trunk and ``concatconv`` calls (train-mode
  batch statistics are per image);
* group-wise correlation is the mean over 8 channels, zero for x < d; the concatenation
  volume never zeroes its left half;
* the full 40-group ``patch`` conv runs before the 8/16/16 dilated ``patch_l1..l3``;
* the hourglass attention pads H and W of its bottleneck at the bottom/right and masks
  padded tokens only when both are padded (one-sided padding, e.g. KITTI's 384x1248,
  leaves the padded tokens unmasked);
* the attention filter is ``softmax_d(A) * V_cat``; every prediction upsamples its logits
  trilinearly (align_corners=False) to (max disparity, H, W) before the softmax and the
  soft-argmin.

Deviations (none change the disparity): the maximum disparity is a forward argument; the
eval output also carries a confidence, ``sum_k P[k] * max(0, 1 - |k - d| / 3)`` over the
final distribution (the probability mass within 3 px of the estimate, triangle-weighted);
the train output is a :class:`ACVNetTrainOutput` with None for what a stage skips instead of
lists of varying length; the flags are named ``attention_only`` (official
``attn_weights_only``) and ``freeze_attention`` (``freeze_attn_weights``).

Input limits: H and W multiples of 16, maximum disparity a multiple of 64.
"""

from __future__ import annotations

import contextlib
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.profiler import record_function

from acv_core.nets.base import StereoNetwork
from acv_core.nets.heads import (
    DisparityPrediction,
    binned_confidence,
    regress_disparity,
    upsample_logits,
)
from acv_core.nets.layers import (
    NUM_GROUPS,
    FeatureTrunk,
    Hourglass3d,
    classifier_head,
    conv_bn_2d,
    conv_pair_3d,
    init_weights,
)
from acv_core.nets.volumes import concat_volume

__all__ = [
    'LOSS_WEIGHTS',
    'ACVNet',
    'ACVNetTrainOutput',
    'acvnet',
]

#: Loss weight of each :class:`ACVNetTrainOutput` field (paper: 0.5 / 0.5 / 0.7 / 1.0).
LOSS_WEIGHTS: dict[str, float] = {'d_att': 0.5, 'd0': 0.5, 'd1': 0.7, 'd2': 1.0}

VOLUME_SCALE = 4
#: Half-width of the confidence triangle, in input pixels.
CONFIDENCE_RADIUS_PX = 3.0


class ACVNetTrainOutput(NamedTuple):
    """Train-mode predictions, (B, H, W) input pixels; None for what a stage skips.

    Both flags off: all four. ``attention_only``: d_att only. ``freeze_attention``:
    d0, d1, d2.
    """

    d_att: Tensor | None
    d0: Tensor | None
    d1: Tensor | None
    d2: Tensor | None


class ACVNet(StereoNetwork):
    """The full ACVNet; see the module docstring.

    ``forward(left, right, *, max_disparity_px=None)`` takes normalised (B, 3, H, W) images
    with H, W multiples of 16. Eval returns a :class:`DisparityPrediction` of d2 (d_att with
    ``attention_only``), train mode an :class:`ACVNetTrainOutput`.
    """

    variant = 'acvnet'
    stride = 16
    frozen_modules = ('feature_extraction', *StereoNetwork.patch_modules,
                      'dres1_att_', 'dres2_att_', 'classif_att_')
    disparity_step = 64

    def __init__(
        self,
        *,
        max_disparity_px: int = 192,
        layer_blocks: tuple[int, int, int, int] = (3, 16, 3, 3),
        concat_channels: int = 32,
        aggregation_channels: int = 32,
        attention_window: tuple[int, int, int] = (4, 4, 4),
        attention_only: bool = False,
        freeze_attention: bool = False,
    ) -> None:
        super().__init__(
            max_disparity_px=max_disparity_px,
            attention_only=attention_only,
            freeze_attention=freeze_attention,
        )
        width = aggregation_channels
        self.feature_extraction = FeatureTrunk(layer_blocks=layer_blocks, layer3_stride=1)
        self.concatconv = nn.Sequential(
            conv_bn_2d(320, 128),
            nn.ReLU(inplace=True),
            nn.Conv2d(128, concat_channels, kernel_size=1, padding=0, stride=1, bias=False),
        )
        self.add_patch_matching()

        def hourglass() -> Hourglass3d:
            return Hourglass3d(width, stride=(2, 2, 2), window=attention_window)

        self.dres1_att_ = conv_pair_3d(NUM_GROUPS, width, final_relu=False)
        self.dres2_att_ = hourglass()
        self.classif_att_ = classifier_head(width)

        self.dres0 = conv_pair_3d(2 * concat_channels, width, final_relu=True)
        self.dres1 = conv_pair_3d(width, width, final_relu=False)
        self.dres2 = hourglass()
        self.dres3 = hourglass()
        self.classif0 = classifier_head(width)
        self.classif1 = classifier_head(width)
        self.classif2 = classifier_head(width)
        init_weights(self)

    def forward(
        self, left: Tensor, right: Tensor, *, max_disparity_px: int | None = None
    ) -> DisparityPrediction | ACVNetTrainOutput:
        max_disp = self.check_inputs(left, right, max_disparity_px)
        full_size = (max_disp, left.shape[-2], left.shape[-1])
        bins = max_disp // VOLUME_SCALE
        frozen = torch.no_grad() if self.freeze_attention else contextlib.nullcontext()
        with frozen:
            features_left, features_right, patch_volume = self.match_features(left, right, bins)
            with record_function('attention'):
                cost_attention = self.dres2_att_(self.dres1_att_(patch_volume))
                attention_logits = self.classif_att_(cost_attention)  # (B, 1, D/4, H/4, W/4)

        def predict(logits: Tensor) -> tuple[Tensor, Tensor]:
            return regress_disparity(upsample_logits(logits, full_size))

        if self.attention_only:
            with record_function('regression'):
                d_att, prob = predict(attention_logits)
                if self.training:
                    return ACVNetTrainOutput(d_att=d_att, d0=None, d1=None, d2=None)
                confidence = binned_confidence(prob, d_att, CONFIDENCE_RADIUS_PX)
                return DisparityPrediction(d_att, confidence)

        with record_function('features'):
            concat_left = self.concatconv(features_left.correlation)
            concat_right = self.concatconv(features_right.correlation)
        with record_function('cost_volumes'):
            volume = concat_volume(concat_left, concat_right, bins)
            volume = F.softmax(attention_logits, dim=2) * volume
        with record_function('aggregation'):
            cost0 = self.dres0(volume)
            cost0 = self.dres1(cost0) + cost0
            out1 = self.dres2(cost0)
            out2 = self.dres3(out1)
            logits2 = self.classif2(out2)
            if self.training:
                logits0 = self.classif0(cost0)
                logits1 = self.classif1(out1)

        with record_function('regression'):
            d2, prob2 = predict(logits2)
            if not self.training:
                confidence = binned_confidence(prob2, d2, CONFIDENCE_RADIUS_PX)
                return DisparityPrediction(d2, confidence)
            d_att_train = None if self.freeze_attention else predict(attention_logits)[0]
            d0 = predict(logits0)[0]
            d1 = predict(logits1)[0]
            return ACVNetTrainOutput(d_att=d_att_train, d0=d0, d1=d1, d2=d2)


def acvnet(
    *,
    max_disparity_px: int = 192,
    attention_only: bool = False,
    freeze_attention: bool = False,
) -> ACVNet:
    """ACVNet with the official hyperparameters spelled out."""
    return ACVNet(
        max_disparity_px=max_disparity_px,
        layer_blocks=(3, 16, 3, 3),
        concat_channels=32,
        aggregation_channels=32,
        attention_window=(4, 4, 4),
        attention_only=attention_only,
        freeze_attention=freeze_attention,
    )
