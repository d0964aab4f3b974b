"""The full ACVNet: official state_dict layout, checkpoint loading, train-mode outputs."""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import pytest
import torch

from acv_core.errors import InputError
from acv_core.nets.acvnet import ACVNet, ACVNetTrainOutput, acvnet
from acv_core.nets.heads import DisparityPrediction

#: Keys and shapes of the official checkpoint (without ``module.``), in checkpoint order.
REFERENCE = Path(__file__).parent / 'data' / 'acvnet_state_dict.txt'


@pytest.fixture(autouse=True)
def _few_threads() -> None:
    torch.set_num_threads(2)


def reference_entries() -> list[tuple[str, list[int]]]:
    entries = []
    for line in REFERENCE.read_text().splitlines():
        key, shape = line.split('\t')
        dims = shape.strip('[]')
        entries.append((key, [int(v) for v in dims.split(',')] if dims else []))
    return entries


def test_state_dict_matches_the_official_checkpoint_layout() -> None:
    state = acvnet().state_dict()
    expected = reference_entries()
    assert len(expected) == 561
    assert list(state) == [key for key, _ in expected]
    for key, shape in expected:
        assert list(state[key].shape) == shape, key
    buffers = sum(t.numel() for k, t in state.items() if 'running' in k or 'num_batches' in k)
    assert buffers == 12_570


def test_parameter_shapes_do_not_depend_on_the_max_disparity() -> None:
    small = acvnet(max_disparity_px=64).state_dict()
    large = acvnet(max_disparity_px=512).state_dict()
    assert [(k, v.shape) for k, v in small.items()] == [(k, v.shape) for k, v in large.items()]


def test_official_format_checkpoint_loads_strictly_and_runs() -> None:
    # What the official trainer saves: {'epoch', 'model': DataParallel state_dict, 'optimizer'}.
    generator = torch.Generator().manual_seed(1)
    official = OrderedDict()
    for key, shape in reference_entries():
        if key.endswith('num_batches_tracked'):
            official['module.' + key] = torch.tensor(7, dtype=torch.int64)
        elif key.endswith('running_var'):
            official['module.' + key] = torch.rand(shape, generator=generator) + 0.5
        else:
            official['module.' + key] = torch.randn(shape, generator=generator) * 0.05
    checkpoint = {'epoch': 63, 'model': official, 'optimizer': {}}
    state = {k.removeprefix('module.'): v for k, v in checkpoint['model'].items()}
    model = acvnet()
    model.load_state_dict(state, strict=True)
    for key, value in model.state_dict().items():
        assert torch.equal(value, state[key]), key
    model.eval()
    with torch.inference_mode():
        out = model(torch.randn(1, 3, 32, 64), torch.randn(1, 3, 32, 64), max_disparity_px=64)
    assert isinstance(out, DisparityPrediction)
    assert out.disparity.shape == (1, 32, 64)
    assert torch.isfinite(out.disparity).all()


def test_official_keys_refused_with_a_wrong_shape() -> None:
    state = acvnet().state_dict()
    state['patch.weight'] = torch.zeros(40, 1, 3, 3, 3)
    with pytest.raises(RuntimeError, match=r'patch\.weight'):
        acvnet().load_state_dict(state, strict=True)


def small_pair(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    return (
        torch.randn(1, 3, 32, 64, generator=generator),
        torch.randn(1, 3, 32, 64, generator=generator),
    )


def test_gradients_reach_every_parameter() -> None:
    model = acvnet(max_disparity_px=64).train()
    left, right = small_pair()
    out = model(left, right)
    assert isinstance(out, ACVNetTrainOutput)
    assert all(t is not None and t.shape == (1, 32, 64) for t in out)
    loss = sum(
        w * t.mean() for w, t in zip((0.5, 0.5, 0.7, 1.0), out, strict=True) if t is not None
    )
    assert isinstance(loss, torch.Tensor)
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.any()]
    assert missing == []


def test_attention_only_stage() -> None:
    model = acvnet(max_disparity_px=64, attention_only=True).train()
    left, right = small_pair(1)
    out = model(left, right)
    assert isinstance(out, ACVNetTrainOutput)
    assert out.d_att is not None and out.d_att.shape == (1, 32, 64)
    assert out.d0 is None and out.d1 is None and out.d2 is None
    out.d_att.mean().backward()
    assert model.concatconv[0][0].weight.grad is None  # concat branch skipped
    assert model.classif_att_[2].weight.grad is not None
    model.eval()
    with torch.inference_mode():
        prediction = model(left, right)
    assert isinstance(prediction, DisparityPrediction)
    assert prediction.confidence.min() >= 0 and prediction.confidence.max() <= 1


def test_freeze_attention_stage() -> None:
    model = acvnet(max_disparity_px=64, freeze_attention=True).train()
    left, right = small_pair(2)
    out = model(left, right)
    assert isinstance(out, ACVNetTrainOutput)
    assert out.d_att is None
    assert all(t is not None and t.shape == (1, 32, 64) for t in (out.d0, out.d1, out.d2))
    assert out.d2 is not None
    out.d2.mean().backward()
    frozen = ('feature_extraction', 'patch', 'dres1_att_', 'dres2_att_', 'classif_att_')
    for name, param in model.named_parameters():
        if name.split('.')[0] in frozen:
            assert param.grad is None, name
    assert model.concatconv[0][0].weight.grad is not None
    assert model.classif2[2].weight.grad is not None
    for name, module in model.named_modules():  # the frozen part keeps running statistics
        if name:
            assert module.training != name.startswith(model.frozen_modules), name
    assert set(model.frozen_modules) >= set(frozen)


def test_both_stage_flags_are_refused_in_training() -> None:
    model = acvnet(max_disparity_px=64, attention_only=True, freeze_attention=True).train()
    left, right = small_pair()
    with pytest.raises(InputError, match='attention_only and freeze_attention'):
        model(left, right)


def test_eval_returns_d2_and_a_confidence() -> None:
    model = acvnet(max_disparity_px=64).eval()
    left, right = small_pair(3)
    with torch.inference_mode():
        out = model(left, right)
    assert isinstance(out, DisparityPrediction)
    assert out.disparity.shape == out.confidence.shape == (1, 32, 64)
    assert out.confidence.min() >= 0 and out.confidence.max() <= 1
    assert out.disparity.min() >= 0 and out.disparity.max() <= 63


def test_constructor_rejects_bad_max_disparity() -> None:
    with pytest.raises(InputError, match='multiple of 64'):
        ACVNet(max_disparity_px=100)
