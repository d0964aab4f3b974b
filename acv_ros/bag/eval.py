"""``acv-bag eval``: score a bag's ``/disparity`` against its ``/gt/disparity``.

Frames are paired by header stamp. Pixels of the prediction that are marked invalid
(below the message's ``min_disparity``) count as missing: they are outliers in the rate
metrics, excluded from the EPE, and reported as the density. Metrics come from
:func:`acv_core.evaluation.metrics.disparity_metrics` per frame and are averaged over frames; where
the bag has ``/gt/non_occluded`` the same is reported over non-occluded pixels. With
``range_edges`` the metrics are also given by ground-truth disparity range, pooled over the
pixels of every frame (a frame may hold none of a range).
"""

from __future__ import annotations

import argparse
import heapq
import json
import math
from collections.abc import Iterator
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from acv_core.cli.args import parse_ranges
from acv_core.evaluation.evaluate import RangeScore, range_bounds, range_label, ranges_json
from acv_core.evaluation.metrics import METRIC_KEYS, MetricSums, disparity_metrics, valid_mask
from acv_ros.bag.io import BagError, BagReader
from acv_ros.conversions import image_to_array, stamp_to_ns

__all__ = [
    'EvalReport',
    'configure_parser',
    'disparity_to_array',
    'evaluate_bag',
    'run',
]

def float_image_to_array(image: Any) -> np.ndarray:
    """An ``(H, W)`` float32 array from a ``32FC1`` image message (rclpy or rosbags)."""
    encoding = str(image.encoding)
    if encoding != '32FC1':
        raise BagError(f'expected a 32FC1 image, got {encoding!r}')
    height, width, step = int(image.height), int(image.width), int(image.step)
    data = image.data
    if isinstance(data, np.ndarray):
        raw = data.reshape(-1).view(np.uint8)
    else:
        raw = np.frombuffer(bytes(data), dtype=np.uint8)
    if step < 4 * width or raw.size < step * height:
        raise BagError(
            f'32FC1 image of {width}x{height} with step {step} has {raw.size} bytes'
        )
    rows = raw[: step * height].reshape(height, step)[:, : 4 * width]
    dtype = np.dtype('>f4' if int(image.is_bigendian) else '<f4')
    return np.ascontiguousarray(rows).view(dtype).astype(np.float32).reshape(height, width)


def disparity_to_array(msg: Any) -> np.ndarray:
    """A ``stereo_msgs/DisparityImage`` as ``(H, W)`` float32, NaN where invalid."""
    values = float_image_to_array(msg.image)
    invalid = ~np.isfinite(values) | (values < np.float32(msg.min_disparity))
    return np.where(invalid, np.float32(np.nan), values)


@dataclass
class EvalReport:
    """Frame-averaged metrics of one bag (rates in %, EPE in px)."""

    frames: int = 0
    missing_gt: int = 0
    metrics: dict[str, float] = field(default_factory=dict)
    metrics_noc: dict[str, float] = field(default_factory=dict)
    density: float = math.nan
    per_frame: list[dict[str, float]] = field(default_factory=list)
    #: By ground-truth disparity range, pooled over all frames' pixels (``range_edges``).
    ranges: tuple[RangeScore, ...] = ()

    def as_dict(self) -> dict[str, Any]:
        data: dict[str, Any] = {
            'frames': self.frames,
            'frames_without_gt': self.missing_gt,
            'density': self.density,
            'all': self.metrics,
            'noc': self.metrics_noc,
        }
        if self.ranges:
            data['ranges'] = ranges_json(self.ranges)
        return data

    def format(self) -> str:
        def row(name: str, values: dict[str, float]) -> str:
            return (f'{name:<4} EPE {values["epe"]:.3f} px  D1 {values["d1"]:.2f} %  '
                    f'bad1 {values["bad1"]:.2f} %  bad2 {values["bad2"]:.2f} %  '
                    f'bad3 {values["bad3"]:.2f} %')

        lines = [f'{self.frames} frames scored, density {self.density:.2f} %']
        if self.missing_gt:
            lines.append(f'{self.missing_gt} disparity frames had no ground truth')
        lines.append(row('all', self.metrics))
        if self.metrics_noc:
            lines.append(row('noc', self.metrics_noc))
        if self.ranges:
            total = max(1, sum(r.pixels for r in self.ranges))
            lines.append('by ground-truth disparity, pixels of all frames together:')
            for r in self.ranges:
                share = f'{range_label(r.low, r.high):>12} {100.0 * r.pixels / total:5.1f} %'
                lines.append(f'  {share}  ' + (
                    f'EPE {r.metrics["epe"]:.3f} px  bad3 {r.metrics["bad3"]:.2f} %'
                    if r.pixels else 'no pixels'))
        return '\n'.join(lines)


def _mean(rows: list[dict[str, float]]) -> dict[str, float]:
    out: dict[str, float] = {}
    for key in METRIC_KEYS:
        values = [r[key] for r in rows if math.isfinite(r[key])]
        out[key] = float(np.mean(values)) if values else math.nan
    return out


class _Scorer:
    """Scores frames as soon as their prediction, truth (and mask, if any) are all read."""

    def __init__(self, has_noc: bool, range_edges: tuple[float, ...] = ()) -> None:
        self.has_noc = has_noc
        self.by_range = [(low, high, MetricSums()) for low, high in range_bounds(range_edges)]
        self.pending: dict[int, dict[str, np.ndarray]] = {}
        self.rows: list[dict[str, float]] = []
        self.rows_noc: list[dict[str, float]] = []
        self.densities: list[float] = []
        self.per_frame: list[dict[str, float]] = []

    def add(self, stamp: int, kind: str, values: np.ndarray) -> None:
        parts = self.pending.setdefault(stamp, {})
        parts[kind] = values
        if 'pred' in parts and 'gt' in parts and ('noc' in parts or not self.has_noc):
            self.score(stamp, self.pending.pop(stamp))

    def score(self, stamp: int, parts: dict[str, np.ndarray]) -> None:
        pred, gt = parts['pred'], parts['gt']
        if gt.shape != pred.shape:
            raise BagError(
                f'frame {stamp}: disparity is {pred.shape[1]}x{pred.shape[0]}, '
                f'ground truth {gt.shape[1]}x{gt.shape[0]}'
            )
        row = disparity_metrics(pred, gt)
        self.rows.append(row)
        for low, high, sums in self.by_range:
            sums.add(pred, gt, (gt > low) & (gt <= high))
        valid = valid_mask(gt)
        if valid.any():
            self.densities.append(100.0 * float(np.isfinite(pred[valid]).mean()))
        frame = {'stamp_ns': float(stamp), **row}
        if 'noc' in parts:
            row_noc = disparity_metrics(pred, gt, parts['noc'])
            self.rows_noc.append(row_noc)
            frame.update({f'noc_{k}': v for k, v in row_noc.items()})
        self.per_frame.append(frame)

    def finish(self) -> int:
        """Score what waits only for a mask; returns the predictions without ground truth."""
        missing = 0
        for stamp in sorted(self.pending):
            parts = self.pending.pop(stamp)
            if 'pred' in parts and 'gt' in parts:
                self.score(stamp, parts)
            elif 'pred' in parts:
                missing += 1
        self.per_frame.sort(key=lambda f: f['stamp_ns'])
        return missing


def _stream(bag: BagReader, kinds: dict[str, str]) -> Iterator[tuple[int, str, np.ndarray]]:
    """``(log time, kind, values)`` of the ``kinds`` topics that the bag has."""
    for message in bag.messages([t for t in kinds if t in bag.topics]):
        msg = bag.deserialize(message)
        kind = kinds[message.topic]
        values = image_to_array(msg).pixels > 0 if kind == 'noc' else disparity_to_array(msg)
        yield stamp_to_ns(msg.header.stamp), kind, values


def evaluate_bag(
    path: str | Path,
    *,
    gt_path: str | Path | None = None,
    disparity_topic: str = '/disparity',
    gt_topic: str = '/gt/disparity',
    noc_topic: str = '/gt/non_occluded',
    range_edges: tuple[float, ...] = (),
) -> EvalReport:
    """Score every ``disparity_topic`` frame that has a ground-truth frame of the same stamp.

    The ground truth is read from ``gt_path`` when given (e.g. the sample bag that was
    processed), else from the same bag. Frames are scored as soon as both halves are read.
    ``range_edges`` (increasing, px) adds the metrics by ground-truth range (0, e1], ...,
    (en, inf), pooled over all frames.
    """
    truth_kinds = {gt_topic: 'gt', noc_topic: 'noc'}
    with ExitStack() as stack:
        bag = stack.enter_context(BagReader(path))
        if gt_path is None:
            bag.require_topics([disparity_topic, gt_topic])
            truth = bag
            streams = [_stream(bag, {disparity_topic: 'pred', **truth_kinds})]
        else:
            bag.require_topics([disparity_topic])
            truth = stack.enter_context(BagReader(gt_path))
            truth.require_topics([gt_topic])
            streams = [_stream(bag, {disparity_topic: 'pred'}), _stream(truth, truth_kinds)]
        scorer = _Scorer(noc_topic in truth.topics, range_edges)
        # Both bags hold the frames in the same order: merging by stamp keeps few waiting.
        for stamp, kind, values in heapq.merge(*streams, key=lambda item: item[0]):
            scorer.add(stamp, kind, values)
    report = EvalReport(missing_gt=scorer.finish(), per_frame=scorer.per_frame)
    report.frames = len(scorer.rows)
    if not scorer.rows:
        raise BagError(f'{path}: no {disparity_topic} frame has a {gt_topic} frame of its stamp')
    report.metrics = _mean(scorer.rows)
    report.metrics_noc = _mean(scorer.rows_noc) if scorer.rows_noc else {}
    report.density = float(np.mean(scorer.densities)) if scorer.densities else math.nan
    report.ranges = tuple(RangeScore(low, high, sums.pixels, sums.metrics())
                          for low, high, sums in scorer.by_range)
    return report


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('bag', type=Path, help='bag with the disparity (and ground truth)')
    parser.add_argument('--gt-bag', type=Path, metavar='BAG',
                        help='read the ground truth from this bag instead')
    parser.add_argument('--disparity-topic', default='/disparity', metavar='TOPIC')
    parser.add_argument('--gt-topic', default='/gt/disparity', metavar='TOPIC')
    parser.add_argument('--noc-topic', default='/gt/non_occluded', metavar='TOPIC')
    parser.add_argument('--ranges', type=parse_ranges, default=(), metavar='PX,PX,...',
                        help='also score by ground-truth disparity range, split at these '
                             'values (e.g. 24,48,96: 0-24, 24-48, 48-96, > 96 px)')
    parser.add_argument('--json', action='store_true', help='print the report as JSON')
    parser.add_argument('--per-frame', action='store_true', help='also list every frame')


def run(args: argparse.Namespace) -> int:
    report = evaluate_bag(args.bag, gt_path=args.gt_bag, disparity_topic=args.disparity_topic,
                          gt_topic=args.gt_topic, noc_topic=args.noc_topic,
                          range_edges=args.ranges)
    if args.json:
        data = report.as_dict()
        if args.per_frame:
            data['per_frame'] = report.per_frame
        print(json.dumps(data, indent=2))
        return 0
    print(report.format())
    if args.per_frame:
        for frame in report.per_frame:
            stamp = int(frame['stamp_ns'])
            print(f'  {stamp // 1_000_000_000}.{stamp % 1_000_000_000:09d}  '
                  f'EPE {frame["epe"]:.3f}  D1 {frame["d1"]:.2f} %')
    return 0
