"""Building blocks shared by ACVNet and ACVNet-Fast.

Everything the two networks have in common is written once here: conv-BN(-ReLU) layers
laid out as nested ``nn.Sequential`` so that state_dict keys follow the official ACVNet
checkpoint (``<name>.0.0.weight`` for a conv inside a conv-BN inside a conv-BN-ReLU), the
residual block and the ResNet-like feature trunk, the GwcNet-style 3D hourglass with its
windowed 3D self-attention, the cost volumes (group-wise correlation, concatenation, the
sparse concatenation volume of ACVNet-Fast), multi-level adaptive patch matching (MAPM),
soft-argmin regression and the per-pixel confidence.

Reference: Xu et al., "Attention Concatenation Volume for Accurate and Efficient Stereo
Matching", CVPR 2022. Layer semantics follow the official ACVNet code as specified in
``acvnet-spec.md``; shapes are written ``(B, C, D, H, W)`` with D the disparity (or
hypothesis) axis.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Sequence
from typing import Any, NamedTuple, Self

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.profiler import record_function

from acv_core.errors import InputError

__all__ = [
    'BasicBlock',
    'DisparityPrediction',
    'FeatureTrunk',
    'Hourglass3d',
    'StereoNetwork',
    'TrunkFeatures',
    'WindowAttention3d',
    'adaptive_patch_matching',
    'binned_confidence',
    'classifier_head',
    'concat_volume',
    'conv_bn_2d',
    'conv_bn_3d',
    'conv_pair_3d',
    'groupwise_correlation_volume',
    'init_weights',
    'integer_disparity',
    'patch_conv',
    'peak_disparity',
    'planar_depthwise_conv',
    'regress_disparity',
    'sample_along_disparity',
    'sparse_concat_volume',
    'uniform_hypotheses',
    'upsample_disparity',
    'upsample_logits',
    'upsample_map',
    'window_mass',
    'with_relu',
]

#: Penalty the official attention block adds between padded and real tokens of a window.
PADDING_MASK_LOGIT = -1000.0
#: Group-wise correlation: 320 feature channels in 40 groups of 8.
NUM_GROUPS = 40
#: MAPM: groups from layer2 / layer3 / layer4 and the dilation of each level.
GROUP_SPLIT = (8, 16, 16)
GROUP_DILATIONS = (1, 2, 3)

Triple = tuple[int, int, int]


class DisparityPrediction(NamedTuple):
    """Eval-mode output of both networks, at the (padded) input resolution."""

    disparity: Tensor
    """(B, H, W) disparity in input pixels."""
    confidence: Tensor
    """(B, H, W) in [0, 1], see :func:`binned_confidence` / :func:`window_mass`."""


# --------------------------------------------------------------------------------------
# Convolution layers. Kernel, stride and padding follow the official ``convbn`` /
# ``convbn_3d`` helpers: a 2-element Sequential (conv without bias, BN), optionally wrapped
# with a ReLU into a second Sequential.


def conv_bn_2d(
    in_channels: int,
    out_channels: int,
    *,
    kernel_size: int = 3,
    stride: int = 1,
    padding: int = 1,
    dilation: int = 1,
) -> nn.Sequential:
    """Conv2d (no bias) + BatchNorm2d; a dilated conv pads by its dilation."""
    conv = nn.Conv2d(
        in_channels,
        out_channels,
        kernel_size=kernel_size,
        stride=stride,
        padding=dilation if dilation > 1 else padding,
        dilation=dilation,
        bias=False,
    )
    return nn.Sequential(conv, nn.BatchNorm2d(out_channels))


def conv_bn_3d(
    in_channels: int,
    out_channels: int,
    *,
    kernel_size: int = 3,
    stride: int | Triple = 1,
    padding: int = 1,
) -> nn.Sequential:
    """Conv3d (no bias) + BatchNorm3d."""
    conv = nn.Conv3d(in_channels, out_channels, kernel_size, stride, padding, bias=False)
    return nn.Sequential(conv, nn.BatchNorm3d(out_channels))


def with_relu(layer: nn.Module) -> nn.Sequential:
    """``Sequential(layer, ReLU)``: a conv-BN wrapped this way has keys ``0.0.weight``."""
    return nn.Sequential(layer, nn.ReLU(inplace=True))


def conv_pair_3d(in_channels: int, out_channels: int, *, final_relu: bool) -> nn.Sequential:
    """Two 3x3x3 conv-BN layers in one flat Sequential: [0] conv-BN, [1] ReLU, [2] conv-BN
    and, with ``final_relu``, [3] ReLU (``dres0``); without it ``dres1`` / ``dres1_att_``.
    """
    layers: list[nn.Module] = [
        conv_bn_3d(in_channels, out_channels),
        nn.ReLU(inplace=True),
        conv_bn_3d(out_channels, out_channels),
    ]
    if final_relu:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


def classifier_head(channels: int) -> nn.Sequential:
    """Cost head: [0] conv-BN 3x3x3, [1] ReLU, [2] Conv3d(channels -> 1, 3x3x3, no bias).

    Output: (B, 1, D, H, W) logits.
    """
    return nn.Sequential(
        conv_bn_3d(channels, channels),
        nn.ReLU(inplace=True),
        nn.Conv3d(channels, 1, kernel_size=3, padding=1, stride=1, bias=False),
    )


def init_weights(module: nn.Module) -> None:
    """The official initialisation (only matters when training from scratch).

    Conv2d/Conv3d weights ~ N(0, sqrt(2 / (prod(kernel) * out_channels))), BN weight 1 and
    bias 0, Linear bias 0. Transposed convolutions keep the PyTorch defaults.
    """
    for m in module.modules():
        if isinstance(m, nn.Conv2d | nn.Conv3d):
            fan_out = math.prod(m.kernel_size) * m.out_channels
            nn.init.normal_(m.weight, 0.0, math.sqrt(2.0 / fan_out))
        elif isinstance(m, nn.BatchNorm2d | nn.BatchNorm3d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Linear) and m.bias is not None:
            nn.init.zeros_(m.bias)


# --------------------------------------------------------------------------------------
# 2D feature extraction


class BasicBlock(nn.Module):
    """Residual block: ``conv2(conv1(x)) + shortcut(x)``, no ReLU after the addition.

    Children (in state_dict order): ``conv1`` = conv-BN-ReLU, ``conv2`` = conv-BN,
    ``downsample`` = 1x1 conv-BN (only when the stride or the width changes).
    """

    def __init__(
        self, in_channels: int, out_channels: int, *, stride: int = 1, dilation: int = 1
    ) -> None:
        super().__init__()
        self.conv1 = with_relu(
            conv_bn_2d(in_channels, out_channels, stride=stride, dilation=dilation)
        )
        self.conv2 = conv_bn_2d(out_channels, out_channels, dilation=dilation)
        self.downsample: nn.Sequential | None = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, kernel_size=1, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: Tensor) -> Tensor:
        out: Tensor = self.conv2(self.conv1(x))
        shortcut = x if self.downsample is None else self.downsample(x)
        out += shortcut
        return out


class TrunkFeatures(NamedTuple):
    """Outputs of :class:`FeatureTrunk` for one image."""

    half: Tensor
    """(B, 32, H/2, W/2) output of ``layer1``."""
    correlation: Tensor
    """(B, 320, H/s, W/s): [layer2 | layer3 | layer4], s = 4 (ACVNet) or 8 (ACVNet-Fast)."""


class FeatureTrunk(nn.Module):
    """The ResNet-like 2D trunk of ACVNet (``feature_extraction`` in the checkpoint).

    ``firstconv`` (three 3x3 conv-BN-ReLU, the first with stride 2), then ``layer1`` (32 ch,
    1/2), ``layer2`` (64 ch, stride 2 -> 1/4), ``layer3`` (128 ch, stride ``layer3_stride``),
    ``layer4`` (128 ch, dilation 2). The correlation feature concatenates the outputs of
    layer2, layer3 and layer4 (320 channels); with ``layer3_stride=2`` the layer2 output is
    2x2 average-pooled so that all three are at 1/8.

    Args:
        layer_blocks: residual blocks in layer1..layer4 (ACVNet: 3, 16, 3, 3).
        layer3_stride: 1 keeps layer3/layer4 at 1/4 (ACVNet); 2 moves them to 1/8.
    """

    def __init__(self, *, layer_blocks: Sequence[int] = (3, 16, 3, 3), layer3_stride: int = 1):
        super().__init__()
        if len(layer_blocks) != 4 or min(layer_blocks) < 1:
            raise InputError(f'layer_blocks: expected 4 positive counts, got {layer_blocks}')
        if layer3_stride not in (1, 2):
            raise InputError(f'layer3_stride: expected 1 or 2, got {layer3_stride}')
        self.layer3_stride = layer3_stride
        self.firstconv = nn.Sequential(
            conv_bn_2d(3, 32, stride=2),
            nn.ReLU(inplace=True),
            conv_bn_2d(32, 32),
            nn.ReLU(inplace=True),
            conv_bn_2d(32, 32),
            nn.ReLU(inplace=True),
        )
        self.layer1 = self._make_layer(32, 32, layer_blocks[0], stride=1, dilation=1)
        self.layer2 = self._make_layer(32, 64, layer_blocks[1], stride=2, dilation=1)
        self.layer3 = self._make_layer(64, 128, layer_blocks[2], stride=layer3_stride, dilation=1)
        self.layer4 = self._make_layer(128, 128, layer_blocks[3], stride=1, dilation=2)

    @staticmethod
    def _make_layer(
        in_channels: int, out_channels: int, blocks: int, *, stride: int, dilation: int
    ) -> nn.Sequential:
        layers = [BasicBlock(in_channels, out_channels, stride=stride, dilation=dilation)]
        layers += [
            BasicBlock(out_channels, out_channels, dilation=dilation) for _ in range(blocks - 1)
        ]
        return nn.Sequential(*layers)

    def forward(self, image: Tensor) -> TrunkFeatures:
        half = self.layer1(self.firstconv(image))
        l2 = self.layer2(half)
        l3 = self.layer3(l2)
        l4 = self.layer4(l3)
        if self.layer3_stride != 1:
            l2 = F.avg_pool2d(l2, self.layer3_stride)
        return TrunkFeatures(half=half, correlation=torch.cat((l2, l3, l4), dim=1))


# --------------------------------------------------------------------------------------
# 3D aggregation


class WindowAttention3d(nn.Module):
    """Windowed multi-head self-attention over a 3D cost volume, no residual.

    The volume (B, C, D, H, W) is cut into non-overlapping windows of ``window`` = (wd, wh,
    ww) voxels; each voxel is a token with C features. ``qkv_3d`` (Linear C -> 3C, bias)
    gives per-head queries, keys and values; attention runs inside each window; the result
    is folded back, cropped and passed through ``final1x1`` (1x1x1 Conv3d with bias).

    H and W are zero-padded at the bottom/right to multiples of the window; D must be a
    multiple of ``wd``. Padded and real tokens are kept apart by adding -1000 to their
    mutual logits. With ``official_mask=True`` this mask is applied only when both H and W
    are padded, as in the official code, where one-sided padding yields an all-zero mask
    (the padded tokens then take part in attention); ACVNet needs this to reproduce its
    checkpoints. ``official_mask=False`` masks whenever anything is padded.
    """

    def __init__(
        self,
        channels: int,
        *,
        num_heads: int = 16,
        window: Triple = (4, 4, 4),
        official_mask: bool = True,
    ) -> None:
        super().__init__()
        if channels % num_heads:
            raise InputError(f'channels ({channels}) must be a multiple of heads ({num_heads})')
        self.channels = channels
        self.num_heads = num_heads
        self.window = window
        self.official_mask = official_mask
        self.scale = (channels // num_heads) ** -0.5
        self.qkv_3d = nn.Linear(channels, 3 * channels, bias=True)
        self.final1x1 = nn.Conv3d(channels, channels, kernel_size=1)

    def _padding_mask(
        self, like: Tensor, *, height: int, width: int, pad_b: int, pad_r: int, windows_d: int
    ) -> Tensor | None:
        """(1, N, 1, T, T) additive mask, or None when nothing is to be masked."""
        if pad_b == 0 and pad_r == 0:
            return None
        if self.official_mask and (pad_b == 0 or pad_r == 0):
            return None
        wd, wh, ww = self.window
        rows = torch.arange(height, device=like.device) >= height - pad_b
        cols = torch.arange(width, device=like.device) >= width - pad_r
        padded = rows[:, None] | cols[None, :]  # (H, W)
        padded = padded.view(height // wh, wh, width // ww, ww).transpose(1, 2)
        padded = padded.reshape(-1, wh * ww)  # (windows in H*W, tokens in a plane)
        differs = padded[:, None, :] != padded[:, :, None]
        plane = torch.zeros(differs.shape, dtype=like.dtype, device=like.device)
        plane.masked_fill_(differs, PADDING_MASK_LOGIT)
        # Same mask for every depth window and for every depth offset inside a window.
        return plane.repeat(windows_d, wd, wd).unsqueeze(0).unsqueeze(2)

    def attend(self, query: Tensor, key: Tensor, value: Tensor, mask: Tensor | None) -> Tensor:
        """``softmax(q k^T * scale + mask) v`` per window and head.

        Args:
            query, key, value: (B, N, heads, T, head_dim), N windows of T tokens.
            mask: None or the (1, N, 1, T, T) additive mask of :meth:`_padding_mask`.
        Returns:
            (B, N, heads, T, head_dim).
        """
        logits = (query @ key.transpose(-2, -1)) * self.scale  # (B, N, heads, T, T)
        if mask is not None:
            logits = logits + mask
        return torch.softmax(logits, dim=-1) @ value

    def forward(self, x: Tensor) -> Tensor:
        batch, channels, depth, height0, width0 = x.shape
        wd, wh, ww = self.window
        if depth % wd:
            raise InputError(f'attention: depth {depth} is not a multiple of the window {wd}')
        pad_b = (wh - height0 % wh) % wh
        pad_r = (ww - width0 % ww) % ww
        if pad_b or pad_r:
            x = F.pad(x, (0, pad_r, 0, pad_b))
        height, width = height0 + pad_b, width0 + pad_r
        nd, nh, nw = depth // wd, height // wh, width // ww
        heads = self.num_heads
        head_dim = channels // heads

        # (B, nd, nh, nw, wd, wh, ww, C): one token per voxel, grouped by window.
        tokens = x.view(batch, channels, nd, wd, nh, wh, nw, ww).permute(0, 2, 4, 6, 3, 5, 7, 1)
        qkv = self.qkv_3d(tokens).reshape(batch, nd * nh * nw, wd * wh * ww, 3, heads, head_dim)
        qkv = qkv.permute(3, 0, 1, 4, 2, 5)  # (3, B, N, heads, T, head_dim)
        query, key, value = qkv[0], qkv[1], qkv[2]
        mask = self._padding_mask(
            query, height=height, width=width, pad_b=pad_b, pad_r=pad_r, windows_d=nd
        )
        attended = self.attend(query, key, value, mask)  # (B, N, heads, T, head_dim)

        out = attended.view(batch, nd, nh, nw, heads, wd, wh, ww, head_dim)
        out = out.permute(0, 4, 8, 1, 5, 2, 6, 3, 7).reshape(batch, channels, depth, height, width)
        if pad_b or pad_r:
            out = out[:, :, :, :height0, :width0]
        result: Tensor = self.final1x1(out)
        return result


class Hourglass3d(nn.Module):
    """GwcNet-style 3D hourglass with windowed attention at its bottleneck.

    Children (state_dict order): ``conv1`` (c -> 2c, stride), ``conv2``, ``conv3``
    (2c -> 4c, stride), ``conv4``, ``attention_block``, ``conv5`` / ``conv6`` (transposed
    convs back up, with BN, no ReLU inside), ``redir1`` / ``redir2`` (1x1x1 skips).

    ``a2 = conv2(conv1(x))``; ``a4 = attention(conv4(conv3(a2)))`` (replaces, no residual);
    ``a5 = relu(conv5(a4) + redir2(a2))``; ``out = relu(conv6(a5) + redir1(x))``.

    Args:
        channels: c, the input and output width.
        stride: of conv1/conv3, per axis (D, H, W). (1, 2, 2) keeps the D axis.
        window: attention window (D, H, W); parameter shapes do not depend on it.
        official_mask: see :class:`WindowAttention3d`.
    """

    def __init__(
        self,
        channels: int,
        *,
        stride: Triple = (2, 2, 2),
        window: Triple = (4, 4, 4),
        num_heads: int = 16,
        official_mask: bool = True,
    ) -> None:
        super().__init__()
        c = channels
        self.stride = stride
        self.conv1 = with_relu(conv_bn_3d(c, 2 * c, stride=stride))
        self.conv2 = with_relu(conv_bn_3d(2 * c, 2 * c))
        self.conv3 = with_relu(conv_bn_3d(2 * c, 4 * c, stride=stride))
        self.conv4 = with_relu(conv_bn_3d(4 * c, 4 * c))
        self.attention_block = WindowAttention3d(
            4 * c, num_heads=num_heads, window=window, official_mask=official_mask
        )
        self.conv5 = self._up(4 * c, 2 * c, stride)
        self.conv6 = self._up(2 * c, c, stride)
        self.redir1 = conv_bn_3d(c, c, kernel_size=1, padding=0)
        self.redir2 = conv_bn_3d(2 * c, 2 * c, kernel_size=1, padding=0)

    @staticmethod
    def _up(in_channels: int, out_channels: int, stride: Triple) -> nn.Sequential:
        """Transposed conv-BN (no ReLU) that undoes one stride of ``stride``."""
        output_padding = (stride[0] - 1, stride[1] - 1, stride[2] - 1)
        conv = nn.ConvTranspose3d(
            in_channels,
            out_channels,
            kernel_size=3,
            stride=stride,
            padding=1,
            output_padding=output_padding,
            bias=False,
        )
        return nn.Sequential(conv, nn.BatchNorm3d(out_channels))

    def forward(self, x: Tensor) -> Tensor:
        a2 = self.conv2(self.conv1(x))
        a4 = self.attention_block(self.conv4(self.conv3(a2)))
        a5 = F.relu(self.conv5(a4) + self.redir2(a2), inplace=True)
        return F.relu(self.conv6(a5) + self.redir1(x), inplace=True)


# --------------------------------------------------------------------------------------
# Cost volumes


def _shifted_right_view(right: Tensor, num_disparities: int) -> Tensor:
    """View (B, C, H, D, W) of ``right`` whose index j holds right[..., x - (D - 1 - j)].

    Columns that fall left of the image read zeros. No copy: the right features are padded
    on the left by D - 1 columns and unfolded. Disparity d is at index j = D - 1 - d.
    """
    width = right.shape[-1]
    return F.pad(right, (num_disparities - 1, 0)).unfold(3, width, 1)


def groupwise_correlation_volume(
    left: Tensor, right: Tensor, num_disparities: int, num_groups: int
) -> Tensor:
    """Group-wise correlation volume (GwcNet), official semantics.

    ``V[b, g, d, y, x] = mean_{c in group g} left[b, c, y, x] * right[b, c, y, x - d]`` for
    x >= d and 0 for x < d. Groups are consecutive blocks of C / num_groups channels.

    Vectorised over disparities: one pass per channel of a group (8 for ACVNet), each an
    elementwise product of the left features with a shifted view of the right features, so
    the peak extra memory is one volume. Reduced-precision inputs are accumulated in float32.

    Args:
        left, right: (B, C, H, W) features.
    Returns:
        (B, num_groups, num_disparities, H, W).
    """
    batch, channels, height, width = left.shape
    if channels % num_groups:
        raise InputError(f'{channels} feature channels do not split into {num_groups} groups')
    per_group = channels // num_groups
    dtype = torch.promote_types(left.dtype, torch.float32)
    left = left.to(dtype)
    right = right.to(dtype)
    left_groups = left.view(batch, num_groups, per_group, 1, height, width)
    # (B, G, per_group, D, H, W) view, disparity order reversed (index j = D - 1 - d).
    shifted = _shifted_right_view(right, num_disparities).permute(0, 1, 3, 2, 4)
    shifted = shifted.reshape(batch, num_groups, per_group, num_disparities, height, width)
    volume = left_groups[:, :, 0] * shifted[:, :, 0]
    for channel in range(1, per_group):
        volume += left_groups[:, :, channel] * shifted[:, :, channel]
    volume /= per_group
    return volume.flip(2).contiguous()


def concat_volume(left: Tensor, right: Tensor, num_disparities: int) -> Tensor:
    """Concatenation volume: [left at every x | right shifted by d, zero for x < d].

    Args:
        left, right: (B, C, H, W) unary features.
    Returns:
        (B, 2C, num_disparities, H, W). The left half is never zeroed (official behaviour).
    """
    batch, channels, height, width = left.shape
    volume = left.new_empty((batch, 2 * channels, num_disparities, height, width))
    volume[:, :channels] = left.unsqueeze(2)
    shifted = _shifted_right_view(right, num_disparities).flip(3)  # (B, C, H, D, W)
    volume[:, channels:] = shifted.permute(0, 1, 3, 2, 4)
    return volume


def patch_conv(channels: int, dilation: int) -> nn.Conv3d:
    """Depthwise (1, 3, 3) Conv3d, no bias, padded to keep the shape (MAPM)."""
    return nn.Conv3d(
        channels,
        channels,
        kernel_size=(1, 3, 3),
        stride=1,
        dilation=dilation,
        groups=channels,
        padding=(0, dilation, dilation),
        bias=False,
    )


def planar_depthwise_conv(conv: nn.Conv3d, volume: Tensor) -> Tensor:
    """Apply a depthwise (1, k, k) Conv3d as one depthwise Conv2d over C*D planes.

    Same result as ``conv(volume)`` (the kernel has depth 1, so each disparity plane is
    filtered on its own), but it reaches PyTorch's fast 2D depthwise kernels instead of the
    reference 3D path that grouped and dilated Conv3d takes on CPU.
    """
    batch, channels, depth, height, width = volume.shape
    if conv.groups != channels or conv.kernel_size[0] != 1 or conv.stride != (1, 1, 1):
        raise InputError('planar_depthwise_conv needs a depthwise (1, k, k) stride-1 Conv3d')
    weight = conv.weight[:, :, 0].repeat_interleave(depth, dim=0)  # (C*D, 1, k, k)
    bias = None if conv.bias is None else conv.bias.repeat_interleave(depth)
    padding = (int(conv.padding[1]), int(conv.padding[2]))
    planes = F.conv2d(
        volume.reshape(batch, channels * depth, height, width),
        weight,
        bias,
        stride=1,
        padding=padding,
        dilation=conv.dilation[1:],
        groups=channels * depth,
    )
    return planes.view(batch, channels, depth, height, width)


def adaptive_patch_matching(
    volume: Tensor, patch: nn.Conv3d, levels: Sequence[nn.Conv3d]
) -> Tensor:
    """Multi-level adaptive patch matching (MAPM) of a group-wise correlation volume.

    ``patch`` (depthwise over all groups) runs first; its output is split along channels
    into consecutive blocks of ``level.in_channels`` (8 / 16 / 16 for layer2 / layer3 /
    layer4 groups), each block goes through its dilated depthwise conv, and the results are
    concatenated again. Shape is kept: (B, G, D, H, W).
    """
    volume = planar_depthwise_conv(patch, volume)
    parts = []
    start = 0
    for level in levels:
        stop = start + level.in_channels
        parts.append(planar_depthwise_conv(level, volume[:, start:stop]))
        start = stop
    if start != volume.shape[1]:
        raise InputError(f'MAPM levels cover {start} of {volume.shape[1]} groups')
    return torch.cat(parts, dim=1)


def uniform_hypotheses(center: Tensor, count: int, spacing: float, max_value: float) -> Tensor:
    """``count`` disparity hypotheses per pixel, evenly spaced around ``center``.

    ``d_k = clamp(center + (k - (count - 1) / 2) * spacing, 0, max_value)``. The centre is
    detached: no gradient flows through sampling positions.

    Args:
        center: (B, H, W).
    Returns:
        (B, count, H, W).
    """
    offsets = torch.arange(count, dtype=center.dtype, device=center.device)
    offsets = (offsets - (count - 1) / 2.0) * spacing
    return (center.detach().unsqueeze(1) + offsets.view(1, count, 1, 1)).clamp(0.0, max_value)


def sample_along_disparity(volume: Tensor, positions: Tensor) -> Tensor:
    """Linear interpolation of ``volume`` (B, D, H, W) at fractional bins ``positions``.

    Args:
        positions: (B, K, H, W) in [0, D - 1].
    Returns:
        (B, K, H, W); differentiable with respect to ``volume``.
    """
    last = volume.shape[1] - 1
    low = positions.detach().floor().clamp(0, last)
    frac = (positions - low).to(volume.dtype)
    low_index = low.long()
    high_index = (low_index + 1).clamp(max=last)
    low_values = torch.gather(volume, 1, low_index)
    high_values = torch.gather(volume, 1, high_index)
    return low_values + frac * (high_values - low_values)


def sparse_concat_volume(
    left: Tensor, right: Tensor, hypotheses: Tensor, weights: Tensor
) -> Tensor:
    """Sparse attention concatenation volume of ACVNet-Fast.

    For each hypothesis d_k the left features are repeated (never zeroed) and the right
    features are sampled at x - d_k by linear interpolation along x, zero outside the image
    (``grid_sample``, pixel coordinates, align_corners=True, rows exact). Both halves are
    multiplied by the per-hypothesis attention ``weights``. Sampling runs in float32.

    Args:
        left, right: (B, C, H, W) unary features.
        hypotheses: (B, K, H, W) disparities in pixels of this resolution.
        weights: (B, K, H, W) attention weights.
    Returns:
        (B, 2C, K, H, W).
    """
    batch, channels, height, width = right.shape
    count = hypotheses.shape[1]
    # Rows become batch entries of height 1, so the sampling is purely along x.
    rows = right.float().permute(0, 2, 1, 3).reshape(batch * height, channels, 1, width)
    xs = torch.arange(width, dtype=torch.float32, device=right.device)
    x_src = xs - hypotheses.detach().float()  # (B, K, H, W)
    grid_x = x_src * (2.0 / max(width - 1, 1)) - 1.0
    grid_x = grid_x.permute(0, 2, 1, 3).reshape(batch * height, count, width)
    grid = torch.stack((grid_x, torch.zeros_like(grid_x)), dim=-1)  # (B*H, K, W, 2)
    sampled = F.grid_sample(
        rows, grid, mode='bilinear', padding_mode='zeros', align_corners=True
    )  # (B*H, C, K, W)
    sampled = sampled.view(batch, height, channels, count, width).permute(0, 2, 3, 1, 4)
    attention = weights.float().unsqueeze(1)  # (B, 1, K, H, W)
    return torch.cat((left.float().unsqueeze(2) * attention, sampled * attention), dim=1)


# --------------------------------------------------------------------------------------
# Regression and confidence


def upsample_logits(logits: Tensor, size: Triple) -> Tensor:
    """Trilinear upsampling of (B, 1, D, H, W) logits to ``size`` = (D', H', W').

    align_corners=False, as the official code (which calls the deprecated ``upsample`` alias
    without the argument). Runs in float32; returns (B, D', H', W').
    """
    upsampled = F.interpolate(logits.float(), size=size, mode='trilinear', align_corners=False)
    return upsampled.squeeze(1)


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


# --------------------------------------------------------------------------------------
# Common network interface


def integer_disparity(max_disparity_px: object) -> int:
    """A maximum disparity as a Python int (NumPy integers too); bools and floats refused."""
    if isinstance(max_disparity_px, bool):
        raise InputError(f'max_disparity_px: expected an int, got {max_disparity_px!r}')
    try:
        return operator.index(max_disparity_px)  # type: ignore[arg-type]
    except TypeError:
        raise InputError(f'max_disparity_px: expected an int, got {max_disparity_px!r}') from None


class StereoNetwork(nn.Module):
    """Base class of the assembled networks: shared attributes and input checks.

    Attributes:
        variant: the name in :data:`acv_core.models.VARIANTS`.
        max_disparity_px: default maximum disparity (a multiple of ``disparity_step``).
        stride: padded image sizes must be multiples of this.
        disparity_step: maximum disparities must be multiples of this.
        attention_only: train / evaluate only the attention branch (training stage 1).
        freeze_attention: run the trunk and the attention branch without gradients
            (training stage 2). They are then also kept in eval mode by :meth:`train`, so
            their BatchNorms use and keep their running statistics: the rest trains on the
            features it will see in inference, and d_att does not drift. (The official
            ACVNet training leaves them in train mode.) Set the flag before ``train()``.
        frozen_modules: the submodules ``freeze_attention`` covers.
        frozen_batchnorm: :meth:`train` keeps every BatchNorm in eval mode, so that it
            normalises with its running statistics and never updates them (fine-tuning
            trained weights with small batches). Set it before ``train()``.
    """

    variant: str = ''
    stride: int = 1
    disparity_step: int = 64
    batch_sides_in_eval: bool = False
    frozen_modules: tuple[str, ...] = ()
    #: The submodules :meth:`add_patch_matching` registers.
    patch_modules = ('patch', 'patch_l1', 'patch_l2', 'patch_l3')
    feature_extraction: FeatureTrunk
    patch: nn.Conv3d
    patch_l1: nn.Conv3d
    patch_l2: nn.Conv3d
    patch_l3: nn.Conv3d

    def __init__(
        self, *, max_disparity_px: int, attention_only: bool, freeze_attention: bool
    ) -> None:
        super().__init__()
        self.max_disparity_px = self.check_max_disparity(max_disparity_px)
        self.attention_only = attention_only
        self.freeze_attention = freeze_attention
        self.frozen_batchnorm = False

    def train(self, mode: bool = True) -> Self:
        """``nn.Module.train``; with ``freeze_attention`` the frozen part, and with
        ``frozen_batchnorm`` every BatchNorm, stays in eval mode."""
        super().train(mode)
        if mode and self.freeze_attention:
            for name in self.frozen_modules:
                getattr(self, name).eval()
        if mode and self.frozen_batchnorm:
            for module in self.modules():
                if isinstance(module, nn.BatchNorm2d | nn.BatchNorm3d):
                    module.eval()
        return self

    def check_max_disparity(self, max_disparity_px: int) -> int:
        step = self.disparity_step
        max_disparity_px = integer_disparity(max_disparity_px)
        if max_disparity_px < step or max_disparity_px % step:
            raise InputError(
                f'{self.variant}: max_disparity_px must be a positive multiple of {step}, got '
                f'{max_disparity_px} (acv_core.models.round_max_disparity gives the next one)'
            )
        return max_disparity_px

    def check_inputs(self, left: Tensor, right: Tensor, max_disparity_px: int | None) -> int:
        """Validate padded inputs; return the maximum disparity to run at."""
        if left.dim() != 4 or left.shape[1] != 3:
            raise InputError(f'left: expected shape (B, 3, H, W), got {tuple(left.shape)}')
        if right.shape != left.shape:
            raise InputError(
                f'right: expected the shape of left {tuple(left.shape)}, got {tuple(right.shape)}'
            )
        height, width = left.shape[-2:]
        if height % self.stride or width % self.stride or min(height, width) == 0:
            raise InputError(
                f'{self.variant}: H and W must be multiples of {self.stride}, got {height}x{width}'
                ' (acv_core.models.run_network pads any size)'
            )
        if self.training and self.attention_only and self.freeze_attention:
            raise InputError('attention_only and freeze_attention cannot both be set in training')
        if max_disparity_px is None:
            return self.max_disparity_px
        return self.check_max_disparity(max_disparity_px)

    def both_sides(self, module: nn.Module, left: Tensor, right: Tensor) -> tuple[Any, Any]:
        """``(module(left), module(right))``; one batched call in eval mode if allowed.

        ``module`` returns a tensor or a NamedTuple of tensors (split along the batch).
        """
        if self.training or not self.batch_sides_in_eval:
            return module(left), module(right)
        both = module(torch.cat((left, right), dim=0))
        batch = left.shape[0]
        if isinstance(both, Tensor):
            return both[:batch], both[batch:]
        return type(both)(*(t[:batch] for t in both)), type(both)(*(t[batch:] for t in both))

    def add_patch_matching(self) -> None:
        """Register the MAPM convs ``patch``, ``patch_l1``, ``patch_l2``, ``patch_l3``."""
        self.patch = patch_conv(NUM_GROUPS, 1)
        self.patch_l1 = patch_conv(GROUP_SPLIT[0], GROUP_DILATIONS[0])
        self.patch_l2 = patch_conv(GROUP_SPLIT[1], GROUP_DILATIONS[1])
        self.patch_l3 = patch_conv(GROUP_SPLIT[2], GROUP_DILATIONS[2])

    def match_features(
        self, left: Tensor, right: Tensor, num_disparities: int
    ) -> tuple[TrunkFeatures, TrunkFeatures, Tensor]:
        """Trunk on each image, group-wise correlation and MAPM.

        The trunk runs once per image, so that train-mode batch statistics are per image;
        with ``batch_sides_in_eval`` an eval-mode network runs both images as one batch
        (the same result, with better use of the convolution kernels).

        Returns:
            the left and right trunk features and the MAPM volume (B, 40, D, H/s, W/s).
        """
        with record_function('features'):
            features_left, features_right = self.both_sides(self.feature_extraction, left, right)
        with record_function('cost_volumes'):
            correlation = groupwise_correlation_volume(
                features_left.correlation, features_right.correlation, num_disparities, NUM_GROUPS
            )
            patch_volume = adaptive_patch_matching(
                correlation, self.patch, (self.patch_l1, self.patch_l2, self.patch_l3)
            )
        return features_left, features_right, patch_volume
