"""Training: schedule, losses, staging, the bf16 guard, exact resume, export and the CLI."""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import io
import json
import math
import signal
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from acv_core.cli import main as cli_main
from acv_core.cli import train as train_cli
from acv_core.cli.args import parse_disparity_ranges
from acv_core.datasets.synthetic import validation_set
from acv_core.errors import InputError, WeightsError
from acv_core.evaluation.metrics import METRIC_KEYS, disparity_metrics
from acv_core.inference.weights import load_weights
from acv_core.nets.acvnet_fast import FastTrainOutput
from acv_core.nets.base import StereoNetwork
from acv_core.nets.builder import build_model
from acv_core.nets.heads import DisparityPrediction, regress_disparity
from acv_core.training import loop as loop_mod
from acv_core.training import precision as precision_mod
from acv_core.training.checkpoint import (
    Lineage,
    lineage_of,
    load_checkpoint,
    rng_state,
    run_metadata,
    set_rng_state,
)
from acv_core.training.config import (
    LOG_COLUMNS,
    Stage,
    TrainConfig,
    learning_rate,
    parse_stages,
)
from acv_core.training.data import SyntheticStereoDataset, micro_batch_range, normalise_image
from acv_core.training.loop import train, validate
from acv_core.training.losses import attention_cross_entropy, stage_loss_weights, stereo_loss
from acv_core.training.precision import (
    bf16_volume_is_safe,
    probe_bf16_backward,
    resolve_training_precision,
)

CPU = torch.device('cpu')


class ToyStereo(StereoNetwork):
    """A few-parameter stand-in with the ACVNet-Fast interface (stages, outputs, BN)."""

    variant = 'acvnet_fast'
    stride = 32
    disparity_step = 64
    frozen_modules = ('feature_extraction', 'classif_att')

    def __init__(self) -> None:
        super().__init__(max_disparity_px=64, attention_only=False, freeze_attention=False)
        self.feature_extraction = nn.Sequential(nn.Conv2d(3, 4, 3, padding=1), nn.BatchNorm2d(4))
        self.classif_att = nn.Conv2d(8, 1, 1)
        self.concatconv = nn.Conv2d(8, 1, 1)

    def forward(self, left: Tensor, right: Tensor, *, max_disparity_px: int | None = None,
                ) -> FastTrainOutput | DisparityPrediction:
        self.check_inputs(left, right, max_disparity_px)
        frozen = torch.no_grad() if self.freeze_attention else torch.enable_grad()
        with frozen:
            feats = torch.cat([self.feature_extraction(left), self.feature_extraction(right)], 1)
            d_att = 8.0 * nn.functional.softplus(self.classif_att(feats)).squeeze(1)
        if self.attention_only:
            if self.training:
                return FastTrainOutput(d_att=d_att, d=None)
            return DisparityPrediction(d_att, torch.ones_like(d_att))
        d = d_att.detach() + self.concatconv(feats).squeeze(1)
        if self.training:
            return FastTrainOutput(d_att=None if self.freeze_attention else d_att, d=d)
        return DisparityPrediction(d, torch.ones_like(d))


class _ConstantPair(NamedTuple):
    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray


class _PeakStub(ToyStereo):
    """Constant predictions: d_att 15, its peak estimate 5 (the truth) or none, d 6."""

    def __init__(self, peak: bool) -> None:
        super().__init__()
        self.peak = peak

    def forward(self, left: Tensor, right: Tensor, *, max_disparity_px: int | None = None,
                ) -> FastTrainOutput | DisparityPrediction:
        full = left.new_ones(left.shape[0], *left.shape[-2:])
        return FastTrainOutput(d_att=15.0 * full, d=6.0 * full,
                               d_att_peak=5.0 * full if self.peak else None)


def test_validation_scores_d_att_as_inference_uses_it() -> None:
    pairs = [_ConstantPair(np.zeros((32, 64, 3), np.uint8), np.zeros((32, 64, 3), np.uint8),
                           np.full((32, 64), 5.0, np.float32))]
    for peak, epe_att in ((True, 0.0), (False, 10.0)):
        figures = validate(_PeakStub(peak), pairs, device=CPU, autocast=contextlib.nullcontext,
                           stage='joint', max_disparity_px=64)
        assert figures['val_epe_att'] == pytest.approx(epe_att)
        assert figures['val_epe'] == pytest.approx(1.0)
        assert figures['val_bad3_att'] == pytest.approx(0.0 if peak else 100.0)


def _cfg(run_dir: Path, **kw: object) -> TrainConfig:
    base = TrainConfig(
        run_dir=str(run_dir), max_disparity_px=64, scene_max_disparity_px=40.0,
        stages=(Stage('attention', 2), Stage('refine', 1), Stage('joint', 3)), batch_size=1,
        accumulate=2, crop=(32, 64), warmup_steps=1, workers=0, device='cpu',
        precision='fp32', threads=1, val_pairs=1, val_size=(32, 64), validate_every=2,
        log_every=1, progress=False)
    return dataclasses.replace(base, **kw)


def _state(model: nn.Module) -> dict[str, Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _changed(before: dict[str, Tensor], after: dict[str, Tensor], prefix: str) -> bool:
    keys = [k for k in before if k.startswith(prefix) and before[k].is_floating_point()
            and 'running' not in k]
    assert keys, prefix
    return any(not torch.equal(before[k], after[k]) for k in keys)


# -- schedule and losses ---------------------------------------------------------------

def test_loss_weights_follow_the_paper_per_stage() -> None:
    assert stage_loss_weights('acvnet_fast', 'attention') == {'d_att': 1.0}
    assert stage_loss_weights('acvnet_fast', 'refine') == {'d': 1.0}
    assert stage_loss_weights('acvnet_fast', 'joint') == {'d_att': 0.5, 'd': 1.0}
    assert stage_loss_weights('acvnet', 'refine') == {'d0': 0.5, 'd1': 0.7, 'd2': 1.0}
    assert stage_loss_weights('acvnet', 'joint') == {'d_att': 0.5, 'd0': 0.5, 'd1': 0.7,
                                                     'd2': 1.0}
    with pytest.raises(InputError, match='unknown stage'):
        stage_loss_weights('acvnet_fast', 'warmup')
    # The optional attention distribution loss joins where the attention branch trains.
    assert stage_loss_weights('acvnet_fast', 'attention', 0.3) == {'d_att': 1.0,
                                                                   'attention_logits': 0.3}
    assert stage_loss_weights('acvnet_fast', 'refine', 0.3) == {'d': 1.0}
    assert stage_loss_weights('acvnet_fast', 'joint', 0.3) == {'d_att': 0.5, 'd': 1.0,
                                                               'attention_logits': 0.3}


def test_attention_cross_entropy_two_hot_golden_values_and_mask() -> None:
    torch.manual_seed(0)
    logits = torch.randn(1, 4, 1, 3, requires_grad=True)  # 4 bins, 1x3 cells at scale 2
    # Cells take the top-left input pixel: 3.0 -> 1.5 (bins 1, 2 half each), 2.5 -> 1.25,
    # 7.0 -> 3.5 (no next bin: excluded). The other pixels must not matter.
    gt = torch.tensor([[[3.0, 99.0, 2.5, 99.0, 7.0, 99.0],
                        [99.0, 99.0, 99.0, 99.0, 99.0, 99.0]]])
    log_p = torch.log_softmax(logits.detach(), dim=1)[0, :, 0]
    expected = -(0.5 * log_p[1, 0] + 0.5 * log_p[2, 0] + 0.75 * log_p[1, 1]
                 + 0.25 * log_p[2, 1]) / 2
    ce = attention_cross_entropy(logits, gt, 64)
    assert float(ce.detach()) == pytest.approx(float(expected), rel=1e-6)
    ce.backward()
    assert logits.grad is not None and not bool(logits.grad[..., 2].any())
    # Its minimum is the two-hot distribution itself, whose soft-argmin is the truth.
    two_hot = torch.full((1, 4, 1, 1), 1e-6)
    two_hot[0, 1], two_hot[0, 2] = 0.75, 0.25
    near = attention_cross_entropy(two_hot.log(), gt[..., :2, :2] * 0 + 2.5, 64)
    far = attention_cross_entropy(two_hot.flip(1).log(), gt[..., :2, :2] * 0 + 2.5,
                                            64)
    assert float(near) < float(far)
    assert float(regress_disparity(two_hot.log())[0]) == pytest.approx(1.25, abs=1e-4)
    # Cells without a finite truth are left out, not indexed.
    mixed = attention_cross_entropy(
        logits.detach()[..., :2], torch.tensor([[[3.0, 9.0, math.nan, 9.0]] * 2]), 64)
    assert float(mixed) == pytest.approx(float(-(log_p[1, 0] + log_p[2, 0]) / 2), rel=1e-6)
    # No valid cell (no ground truth, or beyond the max disparity): 0 with a gradient path.
    none = attention_cross_entropy(
        logits, torch.tensor([[[0.0, 0.0, math.inf, 0.0, math.nan, 0.0]] * 2]), 64)
    assert float(none.detach()) == 0.0 and none.requires_grad
    beyond = attention_cross_entropy(logits, torch.full((1, 2, 6), 2.5), 2.0)
    assert float(beyond.detach()) == 0.0
    # In stereo_loss, under its own name.
    out = FastTrainOutput(d_att=gt, d=None, attention_logits=logits.detach())
    loss, parts = stereo_loss(out, gt, {'attention_logits': 0.5}, 64)
    assert parts['loss_attention_ce'] == pytest.approx(float(expected), rel=1e-6)
    assert float(loss) == pytest.approx(0.5 * float(expected), rel=1e-6)


def test_stereo_loss_golden_values_and_mask() -> None:
    gt = torch.tensor([[[10.0, 20.0, 0.0, 70.0]]])  # 0: no ground truth; 70 >= max 64
    out = FastTrainOutput(d_att=gt + 0.5, d=gt + 2.0)
    loss, parts = stereo_loss(out, gt, {'d_att': 0.5, 'd': 1.0}, 64)
    # Smooth-L1 (beta 1): 0.5 * 0.5**2 = 0.125 below 1 px, |e| - 0.5 = 1.5 above.
    assert parts['loss_d_att'] == pytest.approx(0.125)
    assert parts['loss_d'] == pytest.approx(1.5)
    assert float(loss) == pytest.approx(0.5 * 0.125 + 1.0 * 1.5)
    assert parts['epe_d'] == pytest.approx(2.0)
    with pytest.raises(InputError, match="no 'd'"):
        stereo_loss(FastTrainOutput(d_att=gt, d=None), gt, {'d': 1.0}, 64)


def test_stereo_loss_d_span_keeps_the_pixels_within_reach_of_the_centre() -> None:
    gt = torch.tensor([[[10.0, 20.0, 30.0, 40.0, 0.0]]])  # the last has no ground truth
    centre = torch.tensor([[[12.0, 31.0, 30.0, 44.0, 0.0]]])  # 2, 11, 0, 4 px off
    out = FastTrainOutput(d_att=gt + 0.5, d=gt + torch.tensor([[[2.0, 9.0, 0.5, -3.0, 0.0]]]),
                          d_att_peak=centre)
    loss, parts = stereo_loss(out, gt, {'d_att': 0.5, 'd': 1.0}, 64, d_span_px=4.0)
    # d over pixels 0, 2, 3 only (pixel 1's truth is 11 px from the centre): Smooth-L1
    # 1.5, 0.125, 2.5; d_att over all four valid pixels.
    assert parts['loss_d'] == pytest.approx((1.5 + 0.125 + 2.5) / 3)
    assert parts['epe_d'] == pytest.approx((2.0 + 0.5 + 3.0) / 3)
    assert parts['d_span_share'] == pytest.approx(0.75)
    assert parts['loss_d_att'] == pytest.approx(0.125)
    assert float(loss) == pytest.approx(0.5 * 0.125 + (1.5 + 0.125 + 2.5) / 3)
    # Without the span every valid pixel counts, and no share is reported.
    _, full = stereo_loss(out, gt, {'d': 1.0}, 64)
    assert full['loss_d'] == pytest.approx((1.5 + 8.5 + 0.125 + 2.5) / 4)
    assert 'd_span_share' not in full
    # No pixel within reach: 0 with a gradient path; no centre: a clear error.
    d = (gt + 1.0).requires_grad_()
    none, parts = stereo_loss(FastTrainOutput(d_att=None, d=d, d_att_peak=gt + 50.0), gt,
                              {'d': 1.0}, 64, d_span_px=4.0)
    assert float(none.detach()) == 0.0 and none.requires_grad and parts['d_span_share'] == 0.0
    with pytest.raises(InputError, match='refinement centre'):
        stereo_loss(FastTrainOutput(d_att=None, d=gt), gt, {'d': 1.0}, 64, d_span_px=4.0)


def test_learning_rate_warmup_and_paper_halvings_per_stage() -> None:
    stages = (Stage('attention', 64), Stage('joint', 640))
    assert learning_rate(stages, 0, 1e-3, 4) == pytest.approx(1e-3 / 5)
    assert learning_rate(stages, 4, 1e-3, 4) == pytest.approx(1e-3)
    assert learning_rate(stages, 19, 1e-3, 4) == pytest.approx(1e-3)
    assert learning_rate(stages, 20, 1e-3, 4) == pytest.approx(5e-4)  # epoch 20 of 64
    assert learning_rate(stages, 63, 1e-3, 4) == pytest.approx(1e-3 / 32)
    assert learning_rate(stages, 64, 1e-3, 4) == pytest.approx(1e-3 / 5)  # new stage
    assert learning_rate(stages, 64 + 320, 1e-3, 4) == pytest.approx(2.5e-4)  # epoch 32
    # Stages not listed for decay keep the peak rate after their warm-up.
    assert learning_rate(stages, 63, 1e-3, 4, ('joint',)) == pytest.approx(1e-3)
    assert learning_rate(stages, 64 + 320, 1e-3, 4, ('joint',)) == pytest.approx(2.5e-4)


def test_parse_stages_and_config_validation(tmp_path: Path) -> None:
    assert parse_stages('attention=5, joint=7') == (Stage('attention', 5), Stage('joint', 7))
    with pytest.raises(InputError, match='KIND=STEPS'):
        parse_stages('attention')
    with pytest.raises(InputError, match='unknown stage'):
        _cfg(tmp_path, stages=(Stage('bogus', 1),)).validate()
    with pytest.raises(InputError, match='multiples of 32'):
        _cfg(tmp_path, crop=(48, 64)).validate()
    with pytest.raises(InputError, match='steps must be'):
        _cfg(tmp_path, stages=(Stage('joint', 0),)).validate()
    with pytest.raises(InputError, match='decay stages'):
        _cfg(tmp_path, decay_stages=('final',)).validate()
    with pytest.raises(InputError, match='attention CE weight must be >= 0'):
        _cfg(tmp_path, attention_ce=-0.1).validate()
    with pytest.raises(InputError, match='needs acvnet_fast'):
        _cfg(tmp_path, variant='acvnet', attention_ce=0.5).validate()
    with pytest.raises(InputError, match='d loss span must be >= 0'):
        _cfg(tmp_path, d_loss_span=-1.0).validate()
    with pytest.raises(InputError, match='--d-loss-span needs acvnet_fast'):
        _cfg(tmp_path, variant='acvnet', d_loss_span=6.0).validate()
    assert parse_disparity_ranges('192, 64,128') == (64, 128, 192)
    for bad in ('64,64', '0,64', '64,x', '', '-64'):
        with pytest.raises(argparse.ArgumentTypeError, match='distinct positive'):
            parse_disparity_ranges(bad)
    with pytest.raises(InputError, match=r'multiple of 64 px\), got 96'):
        _cfg(tmp_path, disparity_ranges=(64, 96)).validate()
    _cfg(tmp_path, disparity_ranges=(64, 128, 256)).validate()


# -- bf16 guard --------------------------------------------------------------------------

def test_bf16_volume_threshold() -> None:
    assert bf16_volume_is_safe((128, 256))
    assert bf16_volume_is_safe((192, 384))
    assert not bf16_volume_is_safe((256, 512))


def test_bf16_probe_reports_a_crashing_child() -> None:
    crash = 'import os, signal\nos.kill(os.getpid(), signal.SIGSEGV)\n'
    assert not probe_bf16_backward(1, (64, 64), code=crash)
    assert not probe_bf16_backward(1, (64, 64), code='raise SystemExit(3)')
    assert probe_bf16_backward(1, (64, 64), code='pass')


def test_training_precision_guard(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(precision_mod, 'cpu_has_fast_bf16', lambda: True)
    monkeypatch.setattr(precision_mod, 'probe_bf16_backward', lambda *a, **k: True)
    assert resolve_training_precision('auto', CPU, batch=4, crop=(128, 256)) == 'bf16'
    with pytest.warns(UserWarning, match='known to crash'):
        assert resolve_training_precision('bf16', CPU, batch=4, crop=(256, 512)) == 'fp32'
    monkeypatch.setattr(precision_mod, 'probe_bf16_backward', lambda *a, **k: False)
    with pytest.warns(UserWarning, match='probe'):
        assert resolve_training_precision('auto', CPU, batch=4, crop=(128, 256)) == 'fp32'
    monkeypatch.setattr(precision_mod, 'cpu_has_fast_bf16', lambda: False)
    assert resolve_training_precision('auto', CPU, batch=4, crop=(128, 256)) == 'fp32'
    assert resolve_training_precision('fp32', CPU, batch=4, crop=(128, 256)) == 'fp32'
    with pytest.raises(InputError, match='fp16'):
        resolve_training_precision('fp16', CPU, batch=4, crop=(128, 256))


# -- data --------------------------------------------------------------------------------

def test_dataset_samples_are_deterministic_normalised_crops() -> None:
    data = SyntheticStereoDataset(seed=3, crop=(32, 64), max_disparity_px=20.0)
    a, b = data[5], data[5]
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(x, y, rtol=0, atol=0)
    left, right, gt, _network_max = a
    assert left.shape == right.shape == (3, 32, 64) and gt.shape == (32, 64)
    assert float(left.min()) > -3.0 and float(left.max()) < 3.0  # ImageNet-normalised
    assert float(gt.min()) > 0 and float(gt.max()) < 20.0
    assert not torch.equal(data[6][0], left)


def test_dataset_with_disparity_ranges_draws_one_range_per_micro_batch() -> None:
    kw = {'seed': 4, 'crop': (32, 64), 'max_disparity_px': 100.0}
    plain = SyntheticStereoDataset(**kw, network_max_disparity_px=192)
    assert [int(plain[k][3]) for k in range(3)] == [192] * 3
    assert plain.sample_range(7) == (192, 100.0)  # scenes reach the scene maximum
    data = SyntheticStereoDataset(**kw, ranges=(64, 128, 192), batch_size=3)
    drawn = [micro_batch_range(4, g, (64, 128, 192)) for g in range(12)]
    assert set(drawn) == {64, 128, 192}
    assert drawn == [micro_batch_range(4, g, (64, 128, 192)) for g in range(12)]
    for g in (0, 1, 5):
        for k in range(3 * g, 3 * g + 3):  # the micro-batch's samples share its range
            network, scene = data.sample_range(k)
            assert network == drawn[g] and scene == min(drawn[g], 100.0)
            left, _right, gt, rng = data[k]
            assert int(rng) == drawn[g] and rng.dtype == torch.int64 and rng.dim() == 0
            assert float(gt.max()) < scene and left.shape == (3, 32, 64)
    # A 64-px micro-batch's scenes fill their range: ground truth near the top of it.
    g64 = drawn.index(64)
    tops = [float(data[k][2].max()) for k in range(3 * g64, 3 * g64 + 3)]
    assert max(tops) > 0.5 * 64
    with pytest.raises(InputError, match='no disparity ranges'):
        micro_batch_range(0, 0, ())


# -- the run -------------------------------------------------------------------------------

def test_disparity_ranges_set_the_network_range_of_each_micro_batch(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model = ToyStereo()
    seen: list[int | None] = []
    forward = model.forward

    def recording(left: Tensor, right: Tensor, *, max_disparity_px: int | None = None,
                  ) -> object:
        if model.concatconv.training:  # a training step, not a validation
            seen.append(max_disparity_px)
        return forward(left, right, max_disparity_px=max_disparity_px)

    model.forward = recording  # type: ignore[method-assign]
    cfg = _cfg(tmp_path / 'r', disparity_ranges=(64, 128), stop_at_step=3)
    train(cfg, model=model)
    # 3 steps x 2 micro-batches of 1: global micro-batches 0..5, in order.
    assert seen == [micro_batch_range(cfg.seed, g, (64, 128)) for g in range(6)]
    assert set(seen) == {64, 128}
    # The weights say which ranges they were trained at (the session runs them at one).
    meta = load_weights(tmp_path / 'r' / 'best_attention.safetensors', variant='acvnet_fast')[1]
    assert meta is not None and meta.extra['disparity_ranges'] == '64,128'
    assert json.loads(meta.extra['recipe'])['disparity_ranges'] == [64, 128]
    # An export may declare fewer ranges than were trained (those whose results were checked).
    out = tmp_path / 'only128.safetensors'
    assert cli_main(['train', '--run-dir', str(tmp_path / 'r'), '--export-best', str(out),
                     '--attention', '--export-ranges', '128']) == 0
    exported = load_weights(out, variant='acvnet_fast')[1]
    assert exported is not None and exported.extra['disparity_ranges'] == '128'
    assert exported.extra['recipe'] == meta.extra['recipe']
    assert exported.extra['val_bad3_att'] == meta.extra['val_bad3_att']
    torch.testing.assert_close(load_weights(out, variant='acvnet_fast')[0],
                               load_weights(tmp_path / 'r' / 'best_attention.safetensors',
                                            variant='acvnet_fast')[0], rtol=0, atol=0)
    assert cli_main(['train', '--run-dir', str(tmp_path / 'r'), '--export-best', str(out),
                     '--attention', '--export-ranges', '64,192']) == 2
    assert 'expected some of the ranges the weights were trained at (64,128)' in \
        capsys.readouterr().err
    assert cli_main(['train', '--run-dir', str(tmp_path / 'r'), '--export-ranges', '64']) == 2
    assert '--export-ranges goes with --export-best' in capsys.readouterr().err
    # Resuming needs the same ranges; a checkpoint from before the option resumes as one
    # without it.
    with pytest.raises(InputError, match='differs in disparity_ranges'):
        train(dataclasses.replace(cfg, disparity_ranges=(64,)), model=ToyStereo())
    plain = _cfg(tmp_path / 'p', val_pairs=0, stop_at_step=1)
    train(plain, model=ToyStereo())
    ckpt_path = tmp_path / 'p' / 'last.pt'
    ckpt = load_checkpoint(ckpt_path)
    del ckpt['config']['disparity_ranges']
    torch.save(ckpt, ckpt_path)
    assert train(dataclasses.replace(plain, stop_at_step=2), model=ToyStereo()).step == 2


def test_staging_freezes_what_it_should(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = build_model('acvnet_fast', max_disparity_px=64)
    # Two refinement steps: the head starts at zero, so its first step moves only classif.2.
    cfg = _cfg(tmp_path / 'a', stages=(Stage('attention', 1), Stage('refine', 2)),
               crop=(64, 64), accumulate=1, val_pairs=0, warmup_steps=0)
    before = _state(model)
    train(dataclasses.replace(cfg, stop_at_step=1), model=model)
    after_attention = _state(model)
    assert _changed(before, after_attention, 'feature_extraction.')
    assert _changed(before, after_attention, 'dres1_att.')
    assert not _changed(before, after_attention, 'concatconv.')
    assert not _changed(before, after_attention, 'dres0.')
    train(cfg, model=model)  # resumes at the refine stage
    after_refine = _state(model)
    assert not _changed(after_attention, after_refine, 'feature_extraction.')
    assert not _changed(after_attention, after_refine, 'dres1_att.')
    assert not _changed(after_attention, after_refine, 'classif_att.')
    assert _changed(after_attention, after_refine, 'concatconv.')
    assert _changed(after_attention, after_refine, 'dres0.')


@pytest.mark.parametrize('sources', ['synthetic only', 'mixed'])
def test_exact_resume_gives_identical_parameters(tmp_path: Path, sources: str) -> None:
    data: tuple[str, ...] = ()
    if sources == 'mixed':  # a sparse real source and the generator, by weight
        from test_datasets_real import write_kitti2012

        write_kitti2012(tmp_path / 'kitti', range(4))
        data = (f'kitti2012-train={tmp_path / "kitti"}:2', 'synthetic:1')
    torch.manual_seed(1)
    straight = ToyStereo()
    torch.manual_seed(1)
    resumed = ToyStereo()
    result = train(_cfg(tmp_path / 'straight', data=data), model=straight)
    assert result.finished and result.step == 6 and result.samples == 12
    first = train(_cfg(tmp_path / 'resumed', stop_at_step=3, data=data), model=resumed)
    assert not first.finished and first.step == 3
    torch.manual_seed(123)  # a resumed process starts with other RNG states
    fresh = ToyStereo()  # and from other initial weights
    second = train(_cfg(tmp_path / 'resumed', data=data), model=fresh)
    assert second.finished and second.step == 6
    for key, value in straight.state_dict().items():
        torch.testing.assert_close(fresh.state_dict()[key], value, rtol=0, atol=0, msg=key)
    ckpt = load_checkpoint(tmp_path / 'resumed' / 'last.pt')
    assert ckpt['step'] == 6 and ckpt['samples'] == 12
    # The log lost nothing and repeated nothing across the stop.
    log = (tmp_path / 'resumed' / 'log.csv').read_text().splitlines()
    steps = [line.split(',')[1] for line in log[1:] if line.split(',')[3]]
    assert steps == ['1', '2', '3', '4', '5', '6']


@pytest.mark.slow
def test_exact_resume_of_the_real_network(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path / 'x', stages=(Stage('attention', 1), Stage('refine', 1),
                                       Stage('joint', 2)), crop=(64, 64), val_pairs=0,
               attention_ce=0.5, d_loss_span=6.0)
    torch.manual_seed(0)
    straight = build_model('acvnet_fast', max_disparity_px=64)
    torch.manual_seed(0)
    resumed = build_model('acvnet_fast', max_disparity_px=64)
    train(cfg, model=straight)
    cfg_b = dataclasses.replace(cfg, run_dir=str(tmp_path / 'y'))
    train(dataclasses.replace(cfg_b, stop_at_step=3), model=resumed)
    fresh = build_model('acvnet_fast', max_disparity_px=64)
    train(cfg_b, model=fresh)
    for key, value in straight.state_dict().items():
        torch.testing.assert_close(fresh.state_dict()[key], value, rtol=0, atol=0, msg=key)
    # The attention distribution loss is logged where the attention branch trains, the
    # share of pixels within d's span where d trains (the refinement's centre is in the
    # refine stage's output too).
    with (tmp_path / 'x' / 'log.csv').open(newline='') as fh:
        rows = list(csv.DictReader(fh))
    assert [r['stage'] for r in rows] == ['attention', 'refine', 'joint', 'joint']
    for row in rows:
        assert (row['train_d_span_share'] != '') == (row['stage'] != 'attention'), row
        if row['stage'] != 'attention':
            assert 0.0 <= float(row['train_d_span_share']) <= 1.0
        assert (row['loss_attention_ce'] != '') == (row['stage'] != 'refine'), row
        if row['stage'] != 'refine':
            ce, total = float(row['loss_attention_ce']), float(row['loss'])
            weighted = {'attention': 1.0, 'joint': 0.5}[row['stage']] * float(row['loss_d_att'])
            if row['stage'] == 'joint':
                weighted += float(row['loss_d'])
            assert ce > 0 and total == pytest.approx(weighted + 0.5 * ce, rel=1e-4)


def test_init_weights_start_a_new_run_from_a_file(tmp_path: Path) -> None:
    from acv_core.inference.weights import WeightsMetadata, save_weights

    def meta(variant: str) -> WeightsMetadata:
        return WeightsMetadata(variant=variant, max_disparity_px=64, training_data='test',
                               version='0')

    torch.manual_seed(5)
    start = ToyStereo()
    init = tmp_path / 'init.safetensors'
    save_weights(init, start, meta('acvnet_fast'))
    direct = ToyStereo()
    direct.load_state_dict(start.state_dict())
    train(_cfg(tmp_path / 'direct', val_pairs=0), model=direct)
    torch.manual_seed(99)  # other random weights: the file must replace them
    from_file = ToyStereo()
    cfg = _cfg(tmp_path / 'from_file', val_pairs=0, init_weights=str(init))
    train(cfg, model=from_file)
    for key, value in direct.state_dict().items():
        torch.testing.assert_close(from_file.state_dict()[key], value, rtol=0, atol=0, msg=key)
    # A resumed run keeps its checkpoint: the (now different) init file is not read again.
    save_weights(init, ToyStereo(), meta('acvnet_fast'))
    again = ToyStereo()
    result = train(cfg, model=again)
    assert result.finished
    for key, value in direct.state_dict().items():
        torch.testing.assert_close(again.state_dict()[key], value, rtol=0, atol=0, msg=key)
    # A full-resolution refinement in the file is left out, and said so: it was trained on
    # the network's output as it was, which training changes.
    with_refinement = tmp_path / 'with_refinement.safetensors'
    save_weights(with_refinement, {**start.state_dict(),
                                   'refine_full.residual.weight': torch.ones(1, 16, 3, 3)},
                 meta('acvnet_fast'))
    refined_start = ToyStereo()
    capture = io.StringIO()
    with contextlib.redirect_stderr(capture):
        train(_cfg(tmp_path / 'from_refined', val_pairs=0, init_weights=str(with_refinement)),
              model=refined_start)
    assert 'full-resolution refinement is left out' in capture.getvalue()
    for key, value in direct.state_dict().items():
        torch.testing.assert_close(refined_start.state_dict()[key], value, rtol=0, atol=0,
                                   msg=key)
    # Weights of another variant are refused with the file named.
    other = tmp_path / 'other.safetensors'
    save_weights(other, start.state_dict(), meta('acvnet'))
    with pytest.raises(WeightsError, match=r'other\.safetensors'):
        train(_cfg(tmp_path / 'bad', val_pairs=0, init_weights=str(other)), model=ToyStereo())


@pytest.mark.parametrize('old_checkpoint', [False, True])
def test_fine_tunes_count_the_steps_behind_their_init_weights(tmp_path: Path,
                                                               old_checkpoint: bool) -> None:
    from acv_core.inference.weights import WeightsMetadata, save_weights

    init = tmp_path / 'init.safetensors'
    save_weights(init, ToyStereo(), WeightsMetadata(
        'acvnet_fast', 64, 'test', 'synthetic-step40',
        {'iterations': '10', 'samples': '40', 'total_iterations': '40', 'total_samples': '160'}))
    run = tmp_path / 'run'
    cfg = _cfg(run, init_weights=str(init))
    train(dataclasses.replace(cfg, stop_at_step=1), model=ToyStereo())  # before any validation
    ckpt = load_checkpoint(run / 'last.pt')
    assert ckpt['lineage'] == [40, 160, 'synthetic-step40', 'test']  # + its training data
    if old_checkpoint:  # written before lineages: read again from the init file
        del ckpt['lineage']
        torch.save(ckpt, run / 'last.pt')
    else:  # the checkpoint carries the lineage: the init file is not needed to resume
        init.unlink()
    result = train(cfg, model=ToyStereo())
    step = result.best['step']
    _weights, metadata = load_weights(run / 'best.safetensors', variant='acvnet_fast')
    assert metadata is not None and step > 1
    assert metadata.version == f'synthetic-step{40 + step}'
    assert metadata.extra['iterations'] == str(step)
    assert metadata.extra['total_iterations'] == str(40 + step)
    assert metadata.extra['total_samples'] == str(160 + 2 * step)  # 1 x 2 samples a step
    assert metadata.extra['init_version'] == 'synthetic-step40'
    # The next fine-tune counts from these totals; a file without them, from its own.
    assert lineage_of(metadata) == (40 + step, 160 + 2 * step, metadata.version,
                                    metadata.training_data)
    plain = tmp_path / 'plain.safetensors'
    save_weights(plain, ToyStereo(), WeightsMetadata('acvnet_fast', 64, 'test', 'v',
                                                     {'iterations': '7', 'samples': '28'}))
    assert lineage_of(load_weights(plain, variant='acvnet_fast')[1]) == (7, 28, 'v', 'test')
    assert lineage_of(None) == Lineage()


def test_best_metric_picks_the_best_weights_and_may_change_on_resume(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[int, str]] = []
    # EPE falls while bad-3 rises after the second validation of d.
    script = [(9.0, 60.0), (8.0, 40.0), (7.0, 50.0), (6.0, 55.0), (5.0, 45.0)]

    def scripted(_net: nn.Module, _pairs: object, *, stage: str,
                 **_kw: object) -> dict[str, float]:
        calls.append((stage, len(calls)))
        epe, bad3 = script[min(len(calls) - 1, len(script) - 1)]
        return {'val_epe': epe, 'val_d1': bad3, 'val_bad1': bad3, 'val_bad2': bad3,
                'val_bad3': bad3, 'val_epe_att': epe}

    monkeypatch.setattr(loop_mod, 'validate', scripted)
    cfg = _cfg(tmp_path, best_metric='bad3', validate_every=1)
    first = train(dataclasses.replace(cfg, stop_at_step=4), model=ToyStereo())
    d_figures = [script[i] for stage, i in calls if stage != 'attention']
    assert len(d_figures) >= 2, calls  # steps 3 and 4 validate d
    assert first.best['val_bad3'] == min(b for _e, b in d_figures)
    # Resumed under EPE: the stored best is compared on its EPE, later lower EPEs win.
    final = train(dataclasses.replace(cfg, best_metric='epe'), model=ToyStereo())
    d_figures = [script[min(i, len(script) - 1)] for stage, i in calls if stage != 'attention']
    assert final.best['val_epe'] == min(e for e, _b in d_figures) == 5.0
    _weights, metadata = load_weights(tmp_path / 'best.safetensors', variant='acvnet_fast')
    assert metadata is not None and float(metadata.extra['val_epe']) == 5.0
    assert json.loads(metadata.extra['recipe'])['best_metric'] == 'epe'
    assert metadata.extra['iterations'] == str(final.best['step'])
    with pytest.raises(InputError, match='best metric'):
        train(dataclasses.replace(cfg, best_metric='speed'), model=ToyStereo())


def test_attention_stages_keep_their_best_d_att_apart(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
        ) -> None:
    # Four attention steps, then two refine: d_att bad-3 of each validation, in order.
    att_bad3 = [50.0, 42.0, 47.0, 44.0]

    def scripted(_net: nn.Module, _pairs: object, *, stage: str,
                 **_kw: object) -> dict[str, float]:
        if stage == 'attention':
            bad3 = att_bad3.pop(0)
            return {'val_epe_att': bad3 / 10, 'val_bad3_att': bad3}
        return {'val_epe': 3.0, 'val_bad3': 30.0, 'val_epe_att': 4.0, 'val_bad3_att': 40.0}

    monkeypatch.setattr(loop_mod, 'validate', scripted)
    cfg = _cfg(tmp_path, stages=(Stage('attention', 4), Stage('refine', 2)), validate_every=1,
               best_metric='bad3')
    first = train(dataclasses.replace(cfg, stop_at_step=3), model=ToyStereo())
    assert first.best_attention['step'] == 2 and first.best_attention['val_bad3_att'] == 42.0
    assert first.best == {'step': -1} and not (tmp_path / 'best.safetensors').exists()
    summary = train_cli._summary(dataclasses.replace(cfg, stop_at_step=3), first)
    assert summary.startswith('stopped (resume with the same command) at step 3/6')
    assert 'best d_att bad3 42.000 at step 2; no best d yet' in summary
    assert cli_main(['train', '--run-dir', str(tmp_path), '--export-best',
                     str(tmp_path / 'out.safetensors')]) == 2
    assert 'after the first validation of a refine or joint stage' in capsys.readouterr().err
    # Resumed: step 4 (44) does not beat the stored 42; the refine stage starts best.safetensors.
    final = train(cfg, model=ToyStereo())
    assert final.finished and final.best_attention['step'] == 2 and final.best['step'] == 5
    assert ('best val bad3 30.000 at step 5; best d_att bad3 42.000 at step 2'
            in train_cli._summary(cfg, final))
    _w, meta = load_weights(tmp_path / 'best_attention.safetensors', variant='acvnet_fast')
    assert meta is not None and meta.extra['stage'] == 'attention'
    assert meta.extra['iterations'] == '2' and float(meta.extra['val_bad3_att']) == 42.0
    assert 'val_bad3' not in meta.extra
    assert json.loads(meta.extra['recipe'])['loss'].startswith('SmoothL1 on disparities, weights')
    target = tmp_path / 'att.safetensors'
    assert cli_main(['train', '--run-dir', str(tmp_path), '--export-best', str(target),
                     '--attention']) == 0
    assert target.read_bytes() == (tmp_path / 'best_attention.safetensors').read_bytes()
    assert 'bad-3 d_att 42.0000 %' in capsys.readouterr().out
    assert cli_main(['train', '--run-dir', str(tmp_path), '--attention']) == 2
    assert '--attention goes with --export-best' in capsys.readouterr().err


def test_refine_stage_keeps_the_frozen_batchnorm_statistics(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path, stages=(Stage('attention', 1), Stage('refine', 3)), validate_every=1)
    train(dataclasses.replace(cfg, stop_at_step=1), model=ToyStereo())
    after_attention = load_checkpoint(tmp_path / 'last.pt')['model']
    train(cfg, model=ToyStereo())  # validations between the refine steps too
    final = load_checkpoint(tmp_path / 'last.pt')['model']
    stats = [k for k in final if k.startswith('feature_extraction') and 'running' in k]
    assert stats
    for key in stats:
        torch.testing.assert_close(final[key], after_attention[key], rtol=0, atol=0, msg=key)
    assert not torch.equal(final['concatconv.weight'], after_attention['concatconv.weight'])


def test_frozen_batchnorm_keeps_every_running_statistic(tmp_path: Path) -> None:
    start = _state(ToyStereo())
    stages = (Stage('attention', 2), Stage('joint', 2))
    for frozen in (False, True):
        model = ToyStereo()
        model.load_state_dict(start)
        run_dir = tmp_path / f'frozen-{frozen}'
        train(_cfg(run_dir, stages=stages, validate_every=1, frozen_batchnorm=frozen),
              model=model)  # validations between the steps restore train mode
        final = load_checkpoint(run_dir / 'last.pt')['model']
        stats = [k for k in final if 'running' in k]
        assert stats
        assert all(torch.equal(final[k], start[k]) for k in stats) == frozen
        # The weights train either way, the BatchNorm's affine ones included.
        assert _changed(start, final, 'feature_extraction.1.')
        assert _changed(start, final, 'classif_att.')
        meta = load_weights(run_dir / 'best.safetensors', variant='acvnet_fast')[1]
        assert meta is not None
        recipe = json.loads(meta.extra['recipe'])
        assert recipe.get('batchnorm') == ('running statistics, frozen' if frozen else None)


def test_frozen_batchnorm_flag(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    train_cli.configure_parser(parser)
    for argv, frozen in (([], False), (['--frozen-batchnorm'], True)):
        args = parser.parse_args(['--run-dir', str(tmp_path), *argv])
        assert train_cli.config_from_args(args).frozen_batchnorm is frozen



def test_d_loss_span_flag_and_recipe(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    train_cli.configure_parser(parser)
    for argv, span in (([], 0.0), (['--d-loss-span', '6'], 6.0)):
        cfg = train_cli.config_from_args(parser.parse_args(['--run-dir', str(tmp_path), *argv]))
        assert cfg.d_loss_span == span
        meta = run_metadata(cfg, step=1, samples=4, stage='refine', figures={},
                                   precision='fp32', lineage=Lineage())
        recipe = json.loads(meta.extra['recipe'])
        assert recipe.get('d_loss_span_px') == (span or None)


def test_ema_averages_the_trajectory_without_changing_it(tmp_path: Path) -> None:
    decay = 0.6
    # The raw weights after each step, from a run without EMA resumed step by step.
    raw: list[dict[str, Tensor]] = []
    for k in range(1, 7):
        torch.manual_seed(1)  # the initial weights (resumes load theirs from the checkpoint)
        train(_cfg(tmp_path / 'raw', val_pairs=0, stop_at_step=k), model=ToyStereo())
        raw.append(load_checkpoint(tmp_path / 'raw' / 'last.pt')['model'])
    # EMA switched on when the run resumes after step 2: it starts from step 3's weights.
    cfg = _cfg(tmp_path / 'ema', validate_every=6)
    torch.manual_seed(1)
    train(dataclasses.replace(cfg, stop_at_step=2), model=ToyStereo())
    result = train(dataclasses.replace(cfg, ema_decay=decay), model=ToyStereo())
    ckpt = load_checkpoint(tmp_path / 'ema' / 'last.pt')
    assert result.finished and int(ckpt['ema']['n_averaged']) == 4
    expected = {k: v.clone() for k, v in raw[2].items()}
    for weights in raw[3:]:
        for key, value in weights.items():
            if value.is_floating_point():
                expected[key] = decay * expected[key] + (1 - decay) * value
    for key, value in ckpt['model'].items():  # training itself is unchanged
        torch.testing.assert_close(value, raw[-1][key], rtol=0, atol=0, msg=key)
    moved = 0
    for key, value in expected.items():
        if value.is_floating_point():
            torch.testing.assert_close(ckpt['ema']['module.' + key], value, msg=key)
            moved += not torch.allclose(value, raw[-1][key])
    assert moved > 0
    # The one validation of d (step 6) scored the average, and best.safetensors holds it.
    best, _meta = load_weights(tmp_path / 'ema' / 'best.safetensors', variant='acvnet_fast')
    for key, value in expected.items():
        if value.is_floating_point():
            torch.testing.assert_close(best[key], value, msg=key)
    assert _meta is not None and json.loads(_meta.extra['recipe'])['ema_decay'] == decay
    with pytest.raises(InputError, match='ema decay'):
        train(dataclasses.replace(cfg, ema_decay=1.0), model=ToyStereo())


def test_resume_refuses_other_settings(tmp_path: Path) -> None:
    train(_cfg(tmp_path, stop_at_step=1, val_pairs=0), model=ToyStereo())
    with pytest.raises(InputError, match='differs in batch_size'):
        train(_cfg(tmp_path, batch_size=2, val_pairs=0), model=ToyStereo())


def test_validation_uses_running_statistics_and_exports_best(tmp_path: Path) -> None:
    model = ToyStereo()
    result = train(_cfg(tmp_path), model=model)
    assert {'val_epe', 'val_d1', 'val_bad1', 'val_bad2', 'val_bad3',
            'val_epe_att'} <= set(result.last_validation)
    assert result.best['step'] in (4, 6)
    _weights, metadata = load_weights(tmp_path / 'best.safetensors', variant='acvnet_fast')
    assert metadata is not None
    assert metadata.extra['iterations'] == str(result.best['step'])
    assert 'attention=2,refine=1,joint=3' in metadata.extra['recipe']
    assert float(metadata.extra['val_epe']) == pytest.approx(result.best['val_epe'], abs=1e-3)
    # Validation must not move BatchNorm statistics: rerun it and compare.
    before = _state(model)
    pairs = validation_set(1, height=32, width=64, max_disparity_px=64.0)
    validate(model, pairs, device=CPU, autocast=contextlib.nullcontext,
                       stage='joint', max_disparity_px=64)
    for key, value in before.items():
        torch.testing.assert_close(model.state_dict()[key], value, rtol=0, atol=0)
    assert model.training and not model.attention_only and not model.freeze_attention
    target = tmp_path / 'shipped' / 'acvnet_fast.safetensors'
    assert cli_main(['train', '--run-dir', str(tmp_path), '--export-best', str(target)]) == 0
    assert target.read_bytes() == (tmp_path / 'best.safetensors').read_bytes()


def test_validation_scores_d_att_with_every_metric_in_each_stage() -> None:
    model = ToyStereo().eval()
    pairs = validation_set(2, height=32, width=64, max_disparity_px=64.0)
    gt = np.stack([pair.disparity for pair in pairs])
    model.training = True  # as validate runs it: eval-mode BN, training outputs
    with torch.no_grad():
        d_att = np.stack([model(normalise_image(p.left)[None], normalise_image(p.right)[None])
                          .d_att[0].numpy() for p in pairs])
    expected = disparity_metrics(d_att, gt)
    model.train()
    for stage in ('attention', 'joint'):
        figures = validate(model, pairs, device=CPU,
                                     autocast=contextlib.nullcontext,
                                     stage=stage, max_disparity_px=64)
        att = {key[len('val_'):-len('_att')]: value for key, value in figures.items()
               if key.endswith('_att')}
        assert att.keys() == set(METRIC_KEYS)
        for key, value in expected.items():
            assert att[key] == pytest.approx(value, abs=1e-4), (stage, key)
        # d is scored only where the refinement runs; its figures are not d_att's.
        assert ('val_bad3' in figures) == (stage == 'joint')
    assert set(LOG_COLUMNS) >= {f'val_{key}_att' for key in METRIC_KEYS}


def test_stop_signal_checkpoints_at_a_step_boundary(tmp_path: Path) -> None:
    model = ToyStereo()
    calls = {'n': 0}
    forward = model.forward

    def forward_then_signal(*args: object, **kwargs: object) -> object:
        calls['n'] += 1
        if calls['n'] == 3:  # inside step 2
            signal.raise_signal(signal.SIGTERM)
        return forward(*args, **kwargs)  # type: ignore[arg-type]

    model.forward = forward_then_signal  # type: ignore[method-assign]
    result = train(_cfg(tmp_path, val_pairs=0), model=model)
    assert not result.finished and result.step == 2
    assert load_checkpoint(tmp_path / 'last.pt')['step'] == 2


@pytest.mark.slow
def test_sigterm_to_the_process_group_stops_with_a_checkpoint(tmp_path: Path) -> None:
    """Ctrl-C in a terminal and service managers signal the data workers too: the main
    process still stops at a step boundary, checkpoints and exits 0."""
    import os
    import subprocess
    import sys
    import time

    run_dir = tmp_path / 'run'
    cmd = [sys.executable, '-m', 'acv_core.cli', 'train', '--run-dir', str(run_dir),
           '--max-disparity', '64', '--stages', 'attention=500', '--batch-size', '1',
           '--crop', '64x64', '--val-pairs', '0', '--threads', '1', '--workers', '1',
           '--log-every', '1', '--no-progress', '--device', 'cpu']
    env = dict(os.environ, OMP_NUM_THREADS='1')
    child = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             env=env, start_new_session=True)
    try:
        log = run_dir / 'log.csv'
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and child.poll() is None:
            if log.is_file() and len(log.read_text().splitlines()) >= 3:
                break
            time.sleep(0.2)
        assert child.poll() is None, child.communicate()[0][-2000:]
        os.killpg(child.pid, signal.SIGTERM)
        output, _ = child.communicate(timeout=120)
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
    assert child.returncode == 0, output[-2000:]
    assert 'stopped (resume with the same command) at step' in output, output[-2000:]
    assert 'Traceback' not in output and 'killed by signal' not in output, output[-2000:]
    step = load_checkpoint(run_dir / 'last.pt')['step']
    assert 2 <= step < 500


def test_cli_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(['train', '--run-dir', str(tmp_path), '--export-best',
                     str(tmp_path / 'w.safetensors')]) == 2
    assert 'no best weights yet' in capsys.readouterr().err
    assert cli_main(['train', '--run-dir', str(tmp_path), '--crop', '48x64']) == 2
    assert 'multiples of 32' in capsys.readouterr().err
    (tmp_path / 'last.pt').write_bytes(b'not a checkpoint')
    assert cli_main(['train', '--run-dir', str(tmp_path)]) == 2
    assert 'not a readable training checkpoint' in capsys.readouterr().err


def test_checkpoint_rng_states_round_trip() -> None:
    state = rng_state()
    a = (torch.rand(3), np.random.rand(3))
    set_rng_state(state)
    b = (torch.rand(3), np.random.rand(3))
    torch.testing.assert_close(a[0], b[0], rtol=0, atol=0)
    np.testing.assert_array_equal(a[1], b[1])


@pytest.mark.slow
def test_torchrun_runs_the_same_command_with_two_processes(tmp_path: Path) -> None:
    import os
    import subprocess
    import sys

    run_dir = tmp_path / 'ddp'
    cmd = [sys.executable, '-m', 'torch.distributed.run', '--nproc-per-node', '2',
           '--standalone', '-m', 'acv_core.cli', 'train', '--run-dir', str(run_dir),
           '--max-disparity', '64', '--stages', 'attention=1,joint=1', '--batch-size', '1',
           '--crop', '64x64', '--val-pairs', '0', '--threads', '1', '--workers', '0',
           '--no-progress', '--device', 'cpu']
    env = dict(os.environ, OMP_NUM_THREADS='1')
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env,
                          check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    assert 'finished at step 2/2 (4 samples' in done.stdout
    assert load_checkpoint(run_dir / 'last.pt')['samples'] == 4
