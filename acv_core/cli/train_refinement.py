"""``acv-stereo train-refinement``: the command line of
:func:`acv_core.training.refinement.train_refinement` (described there).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from acv_core.datasets.sources import parse_source
from acv_core.errors import InputError
from acv_core.training.refinement import RefinementConfig, train_refinement
from acv_core.training.refinement_export import export_weights

__all__ = [
    'configure_parser',
    'run',
]

def _size(text: str) -> tuple[int, int]:
    from acv_core.cli.args import parse_size

    return parse_size(text)


def configure_parser(parser: argparse.ArgumentParser) -> None:
    d = RefinementConfig(run_dir='')
    parser.add_argument('--run-dir', type=Path, required=True,
                        help='run directory: scene cache, checkpoint (resumed if present), log')
    parser.add_argument('--weights', default=None,
                        help='network weights to refine; a refinement they hold is replaced '
                             '(default: the shipped ones)')
    parser.add_argument('--out', type=Path, required=True,
                        help='weights file (.safetensors) to write: network + refinement')
    parser.add_argument('--scenes', type=int, default=d.scenes,
                        help='training scenes, each run through the network once '
                             '(default: %(default)s)')
    parser.add_argument('--photographic-scenes', type=int, default=d.photographic_scenes,
                        metavar='N',
                        help='N more training scenes that match like photographs '
                             '(SceneConfig.photographic; default: %(default)s)')
    parser.add_argument('--scene-seed', type=int, default=d.scene_seed,
                        help='seed of the training scenes (default: %(default)s)')
    parser.add_argument('--steps', type=int, default=d.steps, help='optimizer steps')
    parser.add_argument('--batch-size', type=int, default=d.batch_size, help='crops per step')
    parser.add_argument('--crop', type=_size, default='x'.join(map(str, d.crop)),
                        help='crop HxW (default: %(default)s)')
    parser.add_argument('--lr', type=float, default=d.lr, help='peak learning rate')
    parser.add_argument('--span', type=float, default=d.span_px, metavar='PX',
                        help='train where the truth is within PX of the network (default: '
                             '%(default)s)')
    parser.add_argument('--seed', type=int, default=d.seed,
                        help='seed of the initial weights and the crops (default: %(default)s)')
    parser.add_argument('--validate-every', type=int, default=d.validate_every,
                        help='steps between validations (default: %(default)s)')
    parser.add_argument('--val-pairs', type=int, default=d.val_pairs,
                        help='synthetic-val pairs (default: %(default)s)')
    parser.add_argument('--checkpoint-minutes', type=float, default=d.checkpoint_minutes,
                        help='minutes between checkpoints (default: %(default)s)')
    parser.add_argument('--init-refinement', action='store_true',
                        help='start from the refinement --weights hold (a fine-tune; the '
                             'version counts its steps too) instead of a new one')
    parser.add_argument('--wide-correlations', action='store_true',
                        help='window correlations at d +-5 to +-12 px as inputs too '
                             '(acv_core.nets.refinement.WIDE_SHIFTS_PX); from --init-refinement '
                             'weights without them, their inputs start at zero')
    parser.add_argument('--edge-weight', type=float, default=d.edge_weight, metavar='W',
                        help='weigh the loss at depth edges of the truth W times the rest '
                             '(the eval --regions definition; default: %(default)s)')
    parser.add_argument('--data', action='append', default=[], metavar='SOURCE',
                        help='also train on the pairs of this dataset source (repeatable; '
                             'KIND[-SPLIT]=DIR[:WEIGHT] as acv-stereo train --data takes, '
                             'e.g. kitti2012-train=DIR:1; sparse ground truth counts where '
                             'known); each pair runs through the network once and is cached')
    parser.add_argument('--val-data', action='append', default=[], metavar='SOURCE',
                        help='also validate on the pairs of this dataset source (repeatable; '
                             'e.g. kitti2012-val=DIR), logged as val_<KIND-SPLIT>_<metric>')
    parser.add_argument('--synthetic-weight', type=float, default=d.synthetic_weight,
                        metavar='W',
                        help="the synthetic scenes' share of the crops, relative to the "
                             "--data sources' weights (default: %(default)s)")
    parser.add_argument('--without-half-aggregation', action='store_true',
                        help="leave out the network's half-resolution aggregation: the module "
                             "refines the attention's peak estimate, and --out holds no "
                             'aggregation (about 45 %% less arithmetic in the network)')
    parser.add_argument('--threads', type=int, default=None, help='CPU threads')
    parser.add_argument('--quiet', action='store_true', help='no progress bars')


def run(args: argparse.Namespace) -> int:
    if args.threads is not None:
        if args.threads < 1:
            raise InputError(f'--threads must be >= 1, got {args.threads}')
        torch.set_num_threads(args.threads)
    if Path(args.out).suffix.lower() != '.safetensors':
        raise InputError(f'--out: expected a .safetensors file, got {args.out}')
    cfg = RefinementConfig(
        run_dir=str(args.run_dir), weights=args.weights, scenes=args.scenes,
        photographic_scenes=args.photographic_scenes, scene_seed=args.scene_seed,
        steps=args.steps, batch_size=args.batch_size,
        crop=tuple(args.crop), lr=args.lr, span_px=args.span, seed=args.seed,
        validate_every=args.validate_every, val_pairs=args.val_pairs,
        checkpoint_minutes=args.checkpoint_minutes, init_refinement=args.init_refinement,
        wide_correlations=args.wide_correlations, edge_weight=args.edge_weight,
        data=tuple(parse_source(t).text() for t in args.data),
        val_data=tuple(parse_source(t).text() for t in args.val_data),
        synthetic_weight=args.synthetic_weight,
        half_aggregation=not args.without_half_aggregation)
    result = train_refinement(cfg, quiet=args.quiet)
    if result['stopped']:
        print(f'stopped at step {result["step"]} of {cfg.steps}; the same command resumes',
              file=sys.stderr)
        return 130
    version = export_weights(cfg, result['head'], Path(args.out), result)
    print(f'wrote {args.out} ({version}): validation EPE {result["val_epe"]:.3f} px, bad-3 '
          f'{result["val_bad3"]:.2f} % (network: {result["val_epe_network"]:.3f} px, '
          f'{result["val_bad3_network"]:.2f} %)')
    for spec, training in cfg.sources():
        if not training:
            key = f'val_{spec.name}'
            print(f'{spec.name}: EPE {result[key + "_epe"]:.3f} px, bad-3 '
                  f'{result[key + "_bad3"]:.2f} % (network: {result[key + "_epe_network"]:.3f}'
                  f' px, {result[key + "_bad3_network"]:.2f} %)')
    return 0
