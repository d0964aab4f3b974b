"""``acv-stereo train``: train a network on synthetic stereo scenes, resumable exactly.

The recipe follows the paper (Xu et al., CVPR 2022, "Implementation details"), scaled to
the compute at hand:

* Smooth-L1 losses over pixels with ``0 < gt < max_disparity``, weighted as in the paper
  (ACVNet-Fast: 0.5 on d_att, 1.0 on d; :data:`acv_core.models.LOSS_WEIGHTS`).
  Optionally (``--attention-ce``, not in the paper) a two-hot cross-entropy on the
  attention distribution, :func:`attention_cross_entropy`, where the attention trains.
* Adam with betas (0.9, 0.999), no weight decay.
* Three stages, as the official schedule: ``attention`` (only the attention branch, loss
  1.0 on d_att), ``refine`` (trunk and attention branch frozen, the rest trains) and
  ``joint`` (everything). Each stage has its own step budget, a fresh optimiser and a short
  warm-up. The paper's learning-rate halvings at epochs 20, 32, 40, 48 and 56 of 64 apply
  as the same fractions of a stage, by default only in the (long) joint stage: the first
  two stages are short here, and halving within a few hundred steps stalls them.
* Data: :func:`acv_core.synthetic.generate_pair` scenes, generated in DataLoader worker
  processes, random crops, asymmetric colour augmentation, vertical flips of both views
  and right-image occlusion patches. Sample ``k`` of a run depends only on ``(seed, k)``,
  so the data position is one integer. With ``--disparity-ranges`` each micro-batch runs the
  network at one of several maximum disparities, on scenes that reach it, so that the top
  of each range is supervised (:class:`SyntheticStereoDataset`); the weights record them.
* Gradient accumulation for a larger effective batch.
* A checkpoint (``last.pt`` in the run directory) every few minutes, on stop signals and
  at the end, holding model, optimiser, schedule position, data position and RNG states:
  a resumed run continues exactly as if never stopped. Loaded with
  ``torch.load(weights_only=True)``.
* Periodic validation on the fixed held-out set (:func:`acv_core.synthetic.validation_set`)
  that logs EPE/D1/bad-N of d and of d_att, so the refinement's contribution is
  visible; the best model (lowest EPE of d, or the figure ``--best-metric`` names) is
  written as ``best.safetensors`` with the recipe and the validation figures in its
  metadata. An attention-only stage, whose refinement is not trained, instead keeps its
  best d_att (the same figure, of d_att) as ``best_attention.safetensors``: the starting
  point of a refinement stage. With ``--ema DECAY`` an exponential moving average of the
  weights is what is validated and kept. A run started from ``--init-weights`` counts the
  steps and samples behind those weights too (``total_iterations``, ``total_samples``; the
  version ``synthetic-step<N>`` names the total), so fine-tunes never look younger than
  what they started from. A CSV log (``log.csv``) and a tqdm progress bar.
* ``torchrun --nproc-per-node N -m acv_core.cli train ...`` runs the same command with
  DistributedDataParallel (gloo on CPU, nccl on CUDA). CUDA uses bf16 autocast where
  supported. On CPU, bf16 autocast is used only where it is fast (AMX / AVX512-BF16) and
  safe: bf16 backward of large 3D convolutions crashes some CPU builds of PyTorch, so the
  1/2-resolution volume must stay small and a subprocess probe must survive one backward
  at the training shape (:func:`resolve_training_precision`); otherwise fp32.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import json
import math
import os
import random
import shutil
import signal
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any, NamedTuple, cast

import cv2
import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import Tensor, nn
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from acv_core import __version__
from acv_core.blocks import StereoNetwork
from acv_core.errors import DeviceError, InputError
from acv_core.evaluate import number_list, parse_size
from acv_core.metrics import disparity_metrics
from acv_core.session import IMAGENET_MEAN, IMAGENET_STD, cpu_has_fast_bf16, resolve_device
from acv_core.synthetic import (
    VALIDATION_SEED_BASE,
    SceneConfig,
    generate_pair,
    training_seed,
    validation_set,
)

__all__ = [
    'CHECKPOINT_NAME',
    'STAGE_KINDS',
    'Lineage',
    'Stage',
    'SyntheticStereoDataset',
    'TrainConfig',
    'bf16_volume_is_safe',
    'changed_fields',
    'configure_parser',
    'learning_rate',
    'lineage_of',
    'micro_batch_range',
    'parse_disparity_ranges',
    'parse_stages',
    'probe_bf16_backward',
    'resolve_training_precision',
    'run',
    'stage_loss_weights',
    'stereo_loss',
    'train',
]


def changed_fields(stored: Mapping[str, Any], current: Mapping[str, Any],
                   default: Mapping[str, Any]) -> list[str]:
    """The fields of ``current`` (a run's settings) that a checkpoint's ``stored`` ones hold
    otherwise, in ``current``'s order; a field the checkpoint predates counts as ``default``'s.
    """
    return [k for k, value in current.items() if stored.get(k, default[k]) != value]


#: Training stages: (attention_only, freeze_attention) flags of the network.
STAGE_FLAGS: Mapping[str, tuple[bool, bool]] = {
    'attention': (True, False),
    'refine': (False, True),
    'joint': (False, False),
}
STAGE_KINDS: tuple[str, ...] = tuple(STAGE_FLAGS)
#: The paper halves the learning rate after epochs 20, 32, 40, 48 and 56 of 64.
LR_MILESTONES: tuple[float, ...] = (20 / 64, 32 / 64, 40 / 64, 48 / 64, 56 / 64)
LR_DECAY = 0.5
ADAM_BETAS = (0.9, 0.999)
CHECKPOINT_NAME = 'last.pt'
BEST_WEIGHTS_NAME = 'best.safetensors'
#: The best weights of attention-only stages, scored on d_att.
BEST_ATTENTION_WEIGHTS_NAME = 'best_attention.safetensors'
#: Validation figures that can pick the best weights (lower is better for each).
BEST_METRICS = ('epe', 'd1', 'bad1', 'bad2', 'bad3')
LOG_NAME = 'log.csv'
CHECKPOINT_FORMAT = 1
#: Largest per-sample 1/2-resolution volume (hypotheses x H/2 x W/2) whose bf16 backward
#: is known to survive on CPU (a 192x384 crop: 6 x 96 x 192); 6 x 128 x 256 crashes.
CPU_BF16_MAX_VOXELS = 6 * 96 * 192
NUM_HYPOTHESES = 6
PROBE_TIMEOUT_S = 300.0
#: Share of samples whose views get different colour jitter, and by how much (relative
#: spread of brightness, contrast, saturation and gamma around the shared values).
ASYMMETRIC_JITTER_PROBABILITY = 0.2
ASYMMETRIC_JITTER_SPREAD = (0.15, 0.15, 0.2, 0.08)
#: Generated scenes are this much larger than the crop (random crop position).
CROP_MARGIN = 0.25
LOG_COLUMNS = (
    'time', 'step', 'stage', 'lr', 'loss', 'loss_d_att', 'loss_d', 'loss_attention_ce',
    'train_epe_att', 'train_epe', 'train_d_span_share', 'sec_per_step',
    'val_epe', 'val_d1', 'val_bad1', 'val_bad2', 'val_bad3',
    'val_epe_att', 'val_d1_att', 'val_bad1_att', 'val_bad2_att', 'val_bad3_att',
)
#: Config fields that must match to resume a run.
_IDENTITY_FIELDS = (
    'variant', 'max_disparity_px', 'stages', 'batch_size', 'accumulate', 'crop', 'lr',
    'warmup_steps', 'decay_stages', 'seed', 'scene_max_disparity_px', 'disparity_ranges',
)

_PROBE_CODE = """
import sys, torch
b, h, w = (int(v) for v in sys.argv[1:4])
torch.manual_seed(0)
x = torch.randn(b, 64, 6, h, w, requires_grad=True)
conv = torch.nn.Conv3d(64, 32, 3, padding=1, bias=False)
down = torch.nn.Conv3d(32, 64, 3, stride=(1, 2, 2), padding=1, bias=False)
up = torch.nn.ConvTranspose3d(64, 32, 3, stride=(1, 2, 2), padding=1,
                              output_padding=(0, 1, 1), bias=False)
with torch.autocast('cpu', dtype=torch.bfloat16):
    y = up(down(conv(x)))
y.float().square().mean().backward()
print('ok')
"""


class Stage(NamedTuple):
    """One training stage: its kind (:data:`STAGE_KINDS`) and its optimizer steps."""

    kind: str
    steps: int


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run (stored in its checkpoints)."""

    run_dir: str
    variant: str = 'acvnet_fast'
    max_disparity_px: int = 192
    scene_max_disparity_px: float = 192.0
    disparity_ranges: tuple[int, ...] = ()
    stages: tuple[Stage, ...] = (Stage('attention', 400), Stage('refine', 200),
                                 Stage('joint', 40000))
    batch_size: int = 4
    accumulate: int = 1
    crop: tuple[int, int] = (128, 256)
    lr: float = 1e-3
    warmup_steps: int = 50
    decay_stages: tuple[str, ...] = ('joint',)
    seed: int = 0
    init_weights: str | None = None
    workers: int = 1
    device: str = 'auto'
    precision: str = 'auto'
    threads: int | None = None
    checkpoint_minutes: float = 5.0
    validate_every: int = 100
    val_pairs: int = 16
    val_size: tuple[int, int] = (256, 512)
    best_metric: str = 'epe'
    ema_decay: float = 0.0
    attention_ce: float = 0.0
    d_loss_span: float = 0.0
    frozen_batchnorm: bool = False
    log_every: int = 10
    stop_at_step: int | None = None
    time_limit_minutes: float | None = None
    progress: bool = True

    def total_steps(self) -> int:
        return sum(stage.steps for stage in self.stages)

    def identity(self) -> dict[str, Any]:
        """The fields a resumed run must share, as plain JSON types."""
        plain = json.loads(json.dumps(dataclasses.asdict(self)))
        return {name: plain[name] for name in _IDENTITY_FIELDS}

    @property
    def network_ranges(self) -> tuple[int, ...]:
        """The maximum disparities the network trains at: ``disparity_ranges``, or just
        ``max_disparity_px``."""
        return self.disparity_ranges or (self.max_disparity_px,)

    def differs_from(self, stored: Mapping[str, Any]) -> list[str]:
        """The identity fields in which a checkpoint's stored identity differs from this
        run's; a field the checkpoint predates counts as its default."""
        return changed_fields(stored, self.identity(), TrainConfig(run_dir='').identity())

    def validate(self) -> None:
        if not self.stages:
            raise InputError('stages: at least one stage is needed')
        for stage in self.stages:
            if stage.kind not in STAGE_FLAGS:
                raise InputError(f'unknown stage {stage.kind!r}; expected one of {STAGE_KINDS}')
            if stage.steps < 1:
                raise InputError(f'stage {stage.kind}: steps must be >= 1, got {stage.steps}')
        if self.batch_size < 1 or self.accumulate < 1:
            raise InputError('batch size and accumulation must be >= 1, got '
                             f'{self.batch_size} and {self.accumulate}')
        for name, (h, w) in (('crop', self.crop), ('val-size', self.val_size)):
            if h < 32 or w < 32 or h % 32 or w % 32:
                raise InputError(f'{name}: H and W must be multiples of 32 (>= 32), got {h}x{w}')
        if not self.lr > 0:
            raise InputError(f'lr must be > 0, got {self.lr}')
        if self.workers < 0:
            raise InputError(f'workers must be >= 0, got {self.workers}')
        unknown = sorted(set(self.decay_stages) - set(STAGE_KINDS))
        if unknown:
            raise InputError(f'decay stages: unknown kind(s) {unknown}; expected {STAGE_KINDS}')
        if self.val_pairs < 0 or self.validate_every < 1:
            raise InputError('val-pairs must be >= 0 and validate-every >= 1')
        if not 0.0 <= self.ema_decay < 1.0:
            raise InputError(f'ema decay must be in [0, 1), got {self.ema_decay}')
        if not (math.isfinite(self.attention_ce) and self.attention_ce >= 0.0):
            raise InputError(f'attention CE weight must be >= 0, got {self.attention_ce}')
        if self.attention_ce > 0 and self.variant != 'acvnet_fast':
            raise InputError('--attention-ce needs acvnet_fast (its train output has the '
                             'attention logits)')
        if not (math.isfinite(self.d_loss_span) and self.d_loss_span >= 0.0):
            raise InputError(f'd loss span must be >= 0 px, got {self.d_loss_span}')
        if self.d_loss_span > 0 and self.variant != 'acvnet_fast':
            raise InputError('--d-loss-span needs acvnet_fast (its refinement searches about '
                             'a centre)')
        from acv_core.models import round_max_disparity

        for value in self.disparity_ranges:
            if isinstance(value, bool) or not isinstance(value, int) or value < 1 \
                    or round_max_disparity(self.variant, value) != value:
                raise InputError(f'disparity ranges: each must be a maximum disparity the '
                                 f'{self.variant} network runs at (a positive multiple of '
                                 f'{round_max_disparity(self.variant, 1)} px), got {value!r}')
        if self.best_metric not in BEST_METRICS:
            raise InputError(f'best metric: expected one of {", ".join(BEST_METRICS)}, '
                             f'got {self.best_metric!r}')


# --------------------------------------------------------------------------------------
# Schedule and losses


def parse_stages(text: str) -> tuple[Stage, ...]:
    """``'attention=800,refine=400,joint=16000'`` -> stages."""
    stages = []
    for item in text.split(','):
        kind, sep, steps = item.strip().partition('=')
        if not sep or not steps.strip().isdigit():
            raise InputError(f'stages: expected KIND=STEPS[,KIND=STEPS...], got {text!r}')
        stages.append(Stage(kind.strip(), int(steps)))
    return tuple(stages)


def parse_disparity_ranges(text: str) -> tuple[int, ...]:
    """``'64,128,192'`` -> (64, 128, 192): distinct positive integers (px), for
    ``--disparity-ranges``; whether the network runs at each is checked with the config."""
    values = number_list(text, int)
    if not values or min(values) < 1 or len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(
            f'expected distinct positive disparities in px, e.g. 64,128,192, got {text!r}')
    return tuple(sorted(values))


def stage_at(stages: Sequence[Stage], step: int) -> tuple[int, int]:
    """(stage index, step within the stage) of global optimizer step ``step``."""
    start = 0
    for index, stage in enumerate(stages):
        if step < start + stage.steps:
            return index, step - start
        start += stage.steps
    return len(stages) - 1, stages[-1].steps


def learning_rate(stages: Sequence[Stage], step: int, base_lr: float, warmup_steps: int,
                  decay_stages: Sequence[str] = STAGE_KINDS) -> float:
    """Learning rate of global step ``step``: linear warm-up at each stage's start, then,
    in stages of a kind in ``decay_stages``, halvings at :data:`LR_MILESTONES` fractions of
    the stage."""
    index, local = stage_at(stages, step)
    length = stages[index].steps
    lr = base_lr
    if stages[index].kind in decay_stages:
        lr *= LR_DECAY ** sum(local >= round(m * length) for m in LR_MILESTONES)
    warmup = min(warmup_steps, length // 4)
    if local < warmup:
        lr *= (local + 1) / (warmup + 1)
    return lr


def stage_loss_weights(variant: str, kind: str, attention_ce: float = 0.0) -> dict[str, float]:
    """Loss weight of each training output in a stage (paper and official schedule).

    ``attention_ce`` > 0 adds :func:`attention_cross_entropy` (key ``attention_logits``)
    with that weight in the stages that train the attention branch.
    """
    from acv_core.models import ATTENTION_ONLY_LOSS_WEIGHTS, LOSS_WEIGHTS

    if kind not in STAGE_FLAGS:
        raise InputError(f'unknown stage {kind!r}; expected one of {STAGE_KINDS}')
    if kind == 'attention':
        full = dict(ATTENTION_ONLY_LOSS_WEIGHTS)
    else:
        full = dict(LOSS_WEIGHTS[variant])
    if kind == 'refine':
        full.pop('d_att')
    elif attention_ce > 0:
        full['attention_logits'] = attention_ce
    return full


def attention_cross_entropy(logits: Tensor, gt: Tensor, max_disparity_px: float) -> Tensor:
    """Cross-entropy of the attention distribution against a two-hot target.

    ``logits`` (B, D', H', W') over the disparity bins 0..D'-1 of a 1/s-resolution grid
    (s = H / H'); ``gt`` (B, H, W) in input pixels. Each grid cell takes the ground truth of
    its top-left input pixel, divided by s; its target puts 1 - f on bin floor(g) and f on
    the next (g = floor(g) + f), a distribution whose expectation is g, so it sharpens what
    soft-argmin regresses without biasing it. Mean over the cells with
    ``0 < gt < max_disparity_px`` and g < D' - 1; 0 (with a gradient path) when none is.
    """
    scale = gt.shape[-2] // logits.shape[-2]
    cells = gt[:, ::scale, ::scale][:, :logits.shape[-2], :logits.shape[-1]]
    target = cells / scale
    mask = (cells > 0) & (cells < max_disparity_px) & (target < logits.shape[1] - 1)
    log_prob = F.log_softmax(logits.float(), dim=1)
    if not bool(mask.any()):
        return 0.0 * log_prob.sum()
    target = torch.where(mask, target, torch.zeros_like(target))  # no NaN / inf indices
    low = target.floor().long()
    frac = (target - low).unsqueeze(1)
    picked = torch.cat([log_prob.gather(1, low.unsqueeze(1)),
                        log_prob.gather(1, (low + 1).unsqueeze(1))],
                       dim=1)  # (B, 2, H', W')
    nll = -((1 - frac) * picked[:, :1] + frac * picked[:, 1:]).squeeze(1)
    return nll[mask].mean()


def stereo_loss(output: Any, gt: Tensor, weights: Mapping[str, float], max_disparity_px: float,
                *, d_span_px: float = 0.0) -> tuple[Tensor, dict[str, float]]:
    """Weighted Smooth-L1 (beta 1, mean) over pixels with ``0 < gt < max_disparity_px``.

    ``d_span_px`` > 0 restricts d's term to the pixels whose truth lies within that many
    pixels of the refinement's centre (the output's ``d_att_peak``): where the attention
    branch is further off, no hypothesis is near the truth and d's gradient only pushes
    the refinement towards the edge of its span. d's loss and EPE parts are then over
    those pixels, and ``d_span_share`` is their share of the valid pixels.

    Returns the loss and, per output, its unweighted loss and EPE on those pixels.
    """
    valid = (gt > 0) & (gt < max_disparity_px)
    total = gt.new_zeros(())
    parts: dict[str, float] = {}
    for name, weight in weights.items():
        pred = getattr(output, name, None)
        if pred is None:
            raise InputError(f'the network gave no {name!r} in this stage')
        if name == 'attention_logits':
            ce = attention_cross_entropy(pred, gt, max_disparity_px)
            total = total + weight * ce
            parts['loss_attention_ce'] = float(ce.detach())
            continue
        pred = pred.float()
        mask = valid
        if name == 'd' and d_span_px > 0:
            centre = getattr(output, 'd_att_peak', None)
            if centre is None:
                raise InputError('--d-loss-span needs the refinement centre (d_att_peak) in '
                                 'the train output')
            mask = valid & ((gt - centre.detach().float()).abs() <= d_span_px)
            parts['d_span_share'] = float(mask.sum()) / max(int(valid.sum()), 1)
        if not bool(mask.any()):
            total = total + 0.0 * pred.sum()
            continue
        loss = F.smooth_l1_loss(pred[mask], gt[mask], reduction='mean', beta=1.0)
        total = total + weight * loss
        parts[f'loss_{name}'] = float(loss.detach())
        parts[f'epe_{name}'] = float((pred.detach()[mask] - gt[mask]).abs().mean())
    return total, parts


# --------------------------------------------------------------------------------------
# Precision guard


def bf16_volume_is_safe(crop: tuple[int, int]) -> bool:
    """Whether the per-sample 1/2-resolution volume is small enough for CPU bf16 backward."""
    return NUM_HYPOTHESES * (crop[0] // 2) * (crop[1] // 2) <= CPU_BF16_MAX_VOXELS


def probe_bf16_backward(batch: int, crop: tuple[int, int], *, code: str = _PROBE_CODE,
                        timeout_s: float = PROBE_TIMEOUT_S) -> bool:
    """Run one bf16 backward of 3D convolutions at the training shape in a subprocess.

    A crash (e.g. a segmentation fault), an error or a timeout means bf16 is unsafe.
    """
    args = [sys.executable, '-c', code, str(batch), str(crop[0] // 2), str(crop[1] // 2)]
    env = dict(os.environ, OMP_NUM_THREADS='1')
    try:
        done = subprocess.run(args, capture_output=True, timeout=timeout_s, env=env, check=False)
    except (subprocess.TimeoutExpired, OSError):
        return False
    return done.returncode == 0


def resolve_training_precision(precision: str, device: torch.device, *, batch: int,
                               crop: tuple[int, int]) -> str:
    """``'fp32'`` or ``'bf16'`` for training (see the module docstring for the rules)."""
    name = precision.strip().lower()
    if name not in ('auto', 'fp32', 'bf16'):
        raise InputError(f"training precision must be 'auto', 'fp32' or 'bf16', got {precision!r}"
                         ' (fp16 would need loss scaling)')
    if name == 'fp32':
        return 'fp32'
    if device.type == 'cuda':
        if torch.cuda.is_bf16_supported():
            return 'bf16'
        if name == 'bf16':
            raise DeviceError(f'bf16 is not supported by {device}')
        return 'fp32'
    if name == 'auto' and not cpu_has_fast_bf16():
        return 'fp32'
    if name == 'bf16' and not cpu_has_fast_bf16():
        warnings.warn('this CPU has no native bf16 (AMX / AVX512-BF16): bf16 training will be '
                      'far slower than fp32', stacklevel=2)
    if not bf16_volume_is_safe(crop):
        warnings.warn(f'bf16 backward of the {crop[0]}x{crop[1]} crop volume is known to crash '
                      'on CPU: training in fp32', stacklevel=2)
        return 'fp32'
    if not probe_bf16_backward(batch, crop):
        warnings.warn('a bf16 backward probe at the training shape failed: training in fp32',
                      stacklevel=2)
        return 'fp32'
    return 'bf16'


# --------------------------------------------------------------------------------------
# Data

_MEAN = np.asarray(IMAGENET_MEAN, np.float32)
_STD = np.asarray(IMAGENET_STD, np.float32)


def normalise_image(image: NDArray[np.uint8]) -> Tensor:
    """uint8 (H, W, 3) RGB -> normalised float32 (3, H, W), as the official code."""
    x = (image.astype(np.float32) / 255.0 - _MEAN) / _STD
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))


def _colour_jitter(rng: np.random.Generator, image: NDArray[np.float32],
                   params: tuple[float, float, float, float]) -> NDArray[np.float32]:
    brightness, contrast, saturation, gamma = params
    grey = image.mean(axis=2, keepdims=True)
    out = grey + saturation * (image - grey)
    mean = float(out.mean())
    out = mean + contrast * (out - mean)
    out = np.clip(out * brightness, 0.0, 1.0)
    return np.asarray(np.power(out, gamma), dtype=np.float32)


def _jitter_params(rng: np.random.Generator) -> tuple[float, float, float, float]:
    return (float(rng.uniform(0.7, 1.3)), float(rng.uniform(0.7, 1.3)),
            float(rng.uniform(0.5, 1.5)), float(rng.uniform(0.8, 1.25)))


def _perturbed(rng: np.random.Generator, params: tuple[float, float, float, float],
               ) -> tuple[float, float, float, float]:
    """One view's jitter: the shared parameters, each off by up to its spread."""
    return tuple(p * (1.0 + float(rng.uniform(-d, d)))  # type: ignore[return-value]
                 for p, d in zip(params, ASYMMETRIC_JITTER_SPREAD, strict=True))


def augment_pair(rng: np.random.Generator, left: NDArray[np.uint8], right: NDArray[np.uint8],
                 disparity: NDArray[np.float32], crop: tuple[int, int],
                 ) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """Random crop, colour jitter (slightly different per view 20 % of the time), vertical
    flip of both views and right-image occlusion patches. Images come back as float32 in
    [0, 1]."""
    h, w = crop
    y0 = int(rng.integers(0, left.shape[0] - h + 1))
    x0 = int(rng.integers(0, left.shape[1] - w + 1))
    lf = left[y0:y0 + h, x0:x0 + w].astype(np.float32) / 255.0
    rf = right[y0:y0 + h, x0:x0 + w].astype(np.float32) / 255.0
    gt = disparity[y0:y0 + h, x0:x0 + w]
    params = _jitter_params(rng)
    if rng.random() < ASYMMETRIC_JITTER_PROBABILITY:
        lf = _colour_jitter(rng, lf, _perturbed(rng, params))
        rf = _colour_jitter(rng, rf, _perturbed(rng, params))
    else:
        lf = _colour_jitter(rng, lf, params)
        rf = _colour_jitter(rng, rf, params)
    if rng.random() < 0.5:
        lf, rf, gt = lf[::-1], rf[::-1], gt[::-1]
    if rng.random() < 0.5:
        fill = rf.reshape(-1, 3).mean(axis=0)
        rf = rf.copy()
        for _ in range(int(rng.integers(1, 3))):
            ph = int(rng.integers(h // 10, h // 3 + 1))
            pw = int(rng.integers(w // 10, w // 3 + 1))
            py = int(rng.integers(0, h - ph + 1))
            px = int(rng.integers(0, w - pw + 1))
            rf[py:py + ph, px:px + pw] = fill
    return (np.ascontiguousarray(lf), np.ascontiguousarray(rf),
            np.ascontiguousarray(gt, dtype=np.float32))


def micro_batch_range(seed: int, micro_batch: int, ranges: Sequence[int]) -> int:
    """The network maximum disparity of global micro-batch ``micro_batch`` of a run that
    trains at several (``--disparity-ranges``): drawn uniformly, by ``(seed, micro_batch)``."""
    if not ranges:
        raise InputError('no disparity ranges to draw from')
    rng = np.random.default_rng([seed, micro_batch, 2])
    return int(ranges[int(rng.integers(len(ranges)))])


class SyntheticStereoDataset(torch.utils.data.Dataset[tuple[Tensor, Tensor, Tensor, Tensor]]):
    """Training sample ``k``: a scene of seed ``training_seed(seed, k)``, augmented with
    the same seed; (left, right) normalised (3, H, W), the disparity (H, W) and the network
    maximum disparity the sample is trained at (a 0-d int64 tensor).

    Without ``ranges`` that maximum is ``network_max_disparity_px`` and scenes reach
    ``max_disparity_px``. With ``ranges``, sample ``k`` belongs to micro-batch
    ``k // batch_size``, whose maximum :func:`micro_batch_range` draws, and its scene reaches
    the smaller of that maximum and ``max_disparity_px``: the top of every range gets
    ground truth, which a single range whose scenes stop short of it never does.
    """

    def __init__(self, *, seed: int, crop: tuple[int, int], max_disparity_px: float,
                 config: SceneConfig | None = None, network_max_disparity_px: int = 192,
                 ranges: Sequence[int] = (), batch_size: int = 1) -> None:
        self.seed = seed
        self.crop = crop
        self.max_disparity_px = max_disparity_px
        self.config = SceneConfig.training() if config is None else config
        self.network_max_disparity_px = network_max_disparity_px
        self.ranges = tuple(ranges)
        self.batch_size = batch_size

    def sample_range(self, index: int) -> tuple[int, float]:
        """(network maximum disparity, scene maximum disparity) of sample ``index``."""
        if not self.ranges:
            return self.network_max_disparity_px, self.max_disparity_px
        network = micro_batch_range(self.seed, index // self.batch_size, self.ranges)
        return network, min(float(network), self.max_disparity_px)

    def __len__(self) -> int:
        return VALIDATION_SEED_BASE  # effectively endless; the sampler picks indices

    def __getitem__(self, index: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        seed = training_seed(self.seed, index)
        h = self.crop[0] + round(self.crop[0] * CROP_MARGIN)
        w = self.crop[1] + round(self.crop[1] * CROP_MARGIN)
        network_max, scene_max = self.sample_range(index)
        pair = generate_pair(seed, height=h, width=w, max_disparity_px=scene_max,
                             config=self.config)
        rng = np.random.default_rng([seed, 1])
        lf, rf, gt = augment_pair(rng, pair.left, pair.right, pair.disparity, self.crop)
        mean, std = _MEAN, _STD
        left = torch.from_numpy(np.ascontiguousarray(((lf - mean) / std).transpose(2, 0, 1)))
        right = torch.from_numpy(np.ascontiguousarray(((rf - mean) / std).transpose(2, 0, 1)))
        return left, right, torch.from_numpy(gt), torch.tensor(network_max, dtype=torch.int64)


class _IndexStream(torch.utils.data.Sampler[int]):
    """Endless sample indices of one process from a global position: micro-batch ``n`` of
    rank ``r`` takes ``start + (n * world + r) * batch + j``, ``j < batch``."""

    def __init__(self, *, start: int, rank: int, world: int, batch: int) -> None:
        self.start, self.rank, self.world, self.batch = start, rank, world, batch

    def __iter__(self) -> Iterator[int]:
        n = 0
        while True:
            base = self.start + (n * self.world + self.rank) * self.batch
            yield from range(base, base + self.batch)
            n += 1

    def __len__(self) -> int:
        return VALIDATION_SEED_BASE


def _worker_init(_worker_id: int) -> None:
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    # Ctrl-C (and a SIGTERM to the process group, as service managers send) reaches the
    # workers too: only the main process stops, at a step boundary with a checkpoint, and
    # then ends its workers itself.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)


def _loader(cfg: TrainConfig, *, start: int, rank: int, world: int,
            pin: bool) -> Iterator[tuple[Tensor, Tensor, Tensor, Tensor]]:
    dataset = SyntheticStereoDataset(seed=cfg.seed, crop=cfg.crop,
                                     max_disparity_px=cfg.scene_max_disparity_px,
                                     network_max_disparity_px=cfg.max_disparity_px,
                                     ranges=cfg.disparity_ranges, batch_size=cfg.batch_size)
    sampler = _IndexStream(start=start, rank=rank, world=world, batch=cfg.batch_size)
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=cfg.batch_size, sampler=sampler, num_workers=cfg.workers,
        pin_memory=pin, worker_init_fn=_worker_init if cfg.workers else None,
        prefetch_factor=2 if cfg.workers else None, persistent_workers=cfg.workers > 0,
        # Forked workers can inherit OpenCV / OpenMP thread pools mid-use and hang.
        multiprocessing_context='spawn' if cfg.workers else None,
        generator=torch.Generator().manual_seed(cfg.seed))
    return iter(loader)


# --------------------------------------------------------------------------------------
# Checkpoints


def _rng_state() -> dict[str, Any]:
    np_state = cast(tuple[Any, ...], np.random.get_state())
    return {
        'torch': torch.get_rng_state(),
        'cuda': torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        'numpy': [np_state[0], torch.from_numpy(np.asarray(np_state[1], np.int64)),
                  int(np_state[2]), int(np_state[3]), float(np_state[4])],
        'python': random.getstate(),
    }


def _set_rng_state(state: Mapping[str, Any]) -> None:
    torch.set_rng_state(state['torch'])
    if state['cuda'] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(list(state['cuda']))
    kind, keys, pos, has_gauss, cached = state['numpy']
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    version, internal, gauss = state['python']
    random.setstate((version, tuple(internal), gauss))


def _atomic_save(obj: Any, path: Path) -> None:
    tmp = path.with_name(path.name + '.tmp')
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path) -> dict[str, Any]:
    """A training checkpoint (plain types and tensors only: ``weights_only=True``)."""
    try:
        state: dict[str, Any] = torch.load(path, map_location='cpu', weights_only=True)
    except Exception as exc:
        raise InputError(f'{path}: not a readable training checkpoint ({exc})') from None
    if state.get('format') != CHECKPOINT_FORMAT:
        raise InputError(f'{path}: unknown checkpoint format {state.get("format")!r}')
    return state


# --------------------------------------------------------------------------------------
# Validation


def _unwrap(model: nn.Module) -> nn.Module:
    inner = getattr(model, 'module', model)
    assert isinstance(inner, nn.Module)
    return inner


def _stage_flags(net: nn.Module) -> tuple[bool, bool]:
    stereo = cast(StereoNetwork, net)
    return bool(stereo.attention_only), bool(stereo.freeze_attention)


def _set_stage_flags(net: nn.Module, flags: tuple[bool, bool]) -> None:
    """Set the network's ``attention_only`` / ``freeze_attention`` training-stage flags."""
    stereo = cast(StereoNetwork, net)
    stereo.attention_only, stereo.freeze_attention = flags


@torch.no_grad()
def validate(model: nn.Module, pairs: Sequence[Any], *, device: torch.device,
             autocast: Callable[[], contextlib.AbstractContextManager[Any]], stage: str,
             max_disparity_px: int) -> dict[str, float]:
    """Metrics of d and d_att over the validation pairs, with running BN statistics.

    d_att is scored as inference uses it: ``d_att_peak`` where the network gives one
    (ACVNet-Fast's hypotheses' centre), otherwise the soft-argmin ``d_att`` the loss trains.

    The network is put in eval mode and only its own ``training`` flag is raised, so its
    heads return every prediction while every BatchNorm uses its running statistics.
    """
    net = _unwrap(model)
    was_training = net.training
    flags = _stage_flags(net)
    net.eval()
    net.training = True
    _set_stage_flags(net, (stage == 'attention', False))
    preds: dict[str, list[NDArray[np.float32]]] = {'d': [], 'd_att': []}
    gts: list[NDArray[np.float32]] = []
    try:
        for pair in pairs:
            left = normalise_image(pair.left)[None].to(device)
            right = normalise_image(pair.right)[None].to(device)
            with autocast():
                out = net(left, right, max_disparity_px=max_disparity_px)
            for name, collected in preds.items():
                value = getattr(out, 'd_att_peak', None) if name == 'd_att' else None
                if value is None:
                    value = getattr(out, name, None)
                if value is not None:
                    collected.append(value[0].float().cpu().numpy())
            gts.append(pair.disparity)
    finally:
        _set_stage_flags(net, flags)  # first: train() keeps a frozen part in eval mode
        net.train(was_training)
    gt = np.stack(gts)
    figures: dict[str, float] = {}
    if preds['d']:
        for key, value in disparity_metrics(np.stack(preds['d']), gt).items():
            figures[f'val_{key}'] = value
    if preds['d_att']:
        for key, value in disparity_metrics(np.stack(preds['d_att']), gt).items():
            figures[f'val_{key}_att'] = value
    return figures


# --------------------------------------------------------------------------------------
# The run


class _Logger:
    """The CSV log; on resume, rows after the checkpoint's step are dropped."""

    def __init__(self, path: Path, *, resume_step: int | None) -> None:
        self.path = path
        rows: list[dict[str, str]] = []
        if resume_step is not None and path.exists():
            with path.open(newline='') as fh:
                rows = [r for r in csv.DictReader(fh) if int(r['step']) <= resume_step]
        with path.open('w', newline='') as fh:
            writer = csv.DictWriter(fh, LOG_COLUMNS)
            writer.writeheader()
            writer.writerows(rows)

    def write(self, row: Mapping[str, Any]) -> None:
        with self.path.open('a', newline='') as fh:
            out = {k: (f'{v:.6g}' if isinstance(v, float) else v) for k, v in row.items()}
            csv.DictWriter(fh, LOG_COLUMNS).writerow(out)


class _Stopper:
    """Turns SIGINT / SIGTERM into a stop request at the next step boundary."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, _frame: FrameType | None) -> None:
        self.requested = True

    def __enter__(self) -> _Stopper:
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(ValueError):  # not the main thread
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *_exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


@dataclass
class TrainResult:
    """Where a call of :func:`train` ended."""

    step: int
    samples: int
    finished: bool
    best: dict[str, Any]
    precision: str
    last_validation: dict[str, float]
    best_attention: dict[str, Any] = field(default_factory=lambda: {'step': -1})


class Lineage(NamedTuple):
    """What the weights a run started from had behind them (zeros without init weights)."""

    iterations: int = 0
    samples: int = 0
    version: str | None = None


def lineage_of(metadata: Any) -> Lineage:
    """The lineage of ``--init-weights`` from their :class:`~acv_core.weights.WeightsMetadata`
    (or None): its ``total_iterations`` / ``total_samples`` where written, else its own
    ``iterations`` / ``samples``."""
    if metadata is None:
        return Lineage()
    extra = metadata.extra

    def count(*keys: str) -> int:
        for key in keys:
            value = extra.get(key, '')
            if value.isdigit():
                return int(value)
        return 0

    return Lineage(count('total_iterations', 'iterations'), count('total_samples', 'samples'),
                   metadata.version)


def _metadata(cfg: TrainConfig, *, step: int, samples: int, stage: str,
              figures: Mapping[str, float], precision: str,
              lineage: Lineage) -> Any:
    from acv_core.weights import DISPARITY_RANGES_KEY, WeightsMetadata

    recipe = {
        'stages': ','.join(f'{s.kind}={s.steps}' for s in cfg.stages),
        'batch': f'{cfg.batch_size}x{cfg.accumulate} per process', 'crop': cfg.crop,
        'lr': cfg.lr, 'warmup_steps': cfg.warmup_steps, 'optimizer': 'Adam(0.9, 0.999)',
        'lr_decay_stages': list(cfg.decay_stages),
        'lr_halvings_at_stage_fraction': [round(m, 4) for m in LR_MILESTONES],
        'loss': ('SmoothL1 on disparities' + (', two-hot cross-entropy on attention_logits'
                                              if cfg.attention_ce > 0 else '')
                 + ', weights ') + json.dumps(
            {k: stage_loss_weights(cfg.variant, k, cfg.attention_ce) for k in STAGE_KINDS}),
        'precision': precision, 'seed': cfg.seed,
        'scene_max_disparity_px': cfg.scene_max_disparity_px,
        'disparity_ranges': list(cfg.network_ranges),
        'best_metric': cfg.best_metric, 'ema_decay': cfg.ema_decay,
        'init_weights': None if cfg.init_weights is None else Path(cfg.init_weights).name,
    }
    if cfg.d_loss_span > 0:
        recipe['d_loss_span_px'] = cfg.d_loss_span
    if cfg.frozen_batchnorm:
        recipe['batchnorm'] = 'running statistics, frozen'
    extra = {
        'recipe': json.dumps(recipe),
        'iterations': str(step),
        'samples': str(samples),
        'total_iterations': str(lineage.iterations + step),
        'total_samples': str(lineage.samples + samples),
        'stage': stage,
        'validation_set': (f'acv_core.synthetic.validation_set({cfg.val_pairs}, '
                           f'height={cfg.val_size[0]}, width={cfg.val_size[1]}, '
                           f'max_disparity_px={cfg.max_disparity_px})'),
        'acv_core_version': __version__,
        # The ranges the network learnt to run at (acv_core.session runs it at one of them).
        DISPARITY_RANGES_KEY: ','.join(map(str, cfg.network_ranges)),
    }
    if lineage.version is not None:
        extra['init_version'] = lineage.version
    extra.update({k: f'{v:.4f}' for k, v in figures.items()})
    return WeightsMetadata(
        variant=cfg.variant, max_disparity_px=cfg.max_disparity_px,
        training_data='synthetic layered 2.5D scenes (acv_core.synthetic, SceneConfig.training)',
        version=f'synthetic-step{lineage.iterations + step}', extra=extra)


def _now() -> str:
    return time.strftime('%Y-%m-%dT%H:%M:%S')


def _distributed() -> tuple[int, int, int]:
    world = int(os.environ.get('WORLD_SIZE', '1'))
    rank = int(os.environ.get('RANK', '0'))
    local = int(os.environ.get('LOCAL_RANK', '0'))
    return rank, world, local


def train(cfg: TrainConfig, *, model: nn.Module | None = None) -> TrainResult:
    """Train (or resume) the run in ``cfg.run_dir``; see the module docstring."""
    cfg.validate()
    rank, world, local_rank = _distributed()
    device = resolve_device(cfg.device)
    if world > 1 and not dist.is_initialized():
        if device.type == 'cuda':
            device = torch.device('cuda', local_rank)
            torch.cuda.set_device(device)
        dist.init_process_group(backend='nccl' if device.type == 'cuda' else 'gloo')
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    if device.type == 'cuda':
        torch.backends.cudnn.benchmark = True
    precision = resolve_training_precision(cfg.precision, device, batch=cfg.batch_size,
                                           crop=cfg.crop)
    run_dir = Path(cfg.run_dir)
    main = rank == 0
    if main:
        run_dir.mkdir(parents=True, exist_ok=True)

    if model is None:
        from acv_core.models import build_model

        torch.manual_seed(cfg.seed)  # the same initial weights for the same seed
        model = build_model(cfg.variant, max_disparity_px=cfg.max_disparity_px)
    ckpt_path = run_dir / CHECKPOINT_NAME
    lineage = Lineage()
    if cfg.init_weights is not None and not ckpt_path.exists():
        from acv_core.weights import (
            has_full_refinement,
            load_state_dict_strict,
            load_weights,
            without_full_refinement,
        )

        init_state, init_meta = load_weights(cfg.init_weights, variant=cfg.variant)
        if has_full_refinement(init_state) and main:
            # Trained on this network's output, it would not fit what training makes of it.
            print(f'{cfg.init_weights}: its full-resolution refinement is left out; train a '
                  'new one for the result with acv-stereo train-refinement', file=sys.stderr)
        load_state_dict_strict(model, without_full_refinement(init_state),
                               source=cfg.init_weights)
        lineage = lineage_of(init_meta)
    model.to(device)
    # An exponential moving average of the weights (parameters and BatchNorm statistics)
    # smooths the step-to-step noise of small batches; when on, it is what validation scores
    # and best.safetensors holds. It never feeds back into training, so it may be switched
    # on or off when a run resumes (it then starts from the weights of that moment).
    ema = None
    if cfg.ema_decay > 0 and main:
        average = get_ema_multi_avg_fn(cfg.ema_decay)  # type: ignore[no-untyped-call]
        ema = AveragedModel(model, multi_avg_fn=average, use_buffers=True)
    step = samples = 0
    optimizer_stage = -1
    optimizer_state: Any = None
    best: dict[str, Any] = {'step': -1}
    best_attention: dict[str, Any] = {'step': -1}
    resumed = ckpt_path.exists()
    if resumed:
        state = load_checkpoint(ckpt_path)
        diff = cfg.differs_from(state['config'])
        if diff:
            raise InputError(f'{ckpt_path}: the run there differs in {", ".join(diff)}; '
                             'use another --run-dir or the same settings')
        model.load_state_dict(state['model'])
        step, samples = int(state['step']), int(state['samples'])
        optimizer_stage, optimizer_state = int(state['optimizer_stage']), state['optimizer']
        best = dict(state['best'])
        best_attention = dict(state.get('best_attention', best_attention))  # older: none
        _set_rng_state(state['rng'])
        if ema is not None and state.get('ema') is not None:
            ema.load_state_dict(state['ema'])
        if 'lineage' in state:
            lineage = Lineage(*state['lineage'])
        elif cfg.init_weights is not None and Path(cfg.init_weights).is_file():
            from acv_core.weights import load_weights  # a checkpoint from before lineages

            lineage = lineage_of(load_weights(cfg.init_weights, variant=cfg.variant)[1])
    logger = _Logger(run_dir / LOG_NAME, resume_step=step if resumed else None) if main else None
    def autocast() -> contextlib.AbstractContextManager[Any]:
        if precision == 'bf16':
            return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()
    val_pairs = (validation_set(cfg.val_pairs, height=cfg.val_size[0], width=cfg.val_size[1],
                                max_disparity_px=float(cfg.max_disparity_px))
                 if main and cfg.val_pairs else [])
    total = cfg.total_steps()
    data = _loader(cfg, start=samples, rank=rank, world=world, pin=device.type == 'cuda')
    per_step = cfg.batch_size * cfg.accumulate * world

    progress = None
    if main and cfg.progress:
        from tqdm import tqdm

        progress = tqdm(total=total, initial=step, unit='step', dynamic_ncols=True,
                        mininterval=1.0 if sys.stderr.isatty() else 60.0, file=sys.stderr)
    net: nn.Module = model
    optimizer: torch.optim.Optimizer | None = None
    current_stage = -1
    last_ckpt = time.monotonic()
    started = time.monotonic()
    window: list[dict[str, float]] = []
    window_start = time.monotonic()
    last_val: dict[str, float] = {}

    def save() -> None:
        if not main or optimizer is None:
            return
        _atomic_save({
            'format': CHECKPOINT_FORMAT, 'config': cfg.identity(), 'step': step,
            'samples': samples, 'optimizer_stage': current_stage,
            'model': _unwrap(net).state_dict(), 'optimizer': optimizer.state_dict(),
            'best': best, 'best_attention': best_attention, 'rng': _rng_state(),
            'lineage': list(lineage),
            'ema': None if ema is None else ema.state_dict(),
        }, ckpt_path)

    def run_validation(kind: str) -> None:
        nonlocal best, best_attention, last_val
        if not main or not val_pairs:
            return
        scored = _unwrap(net) if ema is None else ema.module
        figures = validate(scored, val_pairs, device=device, autocast=autocast, stage=kind,
                           max_disparity_px=cfg.max_disparity_px)
        last_val = figures
        assert logger is not None
        logger.write({'time': _now(), 'step': step, 'stage': kind, **figures})
        # The criterion may change when a run resumes: compare on the figure it names,
        # which every best entry holds. An attention stage trains d_att alone and is judged
        # on it, into its own file.
        attention = kind == 'attention'
        key = f'val_{cfg.best_metric}' + ('_att' if attention else '')
        value = figures.get(key)
        previous = best_attention if attention else best
        if value is not None and value < previous.get(key, math.inf):
            entry = {'step': step, **{k: float(v) for k, v in figures.items()}}
            if attention:
                best_attention = entry
            else:
                best = entry
            from acv_core.weights import save_weights

            name = BEST_ATTENTION_WEIGHTS_NAME if attention else BEST_WEIGHTS_NAME
            save_weights(run_dir / name, scored,
                         _metadata(cfg, step=step, samples=samples, stage=kind,
                                   figures=figures, precision=precision, lineage=lineage))
        if progress is not None:
            progress.write(f'step {step} [{kind}] validation: ' + ', '.join(
                f'{k}={v:.3f}' for k, v in figures.items()))

    stopped = False
    with _Stopper() as stopper:
        while step < total:
            stage_index, _ = stage_at(cfg.stages, step)
            kind = cfg.stages[stage_index].kind
            if stage_index != current_stage:
                inner = _unwrap(net)
                _set_stage_flags(inner, STAGE_FLAGS[kind])
                cast(StereoNetwork, inner).frozen_batchnorm = cfg.frozen_batchnorm
                inner.train()
                net = inner
                if world > 1:
                    net = nn.parallel.DistributedDataParallel(
                        inner, device_ids=[device.index] if device.type == 'cuda' else None,
                        find_unused_parameters=True)
                optimizer = torch.optim.Adam(inner.parameters(), lr=cfg.lr, betas=ADAM_BETAS)
                if optimizer_stage == stage_index and optimizer_state is not None:
                    optimizer.load_state_dict(optimizer_state)
                optimizer_state = None
                current_stage = stage_index
                weights = stage_loss_weights(cfg.variant, kind, cfg.attention_ce)
            assert optimizer is not None
            lr = learning_rate(cfg.stages, step, cfg.lr, cfg.warmup_steps, cfg.decay_stages)
            for group in optimizer.param_groups:
                group['lr'] = lr
            optimizer.zero_grad(set_to_none=True)
            parts_sum: dict[str, float] = {}
            loss_sum = 0.0
            for micro in range(cfg.accumulate):
                left, right, gt, ranges = next(data)
                max_disp = int(ranges[0])
                if bool((ranges != max_disp).any()):  # a sampler / dataset mismatch
                    raise RuntimeError(f'a micro-batch mixes disparity ranges {ranges.tolist()}')
                left, right, gt = (t.to(device, non_blocking=True) for t in (left, right, gt))
                sync = (net.no_sync() if isinstance(net, nn.parallel.DistributedDataParallel)
                        and micro < cfg.accumulate - 1 else contextlib.nullcontext())
                with sync:
                    with autocast():
                        out = net(left, right, max_disparity_px=max_disp)
                    loss, parts = stereo_loss(out, gt, weights, max_disp,
                                              d_span_px=cfg.d_loss_span)
                    loss.div(cfg.accumulate).backward()  # type: ignore[no-untyped-call]
                loss_sum += float(loss.detach()) / cfg.accumulate
                for key, value in parts.items():
                    parts_sum[key] = parts_sum.get(key, 0.0) + value / cfg.accumulate
            optimizer.step()
            if ema is not None:
                ema.update_parameters(_unwrap(net))
            step += 1
            samples += per_step
            window.append({'loss': loss_sum, **parts_sum})
            if progress is not None:
                progress.update(1)
                progress.set_postfix(stage=kind, loss=f'{loss_sum:.3f}', lr=f'{lr:.2g}',
                                     refresh=False)
            if main and (step % cfg.log_every == 0 or step == total):
                assert logger is not None
                now = time.monotonic()
                mean = {k: sum(w.get(k, 0.0) for w in window) / len(window)
                        for k in window[-1]}
                logger.write({
                    'time': _now(), 'step': step, 'stage': kind, 'lr': lr,
                    'loss': mean['loss'], 'loss_d_att': mean.get('loss_d_att', ''),
                    'loss_d': mean.get('loss_d', ''),
                    'loss_attention_ce': mean.get('loss_attention_ce', ''),
                    'train_epe_att': mean.get('epe_d_att', ''),
                    'train_epe': mean.get('epe_d', ''),
                    'train_d_span_share': mean.get('d_span_share', ''),
                    'sec_per_step': (now - window_start) / len(window),
                })
                window, window_start = [], now
            if step % cfg.validate_every == 0 or step == total:
                run_validation(kind)
            stop = stopper.requested
            if cfg.stop_at_step is not None and step >= cfg.stop_at_step:
                stop = True
            if cfg.time_limit_minutes is not None and (
                    time.monotonic() - started) / 60.0 >= cfg.time_limit_minutes:
                stop = True
            if world > 1:
                flag = torch.tensor([1.0 if stop else 0.0], device=device)
                dist.all_reduce(flag)
                stop = bool(flag.item() > 0)
            stage_done = stage_at(cfg.stages, step)[0] != stage_index
            if stop or stage_done or step == total or (
                    time.monotonic() - last_ckpt) / 60.0 >= cfg.checkpoint_minutes:
                save()
                last_ckpt = time.monotonic()
            if stop:
                stopped = True
                break
    if progress is not None:
        progress.close()
    if world > 1:
        dist.barrier()
    del data
    return TrainResult(step=step, samples=samples, finished=not stopped and step >= total,
                       best=best, precision=precision, last_validation=last_val,
                       best_attention=best_attention)


# --------------------------------------------------------------------------------------
# Command line


def configure_parser(parser: argparse.ArgumentParser) -> None:
    d = TrainConfig(run_dir='')
    parser.add_argument('--run-dir', type=Path, required=True,
                        help='run directory: checkpoint (resumed if present), log, best weights')
    parser.add_argument('--model', dest='variant', choices=('acvnet_fast', 'acvnet'),
                        default=d.variant, help='network variant (default: %(default)s)')
    parser.add_argument('--max-disparity', type=int, default=d.max_disparity_px, metavar='PX',
                        help='network max disparity (default: %(default)s)')
    parser.add_argument('--scene-max-disparity', type=float, default=None, metavar='PX',
                        help='largest disparity of the training scenes (default: --max-disparity)')
    parser.add_argument('--disparity-ranges', type=parse_disparity_ranges, default=(),
                        metavar='PX,PX,...',
                        help='train at several network max disparities, one drawn per '
                             'micro-batch, each with scenes up to it (capped by '
                             '--scene-max-disparity), e.g. 64,128,192; validation stays at '
                             '--max-disparity (default: --max-disparity only)')
    parser.add_argument('--stages', type=parse_stages,
                        default=','.join(f'{s.kind}={s.steps}' for s in d.stages),
                        help='KIND=STEPS,... with KIND in attention, refine, joint '
                             '(default: %(default)s)')
    parser.add_argument('--batch-size', type=int, default=d.batch_size,
                        help='samples per micro-batch and process (default: %(default)s)')
    parser.add_argument('--accumulate', type=int, default=d.accumulate,
                        help='micro-batches per optimizer step (default: %(default)s)')
    parser.add_argument('--crop', type=parse_size, default='x'.join(map(str, d.crop)),
                        help='training crop HxW, multiples of 32 (default: %(default)s)')
    parser.add_argument('--lr', type=float, default=d.lr, help='peak learning rate')
    parser.add_argument('--warmup-steps', type=int, default=d.warmup_steps,
                        help='linear warm-up steps at the start of each stage')
    parser.add_argument('--decay-stages', default=','.join(d.decay_stages),
                        help="stage kinds that get the paper's learning-rate halvings; short "
                             'stages keep a constant rate (default: %(default)s)')
    parser.add_argument('--seed', type=int, default=d.seed, help='data and init seed')
    parser.add_argument('--init-weights', default=None, metavar='PATH',
                        help='start a new run from these weights (.safetensors or a '
                             'checkpoint) instead of a random initialisation; ignored when '
                             'the run resumes')
    parser.add_argument('--workers', type=int, default=d.workers,
                        help='DataLoader worker processes generating scenes (default: 1)')
    parser.add_argument('--device', default=d.device, help="'auto', 'cpu', 'cuda' or 'cuda:N'")
    parser.add_argument('--precision', choices=('auto', 'fp32', 'bf16'), default=d.precision,
                        help='autocast precision (auto: bf16 on CUDA and where safe on CPU)')
    parser.add_argument('--threads', type=int, default=None, help='torch CPU threads')
    parser.add_argument('--checkpoint-minutes', type=float, default=d.checkpoint_minutes,
                        help='checkpoint interval (default: %(default)s)')
    parser.add_argument('--validate-every', type=int, default=d.validate_every,
                        help='steps between validations (default: %(default)s)')
    parser.add_argument('--best-metric', choices=BEST_METRICS, default=d.best_metric,
                        help='validation figure of d that picks best.safetensors, lower is '
                             'better; may change when a run resumes (default: %(default)s)')
    parser.add_argument('--ema', type=float, default=d.ema_decay, metavar='DECAY',
                        help='validate and keep as best an exponential moving average of the '
                             'weights with this decay per step, e.g. 0.99; 0 = off; may change '
                             'when a run resumes (default: %(default)s)')
    parser.add_argument('--attention-ce', type=float, default=d.attention_ce, metavar='WEIGHT',
                        help='add a two-hot cross-entropy on the attention distribution with '
                             'this weight in the stages that train it (acvnet_fast; not in the '
                             'paper; 0 = off; may change when a run resumes) '
                             '(default: %(default)s)')
    parser.add_argument('--d-loss-span', type=float, default=d.d_loss_span, metavar='PX',
                        help="train d only where the truth lies within PX input pixels of the "
                             "refinement's centre, which its hypotheses span +-5 px about "
                             '(acvnet_fast; not in the paper; 0 = every pixel; may change when '
                             'a run resumes) (default: %(default)s)')
    parser.add_argument('--frozen-batchnorm', action='store_true',
                        help='every BatchNorm normalises with its running statistics and keeps '
                             'them (fine-tuning trained weights; may change when a run resumes)')
    parser.add_argument('--val-pairs', type=int, default=d.val_pairs,
                        help='held-out synthetic validation pairs (default: %(default)s)')
    parser.add_argument('--val-size', type=parse_size, default='x'.join(map(str, d.val_size)),
                        help='validation image size HxW (default: %(default)s)')
    parser.add_argument('--log-every', type=int, default=d.log_every,
                        help='steps per CSV log row (default: %(default)s)')
    parser.add_argument('--stop-at-step', type=int, default=None,
                        help='checkpoint and stop once this global step is reached')
    parser.add_argument('--time-limit', type=float, default=None, metavar='MINUTES',
                        help='checkpoint and stop after this many minutes')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')
    parser.add_argument('--export-best', type=Path, default=None, metavar='PATH',
                        help="do not train: copy the run's best weights (with metadata) to PATH")
    parser.add_argument('--export-ranges', type=parse_disparity_ranges, default=None,
                        metavar='PX,PX,...',
                        help='with --export-best: declare only these of the trained disparity '
                             'ranges in the exported weights (the session runs the network at '
                             'the smallest declared range covering a request)')
    parser.add_argument('--attention', action='store_true',
                        help='with --export-best: the best d_att of the attention-only stages '
                             f'({BEST_ATTENTION_WEIGHTS_NAME}) instead')


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    crop = args.crop if isinstance(args.crop, tuple) else parse_size(args.crop)
    val_size = args.val_size if isinstance(args.val_size, tuple) else parse_size(args.val_size)
    stages = args.stages if isinstance(args.stages, tuple) else parse_stages(args.stages)
    scene_max = (float(args.max_disparity) if args.scene_max_disparity is None
                 else float(args.scene_max_disparity))
    return TrainConfig(
        run_dir=str(args.run_dir), variant=args.variant, max_disparity_px=args.max_disparity,
        scene_max_disparity_px=scene_max, disparity_ranges=tuple(args.disparity_ranges),
        stages=stages, batch_size=args.batch_size,
        accumulate=args.accumulate, crop=crop, lr=args.lr, warmup_steps=args.warmup_steps,
        decay_stages=tuple(k.strip() for k in str(args.decay_stages).split(',') if k.strip()),
        seed=args.seed, init_weights=args.init_weights, workers=args.workers,
        device=args.device, precision=args.precision,
        threads=args.threads, checkpoint_minutes=args.checkpoint_minutes,
        validate_every=args.validate_every, val_pairs=args.val_pairs, val_size=val_size,
        best_metric=args.best_metric, ema_decay=args.ema, attention_ce=args.attention_ce,
        d_loss_span=args.d_loss_span,
        frozen_batchnorm=args.frozen_batchnorm, log_every=args.log_every,
        stop_at_step=args.stop_at_step,
        time_limit_minutes=args.time_limit, progress=not args.no_progress)


def export_best(run_dir: Path, target: Path, *, attention: bool = False,
                ranges: Sequence[int] | None = None) -> dict[str, str]:
    """Copy the run's ``best.safetensors`` (``best_attention.safetensors`` with
    ``attention``) to ``target``; returns its metadata extras.

    ``ranges`` (a subset of the ranges the weights were trained at) replaces their
    ``disparity_ranges``, the ranges the inference session may run them at: declare only
    those whose results were checked (the recipe keeps what training used).
    """
    from acv_core.weights import DISPARITY_RANGES_KEY, load_weights, save_weights

    source = run_dir / (BEST_ATTENTION_WEIGHTS_NAME if attention else BEST_WEIGHTS_NAME)
    if not source.is_file():
        stage = 'an attention' if attention else 'a refine or joint'
        raise InputError(f'{source}: no best weights yet (they appear after the first '
                         f'validation of {stage} stage)')
    state, metadata = load_weights(source, variant=_read_variant(source))
    target.parent.mkdir(parents=True, exist_ok=True)
    if ranges is None:
        tmp = target.with_name(target.name + '.tmp')
        shutil.copyfile(source, tmp)
        os.replace(tmp, target)
        return {} if metadata is None else dict(metadata.extra)
    if metadata is None:
        raise InputError(f'{source}: no metadata to set the disparity ranges in')
    trained = metadata.disparity_ranges
    if not ranges or not set(ranges) <= set(trained):
        raise InputError(f'--export-ranges: expected some of the ranges the weights were '
                         f'trained at ({",".join(map(str, trained))}), got '
                         f'{",".join(map(str, ranges)) or "none"}')
    extra = {**metadata.extra, DISPARITY_RANGES_KEY: ','.join(map(str, sorted(ranges)))}
    save_weights(target, state, dataclasses.replace(metadata, extra=extra))
    return extra


def _read_variant(path: Path) -> str:
    from safetensors import safe_open

    with safe_open(str(path), framework='pt') as fh:
        meta = fh.metadata() or {}
    return str(meta.get('acv.variant', 'acvnet_fast'))


def _summary(cfg: TrainConfig, result: TrainResult) -> str:
    """The line a training command ends with."""
    state = 'finished' if result.finished else 'stopped (resume with the same command)'
    parts = [f'{state} at step {result.step}/{cfg.total_steps()} ({result.samples} samples, '
             f'{result.precision})']
    for label, best, suffix in (('best val', result.best, ''),
                                ('best d_att', result.best_attention, '_att')):
        value = best.get(f'val_{cfg.best_metric}{suffix}')
        if best['step'] >= 0 and value is not None:
            parts.append(f'{label} {cfg.best_metric} {value:.3f} at step {best["step"]}')
    if result.best['step'] < 0:
        parts.append('no best d yet')
    return '; '.join([*parts, f'run dir {cfg.run_dir}'])


def run(args: argparse.Namespace) -> int:
    if args.export_best is not None:
        extra = export_best(Path(args.run_dir), Path(args.export_best),
                            attention=args.attention, ranges=args.export_ranges)
        print(f'wrote {args.export_best} (step {extra.get("iterations", "?")}, val EPE '
              f'{extra.get("val_epe", "-")}, bad-3 {extra.get("val_bad3", "-")} %, val EPE '
              f'd_att {extra.get("val_epe_att", "?")}, bad-3 d_att '
              f'{extra.get("val_bad3_att", "?")} %)')
        return 0
    if args.attention or args.export_ranges is not None:
        raise InputError(f'{"--attention" if args.attention else "--export-ranges"} goes with '
                         '--export-best')
    cfg = config_from_args(args)
    result = train(cfg)
    if _distributed()[0] == 0:
        print(_summary(cfg, result))
    return 0
