"""``acv-stereo train``: train a network on synthetic stereo scenes, resumable exactly.

The recipe follows the paper (Xu et al., CVPR 2022, "Implementation details"), scaled to
the compute at hand:

* Smooth-L1 losses over pixels with ``0 < gt < max_disparity``, weighted as in the paper
  (ACVNet-Fast: 0.5 on d_att, 1.0 on d; :data:`acv_core.nets.builder.LOSS_WEIGHTS`).
  Optionally (``--attention-ce``, not in the paper) a two-hot cross-entropy on the
  attention distribution, :func:`attention_cross_entropy`, where the attention trains.
* Adam with betas (0.9, 0.999), no weight decay.
* Three stages, as the official schedule: ``attention`` (only the attention branch, loss
  1.0 on d_att), ``refine`` (trunk and attention branch frozen, the rest trains) and
  ``joint`` (everything). Each stage has its own step budget, a fresh optimiser and a short
  warm-up. The paper's learning-rate halvings at epochs 20, 32, 40, 48 and 56 of 64 apply
  as the same fractions of a stage, by default only in the (long) joint stage: the first
  two stages are short here, and halving within a few hundred steps stalls them.
* Data: :func:`acv_core.datasets.synthetic.generate_pair` scenes, generated in DataLoader worker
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
* Periodic validation on the fixed held-out set
(:func:`acv_core.datasets.synthetic.validation_set`)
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

import contextlib
import csv
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
import torch.distributed as dist
from numpy.typing import NDArray
from torch import nn
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from acv_core.datasets.synthetic import (
    validation_set,
)
from acv_core.errors import InputError
from acv_core.evaluation.metrics import disparity_metrics
from acv_core.inference.session import (
    resolve_device,
)
from acv_core.nets.base import StereoNetwork
from acv_core.training.checkpoint import (
    Lineage,
    StopSignals,
    TrainResult,
    atomic_save,
    distributed_env,
    lineage_of,
    load_checkpoint,
    rng_state,
    run_metadata,
    set_rng_state,
    timestamp,
)
from acv_core.training.config import (
    ADAM_BETAS,
    BEST_ATTENTION_WEIGHTS_NAME,
    BEST_WEIGHTS_NAME,
    CHECKPOINT_FORMAT,
    CHECKPOINT_NAME,
    LOG_COLUMNS,
    LOG_NAME,
    STAGE_FLAGS,
    TrainConfig,
    learning_rate,
    stage_at,
)
from acv_core.training.data import _loader, normalise_image
from acv_core.training.losses import stage_loss_weights, stereo_loss
from acv_core.training.precision import resolve_training_precision

__all__ = [
    'train',
]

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


def as_uint8_rgb(image: NDArray[Any]) -> NDArray[np.uint8]:
    """An 8- or 16-bit RGB or grey image as uint8 RGB (grey replicated, as the session
    does)."""
    if image.dtype == np.uint16:
        image = (image.astype(np.float32) / 257.0).round().astype(np.uint8)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    return np.ascontiguousarray(image, dtype=np.uint8)


def _padded(x: torch.Tensor, stride: int) -> torch.Tensor:
    """(3, H, W) padded with zeros at the top and the right to multiples of ``stride``, as
    :func:`acv_core.nets.builder.run_network` pads."""
    top, right = -x.shape[-2] % stride, -x.shape[-1] % stride
    return torch.nn.functional.pad(x, (0, right, top, 0)) if top or right else x


def bottom_crop(pair: Any, size: tuple[int, int] | None) -> Any:
    """The bottom-centre ``size`` (H, W) crop of an evaluation pair (where the pair is
    larger), so that validation of wide real pairs stays affordable; KITTI's ground truth
    lies in the lower part of the frame."""
    if size is None:
        return pair
    from acv_core.datasets.pairs import EvalPair

    h, w = pair.disparity.shape
    ch, cw = min(size[0], h), min(size[1], w)
    x0 = (w - cw) // 2
    rows, cols = slice(h - ch, h), slice(x0, x0 + cw)
    return EvalPair(pair.name, pair.left[rows, cols], pair.right[rows, cols],
                    pair.disparity[rows, cols])


def validation_pairs(cfg: TrainConfig) -> list[Any]:
    """The run's validation pairs: ``cfg.val_data``'s (bottom-centre crops of
    ``cfg.val_crop``), else the synthetic validation set."""
    if cfg.val_data is not None:
        from acv_core.datasets.pairs import load_dataset

        return [bottom_crop(p, cfg.val_crop) for p in load_dataset(cfg.val_data)]
    return list(validation_set(cfg.val_pairs, height=cfg.val_size[0], width=cfg.val_size[1],
                               max_disparity_px=float(cfg.max_disparity_px)))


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
    stride = int(getattr(net, 'stride', 32))
    was_training = net.training
    flags = _stage_flags(net)
    net.eval()
    net.training = True
    _set_stage_flags(net, (stage == 'attention', False))
    preds: dict[str, list[NDArray[np.float32]]] = {'d': [], 'd_att': []}
    gts: list[NDArray[np.float32]] = []
    try:
        for pair in pairs:
            left = _padded(normalise_image(as_uint8_rgb(pair.left)), stride)[None].to(device)
            right = _padded(normalise_image(as_uint8_rgb(pair.right)), stride)[None].to(device)
            h, w = pair.disparity.shape
            top = left.shape[-2] - h
            with autocast():
                out = net(left, right, max_disparity_px=max_disparity_px)
            for name, collected in preds.items():
                value = getattr(out, 'd_att_peak', None) if name == 'd_att' else None
                if value is None:
                    value = getattr(out, name, None)
                if value is not None:
                    collected.append(value[0, top:, :w].float().cpu().numpy().ravel())
            gts.append(np.asarray(pair.disparity, np.float32).ravel())
    finally:
        _set_stage_flags(net, flags)  # first: train() keeps a frozen part in eval mode
        net.train(was_training)
    # Pairs may differ in size (real datasets): their pixels are pooled.
    gt = np.concatenate(gts)
    figures: dict[str, float] = {}
    if preds['d']:
        for key, value in disparity_metrics(np.concatenate(preds['d']), gt).items():
            figures[f'val_{key}'] = value
    if preds['d_att']:
        for key, value in disparity_metrics(np.concatenate(preds['d_att']), gt).items():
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


def train(cfg: TrainConfig, *, model: nn.Module | None = None) -> TrainResult:
    """Train (or resume) the run in ``cfg.run_dir``; see the module docstring."""
    cfg.validate()
    rank, world, local_rank = distributed_env()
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
        from acv_core.nets.builder import build_model

        torch.manual_seed(cfg.seed)  # the same initial weights for the same seed
        model = build_model(cfg.variant, max_disparity_px=cfg.max_disparity_px)
    ckpt_path = run_dir / CHECKPOINT_NAME
    lineage = Lineage()
    if cfg.init_weights is not None and not ckpt_path.exists():
        from acv_core.inference.weights import (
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
        set_rng_state(state['rng'])
        if ema is not None and state.get('ema') is not None:
            ema.load_state_dict(state['ema'])
        if 'lineage' in state:
            lineage = Lineage(*state['lineage'])
        elif cfg.init_weights is not None and Path(cfg.init_weights).is_file():
            from acv_core.inference.weights import (
                load_weights,  # a checkpoint from before lineages
            )

            lineage = lineage_of(load_weights(cfg.init_weights, variant=cfg.variant)[1])
    logger = _Logger(run_dir / LOG_NAME, resume_step=step if resumed else None) if main else None
    def autocast() -> contextlib.AbstractContextManager[Any]:
        if precision == 'bf16':
            return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()
    val_pairs = validation_pairs(cfg) if main and (cfg.val_pairs or cfg.val_data) else []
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
        atomic_save({
            'format': CHECKPOINT_FORMAT, 'config': cfg.identity(), 'step': step,
            'samples': samples, 'optimizer_stage': current_stage,
            'model': _unwrap(net).state_dict(), 'optimizer': optimizer.state_dict(),
            'best': best, 'best_attention': best_attention, 'rng': rng_state(),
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
        logger.write({'time': timestamp(), 'step': step, 'stage': kind, **figures})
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
            from acv_core.inference.weights import save_weights

            name = BEST_ATTENTION_WEIGHTS_NAME if attention else BEST_WEIGHTS_NAME
            save_weights(run_dir / name, scored,
                         run_metadata(cfg, step=step, samples=samples, stage=kind,
                                   figures=figures, precision=precision, lineage=lineage))
        if progress is not None:
            progress.write(f'step {step} [{kind}] validation: ' + ', '.join(
                f'{k}={v:.3f}' for k, v in figures.items()))

    stopped = False
    with StopSignals() as stopper:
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
                                              d_span_px=cfg.d_loss_span,
                                              per_sample=bool(cfg.data))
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
                    'time': timestamp(), 'step': step, 'stage': kind, 'lr': lr,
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
