"""Training configuration: :class:`TrainConfig`, the stages and the learning-rate schedule.

The recipe is described in :mod:`acv_core.training.loop`.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

from acv_core.errors import InputError

__all__ = [
    'CHECKPOINT_NAME',
    'STAGE_KINDS',
    'Stage',
    'TrainConfig',
    'changed_fields',
    'learning_rate',
    'parse_stages',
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
#: Real-image augmentation (:func:`acv_core.training.data.augment_real`): the range of the
#: random scale (images resized, disparities scaled with them) ...
REAL_SCALE_RANGE = (0.8, 1.25)
#: ... the random crops tried per sample and the share of pixels with ground truth a crop
#: should hold (at most half the image's own share; the best of the tries otherwise) ...
REAL_CROP_TRIES = 10
REAL_MIN_VALID_SHARE = 0.1
#: ... the share of samples whose views get different colour jitter ...
REAL_ASYMMETRIC_PROBABILITY = 0.5
#: ... the share with the right view shifted vertically by up to this many pixels (the
#: residual misalignment of imperfect rectification; the ground truth is unchanged) ...
REAL_VERTICAL_SHIFT_PROBABILITY = 0.5
REAL_VERTICAL_SHIFT_PX = 1.0
#: ... the share with Gaussian sensor noise, of a standard deviation up to this (of 1.0),
#: drawn for each view ...
REAL_NOISE_PROBABILITY = 0.5
REAL_NOISE_MAX = 0.02
#: ... and the share of colour pairs turned grey (replicated to 3 channels, as grey cameras'
#: images are).
REAL_GREY_PROBABILITY = 0.2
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
    'data',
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
    #: Training sources (:mod:`acv_core.datasets.sources` text forms, canonical); empty =
    #: synthetic scenes only, as before sources existed.
    data: tuple[str, ...] = ()
    init_weights: str | None = None
    workers: int = 1
    device: str = 'auto'
    precision: str = 'auto'
    threads: int | None = None
    checkpoint_minutes: float = 5.0
    validate_every: int = 100
    val_pairs: int = 16
    val_size: tuple[int, int] = (256, 512)
    #: Validate on this dataset source (e.g. ``kitti2012-val=DIR``) instead of synthetic-val.
    val_data: str | None = None
    #: With ``val_data``: score a bottom-centre crop of this size (HxW) of each pair (the
    #: whole pair where smaller); None = whole pairs.
    val_crop: tuple[int, int] | None = None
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
        from acv_core.datasets.sources import parse_source

        for text in self.data:
            parse_source(text)
        if self.val_data is not None and parse_source(self.val_data).kind == 'synthetic':
            raise InputError('val-data: the synthetic validation set is the default '
                             '(--val-pairs, --val-size); name a dataset folder')
        sizes = [('crop', self.crop), ('val-size', self.val_size)]
        if self.val_crop is not None:
            sizes.append(('val-crop', self.val_crop))
        for name, (h, w) in sizes:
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
        from acv_core.nets.builder import round_max_disparity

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
