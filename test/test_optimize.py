"""Inference rewrites: BatchNorm folding, fused convolutions, fused attention, memory format.

Every rewrite must leave the results as they were (within float32 rounding): checked per
block on random weights and BatchNorm statistics, and for the whole network through
run_network and StereoMatcher.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from acv_core.errors import InputError
from acv_core.inference.rewrites import (
    ContiguousOutputs,
    FusedConv,
    FusedConvTranspose,
    FusedResidualBlock,
    InferenceOptions,
    SdpaWindowAttention3d,
    fold_batch_norm,
    fuse_convolutions,
    fuse_residual_blocks,
    onednn_available,
    optimize_for_inference,
    to_channels_last,
    use_sdpa_attention,
)
from acv_core.inference.session import StereoMatcher
from acv_core.nets import refinement
from acv_core.nets.builder import build_model, run_network
from acv_core.nets.layers import (
    Hourglass3d,
    WindowAttention3d,
    classifier_head,
    conv_bn_2d,
    conv_bn_3d,
    conv_pair_3d,
    with_relu,
)

MAX_DISP = 64


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def randomise_batch_norm(module: nn.Module, seed: int = 0) -> nn.Module:
    """Non-trivial BN statistics and affine parameters, so that folding has work to do."""
    generator = torch.Generator().manual_seed(seed)
    for m in module.modules():
        if isinstance(m, nn.BatchNorm2d | nn.BatchNorm3d):
            n = m.num_features
            with torch.no_grad():
                m.running_mean.copy_(torch.rand(n, generator=generator) * 0.4 - 0.2)
                m.running_var.copy_(torch.rand(n, generator=generator) * 1.5 + 0.5)
                m.weight.copy_(torch.rand(n, generator=generator) + 0.5)
                m.bias.copy_(torch.rand(n, generator=generator) * 0.2 - 0.1)
    return module


def relative_error(a: Tensor, b: Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max().clamp(min=1e-12))


def tempered_network(variant: str = 'acvnet_fast') -> nn.Module:
    """Random weights with small classifier outputs: the softmaxes stay smooth, so the
    disparity is a smooth function of the weights and rounding shows as rounding (with raw
    random weights a 1e-6 change of the input already moves single pixels by a pixel)."""
    torch.manual_seed(0)
    model = randomise_batch_norm(build_model(variant, max_disparity_px=MAX_DISP))
    with torch.no_grad():
        for name, module in model.named_modules():
            is_head = name.startswith('classif') and isinstance(module, nn.Conv3d)
            if is_head and module.out_channels == 1:
                module.weight.mul_(0.01)
    return model.eval()


# -- BatchNorm folding ---------------------------------------------------------------------


@pytest.mark.parametrize(
    'block, shape',
    [
        (lambda: conv_bn_2d(8, 16, stride=2), (2, 8, 20, 24)),
        (lambda: conv_bn_2d(8, 8, dilation=2), (1, 8, 16, 16)),
        (lambda: conv_bn_3d(8, 16, stride=(1, 2, 2)), (1, 8, 4, 12, 16)),
        (lambda: conv_pair_3d(8, 8, final_relu=True), (1, 8, 4, 8, 8)),
        (lambda: Hourglass3d(8, stride=(1, 2, 2), window=(4, 4, 4)), (1, 8, 4, 16, 16)),
        (lambda: Hourglass3d(8, stride=(2, 2, 2), window=(2, 4, 4)), (1, 8, 8, 16, 20)),
        (lambda: refinement.ResidualBlock(8, 2), (1, 8, 16, 16)),  # CONV_NORM_PAIRS
    ],
)
def test_folding_keeps_each_block_s_output(block: object, shape: tuple[int, ...]) -> None:
    torch.manual_seed(1)
    original = randomise_batch_norm(block()).eval()  # type: ignore[operator]
    folded = copy.deepcopy(original)
    assert fold_batch_norm(folded) > 0
    assert not any(isinstance(m, nn.BatchNorm2d | nn.BatchNorm3d) for m in folded.modules())
    x = torch.randn(shape)
    with torch.no_grad():
        assert relative_error(folded(x), original(x)) < 1e-5


def test_folding_a_transposed_convolution() -> None:
    """The BN scale applies to dim 1 of a ConvTranspose weight (in, out, k...)."""
    torch.manual_seed(2)
    conv = nn.ConvTranspose3d(8, 4, 3, stride=(1, 2, 2), padding=1, output_padding=(0, 1, 1),
                              bias=False)
    original = randomise_batch_norm(nn.Sequential(conv, nn.BatchNorm3d(4))).eval()
    folded = copy.deepcopy(original)
    assert fold_batch_norm(folded) == 1
    assert isinstance(folded[1], nn.Identity) and folded[0].bias is not None
    x = torch.randn(1, 8, 3, 6, 7)
    with torch.no_grad():
        assert relative_error(folded(x), original(x)) < 1e-5


def test_folding_leaves_unrelated_layers() -> None:
    seq = nn.Sequential(nn.Conv2d(3, 4, 3), nn.ReLU(), nn.BatchNorm2d(4), nn.BatchNorm2d(4))
    assert fold_batch_norm(seq) == 0
    mismatched = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(5))
    assert fold_batch_norm(mismatched) == 0
    untracked = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4, track_running_stats=False))
    with pytest.raises(InputError, match='running statistics'):
        fold_batch_norm(untracked)


# -- fused convolutions -------------------------------------------------------------------


def test_fused_convolutions_and_relus() -> None:
    torch.manual_seed(3)
    original = nn.Sequential(
        with_relu(conv_bn_3d(4, 8)),  # ReLU after a nested conv-BN
        conv_bn_3d(8, 8),
        nn.ReLU(inplace=True),  # ReLU right after a conv-BN
        classifier_head(8),  # ends in a bare conv, no ReLU
    )
    original = randomise_batch_norm(original).eval()
    fused = copy.deepcopy(original)
    fold_batch_norm(fused)
    assert fuse_convolutions(fused) == 4
    convs = [m for m in fused.modules() if isinstance(m, FusedConv)]
    assert [c.relu for c in convs] == [True, True, True, False]
    assert not any(isinstance(m, nn.ReLU) for m in fused.modules())
    # Small sizes: below PyTorch's own oneDNN threshold, where FusedConv still uses oneDNN.
    x = torch.randn(1, 4, 4, 6, 10)
    with torch.no_grad():
        assert relative_error(fused(x), original(x)) < 1e-5


def test_fused_conv_matches_conv2d_with_groups_and_dilation() -> None:
    torch.manual_seed(4)
    conv = nn.Conv2d(8, 8, 3, padding=2, dilation=2, groups=8, bias=True)
    fused = FusedConv(conv, relu=True)
    x = torch.randn(2, 8, 9, 11)
    with torch.no_grad():
        assert relative_error(fused(x), torch.relu(conv(x))) < 1e-5
    assert 'relu=True' in repr(fused)
    with pytest.raises(InputError, match='zero padding'):
        FusedConv(nn.Conv2d(2, 2, 3, padding=1, padding_mode='reflect'), relu=False)


def test_fused_conv_falls_back_outside_float32_cpu() -> None:
    """float64 and autocast go through the ordinary functions (autocast then casts)."""
    torch.manual_seed(5)
    conv = nn.Conv3d(4, 4, 3, padding=1)
    fused = FusedConv(conv, relu=False)
    x = torch.randn(1, 4, 3, 5, 6)
    with torch.no_grad():
        assert relative_error(fused.double()(x.double()), conv.double()(x.double())) < 1e-12
        with torch.autocast('cpu', dtype=torch.bfloat16):
            out = FusedConv(conv.float(), relu=False)(x)
    assert out.dtype == torch.bfloat16


@pytest.mark.parametrize(
    ('conv', 'shape'),
    [
        (nn.ConvTranspose3d(6, 4, 3, stride=(1, 2, 2), padding=1, output_padding=(0, 1, 1),
                            bias=False), (1, 6, 3, 5, 7)),
        (nn.ConvTranspose3d(6, 4, 3, stride=2, padding=1, output_padding=1), (2, 6, 3, 4, 5)),
        (nn.ConvTranspose2d(6, 4, 3, stride=2, padding=1, output_padding=1), (2, 6, 5, 7)),
    ],
)
@pytest.mark.parametrize('channels_last', [False, True])
def test_fused_transposed_conv_matches_the_module(
    conv: nn.Module, shape: tuple[int, ...], channels_last: bool
) -> None:
    torch.manual_seed(6)
    fused = FusedConvTranspose(conv, relu=True)  # type: ignore[arg-type]
    if channels_last:
        assert to_channels_last(fused) == 1
    x = torch.randn(*shape)
    with torch.no_grad():
        expected = torch.relu(conv(x))
        out = fused(x)
        assert out.shape == expected.shape
        assert relative_error(out, expected) < 1e-5
        # float64 takes the ordinary function.
        assert relative_error(fused.double()(x.double()), expected.double()) < 1e-5
    assert 'relu=True' in repr(fused)


def test_hourglass_upsampling_layers_are_fused() -> None:
    torch.manual_seed(7)
    original = randomise_batch_norm(Hourglass3d(4, stride=(1, 2, 2), window=(2, 2, 2))).eval()
    fused = copy.deepcopy(original)
    fold_batch_norm(fused)
    fuse_convolutions(fused)
    assert isinstance(fused.conv5[0], FusedConvTranspose)
    assert isinstance(fused.conv6[0], FusedConvTranspose)
    x = torch.randn(1, 4, 2, 8, 8)
    with torch.no_grad():
        assert relative_error(fused(x), original(x)) < 1e-5


@pytest.mark.parametrize('channels_last', [False, True])
def test_fused_residual_blocks_give_the_refinement_s_output(channels_last: bool) -> None:
    """The refinement's residual blocks with their leaky ReLUs and additions fused into
    oneDNN's convolutions give the module's output; float64 takes the ordinary path."""
    torch.manual_seed(11)
    module = randomise_batch_norm(refinement.FullResolutionRefinement(), seed=3).eval()
    with torch.no_grad():  # heads that read the trunk (a new module's ignore it)
        for head in (module.select, module.residual):
            nn.init.normal_(head.weight, 0.0, 0.05)
    height, width = 32, 80
    left, right = torch.randn(1, 3, height, width), torch.randn(1, 3, height, width)
    disparity = torch.rand(1, height, width) * 20 + 2
    confidence = torch.rand(1, height, width)
    fused = copy.deepcopy(module)
    with pytest.raises(InputError, match='folded first'):
        FusedResidualBlock(fused.blocks[0])
    assert fuse_residual_blocks(fused) == 0  # BatchNorms still there: left alone
    fold_batch_norm(fused)
    assert fuse_residual_blocks(fused) == len(refinement.DILATIONS)
    assert all(isinstance(block, FusedResidualBlock) for block in fused.blocks)
    if channels_last:
        assert to_channels_last(fused) > 0
    with torch.no_grad():
        expected = module(left, right, disparity, confidence)
        got = fused(left, right, disparity, confidence)
        trunk_in = torch.randn(1, refinement.CHANNELS, height, width)
        assert relative_error(fused.blocks(trunk_in), module.blocks(trunk_in)) < 1e-5
        assert relative_error(fused.blocks.double()(trunk_in.double()),
                              module.blocks.double()(trunk_in.double())) < 1e-6
    assert float((got - expected).abs().max()) < 1e-3
    assert float((expected - disparity).abs().mean()) > 0.05  # the trunk moved the output


def test_channels_last_refinement_builds_its_stem_input_channels_last(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """After :func:`to_channels_last` the refinement writes its stem's input straight into
    channels-last memory, outside training and export only, with the same output bit for bit."""
    torch.manual_seed(12)
    module = randomise_batch_norm(
        refinement.FullResolutionRefinement(wide_correlations=True), seed=4).eval()
    with torch.no_grad():
        for head in (module.select, module.residual):
            nn.init.normal_(head.weight, 0.0, 0.05)
    assert module.channels_last_input is False
    assert to_channels_last(module) > 0 and module.channels_last_input is True
    height, width = 32, 96
    inputs = (torch.randn(1, 3, height, width), torch.randn(1, 3, height, width),
              torch.rand(1, height, width) * 20 + 2, torch.rand(1, height, width))
    seen: list[Tensor] = []
    stem = module.stem[0]
    stem.register_forward_pre_hook(lambda _m, args: seen.append(args[0]))
    with torch.inference_mode():
        got = module(*inputs)
        module.channels_last_input = False
        expected = module(*inputs)
    assert seen[0].is_contiguous(memory_format=torch.channels_last)
    assert not seen[0].is_contiguous() and seen[1].is_contiguous()
    assert torch.equal(seen[0], seen[1]) and torch.equal(got, expected)
    module.channels_last_input = True
    module(*inputs)  # with gradients (training): the plain concatenation
    assert seen[2].is_contiguous()
    monkeypatch.setattr(refinement, 'exporting', lambda: True)
    with torch.inference_mode():
        module(*inputs)  # an export traces the plain concatenation too
    assert seen[3].is_contiguous()


def test_sparse_volume_is_built_channels_last_for_the_rewritten_network(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The rewritten ACVNet-Fast builds its sparse ACV in channels-last-3d memory (what its
    aggregation's convolutions read), outside training and export, with the same values."""
    from acv_core.nets import volumes

    model = build_model('acvnet_fast').eval()
    assert model.channels_last_volume is False
    assert optimize_for_inference(model).channels_last_volume is True
    assert model.channels_last_volume is False  # the copy, not the original
    generator = torch.Generator().manual_seed(5)
    left, right = (torch.randn(1, 8, 6, 20, generator=generator) for _ in range(2))
    hypotheses = torch.rand(1, 6, 6, 20, generator=generator) * 8
    weights = torch.softmax(torch.randn(1, 6, 6, 20, generator=generator), dim=1)
    with torch.inference_mode():
        built = volumes.sparse_concat_volume(left, right, hypotheses, weights, channels_last=True)
        plain = volumes.sparse_concat_volume(left, right, hypotheses, weights)
    assert built.is_contiguous(memory_format=torch.channels_last_3d) and plain.is_contiguous()
    assert built.shape == (1, 16, 6, 6, 20) and torch.equal(built, plain)
    trained = volumes.sparse_concat_volume(left, right, hypotheses, weights, channels_last=True)
    assert trained.is_contiguous()  # with gradients: the concatenation
    monkeypatch.setattr(volumes, 'exporting', lambda: True)
    with torch.inference_mode():
        assert volumes.sparse_concat_volume(left, right, hypotheses, weights,
                                            channels_last=True).is_contiguous()


def test_onednn_is_available_in_this_build() -> None:
    assert onednn_available()


# -- attention -----------------------------------------------------------------------------


@pytest.mark.parametrize('official_mask', [False, True])
@pytest.mark.parametrize('shape', [(1, 32, 4, 8, 8), (2, 32, 4, 6, 10), (1, 32, 4, 7, 8)])
def test_sdpa_attention_equals_the_block(official_mask: bool, shape: tuple[int, ...]) -> None:
    torch.manual_seed(6)
    block = WindowAttention3d(32, num_heads=4, window=(2, 4, 4), official_mask=official_mask)
    fast = SdpaWindowAttention3d.from_module(block)
    x = torch.randn(shape)
    with torch.no_grad():
        assert relative_error(fast(x), block(x)) < 1e-5
        assert relative_error(fast(x), block(x)) < 1e-5  # the cached mask, second call


def test_use_sdpa_attention_swaps_every_block() -> None:
    model = build_model('acvnet_fast', max_disparity_px=MAX_DISP)
    assert use_sdpa_attention(model) == 2
    assert all(
        type(m) is SdpaWindowAttention3d
        for m in model.modules() if isinstance(m, WindowAttention3d)
    )


# -- the whole network ---------------------------------------------------------------------


def _run(model: nn.Module, left: Tensor, right: Tensor) -> tuple[Tensor, Tensor]:
    with torch.inference_mode():
        out = run_network(model, left, right, max_disparity_px=MAX_DISP)
    return out.disparity, out.confidence


@pytest.mark.parametrize(
    'options',
    [
        InferenceOptions(fuse_convolutions=False, sdpa_attention=False, channels_last=False),
        InferenceOptions(channels_last=False),
        InferenceOptions(),
    ],
    ids=['fold-only', 'contiguous', 'default'],
)
def test_optimized_network_gives_the_same_disparity(options: InferenceOptions) -> None:
    model = tempered_network()
    torch.manual_seed(7)
    left, right = torch.randn(1, 3, 64, 128), torch.randn(1, 3, 64, 128)
    reference = _run(model, left, right)
    optimized = optimize_for_inference(model, options)
    disparity, confidence = _run(optimized, left, right)
    assert float((disparity - reference[0]).abs().max()) < 0.01
    assert float((disparity - reference[0]).abs().mean()) < 1e-3
    assert float((confidence - reference[1]).abs().max()) < 1e-3
    assert float(reference[0].std()) > 1.0  # a real disparity map, not a constant


def test_optimizing_copies_and_leaves_the_original() -> None:
    model = build_model('acvnet_fast', max_disparity_px=MAX_DISP)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    optimized = optimize_for_inference(model)
    assert model.training and not optimized.training
    assert type(optimized) is type(model)
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())
    assert all(p.requires_grad for p in model.parameters())
    assert not any(p.requires_grad for p in optimized.parameters())
    assert any(isinstance(m, nn.BatchNorm2d) for m in model.modules())
    assert not any(isinstance(m, nn.BatchNorm2d) for m in optimized.modules())


def test_channels_last_weights() -> None:
    seq = nn.Sequential(nn.Conv2d(3, 8, 3), nn.Conv3d(8, 8, 3), nn.ConvTranspose3d(8, 4, 3))
    assert to_channels_last(seq) == 3
    assert seq[0].weight.is_contiguous(memory_format=torch.channels_last)
    assert seq[1].weight.is_contiguous(memory_format=torch.channels_last_3d)
    assert seq[2].weight.is_contiguous(memory_format=torch.channels_last_3d)


def test_optimized_acvnet_gives_the_same_disparity() -> None:
    model = tempered_network('acvnet')
    torch.manual_seed(8)
    left, right = torch.randn(1, 3, 64, 96), torch.randn(1, 3, 64, 96)
    reference = _run(model, left, right)
    disparity, _ = _run(optimize_for_inference(model), left, right)
    assert float((disparity - reference[0]).abs().max()) < 0.02
    assert float((disparity - reference[0]).abs().mean()) < 1e-3


def test_stereo_matcher_optimizes_by_default() -> None:
    model = tempered_network()
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, size=(64, 128, 3), dtype=np.uint8)
    right = np.roll(left, -6, axis=1)
    plain = StereoMatcher(model=model, device='cpu', precision='fp32',
                          max_disparity_px=MAX_DISP, optimize=False)
    fast = StereoMatcher(model=model, device='cpu', precision='fp32', max_disparity_px=MAX_DISP)
    assert fast.model is model and plain.model is model
    a, b = plain.match(left, right), fast.match(left, right)
    np.testing.assert_allclose(b.disparity, a.disparity, atol=0.01)
    np.testing.assert_array_equal(b.valid, a.valid)


def test_features_reach_the_cost_volumes_contiguous() -> None:
    model = optimize_for_inference(build_model('acvnet_fast', max_disparity_px=MAX_DISP))
    assert isinstance(model.feature_extraction, ContiguousOutputs)
    assert isinstance(model.concatconv, ContiguousOutputs)
    with torch.inference_mode():
        features = model.feature_extraction(torch.randn(1, 3, 64, 64))
        concat = model.concatconv(features.half)
    assert features.correlation.is_contiguous() and features.half.is_contiguous()
    assert concat.is_contiguous()
    contiguous = InferenceOptions(channels_last=False)
    plain = optimize_for_inference(build_model('acvnet_fast'), contiguous)
    assert not isinstance(plain.feature_extraction, ContiguousOutputs)
