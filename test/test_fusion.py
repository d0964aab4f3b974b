"""SGBM fusion: the features, the stored choice, its fit, StereoMatcher and train-fusion."""

from __future__ import annotations

import json
import math
import re
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from torch import Tensor

from acv_core.cli import main as cli_main
from acv_core.errors import InputError, WeightsError
from acv_core.inference import session as session_mod
from acv_core.inference.fusion import (
    FEATURE_NAMES,
    METADATA_KEY,
    LogisticChoice,
    SgbmFusion,
    fusion_features,
)
from acv_core.inference.session import StereoMatcher
from acv_core.inference.sgbm import as_uint8, sgbm_disparity
from acv_core.inference.weights import (
    WeightsMetadata,
    default_weights_path,
    load_weights,
    save_weights,
)
from acv_core.nets.builder import StereoOutput, build_model
from acv_core.training.fusion import FusionSample, fit_fusion

SHIFT_PX = 8
NAMES = list(FEATURE_NAMES)


def _textured_pair(height: int = 64, width: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """A blurred random texture and, as the right view, the same moved SHIFT_PX to the left:
    disparity SHIFT_PX everywhere (the right view sees x - SHIFT_PX where x >= SHIFT_PX)."""
    import cv2

    rng = np.random.default_rng(3)
    base = cv2.GaussianBlur(rng.integers(0, 256, (height, width + SHIFT_PX), np.uint8)
                            .astype(np.float32), (3, 3), 0.8)
    left = np.repeat(base[:, :width, None], 3, axis=2).astype(np.uint8)
    right = np.repeat(base[:, SHIFT_PX:, None], 3, axis=2).astype(np.uint8)
    return np.ascontiguousarray(left), np.ascontiguousarray(right)


def _rule(feature: str, sign: float) -> SgbmFusion:
    """A choice that takes SGBM where ``sign * feature > 0`` (in the feature's own units)."""
    count = len(NAMES)
    weight = [0.0] * count
    weight[NAMES.index(feature)] = 100.0 * sign
    return SgbmFusion(tuple(weight), 0.0, (0.0,) * count, (1.0,) * count)


def test_fuse_applies_both_regressions_to_the_whole_image_features() -> None:
    """The fused output is the far choice and the near blend evaluated on
    :func:`fusion_features` of the whole image (what the fit saw), pixel for pixel, also at
    the image border and out of frame."""
    from acv_core.datasets.synthetic import generate_pair

    scene = generate_pair(4, height=80, width=144, max_disparity_px=40.0)
    rng = np.random.default_rng(0)
    network = (scene.disparity + rng.normal(0, 3, scene.disparity.shape)).astype(np.float32)
    confidence = rng.random(network.shape).astype(np.float32)
    sgbm, matched = sgbm_disparity(scene.left, scene.right, max_disparity_px=64)
    full = fusion_features(scene.left, scene.right, network, confidence, sgbm)
    count = len(NAMES)
    weight = [0.0] * count
    weight[NAMES.index('correlation_gain')] = 4.0
    weight[NAMES.index('cost_gain')] = 3.0
    # means and scales of every feature's own size, as a fit leaves them
    fusion = replace(_rule('correlation_gain', 1.0), near=LogisticChoice(
        tuple(weight), -0.5, tuple(0.02 * k for k in range(count)),
        tuple(0.5 + 0.1 * k for k in range(count))))
    fused, fused_confidence, taken = fusion.fuse(scene.left, scene.right, network, confidence,
                                                max_disparity_px=64)
    far = matched & (np.abs(network - sgbm) >= fusion.min_gap_px)
    near = matched & ~far
    assert far.mean() > 0.05 and near.mean() > 0.2 and (~matched).any()
    p_far = fusion.probability(full)
    assert fusion.near is not None
    p_near = fusion.near.probability(full)
    # the regression as written, against its folded, map-by-map evaluation
    z = ((full - np.asarray(fusion.near.mean)) / np.asarray(fusion.near.scale)
         ) @ np.asarray(fusion.near.weight) + fusion.near.bias
    np.testing.assert_allclose(p_near, 1.0 / (1.0 + np.exp(-z)), rtol=0, atol=1e-6)
    kept = far & (p_far > 0.5)
    assert 0 < kept.sum() < far.sum()
    np.testing.assert_array_equal(taken, kept | (near & (p_near > 0.5)))
    np.testing.assert_array_equal(fused[kept], sgbm[kept])
    np.testing.assert_array_equal(fused_confidence[kept], p_far[kept])
    np.testing.assert_allclose(fused[near], (network + p_near * (sgbm - network))[near],
                               rtol=0, atol=1e-5)
    assert np.abs(fused - network)[near].mean() > 0.05  # the blend moved them
    rest = ~kept & ~near
    np.testing.assert_array_equal(fused[rest], network[rest])
    np.testing.assert_array_equal(fused_confidence[~kept], confidence[~kept])


def test_features_of_a_pair_whose_disparity_is_known() -> None:
    left, right = _textured_pair()
    height, width = left.shape[:2]
    network = np.full((height, width), float(SHIFT_PX), np.float32)
    sgbm = np.full((height, width), SHIFT_PX + 6.0, np.float32)
    confidence = np.full((height, width), 0.25, np.float32)
    f = fusion_features(left, right, network, confidence, sgbm)
    assert f.shape == (height, width, len(NAMES)) and f.dtype == np.float32
    inside = (slice(8, -8), slice(SHIFT_PX + 8, -8))

    def at(name: str) -> np.ndarray:
        return f[..., NAMES.index(name)][inside]

    assert np.all(at('confidence') == 0.25)
    assert at('network_correlation').min() > 0.95  # the right disparity: the views agree
    assert at('network_cost').max() < 1e-3
    assert at('sgbm_correlation').mean() < 0.5 and at('sgbm_cost').mean() > 0.05
    assert np.allclose(at('gap'), 6.0 / 32) and np.allclose(at('network_disparity'), 8.0 / 64)
    assert np.allclose(at('sgbm_disparity'), 14.0 / 64)
    assert np.allclose(at('correlation_gain'), at('sgbm_correlation') - at('network_correlation'))
    assert np.allclose(at('cost_gain'), at('network_cost') - at('sgbm_cost'))
    assert at('texture').min() > 0.0
    # in frame: (x - d) / 32, clipped to [-1, 1]
    row = f[0, :, NAMES.index('network_in_frame')]
    assert row[0] == pytest.approx(-8.0 / 32) and row[SHIFT_PX] == 0.0 and row[-1] == 1.0
    assert f[0, 0, NAMES.index('sgbm_in_frame')] == pytest.approx(-14.0 / 32)


def test_roughness_and_density_measures() -> None:
    """Each disparity's distance to its 5x5 median (at most 4 px) and the share of SGBM's
    matches in the 7x7 window; ``names`` picks and orders the columns."""
    left, right = _textured_pair()
    height, width = left.shape[:2]
    network = np.full((height, width), float(SHIFT_PX), np.float32)
    network[20, 40] += 2.5  # an outlier 2.5 px off its neighbours
    sgbm = np.full((height, width), SHIFT_PX + 0.5, np.float32)
    sgbm[30, 60] += 9.0  # off by more than the cap
    matched = np.ones((height, width), bool)
    matched[:, 100:] = False
    f = fusion_features(left, right, network, np.zeros_like(network), sgbm, matched=matched)
    rough_n = f[..., NAMES.index('network_roughness')]
    rough_s = f[..., NAMES.index('sgbm_roughness')]
    assert rough_n[20, 40] == pytest.approx(2.5) and np.count_nonzero(rough_n) == 1
    assert rough_s[30, 60] == pytest.approx(4.0) and np.count_nonzero(rough_s) == 1
    density = f[..., NAMES.index('sgbm_density')]
    assert density[32, 50] == 1.0 and density[32, 120] == 0.0
    assert density[32, 100] == pytest.approx(3 / 7)  # 3 of the 7 columns matched
    everywhere = fusion_features(left, right, network, np.zeros_like(network), sgbm)
    assert np.all(everywhere[..., NAMES.index('sgbm_density')] == 1.0)
    picked = fusion_features(left, right, network, np.zeros_like(network), sgbm,
                             matched=matched, names=('sgbm_density', 'gap'))
    np.testing.assert_array_equal(picked, f[..., [NAMES.index('sgbm_density'),
                                                  NAMES.index('gap')]])
    with pytest.raises(ValueError, match='unknown fusion features: sharpness'):
        fusion_features(left, right, network, network, sgbm, names=('sharpness',))


def test_a_fusion_fitted_on_the_first_13_measures_runs_as_fitted() -> None:
    """Weights whose fusion predates the roughness and density measures list 13 features:
    they load, and their regressions see exactly those 13 columns, in their order."""
    from acv_core.datasets.synthetic import generate_pair

    legacy = tuple(NAMES[:13])
    rng = np.random.default_rng(5)
    weight = tuple(float(v) for v in rng.normal(size=13))
    fusion = SgbmFusion(weight, 0.2, (0.1,) * 13, (0.5,) * 13, 3.0,
                        LogisticChoice(weight[::-1], -0.3, (0.0,) * 13, (1.0,) * 13), legacy)
    stored = json.loads(fusion.to_json())
    assert stored['features'] == list(legacy) and len(stored['near']['weight']) == 13
    assert SgbmFusion.from_json(fusion.to_json()) == fusion
    scene = generate_pair(9, height=64, width=128, max_disparity_px=30.0)
    network = (scene.disparity + rng.normal(0, 2, scene.disparity.shape)).astype(np.float32)
    confidence = rng.random(network.shape).astype(np.float32)
    fused, _, _ = fusion.fuse(scene.left, scene.right, network, confidence,
                              max_disparity_px=64)
    sgbm, matched = sgbm_disparity(scene.left, scene.right, max_disparity_px=64)
    full = fusion_features(scene.left, scene.right, network, confidence, sgbm,
                           matched=matched)[..., :13]
    near = matched & (np.abs(network - sgbm) < 3.0)
    assert fusion.near is not None and near.mean() > 0.2
    p = fusion.near.probability(full)
    np.testing.assert_allclose(fused[near], (network + p * (sgbm - network))[near], atol=1e-5)


def test_as_uint8_takes_every_image_the_matcher_takes() -> None:
    grey = np.array([[0, 128, 255]], np.uint8)
    assert as_uint8(grey) is grey or np.array_equal(as_uint8(grey), grey)
    assert np.array_equal(as_uint8(grey.astype(np.uint16) * 257), grey)
    assert np.array_equal(as_uint8(grey.astype(np.float32) / 255.0), grey)
    assert as_uint8(grey[:, :, None]).shape == (1, 3)


def test_json_round_trip_and_refusals() -> None:
    fusion = SgbmFusion(tuple(float(i) for i in range(len(NAMES))), -0.5,
                        (0.1,) * len(NAMES), (2.0,) * len(NAMES), 3.0)
    assert SgbmFusion.from_json(fusion.to_json()) == fusion
    good = json.loads(fusion.to_json())
    for change, words in (({'features': NAMES[:-1]}, 'scale must be a list of 15'),
                          ({'features': [*NAMES[:-1], 'sharpness']}, 'unknown or repeated'),
                          ({'features': [*NAMES[:-1], NAMES[0]]}, 'unknown or repeated'),
                          ({'features': []}, 'non-empty list of names'),
                          ({'weight': [1.0]}, 'weight must be a list of'),
                          ({'mean': [math.nan] * len(NAMES)}, 'mean must be a list'),
                          ({'scale': [0.0] * len(NAMES)}, 'scale must be positive'),
                          ({'bias': 'x'}, 'bias must be'),
                          ({'min_gap_px': -1.0}, 'min_gap_px must be >= 0')):
        with pytest.raises(ValueError, match=words):
            SgbmFusion.from_json(json.dumps({**good, **change}))
    with pytest.raises(ValueError, match='not JSON'):
        SgbmFusion.from_json('{')
    # with a near blend; without one (weights fitted before it) the near pixels stay the network's
    blended = replace(fusion, near=LogisticChoice((0.5,) * len(NAMES), 1.5, (0.0,) * len(NAMES),
                                                  (3.0,) * len(NAMES)))
    assert SgbmFusion.from_json(blended.to_json()) == blended
    assert 'near' not in json.loads(fusion.to_json())
    near = json.loads(blended.to_json())['near']
    for change, words in (({'near': [1]}, 'near must be a JSON object'),
                          ({'near': {**near, 'scale': [-1.0] * len(NAMES)}},
                           'near.scale must be positive'),
                          ({'near': {**near, 'weight': [1.0, 2.0]}}, 'near.weight must be a list'),
                          ({'near': {**near, 'bias': None}}, 'near.bias must be')):
        with pytest.raises(ValueError, match=words):
            SgbmFusion.from_json(json.dumps({**good, **change}))
    with pytest.raises(ValueError, match='each regression needs 16'):
        replace(blended, near=LogisticChoice((0.5,) * 13, 1.5, (0.0,) * 13, (3.0,) * 13))
    with pytest.raises(ValueError, match='distinct names of FEATURE_NAMES'):
        replace(fusion, features=(*NAMES[:-1], 'sharpness'))
    assert SgbmFusion.from_metadata({}, source='w') is None
    with pytest.raises(WeightsError, match="w: metadata 'sgbm_fusion' is unreadable: not JSON"):
        SgbmFusion.from_metadata({METADATA_KEY: '{'}, source='w')


def test_fit_learns_which_method_is_closer() -> None:
    rng = np.random.default_rng(0)

    def sample(count: int) -> FusionSample:
        features = rng.normal(size=(count, len(NAMES))).astype(np.float32)
        sgbm_better = features[:, NAMES.index('correlation_gain')] > 0.2
        sgbm_error = np.where(sgbm_better, 0.5, 9.0).astype(np.float32)
        network_error = np.where(sgbm_better, 7.0, 1.0).astype(np.float32)
        return FusionSample(features, network_error, sgbm_error)

    train = [sample(2000), sample(2000)]
    fusion = fit_fusion(train)
    assert fit_fusion(train) == fusion  # deterministic
    held_out = sample(4000)
    chosen = fusion.probability(held_out.features) > 0.5
    truth = held_out.sgbm_error < held_out.network_error
    assert (chosen == truth).mean() > 0.98
    strongest = int(np.argmax(np.abs(fusion.weight)))
    assert NAMES[strongest] == 'correlation_gain' and fusion.weight[strongest] > 0
    assert fusion.near is None  # no near pixels in these samples
    with pytest.raises(InputError, match='too few pixels'):
        fit_fusion([sample(5)])
    with pytest.raises(InputError, match='too few pixels'):
        fit_fusion([])


def test_fit_learns_the_near_blend_apart_from_the_far_choice() -> None:
    """Near pixels (the two within MIN_GAP_PX) get their own regression: here SGBM is the
    closer one on textured near pixels and never on the far ones, and the two regressions
    learn that apart."""
    rng = np.random.default_rng(1)
    count = 6000
    features = rng.normal(size=(count, len(NAMES))).astype(np.float32)
    near = rng.random(count) < 0.5
    textured = features[:, NAMES.index('texture')] > 0.0
    sgbm_better = near & textured
    sgbm_error = np.where(sgbm_better, 0.2, np.where(near, 0.9, 12.0)).astype(np.float32)
    network_error = np.where(sgbm_better, 0.8, np.where(near, 0.3, 1.0)).astype(np.float32)
    fusion = fit_fusion([FusionSample(features, network_error, sgbm_error, near)])
    assert fusion.near is not None
    p_near = fusion.near.probability(features[near])
    assert ((p_near > 0.5) == textured[near]).mean() > 0.97
    strongest = int(np.argmax(np.abs(fusion.near.weight)))
    assert NAMES[strongest] == 'texture' and fusion.near.weight[strongest] > 0
    assert np.all(fusion.probability(features[~near]) < 0.5)  # far: SGBM never closer
    assert fit_fusion([FusionSample(features, network_error, sgbm_error, near)]) == fusion


def _fake_network(value: float) -> Any:
    def run(network: Any, left: Tensor, right: Tensor, *, max_disparity_px: int) -> StereoOutput:
        batch, _, height, width = left.shape
        disparity = torch.full((batch, height, width), value)
        return StereoOutput(disparity, torch.full_like(disparity, 0.3), disparity <= 64.0)
    return run


def test_matcher_keeps_sgbm_where_the_fitted_choice_says(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(session_mod, 'run_network', _fake_network(20.0))
    model = build_model('acvnet_fast', max_disparity_px=64)
    fused = tmp_path / 'fused.safetensors'
    rule = _rule('gap', 1.0)  # the gap is >= 0: SGBM wherever it is considered
    save_weights(fused, model, WeightsMetadata('acvnet_fast', 64, 'synthetic', 'v1',
                                               extra={METADATA_KEY: rule.to_json()}))
    left, right = _textured_pair()
    sgbm, matched = sgbm_disparity(left, right, max_disparity_px=64)
    considered = matched & (np.abs(sgbm - 20.0) >= 3.0)
    assert 0.3 < considered.mean() < 1.0
    matcher = StereoMatcher(weights=fused, device='cpu', precision='fp32', max_disparity_px=64)
    assert matcher.fusion == rule
    result = matcher.match(left, right)
    assert np.array_equal(result.disparity[considered], sgbm[considered])
    assert np.all(result.disparity[~considered] == 20.0)
    assert np.all(result.confidence[~considered] == pytest.approx(0.3))
    assert np.all(result.confidence[considered] == 1.0)  # the choice's probability
    assert result.sgbm_pixels == int(considered.sum())
    # SGBM found the shift on most of the textured pixels it kept
    assert np.mean(np.abs(result.disparity[considered] - SHIFT_PX) < 1) > 0.9
    # the same weights with the fusion off, and a choice that never takes SGBM
    off = StereoMatcher(weights=fused, device='cpu', precision='fp32', max_disparity_px=64,
                        sgbm_fusion=False)
    assert off.fusion is None
    plain = off.match(left, right)
    assert np.all(plain.disparity == 20.0) and plain.sgbm_pixels == 0
    never = tmp_path / 'never.safetensors'
    save_weights(never, model, WeightsMetadata(
        'acvnet_fast', 64, 'synthetic', 'v1', extra={METADATA_KEY: _rule('gap', -1.0).to_json()}))
    result = StereoMatcher(weights=never, device='cpu', precision='fp32',
                           max_disparity_px=64).match(left, right)
    assert np.all(result.disparity == 20.0) and result.sgbm_pixels == 0


def test_matcher_blends_sgbm_in_where_the_two_are_near(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The near blend: where SGBM matched within MIN_GAP_PX of the network, the output is
    (1 - p) * network + p * sgbm with the network's confidence; far pixels follow the far
    choice; pixels SGBM did not match keep the network's value."""
    network_px = SHIFT_PX + 1.0
    monkeypatch.setattr(session_mod, 'run_network', _fake_network(network_px))
    model = build_model('acvnet_fast', max_disparity_px=64)
    left, right = _textured_pair()
    sgbm, matched = sgbm_disparity(left, right, max_disparity_px=64)
    near = matched & (np.abs(sgbm - network_px) < 3.0)
    far = matched & ~near
    assert near.mean() > 0.5 and (~matched).any()
    count = len(NAMES)
    for p_near in (0.75, 0.25):
        blend = LogisticChoice((0.0,) * count, math.log(p_near / (1 - p_near)), (0.0,) * count,
                               (1.0,) * count)
        fusion = replace(_rule('gap', 1.0), near=blend)
        weights = tmp_path / f'blend{p_near}.safetensors'
        save_weights(weights, model, WeightsMetadata('acvnet_fast', 64, 'synthetic', 'v1',
                                                     extra={METADATA_KEY: fusion.to_json()}))
        result = StereoMatcher(weights=weights, device='cpu', precision='fp32',
                               max_disparity_px=64).match(left, right)
        expected = network_px + p_near * (sgbm[near] - network_px)
        np.testing.assert_allclose(result.disparity[near], expected, rtol=0, atol=1e-5)
        assert np.all(result.confidence[near] == pytest.approx(0.3))
        assert np.array_equal(result.disparity[far], sgbm[far])
        assert np.all(result.disparity[~matched] == network_px)
        taken = int(far.sum()) + (int(near.sum()) if p_near > 0.5 else 0)
        assert result.sgbm_pixels == taken
        if p_near > 0.5:  # most of the textured pixels move towards the true shift
            assert (np.mean(np.abs(result.disparity[near] - SHIFT_PX))
                    < np.mean(np.abs(network_px - SHIFT_PX)) - 0.5)


def test_matcher_refuses_weights_with_an_unreadable_fusion(tmp_path: Path) -> None:
    model = build_model('acvnet_fast', max_disparity_px=64)
    broken = tmp_path / 'broken.safetensors'
    save_weights(broken, model, WeightsMetadata('acvnet_fast', 64, 'synthetic', 'v1',
                                                extra={METADATA_KEY: '[1, 2]'}))
    with pytest.raises(WeightsError, match='is unreadable: not a JSON object'):
        StereoMatcher(weights=broken, device='cpu', precision='fp32', max_disparity_px=64)
    # the network alone still runs them
    assert StereoMatcher(weights=broken, device='cpu', precision='fp32', max_disparity_px=64,
                         sgbm_fusion=False).fusion is None


@pytest.mark.slow
def test_train_fusion_writes_the_same_tensors_with_the_fitted_choice(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shipped = default_weights_path('acvnet_fast')
    assert shipped is not None
    state, meta = load_weights(shipped, variant='acvnet_fast')
    assert meta is not None
    base = tmp_path / 'base.safetensors'  # the shipped tensors without a fusion
    save_weights(base, state, replace(meta, version='v7', extra={
        k: v for k, v in meta.extra.items() if k != METADATA_KEY}))
    outs = [tmp_path / 'a.safetensors', tmp_path / 'b.safetensors']
    for out in outs:
        code = cli_main(['train-fusion', '--weights', str(base), '--out', str(out),
                         '--scenes', '2', '--photographic-scenes', '1', '--size', '64x128',
                         '--max-disparity', '32', '--threads', '2', '--quiet'])
        assert code == 0
    printed = capsys.readouterr().out
    assert f'wrote {outs[0]} (v7+sgbm-blend16): fusion fitted on ' in printed
    assert re.search(r'fitted on (\d+) pixels \((\d+) near\) of 3 scenes$', printed.rstrip())
    written, written_meta = load_weights(outs[0], variant='acvnet_fast')
    again_meta = load_weights(outs[1], variant='acvnet_fast')[1]
    assert again_meta == written_meta  # deterministic (the header's key order is not)
    assert written_meta is not None and written_meta.version == 'v7+sgbm-blend16'
    assert set(written) == set(state)
    assert all(torch.equal(written[k], state[k]) for k in state)
    fusion = SgbmFusion.from_metadata(written_meta.extra, source='written')
    assert fusion is not None and any(w != 0 for w in fusion.weight)
    assert fusion.near is not None and any(w != 0 for w in fusion.near.weight)
    recipe = json.loads(written_meta.extra['sgbm_fusion_recipe'])
    assert recipe['scenes'] == 2 and recipe['photographic_scenes'] == 1
    assert recipe['pixels'] > recipe['near_pixels'] > 0 and recipe['near_blend'] is True
    assert recipe['size'] == '64x128' and recipe['precision'] == 'fp32'
    assert f"{recipe['pixels']} pixels ({recipe['near_pixels']} near)" in printed
    # fitted again from its own output: the version is not suffixed twice
    code = cli_main(['train-fusion', '--weights', str(outs[0]), '--out', str(outs[1]),
                     '--scenes', '2', '--photographic-scenes', '1', '--size', '64x128',
                     '--max-disparity', '32', '--threads', '2', '--quiet'])
    assert code == 0
    assert load_weights(outs[1], variant='acvnet_fast')[1].version == 'v7+sgbm-blend16'


def test_train_fusion_refuses_bad_input(tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / 'w.safetensors')
    for argv, words in (
            (['--scenes', '0', '--photographic-scenes', '0'], 'one of them > 0'),
            (['--max-disparity', '0'], '--max-disparity must be >= 1'),
            (['--size', '16x16'], 'at least 32x32'),
    ):
        assert cli_main(['train-fusion', '--out', out, *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert err.count('\n') == 0 and words in err
    assert cli_main(['train-fusion', '--out', str(tmp_path / 'w.pt')]) == 2
    assert 'must be a .safetensors file' in capsys.readouterr().err
