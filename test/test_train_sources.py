"""Training on dataset sources: real-image augmentation, sparse-GT losses, weighted mixing,
a short run from each source and exact resume with mixed sources."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from test_datasets_real import write_all, write_kitti2012
from test_train import ToyStereo, _cfg

from acv_core.cli import train as train_cli
from acv_core.errors import InputError
from acv_core.nets.acvnet_fast import FastTrainOutput
from acv_core.training import data as data_mod
from acv_core.training.checkpoint import load_checkpoint
from acv_core.training.config import REAL_MIN_VALID_SHARE, Stage
from acv_core.training.data import (
    MixedStereoDataset,
    SyntheticStereoDataset,
    augment_real,
    crop_origin,
    resize_disparity,
)
from acv_core.training.loop import train
from acv_core.training.losses import stereo_loss


@pytest.fixture(scope='module')
def trees(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return write_all(tmp_path_factory.mktemp('sources'))


# -- ground truth under resizing and crops ----------------------------------------------

def test_resize_disparity_scales_values_and_never_interpolates_unknown_pixels() -> None:
    rng = np.random.default_rng(0)
    gt = np.where(rng.random((40, 80)) < 0.2, rng.uniform(5, 50, (40, 80)), 0.0)
    gt = gt.astype(np.float32)
    source_values = set(np.round(gt[gt > 0] * 0.5, 4))
    small = resize_disparity(gt, 0.5, (20, 40))
    assert small.shape == (20, 40)
    assert set(np.round(small[small > 0], 4)) <= source_values  # moved, never blended
    # Shrinking keeps the points: each known pixel lands somewhere (collisions keep the
    # largest), so the share of known pixels grows rather than shrinks.
    assert (small > 0).mean() >= (gt > 0).mean()
    block = gt[:2, :2]
    if (block > 0).any():
        assert small[0, 0] == pytest.approx(block.max() * 0.5)
    big = resize_disparity(gt, 2.0, (80, 160))
    np.testing.assert_array_equal(big[::2, ::2], gt * 2.0)  # nearest source pixel
    assert set(np.round(big[big > 0], 4)) <= set(np.round(gt[gt > 0] * 2.0, 4))


def test_crops_keep_enough_ground_truth() -> None:
    valid = np.zeros((100, 200), bool)
    valid[80:, :] = True  # ground truth only in the bottom fifth, like LiDAR's reach
    for seed in range(20):
        y0, x0 = crop_origin(np.random.default_rng(seed), valid, (32, 64))
        share = valid[y0:y0 + 32, x0:x0 + 64].mean()
        assert share >= min(REAL_MIN_VALID_SHARE, 0.5 * valid.mean()), (seed, share)
    nothing = np.zeros((100, 200), bool)
    y0, x0 = crop_origin(np.random.default_rng(0), nothing, (32, 64))
    assert 0 <= y0 <= 68 and 0 <= x0 <= 136


def _quiet(monkeypatch: pytest.MonkeyPatch, **on: float) -> None:
    """Every optional real-image augmentation off except ``on``; scale fixed at 1."""
    values = {'REAL_ASYMMETRIC_PROBABILITY': 0.0, 'REAL_GREY_PROBABILITY': 0.0,
              'REAL_VERTICAL_SHIFT_PROBABILITY': 0.0, 'REAL_NOISE_PROBABILITY': 0.0}
    values.update(on)
    for name, value in values.items():
        monkeypatch.setattr(data_mod, name, value)
    monkeypatch.setattr(data_mod, 'REAL_SCALE_RANGE', (1.0, 1.0))


def test_vertical_misalignment_shifts_the_right_view_only(
        monkeypatch: pytest.MonkeyPatch) -> None:
    _quiet(monkeypatch, REAL_VERTICAL_SHIFT_PROBABILITY=1.0)
    monkeypatch.setattr(data_mod, '_occlusion_patches', lambda rng, rf: rf)
    rows = np.repeat(np.linspace(40, 200, 64)[:, None], 128, axis=1).astype(np.uint8)
    image = np.repeat(rows[:, :, None], 3, axis=2)
    gt = np.full((64, 128), 7.5, np.float32)
    shifts = []
    for seed in range(6):
        lf, rf, g = augment_real(np.random.default_rng(seed), image, image, gt, (32, 64))
        np.testing.assert_array_equal(g, 7.5)  # ground truth unchanged
        inner = slice(2, -2)
        step = np.abs(np.diff(lf[:, 0, 0])).mean()
        offset = (rf[inner, 5, 0] - lf[inner, 5, 0]).mean() / step
        assert abs(offset) <= 1.05
        shifts.append(offset)
    assert max(abs(s) for s in shifts) > 0.05  # some sub-pixel shift happened


def test_grey_cameras_noise_and_scale(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(1)
    colour = rng.integers(0, 256, (64, 128, 3), dtype=np.uint8)
    gt = np.full((64, 128), 10.0, np.float32)
    _quiet(monkeypatch, REAL_GREY_PROBABILITY=1.0)
    lf, rf, _ = augment_real(np.random.default_rng(0), colour, colour, gt, (32, 64))
    np.testing.assert_array_equal(lf[..., 0], lf[..., 2])  # grey, on 3 channels
    grey = colour[..., 0]
    lf, _, _ = augment_real(np.random.default_rng(0), grey, grey, gt, (32, 64))
    assert lf.shape == (32, 64, 3)
    np.testing.assert_array_equal(lf[..., 0], lf[..., 1])
    _quiet(monkeypatch, REAL_NOISE_PROBABILITY=1.0)
    monkeypatch.setattr(data_mod, '_occlusion_patches', lambda rng, rf: rf)
    flat = np.full((64, 128, 3), 128, np.uint8)
    lf, rf, _ = augment_real(np.random.default_rng(3), flat, flat, gt, (32, 64))
    assert lf.std() > 0 and not np.array_equal(lf, rf)  # independent noise per view
    # Scale: disparities scale with the images; an image smaller than the crop is enlarged.
    monkeypatch.setattr(data_mod, 'REAL_SCALE_RANGE', (1.5, 1.5))
    _, _, g = augment_real(np.random.default_rng(0), flat, flat, gt, (32, 64))
    np.testing.assert_allclose(g, 15.0)
    monkeypatch.setattr(data_mod, 'REAL_SCALE_RANGE', (1.0, 1.0))
    tiny = np.full((20, 40, 3), 128, np.uint8)
    _, _, g = augment_real(np.random.default_rng(0), tiny, tiny, gt[:20, :40], (32, 64))
    np.testing.assert_allclose(g, 10.0 * 64 / 40, rtol=1e-5)


# -- losses on sparse ground truth --------------------------------------------------------

def test_losses_count_only_pixels_with_ground_truth() -> None:
    gt = torch.zeros(2, 4, 4)
    gt[0, 0, 0] = 10.0          # sample 0: one LiDAR point, off by 2 px
    gt[1] = 5.0                 # sample 1: dense, exact
    gt[1, 3, 3] = float('inf')  # an unknown pixel in a PFM
    gt[1, 2, 2] = float('nan')
    d = gt.clone()
    d[0] = 99.0                 # wrong only where nothing is known ...
    d[0, 0, 0] = 12.0           # ... and at the point
    d[1, 3, 3] = d[1, 2, 2] = 5.0
    out = FastTrainOutput(d_att=None, d=d)
    loss, parts = stereo_loss(out, gt, {'d': 1.0}, 192)
    assert torch.isfinite(loss)
    assert float(loss) == pytest.approx(1.5 / 15)  # smooth-L1(2) = 1.5 over 15 pixels
    loss, parts = stereo_loss(out, gt, {'d': 1.0}, 192, per_sample=True)
    assert float(loss) == pytest.approx((1.5 + 0.0) / 2)  # each sample weighs the same
    assert parts['epe_d'] == pytest.approx(2 / 15)
    # Gradients reach the known pixels only.
    pred = d.clone().requires_grad_(True)
    stereo_loss(FastTrainOutput(d_att=None, d=pred), gt, {'d': 1.0}, 192,
                per_sample=True)[0].backward()
    assert pred.grad is not None
    known = torch.isfinite(gt) & (gt > 0)
    assert (pred.grad[~known] == 0).all() and pred.grad[0, 0, 0] != 0
    # A batch with no ground truth at all gives a zero loss with a gradient path.
    empty, _ = stereo_loss(FastTrainOutput(d_att=None, d=pred), torch.zeros(2, 4, 4),
                           {'d': 1.0}, 192, per_sample=True)
    assert float(empty.detach()) == 0.0 and empty.requires_grad


# -- mixing -------------------------------------------------------------------------------

def test_mixed_sources_draw_by_weight_deterministically(trees: dict[str, Path]) -> None:
    specs = [f'kitti2012-train={trees["kitti2012"]}:3', 'synthetic:1']
    mixed = MixedStereoDataset(specs, seed=5, crop=(32, 64), max_disparity_px=20.0,
                               network_max_disparity_px=64)
    drawn = np.array([mixed.source_of(k) for k in range(4000)])
    assert abs((drawn == 0).mean() - 0.75) < 0.03
    again = MixedStereoDataset(specs, seed=5, crop=(32, 64), max_disparity_px=20.0,
                               network_max_disparity_px=64)
    synthetic = SyntheticStereoDataset(seed=5, crop=(32, 64), max_disparity_px=20.0,
                                       network_max_disparity_px=64)
    real = int(np.flatnonzero(drawn == 0)[0])
    generated = int(np.flatnonzero(drawn == 1)[0])
    for k in (real, generated):
        for a, b in zip(mixed[k], again[k], strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    # A synthetic sample of a mixed run is the synthetic-only run's sample of that index.
    for a, b in zip(mixed[generated], synthetic[generated], strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    left, _right, gt, network_max = mixed[real]
    assert left.shape == (3, 32, 64) and gt.shape == (32, 64) and int(network_max) == 64
    assert 0 < float((gt > 0).float().mean()) < 1  # sparse KITTI ground truth
    # The training split never reads a validation frame.
    assert all(p.name[:6] not in ('000000', '000005') for p in mixed.pairs[0] or [])


def _sources_cfg(run_dir: Path, data: tuple[str, ...], **kw: object) -> object:
    return _cfg(run_dir, data=data, stages=(Stage('joint', 4),), batch_size=2, accumulate=1,
                validate_every=2, **kw)


@pytest.mark.parametrize('family', ['kitti2012', 'kitti2015', 'middlebury', 'eth3d',
                                    'sceneflow', 'synthetic'])
def test_a_short_fine_tune_from_each_source(trees: dict[str, Path], tmp_path: Path,
                                            family: str) -> None:
    data = ('synthetic:1',) if family == 'synthetic' else (f'{family}-train={trees[family]}:1',)
    val = None if family == 'synthetic' else f'{family}-val={trees[family]}'
    cfg = _sources_cfg(tmp_path, data, val_data=val, val_crop=(32, 64))
    torch.manual_seed(0)
    model = ToyStereo()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    result = train(cfg, model=model)  # type: ignore[arg-type]
    assert result.finished and result.step == 4
    assert any(not torch.equal(before[k], v) for k, v in model.state_dict().items())
    with (tmp_path / 'log.csv').open(newline='') as fh:
        rows = list(csv.DictReader(fh))
    losses = [float(r['loss']) for r in rows if r['loss']]
    assert len(losses) == 4 and all(np.isfinite(losses))
    vals = [float(r['val_epe']) for r in rows if r['val_epe']]
    assert len(vals) == 2 and all(np.isfinite(vals))
    with safe_open(str(tmp_path / 'best.safetensors'), 'pt') as fh:
        meta = fh.metadata()
    expected = 'synthetic:1' if family == 'synthetic' else f'{family}-train=<dir>:1'
    assert meta['acv.extra.training_sources'] == expected
    if family.startswith('kitti'):
        assert 'CC BY-NC-SA 3.0' in meta['acv.extra.data_licence']
        assert 'CC BY-NC-SA 3.0' in meta['acv.training_data']
        assert meta['acv.version'] == f'{family}-step{meta["acv.extra.iterations"]}'
        assert meta['acv.extra.validation_set'] == (f'{family}-val=<dir>:1, '
                                                    'bottom-centre 32x64 crops')


def test_exact_resume_with_mixed_sources(trees: dict[str, Path], tmp_path: Path) -> None:
    data = (f'kitti2012-train={trees["kitti2012"]}:2', f'middlebury={trees["middlebury"]}:1',
            f'sceneflow-train={trees["sceneflow"]}:1', 'synthetic:1')
    torch.manual_seed(1)
    straight = ToyStereo()
    torch.manual_seed(1)
    resumed = ToyStereo()
    cfg = _sources_cfg(tmp_path / 'straight', data, val_data=f'kitti2012-val={trees["kitti2012"]}')
    assert train(cfg, model=straight).finished  # type: ignore[arg-type]
    cfg_b = dataclasses.replace(cfg, run_dir=str(tmp_path / 'resumed'))  # type: ignore[type-var]
    assert train(dataclasses.replace(cfg_b, stop_at_step=2), model=resumed).step == 2
    torch.manual_seed(123)
    fresh = ToyStereo()
    assert train(cfg_b, model=fresh).finished
    for key, value in straight.state_dict().items():
        torch.testing.assert_close(fresh.state_dict()[key], value, rtol=0, atol=0, msg=key)
    assert load_checkpoint(tmp_path / 'resumed' / 'last.pt')['config']['data'] == list(data)
    # Other sources do not resume the run.
    with pytest.raises(InputError, match='differs in data'):
        train(dataclasses.replace(cfg_b, data=data[:2], stop_at_step=None), model=ToyStereo())


def test_train_cli_data_flags(trees: dict[str, Path], tmp_path: Path) -> None:
    import argparse

    parser = argparse.ArgumentParser()
    train_cli.configure_parser(parser)
    args = parser.parse_args(['--run-dir', str(tmp_path), '--data',
                              f'kitti2012-train={trees["kitti2012"]}',
                              '--data', 'synthetic:0.5', '--val-data',
                              f'kitti2012-val={trees["kitti2012"]}', '--val-crop', '32x64'])
    cfg = train_cli.config_from_args(args)
    assert cfg.data == (f'kitti2012-train={trees["kitti2012"]}:1', 'synthetic:0.5')
    assert cfg.val_crop == (32, 64)
    assert train_cli.config_from_args(parser.parse_args(['--run-dir', 'x'])).data == ()
    with pytest.raises(InputError, match='unknown kind'):
        train_cli.config_from_args(parser.parse_args(['--run-dir', 'x', '--data', 'kitty=/d']))
    bad = dataclasses.replace(cfg, val_data='synthetic')
    with pytest.raises(InputError, match='val-data'):
        bad.validate()


def test_kitti_grey_pairs_train_on_three_channels(tmp_path: Path) -> None:
    write_kitti2012(tmp_path / 'k', range(3))
    mixed = MixedStereoDataset([f'kitti2012={tmp_path / "k"}'], seed=0, crop=(32, 64),
                               max_disparity_px=20.0, network_max_disparity_px=64)
    left, right, _, _ = mixed[0]
    assert left.shape == right.shape == (3, 32, 64)


# -- the shipped output's parts on a fine-tuned network ----------------------------------

def _shipped_without_extras(tmp_path: Path) -> tuple[Path, Path]:
    from dataclasses import replace

    from acv_core.inference.fusion import METADATA_KEY
    from acv_core.inference.weights import (
        default_weights_path,
        load_weights,
        save_weights,
        without_full_refinement,
    )

    shipped = default_weights_path('acvnet_fast')
    assert shipped is not None
    state, meta = load_weights(shipped, variant='acvnet_fast')
    assert meta is not None
    plain = tmp_path / 'net.safetensors'  # a fine-tune's export: no refinement, no fusion
    save_weights(plain, {k: v + 0.25 if v.is_floating_point() else v
                         for k, v in without_full_refinement(state).items()},
                 replace(meta, version='kitti2012-step8200', extra={
                     k: v for k, v in meta.extra.items()
                     if k != METADATA_KEY and not k.startswith(('full_refinement', 'sgbm'))}))
    return shipped, plain


def test_attach_full_refinement_copies_the_refinement_and_fusion(tmp_path: Path) -> None:
    from acv_core.inference.fusion import METADATA_KEY
    from acv_core.inference.weights import FULL_REFINEMENT_PREFIX, load_weights
    from acv_core.training.checkpoint import attach_full_refinement

    shipped, plain = _shipped_without_extras(tmp_path)
    net_state = load_weights(plain, variant='acvnet_fast')[0]
    donor_state, donor_meta = load_weights(shipped, variant='acvnet_fast')
    assert donor_meta is not None
    version = attach_full_refinement(plain, shipped)
    assert version == 'kitti2012-step8200+' + donor_meta.version.partition('+')[2]
    assert version.endswith('+sgbm-blend16') and '+fullres' in version
    state, meta = load_weights(plain, variant='acvnet_fast')
    assert meta is not None and meta.version == version
    assert meta.extra['full_refinement_from'] == donor_meta.version
    assert meta.extra[METADATA_KEY] == donor_meta.extra[METADATA_KEY]
    refinement = [k for k in donor_state if k.startswith(FULL_REFINEMENT_PREFIX)]
    assert refinement and set(state) == set(net_state) | set(refinement)
    assert all(torch.equal(state[k], donor_state[k]) for k in refinement)
    assert all(torch.equal(state[k], net_state[k]) for k in net_state)
    with pytest.raises(InputError, match='full-resolution refinement'):
        attach_full_refinement(plain, _bare(tmp_path))  # a donor without a refinement


def _bare(tmp_path: Path) -> Path:
    _, plain = _shipped_without_extras(tmp_path / 'bare')
    return plain


def test_train_fusion_fits_on_real_pairs_too(trees: dict[str, Path], tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from acv_core.cli import main as cli_main
    from acv_core.inference.fusion import METADATA_KEY
    from acv_core.inference.weights import load_weights

    shipped, _ = _shipped_without_extras(tmp_path)
    out = tmp_path / 'fused.safetensors'
    assert cli_main(['train-fusion', '--weights', str(shipped), '--out', str(out),
                     '--scenes', '0', '--photographic-scenes', '0', '--data',
                     f'kitti2015-train={trees["kitti2015"]}', '--data-pairs', '3',
                     '--max-disparity', '32', '--threads', '2', '--quiet']) == 0
    assert 'and kitti2015-train (3 pairs)' in capsys.readouterr().out
    meta = load_weights(out, variant='acvnet_fast')[1]
    assert meta is not None and METADATA_KEY in meta.extra
    recipe = json.loads(meta.extra['sgbm_fusion_recipe'])
    assert recipe['data'] == ['kitti2015-train (3 pairs)'] and recipe['pixels'] > 0
