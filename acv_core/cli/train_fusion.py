"""``acv-stereo train-fusion``: fit the combination of the network's disparity and SGBM's.

The weights run (fusion off) on ``--scenes`` synthetic scenes of the training distribution
and ``--photographic-scenes`` photograph-like ones (:meth:`SceneConfig.photographic`), seeds
``--seed + i`` and ``--seed + 1000000 + i`` (the validation set's seeds start at 2**40: no
scene here is one of them), and ``--data`` adds dataset pairs with ground truth (sparse or
dense); SGBM runs on each; :func:`acv_core.training.fusion.fit_fusion` fits the far choice and
the near blend on the pixels where SGBM matched; the weights are written again to ``--out``
with the fitted fusion in their metadata (:data:`acv_core.inference.fusion.METADATA_KEY`), the
version suffixed ``+sgbm-blend16`` (``+sgbm-fusion`` where too few near pixels left the fusion
without its near blend), and the fit's recipe and pixel counts
(``sgbm_fusion_recipe``, with the ``--precision`` the network ran at: fp32 unless asked,
whatever the machine's default). The tensors are the input's, unchanged. Deterministic: the same
command writes the same tensors and metadata.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from acv_core.errors import InputError
from acv_core.inference.weights import with_fusion_suffix
from acv_core.training.fusion import PHOTOGRAPHIC_SEED_OFFSET

__all__ = [
    'configure_parser',
    'run',
]

def configure_parser(parser: argparse.ArgumentParser) -> None:
    from acv_core.cli.args import parse_size

    parser.add_argument('--weights', type=Path, default=None,
                        help='acvnet_fast weights to fit the fusion for (default: the shipped '
                             'ones); a fusion they hold is replaced')
    parser.add_argument('--out', type=Path, required=True,
                        help='weights file (.safetensors) to write: the same tensors, with '
                             'the fitted fusion in the metadata')
    parser.add_argument('--scenes', type=int, default=24,
                        help='training-distribution scenes (default: %(default)s)')
    parser.add_argument('--photographic-scenes', type=int, default=24, metavar='N',
                        help='photograph-like scenes (default: %(default)s)')
    parser.add_argument('--seed', type=int, default=950_000,
                        help='seed of the first scene (default: %(default)s)')
    parser.add_argument('--size', type=parse_size, default=(256, 512), metavar='HxW',
                        help='scene size (default: 256x512)')
    parser.add_argument('--max-disparity', type=int, default=192, metavar='PX',
                        help='largest disparity of the scenes and both methods '
                             '(default: %(default)s)')
    parser.add_argument('--data', action='append', default=[], metavar='SOURCE',
                        help='also fit on the pairs of this dataset source (repeatable; '
                             'KIND[-SPLIT]=DIR as acv-stereo train --data takes, e.g. '
                             'kitti2012-train=DIR; sparse ground truth counts where known)')
    parser.add_argument('--data-pairs', type=int, default=40, metavar='N',
                        help='with --data: at most N pairs of each source, evenly spaced '
                             '(default: %(default)s)')
    parser.add_argument('--precision', choices=('fp32', 'bf16'), default='fp32',
                        help="the network's arithmetic while fitting (default: fp32, what "
                             "acv-stereo eval --precision fp32 and CPUs without fast bf16 "
                             'run, and the same on every machine; bf16 fits the fusion to '
                             "bf16's output)")
    parser.add_argument('--without-half-aggregation', action='store_true',
                        help='fit on the network without its half-resolution aggregation '
                             'and write --out without it (version mark -noagg)')
    parser.add_argument('--threads', type=int, default=None, help='CPU threads')
    parser.add_argument('--quiet', action='store_true', help='no progress bar')


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    import numpy as np
    from tqdm import tqdm

    from acv_core.datasets.synthetic import SceneConfig, generate_pair
    from acv_core.inference.fusion import METADATA_KEY
    from acv_core.inference.session import StereoMatcher
    from acv_core.inference.weights import (
        SAFETENSORS_SUFFIX,
        default_weights_path,
        load_weights,
        save_weights,
        strip_half_aggregation,
    )
    from acv_core.training.fusion import fit_fusion, fusion_sample

    scenes, photographic = args.scenes, args.photographic_scenes
    if scenes < 0 or photographic < 0 or scenes + photographic + len(args.data) < 1:
        raise InputError('--scenes and --photographic-scenes must be >= 0, and one of them > 0')
    if args.max_disparity < 1 or min(args.size) < 32:
        raise InputError(f'--max-disparity must be >= 1 and --size at least 32x32, got '
                         f'{args.max_disparity} and {args.size[0]}x{args.size[1]}')
    if args.out.suffix.lower() != SAFETENSORS_SUFFIX:
        raise InputError(f'--out must be a {SAFETENSORS_SUFFIX} file, got {args.out}')
    source = args.weights or default_weights_path('acvnet_fast')
    if source is None:
        raise InputError('no shipped acvnet_fast weights: give --weights')
    state, meta = load_weights(source, variant='acvnet_fast')
    if meta is None:
        raise InputError(f'{source}: has no metadata (not written by acv-stereo train)')
    with tempfile.TemporaryDirectory(prefix='acv-fusion-') as scratch:
        if args.without_half_aggregation:
            state, meta = strip_half_aggregation(state, meta)
            source = Path(scratch) / f'network{SAFETENSORS_SUFFIX}'
            save_weights(source, state, meta)
        matcher = StereoMatcher('acvnet_fast', weights=source,
                                max_disparity_px=args.max_disparity, threads=args.threads,
                                precision=args.precision, sgbm_fusion=False)
    height, width = args.size
    seeds = [(args.seed + i, SceneConfig()) for i in range(args.scenes)]
    seeds += [(args.seed + PHOTOGRAPHIC_SEED_OFFSET + i, SceneConfig.photographic())
              for i in range(args.photographic_scenes)]
    samples = []
    for seed, config in tqdm(seeds, desc='scenes', unit='scene', disable=args.quiet):
        pair = generate_pair(seed, height=height, width=width,
                             max_disparity_px=float(args.max_disparity), config=config)
        result = matcher.match(pair.left, pair.right)
        samples.append(fusion_sample(pair.left, pair.right, result.disparity,
                                     result.confidence, pair.disparity,
                                     max_disparity_px=args.max_disparity))
    real: list[str] = []
    for text in args.data:
        from acv_core.datasets.record import read_pair
        from acv_core.datasets.sources import list_pairs, parse_source

        spec = parse_source(text)
        if spec.root is None:
            raise InputError(f'--data {text}: name a dataset folder (synthetic scenes are '
                             '--scenes)')
        listed = list_pairs(spec.family(), Path(spec.root), spec.split)
        count = min(max(args.data_pairs, 1), len(listed))
        chosen = [listed[round(i * (len(listed) - 1) / max(count - 1, 1))]
                  for i in range(count)]
        for files in tqdm(chosen, desc=spec.kind, unit='pair', disable=args.quiet):
            left, right, gt = read_pair(files)
            result = matcher.match(left, right)
            samples.append(fusion_sample(left, right, result.disparity, result.confidence,
                                         gt, max_disparity_px=args.max_disparity))
        label = spec.kind if spec.split == 'all' else f'{spec.kind}-{spec.split}'
        real.append(f'{label} ({len(chosen)} pairs)')
    fusion = fit_fusion(samples)
    pixels = sum(len(s.features) for s in samples)
    near_pixels = sum(int(np.count_nonzero(s.near)) for s in samples if s.near is not None)
    version = with_fusion_suffix(meta.version, near_blend=fusion.near is not None)
    extra = dict(meta.extra)
    extra[METADATA_KEY] = fusion.to_json()
    extra['sgbm_fusion_recipe'] = json.dumps({
        'scenes': args.scenes, 'photographic_scenes': args.photographic_scenes,
        'seed': args.seed, 'size': f'{height}x{width}', 'max_disparity_px': args.max_disparity,
        'precision': args.precision,
        'pixels': pixels, 'near_pixels': near_pixels, 'near_blend': fusion.near is not None,
        **({'data': real} if real else {})}, sort_keys=True)
    save_weights(args.out, state, replace(meta, version=version, extra=extra))
    print(f'wrote {args.out} ({version}): fusion fitted on {pixels} pixels '
          f'({near_pixels} near) of '
          f'{len(seeds)} scenes' + (f' and {", ".join(real)}' if real else ''))
    return 0
