"""Checkpoints and weights of a training run: the exact-resume checkpoint (model, optimiser,
schedule and data position, RNG states; loaded with ``weights_only=True``), the weights'
lineage and metadata, and the export of a run's best weights.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import random
import shutil
import signal
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any, NamedTuple, cast

import numpy as np
import torch

from acv_core import __version__
from acv_core.errors import InputError
from acv_core.training.config import (
    BEST_ATTENTION_WEIGHTS_NAME,
    BEST_WEIGHTS_NAME,
    CHECKPOINT_FORMAT,
    LR_MILESTONES,
    STAGE_KINDS,
    TrainConfig,
)
from acv_core.training.losses import stage_loss_weights

__all__ = [
    'Lineage',
    'StopSignals',
    'atomic_save',
    'attach_full_refinement',
    'distributed_env',
    'lineage_of',
    'rng_state',
    'run_metadata',
    'set_rng_state',
    'timestamp',
]

# --------------------------------------------------------------------------------------
# Checkpoints


def rng_state() -> dict[str, Any]:
    np_state = cast(tuple[Any, ...], np.random.get_state())
    return {
        'torch': torch.get_rng_state(),
        'cuda': torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        'numpy': [np_state[0], torch.from_numpy(np.asarray(np_state[1], np.int64)),
                  int(np_state[2]), int(np_state[3]), float(np_state[4])],
        'python': random.getstate(),
    }


def set_rng_state(state: Mapping[str, Any]) -> None:
    torch.set_rng_state(state['torch'])
    if state['cuda'] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(list(state['cuda']))
    kind, keys, pos, has_gauss, cached = state['numpy']
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    version, internal, gauss = state['python']
    random.setstate((version, tuple(internal), gauss))


def atomic_save(obj: Any, path: Path) -> None:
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
    training_data: str | None = None


def lineage_of(metadata: Any) -> Lineage:
    """The lineage of ``--init-weights`` from their
    :class:`~acv_core.inference.weights.WeightsMetadata`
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
                   metadata.version, getattr(metadata, 'training_data', None) or None)


def run_metadata(cfg: TrainConfig, *, step: int, samples: int, stage: str,
              figures: Mapping[str, float], precision: str,
              lineage: Lineage) -> Any:
    from acv_core.inference.weights import DISPARITY_RANGES_KEY, WeightsMetadata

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
        'validation_set': (f'acv_core.datasets.synthetic.validation_set({cfg.val_pairs}, '
                           f'height={cfg.val_size[0]}, width={cfg.val_size[1]}, '
                           f'max_disparity_px={cfg.max_disparity_px})'
                           if cfg.val_data is None else
                           f'{_source_label(cfg.val_data)}'
                           + ('' if cfg.val_crop is None else
                              f', bottom-centre {cfg.val_crop[0]}x{cfg.val_crop[1]} crops')),
        'acv_core_version': __version__,
        # The ranges the network learnt to run at (acv_core.inference.session runs it at one
        # of them).
        DISPARITY_RANGES_KEY: ','.join(map(str, cfg.network_ranges)),
    }
    if lineage.version is not None:
        extra['init_version'] = lineage.version
    synthetic = ('synthetic layered 2.5D scenes '
                 '(acv_core.datasets.synthetic, SceneConfig.training)')
    training_data, prefix = synthetic, 'synthetic'
    if cfg.data:
        training_data, prefix, licences = data_description(cfg.data, lineage.training_data)
        extra['training_sources'] = ' '.join(_source_label(t) for t in cfg.data)
        extra['data_licence'] = licences
    extra.update({k: f'{v:.4f}' for k, v in figures.items()})
    return WeightsMetadata(
        variant=cfg.variant, max_disparity_px=cfg.max_disparity_px,
        training_data=training_data,
        version=f'{prefix}-step{lineage.iterations + step}', extra=extra)


def _source_label(text: str) -> str:
    """A source's text without its folder (which names this machine, not the data)."""
    from acv_core.datasets.sources import parse_source

    return parse_source(text).portable_text()


def data_description(data: Sequence[str], before: str | None) -> tuple[str, str, str]:
    """(training_data, version prefix, licences) of a run on sources ``data`` whose initial
    weights were trained on ``before``."""
    from acv_core.datasets.sources import LICENCES, parse_source

    specs = [parse_source(t) for t in data]
    families = list(dict.fromkeys(s.family() for s in specs))
    total = sum(s.weight for s in specs)
    shares = ', '.join(f'{s.family()}{"" if s.split == "all" else " " + s.split} '
                       f'{100 * s.weight / total:.0f} %' for s in specs)
    text = f'fine-tuned on {shares} of the samples'
    if before:
        text = f'{text}, from weights trained on: {before}'
    licences = '; '.join(LICENCES[f] for f in families)
    prefix = '+'.join(f for f in families if f != 'synthetic') or 'synthetic'
    return f'{text}. Data licences: {licences}', prefix, licences


def timestamp() -> str:
    return time.strftime('%Y-%m-%dT%H:%M:%S')


def distributed_env() -> tuple[int, int, int]:
    world = int(os.environ.get('WORLD_SIZE', '1'))
    rank = int(os.environ.get('RANK', '0'))
    local = int(os.environ.get('LOCAL_RANK', '0'))
    return rank, world, local


def export_best(run_dir: Path, target: Path, *, attention: bool = False,
                ranges: Sequence[int] | None = None) -> dict[str, str]:
    """Copy the run's ``best.safetensors`` (``best_attention.safetensors`` with
    ``attention``) to ``target``; returns its metadata extras.

    ``ranges`` (a subset of the ranges the weights were trained at) replaces their
    ``disparity_ranges``, the ranges the inference session may run them at: declare only
    those whose results were checked (the recipe keeps what training used).
    """
    from acv_core.inference.weights import DISPARITY_RANGES_KEY, load_weights, save_weights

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


def attach_full_refinement(target: Path, donor: Path) -> str:
    """Give the network weights ``target`` the full-resolution refinement (its tensors and
    recipe) and the SGBM fusion (where it has one) of the weights ``donor``, in place: both
    were fitted on the output of ``donor``'s network, so how well they fit ``target``'s is
    for evaluation to say; the metadata records where they came from
    (``full_refinement_from``). Returns the new version: ``target``'s with ``donor``'s
    ``+fullres<N>`` (and ``+sgbm-fusion``) suffixes."""
    from acv_core.inference.fusion import METADATA_KEY as FUSION_KEY
    from acv_core.inference.weights import (
        FULL_REFINEMENT_PREFIX,
        has_full_refinement,
        load_weights,
        save_weights,
        without_full_refinement,
    )

    variant = _read_variant(target)
    state, meta = load_weights(target, variant=variant)
    donor_state, donor_meta = load_weights(donor, variant=variant)
    if meta is None or donor_meta is None or not has_full_refinement(donor_state):
        raise InputError(f'{donor}: needs metadata and a full-resolution refinement, and '
                         f'{target} metadata')
    base = meta.version.partition('+')[0]
    suffix = donor_meta.version.partition('+')[2]
    extra = {k: v for k, v in meta.extra.items()
             if not k.startswith('full_refinement') and not k.startswith('sgbm_fusion')}
    extra.update({k: v for k, v in donor_meta.extra.items()
                  if k.startswith('full_refinement') or k.startswith('sgbm_fusion')
                  or k == FUSION_KEY})
    extra['full_refinement_from'] = donor_meta.version
    merged = {**without_full_refinement(state),
              **{k: v for k, v in donor_state.items() if k.startswith(FULL_REFINEMENT_PREFIX)}}
    version = f'{base}+{suffix}' if suffix else base
    save_weights(target, merged, dataclasses.replace(meta, version=version, extra=extra))
    return version


def _read_variant(path: Path) -> str:
    from safetensors import safe_open

    with safe_open(str(path), framework='pt') as fh:
        meta = fh.metadata() or {}
    return str(meta.get('acv.variant', 'acvnet_fast'))


class StopSignals:
    """Turns SIGINT and SIGTERM into a stop request (``requested``) that a training loop reads
    at its next step boundary, so that it ends with a checkpoint; the previous handlers come
    back on exit. Outside the main thread it installs nothing."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, _frame: FrameType | None) -> None:
        self.requested = True

    def __enter__(self) -> StopSignals:
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(ValueError):  # not the main thread
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *_exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
