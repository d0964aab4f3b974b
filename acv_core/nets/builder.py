"""The two networks behind one small API: build them, size them, run them on any image.

>>> model = build_model('acvnet_fast').eval()
>>> with torch.inference_mode():
...     out = run_network(model, left, right, max_disparity_px=100)
>>> out.disparity, out.confidence, out.valid       # (B, H, W) each

``run_network`` pads any image of at least 32x32 to the network's stride (zeros, added
after normalisation at the top and on the right, as the official KITTI test does), runs the
network at the next maximum disparity its strides allow (:func:`round_max_disparity`),
crops back and marks disparities above the requested maximum invalid.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from types import MappingProxyType
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from acv_core.errors import InputError
from acv_core.nets import acvnet as _acvnet
from acv_core.nets import acvnet_fast as _acvnet_fast
from acv_core.nets.base import StereoNetwork, integer_disparity
from acv_core.nets.heads import DisparityPrediction

__all__ = [
    'ACVNET_LOSS_WEIGHTS',
    'ATTENTION_ONLY_LOSS_WEIGHTS',
    'FAST_LOSS_WEIGHTS',
    'LOSS_WEIGHTS',
    'MIN_IMAGE_SIZE_PX',
    'VARIANTS',
    'StereoOutput',
    'build_model',
    'count_parameters',
    'pad_to_stride',
    'round_max_disparity',
    'run_network',
]

VARIANTS: tuple[str, ...] = ('acvnet_fast', 'acvnet')

#: Smallest image side run_network accepts.
MIN_IMAGE_SIZE_PX = 32

#: Loss weight per field of ``FastTrainOutput`` (paper: 0.5 / 1.0).
FAST_LOSS_WEIGHTS: Mapping[str, float] = MappingProxyType(dict(_acvnet_fast.LOSS_WEIGHTS))
#: Loss weight per field of ``ACVNetTrainOutput`` (paper: 0.5 / 0.5 / 0.7 / 1.0).
ACVNET_LOSS_WEIGHTS: Mapping[str, float] = MappingProxyType(dict(_acvnet.LOSS_WEIGHTS))
#: Training stage 1 (``attention_only``): the attention prediction alone, weight 1.0.
ATTENTION_ONLY_LOSS_WEIGHTS: Mapping[str, float] = MappingProxyType({'d_att': 1.0})
#: Variant -> loss weights of its full training output.
LOSS_WEIGHTS: Mapping[str, Mapping[str, float]] = MappingProxyType(
    {'acvnet_fast': FAST_LOSS_WEIGHTS, 'acvnet': ACVNET_LOSS_WEIGHTS}
)

_DISPARITY_STEP = {
    'acvnet_fast': _acvnet_fast.ACVNetFast.disparity_step,
    'acvnet': _acvnet.ACVNet.disparity_step,
}


class StereoOutput(NamedTuple):
    """Eval-mode result of :func:`run_network`, at the input resolution."""

    disparity: Tensor
    """(B, H, W) float32 disparity in input pixels."""
    confidence: Tensor
    """(B, H, W) float32 in [0, 1], from the network's disparity distribution."""
    valid: Tensor
    """(B, H, W) bool: finite and not above the requested maximum disparity."""


def _check_variant(variant: str) -> str:
    if variant not in VARIANTS:
        raise InputError(f'unknown network variant {variant!r}; expected one of {VARIANTS}')
    return variant


def round_max_disparity(variant: str, max_disparity_px: int) -> int:
    """The maximum disparity the network runs at for a requested one (next multiple of 64).

    Raises:
        InputError: unknown variant, or a maximum disparity that is not a positive int.
    """
    step = _DISPARITY_STEP[_check_variant(variant)]
    max_disparity_px = integer_disparity(max_disparity_px)
    if max_disparity_px < 1:
        raise InputError(f'max_disparity_px: expected a positive number, got {max_disparity_px}')
    return max(step, math.ceil(max_disparity_px / step) * step)


def build_model(variant: str, *, max_disparity_px: int = 192,
                full_refinement: bool = False, half_aggregation: bool = True) -> StereoNetwork:
    """A freshly initialised network (train mode, random weights).

    ``max_disparity_px`` becomes the network's default, rounded up with
    :func:`round_max_disparity`. ``full_refinement`` adds ACVNet-Fast's optional
    full-resolution refinement (:mod:`acv_core.nets.refinement`); ACVNet has none.
    ``half_aggregation=False`` builds ACVNet-Fast without its half-resolution sparse volume and
    aggregation (d is then the attention's peak estimate, refined at full resolution).
    """
    max_disp = round_max_disparity(variant, max_disparity_px)
    if variant == 'acvnet_fast':
        return _acvnet_fast.acvnet_fast(max_disparity_px=max_disp, full_refinement=full_refinement,
                                        half_aggregation=half_aggregation)
    if full_refinement:
        raise InputError(f'{variant}: has no full-resolution refinement (acvnet_fast only)')
    if not half_aggregation:
        raise InputError(f'{variant}: its aggregation cannot be left out (acvnet_fast only)')
    return _acvnet.acvnet(max_disparity_px=max_disp)


def count_parameters(model: nn.Module, *, trainable_only: bool = False) -> int:
    """Number of parameter elements (buffers such as BN statistics are not counted)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


def _check_image(name: str, image: object) -> Tensor:
    if not isinstance(image, Tensor):
        raise InputError(f'{name}: expected a torch.Tensor, got {type(image).__name__}')
    if image.dim() != 4 or image.shape[1] != 3:
        raise InputError(f'{name}: expected shape (B, 3, H, W), got {tuple(image.shape)}')
    if not image.is_floating_point():
        raise InputError(f'{name}: expected a normalised float tensor, got {image.dtype}')
    height, width = image.shape[-2:]
    if min(height, width) < MIN_IMAGE_SIZE_PX:
        raise InputError(
            f'{name}: expected H and W of at least {MIN_IMAGE_SIZE_PX} px, got {height}x{width}'
        )
    return image


def pad_to_stride(left: Tensor, right: Tensor, stride: int) -> tuple[Tensor, Tensor, int]:
    """Both (B, 3, H, W) views padded with zeros at the top and on the right to multiples of
    ``stride``, as the networks need, and the rows added at the top (crop them off the output
    with ``[:, top:, :W]``)."""
    height, width = left.shape[-2:]
    top = -height % stride
    right_pad = -width % stride
    if top or right_pad:
        left = F.pad(left, (0, right_pad, top, 0))
        right = F.pad(right, (0, right_pad, top, 0))
    return left, right, top


def run_network(
    model: nn.Module, left: Tensor, right: Tensor, *, max_disparity_px: int | None = None
) -> StereoOutput:
    """Run an eval-mode network on normalised images of any size >= 32x32.

    Args:
        model: a network from :func:`build_model` (or loaded weights), in eval mode.
        left, right: (B, 3, H, W) normalised float images of the same shape.
        max_disparity_px: requested maximum disparity in input pixels (default: the
            model's); the network runs at :func:`round_max_disparity` of it and every pixel
            above it is marked invalid.

    Gradient mode is left to the caller (wrap in ``torch.inference_mode()`` for inference).
    """
    if not isinstance(model, StereoNetwork):
        raise InputError(f'model: expected an acv_core network, got {type(model).__name__}')
    if model.training:
        raise InputError('model: run_network needs an eval-mode network (call model.eval())')
    left = _check_image('left', left)
    right = _check_image('right', right)
    if right.shape != left.shape:
        raise InputError(
            f'right: expected the shape of left {tuple(left.shape)}, got {tuple(right.shape)}'
        )
    requested = model.max_disparity_px if max_disparity_px is None else max_disparity_px
    run_disp = round_max_disparity(model.variant, requested)

    width = int(left.shape[-1])
    left, right, top = pad_to_stride(left, right, model.stride)
    prediction = model(left, right, max_disparity_px=run_disp)
    if not isinstance(prediction, DisparityPrediction):
        raise InputError('model: returned training outputs; run_network needs eval mode')
    disparity = prediction.disparity[:, top:, :width].float()
    confidence = prediction.confidence[:, top:, :width].float()
    valid = torch.isfinite(disparity) & (disparity <= requested)
    return StereoOutput(disparity=disparity, confidence=confidence, valid=valid)
