"""Cost volumes: group-wise correlation, concatenation, the sparse concatenation volume of
ACVNet-Fast and multi-level adaptive patch matching (MAPM), with the sampling along the
disparity axis they need. Shapes ``(B, C, D, H, W)``, D the disparity (or hypothesis) axis.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from contextvars import ContextVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from acv_core.errors import InputError

__all__ = [
    'adaptive_patch_matching',
    'concat_volume',
    'export_forms',
    'exporting',
    'groupwise_correlation_volume',
    'patch_conv',
    'planar_depthwise_conv',
    'sample_along_disparity',
    'sparse_concat_volume',
    'uniform_hypotheses',
]

# --------------------------------------------------------------------------------------
# Export-friendly forms

_EXPORT_FORMS: ContextVar[bool] = ContextVar('acv_export_forms', default=False)


@contextlib.contextmanager
def export_forms(enabled: bool = True) -> Iterator[None]:
    """Within this block the cost volumes use their export-friendly forms: the same
    values (float rounding aside), built from pads, slices and a stack, one per disparity,
    instead of an ``unfold`` view that ONNX and OpenVINO cannot trace. A network exported by
    :mod:`acv_core.inference.export` is traced inside it."""
    token = _EXPORT_FORMS.set(enabled)
    try:
        yield
    finally:
        _EXPORT_FORMS.reset(token)


def exporting() -> bool:
    """Whether the export-friendly forms are in use: inside :func:`export_forms` or while
    ``torch.onnx.export`` traces."""
    return _EXPORT_FORMS.get() or bool(torch.onnx.is_in_onnx_export())


def _shifted_right(right: Tensor, disparity: int) -> Tensor:
    """``right[..., x - disparity]``, zeros for x < disparity (B, C, H, W): a pad and a
    slice, which every exporter takes."""
    if disparity == 0:
        return right
    width = right.shape[-1]
    return F.pad(right, (disparity, 0))[..., :width]


def _groupwise_correlation_stacked(left: Tensor, right: Tensor, num_disparities: int,
                                   num_groups: int) -> Tensor:
    """:func:`groupwise_correlation_volume`'s export form: one group-wise mean of products
    per disparity, stacked."""
    batch, channels, height, width = left.shape
    per_group = channels // num_groups
    planes = [
        (left * _shifted_right(right, d)).view(batch, num_groups, per_group, height, width)
        .mean(2)
        for d in range(num_disparities)
    ]
    return torch.stack(planes, dim=2)


def _concat_stacked(left: Tensor, right: Tensor, num_disparities: int) -> Tensor:
    """:func:`concat_volume`'s export form: the shifted right features stacked."""
    shifted = torch.stack([_shifted_right(right, d) for d in range(num_disparities)], dim=2)
    repeated = left.unsqueeze(2).expand(-1, -1, num_disparities, -1, -1)
    return torch.cat((repeated, shifted), dim=1)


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
    if exporting():
        return _groupwise_correlation_stacked(left, right, num_disparities, num_groups)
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
    if exporting():
        return _concat_stacked(left, right, num_disparities)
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
    # The kernel's shape is the module's and the volume's depth (fixed by its range), never
    # the image size's: as plain integers they stay constants in a traced graph.
    channels, depth = conv.groups, int(depth)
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
    left: Tensor, right: Tensor, hypotheses: Tensor, weights: Tensor, *,
    channels_last: bool = False,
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
        channels_last: outside training and export, write the volume straight into
            channels-last-3d memory (the same values), for channels-last convolutions.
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
    if channels_last and not exporting() and not torch.is_grad_enabled():
        volume = torch.empty((batch, 2 * channels, count, height, width), dtype=torch.float32,
                             device=right.device, memory_format=torch.channels_last_3d)
        torch.mul(left.float().unsqueeze(2), attention, out=volume[:, :channels])
        torch.mul(sampled, attention, out=volume[:, channels:])
        return volume
    return torch.cat((left.float().unsqueeze(2) * attention, sampled * attention), dim=1)
