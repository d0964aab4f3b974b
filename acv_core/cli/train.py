"""``acv-stereo train``: the command line of :func:`acv_core.training.loop.train` (the recipe
is described there).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from acv_core.cli.args import parse_disparity_ranges, parse_size
from acv_core.datasets.sources import FORMAT_HELP, parse_source
from acv_core.errors import InputError
from acv_core.training.checkpoint import (
    TrainResult,
    attach_full_refinement,
    distributed_env,
    export_best,
)
from acv_core.training.config import (
    BEST_ATTENTION_WEIGHTS_NAME,
    BEST_METRICS,
    TrainConfig,
    parse_stages,
)
from acv_core.training.loop import train

__all__ = [
    'configure_parser',
    'run',
]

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
    parser.add_argument('--data', action='append', default=[], metavar='SOURCE',
                        help='a training source, repeatable: ' + FORMAT_HELP + '; e.g. '
                             '--data kitti2012-train=DIR:1 --data synthetic:0.5 (default: '
                             'synthetic scenes only)')
    parser.add_argument('--val-data', default=None, metavar='SOURCE',
                        help='validate on this dataset source instead of synthetic-val, e.g. '
                             'kitti2012-val=DIR')
    parser.add_argument('--val-crop', type=parse_size, default=None, metavar='HxW',
                        help='with --val-data: score the bottom-centre HxW crop of each pair '
                             '(default: whole pairs)')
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
    parser.add_argument('--with-refinement-of', type=Path, default=None, metavar='WEIGHTS',
                        help='with --export-best: also copy in the full-resolution refinement '
                             'and the SGBM fusion of these weights (e.g. the shipped ones; '
                             'they were fitted on their own network: evaluate the result)')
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
        seed=args.seed, data=tuple(parse_source(t).text() for t in args.data),
        val_data=args.val_data, val_crop=args.val_crop,
        init_weights=args.init_weights, workers=args.workers,
        device=args.device, precision=args.precision,
        threads=args.threads, checkpoint_minutes=args.checkpoint_minutes,
        validate_every=args.validate_every, val_pairs=args.val_pairs, val_size=val_size,
        best_metric=args.best_metric, ema_decay=args.ema, attention_ce=args.attention_ce,
        d_loss_span=args.d_loss_span,
        frozen_batchnorm=args.frozen_batchnorm, log_every=args.log_every,
        stop_at_step=args.stop_at_step,
        time_limit_minutes=args.time_limit, progress=not args.no_progress)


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
        if args.with_refinement_of is not None:
            version = attach_full_refinement(Path(args.export_best), args.with_refinement_of)
            print(f'{args.export_best}: version {version}, with the full-resolution refinement '
                  f'and SGBM fusion of {args.with_refinement_of}')
        return 0
    if args.attention or args.export_ranges is not None or args.with_refinement_of:
        flag = ('--attention' if args.attention else '--export-ranges'
                if args.export_ranges is not None else '--with-refinement-of')
        raise InputError(f'{flag} goes with --export-best')
    cfg = config_from_args(args)
    result = train(cfg)
    if distributed_env()[0] == 0:
        print(_summary(cfg, result))
    return 0
