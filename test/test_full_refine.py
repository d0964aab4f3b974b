"""The optional full-resolution refinement: the module, its place in ACVNet-Fast, loading,
and ``acv-stereo train-refinement`` (cache, training, exact resume, exported weights)."""

from __future__ import annotations

import json
import math
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest
import torch

from acv_core.cli import main as cli_main
from acv_core.errors import InputError, WeightsError
from acv_core.inference.weights import (
    FULL_REFINEMENT_PREFIX,
    WeightsMetadata,
    default_weights_path,
    has_full_refinement,
    load_model,
    load_weights,
    save_weights,
    without_full_refinement,
)
from acv_core.nets import refinement as full_refine
from acv_core.nets.acvnet_fast import acvnet_fast
from acv_core.nets.builder import build_model, run_network
from acv_core.nets.refinement import (
    ADDED_CANDIDATE_LOGIT,
    CORRELATION_VARIANCE_FLOOR,
    CORRELATION_WINDOW_PX,
    PROPAGATION_OFFSETS_PX,
    WIDE_LAYOUT,
    WIDE_SHIFTS_PX,
    FullResolutionRefinement,
    candidate_count,
    describe_layout,
    is_runnable_layout,
    layout_of,
    upgrade_state,
    warp_to_left,
    window_correlation,
)
from acv_core.training import refinement as tr
from acv_core.training.refinement_export import export_weights

SHIPPED_WEIGHTS = default_weights_path('acvnet_fast')


@pytest.fixture(autouse=True)
def _few_threads() -> None:
    torch.set_num_threads(2)


def _randomise_residual(module: FullResolutionRefinement, seed: int = 5) -> None:
    torch.nn.init.normal_(module.residual.weight, 0.0, 0.1,
                          generator=torch.Generator().manual_seed(seed))


def test_warp_to_left_moves_the_right_view_by_the_disparity() -> None:
    right = torch.arange(2 * 4 * 10, dtype=torch.float32).reshape(2, 1, 4, 10)
    disparity = torch.full((2, 4, 10), 3.0)
    warped = warp_to_left(right, disparity)
    # x - 3 for x >= 3; zeros where x - 3 falls outside the image
    assert torch.allclose(warped[..., 3:], right[..., :7], atol=1e-4)
    assert torch.allclose(warped[..., :3], torch.zeros(2, 1, 4, 3), atol=1e-4)
    half = warp_to_left(right, torch.full((2, 4, 10), 0.5))
    assert torch.allclose(half[..., 1:], right[..., 1:] - 0.5, atol=1e-4)


def _neighbour_mean(disparity: torch.Tensor) -> torch.Tensor:
    """Mean of the 24 candidate neighbours (3, 9 and 27 px away, edges repeated), by
    indexing."""
    _, height, width = disparity.shape
    total = torch.zeros_like(disparity)
    for radius in (3, 9, 27):
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if (dy, dx) == (0, 0):
                    continue
                rows = (torch.arange(height) + dy * radius).clamp(0, height - 1)
                cols = (torch.arange(width) + dx * radius).clamp(0, width - 1)
                total += disparity[:, rows][:, :, cols]
    return total / 24


def test_untrained_module_blends_the_candidates_and_trains() -> None:
    torch.manual_seed(0)
    module = FullResolutionRefinement().train()
    assert len(PROPAGATION_OFFSETS_PX) == 25 and PROPAGATION_OFFSETS_PX[0] == (0, 0)
    left, right = torch.randn(2, 3, 32, 48), torch.randn(2, 3, 32, 48)
    disparity = torch.rand(2, 32, 48) * 20
    confidence = torch.rand(2, 32, 48)
    out = module(left, right, disparity, confidence)
    assert out.shape == disparity.shape and out.dtype == torch.float32
    # zero residual; candidate weights e^6 / (e^6 + 24) on d itself, 1 / (e^6 + 24) on each
    # of the 24 neighbours
    centre = math.exp(6.0) / (math.exp(6.0) + 24)
    expected = centre * disparity + (1 - centre) * _neighbour_mean(disparity)
    assert torch.allclose(out, expected, atol=1e-4)
    assert 0.94 < centre < 0.95
    out.sum().backward()
    for head in (module.residual, module.select):
        assert head.weight.grad is not None
        assert head.weight.grad.abs().sum() > 0
    _randomise_residual(module)
    changed = module.eval()(left, right, disparity, confidence)
    assert not torch.allclose(changed, disparity)
    assert bool((changed >= 0).all())  # never a negative disparity


def test_acvnet_fast_applies_it_in_inference_only() -> None:
    torch.manual_seed(1)
    plain = acvnet_fast(max_disparity_px=64)
    with_head = acvnet_fast(max_disparity_px=64, full_refinement=True)
    state = with_head.state_dict()
    plain.load_state_dict(without_full_refinement(state))
    assert has_full_refinement(state) and not has_full_refinement(plain.state_dict())
    assert plain.refine_full is None and with_head.refine_full is not None
    assert with_head.refine_full is not None
    _randomise_residual(with_head.refine_full)
    left, right = torch.randn(1, 3, 64, 96), torch.randn(1, 3, 64, 96)
    with torch.inference_mode():
        base = run_network(plain.eval(), left, right)
        refined = run_network(with_head.eval(), left, right)
        assert with_head.refine_full is not None
        expected = with_head.refine_full(left, right, base.disparity, base.confidence)
    assert torch.allclose(refined.confidence, base.confidence)
    assert not torch.allclose(refined.disparity, base.disparity)
    assert torch.allclose(refined.disparity, expected, atol=1e-4)
    # training outputs are the network's own: the module is trained on them, frozen
    plain.train()
    with_head.train()
    torch.manual_seed(2)
    a = plain(left, right)
    torch.manual_seed(2)
    b = with_head(left, right)
    assert a.d is not None and b.d is not None
    assert torch.allclose(a.d, b.d)


def test_only_acvnet_fast_has_it() -> None:
    with pytest.raises(InputError, match='acvnet_fast only'):
        build_model('acvnet', full_refinement=True)


def test_load_model_builds_it_when_the_weights_hold_it(tmp_path: Path) -> None:
    torch.manual_seed(3)
    model = build_model('acvnet_fast', max_disparity_px=64, full_refinement=True)
    meta = WeightsMetadata(variant='acvnet_fast', max_disparity_px=64,
                           training_data='test', version='t1')
    with_file, without_file = tmp_path / 'with.safetensors', tmp_path / 'without.safetensors'
    save_weights(with_file, model, meta)
    save_weights(without_file, without_full_refinement(model.state_dict()), meta)
    loaded, _ = load_model('acvnet_fast', with_file)
    assert getattr(loaded, 'refine_full', None) is not None
    assert any(k.startswith(FULL_REFINEMENT_PREFIX) for k in loaded.state_dict())
    loaded_plain, _ = load_model('acvnet_fast', without_file)
    assert getattr(loaded_plain, 'refine_full', None) is None
    network_alone, _ = load_model('acvnet_fast', with_file, full_refinement=False)
    assert getattr(network_alone, 'refine_full', None) is None
    assert network_alone.state_dict().keys() == loaded_plain.state_dict().keys()


def test_shipped_weights_hold_a_trained_refinement() -> None:
    state, meta = load_weights(SHIPPED_WEIGHTS,
                               variant='acvnet_fast')
    assert has_full_refinement(state)
    assert state[FULL_REFINEMENT_PREFIX + 'residual.weight'].abs().sum() > 0
    assert state[FULL_REFINEMENT_PREFIX + 'select.weight'].abs().sum() > 0  # propagation learnt
    stem = state[FULL_REFINEMENT_PREFIX + 'stem.0.weight']
    assert stem.shape[1] == 114 and stem[:, 70:104].abs().sum() > 0  # the correlations learnt
    assert stem[:, 104:].abs().sum() > 0  # and the wide ones (the shipped layout)
    assert meta is not None and '+fullres' in meta.version
    recipe = json.loads(meta.extra['full_refinement_recipe'])
    assert recipe['span_px'] > 0 and recipe['steps'] >= 1000 and recipe['init_refinement']
    assert 'full_refinement_init_recipe' in meta.extra  # continued from an earlier run
    figures = json.loads(meta.extra['full_refinement_validation'])
    assert figures['val_bad3'] < figures['val_bad3_network']


def _earlier_layout(module: FullResolutionRefinement, candidates: int
                   ) -> dict[str, torch.Tensor]:
    """``module``'s state as an earlier layout with the first ``candidates`` candidates held
    it (0: the first layout, no ``select``; 17: the second; 25: the third), without window
    correlations; columns 0-19 are the inputs before the candidates', then each candidate's
    cost, then each one's difference to d."""
    state = {k: v.clone() for k, v in module.state_dict().items()}
    stem = state['stem.0.weight']
    state['stem.0.weight'] = torch.cat(
        (stem[:, :20 + candidates], stem[:, 45:45 + candidates]), dim=1).clone()
    if candidates == 0:
        del state['select.weight'], state['select.bias']
    else:
        state['select.weight'] = state['select.weight'][:candidates].clone()
        state['select.bias'] = state['select.bias'][:candidates].clone()
    return state


def _save_with_refinement(path: Path, refinement: dict[str, torch.Tensor]) -> None:
    model = build_model('acvnet_fast', max_disparity_px=64)
    state = dict(model.state_dict())
    state.update({FULL_REFINEMENT_PREFIX + k: v for k, v in refinement.items()})
    save_weights(path, state, WeightsMetadata(variant='acvnet_fast', max_disparity_px=64,
                                              training_data='test', version='t+fullres10'))


def _refused_by_load_model(tmp_path: Path, refinement: dict[str, torch.Tensor],
                           match: str) -> Path:
    """Weights holding ``refinement``: ``load_model`` refuses them with a WeightsError
    matching ``match``. Returns their path."""
    path = tmp_path / 'refinement.safetensors'
    _save_with_refinement(path, refinement)
    with pytest.raises(WeightsError, match=match):
        load_model('acvnet_fast', path)
    return path


def test_first_layout_upgrades_to_a_starting_point_and_is_refused_by_loaders(
        tmp_path: Path) -> None:
    torch.manual_seed(4)
    module = FullResolutionRefinement()
    _randomise_residual(module)
    old = _earlier_layout(module, 0)
    assert candidate_count(old) == 0 and not is_runnable_layout(old)
    assert candidate_count(module.state_dict()) == 25 and is_runnable_layout(module.state_dict())
    upgraded = upgrade_state(old)
    assert upgraded.keys() == module.state_dict().keys()
    assert torch.equal(upgraded['stem.0.weight'][:, :20], old['stem.0.weight'])
    assert upgraded['stem.0.weight'][:, 20:].abs().sum() == 0  # the candidates' inputs
    assert upgraded['select.bias'].tolist() == [6.0] + [0.0] * 24
    assert upgraded['select.weight'].abs().sum() == 0
    assert torch.equal(upgraded['residual.weight'], old['residual.weight'])
    with pytest.raises(ValueError, match='earlier layout'):
        upgrade_state(module.state_dict())
    with pytest.raises(ValueError, match='earlier layout'):
        upgrade_state({k: v for k, v in old.items() if k != 'residual.bias'})

    path = _refused_by_load_model(
        tmp_path, old, r'another layout \(0 candidate disparities, no '
        r'window correlations; this version runs 25 candidate disparities, '
        r'with window correlations or 25 candidate disparities, with window correlations and '
        r'wide ones\).*--init-refinement')
    network_alone, _ = load_model('acvnet_fast', path, full_refinement=False)
    assert getattr(network_alone, 'refine_full', None) is None
    # train-refinement --init-refinement starts from the upgraded state
    assert tr._given_refinement(str(path)).keys() == upgraded.keys()
    assert torch.equal(tr._given_refinement(str(path))['select.bias'], upgraded['select.bias'])


def test_second_layout_keeps_its_candidates_and_adds_the_27_px_ring(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    torch.manual_seed(6)
    module = FullResolutionRefinement()
    for tensor in (module.stem[0].weight, module.select.weight, module.select.bias):
        torch.nn.init.normal_(tensor, 0.0, 0.1)
    old = _earlier_layout(module, 17)
    assert candidate_count(old) == 17 and not is_runnable_layout(old)
    upgraded = upgrade_state(old)
    stem, given = upgraded['stem.0.weight'], old['stem.0.weight']
    assert stem.shape == (16, 104, 3, 3) and given.shape == (16, 54, 3, 3)
    assert torch.equal(stem[:, :37], given[:, :37])  # images, d, shift costs, 17 costs
    assert stem[:, 37:45].abs().sum() == 0  # the 27 px ring's costs
    assert torch.equal(stem[:, 45:62], given[:, 37:])  # 17 differences to d
    assert stem[:, 62:].abs().sum() == 0  # the 27 px ring's differences, the correlations
    assert torch.equal(upgraded['select.weight'][:17], old['select.weight'])
    assert upgraded['select.weight'][17:].abs().sum() == 0
    assert torch.equal(upgraded['select.bias'][:17], old['select.bias'])
    assert upgraded['select.bias'][17:].tolist() == [ADDED_CANDIDATE_LOGIT] * 8
    # where the old module kept d, the upgraded one's output hardly moves
    model = FullResolutionRefinement().eval()
    model.load_state_dict(upgraded)
    left, right = torch.randn(1, 3, 32, 64), torch.randn(1, 3, 32, 64)
    disparity, confidence = torch.rand(1, 32, 64) * 20, torch.rand(1, 32, 64)
    model.select.bias.data[0] = 6.0
    model.select.weight.data.zero_()
    out = model(left, right, disparity, confidence)
    model.select.bias.data[17:] = -1e4  # no weight at all on the 27 px ring
    without_ring = model(left, right, disparity, confidence)
    ring_share = 8 * math.exp(ADDED_CANDIDATE_LOGIT) / (
        math.exp(6.0) + upgraded['select.bias'][1:17].exp().sum().item()
        + 8 * math.exp(ADDED_CANDIDATE_LOGIT))
    assert ring_share < 0.005
    assert (out - without_ring).abs().max() <= ring_share * 20 + 1e-4
    assert not torch.allclose(out, without_ring)

    path = _refused_by_load_model(
        tmp_path, old, r'another layout \(17 candidate disparities')
    given_back = tr._given_refinement(str(path))
    assert '17 candidate disparities' in capsys.readouterr().err
    assert given_back.keys() == upgraded.keys()
    assert all(torch.equal(given_back[k], upgraded[k]) for k in upgraded)


def _correlation_by_loops(grey: np.ndarray, warped: np.ndarray, y: int, x: int) -> float:
    """The normalised cross-correlation of one window, the pixels inside the image."""
    half = CORRELATION_WINDOW_PX // 2
    rows = slice(max(y - half, 0), y + half + 1)
    cols = slice(max(x - half, 0), x + half + 1)
    a, b = grey[rows, cols].astype(np.float64), warped[rows, cols].astype(np.float64)
    covariance = ((a - a.mean()) * (b - b.mean())).mean()
    return float(covariance / math.sqrt((a.var() + CORRELATION_VARIANCE_FLOOR)
                                        * (b.var() + CORRELATION_VARIANCE_FLOOR)))


def test_window_correlation_ignores_gain_and_offset_and_is_near_zero_on_flat_windows() -> None:
    torch.manual_seed(7)
    grey = torch.randn(1, 1, 12, 20)
    flat = torch.full((1, 1, 12, 20), 0.3)
    warped = torch.cat((2.5 * grey + 0.7, -grey, torch.randn(1, 1, 12, 20), flat), dim=1)
    out = window_correlation(grey, warped)
    assert out.shape == (1, 4, 12, 20)
    assert torch.allclose(out[:, 0], torch.ones(1, 12, 20), atol=1e-3)  # gain and offset
    assert torch.allclose(out[:, 1], -torch.ones(1, 12, 20), atol=1e-3)
    assert out[:, 2].abs().mean() < 0.4
    assert out[:, 3].abs().max() < 1e-3  # nothing to correlate in a flat window
    g, w = grey[0, 0].numpy(), warped[0, 2].numpy()
    for y, x in ((0, 0), (5, 9), (11, 19), (2, 17)):  # corners and edges: fewer pixels
        assert out[0, 2, y, x].item() == pytest.approx(_correlation_by_loops(g, w, y, x),
                                                       abs=1e-4)
    for height, width in ((12, 20), (2, 5), (7, 7), (1, 9)):  # images narrower than a window too
        counts = full_refine._window_counts(torch.zeros(1, 1, height, width))
        assert torch.equal(counts, full_refine._window_sum(torch.ones(1, 1, height, width)))


def test_cost_windows_are_the_mean_of_the_pixels_inside_the_image() -> None:
    """The costs' 3x3 window means (window sums over the in-image counts) are average pooling
    without the padding, in the ordinary and the export forms."""
    from acv_core.nets.volumes import export_forms

    torch.manual_seed(9)
    for height, width in ((12, 20), (1, 5), (3, 3)):
        x = torch.rand(1, 4, height, width)
        pooled = torch.nn.functional.avg_pool2d(x, 3, stride=1, padding=1,
                                                count_include_pad=False)
        sums = full_refine._window_sum(x, 3) / full_refine._window_counts(x, 3)
        torch.testing.assert_close(sums, pooled, rtol=0, atol=1e-6)
        with export_forms():
            exported = full_refine._window_sum(x, 3) / full_refine._window_counts(x, 3)
        torch.testing.assert_close(exported, pooled, rtol=0, atol=1e-6)


def test_third_layout_upgrades_with_its_output_unchanged(tmp_path: Path) -> None:
    torch.manual_seed(8)
    module = FullResolutionRefinement().eval()
    for tensor in (module.stem[0].weight, module.select.weight, module.select.bias,
                   module.residual.weight):
        torch.nn.init.normal_(tensor, 0.0, 0.1)
    old = _earlier_layout(module, 25)
    assert layout_of(old) == (25, False, False) and not is_runnable_layout(old)
    current = module.state_dict()
    assert layout_of(current) == (25, True, False) and is_runnable_layout(current)
    assert describe_layout(old) == '25 candidate disparities, no window correlations'
    upgraded = upgrade_state(old)
    stem = upgraded['stem.0.weight']
    assert torch.equal(stem[:, :70], old['stem.0.weight'])
    assert stem[:, 70:].abs().sum() == 0  # 9 shift and 25 candidate correlations
    assert torch.equal(upgraded['select.weight'], old['select.weight'])
    assert torch.equal(upgraded['select.bias'], old['select.bias'])
    # the output is the third layout's: its inputs and weights, the correlations weighed 0
    module.load_state_dict(upgraded)
    left, right = torch.randn(1, 3, 24, 40), torch.randn(1, 3, 24, 40)
    disparity, confidence = torch.rand(1, 24, 40) * 12, torch.rand(1, 24, 40)
    out = module(left, right, disparity, confidence)
    module.stem[0].weight.data[:, 70:] = 0.1
    assert not torch.allclose(module(left, right, disparity, confidence), out)
    module.load_state_dict(upgraded)
    assert torch.equal(module(left, right, disparity, confidence), out)
    path = _refused_by_load_model(
        tmp_path, old, r'another layout \(25 candidate disparities, no '
        r'window correlations; this version runs 25 candidate disparities, '
        r'with window correlations or 25 candidate disparities, with window correlations and '
        r'wide ones\)')
    assert torch.equal(tr._given_refinement(str(path))['stem.0.weight'], stem)


def _stem_input(module: FullResolutionRefinement,
                *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """What ``module``'s stem sees, and its output."""
    seen: dict[str, torch.Tensor] = {}
    handle = module.stem[0].register_forward_pre_hook(
        lambda _module, args: seen.update(x=args[0]))
    try:
        out = module(*inputs)
    finally:
        handle.remove()
    return seen['x'], out


def test_wide_correlations_are_the_last_inputs_and_continue_the_current_layout(
        tmp_path: Path) -> None:
    torch.manual_seed(9)
    narrow = FullResolutionRefinement().eval()
    for tensor in (narrow.stem[0].weight, narrow.select.weight, narrow.select.bias,
                   narrow.residual.weight):
        torch.nn.init.normal_(tensor, 0.0, 0.1)
    wide = FullResolutionRefinement(wide_correlations=True).eval()
    assert layout_of(wide.state_dict()) == WIDE_LAYOUT and is_runnable_layout(wide.state_dict())
    assert describe_layout(wide.state_dict()) == ('25 candidate disparities, with window '
                                                  'correlations and wide ones')
    assert wide.stem[0].weight.shape[1] == 104 + len(WIDE_SHIFTS_PX) == 114
    upgraded = upgrade_state(narrow.state_dict(), WIDE_LAYOUT)
    assert torch.equal(upgraded['stem.0.weight'][:, :104], narrow.stem[0].weight)
    assert upgraded['stem.0.weight'][:, 104:].abs().sum() == 0
    wide.load_state_dict(upgraded)
    inputs = (torch.randn(1, 3, 24, 40), torch.randn(1, 3, 24, 40),
              torch.rand(1, 24, 40) * 12 + 6, torch.rand(1, 24, 40))
    x_narrow, out_narrow = _stem_input(narrow, *inputs)
    x_wide, out_wide = _stem_input(wide, *inputs)
    assert torch.equal(x_wide[:, :104], x_narrow)
    left, right, disparity, _ = inputs
    grey = left.mean(1, keepdim=True)
    for i, shift in enumerate(WIDE_SHIFTS_PX):
        warped = warp_to_left(right, disparity + shift).mean(1, keepdim=True)
        torch.testing.assert_close(x_wide[:, 104 + i:105 + i], window_correlation(grey, warped))
    torch.testing.assert_close(out_wide, out_narrow)  # the new inputs weigh nothing yet
    wide.stem[0].weight.data[:, 104:] = 0.1
    assert not torch.allclose(wide(*inputs), out_narrow)
    with pytest.raises(ValueError, match='earlier layout'):
        upgrade_state(narrow.state_dict())  # already the layout asked for
    with pytest.raises(ValueError, match=r'no window correlations, or 25 candidate '
                       r'disparities, with window correlations\)'):
        upgrade_state(wide.state_dict(), WIDE_LAYOUT)
    first = upgrade_state(_earlier_layout(narrow, 0), WIDE_LAYOUT)  # straight from the first
    assert layout_of(first) == WIDE_LAYOUT and first['stem.0.weight'][:, 20:].abs().sum() == 0

    # loaders build the module of the weights' layout
    path = tmp_path / 'wide.safetensors'
    _save_with_refinement(path, wide.state_dict())
    model, _ = load_model('acvnet_fast', path)
    refine = getattr(model, 'refine_full', None)
    assert isinstance(refine, FullResolutionRefinement) and refine.wide_correlations
    assert torch.equal(refine.stem[0].weight, wide.stem[0].weight)
    # train-refinement continues it only with --wide-correlations, and the narrow one into it
    with pytest.raises(InputError, match='and wide ones; continue it with --wide-correlations'):
        tr._given_refinement(str(path))
    assert torch.equal(tr._given_refinement(str(path), WIDE_LAYOUT)['stem.0.weight'],
                       wide.stem[0].weight)
    narrow_path = tmp_path / 'narrow.safetensors'
    _save_with_refinement(narrow_path, narrow.state_dict())
    assert torch.equal(tr._given_refinement(str(narrow_path), WIDE_LAYOUT)['stem.0.weight'],
                       upgraded['stem.0.weight'])


def test_a_layout_neither_earlier_nor_current_is_refused_in_one_line(tmp_path: Path) -> None:
    state = _earlier_layout(FullResolutionRefinement(), 9)  # d and the 3 px ring only
    path = _refused_by_load_model(
        tmp_path, state, r'another layout \(9 candidate disparities, no '
        r'window correlations; this version runs 25')
    with pytest.raises(InputError, match='9 candidate disparities, no window correlations, a '
                       'layout this version neither runs nor continues'):
        tr._given_refinement(str(path))
    with pytest.raises(ValueError, match=r'\(0, 17 or 25 candidate disparities, no window '
                       r'correlations\)'):
        upgrade_state(state)
    state['stem.0.weight'] = state['stem.0.weight'][:, :30]
    assert layout_of(state) is None
    assert describe_layout(state) == '9 candidate disparities, inputs of no known layout'
    with pytest.raises(ValueError, match='earlier layout'):
        upgrade_state(state)


def _cfg(run_dir: Path, **changes: object) -> tr.RefinementConfig:
    base = dict(run_dir=str(run_dir), scenes=2, steps=4, crop=(64, 128), val_pairs=1,
                validate_every=2, checkpoint_minutes=60.0)
    base.update(changes)
    return tr.RefinementConfig(**base)  # type: ignore[arg-type]


@pytest.fixture(scope='module')
def cached_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run directory whose scene cache (2 scenes, 1 validation pair) is written."""
    run_dir = tmp_path_factory.mktemp('refine') / 'run'
    model = tr.load_network(None)
    assert getattr(model, 'refine_full', None) is None  # the shipped one's is left out
    tr.cache_scenes(_cfg(run_dir, photographic_scenes=1), model, quiet=True)
    return run_dir


def test_cache_holds_the_networks_output(cached_run: Path) -> None:
    cache = cached_run / 'cache'
    with np.load(cache / 'scenes_00000.npz') as archive:
        assert archive['left'].shape == (2, 256, 512, 3) and archive['left'].dtype == np.uint8
        assert archive['d'].dtype == np.float16 and archive['c'].dtype == np.uint8
        d, g = archive['d'].astype(np.float32), archive['g'].astype(np.float32)
    from acv_core.datasets.synthetic import SceneConfig, generate_pair, training_seed

    pair = generate_pair(training_seed(777, 1), height=256, width=512, max_disparity_px=192.0,
                         config=SceneConfig.training())
    assert np.array_equal(g[1], pair.disparity.astype(np.float16).astype(np.float32))
    assert 0 < float(np.abs(d - g).mean()) < 40  # a network's estimate, not the truth
    assert (cache / 'validation.npz').is_file()


def test_photographic_scenes_have_their_own_shards_and_join_the_training_scenes(
        cached_run: Path) -> None:
    from acv_core.datasets.synthetic import SceneConfig, generate_pair, training_seed

    with np.load(cached_run / 'cache' / 'photographic_00000.npz') as archive:
        assert archive['g'].shape == (1, 256, 512)
        truth = archive['g'][0]
    pair = generate_pair(training_seed(777, tr.PHOTOGRAPHIC_INDEX_BASE), height=256, width=512,
                         max_disparity_px=192.0, config=SceneConfig.photographic())
    assert np.array_equal(truth, pair.disparity.astype(np.float16))
    scenes, _ = tr._load_cache(_cfg(cached_run, photographic_scenes=1))
    assert scenes['g'].shape == (3, 256, 512)
    assert np.array_equal(scenes['g'][2], truth)
    alone, _ = tr._load_cache(_cfg(cached_run))
    assert alone['g'].shape == (2, 256, 512)
    assert np.array_equal(alone['g'], scenes['g'][:2])
    with pytest.raises(InputError, match='--photographic-scenes must be >= 0'):
        _cfg(cached_run, photographic_scenes=-1).validate()


def test_a_cache_of_another_network_or_distribution_is_refused(cached_run: Path,
                                                                tmp_path: Path) -> None:
    manifest = json.loads((cached_run / 'cache' / tr.MANIFEST_NAME).read_text())
    model = tr.load_network(None)
    assert manifest['network'] == tr._network_digest(model)
    assert set(manifest['distributions']) == {'scenes', 'photographic'}
    assert manifest['distributions']['scenes']['objects'] == [6, 22]
    run_dir = tmp_path / 'run'
    shutil.copytree(cached_run / 'cache', run_dir / 'cache')
    tr.cache_scenes(_cfg(run_dir), model, quiet=True)  # all there: nothing to do, no error
    path = run_dir / 'cache' / tr.MANIFEST_NAME
    for change, message in (
            (lambda m: m.update(network='0' * 64), 'different network'),
            (lambda m: m.update(scene_seed=778), 'different scene seed'),
            (lambda m: m['validation_distribution'].update(gain=[1, 1]),
             'different validation distribution'),
            (lambda m: m['distributions']['photographic'].update(objects=[1, 2]),
             'photographic scenes come from another scene distribution')):
        changed = json.loads(json.dumps(manifest))
        change(changed)
        path.write_text(json.dumps(changed))
        with pytest.raises(InputError, match=message):
            tr.cache_scenes(_cfg(run_dir, photographic_scenes=1), model, quiet=True)
    path.unlink()
    with pytest.raises(InputError, match=r'no manifest\.json'):
        tr.cache_scenes(_cfg(run_dir), model, quiet=True)
    other = model.state_dict()
    first = next(iter(other))
    other[first] = other[first] + 1
    assert tr._network_digest(_Holder(other)) != manifest['network']  # type: ignore[arg-type]


class _Holder:
    def __init__(self, state: dict[str, torch.Tensor]) -> None:
        self._state = state

    def state_dict(self) -> dict[str, torch.Tensor]:
        return self._state


def test_batches_are_seeded_crops() -> None:
    rng = np.random.default_rng(0)
    scenes = {
        'left': rng.integers(0, 255, (3, 16, 24, 3), dtype=np.uint8),
        'right': rng.integers(0, 255, (3, 16, 24, 3), dtype=np.uint8),
        'd': rng.random((3, 16, 24)).astype(np.float16) * 10,
        'c': rng.integers(0, 255, (3, 16, 24), dtype=np.uint8),
        'g': rng.random((3, 16, 24)).astype(np.float16) * 10,
    }
    a = tr.refinement_batch(np.random.default_rng(4), scenes, 5, (8, 12))
    b = tr.refinement_batch(np.random.default_rng(4), scenes, 5, (8, 12))
    assert [t.shape for t in a] == [(5, 3, 8, 12)] * 2 + [(5, 8, 12)] * 3
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
    # every truth crop is a (possibly upside-down) window of a scene's truth
    g = a[4].numpy()
    for crop in g:
        found = any(
            np.array_equal(crop, w) or np.array_equal(crop[::-1], w)
            for s in scenes['g'].astype(np.float32)
            for y in range(9) for x in range(13) for w in [s[y:y + 8, x:x + 12]])
        assert found


def test_edge_weight_counts_the_pixels_at_depth_edges_that_many_times() -> None:
    # truth: 10 px left of column 12, 30 px from it; the 9x9 window sees the step from
    # columns 8-15, so those are the depth edges
    truth = torch.full((1, 6, 24), 10.0)
    truth[:, :, 12:] = 30.0
    refined = truth.clone()
    refined[:, :, 0] += 4.0  # smooth-L1 3.5 on each pixel of the flat column 0
    refined[:, :, 10] += 2.0  # 1.5 at the edge column 10
    mask = torch.ones_like(truth, dtype=torch.bool)
    mask[:, 0, :] = False  # row 0 is not scored
    plain = tr.refinement_loss(refined, truth, mask)
    assert plain.item() == pytest.approx(5 * (3.5 + 1.5) / (5 * 24))
    # 8 edge columns at weight 3, 16 others at 1
    weighted = tr.refinement_loss(refined, truth, mask, edge_weight=3.0)
    assert weighted.item() == pytest.approx(5 * (3.5 + 3 * 1.5) / (5 * (16 + 3 * 8)))
    assert tr.refinement_loss(refined, truth, mask, edge_weight=1.0).item() == plain.item()
    refined.requires_grad_(True)
    tr.refinement_loss(refined, truth, mask, edge_weight=3.0).backward()
    assert refined.grad is not None
    assert refined.grad[0, 1, 10].item() == pytest.approx(3 * refined.grad[0, 1, 0].item())
    assert refined.grad[0, 0].abs().sum().item() == 0.0


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM])
def test_train_resume_and_export(cached_run: Path, tmp_path: Path,
                                 monkeypatch: pytest.MonkeyPatch, signum: int) -> None:
    straight_dir, resumed_dir = tmp_path / 'straight', tmp_path / 'resumed'
    for d in (straight_dir, resumed_dir):
        shutil.copytree(cached_run / 'cache', d / 'cache')
    straight = tr.train_refinement(_cfg(straight_dir), quiet=True)
    assert straight['step'] == 4 and not straight['stopped']

    batch = tr.refinement_batch
    calls = {'n': 0}

    def interrupting(*args: object, **kwargs: object):  # type: ignore[no-untyped-def]
        calls['n'] += 1
        if calls['n'] == 2:
            signal.raise_signal(signum)  # Ctrl-C or SIGTERM in step 2: it ends, then stops
        return batch(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(tr, 'refinement_batch', interrupting)
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    first = tr.train_refinement(_cfg(resumed_dir), quiet=True)
    assert first['stopped'] and first['step'] == 2
    assert {sig: signal.getsignal(sig) for sig in handlers} == handlers
    monkeypatch.setattr(tr, 'refinement_batch', batch)
    second = tr.train_refinement(_cfg(resumed_dir), quiet=True)
    assert second['step'] == 4 and not second['stopped']
    for key, value in straight['head'].state_dict().items():
        assert torch.equal(value, second['head'].state_dict()[key]), key
    assert second['val_epe'] == pytest.approx(straight['val_epe'])
    rows = (resumed_dir / 'log.csv').read_text().splitlines()
    assert rows[0].startswith('time,step,lr,loss')
    assert [r.split(',')[1] for r in rows[1:]] == ['2', '4']

    with pytest.raises(InputError, match=r'differs in lr, span_px; use another --run-dir'):
        tr.train_refinement(_cfg(resumed_dir, lr=5e-4, span_px=12.0), quiet=True)
    # the run directory may move and the checkpoint interval change; a checkpoint written
    # before a setting existed resumes as if it had the default
    moved = tmp_path / 'moved'
    shutil.copytree(resumed_dir, moved)
    ckpt = moved / tr.CHECKPOINT_NAME
    state = torch.load(ckpt, weights_only=True)
    older = json.loads(state['config'])
    del older['photographic_scenes']
    state['config'] = json.dumps(older)
    torch.save(state, ckpt)
    again = tr.train_refinement(_cfg(moved, checkpoint_minutes=1.0), quiet=True)
    assert again['step'] == 4 and not again['stopped']
    assert again['val_epe'] == pytest.approx(second['val_epe'])
    with pytest.raises(InputError, match=r'differs in photographic_scenes;'):
        tr.train_refinement(_cfg(moved, photographic_scenes=1), quiet=True)

    out = tmp_path / 'w.safetensors'
    version = export_weights(_cfg(resumed_dir), second['head'], out, second)
    model, meta = load_model('acvnet_fast', out)
    assert meta is not None and meta.version == version and version.endswith('+fullres4')
    recipe = json.loads(meta.extra['full_refinement_recipe'])
    assert recipe['steps'] == 4 and recipe['scene_seed'] == 777
    assert json.loads(meta.extra['full_refinement_validation'])['val_epe'] == pytest.approx(
        second['val_epe'], abs=1e-4)
    refine = getattr(model, 'refine_full', None)
    assert refine is not None
    for key, value in second['head'].state_dict().items():
        assert torch.equal(refine.state_dict()[key], value)

    # --init-refinement: a fine-tune starts from the refinement the weights hold, and its
    # version counts the steps before it.
    tuned_dir = tmp_path / 'tuned'
    shutil.copytree(cached_run / 'cache', tuned_dir / 'cache')
    tuned_cfg = _cfg(tuned_dir, weights=str(out), init_refinement=True, steps=2, lr=1e-12)
    tuned = tr.train_refinement(tuned_cfg, quiet=True)
    for key, value in second['head'].state_dict().items():
        if value.is_floating_point() and 'running' not in key:
            torch.testing.assert_close(tuned['head'].state_dict()[key], value, rtol=0,
                                       atol=1e-6, msg=key)
    tuned_out = tmp_path / 'tuned.safetensors'
    assert export_weights(tuned_cfg, tuned['head'], tuned_out, tuned).endswith('+fullres6')
    tuned_meta = load_weights(tuned_out, variant='acvnet_fast')[1]
    assert tuned_meta is not None
    assert json.loads(tuned_meta.extra['full_refinement_recipe'])['init_refinement'] == version
    assert json.loads(tuned_meta.extra['full_refinement_init_recipe'])['steps'] == 4
    plain_dir = tmp_path / 'plain'
    shutil.copytree(cached_run / 'cache', plain_dir / 'cache')
    plain_network = tmp_path / 'plain.safetensors'
    save_weights(plain_network,
                 without_full_refinement(load_weights(out, variant='acvnet_fast')[0]), tuned_meta)
    with pytest.raises(InputError, match='holds no full-resolution refinement'):
        tr.train_refinement(_cfg(plain_dir, weights=str(plain_network), init_refinement=True),
                            quiet=True)


def test_a_run_with_wide_correlations_exports_weights_that_load_with_them(
        cached_run: Path, tmp_path: Path) -> None:
    run_dir = tmp_path / 'wide'
    shutil.copytree(cached_run / 'cache', run_dir / 'cache')
    # the shipped network (the cache's) with a refinement of the layout before the wide one
    state, meta = load_weights(SHIPPED_WEIGHTS,
                               variant='acvnet_fast')
    assert meta is not None
    narrow = FullResolutionRefinement()
    torch.nn.init.normal_(narrow.stem[0].weight, 0.0, 0.1)
    state = without_full_refinement(state)
    state.update({FULL_REFINEMENT_PREFIX + k: v for k, v in narrow.state_dict().items()})
    start = tmp_path / 'narrow.safetensors'
    save_weights(start, state, meta)
    cfg = _cfg(run_dir, weights=str(start), init_refinement=True, wide_correlations=True,
               steps=2, lr=1e-3)
    result = tr.train_refinement(cfg, quiet=True)
    head = result['head']
    assert head.wide_correlations and not result['stopped']
    stem = head.stem[0].weight.detach()
    assert float(stem[:, 104:].abs().sum()) > 0  # learnt from zero
    assert float((stem[:, :104] - narrow.stem[0].weight.detach()).abs().max()) < 0.01  # continued
    out = tmp_path / 'wide.safetensors'
    export_weights(cfg, head, out, result)
    model, meta = load_model('acvnet_fast', out)
    refine = getattr(model, 'refine_full', None)
    assert isinstance(refine, FullResolutionRefinement) and refine.wide_correlations
    assert meta is not None
    assert json.loads(meta.extra['full_refinement_recipe'])['wide_correlations'] is True
    with pytest.raises(InputError, match='differs in wide_correlations;'):
        tr.train_refinement(_cfg(run_dir, weights=str(start), init_refinement=True, steps=2,
                                 lr=1e-3), quiet=True)


def test_cli_refuses_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = cli_main(['train-refinement', '--run-dir', str(tmp_path), '--out',
                     str(tmp_path / 'w.pt')])
    assert code == 2
    assert '.safetensors' in capsys.readouterr().err
    code = cli_main(['train-refinement', '--run-dir', str(tmp_path), '--out',
                     str(tmp_path / 'w.safetensors'), '--crop', '512x512'])
    assert code == 2
    assert 'must fit' in capsys.readouterr().err
    code = cli_main(['train-refinement', '--run-dir', str(tmp_path), '--out',
                     str(tmp_path / 'w.safetensors'), '--edge-weight', '0'])
    assert code == 2
    assert capsys.readouterr().err.strip().endswith('--edge-weight must be > 0, got 0.0')


def test_optimized_inference_keeps_its_output() -> None:
    from acv_core.inference.rewrites import optimize_for_inference

    torch.manual_seed(6)
    model = acvnet_fast(max_disparity_px=64, full_refinement=True)
    assert model.refine_full is not None
    _randomise_residual(model.refine_full)
    model.eval()
    fast = optimize_for_inference(model)
    left, right = torch.randn(1, 3, 64, 96), torch.randn(1, 3, 64, 96)
    with torch.inference_mode():
        a = run_network(model, left, right)
        b = run_network(fast, left, right)
    assert float((a.disparity - b.disparity).abs().max()) < 0.01  # as test_optimize
    assert not torch.allclose(a.disparity, run_network(
        acvnet_fast(max_disparity_px=64).eval(), left, right).disparity)
