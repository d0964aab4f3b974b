"""Full-resolution refinement: an image-guided residual on ACVNet-Fast's disparity.

Not in the paper. ACVNet-Fast ends at half resolution and brings its disparity to the input
size by bilinear upsampling (the specification's row 12), so depth edges are as coarse as
the half-resolution grid and the sub-pixel estimate is what the 6 hypotheses gave. This
module takes the upsampled disparity ``d`` and corrects it at the input resolution from
what the images say there:

* the left image (3 channels), the right image warped to the left view at ``d`` (3) and
  their difference (3): where ``d`` is right the two views agree;
* a small photometric cost around ``d``: the mean absolute colour difference between the
  left image and the right image warped at ``d + s`` for ``s`` in -4..4 px (9 channels),
  averaged over 3x3 pixels;
* ``d / 32`` and the network's confidence (1 each).

A 3x3 convolution to 16 channels, six residual blocks with dilations 1, 2, 4, 8, 16 and 1
(receptive field about 130 px) and a 3x3 convolution give a residual ``r``;
the output is ``relu(d + 4 r)`` px. The last convolution starts at zero, so an untrained
module returns ``d`` unchanged. 31,089 parameters; on a 2-core CPU it takes 8 % of a
256x512 frame and 12 % of a 384x1248 one (``acv-stereo bench``, stage ``full_refinement``).

It is trained on its own, the network frozen (:mod:`acv_core.train_refinement`): the
loss is taken only where the truth lies within 6 px of ``d``, so it learns to make a
good estimate precise and its edges sharp, not to guess where the network is far off.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    'COST_SHIFTS_PX',
    'FullResolutionRefinement',
    'warp_to_left',
]

#: Offsets (px) about the disparity at which the photometric cost is sampled.
COST_SHIFTS_PX: tuple[float, ...] = (-4.0, -3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0, 4.0)
#: Disparity scale of the input channel and of the residual (px per unit / 8).
DISPARITY_SCALE_PX = 32.0
RESIDUAL_SCALE_PX = DISPARITY_SCALE_PX / 8.0
DILATIONS: tuple[int, ...] = (1, 2, 4, 8, 16, 1)
CHANNELS = 16
_SLOPE = 0.2


def warp_to_left(right: Tensor, disparity: Tensor) -> Tensor:
    """The right image (B, C, H, W) sampled at ``x - disparity`` (B, H, W): what the left
    view sees if ``disparity`` is right. Linear interpolation; zeros outside the image."""
    batch, _channels, height, width = right.shape
    xs = torch.arange(width, dtype=disparity.dtype, device=disparity.device).view(1, 1, width)
    ys = torch.arange(height, dtype=disparity.dtype, device=disparity.device).view(1, height, 1)
    grid_x = 2.0 * (xs - disparity) / max(width - 1, 1) - 1.0
    grid_y = (2.0 * ys / max(height - 1, 1) - 1.0).expand(batch, height, width)
    grid = torch.stack((grid_x, grid_y), dim=-1)
    return F.grid_sample(right.to(disparity.dtype), grid, mode='bilinear',
                         padding_mode='zeros', align_corners=True)


class _ResidualBlock(nn.Module):
    def __init__(self, channels: int, dilation: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=dilation, dilation=dilation,
                               bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=dilation, dilation=dilation,
                               bias=False)
        self.bn2 = nn.BatchNorm2d(channels)

    def forward(self, x: Tensor) -> Tensor:
        y = F.leaky_relu(self.bn1(self.conv1(x)), _SLOPE)
        return F.leaky_relu(x + self.bn2(self.conv2(y)), _SLOPE)


class FullResolutionRefinement(nn.Module):
    """``forward(left, right, disparity, confidence) -> disparity``; see the module
    docstring. Images normalised (B, 3, H, W); disparity (px) and confidence (B, H, W)."""

    def __init__(self, *, channels: int = CHANNELS,
                 dilations: tuple[int, ...] = DILATIONS) -> None:
        super().__init__()
        inputs = 3 + 3 + 3 + 1 + 1 + len(COST_SHIFTS_PX)
        self.stem = nn.Sequential(
            nn.Conv2d(inputs, channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(channels),
            nn.LeakyReLU(_SLOPE),
        )
        self.blocks = nn.Sequential(*[_ResidualBlock(channels, d) for d in dilations])
        self.residual = nn.Conv2d(channels, 1, 3, padding=1)
        nn.init.zeros_(self.residual.weight)  # untrained: the disparity passes unchanged
        assert self.residual.bias is not None
        nn.init.zeros_(self.residual.bias)

    def forward(self, left: Tensor, right: Tensor, disparity: Tensor,
                confidence: Tensor) -> Tensor:
        disparity = disparity.float()
        left = left.float()
        right = right.float()
        warped = warp_to_left(right, disparity)
        costs = torch.cat([(left - warp_to_left(right, disparity + s)).abs().mean(1, keepdim=True)
                           for s in COST_SHIFTS_PX], dim=1)
        costs = F.avg_pool2d(costs, 3, stride=1, padding=1, count_include_pad=False)
        x = torch.cat((left, warped, left - warped,
                       disparity.unsqueeze(1) / DISPARITY_SCALE_PX,
                       confidence.float().unsqueeze(1), costs), dim=1)
        residual = self.residual(self.blocks(self.stem(x))).squeeze(1).float()
        return F.relu(disparity + residual * RESIDUAL_SCALE_PX)
