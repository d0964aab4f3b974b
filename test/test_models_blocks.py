"""Shared network blocks: cost volumes, attention masking, sampling, regression, confidence."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from acv_core.errors import InputError
from acv_core.nets.heads import (
    binned_confidence,
    peak_disparity,
    regress_disparity,
    upsample_disparity,
    window_mass,
)
from acv_core.nets.layers import FeatureTrunk, Hourglass3d, WindowAttention3d
from acv_core.nets.volumes import (
    adaptive_patch_matching,
    concat_volume,
    groupwise_correlation_volume,
    patch_conv,
    planar_depthwise_conv,
    sample_along_disparity,
    sparse_concat_volume,
    uniform_hypotheses,
)


@pytest.fixture(autouse=True)
def _few_threads() -> None:
    torch.set_num_threads(2)


def naive_gwc(left: torch.Tensor, right: torch.Tensor, disparities: int, groups: int):
    batch, channels, height, width = left.shape
    out = torch.zeros(batch, groups, disparities, height, width, dtype=torch.float64)
    lg = left.double().view(batch, groups, channels // groups, height, width)
    rg = right.double().view(batch, groups, channels // groups, height, width)
    for d in range(disparities):
        for x in range(d, width):
            out[:, :, d, :, x] = (lg[..., x] * rg[..., x - d]).mean(dim=2)
    return out


def test_groupwise_correlation_is_the_group_mean_and_zero_left_of_d() -> None:
    left = torch.randn(2, 16, 3, 9)
    right = torch.randn(2, 16, 3, 9)
    volume = groupwise_correlation_volume(left, right, 5, 4)
    assert volume.shape == (2, 4, 5, 3, 9)
    assert volume.is_contiguous()
    torch.testing.assert_close(volume.double(), naive_gwc(left, right, 5, 4), atol=1e-6, rtol=0)
    for d in range(5):
        assert torch.all(volume[:, :, d, :, :d] == 0)


def test_groupwise_correlation_of_one_hot_features() -> None:
    # Group 0 = channels 0..1: left 4 at x=3, right 2 at x=1 -> d=2 gives 4*2/2 = 4.
    left = torch.zeros(1, 4, 1, 5)
    right = torch.zeros(1, 4, 1, 5)
    left[0, 0, 0, 3] = 4.0
    right[0, 0, 0, 1] = 2.0
    volume = groupwise_correlation_volume(left, right, 4, 2)
    expected = torch.zeros(1, 2, 4, 1, 5)
    expected[0, 0, 2, 0, 3] = 4.0
    assert torch.equal(volume, expected)


def test_groupwise_correlation_rejects_indivisible_channels() -> None:
    with pytest.raises(InputError, match='groups'):
        groupwise_correlation_volume(torch.zeros(1, 10, 2, 4), torch.zeros(1, 10, 2, 4), 2, 4)


def test_concat_volume_keeps_left_half_and_shifts_right_half() -> None:
    left = torch.randn(1, 3, 2, 7)
    right = torch.randn(1, 3, 2, 7)
    volume = concat_volume(left, right, 4)
    assert volume.shape == (1, 6, 4, 2, 7)
    for d in range(4):
        assert torch.equal(volume[:, :3, d], left)  # never zeroed, even for x < d
        assert torch.all(volume[:, 3:, d, :, :d] == 0)
        assert torch.equal(volume[:, 3:, d, :, d:], right[..., : 7 - d])


def test_patch_matching_applies_the_full_patch_conv_first_then_the_levels() -> None:
    patch = patch_conv(4, 1)
    levels = (patch_conv(1, 1), patch_conv(3, 2))
    volume = torch.randn(1, 4, 2, 6, 7)
    out = adaptive_patch_matching(volume, patch, levels)
    first = patch(volume)
    assert out.shape == volume.shape
    torch.testing.assert_close(out[:, :1], levels[0](first[:, :1]))
    torch.testing.assert_close(out[:, 1:], levels[1](first[:, 1:]))
    assert levels[1].dilation == (2, 2, 2) and levels[1].padding == (0, 2, 2)
    with pytest.raises(InputError, match='groups'):
        adaptive_patch_matching(torch.randn(1, 5, 2, 6, 7), patch_conv(5, 1), levels)


@pytest.mark.parametrize('dilation', [1, 2, 3])
def test_planar_depthwise_conv_equals_the_conv3d(dilation: int) -> None:
    conv = patch_conv(4, dilation)
    volume = torch.randn(2, 4, 3, 9, 11)
    torch.testing.assert_close(planar_depthwise_conv(conv, volume), conv(volume))
    with pytest.raises(InputError, match='depthwise'):
        planar_depthwise_conv(torch.nn.Conv3d(4, 4, 3), volume)


def test_attention_masks_only_when_both_sides_are_padded_in_official_mode() -> None:
    official = WindowAttention3d(16, num_heads=4, window=(2, 4, 4), official_mask=True)
    exact = WindowAttention3d(16, num_heads=4, window=(2, 4, 4), official_mask=False)
    exact.load_state_dict(official.state_dict())
    # Both H and W padded: both modes mask, identically.
    both = torch.randn(1, 16, 2, 6, 7)
    torch.testing.assert_close(official(both), exact(both))
    # Only W padded: the official quirk leaves padded tokens unmasked.
    one_sided = torch.randn(1, 16, 2, 8, 6)
    assert not torch.allclose(official(one_sided), exact(one_sided))
    # Nothing padded: no mask at all.
    none = torch.randn(1, 16, 2, 8, 8)
    torch.testing.assert_close(official(none), exact(none))


def test_exact_attention_mask_isolates_real_tokens_from_padding() -> None:
    block = WindowAttention3d(16, num_heads=4, window=(2, 4, 4), official_mask=False)
    narrow = WindowAttention3d(16, num_heads=4, window=(2, 4, 2), official_mask=False)
    narrow.load_state_dict(block.state_dict())
    x = torch.randn(1, 16, 2, 4, 6)  # W = 6 -> windows [0..3] and [4, 5 + 2 padded]
    out = block(x)
    assert out.shape == x.shape
    torch.testing.assert_close(out[..., :4], block(x[..., :4]))
    torch.testing.assert_close(out[..., 4:], narrow(x[..., 4:]))


def test_attention_rejects_depth_not_divisible_by_the_window() -> None:
    block = WindowAttention3d(16, num_heads=4, window=(4, 4, 4))
    with pytest.raises(InputError, match='depth'):
        block(torch.randn(1, 16, 6, 4, 4))


@pytest.mark.parametrize(('stride', 'shape'), [((2, 2, 2), (8, 8, 16)), ((1, 2, 2), (6, 8, 16))])
def test_hourglass_keeps_the_shape(stride: tuple[int, int, int], shape: tuple[int, ...]) -> None:
    window = (2, 2, 4) if stride[0] == 2 else (6, 2, 4)
    hourglass = Hourglass3d(4, stride=stride, window=window)
    x = torch.randn(1, 4, *shape)
    assert hourglass(x).shape == x.shape


@pytest.mark.parametrize(('stride', 'scale'), [(1, 4), (2, 8)])
def test_feature_trunk_resolutions(stride: int, scale: int) -> None:
    trunk = FeatureTrunk(layer_blocks=(1, 1, 1, 1), layer3_stride=stride).eval()
    with torch.no_grad():
        features = trunk(torch.randn(1, 3, 64, 96))
    assert features.half.shape == (1, 32, 32, 48)
    assert features.correlation.shape == (1, 320, 64 // scale, 96 // scale)


def test_feature_trunk_rejects_bad_configurations() -> None:
    with pytest.raises(InputError, match='layer_blocks'):
        FeatureTrunk(layer_blocks=(3, 0, 3, 3))
    with pytest.raises(InputError, match='layer3_stride'):
        FeatureTrunk(layer3_stride=4)


def test_uniform_hypotheses_are_symmetric_clamped_and_detached() -> None:
    center = torch.tensor([[[10.0, 0.5, 30.0]]], requires_grad=True)
    hyps = uniform_hypotheses(center, 6, 1.0, 31.0)
    assert hyps.shape == (1, 6, 1, 3)
    assert not hyps.requires_grad
    assert hyps[0, :, 0, 0].tolist() == [7.5, 8.5, 9.5, 10.5, 11.5, 12.5]
    assert hyps[0, :, 0, 1].tolist() == [0.0, 0.0, 0.0, 1.0, 2.0, 3.0]
    assert hyps[0, :, 0, 2].tolist() == [27.5, 28.5, 29.5, 30.5, 31.0, 31.0]


def test_sample_along_disparity_interpolates_linearly() -> None:
    volume = torch.arange(5.0).view(1, 5, 1, 1).repeat(1, 1, 2, 2) ** 2  # value k^2 at bin k
    volume.requires_grad_(True)
    positions = torch.tensor([0.0, 1.5, 3.25, 4.0]).view(1, 4, 1, 1).repeat(1, 1, 2, 2)
    sampled = sample_along_disparity(volume, positions)
    expected = torch.tensor([0.0, 2.5, 9.0 + 0.25 * 7.0, 16.0]).view(1, 4, 1, 1)
    torch.testing.assert_close(sampled, expected.expand(1, 4, 2, 2))
    sampled.sum().backward()
    assert volume.grad is not None and volume.grad.abs().sum() > 0


def test_sparse_concat_volume_matches_the_dense_volume_at_integer_hypotheses() -> None:
    left = torch.randn(1, 3, 4, 10)
    right = torch.randn(1, 3, 4, 10)
    hyps = torch.tensor([0.0, 2.0, 5.0]).view(1, 3, 1, 1).expand(1, 3, 4, 10)
    weights = torch.rand(1, 3, 4, 10)
    sparse = sparse_concat_volume(left, right, hyps, weights)
    dense = concat_volume(left, right, 6)
    assert sparse.shape == (1, 6, 3, 4, 10)
    for k, d in enumerate((0, 2, 5)):
        torch.testing.assert_close(sparse[:, :, k], dense[:, :, d] * weights[:, k : k + 1])


def test_sparse_concat_volume_interpolates_along_x_with_zeros_outside() -> None:
    right = torch.arange(8.0).view(1, 1, 1, 8).repeat(1, 1, 2, 1) + 1.0  # value x + 1
    left = torch.zeros(1, 1, 2, 8)
    hyps = torch.full((1, 1, 2, 8), 2.5)
    sparse = sparse_concat_volume(left, right, hyps, torch.ones(1, 1, 2, 8))
    sampled = sparse[0, 1, 0, 0]
    x = torch.arange(8.0)
    expected = (x - 2.5 + 1.0).clamp(min=0)
    expected[2] = 0.5 * 1.0  # x - d = -0.5: half of column 0, half of the zero outside
    expected[:2] = 0.0
    torch.testing.assert_close(sampled, expected)


def test_regression_of_a_peaked_distribution() -> None:
    logits = torch.full((1, 8, 2, 2), -1e4)
    logits[:, 5] = 0.0
    disparity, prob = regress_disparity(logits)
    torch.testing.assert_close(disparity, torch.full((1, 2, 2), 5.0))
    torch.testing.assert_close(prob.sum(1), torch.ones(1, 2, 2))
    values = torch.linspace(10, 17, 8).view(1, 8, 1, 1)
    torch.testing.assert_close(regress_disparity(logits, values)[0], torch.full((1, 2, 2), 15.0))


def test_binned_confidence_values() -> None:
    peaked = torch.zeros(1, 10, 1, 1)
    peaked[0, 4] = 1.0
    assert binned_confidence(peaked, torch.full((1, 1, 1), 4.0), 3.0).item() == pytest.approx(1.0)
    split = torch.zeros(1, 10, 1, 1)
    split[0, 3] = split[0, 5] = 0.5  # estimate 4, both 1 bin away: 1 - 1/3
    assert binned_confidence(split, torch.full((1, 1, 1), 4.0), 3.0).item() == pytest.approx(
        2.0 / 3.0
    )
    flat = torch.full((1, 10, 1, 1), 0.1)
    conf = binned_confidence(flat, torch.full((1, 1, 1), 4.5), 3.0).item()
    assert 0.0 < conf < 0.35
    edge = torch.zeros(1, 10, 1, 1)
    edge[0, 0] = 1.0  # window reaching past bin 0 must not double count
    assert binned_confidence(edge, torch.zeros(1, 1, 1), 3.0).item() == pytest.approx(1.0)


def test_peak_disparity_stays_on_the_most_probable_mode() -> None:
    prob = torch.zeros(1, 12, 1, 4)
    prob[0, [2, 3, 4], 0, 0] = torch.tensor([0.2, 0.5, 0.3])  # one mode: the soft-argmin
    prob[0, [1, 2, 9], 0, 1] = torch.tensor([0.1, 0.3, 0.6])  # two: the soft-argmin is 6.1
    prob[0, [0, 1, 11], 0, 2] = torch.tensor([0.6, 0.2, 0.2])  # peak at the range's start
    prob[0, [5, 7], 0, 3] = torch.tensor([0.5, 0.5])  # a tie: the first, both in the window
    got = peak_disparity(prob, 2)
    torch.testing.assert_close(got, torch.tensor([[[3.1, 9.0, 0.25, 6.0]]]))
    soft = (prob * torch.arange(12.0).view(1, 12, 1, 1)).sum(1)
    torch.testing.assert_close(got[..., 0], soft[..., 0])
    assert soft[0, 0, 1].item() == pytest.approx(6.1)
    # Radius 0 is the argmax; a window wider than the range is the soft-argmin.
    torch.testing.assert_close(peak_disparity(prob, 0), torch.tensor([[[3.0, 9.0, 0.0, 5.0]]]))
    torch.testing.assert_close(peak_disparity(prob, 12), soft)
    with pytest.raises(InputError, match='radius'):
        peak_disparity(prob, -1)


def test_window_mass_values() -> None:
    prob = torch.tensor([0.1, 0.2, 0.3, 0.25, 0.15]).view(1, 5, 1, 1)
    at = torch.full((1, 1, 1), 2.0)
    assert window_mass(prob, at, 1.0).item() == pytest.approx(0.75)  # bins 1, 2, 3
    assert window_mass(prob, at, 0.5).item() == pytest.approx(0.3)
    assert window_mass(prob, torch.full((1, 1, 1), 2.5), 1.0).item() == pytest.approx(0.55)
    # The window is clipped at both ends of the range, never counted twice.
    assert window_mass(prob, torch.zeros(1, 1, 1), 3.0).item() == pytest.approx(0.85)
    assert window_mass(prob, torch.full((1, 1, 1), 4.0), 10.0).item() == pytest.approx(1.0)
    # Per pixel.
    two = torch.stack([prob.view(5), prob.view(5).flip(0)], -1).view(1, 5, 1, 2)
    got = window_mass(two, torch.tensor([[[0.0, 0.0]]]), 1.0)
    torch.testing.assert_close(got, torch.tensor([[[0.3, 0.4]]]))


def test_upsample_disparity_scales_values_with_width() -> None:
    disparity = torch.full((1, 4, 6), 3.0)
    up = upsample_disparity(disparity, (8, 12))
    assert up.shape == (1, 8, 12)
    torch.testing.assert_close(up, torch.full((1, 8, 12), 6.0))
    ramp = torch.arange(6.0).view(1, 1, 6).expand(1, 4, 6)
    expected = F.interpolate(ramp.unsqueeze(1), size=(8, 12), mode='bilinear').squeeze(1) * 2
    torch.testing.assert_close(upsample_disparity(ramp, (8, 12)), expected)
