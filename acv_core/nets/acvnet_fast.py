"""ACVNet-Fast: the real-time ACVNet of Xu et al., CVPR 2022 (section "ACVNet-Fast").

No official code or weights exist for this network; it is built from the paper, reusing
the ACVNet building blocks of :mod:`acv_core.nets`. What the paper states:

* the multi-level adaptive patch matching (MAPM) volume is built at 1/8 resolution and
  regularised by two 3D convolutions and an hourglass into attention weights at 1/8;
* the attention weights are upsampled to 1/2 resolution and regressed to d_att;
* h = 6 hypotheses are sampled uniformly in (d_att - h/2, d_att + h/2);
* a sparse concatenation volume and sparse attention weights are built at the hypotheses
  and multiplied into a sparse ACV of 2*Nc x 6 x H/2 x W/2;
* two 3D convolutions and one hourglass aggregate it, and the disparity is regressed;
* loss = 0.5 * SmoothL1(d_att) + 1.0 * SmoothL1(d).

Choices made where the paper is silent (rows of the specification's ACVNet-Fast table):

====  ==============================  ===================================================
 #    Detail                          Choice here, and why
====  ==============================  ===================================================
 1    trunk depth                     ACVNet's trunk (firstconv, layer1..layer4, same
                                      names) with 3/4/3/3 residual blocks instead of
                                      3/16/3/3: the paper says "fewer layers"; 4 blocks in
                                      layer2 keep the trunk at about a quarter of the
                                      run time while layer3/4 at 1/8 (row 2) enlarge the
                                      receptive field.
 2    1/8 correlation features        layer3 starts with stride 2 (its 1x1 downsample
                                      exists anyway), so layer3/layer4 run at 1/8; the
                                      layer2 output is 2x2 average-pooled; 320 channels,
                                      40 groups of 8 and MAPM split 8/16/16 as in ACVNet.
 3    1/2 features                    layer1 output through ``concatconv``: conv-BN-ReLU
                                      3x3 (32 -> 32) then a 1x1 conv (32 -> Nc), the
                                      structure of ACVNet's concatconv.
 4    widths                          Nc = 32 (the sparse ACV has 64 channels), 3D width
                                      32: the same dres0 / head / hourglass(32) shapes as
                                      ACVNet.
 5    attention branch at 1/8         D/8 disparities; ``dres1_att`` (40 -> 32 -> 32, no
                                      final ReLU), ``dres2_att`` = hourglass(32) with
                                      stride 2 (D/8 -> D/32) and attention window (2, 4, 4),
                                      ``classif_att`` head -> logits (B, 1, D/8, H/8, W/8).
                                      The window covers the same 64-pixel disparity extent
                                      as ACVNet's (4, 4, 4) at 1/4.
 6    attention to 1/2                trilinear upsampling of the logits to (D/2, H/2, W/2),
                                      align_corners=False, softmax over disparity, soft-
                                      argmin: d_att in half-resolution pixels, which the
                                      loss trains. The estimate the rest uses (and
                                      inference outputs for d_att) is the soft-argmin
                                      within 4 bins (8 input px) of the distribution's
                                      peak (``peak_radius``, :func:`~acv_core.nets.heads.
                                      peak_disparity`): where the attention has several
                                      modes, on repetitive or faint texture, the full
                                      soft-argmin falls between them, on no surface.
                                      With the shipped weights it lowered synthetic-val
                                      bad-3 from 34.64 to 32.44 % (radius 2, 8, 16: 33.31,
                                      32.86, 33.92 %), on pairs 16-63 from 41.35 to
                                      38.95 % (radius 3, 6: 38.99, 39.20 %), and
                                      Motorcycle's from 14.9 to 14.0 %.
 7    hypotheses                      d_k = clamp(c + k - 2.5, 0, D/2 - 1), k = 0..5, about
                                      the peak estimate c of row 6: offsets +-0.5, +-1.5,
                                      +-2.5 (spacing 1 half-res px = 2 input px), strictly
                                      inside (c - 3, c + 3). c is detached: no gradient
                                      through positions.
 8    attention at the hypotheses     the upsampled logits are linearly interpolated at
                                      each d_k and a softmax over the 6 values gives the
                                      sparse attention (the specification's alternative).
                                      An earlier prototype sampled the full-range softmax
                                      without renormalising (the 6 samples then sum to
                                      anything between about 0 and 1, depending on how
                                      peaked the attention is): the sparse volume was badly
                                      scaled and the refinement never learned. Gradients
                                      flow through the sampled logits into the attention
                                      branch.
 9    sparse concatenation volume     left features repeated for every hypothesis (never
                                      zeroed), right features sampled at x - d_k by linear
                                      interpolation along x, zeros outside the image.
 10   aggregation                     ``dres0`` (64 -> 32 -> 32, both with ReLU), then
                                      ``dres1`` = hourglass(32) with stride (1, 2, 2), so
                                      the 6-deep hypothesis axis is kept, attention window
                                      (6, 4, 4) over all hypotheses, then ``classif``.
 11   regression                      softmax over the 6 logits, d = sum_k p_k * d_k.
 12   1/2 -> full resolution          bilinear x2 upsampling (align_corners=False) of the
                                      half-resolution disparity, multiplied by 2; d_att is
                                      brought to full resolution the same way.
 13   outputs, training stages        train: :class:`FastTrainOutput` (d_att, d), weights
                                      0.5 / 1.0, with the attention logits for the
                                      optional distribution loss (``acv_core.training.losses``);
                                      eval: d and its confidence. The ACVNet
                                      stages are available: ``attention_only`` (only the
                                      attention branch; train output (d_att, None), weight
                                      1.0), ``freeze_attention`` (trunk and attention
                                      branch without gradients; output (None, d)).
====  ==============================  ===================================================

Further details:

* Attention padding: the windowed attention masks padded tokens whenever H or W of the
  bottleneck is padded (the 1/8 branch pads e.g. 12x39 to 12x40 for 384x1248); the
  official one-sided-padding quirk is an ACVNet compatibility matter only.
* Left and right images go through separate trunk / concatconv calls in training, as in
  ACVNet, so batch statistics are per image; in eval mode they run as one batch (the same
  result up to float rounding, faster on CPU).
* Confidence: the mass of the full-range attention distribution P½ within the hypothesis
  span of the estimate, ``sum_{|k - d| <= 3} P½[k]`` at half resolution (3 half-res px =
  6 input px), bilinearly upsampled: how sure the attention branch is that the truth lies
  where the refinement searched. The refinement's own 6-way distribution cannot be the
  confidence: it does not see the attention branch's gross errors, which are most of the
  errors, and it is most peaked where d_att is far off, at the edge of its span.
* Full-resolution refinement (optional, not in the paper): ``full_refinement=True`` adds
  :class:`~acv_core.nets.refinement.FullResolutionRefinement` as ``refine_full``, which
  :func:`acv_core.inference.weights.load_model` builds, of the layout the weights have
  (:func:`acv_core.inference.weights.fit_full_refinement`), whenever they hold its keys (the
  shipped
  ones do). In eval it corrects the upsampled d at the input resolution from the two images;
  the confidence stays the attention mass of the network's d. Train-mode outputs are the
  network's without it: ``acv_core.training.refinement`` trains it on the frozen network.
* Without the half-resolution aggregation (``half_aggregation=False``, not in the paper):
  rows 3 and 7-11 are not built, d is the attention's peak estimate (upsampled as d_att) and
  the full-resolution refinement corrects it. On the shipped weights the aggregation moved
  d_att little (:doc:`docs/weights.md`, "What limits the weights") and costs about 45 % of
  the network's arithmetic; :func:`acv_core.inference.weights.load_model` builds a network
  without it for weights that hold none of its keys. Only the attention stage trains then.
* Input limits: H and W multiples of 32 (two stride-2 levels below 1/8), maximum
  disparity a multiple of 64 (the 1/8 hourglass bottleneck has D/32 bins, window 2).
  :func:`acv_core.nets.builder.run_network` pads images and rounds the disparity range.
* Precision: correlation, sampling, upsampling and regression run in float32 even under
  bf16 autocast (sub-pixel positions do not survive bf16).
* Initialisation as ACVNet (:func:`acv_core.nets.layers.init_weights`), except the refinement's
  last classifier convolution (``classif.2``), which starts at zero. ACVNet's fan-out rule
  gives that 32 -> 1 convolution a weight spread of sqrt(2/27) over 864 inputs: logits
  spread by several units and a 6-way softmax saturated before training (mean largest
  probability 0.75), where its gradients vanish; after 3,900 training steps it was still
  saturated (0.97) and d no better than d_att. Zeroed, the softmax starts uniform, so d
  starts exactly at the hypotheses' centre (their mean, symmetric about it) and every
  hypothesis gets a gradient. Its first step only moves ``classif.2``; the rest follows.
"""

from __future__ import annotations

import contextlib
from typing import NamedTuple

import torch
from torch import Tensor, nn
from torch.profiler import record_function

from acv_core.errors import InputError
from acv_core.nets.base import StereoNetwork
from acv_core.nets.heads import (
    DisparityPrediction,
    peak_disparity,
    regress_disparity,
    upsample_disparity,
    upsample_logits,
    upsample_map,
    window_mass,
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
from acv_core.nets.refinement import FullResolutionRefinement
from acv_core.nets.volumes import sample_along_disparity, sparse_concat_volume, uniform_hypotheses

__all__ = [
    'LOSS_WEIGHTS',
    'ACVNetFast',
    'FastTrainOutput',
    'acvnet_fast',
]

#: Loss weight of each :class:`FastTrainOutput` field (paper: lambda_att = 0.5, lambda = 1.0).
LOSS_WEIGHTS: dict[str, float] = {'d_att': 0.5, 'd': 1.0}

CORRELATION_SCALE = 8
CONCAT_SCALE = 2


class FastTrainOutput(NamedTuple):
    """Train-mode predictions, (B, H, W) input pixels; None for what a stage skips.

    ``d_att`` is the soft-argmin over the whole attention distribution, which the loss
    trains; ``d_att_peak`` is the attention branch's estimate as inference uses it (the
    hypotheses' centre, :func:`~acv_core.nets.heads.peak_disparity`), which validation scores.
    ``attention_logits`` are the attention branch's (B, D/2, H/2, W/2) logits over the
    half-resolution disparity bins 0..D/2-1 that d_att regresses, for a distribution loss.
    All three are given whenever d_att is; ``d_att_peak`` also when only d is (the
    refinement stage), for a loss on d restricted to the hypotheses' reach.
    """

    d_att: Tensor | None
    d: Tensor | None
    attention_logits: Tensor | None = None
    d_att_peak: Tensor | None = None


class ACVNetFast(StereoNetwork):
    """ACVNet-Fast; see the module docstring for the architecture and its choices.

    ``forward(left, right, *, max_disparity_px=None)`` takes normalised (B, 3, H, W) images
    with H, W multiples of 32. Eval returns a :class:`DisparityPrediction`, train mode a
    :class:`FastTrainOutput`.
    """

    variant = 'acvnet_fast'
    stride = 32
    disparity_step = 64
    batch_sides_in_eval = True
    frozen_modules = ('feature_extraction', *StereoNetwork.patch_modules,
                      'dres1_att', 'dres2_att', 'classif_att')

    def __init__(
        self,
        *,
        max_disparity_px: int = 192,
        layer_blocks: tuple[int, int, int, int] = (3, 4, 3, 3),
        concat_channels: int = 32,
        aggregation_channels: int = 32,
        num_hypotheses: int = 6,
        hypothesis_spacing: float = 1.0,
        attention_window: tuple[int, int, int] = (2, 4, 4),
        aggregation_window: tuple[int, int, int] = (6, 4, 4),
        peak_radius: int | None = 4,
        attention_only: bool = False,
        freeze_attention: bool = False,
        full_refinement: bool = False,
        half_aggregation: bool = True,
    ) -> None:
        super().__init__(
            max_disparity_px=max_disparity_px,
            attention_only=attention_only,
            freeze_attention=freeze_attention,
        )
        self.num_hypotheses = num_hypotheses
        self.hypothesis_spacing = hypothesis_spacing
        #: Half-width (half-resolution px) of the window whose attention mass is the
        #: confidence: the span the hypotheses search.
        self.confidence_radius = num_hypotheses * hypothesis_spacing / 2.0
        #: Half-width (half-resolution bins) of :func:`peak_disparity`'s window for the
        #: hypotheses' centre; None: the soft-argmin over the whole range.
        self.peak_radius = peak_radius
        #: Build the sparse ACV in channels-last-3d memory outside training and export (set by
        #: :func:`acv_core.inference.rewrites.to_channels_last`, whose channels-last
        #: aggregation would otherwise reorder the whole volume first).
        self.channels_last_volume = False
        #: Whether the half-resolution sparse volume and its aggregation (rows 3 and 7-11 of
        #: the module docstring) are built; without them d is the attention's peak estimate,
        #: which the full-resolution refinement then corrects (module docstring, last note).
        self.half_aggregation = half_aggregation
        width = aggregation_channels

        self.feature_extraction = FeatureTrunk(layer_blocks=layer_blocks, layer3_stride=2)
        if half_aggregation:
            self.concatconv = nn.Sequential(
                conv_bn_2d(32, 32),
                nn.ReLU(inplace=True),
                nn.Conv2d(32, concat_channels, kernel_size=1, padding=0, stride=1, bias=False),
            )
        self.add_patch_matching()

        self.dres1_att = conv_pair_3d(NUM_GROUPS, width, final_relu=False)
        self.dres2_att = Hourglass3d(
            width, stride=(2, 2, 2), window=attention_window, official_mask=False
        )
        self.classif_att = classifier_head(width)

        if half_aggregation:
            self.dres0 = conv_pair_3d(2 * concat_channels, width, final_relu=True)
            self.dres1 = Hourglass3d(
                width, stride=(1, 2, 2), window=aggregation_window, official_mask=False
            )
            self.classif = classifier_head(width)
        init_weights(self)
        if half_aggregation:
            head = self.classif[2]
            assert isinstance(head, nn.Conv3d)
            nn.init.zeros_(head.weight)  # d starts at the hypotheses' centre (docstring)
        #: Optional, not in the paper: :mod:`acv_core.nets.refinement`, applied in inference
        #: only (``acv_core.training.refinement`` trains it on the frozen network's output).
        self.refine_full = FullResolutionRefinement() if full_refinement else None

    def forward(
        self, left: Tensor, right: Tensor, *, max_disparity_px: int | None = None
    ) -> DisparityPrediction | FastTrainOutput:
        max_disp = self.check_inputs(left, right, max_disparity_px)
        if self.training and not (self.half_aggregation or self.attention_only):
            raise InputError('this ACVNet-Fast has no half-resolution aggregation: only its '
                             'attention branch trains (the attention stage)')
        height, width = left.shape[-2:]
        half_size = (height // CONCAT_SCALE, width // CONCAT_SCALE)
        half_bins = max_disp // CONCAT_SCALE
        frozen = torch.no_grad() if self.freeze_attention else contextlib.nullcontext()
        with frozen:
            features_left, features_right, patch_volume = self.match_features(
                left, right, max_disp // CORRELATION_SCALE
            )
            with record_function('attention'):
                cost = self.dres2_att(self.dres1_att(patch_volume))
                attention_logits = upsample_logits(
                    self.classif_att(cost), (half_bins, *half_size)
                )  # (B, D/2, H/2, W/2)
                if self.training or self.peak_radius is None:
                    d_att_half, att_prob = regress_disparity(attention_logits)  # the loss's
                else:  # inference about the peak: the full soft-argmin is never used
                    d_att_half, att_prob = None, torch.softmax(attention_logits, dim=1)
                centre = (d_att_half if self.peak_radius is None
                          else peak_disparity(att_prob, self.peak_radius))
                assert centre is not None

        if self.attention_only or not self.half_aggregation:
            d_att_peak = upsample_disparity(centre, (height, width))
            if self.training:
                assert d_att_half is not None  # regressed in training
                return FastTrainOutput(d_att=upsample_disparity(d_att_half, (height, width)),
                                       d=None, attention_logits=attention_logits,
                                       d_att_peak=d_att_peak)
            confidence = upsample_map(window_mass(att_prob, centre, self.confidence_radius),
                                      (height, width))
            if self.attention_only or self.refine_full is None:
                return DisparityPrediction(d_att_peak, confidence)
            with record_function('full_refinement'):
                d = self.refine_full(left, right, d_att_peak, confidence)
            return DisparityPrediction(d, confidence)

        with record_function('features'):
            concat_left, concat_right = self.both_sides(
                self.concatconv, features_left.half, features_right.half
            )
        with record_function('cost_volumes'):
            hypotheses = uniform_hypotheses(
                centre, self.num_hypotheses, self.hypothesis_spacing, half_bins - 1
            )  # (B, 6, H/2, W/2)
            sparse_attention = torch.softmax(
                sample_along_disparity(attention_logits, hypotheses), dim=1
            )
            volume = sparse_concat_volume(concat_left, concat_right, hypotheses, sparse_attention,
                                          channels_last=self.channels_last_volume)
        with record_function('aggregation'):
            cost = self.dres1(self.dres0(volume))
            logits = self.classif(cost).squeeze(1).float()  # (B, 6, H/2, W/2)
        with record_function('regression'):
            d_half = regress_disparity(logits, hypotheses)[0]
            d = upsample_disparity(d_half, (height, width))
            if self.training:
                d_att_peak = upsample_disparity(centre, (height, width))
                if self.freeze_attention:
                    return FastTrainOutput(d_att=None, d=d, d_att_peak=d_att_peak)
                assert d_att_half is not None  # regressed in training
                return FastTrainOutput(d_att=upsample_disparity(d_att_half, (height, width)), d=d,
                                       attention_logits=attention_logits,
                                       d_att_peak=d_att_peak)
            confidence = upsample_map(window_mass(att_prob, d_half, self.confidence_radius),
                                      (height, width))
        if self.refine_full is not None:
            with record_function('full_refinement'):
                d = self.refine_full(left, right, d, confidence)
        return DisparityPrediction(d, confidence)


def acvnet_fast(
    *,
    max_disparity_px: int = 192,
    attention_only: bool = False,
    freeze_attention: bool = False,
    full_refinement: bool = False,
    half_aggregation: bool = True,
) -> ACVNetFast:
    """ACVNet-Fast with every hyperparameter spelled out; ``full_refinement`` adds the
    optional :class:`~acv_core.nets.refinement.FullResolutionRefinement` (not in the paper),
    ``half_aggregation=False`` leaves out the half-resolution sparse volume and aggregation."""
    return ACVNetFast(
        max_disparity_px=max_disparity_px,
        layer_blocks=(3, 4, 3, 3),
        concat_channels=32,
        aggregation_channels=32,
        num_hypotheses=6,
        hypothesis_spacing=1.0,
        attention_window=(2, 4, 4),
        aggregation_window=(6, 4, 4),
        peak_radius=4,
        attention_only=attention_only,
        freeze_attention=freeze_attention,
        full_refinement=full_refinement,
        half_aggregation=half_aggregation,
    )
