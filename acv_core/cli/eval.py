"""``acv-stereo eval``: score a network and OpenCV SGBM against ground truth, in one table.

Both methods are scored on the same pixels: every pixel with valid ground truth (finite and
> 0). The network gives a disparity everywhere; SGBM leaves holes (occlusions, the left
border, speckles, unsure matches), which are filled from their row neighbours the way the
KITTI development kit does (each gap takes the smaller, i.e. farther, of the two nearest
valid disparities on its row), so that no method is excused from hard pixels.

Datasets (``--dataset``):

* ``synthetic-val``: the fixed held-out synthetic set
(:func:`acv_core.datasets.synthetic.validation_set`).
* ``motorcycle``: Middlebury 2014 "Motorcycle" (real photographs, structured-light ground
  truth) at the reduced size that scikit-image ships in its data folder, where installed.
* a folder ``DIR`` in one of these layouts:

  - one pair: ``left.*`` and ``right.*`` images (or Middlebury's ``im0.*`` / ``im1.*``) and a
    ground-truth disparity ``disp.*`` / ``disparity.*`` / ``gt.*`` (or Middlebury's
    ``disp0GT.pfm`` / ``disp0.pfm``);
  - several pairs: sub-folders of that form (sorted by name);
  - KITTI: ``image_2/``, ``image_3/`` and ``disp_occ_0/`` (or ``disp_noc_0/``, ``disp_occ/``,
    ``disp_noc/``) with the same file names;
  - the published layouts of KITTI 2012 (``image_0/`` / ``colored_0/``), KITTI 2015,
    Middlebury 2014 / 2021, ETH3D two-view and SceneFlow
    (:mod:`acv_core.datasets.sources`), detected, with ``--split`` choosing ``train`` or
    ``val`` pairs; or one named with its split: ``kitti2012-val=DIR``.

  Images: PNG, JPEG, PPM, BMP or TIFF, 8 or 16 bit, colour or grey. Ground truth: ``.pfm``
  (float; inf or 0 = unknown), ``.png`` (KITTI uint16, disparity x 256; 0 = unknown) or
  ``.npy`` (float32). Disparities are in pixels of the left image.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from acv_core.cli.args import parse_ranges, parse_size, parse_thresholds
from acv_core.datasets.pairs import DATASET_NAMES, FOLDER_LAYOUTS, EvalPair, load_dataset
from acv_core.datasets.sources import SPLITS
from acv_core.errors import InputError
from acv_core.evaluation.evaluate import (
    Method,
    MethodScore,
    Prediction,
    comparison_picture,
    evaluate,
    finite_metrics,
    format_confidence_table,
    format_pair_table,
    format_range_table,
    format_region_table,
    format_table,
    ranges_json,
)
from acv_core.inference.backends import BACKENDS
from acv_core.inference.session import MAX_INPUT_SCALE
from acv_core.inference.sgbm import sgbm_disparity

__all__ = [
    'configure_parser',
    'run',
]

def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = FOLDER_LAYOUTS
    parser.add_argument('--dataset', default='synthetic-val', metavar='NAME|DIR|KIND=DIR',
                        help=f'{" or ".join(DATASET_NAMES)}, a folder of pairs with ground '
                             'truth (a published layout is detected), or a dataset named '
                             'with its split, e.g. kitti2012-val=DIR (default: synthetic-val)')
    parser.add_argument('--split', choices=SPLITS, default='all',
                        help='with a folder: the pairs of this split (val: KITTI frames whose '
                             'number is a multiple of 5, SceneFlow TEST, every 5th scene '
                             'otherwise; default: all)')
    parser.add_argument('--model', choices=('acvnet_fast', 'acvnet'), default='acvnet_fast',
                        help='network variant (default: acvnet_fast)')
    parser.add_argument('--weights', type=Path, default=None,
                        help='weights file (default: the weights shipped for --model)')
    parser.add_argument('--max-disparity', type=int, default=192, metavar='PX',
                        help='largest disparity searched by both methods (default: 192)')
    parser.add_argument('--input-scale', type=float, default=1.0, metavar='S',
                        help='both methods match copies of the views resized by S in (0, '
                             f'{MAX_INPUT_SCALE:g}] and are scored at the input size: below 1 '
                             'faster, above 1 finer disparities where they lie well below '
                             "the network's trained range (default: 1)")
    parser.add_argument('--device', default='auto', help="'auto', 'cpu', 'cuda' or 'cuda:N'")
    parser.add_argument('--precision', default='auto',
                        help="network arithmetic: 'auto', 'fp32', 'bf16' or 'fp16'")
    parser.add_argument('--threads', type=int, default=None, help='torch CPU threads')
    parser.add_argument('--backend', choices=BACKENDS, default='torch',
                        help="where the network's forward runs: torch (default), onnxruntime, "
                             'openvino, their int8 forms or auto (the fastest installed; '
                             'exports are cached: docs/performance.md)')
    parser.add_argument('--no-sgbm-fusion', action='store_true',
                        help="the network alone, without the choice of SGBM's disparity the "
                             'weights may hold (acv_core.inference.fusion)')
    parser.add_argument('--pairs', type=int, default=16,
                        help='synthetic-val: number of pairs (default: 16)')
    parser.add_argument('--size', type=parse_size, default=(256, 512),
                        help='synthetic-val: image size HxW (default: 256x512)')
    parser.add_argument('--methods', default='network,sgbm',
                        help='comma-separated: network, sgbm (default: both)')
    parser.add_argument('--ranges', type=parse_ranges, default=(), metavar='PX,PX,...',
                        help='also score each method by ground-truth disparity range, split '
                             'at these values (e.g. 24,48,96: 0-24, 24-48, 48-96, > 96 px)')
    parser.add_argument('--regions', action='store_true',
                        help='also score each method by region of the ground truth: out of '
                             'frame, occluded, depth edges, textured and flat')
    parser.add_argument('--confidence', type=parse_thresholds, default=(), metavar='T,T,...',
                        help='also score the pixels whose confidence is at least each '
                             'threshold (and how many are kept), as confidence_threshold '
                             "does in the node; SGBM's confidence is 1 where it matched, 0 "
                             'where filled')
    parser.add_argument('--per-pair', action='store_true',
                        help="also show (and write to --json) each pair's EPE and bad-3")
    parser.add_argument('--json', type=Path, default=None, help='also write the scores as JSON')
    parser.add_argument('--picture', type=Path, default=None, metavar='PNG',
                        help='also write the first pair: left image, each method and the '
                             'ground truth, coloured on one scale')




def _score_json(score: MethodScore, *, per_pair: bool = False) -> dict[str, Any]:
    out: dict[str, Any] = {'method': score.method, **score.metrics,
                           'ms_per_pair': score.ms_per_pair}
    if score.ranges:
        out['ranges'] = ranges_json(score.ranges)
    if score.regions:
        out['regions'] = [{'name': r.name, 'pixels': r.pixels, **finite_metrics(r.metrics)}
                          for r in score.regions]
    if score.confidence:
        out['confidence'] = [{'threshold': c.threshold, 'pixels': c.pixels,
                              'density': c.density if math.isfinite(c.density) else None,
                              **finite_metrics(c.metrics)}
                             for c in score.confidence]
    if per_pair:
        out['pairs'] = [{'name': p.name, 'pixels': p.pixels, **finite_metrics(p.metrics)}
                        for p in score.pairs]
    return out


def run(args: argparse.Namespace) -> int:
    wanted = [m.strip() for m in str(args.methods).split(',') if m.strip()]
    unknown = sorted(set(wanted) - {'network', 'sgbm'})
    if unknown or not wanted:
        raise InputError(f'--methods: expected network and/or sgbm, got {args.methods!r}')
    if args.pairs < 1:
        raise InputError(f'--pairs must be >= 1, got {args.pairs}')
    if not (math.isfinite(args.input_scale) and 0.0 < args.input_scale <= MAX_INPUT_SCALE):
        raise InputError(f'--input-scale must be in (0, {MAX_INPUT_SCALE:g}], '
                         f'got {args.input_scale:g}')
    scaled = '' if args.input_scale == 1.0 else f', input scale {args.input_scale:g}'
    pairs = load_dataset(args.dataset, pairs=args.pairs, size=args.size,
                         max_disparity_px=args.max_disparity, split=args.split)
    methods: dict[str, Method] = {}
    label = args.model
    if 'network' in wanted:
        from acv_core.inference.fusion import METADATA_KEY as FUSION_METADATA_KEY
        from acv_core.inference.session import StereoMatcher

        matcher = StereoMatcher(args.model, weights=args.weights, device=args.device,
                                precision=args.precision, max_disparity_px=args.max_disparity,
                                threads=args.threads, sgbm_fusion=not args.no_sgbm_fusion,
                                backend=args.backend, input_scale=args.input_scale)
        # what ran, beside the model: weights version, a runtime backend, fusion left out, scale
        meta = matcher.metadata
        parts = [] if meta is None else [meta.version]
        if matcher.backend != 'torch':
            parts.append(matcher.backend)
        if args.no_sgbm_fusion and meta is not None and FUSION_METADATA_KEY in meta.extra:
            parts.append('without SGBM fusion')
        if scaled:
            parts.append(scaled[2:])
        if parts:
            label = f'{args.model} ({", ".join(parts)})'

        def network(pair: EvalPair) -> Prediction:
            result = matcher.match(pair.left, pair.right)
            return Prediction(result.disparity, result.confidence)

        methods[label] = network
    if 'sgbm' in wanted:
        def sgbm(pair: EvalPair) -> Prediction:
            disparity, matched = sgbm_disparity(pair.left, pair.right,
                                                max_disparity_px=args.max_disparity,
                                                input_scale=args.input_scale)
            return Prediction(disparity, matched.astype(np.float32))

        methods[f'OpenCV SGBM (3-way, filled{scaled})'] = sgbm
    first: dict[str, npt.NDArray[np.float32]] = {}

    def remembered(name: str, method: Method) -> Method:
        def call(pair: EvalPair) -> npt.NDArray[np.float32] | Prediction:
            out = method(pair)
            if pair is pairs[0]:
                disparity = out.disparity if isinstance(out, Prediction) else out
                first[name] = np.asarray(disparity, dtype=np.float32)
            return out
        return call

    scores = evaluate(pairs, {name: remembered(name, m) for name, m in methods.items()},
                      range_edges=args.ranges, confidence_thresholds=args.confidence,
                      regions=args.regions)
    if args.picture is not None:
        picture = comparison_picture(pairs[0], {name.split(' (')[0]: first[name]
                                                for name in methods})
        args.picture.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(args.picture), picture):
            raise InputError(f'{args.picture}: cannot write the picture (use .png or .jpg)')
    h, w = pairs[0].disparity.shape
    title = (f'dataset: {args.dataset} ({len(pairs)} pair{"s" if len(pairs) > 1 else ""}, '
             f'first {h}x{w}), max disparity {args.max_disparity} px, '
             f'{scores[0].pixels} scored pixels')
    print(format_table(scores, title=title))
    if args.ranges:
        print()
        print(format_range_table(scores))
    if args.regions:
        print()
        print(format_region_table(scores))
    if args.confidence:
        print()
        print(format_confidence_table(scores))
    if args.per_pair:
        print()
        print(format_pair_table(scores))
    if args.json is not None:
        args.json.write_text(json.dumps({
            'dataset': str(args.dataset), 'pairs': len(pairs),
            'scores': [_score_json(s, per_pair=args.per_pair) for s in scores]},
            indent=2) + '\n')
    return 0
