"""Inference-time rewrites of a network: the same disparities, in less time.

:func:`optimize_for_inference` returns an eval-only copy of a network (the original, its
``state_dict`` and its training behaviour are untouched) with:

- **BatchNorm folded** into the convolution before it (``Conv2d``, ``Conv3d``,
  ``ConvTranspose2d``/``3d`` followed by a BatchNorm in an ``nn.Sequential``, or paired in a
  module's ``CONV_NORM_PAIRS``): with running
  statistics, ``BN(conv(x)) = conv'(x)`` where ``w' = w * g / sqrt(var + eps)`` per output
  channel and ``b' = beta + (b - mean) * g / sqrt(var + eps)``.
- **convolutions through oneDNN** on CPU float32 (:class:`FusedConv`), with the ReLU that
  follows fused into the kernel. PyTorch's own dispatch sends a 3D convolution whose
  ``N * C * D * H`` is below 20480 (the 1/8 and 1/32 levels of ACVNet-Fast's attention
  hourglass, for example) to a reference implementation several times slower.
- **transposed convolutions through oneDNN** (:class:`FusedConvTranspose`): PyTorch runs
  every float32 ``ConvTranspose3d`` on CPU through ``slow_conv_transpose3d``, about 2.7x
  slower than oneDNN's kernel on the hourglasses' upsampling layers.
- **the full-resolution refinement's residual blocks through oneDNN**
  (:class:`FusedResidualBlock`): their leaky ReLUs and the residual addition fused into the
  convolutions (at 384x1248 a block took 66 ms against 151 ms, two loaded cores).
- **windowed attention through** :func:`torch.nn.functional.scaled_dot_product_attention`
  (:class:`SdpaWindowAttention3d`, a fused kernel, about twice as fast on CPU).
- ``channels_last`` / ``channels_last_3d`` convolution weights, so that oneDNN keeps its
  activations in NHWC / NDHWC instead of reordering them around every convolution;
- optionally :func:`torch.compile` (off by default).

Results equal the original network's within float32 rounding (the folded weights are
rounded once); :mod:`test.test_optimize` checks this on random weights. Under autocast and
on other devices the rewritten modules fall back to the ordinary PyTorch functions.
"""

from __future__ import annotations

import copy
import functools
import itertools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from acv_core.errors import InputError
from acv_core.nets.acvnet_fast import ACVNetFast
from acv_core.nets.layers import WindowAttention3d
from acv_core.nets.refinement import FullResolutionRefinement, ResidualBlock

__all__ = [
    'ContiguousOutputs',
    'FusedConv',
    'FusedConvTranspose',
    'FusedResidualBlock',
    'InferenceOptions',
    'SdpaWindowAttention3d',
    'fold_batch_norm',
    'fuse_convolutions',
    'fuse_residual_blocks',
    'onednn_available',
    'optimize_for_inference',
    'to_channels_last',
    'use_sdpa_attention',
]

_CONVS = (nn.Conv2d, nn.Conv3d, nn.ConvTranspose2d, nn.ConvTranspose3d)
_NORMS = (nn.BatchNorm2d, nn.BatchNorm3d)
_ConvModule = nn.Conv2d | nn.Conv3d | nn.ConvTranspose2d | nn.ConvTranspose3d


@dataclass(frozen=True)
class InferenceOptions:
    """Which rewrites :func:`optimize_for_inference` applies (defaults: the measured wins)."""

    fold_batch_norm: bool = True
    fuse_convolutions: bool = True
    sdpa_attention: bool = True
    channels_last: bool = True
    compile: bool = False


# --------------------------------------------------------------------------------------
# BatchNorm folding


def _folded(conv: _ConvModule, norm: nn.BatchNorm2d | nn.BatchNorm3d) -> _ConvModule:
    """A new convolution equal to ``norm(conv(x))`` for an eval-mode ``norm``."""
    if norm.running_mean is None or norm.running_var is None:
        raise InputError('BatchNorm without running statistics cannot be folded')
    transposed = isinstance(conv, nn.ConvTranspose2d | nn.ConvTranspose3d)
    if transposed and conv.groups != 1:
        raise InputError('folding BatchNorm into a grouped transposed convolution')
    with torch.no_grad():
        gamma = norm.weight if norm.weight is not None else torch.ones_like(norm.running_var)
        beta = norm.bias if norm.bias is not None else torch.zeros_like(norm.running_var)
        scale = gamma / torch.sqrt(norm.running_var + norm.eps)  # per output channel
        shape = [1] * conv.weight.dim()
        shape[1 if transposed else 0] = -1
        weight = conv.weight * scale.view(shape)
        bias = conv.bias if conv.bias is not None else torch.zeros_like(norm.running_mean)
        bias = beta + (bias - norm.running_mean) * scale
        folded = copy.deepcopy(conv)
        folded.weight = nn.Parameter(weight.detach().clone(), requires_grad=False)
        folded.bias = nn.Parameter(bias.detach().clone(), requires_grad=False)
    return folded


def fold_batch_norm(module: nn.Module) -> int:
    """Fold every ``(conv, BatchNorm)`` pair of an ``nn.Sequential``, and the pairs a module
    names in its ``CONV_NORM_PAIRS`` (attribute names, the BatchNorm applied right after the
    convolution in its ``forward``), in place; return the count.

    The BatchNorm becomes an ``nn.Identity``, so module indices (and the Sequential's
    length) stay as they were. Only for inference: the module no longer trains like the
    original.
    """
    count = 0
    for parent in module.modules():
        for name, norm_name in getattr(parent, 'CONV_NORM_PAIRS', ()):
            conv, norm = getattr(parent, name), getattr(parent, norm_name)
            if (isinstance(conv, _CONVS) and isinstance(norm, _NORMS)
                    and norm.num_features == conv.out_channels):
                setattr(parent, name, _folded(conv, norm))
                setattr(parent, norm_name, nn.Identity())
                count += 1
        if not isinstance(parent, nn.Sequential):
            continue
        children = list(parent.named_children())
        for (name, conv), (norm_name, norm) in itertools.pairwise(children):
            if isinstance(conv, _CONVS) and isinstance(norm, _NORMS):
                if norm.num_features != conv.out_channels:
                    continue
                setattr(parent, name, _folded(conv, norm))
                setattr(parent, norm_name, nn.Identity())
                count += 1
    return count


# --------------------------------------------------------------------------------------
# Convolutions through oneDNN


@functools.cache
def onednn_available() -> bool:
    """Whether this PyTorch build has the oneDNN fused-convolution operator."""
    try:
        op = torch.ops.mkldnn._convolution_pointwise
        probe = torch.zeros(1, 1, 4, 4)
        op(probe, torch.ones(1, 1, 3, 3), None, [1, 1], [1, 1], [1, 1], 1, 'relu', [], '')
    except (AttributeError, RuntimeError):
        return False
    return bool(torch.backends.mkldnn.is_available())  # type: ignore[no-untyped-call]


def _onednn_eligible(x: Tensor, weight: Tensor) -> bool:
    return (
        x.device.type == 'cpu'
        and x.dtype == torch.float32
        and weight.dtype == torch.float32
        and not torch.is_autocast_enabled('cpu')
        and onednn_available()
    )


class _FrozenConv(nn.Module):
    """Frozen copy of a convolution's parameters and geometry, plus a ReLU flag."""

    #: Transposed weights are (in, out / groups, ...), ordinary ones (out, in / groups, ...).
    transposed = False

    def __init__(self, conv: _ConvModule, *, relu: bool) -> None:
        super().__init__()
        if conv.padding_mode != 'zeros' or isinstance(conv.padding, str):
            raise InputError(f'{type(self).__name__} needs explicit zero padding')
        self.weight = nn.Parameter(conv.weight.detach().clone(), requires_grad=False)
        self.bias = (
            None
            if conv.bias is None
            else nn.Parameter(conv.bias.detach().clone(), requires_grad=False)
        )
        self.stride = [int(s) for s in conv.stride]
        self.padding = [int(p) for p in conv.padding]
        self.dilation = [int(d) for d in conv.dilation]
        self.groups = int(conv.groups)
        self.relu = relu

    def extra_repr(self) -> str:
        first, second = int(self.weight.shape[0]), int(self.weight.shape[1]) * self.groups
        in_channels, out_channels = (first, second) if self.transposed else (second, first)
        return (
            f'{in_channels}, {out_channels}, kernel_size={tuple(self.weight.shape[2:])}, '
            f'stride={tuple(self.stride)}, relu={self.relu}'
        )

    def _finish(self, y: Tensor) -> Tensor:
        return F.relu(y, inplace=True) if self.relu else y


class FusedConv(_FrozenConv):
    """A (BN-folded) ``Conv2d`` / ``Conv3d`` with an optional fused ReLU.

    On CPU with float32 tensors outside autocast it runs oneDNN's convolution with the ReLU
    as a post-op, whatever the tensor sizes; otherwise ``F.conv2d`` / ``F.conv3d`` and
    ``F.relu``. Parameters are frozen (inference only).
    """

    def __init__(self, conv: nn.Conv2d | nn.Conv3d, *, relu: bool) -> None:
        super().__init__(conv, relu=relu)
        self._functional: Callable[..., Tensor] = (
            F.conv3d if isinstance(conv, nn.Conv3d) else F.conv2d
        )

    def forward(self, x: Tensor) -> Tensor:
        if _onednn_eligible(x, self.weight):
            out: Tensor = torch.ops.mkldnn._convolution_pointwise(
                x, self.weight, self.bias, self.padding, self.stride, self.dilation,
                self.groups, 'relu' if self.relu else 'none', [], '',
            )
            return out
        return self._finish(self._functional(
            x, self.weight, self.bias, self.stride, self.padding, self.dilation, self.groups
        ))


class FusedConvTranspose(_FrozenConv):
    """A (BN-folded) ``ConvTranspose2d`` / ``ConvTranspose3d`` run by oneDNN on CPU float32,
    with an optional fused ReLU; otherwise ``F.conv_transpose2d`` / ``3d``. Frozen."""

    transposed = True

    def __init__(self, conv: nn.ConvTranspose2d | nn.ConvTranspose3d, *, relu: bool) -> None:
        super().__init__(conv, relu=relu)
        self.output_padding = [int(p) for p in conv.output_padding]
        self._functional: Callable[..., Tensor] = (
            F.conv_transpose3d if isinstance(conv, nn.ConvTranspose3d) else F.conv_transpose2d
        )

    def forward(self, x: Tensor) -> Tensor:
        if _onednn_eligible(x, self.weight):
            out: Tensor = torch.ops.mkldnn._convolution_transpose_pointwise(
                x, self.weight, self.bias, self.padding, self.output_padding, self.stride,
                self.dilation, self.groups, 'relu' if self.relu else 'none', [], '',
            )
            return out
        return self._finish(self._functional(
            x, self.weight, self.bias, self.stride, self.padding, self.output_padding,
            self.groups, self.dilation,
        ))


def _trailing_conv(module: nn.Module) -> _FrozenConv | None:
    """The fused convolution a module ends with (identities after it skipped), if any."""
    if isinstance(module, _FrozenConv):
        return module
    if not isinstance(module, nn.Sequential):
        return None
    for child in reversed(list(module.children())):
        if not isinstance(child, nn.Identity):
            return _trailing_conv(child)
    return None


def _fused(conv: nn.Module) -> _FrozenConv | None:
    """The fused replacement of a zero-padded (transposed) convolution, else None."""
    if not isinstance(conv, _CONVS) or conv.padding_mode != 'zeros':
        return None
    if isinstance(conv, nn.ConvTranspose2d | nn.ConvTranspose3d):
        return FusedConvTranspose(conv, relu=False)
    if isinstance(conv.padding, str):
        return None
    return FusedConv(conv, relu=False)


def fuse_convolutions(module: nn.Module) -> int:
    """Replace the (transposed) convolutions inside every ``nn.Sequential`` by :class:`FusedConv`
    / :class:`FusedConvTranspose`, in place.

    A ``ReLU`` right after a convolution (directly, or after a nested Sequential that ends in
    one, such as a folded conv-BN) is fused into it and replaced by ``nn.Identity``.
    Convolutions outside Sequentials are left alone: their owners may read their attributes
    (MAPM's depthwise convolutions). Returns the number of convolutions replaced.
    """
    count = 0
    for parent in list(module.modules()):
        if not isinstance(parent, nn.Sequential):
            continue
        for name, child in list(parent.named_children()):
            fused = _fused(child)
            if fused is not None:
                setattr(parent, name, fused)
                count += 1
    for parent in list(module.modules()):
        if not isinstance(parent, nn.Sequential):
            continue
        for (_, child), (relu_name, relu) in itertools.pairwise(list(parent.named_children())):
            target = _trailing_conv(child)
            if isinstance(relu, nn.ReLU) and target is not None and not target.relu:
                target.relu = True
                setattr(parent, relu_name, nn.Identity())
    return count


def _norms_folded(block: ResidualBlock) -> bool:
    """Whether both BatchNorms of a residual block were folded into its convolutions."""
    return isinstance(block.bn1, nn.Identity) and isinstance(block.bn2, nn.Identity)


class FusedResidualBlock(nn.Module):
    """A :class:`~acv_core.nets.refinement.ResidualBlock` of the full-resolution refinement with
    its BatchNorms folded, ``leaky_relu(x + conv2(leaky_relu(conv1(x))))``: on CPU float32
    outside autocast, oneDNN runs the first convolution with its leaky ReLU fused and the
    second with the addition of ``x`` fused (oneDNN fuses no activation after an addition,
    so the last leaky ReLU runs in place); otherwise ``F.conv2d``. Frozen."""

    def __init__(self, block: ResidualBlock) -> None:
        super().__init__()
        if not _norms_folded(block):
            raise InputError('FusedResidualBlock needs its BatchNorms folded first')
        self.conv1 = _FrozenConv(block.conv1, relu=False)
        self.conv2 = _FrozenConv(block.conv2, relu=False)
        self.slope = float(block.SLOPE)

    def forward(self, x: Tensor) -> Tensor:
        first, second = self.conv1, self.conv2
        if _onednn_eligible(x, first.weight):
            y = torch.ops.mkldnn._convolution_pointwise(
                x, first.weight, first.bias, first.padding, first.stride, first.dilation,
                first.groups, 'leaky_relu', [self.slope], '')
            out: Tensor = torch.ops.mkldnn._convolution_pointwise.binary(
                y, x, second.weight, second.bias, second.padding, second.stride,
                second.dilation, second.groups, 'add', None, None, [], None)
            return F.leaky_relu_(out, self.slope)
        y = F.leaky_relu(F.conv2d(x, first.weight, first.bias, first.stride, first.padding,
                                  first.dilation, first.groups), self.slope)
        return F.leaky_relu(x + F.conv2d(y, second.weight, second.bias, second.stride,
                                         second.padding, second.dilation, second.groups),
                            self.slope)


def fuse_residual_blocks(module: nn.Module) -> int:
    """Replace each BatchNorm-folded :class:`~acv_core.nets.refinement.ResidualBlock` inside an
    ``nn.Sequential`` by a :class:`FusedResidualBlock`, in place; return the count."""
    count = 0
    for parent in list(module.modules()):
        if not isinstance(parent, nn.Sequential):
            continue
        for name, child in list(parent.named_children()):
            if isinstance(child, ResidualBlock) and _norms_folded(child):
                setattr(parent, name, FusedResidualBlock(child))
                count += 1
    return count


# --------------------------------------------------------------------------------------
# Attention


class SdpaWindowAttention3d(WindowAttention3d):
    """:class:`~acv_core.nets.layers.WindowAttention3d` computing its softmax attention with
    :func:`torch.nn.functional.scaled_dot_product_attention` (same parameters and result)."""

    @classmethod
    def from_module(cls, module: WindowAttention3d) -> SdpaWindowAttention3d:
        new = cls(
            module.channels,
            num_heads=module.num_heads,
            window=module.window,
            official_mask=module.official_mask,
        )
        new.load_state_dict(module.state_dict())
        new.to(device=module.qkv_3d.weight.device, dtype=module.qkv_3d.weight.dtype)
        return new.train(module.training)

    @torch.compiler.disable  # type: ignore[untyped-decorator]
    def _padding_mask(
        self, like: Tensor, *, height: int, width: int, pad_b: int, pad_r: int, windows_d: int,
        always: bool = False,
    ) -> Tensor | None:
        if always:  # a traced export: built in the graph, from its sizes
            return super()._padding_mask(like, height=height, width=width, pad_b=pad_b,
                                         pad_r=pad_r, windows_d=windows_d, always=True)
        # The mask depends only on the sizes: built once per size, not once per frame (and
        # outside torch.compile graphs, whose CPU code generation fails on it).
        key = (height, width, pad_b, pad_r, windows_d, like.dtype, like.device)
        cache: dict[tuple[Any, ...], Tensor | None] = self.__dict__.setdefault('_masks', {})
        if key not in cache:
            cache[key] = super()._padding_mask(
                like, height=height, width=width, pad_b=pad_b, pad_r=pad_r, windows_d=windows_d
            )
        return cache[key]

    def attend(self, query: Tensor, key: Tensor, value: Tensor, mask: Tensor | None) -> Tensor:
        # (B, N, heads, T, d) -> (B * N, heads, T, d): the fused kernels take 4D inputs.
        batch, windows, heads, tokens, head_dim = query.shape
        flat = (batch * windows, heads, tokens, head_dim)
        attn_mask = None
        if mask is not None:
            attn_mask = mask.to(query.dtype).expand(batch, windows, 1, tokens, tokens)
            attn_mask = attn_mask.reshape(batch * windows, 1, tokens, tokens)
        out = F.scaled_dot_product_attention(
            query.reshape(flat), key.reshape(flat), value.reshape(flat),
            attn_mask=attn_mask, scale=self.scale,
        )
        return out.view(batch, windows, heads, tokens, head_dim)


def use_sdpa_attention(module: nn.Module) -> int:
    """Swap every :class:`WindowAttention3d` for :class:`SdpaWindowAttention3d`, in place."""
    count = 0
    for parent in list(module.modules()):
        for name, child in list(parent.named_children()):
            if type(child) is WindowAttention3d:
                setattr(parent, name, SdpaWindowAttention3d.from_module(child))
                count += 1
    return count


# --------------------------------------------------------------------------------------
# Memory format and the whole pass


def to_channels_last(module: nn.Module) -> int:
    """Store 4D / 5D convolution weights as channels_last / channels_last_3d, in place.

    oneDNN then produces channels-last activations, which the following convolutions take
    without a reorder; ACVNet-Fast builds its sparse ACV and the full-resolution refinement its
    stem's input channels-last too (``channels_last_volume``, ``channels_last_input``).
    """
    count = 0
    for sub in module.modules():
        if isinstance(sub, FullResolutionRefinement):
            sub.channels_last_input = True
        if isinstance(sub, ACVNetFast):
            sub.channels_last_volume = True
        weight = getattr(sub, 'weight', None)
        if not isinstance(sub, (_FrozenConv, *_CONVS)) or weight is None:
            continue
        fmt = torch.channels_last if weight.dim() == 4 else torch.channels_last_3d
        with torch.no_grad():
            sub.weight = nn.Parameter(
                weight.detach().contiguous(memory_format=fmt), requires_grad=False
            )
        count += 1
    return count


class ContiguousOutputs(nn.Module):
    """Runs ``module`` and returns its tensors (or NamedTuple of tensors) contiguous.

    With channels-last weights the 2D trunk produces NHWC features; the cost-volume code
    indexes them along width and disparity, which is faster on contiguous NCHW data.
    """

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module

    def forward(self, x: Tensor) -> Any:
        out = self.module(x)
        if isinstance(out, Tensor):
            return out.contiguous()
        if isinstance(out, tuple) and hasattr(out, '_fields'):
            return type(out)(*(t.contiguous() if isinstance(t, Tensor) else t for t in out))
        return out


#: Children of the networks whose outputs feed the cost volumes.
_FEATURE_MODULES = ('feature_extraction', 'concatconv')


def optimize_for_inference(
    model: nn.Module, options: InferenceOptions | None = None
) -> nn.Module:
    """An eval-mode, frozen copy of ``model`` with the rewrites of ``options`` applied.

    The copy has the original's class, attributes and ``forward`` (so
    :func:`acv_core.nets.builder.run_network` accepts it) but a different ``state_dict``: save the
    original, not the copy. With ``options.compile`` the copy's ``forward`` is wrapped by
    :func:`torch.compile` (it compiles on the first call, per input size).
    """
    opts = options or InferenceOptions()
    optimized = copy.deepcopy(model).eval()
    if opts.fold_batch_norm:
        fold_batch_norm(optimized)
    if opts.fuse_convolutions:
        fuse_residual_blocks(optimized)
        fuse_convolutions(optimized)
    if opts.sdpa_attention:
        use_sdpa_attention(optimized)
    if opts.channels_last:
        to_channels_last(optimized)
        for name in _FEATURE_MODULES:
            child = getattr(optimized, name, None)
            if isinstance(child, nn.Module):
                setattr(optimized, name, ContiguousOutputs(child))
    for param in optimized.parameters():
        param.requires_grad_(False)
    if opts.compile:
        compiled: Any = torch.compile(optimized.forward, dynamic=False)
        optimized.forward = compiled
    return optimized
