"""``make demo``: a synthetic stereo bag through the live node, scored against ground truth.

1. ``acv-bag sample``: a synthetic rectified stereo sequence with ground truth.
2. The live path: ``acv-bag record`` and ``stereo_node`` start, ``acv-bag play`` publishes
   the sequence over DDS (on this machine only) at a rate the CPU keeps up with.
3. ``acv-bag eval``: EPE, D1 and bad-N of the recorded disparity; and a picture strip
   ``left | disparity | ground truth | error`` as PNG.

The network is the shipped ``acvnet_fast`` weights (``acv_core/pretrained``). Where none are
shipped yet, the demo says so and runs an untrained, randomly initialised network: every
step works, the disparity and the scores are meaningless, and the picture says UNTRAINED.

    python -m acv_ros.demo --out out/demo
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from acv_core.datasets.files import colorize_disparity
from acv_core.errors import AcvError
from acv_ros.bag.eval import EvalReport, disparity_to_array, evaluate_bag
from acv_ros.bag.io import BagError, BagReader, TopicNames
from acv_ros.bag.live import log_tail, run_live
from acv_ros.bag.sample import GT_TOPIC, parse_size, write_sample
from acv_ros.conversions import image_to_array, stamp_to_ns

__all__ = ['main']

VARIANT = 'acvnet_fast'
#: The player leaves this many measured inference times between two pairs.
PERIOD_PER_INFERENCE = 2.5
#: Errors at and above this many pixels are shown saturated in the strip.
ERROR_SCALE_PX = 4.0
EXIT_ERROR = 2
#: Frame rate of the sample's stamps; the player slows it down to the node's pace.
SAMPLE_RATE_HZ = 10.0
#: max_disparity of the untrained network (and of weights that do not say theirs).
UNTRAINED_MAX_DISPARITY_PX = 64
_LABEL_HEIGHT = 22


def _say(text: str) -> None:
    print(f'demo: {text}', flush=True)


def _weights(args: argparse.Namespace, out: Path) -> tuple[Path, bool]:
    """(weights file, trained?): --weights, else the shipped ones, else an untrained net."""
    from acv_core.inference.weights import default_weights_path

    if args.weights is not None:
        return Path(args.weights), True
    shipped = default_weights_path(VARIANT)
    if shipped is not None:
        return shipped, True
    import torch

    from acv_core.inference.weights import WeightsMetadata, save_weights
    from acv_core.nets.builder import build_model

    _say(f'NOTE: no trained {VARIANT} weights are shipped in this checkout '
         f'(acv_core/pretrained/{VARIANT}.safetensors). Running an UNTRAINED, randomly '
         'initialised network: the pipeline works end to end, but its disparity and the '
         'scores below are meaningless. Pass --weights FILE to use trained weights.')
    torch.manual_seed(0)
    path = out / f'untrained_{VARIANT}.safetensors'
    max_disparity = args.max_disparity or UNTRAINED_MAX_DISPARITY_PX
    model = build_model(VARIANT, max_disparity_px=max_disparity)
    save_weights(path, model, WeightsMetadata(
        variant=VARIANT, max_disparity_px=max_disparity,
        training_data='none: random initialisation (demo without shipped weights)',
        version='untrained'))
    return path, False


def _max_disparity(args: argparse.Namespace, weights: Path) -> int:
    """--max-disparity, else the value the weights were trained at."""
    if args.max_disparity:
        return int(args.max_disparity)
    from acv_core.inference.weights import load_weights

    _state, metadata = load_weights(weights, variant=VARIANT)
    return metadata.max_disparity_px if metadata is not None else UNTRAINED_MAX_DISPARITY_PX


def _first_pair(sample: Path) -> tuple[Any, Any]:
    topics = TopicNames()
    with BagReader(sample) as bag:
        found: dict[str, Any] = {}
        for message in bag.messages([topics.left, topics.right]):
            found.setdefault(message.topic, bag.deserialize(message))
            if len(found) == 2:
                break
    return found[topics.left], found[topics.right]


def _time_inference(sample: Path, weights: Path, args: argparse.Namespace) -> float:
    """Seconds one pair takes here (second run of the first pair, after warm-up)."""
    from acv_core.inference.session import StereoMatcher

    matcher = StereoMatcher(VARIANT, weights=weights, device=args.device,
                            precision=args.precision, max_disparity_px=args.max_disparity,
                            threads=args.threads or None)
    left, right = (image_to_array(m) for m in _first_pair(sample))
    order = 'bgr' if left.color_order == 'bgr' else 'rgb'
    matcher.match(left.pixels, right.pixels, color_order=order)
    started = time.perf_counter()
    matcher.match(left.pixels, right.pixels, color_order=order)
    return time.perf_counter() - started


def _frames(sample: Path, live: Path) -> dict[int, dict[str, np.ndarray]]:
    """Left image (BGR), prediction and ground truth by stamp, for frames that came back."""
    frames: dict[int, dict[str, np.ndarray]] = {}
    with BagReader(live) as bag:
        for message in bag.messages(['/disparity']):
            msg = bag.deserialize(message)
            frames[stamp_to_ns(msg.header.stamp)] = {'pred': disparity_to_array(msg)}
    with BagReader(sample) as bag:
        for message in bag.messages([TopicNames().left, GT_TOPIC]):
            msg = bag.deserialize(message)
            frame = frames.get(stamp_to_ns(msg.header.stamp))
            if frame is None:
                continue
            if message.topic == GT_TOPIC:
                frame['gt'] = disparity_to_array(msg)
            else:
                image = image_to_array(msg)
                pixels = image.pixels
                if pixels.ndim == 2:
                    pixels = cv2.cvtColor(pixels, cv2.COLOR_GRAY2BGR)
                elif image.color_order == 'rgb':
                    pixels = np.ascontiguousarray(pixels[:, :, ::-1])
                frame['left'] = pixels.astype(np.uint8)
    return {stamp: f for stamp, f in frames.items() if len(f) == 3}


def _labelled(tile: np.ndarray, text: str) -> np.ndarray:
    """``tile`` under a black band with ``text``, shrunk to fit the tile's width."""
    band = np.zeros((_LABEL_HEIGHT, tile.shape[1], 3), np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    (width, _height), _base = cv2.getTextSize(text, font, 1.0, 1)
    scale = min(0.5, (tile.shape[1] - 8) / max(width, 1))
    cv2.putText(band, text, (4, _LABEL_HEIGHT - 7), font, scale, (255, 255, 255), 1,
                cv2.LINE_AA)
    return np.vstack([band, tile])


def picture_strip(left: np.ndarray, pred: np.ndarray, gt: np.ndarray, *,
                  trained: bool) -> np.ndarray:
    """``left | disparity | ground truth | |error|`` side by side (BGR uint8)."""
    valid = np.isfinite(pred)
    top = float(np.nanmax(gt)) if np.isfinite(gt).any() else 1.0
    error = np.abs(np.where(valid, pred, 0.0) - gt)
    levels = np.clip(error / ERROR_SCALE_PX * 255.0, 0, 255).astype(np.uint8)
    error_image = cv2.applyColorMap(levels, cv2.COLORMAP_INFERNO)
    error_image[~valid] = 0
    prefix = '' if trained else 'UNTRAINED '
    tiles = [
        _labelled(left, 'left'),
        _labelled(colorize_disparity(np.nan_to_num(pred), valid, max_disparity_px=top),
                  f'{prefix}disparity'),
        _labelled(colorize_disparity(gt, max_disparity_px=top), 'ground truth'),
        _labelled(error_image, f'error 0-{ERROR_SCALE_PX:g} px'),
    ]
    return np.hstack(tiles)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='python -m acv_ros.demo', description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--out', type=Path, default=Path('out/demo'), help='(out/demo)')
    parser.add_argument('--pairs', type=int, default=4, help='stereo frames (4)')
    parser.add_argument('--size', default='320x192', metavar='WxH', help='(320x192)')
    parser.add_argument('--scene-max-disparity', type=float, default=48.0, metavar='PX',
                        help='largest disparity in the synthetic scenes (48)')
    parser.add_argument('--max-disparity', type=int, metavar='PX',
                        help="the node's max_disparity (default: what the weights were trained "
                        f'at, {UNTRAINED_MAX_DISPARITY_PX} for an untrained network)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--weights', type=Path, help=f'{VARIANT} weights (default: shipped)')
    parser.add_argument('--device', default='auto', help='auto (default), cpu, cuda or cuda:N')
    parser.add_argument('--precision', default='auto',
                        help='auto (default: bf16 on CPUs with AMX/AVX512-BF16, fp16 on CUDA, '
                        'else fp32), fp32, bf16 or fp16')
    parser.add_argument('--threads', type=int, default=0, help='PyTorch threads (0: default)')
    return parser


def run(args: argparse.Namespace) -> int:
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    size = parse_size(args.size)
    weights, trained = _weights(args, out)
    args.max_disparity = _max_disparity(args, weights)
    sample, live = out / 'sample', out / 'live'

    _say(f'1/4 writing {args.pairs} synthetic {size[0]}x{size[1]} stereo pairs to {sample}')
    write_sample(sample, pairs=args.pairs, size=size, seed=args.seed,
                 max_disparity_px=args.scene_max_disparity, rate_hz=SAMPLE_RATE_HZ,
                 overwrite=True)

    inference_s = _time_inference(sample, weights, args)
    period_s = PERIOD_PER_INFERENCE * inference_s + 0.2
    rate = 1.0 / (SAMPLE_RATE_HZ * period_s)
    _say(f'2/4 {VARIANT} takes {inference_s * 1e3:.0f} ms per pair here: playing one pair '
         f'every {period_s:.1f} s through stereo_node ({weights})')
    parameters = {'weights': str(weights), 'model': VARIANT, 'max_disparity': args.max_disparity,
                  'device': args.device, 'precision': args.precision, 'threads': args.threads}
    result = run_live(sample, live, node_parameters=parameters, rate=rate,
                      log_dir=out / 'logs',
                      record_topics=('/disparity', '/depth', '/confidence'), overwrite=True)
    if result.node_exit != 0:
        raise BagError(f'stereo_node exited with {result.node_exit}; see {out / "logs"}')

    frames = _frames(sample, live)
    _say(f'3/4 {len(frames)} of {args.pairs} pairs came back from the node; recorded in {live}')
    if len(frames) < args.pairs:
        for name in ('play', 'node', 'record'):
            _say(f'  {name}: {log_tail(result.logs[name], 1)}')
    if not frames:
        raise BagError(f'no disparity came back from the node; see the logs in {out / "logs"}')
    report: EvalReport = evaluate_bag(live, gt_path=sample)

    stamp = sorted(frames)[len(frames) // 2]
    strip = picture_strip(**frames[stamp], trained=trained)
    picture = out / 'strip.png'
    if not cv2.imwrite(str(picture), strip):
        raise OSError(f'cannot write {picture}')
    _say(f'4/4 picture strip (left | disparity | ground truth | error): {picture}')
    for line in report.format().splitlines():
        _say(line)
    if not trained:
        _say('UNTRAINED network: the EPE above only shows that the pipeline runs.')
    _say(f'EPE {report.metrics["epe"]:.3f} px over {report.frames} frames')
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return run(args)
    except (AcvError, OSError) as exc:
        print(f'demo: error: {exc}', file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print('demo: interrupted', file=sys.stderr)
        return 130


if __name__ == '__main__':
    sys.exit(main())
