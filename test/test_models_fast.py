"""ACVNet-Fast: structure, training stages, gradients and the eval output."""

from __future__ import annotations

import pytest
import torch

from acv_core.errors import InputError
from acv_core.nets.acvnet_fast import ACVNetFast, FastTrainOutput, acvnet_fast
from acv_core.nets.heads import (
    DisparityPrediction,
    peak_disparity,
    regress_disparity,
    upsample_disparity,
)


@pytest.fixture(autouse=True)
def _few_threads() -> None:
    torch.set_num_threads(2)


def trained_head(model: ACVNetFast) -> ACVNetFast:
    """Give the zero-initialised refinement head the non-zero weights training gives it."""
    torch.nn.init.normal_(model.classif[2].weight, 0.0, 0.05,
                          generator=torch.Generator().manual_seed(99))
    return model


def small_pair(seed: int = 0, height: int = 32, width: int = 64):
    generator = torch.Generator().manual_seed(seed)
    return (
        torch.randn(1, 3, height, width, generator=generator),
        torch.randn(1, 3, height, width, generator=generator),
    )


def test_structure_follows_the_specification() -> None:
    model = acvnet_fast()
    trunk = model.feature_extraction
    assert [len(layer) for layer in (trunk.layer1, trunk.layer2, trunk.layer3, trunk.layer4)] == [
        3,
        4,
        3,
        3,
    ]
    assert trunk.layer3[0].conv1[0][0].stride == (2, 2)
    assert model.dres2_att.attention_block.window == (2, 4, 4)
    assert model.dres1.attention_block.window == (6, 4, 4)
    assert model.dres1.conv1[0][0].stride == (1, 2, 2)
    assert model.dres1.conv5[0].output_padding == (0, 1, 1)
    assert model.concatconv[2].out_channels == 32
    assert model.dres0[0][0].in_channels == 64
    assert model.num_hypotheses == 6


def test_parameter_shapes_do_not_depend_on_the_max_disparity() -> None:
    small = acvnet_fast(max_disparity_px=64).state_dict()
    large = acvnet_fast(max_disparity_px=512).state_dict()
    assert [(k, v.shape) for k, v in small.items()] == [(k, v.shape) for k, v in large.items()]


def test_gradients_reach_every_parameter() -> None:
    model = trained_head(acvnet_fast(max_disparity_px=64)).train()
    left, right = small_pair()
    out = model(left, right)
    assert isinstance(out, FastTrainOutput)
    assert out.d_att is not None and out.d is not None
    assert out.d_att.shape == out.d.shape == (1, 32, 64)
    (0.5 * out.d_att.mean() + out.d.mean()).backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.any()]
    assert missing == []


def test_untrained_refinement_starts_uniform_at_d_att(monkeypatch: pytest.MonkeyPatch) -> None:
    import acv_core.nets.acvnet_fast as fast
    from acv_core.nets.heads import peak_disparity
    from acv_core.nets.volumes import uniform_hypotheses

    centres: list[torch.Tensor] = []

    def recording(prob: torch.Tensor, radius: int) -> torch.Tensor:
        centres.append(peak_disparity(prob, radius))
        return centres[-1]

    monkeypatch.setattr(fast, 'peak_disparity', recording)
    model = acvnet_fast(max_disparity_px=64).train()
    assert not model.classif[2].weight.any() and model.classif_att[2].weight.any()
    left, right = small_pair(6)
    out = model(left, right)
    assert isinstance(out, FastTrainOutput) and out.d is not None and out.d_att_peak is not None
    (centre,) = centres  # half-resolution bins 0..31
    torch.testing.assert_close(out.d_att_peak, upsample_disparity(centre, (32, 64)))
    # Uniform over 6 hypotheses about the centre, d_att at the attention's peak: d is their
    # mean, which is the centre wherever none is clamped to 0..31 (most pixels).
    hypotheses = uniform_hypotheses(centre, 6, 1.0, 31.0)
    unclamped = (centre >= 2.5) & (centre <= 31.0 - 2.5)
    assert unclamped.float().mean() > 0.5
    torch.testing.assert_close(hypotheses.mean(1)[unclamped], centre[unclamped])
    torch.testing.assert_close(out.d, upsample_disparity(hypotheses.mean(1), (32, 64)),
                               rtol=0, atol=1e-4)
    # Every hypothesis gets a gradient at the head: the softmax is not saturated.
    out.d.mean().backward()
    grad = model.classif[2].weight.grad
    assert grad is not None and grad.abs().sum() > 0


def test_final_loss_alone_trains_the_attention_branch_through_the_sampled_logits() -> None:
    model = trained_head(acvnet_fast(max_disparity_px=64)).train()
    left, right = small_pair(1)
    out = model(left, right)
    assert out.d is not None
    out.d.mean().backward()
    grad = model.classif_att[2].weight.grad
    assert grad is not None and grad.any()


def test_attention_only_stage() -> None:
    model = acvnet_fast(max_disparity_px=64, attention_only=True).train()
    left, right = small_pair(2)
    out = model(left, right)
    assert isinstance(out, FastTrainOutput)
    assert out.d is None and out.d_att is not None
    # The logits d_att regresses, over the half-resolution bins, for a distribution loss.
    assert out.attention_logits is not None
    assert out.attention_logits.shape == (1, 32, 16, 32)
    half, prob = regress_disparity(out.attention_logits)
    torch.testing.assert_close(upsample_disparity(half, (32, 64)), out.d_att)  # the loss's
    # ... and d_att as inference uses it, about the attention's peak (4 half-res bins).
    assert out.d_att_peak is not None
    torch.testing.assert_close(upsample_disparity(peak_disparity(prob, 4), (32, 64)),
                               out.d_att_peak)
    assert not torch.equal(out.d_att_peak, out.d_att)  # untrained: far from one mode
    out.d_att.mean().backward()
    assert model.concatconv[2].weight.grad is None
    assert model.classif[2].weight.grad is None
    assert model.dres1_att[0][0].weight.grad is not None
    model.eval()
    with torch.inference_mode():
        prediction = model(left, right)
        model.peak_radius = None  # the paper's soft-argmin over the whole range
        soft = model(left, right)
        model.train()
        soft_train = model(left, right)
    assert isinstance(prediction, DisparityPrediction) and isinstance(soft, DisparityPrediction)
    assert prediction.disparity.shape == (1, 32, 64)
    assert not torch.allclose(prediction.disparity, soft.disparity)
    assert isinstance(soft_train, FastTrainOutput) and soft_train.d_att is not None
    torch.testing.assert_close(soft_train.d_att_peak, soft_train.d_att)
    assert prediction.confidence.min() >= 0 and prediction.confidence.max() <= 1


def test_freeze_attention_stage() -> None:
    model = trained_head(acvnet_fast(max_disparity_px=64, freeze_attention=True)).train()
    left, right = small_pair(3)
    out = model(left, right)
    assert isinstance(out, FastTrainOutput)
    assert out.d_att is None and out.d is not None
    # The refinement's centre comes along, without a gradient path, for a loss on d
    # restricted to the hypotheses' reach; d stays within +-5 input px (2.5 half-res) of it.
    assert out.d_att_peak is not None and not out.d_att_peak.requires_grad
    assert float((out.d.detach() - out.d_att_peak).abs().max()) <= 5.0 + 1e-3
    out.d.mean().backward()
    frozen = ('feature_extraction', 'patch', 'dres1_att', 'dres2_att', 'classif_att')
    for name, param in model.named_parameters():
        trainable = param.grad is not None and bool(param.grad.any())
        assert trainable != name.startswith(frozen), name


def test_frozen_part_keeps_its_batchnorm_statistics() -> None:
    model = acvnet_fast(max_disparity_px=64, freeze_attention=True).train()
    frozen = model.frozen_modules
    assert {n.split('.')[0] for n, p in model.named_parameters() if n.startswith(frozen)} == {
        'feature_extraction', 'patch', 'patch_l1', 'patch_l2', 'patch_l3', 'dres1_att',
        'dres2_att', 'classif_att'}
    for name, module in model.named_modules():
        if name:
            assert module.training != name.startswith(frozen), name
    before = {k: v.clone() for k, v in model.state_dict().items() if 'running' in k}
    left, right = small_pair(4)
    out = model(left, right)
    assert isinstance(out, FastTrainOutput) and out.d is not None
    after = model.state_dict()
    for key, value in before.items():
        moved = not torch.equal(after[key], value)
        assert moved != key.startswith(frozen), key  # the rest (concatconv, dres0...) moves
    model.freeze_attention = False
    model.train()
    assert all(m.training for m in model.modules())


def test_both_stage_flags_are_refused_in_training() -> None:
    model = acvnet_fast(max_disparity_px=64, attention_only=True, freeze_attention=True)
    left, right = small_pair()
    with pytest.raises(InputError, match='attention_only and freeze_attention'):
        model(left, right)


def test_eval_output_and_range() -> None:
    model = acvnet_fast(max_disparity_px=64).eval()
    left, right = small_pair(4)
    with torch.inference_mode():
        out = model(left, right)
    assert isinstance(out, DisparityPrediction)
    assert out.disparity.shape == out.confidence.shape == (1, 32, 64)
    # Half-resolution hypotheses lie in [0, 31] -> full resolution [0, 62].
    assert out.disparity.min() >= 0 and out.disparity.max() <= 62
    assert out.confidence.min() >= 0 and out.confidence.max() <= 1


def test_eval_batches_both_images_with_the_same_result() -> None:
    model = acvnet_fast(max_disparity_px=64).eval()
    left, right = small_pair(5)
    with torch.inference_mode():
        batched = model(left, right)
        model.batch_sides_in_eval = False
        separate = model(left, right)
    assert isinstance(batched, DisparityPrediction) and isinstance(separate, DisparityPrediction)
    # Equal up to float rounding (the convolution kernels may differ with the batch size).
    torch.testing.assert_close(batched.disparity, separate.disparity, atol=0.05, rtol=0)
    torch.testing.assert_close(batched.confidence, separate.confidence, atol=0.01, rtol=0)


def test_constructor_rejects_bad_max_disparity() -> None:
    with pytest.raises(InputError, match='multiple of 64'):
        ACVNetFast(max_disparity_px=96)


def test_confidence_is_the_attention_mass_in_the_searched_span(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import acv_core.nets.acvnet_fast as fast
    from acv_core.nets.heads import upsample_logits, upsample_map, window_mass

    torch.manual_seed(5)
    model = trained_head(acvnet_fast(max_disparity_px=64)).eval()
    captured: dict[str, torch.Tensor] = {}
    model.classif_att.register_forward_hook(
        lambda _m, _i, out: captured.__setitem__('logits', out.detach()))
    calls = []

    def recording(prob: torch.Tensor, center: torch.Tensor, radius: float) -> torch.Tensor:
        calls.append((prob, center, radius))
        return window_mass(prob, center, radius)

    monkeypatch.setattr(fast, 'window_mass', recording)
    left, right = small_pair(6, 64, 128)
    with torch.inference_mode():
        prediction = model(left, right)
    assert isinstance(prediction, DisparityPrediction) and len(calls) == 1
    prob, center, radius = calls[0]
    assert radius == 3.0  # 6 hypotheses 1 half-resolution px apart
    expected_prob = torch.softmax(upsample_logits(captured['logits'], (32, 32, 64)), dim=1)
    torch.testing.assert_close(prob, expected_prob)  # the full-range attention distribution
    # ... around the final estimate, not d_att
    torch.testing.assert_close(upsample_disparity(center, (64, 128)), prediction.disparity)
    want = upsample_map(window_mass(expected_prob, center, 3.0), (64, 128))
    torch.testing.assert_close(prediction.confidence, want)
    assert 0.0 < float(prediction.confidence.mean()) < 1.0
