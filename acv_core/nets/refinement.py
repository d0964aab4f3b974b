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

It also proposes the disparities of the neighbours (propagation, as PatchMatch does): the
25 candidates are ``d`` itself and ``d`` at the 8 neighbours 3 px, 9 px and 27 px away.
Each candidate's photometric cost (as above, 25 channels) and its difference to ``d``
(/32, 25 channels) are inputs too. Near a depth edge the network's disparity is smeared
across it; a neighbour on the right side of the edge holds the right value, and its cost
says so. The 27 px ring reaches past the widest smears and across a small object.

Each of the 34 warped views (9 shifts, 25 candidates) is also compared with the left image
by zero-mean normalised cross-correlation over 7x7 windows of grey (34 channels). The mean
absolute difference above is thrown off by a gain or an offset between the cameras, and on
real pairs it is. On the Middlebury pair, the best of -4..4 px around ``d`` (steps of 1/4 px)
by the difference alone puts 75 % of the textured pixels within 1 px of the truth, the
network 88 %, and a 5x5 or 9x9 correlation alone 91-92 % (7x7 lies between them).

With ``wide_correlations=True`` the correlations of 10 more views, the right image warped at
``d + s`` for ``s`` in -12, -10, -8, -6, -5, 5, 6, 8, 10 and 12 px
(:data:`WIDE_SHIFTS_PX`), are inputs too (the last 10 channels). On the Middlebury pair most
of the network's misses are 3-12 px off, beyond the cost's reach; these let the module see
where a better match lies and take a candidate there. The layout is told by the weights
(:func:`layout_of`), and every loader builds the module to fit (:func:`refinement_for`).

A 3x3 convolution to 16 channels, six residual blocks with dilations 1, 2, 4, 8, 16 and 1
(receptive field about 130 px), then two 3x3 convolutions: one gives a weight for each
candidate (a softmax), the other a residual ``r``. The output is
``relu(sum_k w_k d_k + 4 r)`` px. The residual starts at zero and the weights at 94 % on
``d`` itself. 46,810 parameters (48,250 with the wide correlations); on a 2-core CPU it
takes about 25 % of a 256x512 frame and 26 % of a 384x1248 one (``acv-stereo bench``, stage
``full_refinement``), the wide correlations about a tenth more.

It is trained on its own, the network frozen (:mod:`acv_core.training.refinement`): the
loss is taken only where the truth lies within ``--span`` px of ``d`` (48 by default: far
enough to cover a smeared edge, not so far that it learns to guess where the network has no
idea; the shipped module's last run used 12, which trades a little EPE for bad-3).

Weights of earlier layouts do not load into this module: the first had no candidates
(version ``+fullres7000`` and before), the second 17 (rings 3 and 9 px, ``+fullres13500``),
the third these 25 without the correlations (``+fullres17000``, ``+fullres19000``).
:func:`upgrade_state` turns any of them, and the layout without the wide correlations,
into a starting point for ``acv-stereo train-refinement --init-refinement`` (with
``--wide-correlations`` for the wide layout).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from acv_core.nets.volumes import exporting

__all__ = [
    'CORRELATION_VARIANCE_FLOOR',
    'CORRELATION_WINDOW_PX',
    'COST_SHIFTS_PX',
    'EARLIER_LAYOUTS',
    'LAYOUT',
    'PROPAGATION_OFFSETS_PX',
    'PROPAGATION_RADII_PX',
    'RUNNABLE_LAYOUTS',
    'RUNNABLE_WORDS',
    'WIDE_LAYOUT',
    'WIDE_SHIFTS_PX',
    'FullResolutionRefinement',
    'Layout',
    'ResidualBlock',
    'candidate_count',
    'describe_layout',
    'is_runnable_layout',
    'layout_of',
    'layout_words',
    'refinement_for',
    'upgrade_state',
    'warp_all_to_left',
    'warp_to_left',
    'window_correlation',
]

#: Offsets (px) about the disparity at which the photometric cost is sampled.
COST_SHIFTS_PX: tuple[float, ...] = (-4.0, -3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0, 4.0)
#: Disparity scale of the input channel and of the residual (px per unit / 8).
DISPARITY_SCALE_PX = 32.0
RESIDUAL_SCALE_PX = DISPARITY_SCALE_PX / 8.0
DILATIONS: tuple[int, ...] = (1, 2, 4, 8, 16, 1)
CHANNELS = 16
#: Distances (px) of the rings of 8 neighbours whose disparities are candidates. The second
#: layout had the first two.
PROPAGATION_RADII_PX: tuple[int, ...] = (3, 9, 27)
#: (dy, dx) of the candidate disparities, px: ``d`` itself, then the 8 neighbours of each
#: ring, ring by ring (so an earlier layout's candidates come first, in the same order).
PROPAGATION_OFFSETS_PX: tuple[tuple[int, int], ...] = ((0, 0), *(
    (dy * radius, dx * radius) for radius in PROPAGATION_RADII_PX for dy in (-1, 0, 1)
    for dx in (-1, 0, 1) if (dy, dx) != (0, 0)))
#: Initial logit of ``d`` itself among the candidates (the others start at 0): 94 % weight.
CENTRE_LOGIT = 6.0
#: Initial logit of the candidates :func:`upgrade_state` adds to a trained module: low enough
#: that its output hardly moves (each gets about 0.04 % of the weight where the trained module
#: keeps ``d``), high enough to learn.
ADDED_CANDIDATE_LOGIT = -2.0
#: Side (px) of the windows over which the photometric costs are averaged.
_COST_WINDOW_PX = 3
#: Side (px) of the windows of the normalised cross-correlation inputs.
CORRELATION_WINDOW_PX = 7
#: Added to each window's grey variance (normalised units squared; one grey level is about
#: 0.017 units, so this is about 0.6 grey levels squared): a flat window correlates near 0.
CORRELATION_VARIANCE_FLOOR = 1e-4
#: Offsets (px) about the disparity of the wide window correlations (``wide_correlations``):
#: beyond the cost's -4..4 px, where most of the network's misses on real pairs lie.
WIDE_SHIFTS_PX: tuple[float, ...] = (-12.0, -10.0, -8.0, -6.0, -5.0, 5.0, 6.0, 8.0, 10.0, 12.0)


class Layout(NamedTuple):
    """The inputs a refinement state dict was made for."""

    #: Candidate disparities (0: none, the first layout).
    candidates: int
    #: The window correlations of the 9 shifts and the candidates.
    correlations: bool
    #: The window correlations at :data:`WIDE_SHIFTS_PX`.
    wide: bool = False


#: The earlier layouts :func:`upgrade_state` continues: the first (no candidates), the second
#: (rings 3 and 9 px) and the third (rings 3, 9 and 27 px, no correlations).
EARLIER_LAYOUTS: tuple[Layout, ...] = (Layout(0, False), Layout(17, False), Layout(25, False))
_REACH = max(PROPAGATION_RADII_PX)
#: Input channels before the candidates' (the first layout's all), for :func:`upgrade_state`.
_FIRST_LAYOUT_INPUTS = 3 + 3 + 3 + 1 + 1 + len(COST_SHIFTS_PX)
#: Correlation inputs: one per cost shift and one per candidate.
_CORRELATIONS = len(COST_SHIFTS_PX) + len(PROPAGATION_OFFSETS_PX)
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


def warp_all_to_left(right: Tensor, disparities: Tensor) -> Tensor:
    """The right image (B, C, H, W) warped at each of K disparity maps (B, K, H, W), as
    :func:`warp_to_left` warps it at each (the same coordinates up to float rounding), in one
    sampling: (B, C, K, H, W). The K grids are stacked along the rows of one grid, built by
    broadcasting (an interleaving of its x and y planes is a slow copy in the runtimes)."""
    batch, channels, height, width = right.shape
    views = disparities.shape[1]
    xs = torch.arange(width, dtype=disparities.dtype, device=disparities.device)
    ys = torch.arange(height, dtype=disparities.dtype, device=disparities.device)
    to_x = disparities.new_tensor((1.0, 0.0))
    # (H, 2): x -1, y normalised; then x - d scaled into the first coordinate only
    rows = torch.stack((torch.full_like(ys, -1.0), 2.0 * ys / max(height - 1, 1) - 1.0), dim=-1)
    grid = ((xs.view(1, 1, 1, width) - disparities).unsqueeze(-1) * (to_x * (
        2.0 / max(width - 1, 1))) + rows.view(1, 1, height, 1, 2))
    sampled = F.grid_sample(right.to(disparities.dtype),
                            grid.view(batch, views * height, width, 2), mode='bilinear',
                            padding_mode='zeros', align_corners=True)
    return sampled.view(batch, channels, views, height, width)


def _shifted(disparity: Tensor, shifts: tuple[float, ...]) -> Tensor:
    """(B, H, W) -> (B, len(shifts), H, W): ``disparity + s`` for each shift."""
    return disparity.unsqueeze(1) + disparity.new_tensor(shifts).view(1, -1, 1, 1)


def _compare_each(left: Tensor, right: Tensor, disparity: Tensor, warped: Tensor,
                  candidates: Tensor, *, grey: Tensor,
                  windows: tuple[Tensor, Tensor, Tensor]) -> tuple[list[Tensor], list[Tensor]]:
    """The costs and the correlations of the 9 shifts about ``disparity`` and of the
    candidates, one warped view at a time (its correlation's temporaries stay in the CPU's
    cache); ``disparity`` itself (the 0 px shift and the first candidate, ``warped``) is
    compared once."""

    def compare(view: Tensor) -> tuple[Tensor, Tensor]:
        return ((left - view).abs().mean(1, keepdim=True),
                _correlate(windows, grey, view.mean(1, keepdim=True)))

    at_d = compare(warped)
    samples: list[Tensor | None] = [None if s == 0 else disparity + s for s in COST_SHIFTS_PX]
    samples += [None if offset == (0, 0) else candidates[:, k]
                for k, offset in enumerate(PROPAGATION_OFFSETS_PX)]
    costs, correlations = [], []
    for sampled in samples:
        cost_k, correlation_k = (at_d if sampled is None
                                 else compare(warp_to_left(right, sampled)))
        costs.append(cost_k)
        correlations.append(correlation_k)
    return costs, correlations


class ResidualBlock(nn.Module):
    """``leaky_relu(x + bn2(conv2(leaky_relu(bn1(conv1(x))))))``, 3x3 dilated convolutions."""

    #: The BatchNorm after each convolution (folded for inference:
    #: :func:`acv_core.inference.rewrites.fold_batch_norm`).
    CONV_NORM_PAIRS = (('conv1', 'bn1'), ('conv2', 'bn2'))
    #: Negative slope of both leaky ReLUs.
    SLOPE = _SLOPE

    def __init__(self, channels: int, dilation: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=dilation, dilation=dilation,
                               bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=dilation, dilation=dilation,
                               bias=False)
        self.bn2 = nn.BatchNorm2d(channels)

    def forward(self, x: Tensor) -> Tensor:
        y = F.leaky_relu(self.bn1(self.conv1(x)), self.SLOPE)
        return F.leaky_relu(x + self.bn2(self.conv2(y)), self.SLOPE)


def _candidates(disparity: Tensor) -> Tensor:
    """(B, H, W) -> (B, K, H, W): ``disparity`` at each of :data:`PROPAGATION_OFFSETS_PX`,
    edges repeated."""
    height, width = disparity.shape[-2:]
    padded = F.pad(disparity.unsqueeze(1), (_REACH,) * 4, mode='replicate')
    return torch.cat([padded[..., _REACH + dy:_REACH + dy + height,
                             _REACH + dx:_REACH + dx + width]
                      for dy, dx in PROPAGATION_OFFSETS_PX], dim=1)


def _window_sum(x: Tensor, size: int = CORRELATION_WINDOW_PX) -> Tensor:
    """Sum over the ``size`` square about each pixel (odd; default
    :data:`CORRELATION_WINDOW_PX`), zeros outside the image: shifted slices added along the
    rows, then along the columns (on a CPU faster than pooling or depthwise convolutions, and
    as exact). Its export form (:func:`acv_core.nets.volumes.exporting`) is one zero-padded
    average pooling times the window's area: one operator instead of the slices and
    additions."""
    half = size // 2
    if exporting():
        return F.avg_pool2d(x, size, stride=1, padding=half, count_include_pad=True) * (
            size * size)
    return _box_along(_box_along(x, -1, half), -2, half)


def _box_along(x: Tensor, dim: int, half: int) -> Tensor:
    """Each element plus its ``half`` neighbours on either side along ``dim`` (those inside
    the image): shifted slices added in place, no padded copy."""
    total = x.clone()
    length = x.shape[dim]
    for shift in range(1, min(half, length - 1) + 1):
        total.narrow(dim, shift, length - shift).add_(x.narrow(dim, 0, length - shift))
        total.narrow(dim, 0, length - shift).add_(x.narrow(dim, shift, length - shift))
    return total


def window_correlation(grey: Tensor, warped: Tensor) -> Tensor:
    """Zero-mean normalised cross-correlation of ``grey`` (B, 1, H, W) with each channel of
    ``warped`` (B, K, H, W) over :data:`CORRELATION_WINDOW_PX` square windows (of the pixels
    inside the image): (B, K, H, W) in [-1, 1], 1 where the two agree up to a gain and an
    offset, near 0 where either window is flat (:data:`CORRELATION_VARIANCE_FLOOR`)."""
    return _correlate(_grey_windows(grey), grey, warped)


def _window_counts(like: Tensor, size: int = CORRELATION_WINDOW_PX) -> Tensor:
    """(1, 1, H, W): how many pixels of ``like``'s H x W image each ``size`` window of
    :func:`_window_sum` holds, as the product of the rows and the columns it spans (what
    :func:`_window_sum` of ones gives, without summing an image)."""
    half = size // 2

    def spanned(length: int) -> Tensor:
        index = torch.arange(length, dtype=like.dtype, device=like.device)
        return (index + half).clamp_max(length - 1) - (index - half).clamp_min(0) + 1

    height, width = like.shape[-2:]
    return (spanned(height)[:, None] * spanned(width)[None, :]).view(1, 1, height, width)


def _grey_windows(grey: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """What :func:`_correlate` needs of the left grey image, computed once a frame: 1 / the
    pixels in each window (:func:`_window_counts`), each window's mean, and its variance plus
    the floor."""
    inverse_count = 1.0 / _window_counts(grey)
    mean = _window_sum(grey) * inverse_count
    variance = (_window_sum(grey * grey) * inverse_count - mean * mean).clamp_min(0.0)
    return inverse_count, mean, variance + CORRELATION_VARIANCE_FLOOR


def _correlate(windows: tuple[Tensor, Tensor, Tensor], grey: Tensor, warped: Tensor) -> Tensor:
    inverse_count, mean_grey, spread_grey = windows
    mean = _window_sum(warped) * inverse_count
    variance = (_window_sum(warped * warped) * inverse_count - mean * mean).clamp_min(0.0)
    covariance = _window_sum(grey * warped) * inverse_count - mean_grey * mean
    return covariance * torch.rsqrt(spread_grey * (variance + CORRELATION_VARIANCE_FLOOR))


class FullResolutionRefinement(nn.Module):
    """``forward(left, right, disparity, confidence) -> disparity``; see the module
    docstring. Images normalised (B, 3, H, W); disparity (px) and confidence (B, H, W)."""

    def __init__(self, *, wide_correlations: bool = False, channels: int = CHANNELS,
                 dilations: tuple[int, ...] = DILATIONS) -> None:
        super().__init__()
        #: Whether the window correlations at :data:`WIDE_SHIFTS_PX` are inputs too (the
        #: stem's last columns).
        self.wide_correlations = wide_correlations
        #: Assemble the stem's input in channels-last memory outside training and export
        #: (set by :func:`acv_core.inference.rewrites.to_channels_last`, whose channels-last
        #: stem would otherwise reorder the whole 114-channel input first).
        self.channels_last_input = False
        inputs = (_FIRST_LAYOUT_INPUTS + 2 * len(PROPAGATION_OFFSETS_PX) + _CORRELATIONS
                  + (len(WIDE_SHIFTS_PX) if wide_correlations else 0))
        self.stem = nn.Sequential(
            nn.Conv2d(inputs, channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(channels),
            nn.LeakyReLU(_SLOPE),
        )
        self.blocks = nn.Sequential(*[ResidualBlock(channels, d) for d in dilations])
        self.residual = nn.Conv2d(channels, 1, 3, padding=1)
        self.select = nn.Conv2d(channels, len(PROPAGATION_OFFSETS_PX), 3, padding=1)
        _init_heads(self.residual, self.select)

    def forward(self, left: Tensor, right: Tensor, disparity: Tensor,
                confidence: Tensor) -> Tensor:
        disparity = disparity.float()
        left = left.float()
        right = right.float()
        candidates = _candidates(disparity)
        grey = left.mean(1, keepdim=True)
        windows = _grey_windows(grey)
        if exporting():
            # every view at once: one sampling of the right image at all 34 disparities (the
            # shifts about d, then the candidates) and one of its grey at the wide shifts;
            # their costs and correlations in one tensor each. One view at a time, the
            # runtimes ran 34 samplings (each grid's x and y planes joined by a slow copy)
            # and 68 channel means: about 0.23 s of OpenVINO's 1.65 s int8 forward at
            # 384x1248, 0.08 s this way
            views = warp_all_to_left(right, torch.cat(
                (_shifted(disparity, COST_SHIFTS_PX), candidates), dim=1))  # (B, 3, 34, H, W)
            warped = views[:, :, COST_SHIFTS_PX.index(0.0)]
            costs = [(left.unsqueeze(2) - views).abs().mean(1)]
            greys = [views.mean(1)]
            if self.wide_correlations:
                greys.append(warp_all_to_left(right.mean(1, keepdim=True),
                                              _shifted(disparity, WIDE_SHIFTS_PX))[:, 0])
            correlations = [_correlate(windows, grey, torch.cat(greys, dim=1))]
        else:
            warped = warp_to_left(right, disparity)
            costs, correlations = _compare_each(left, right, disparity, warped, candidates,
                                                grey=grey, windows=windows)
            if self.wide_correlations:
                # correlations only, of the grey right view warped (the mean of the warped
                # channels, a third of the work): the cost is for the module's reach
                grey_right = right.mean(1, keepdim=True)
                correlations += [_correlate(windows, grey, warp_to_left(grey_right,
                                                                         disparity + s))
                                 for s in WIDE_SHIFTS_PX]
        # the 3x3 mean of the pixels inside the image (average pooling without the padding,
        # as window sums: on a CPU several times faster than the pooling kernel)
        cost = _window_sum(torch.cat(costs, dim=1), _COST_WINDOW_PX) / _window_counts(
            left, _COST_WINDOW_PX)
        parts = [left, warped, left - warped, disparity.unsqueeze(1) / DISPARITY_SCALE_PX,
                 confidence.float().unsqueeze(1), cost,
                 (candidates - disparity.unsqueeze(1)) / DISPARITY_SCALE_PX, *correlations]
        if self.channels_last_input and not exporting() and not torch.is_grad_enabled():
            x = _channels_last_cat(parts)
        else:
            x = torch.cat(parts, dim=1)
        features = self.blocks(self.stem(x))
        logits = self.select(features).float()
        if exporting():
            # the softmax's weighted sum spelled out: OpenVINO's Softmax wants its input
            # planar and reordered the channels-last logits for it (37 of the refinement's
            # 455 ms at 480x640, int8); these element-wise steps and reductions take them
            # as they come
            shifted = torch.exp(logits - logits.amax(1, keepdim=True))
            chosen = (shifted * candidates).sum(1) / shifted.sum(1)
        else:
            chosen = (torch.softmax(logits, dim=1) * candidates).sum(1)
        residual = self.residual(features).squeeze(1).float()
        return F.relu(chosen + residual * RESIDUAL_SCALE_PX)


def _channels_last_cat(parts: list[Tensor]) -> Tensor:
    """``torch.cat(parts, dim=1)`` written straight into channels-last memory: one pass over
    the inputs instead of a concatenation and a reorder."""
    first = parts[0]
    batch, _channels, height, width = first.shape
    out = torch.empty((batch, sum(int(p.shape[1]) for p in parts), height, width),
                      dtype=first.dtype, device=first.device, memory_format=torch.channels_last)
    start = 0
    for part in parts:
        out[:, start:start + part.shape[1]].copy_(part)
        start += int(part.shape[1])
    return out


def _init_heads(residual: nn.Conv2d, select: nn.Conv2d) -> None:
    """Zero residual; candidate weights 94 % on ``d`` itself (:data:`CENTRE_LOGIT`)."""
    with torch.no_grad():
        for conv in (residual, select):
            nn.init.zeros_(conv.weight)
            assert conv.bias is not None
            nn.init.zeros_(conv.bias)
        assert select.bias is not None
        select.bias[0] = CENTRE_LOGIT


def candidate_count(state: Mapping[str, Tensor]) -> int:
    """How many candidate disparities a refinement state dict (keys without
    ``refine_full.``) weighs: 0 for the first layout, 17 for the second, 25 since."""
    select = state.get('select.weight')
    return 0 if select is None else int(select.shape[0])


def layout_of(state: Mapping[str, Tensor]) -> Layout | None:
    """A refinement state dict's layout; None when its stem fits none."""
    stem = state.get('stem.0.weight')
    if stem is None or stem.ndim != 4:
        return None
    candidates = candidate_count(state)
    extra = int(stem.shape[1]) - _FIRST_LAYOUT_INPUTS - 2 * candidates
    correlations = len(COST_SHIFTS_PX) + candidates
    if extra == 0:
        return Layout(candidates, False)
    if extra == correlations:
        return Layout(candidates, True)
    if extra == correlations + len(WIDE_SHIFTS_PX):
        return Layout(candidates, True, True)
    return None


def layout_words(layout: Layout) -> str:
    """A layout in words."""
    words = (f'{layout.candidates} candidate disparities, '
             f'{"with" if layout.correlations else "no"} window correlations')
    return words + (' and wide ones' if layout.wide else '')


def describe_layout(state: Mapping[str, Tensor]) -> str:
    """The layout of a refinement state dict in words, for messages."""
    layout = layout_of(state)
    if layout is None:
        return f'{candidate_count(state)} candidate disparities, inputs of no known layout'
    return layout_words(layout)


#: The layouts this module runs: :data:`LAYOUT` (``FullResolutionRefinement()``) and
#: :data:`WIDE_LAYOUT` (``FullResolutionRefinement(wide_correlations=True)``); in words.
LAYOUT = Layout(len(PROPAGATION_OFFSETS_PX), True)
WIDE_LAYOUT = Layout(len(PROPAGATION_OFFSETS_PX), True, True)
RUNNABLE_LAYOUTS: tuple[Layout, ...] = (LAYOUT, WIDE_LAYOUT)
RUNNABLE_WORDS = ' or '.join(layout_words(layout) for layout in RUNNABLE_LAYOUTS)


def is_runnable_layout(state: Mapping[str, Tensor]) -> bool:
    """Whether this module runs a refinement state dict (one of :data:`RUNNABLE_LAYOUTS`)."""
    return layout_of(state) in RUNNABLE_LAYOUTS


def refinement_for(state: Mapping[str, Tensor]) -> FullResolutionRefinement:
    """A new module of the layout of ``state`` (not loaded); ValueError for a layout this
    version does not run."""
    layout = layout_of(state)
    if layout not in RUNNABLE_LAYOUTS:
        raise ValueError(f'a full-resolution refinement of another layout '
                         f'({describe_layout(state)}); this version runs {RUNNABLE_WORDS}')
    return FullResolutionRefinement(wide_correlations=layout.wide)


def upgrade_state(state: Mapping[str, Tensor], to: Layout = LAYOUT) -> dict[str, Tensor]:
    """A state dict of an earlier layout, or of :data:`LAYOUT` when ``to`` is
    :data:`WIDE_LAYOUT`, as one of layout ``to``, to train on from.

    The earlier layout's candidates are the first of this one's, in the same order; the stem
    keeps their input columns (moved to where this layout has them), and the inputs it did
    not have (new candidates' columns, the correlations', the wide correlations', last) start
    at zero. ``select`` keeps its rows; a new row starts at zero weight and
    :data:`ADDED_CANDIDATE_LOGIT` (from the first layout, which had none: as a new module's,
    94 % on ``d``). The output moves a little towards new candidates until trained; with
    only inputs added, it stays as it was.
    """
    if to not in RUNNABLE_LAYOUTS:
        raise ValueError(f'not a layout this version runs: {to}')
    layout = layout_of(state)
    candidates = len(PROPAGATION_OFFSETS_PX)
    fresh = FullResolutionRefinement(wide_correlations=to.wide).state_dict()
    sources = EARLIER_LAYOUTS + ((LAYOUT,) if to.wide else ())
    if (layout not in sources
            or set(state) | {'select.weight', 'select.bias'} != set(fresh)):
        counts = ', '.join(str(n) for n, *_ in EARLIER_LAYOUTS[:-1])
        also = f', or {layout_words(LAYOUT)}' if to.wide else ''
        raise ValueError('not a full-resolution refinement state dict of an earlier layout '
                         f'({counts} or {EARLIER_LAYOUTS[-1][0]} candidate disparities, no '
                         f'window correlations{also})')
    earlier = layout.candidates
    stem_given = state['stem.0.weight']
    upgraded = dict(state)
    stem = torch.zeros_like(fresh['stem.0.weight'])
    given_costs = _FIRST_LAYOUT_INPUTS + earlier
    stem[:, :given_costs] = stem_given[:, :given_costs]
    differences = _FIRST_LAYOUT_INPUTS + candidates
    stem[:, differences:differences + earlier] = stem_given[:, given_costs:given_costs + earlier]
    if layout.correlations:
        start = differences + candidates
        stem[:, start:start + _CORRELATIONS] = stem_given[:, start:start + _CORRELATIONS]
    upgraded['stem.0.weight'] = stem
    if earlier == 0:
        upgraded['select.weight'] = fresh['select.weight']
        upgraded['select.bias'] = fresh['select.bias']
    else:
        weight = torch.zeros_like(fresh['select.weight'])
        weight[:earlier] = state['select.weight']
        bias = torch.full_like(fresh['select.bias'], ADDED_CANDIDATE_LOGIT)
        bias[:earlier] = state['select.bias']
        upgraded['select.weight'] = weight
        upgraded['select.bias'] = bias
    return upgraded
