"""Layers shared by ACVNet and ACVNet-Fast: conv-BN(-ReLU), the residual block, the
feature trunk, the windowed 3D self-attention and the 3D hourglass.

Conv-BN(-ReLU) layers are nested ``nn.Sequential`` so that state_dict keys follow the
official ACVNet checkpoint (``<name>.0.0.weight`` for a conv inside a conv-BN inside a
conv-BN-ReLU). Reference: Xu et al., "Attention Concatenation Volume for Accurate and
Efficient Stereo Matching", CVPR 2022; layer semantics follow the official ACVNet code as
specified in ``acvnet-spec.md``. Shapes are written ``(B, C, D, H, W)`` with D the
disparity (or hypothesis) axis.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from acv_core.errors import InputError
from acv_core.nets.volumes import exporting

__all__ = [
    'BasicBlock',
    'FeatureTrunk',
    'Hourglass3d',
    'TrunkFeatures',
    'WindowAttention3d',
    'classifier_head',
    'conv_bn_2d',
    'conv_bn_3d',
    'conv_pair_3d',
    'init_weights',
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
        self, like: Tensor, *, height: int, width: int, pad_b: int, pad_r: int, windows_d: int,
        always: bool = False,
    ) -> Tensor | None:
        """(1, N, 1, T, T) additive mask, or None when nothing is to be masked; ``always``:
        the mask even then (zero where nothing is masked), built from the sizes alone, as a
        traced graph that holds for every size needs it."""
        if not always:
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
        if always and self.official_mask:
            # the official rule masks only when both sides are padded
            plane = plane * ((pad_b > 0) & (pad_r > 0))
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
        # An export traces one size: its graph pads, masks and crops whatever the padding
        # (possibly none), so that it holds for every size.
        generic = exporting()
        if pad_b or pad_r or generic:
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
            query, height=height, width=width, pad_b=pad_b, pad_r=pad_r, windows_d=nd,
            always=generic,
        )
        attended = self.attend(query, key, value, mask)  # (B, N, heads, T, head_dim)

        out = attended.view(batch, nd, nh, nw, heads, wd, wh, ww, head_dim)
        out = out.permute(0, 4, 8, 1, 5, 2, 6, 3, 7).reshape(batch, channels, depth, height, width)
        if pad_b or pad_r or generic:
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
