"""ACVNet-Fast without its half-resolution aggregation: the attention's peak estimate refined
at full resolution, weights without the aggregation's keys, ``train-refinement
--without-half-aggregation`` and the runtime backends on such weights."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from acv_core.cli import main as cli_main
from acv_core.datasets.synthetic import generate_pair
from acv_core.errors import InputError, WeightsError
from acv_core.inference.session import StereoMatcher
from acv_core.inference.weights import (
    AGGREGATION_REMOVED_KEY,
    HALF_AGGREGATION_PREFIXES,
    NO_AGGREGATION_VERSION_MARK,
    WeightsMetadata,
    has_half_aggregation,
    load_model,
    load_weights,
    save_weights,
    without_half_aggregation,
)
from acv_core.nets.acvnet_fast import FastTrainOutput, acvnet_fast
from acv_core.nets.builder import build_model, run_network
from acv_core.nets.refinement import FullResolutionRefinement
from acv_core.training import refinement as tr
from acv_core.training.refinement_export import export_weights

META = WeightsMetadata(variant='acvnet_fast', max_disparity_px=64, training_data='test',
                       version='t1+fullres5')


@pytest.fixture(autouse=True)
def _few_threads() -> None:
    torch.set_num_threads(2)


def _full_model(seed: int = 11) -> torch.nn.Module:
    torch.manual_seed(seed)
    model = acvnet_fast(max_disparity_px=64, full_refinement=True)
    assert model.refine_full is not None
    for param in model.refine_full.parameters():  # a refinement that moves d
        torch.nn.init.normal_(param, 0.0, 0.05)
    return model.eval()


def _pair(seed: int = 3, height: int = 64, width: int = 96) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    return (torch.randn(1, 3, height, width, generator=generator),
            torch.randn(1, 3, height, width, generator=generator))


def test_without_it_d_is_the_attention_estimate_refined_at_full_resolution() -> None:
    full = _full_model()
    state = without_half_aggregation(full.state_dict())
    assert not has_half_aggregation(state) and has_half_aggregation(full.state_dict())
    dropped = set(full.state_dict()) - set(state)
    assert dropped and all(k.startswith(HALF_AGGREGATION_PREFIXES) for k in dropped)
    assert not any(k.startswith(('dres1_att.', 'classif_att.')) for k in dropped)
    lean = build_model('acvnet_fast', max_disparity_px=64, full_refinement=True,
                       half_aggregation=False)
    assert set(lean.state_dict()) == set(state)  # the network without it has none of its keys
    lean.load_state_dict(state, strict=True)
    lean.eval()
    left, right = _pair()
    with torch.inference_mode():
        got = run_network(lean, left, right)
        full.attention_only = True  # the attention's peak estimate and its confidence
        estimate = run_network(full, left, right)
        full.attention_only = False
        with_aggregation = run_network(full, left, right)
        assert full.refine_full is not None
        expected = full.refine_full(left, right, estimate.disparity, estimate.confidence)
    assert torch.equal(got.confidence, estimate.confidence)
    assert not torch.allclose(got.disparity, estimate.disparity, atol=1e-3)  # refined
    torch.testing.assert_close(got.disparity, expected, rtol=0, atol=1e-4)
    assert not torch.allclose(got.disparity, with_aggregation.disparity, atol=1e-3)
    # without a refinement the output is the estimate itself
    plain = build_model('acvnet_fast', max_disparity_px=64, half_aggregation=False)
    plain.load_state_dict({k: v for k, v in state.items() if not k.startswith('refine_full.')})
    with torch.inference_mode():
        alone = run_network(plain.eval(), left, right)
    torch.testing.assert_close(alone.disparity, estimate.disparity, rtol=0, atol=1e-5)


def test_without_it_only_the_attention_stage_trains() -> None:
    lean = build_model('acvnet_fast', max_disparity_px=64, half_aggregation=False).train()
    left, right = _pair()
    with pytest.raises(InputError, match='only its attention branch trains'):
        lean(left, right)
    lean.attention_only = True
    out = lean(left, right)
    assert isinstance(out, FastTrainOutput) and out.d is None and out.d_att is not None
    out.d_att.mean().backward()
    assert lean.classif_att[2].weight.grad is not None
    with pytest.raises(InputError, match='acvnet_fast only'):
        build_model('acvnet', half_aggregation=False)


def test_weights_without_its_keys_load_into_a_network_without_it(tmp_path: Path) -> None:
    full = _full_model()
    lean_file, partial_file = tmp_path / 'lean.safetensors', tmp_path / 'partial.safetensors'
    save_weights(lean_file, without_half_aggregation(full.state_dict()), META)
    partial = {k: v for k, v in full.state_dict().items() if not k.startswith('dres0.')}
    save_weights(partial_file, partial, META)
    lean, _ = load_model('acvnet_fast', lean_file)
    assert lean.half_aggregation is False
    assert getattr(lean, 'refine_full', None) is not None
    alone, _ = load_model('acvnet_fast', lean_file, full_refinement=False)
    assert alone.half_aggregation is False and alone.refine_full is None
    # some of its keys but not all: a broken file, refused, not built without it
    with pytest.raises(WeightsError, match='missing keys: dres0'):
        load_model('acvnet_fast', partial_file)
    # the matcher runs such weights, and their output is the network's
    left = (np.random.default_rng(1).random((64, 96, 3)) * 255).astype(np.uint8)
    right = np.roll(left, -4, axis=1)
    result = StereoMatcher('acvnet_fast', weights=lean_file, device='cpu', precision='fp32',
                           max_disparity_px=64, sgbm_fusion=False).match(left, right)
    assert result.disparity.shape == (64, 96) and np.isfinite(result.disparity).all()


def test_train_refinement_without_it_writes_weights_without_it(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    start = tmp_path / 'start.safetensors'  # a network with its aggregation, and a refinement
    save_weights(start, _full_model().state_dict(), META)
    start_state = load_weights(start, variant='acvnet_fast')[0]
    network = tr.load_network(str(start), half_aggregation=False)
    assert network.half_aggregation is False
    assert getattr(network, 'refine_full', None) is None
    out = tmp_path / 'lean.safetensors'
    args = ['train-refinement', '--run-dir', str(tmp_path / 'run'), '--out', str(out),
            '--weights', str(start), '--scenes', '2', '--steps', '2', '--crop', '64x128',
            '--val-pairs', '1', '--validate-every', '2', '--init-refinement', '--threads', '2',
            '--quiet']
    code = cli_main([*args, '--without-half-aggregation'])
    assert code == 0, capsys.readouterr().err
    capsys.readouterr()
    state, meta = load_weights(out, variant='acvnet_fast')
    assert meta is not None and not has_half_aggregation(state)
    assert meta.version == f't1{NO_AGGREGATION_VERSION_MARK}+fullres7'  # 5 + 2 steps
    # trained and scored on the network without it: no caveat that its figures had it
    assert AGGREGATION_REMOVED_KEY not in meta.extra
    assert json.loads(meta.extra['full_refinement_recipe'])['half_aggregation'] is False
    for key, value in state.items():  # the network's tensors are the ones it started from
        if not key.startswith('refine_full.'):
            assert torch.equal(value, start_state[key]), key
    model, _ = load_model('acvnet_fast', out)
    assert model.half_aggregation is False
    # the cache holds the lean network's output: its d is the attention's estimate
    with np.load(tmp_path / 'run' / 'cache' / 'scenes_00000.npz') as archive:
        left, right, cached = archive['left'][:1], archive['right'][:1], archive['d'][:1]
    with torch.inference_mode():
        d = run_network(network, tr._normalised(left), tr._normalised(right)).disparity
    assert float(np.abs(d.numpy() - cached.astype(np.float32)).max()) < 0.1
    # a run directory is one network: the same command with the aggregation is refused
    assert cli_main(args) == 2
    assert 'made for a different network than this run' in capsys.readouterr().err
    # weights already without it keep one mark when refined again
    again = tmp_path / 'again.safetensors'
    cfg = tr.RefinementConfig(run_dir=str(tmp_path / 'run2'), weights=str(out), steps=3,
                              init_refinement=True, half_aggregation=False)
    export_weights(cfg, FullResolutionRefinement(), again, {})
    again_meta = load_weights(again, variant='acvnet_fast')[1]
    assert again_meta is not None and again_meta.version == 't1-noagg+fullres10'
    # the same without the flag: weights without it are refined without it, and say so
    cfg = replace(cfg, half_aggregation=True)
    export_weights(cfg, FullResolutionRefinement(), again, {})
    again_meta = load_weights(again, variant='acvnet_fast')[1]
    assert again_meta is not None and again_meta.version == 't1-noagg+fullres10'
    assert json.loads(again_meta.extra['full_refinement_recipe'])['half_aggregation'] is False


@pytest.mark.parametrize('backend', ('onnxruntime', 'openvino'))
def test_runtime_backends_run_weights_without_it(backend: str, tmp_path: Path) -> None:
    pytest.importorskip(backend)
    lean_file = tmp_path / 'lean.safetensors'
    save_weights(lean_file, without_half_aggregation(_full_model().state_dict()), META)
    pair = generate_pair(21, height=64, width=96, max_disparity_px=24.0)
    options = dict(weights=lean_file, device='cpu', precision='fp32', max_disparity_px=64,
                   sgbm_fusion=False, cache_dir=tmp_path / 'cache')
    expected = StereoMatcher('acvnet_fast', **options).match(pair.left, pair.right)
    got = StereoMatcher('acvnet_fast', backend=backend, **options).match(pair.left, pair.right)
    assert float(np.abs(got.disparity - expected.disparity).mean()) <= 0.05
    assert float(np.abs(got.confidence - expected.confidence).mean()) <= 1e-3


def test_info_counts_the_network_shipped_weights_without_it_build(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    from acv_core.inference import weights as weights_mod
    from acv_core.nets.builder import count_parameters

    full = _full_model()
    removed = WeightsMetadata(variant='acvnet_fast', max_disparity_px=64, training_data='test',
                              version='t1-noagg+fullres5',
                              extra={AGGREGATION_REMOVED_KEY: 't1+fullres5'})
    save_weights(tmp_path / 'acvnet_fast.safetensors',
                 without_half_aggregation(full.state_dict()), removed)
    monkeypatch.setattr(weights_mod, 'PRETRAINED_DIR', tmp_path)
    lean = build_model('acvnet_fast', half_aggregation=False)
    assert count_parameters(lean) < count_parameters(build_model('acvnet_fast'))
    assert cli_main(['info', '--json']) == 0
    fast = json.loads(capsys.readouterr().out)['variants']['acvnet_fast']
    assert fast['parameters'] == count_parameters(lean) and fast['half_aggregation'] is False
    assert cli_main(['info']) == 0
    out = capsys.readouterr().out
    assert (f'parameters       {count_parameters(lean):,} (without the half-resolution '
            'aggregation) + ') in out
    assert ('  aggregation      left out of t1+fullres5: the validation figures above were '
            'measured with it\n') in out


def test_train_fusion_without_it_fits_and_writes_weights_without_it(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from acv_core.inference.fusion import METADATA_KEY

    start = tmp_path / 'start.safetensors'
    save_weights(start, _full_model().state_dict(), META)
    out = tmp_path / 'fused.safetensors'
    code = cli_main(['train-fusion', '--weights', str(start), '--out', str(out), '--scenes', '2',
                     '--photographic-scenes', '0', '--size', '128x256', '--max-disparity', '64',
                     '--without-half-aggregation', '--threads', '2', '--quiet'])
    assert code == 0, capsys.readouterr().err
    state, meta = load_weights(out, variant='acvnet_fast')
    assert meta is not None and not has_half_aggregation(state)
    assert meta.version.startswith(f't1{NO_AGGREGATION_VERSION_MARK}+fullres5+sgbm-')
    assert METADATA_KEY in meta.extra and meta.extra[AGGREGATION_REMOVED_KEY] == 't1+fullres5'
    assert set(state) == set(without_half_aggregation(_full_model().state_dict()))
    matcher = StereoMatcher('acvnet_fast', weights=out, device='cpu', precision='fp32',
                            max_disparity_px=64)
    assert matcher.fusion is not None and matcher.model.half_aggregation is False
