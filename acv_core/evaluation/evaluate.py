"""Scoring methods against ground truth on the same pixels: overall, per disparity range, per
region, per confidence threshold and per pair, and the tables and pictures of the scores.

Every pixel with valid ground truth (finite and > 0) is scored. The network gives a
disparity everywhere; SGBM's holes are filled from their row neighbours
(:func:`acv_core.inference.sgbm.fill_row_holes`), so that no method is excused from hard
pixels.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from acv_core.datasets.files import colorize_disparity
from acv_core.datasets.pairs import EvalPair
from acv_core.errors import InputError
from acv_core.evaluation.metrics import disparity_metrics, valid_mask
from acv_core.evaluation.regions import REGION_NAMES, region_labels
from acv_core.types import FloatImage

__all__ = [
    'ConfidenceScore',
    'MethodScore',
    'PairScore',
    'Prediction',
    'RangeScore',
    'RegionScore',
    'comparison_picture',
    'evaluate',
    'finite_metrics',
    'format_confidence_table',
    'format_pair_table',
    'format_range_table',
    'format_region_table',
    'format_table',
    'range_bounds',
    'range_label',
    'ranges_json',
]



@dataclass(frozen=True)
class RangeScore:
    """Metrics of one method on the pixels whose ground truth lies in ``(low, high]`` px."""

    low: float
    high: float
    pixels: int
    metrics: dict[str, float]


@dataclass(frozen=True)
class RegionScore:
    """Metrics of one method on the pixels of one region of the ground truth
    (:data:`REGION_NAMES`, :func:`region_labels`)."""

    name: str
    pixels: int
    metrics: dict[str, float]


@dataclass(frozen=True)
class ConfidenceScore:
    """Metrics of one method on the scored pixels whose confidence is at least
    ``threshold``, and the share of the scored pixels that kept (``density``, %)."""

    threshold: float
    pixels: int
    density: float
    metrics: dict[str, float]


@dataclass(frozen=True)
class Prediction:
    """What a method gives for a pair: a dense disparity and, where it has one, a
    confidence in [0, 1] of the same shape (the network's; SGBM's is 1 where it matched
    and 0 where the hole filling set the value)."""

    disparity: FloatImage
    confidence: FloatImage | None = None


@dataclass(frozen=True)
class PairScore:
    """Metrics of one method on one pair's valid ground-truth pixels (NaN where none)."""

    name: str
    pixels: int
    metrics: dict[str, float]


@dataclass(frozen=True)
class MethodScore:
    """Metrics of one method over a dataset (rates in %), its mean time per pair, the same
    metrics by ground-truth disparity range where ranges were asked for, and per pair."""

    method: str
    metrics: dict[str, float]
    ms_per_pair: float
    pixels: int
    ranges: tuple[RangeScore, ...] = ()
    pairs: tuple[PairScore, ...] = ()
    confidence: tuple[ConfidenceScore, ...] = ()
    regions: tuple[RegionScore, ...] = ()


# --------------------------------------------------------------------------------------
# Scoring


Method = Callable[[EvalPair], 'npt.NDArray[np.float32] | Prediction']


def evaluate(pairs: Sequence[EvalPair], methods: dict[str, Method], *,
             range_edges: Sequence[float] = (),
             confidence_thresholds: Sequence[float] = (),
             regions: bool = False) -> list[MethodScore]:
    """Score every method on the valid ground-truth pixels of all pairs together, and on
    each pair alone (:attr:`MethodScore.pairs`).

    ``range_edges`` (increasing, px) also scores each method on the pixels whose ground
    truth lies in ``(0, e1]``, ``(e1, e2]``, ... and ``(en, inf)``. ``confidence_thresholds``
    also scores each method that gives a confidence (a :class:`Prediction` with one) on the
    scored pixels whose confidence is at least each threshold: what a confidence threshold
    keeps, and how good that is. ``regions`` also scores each method in each region of the
    ground truth (:func:`region_labels`).
    """
    if not pairs:
        raise InputError('no pairs to evaluate')
    gt = np.concatenate([p.disparity.ravel() for p in pairs])
    valid = int(valid_mask(gt).sum())
    inside = [(low, high, valid_mask(gt, (gt > low) & (gt <= high)))
              for low, high in range_bounds(range_edges)]
    in_region: list[tuple[str, npt.NDArray[np.bool_]]] = []
    if regions:
        labels = np.concatenate([region_labels(p.left, p.disparity).ravel() for p in pairs])
        in_region = [(name, labels == index) for index, name in enumerate(REGION_NAMES)]
    scores = []
    for name, method in methods.items():
        preds = []
        confidences: list[FloatImage] | None = []
        elapsed = 0.0
        for pair in pairs:
            start = time.perf_counter()
            given = method(pair)
            elapsed += time.perf_counter() - start
            out = given if isinstance(given, Prediction) else Prediction(given)
            pred = np.asarray(out.disparity, dtype=np.float32)
            if pred.shape != pair.disparity.shape:
                raise InputError(f'{name}: prediction {pred.shape} for {pair.name} does not '
                                 f'match its ground truth {pair.disparity.shape}')
            preds.append(pred.ravel())
            if out.confidence is None or confidences is None:
                confidences = None
            else:
                conf = np.asarray(out.confidence, dtype=np.float32)
                if conf.shape != pred.shape:
                    raise InputError(f'{name}: confidence {conf.shape} for {pair.name} does '
                                     f'not match its prediction {pred.shape}')
                confidences.append(conf.ravel())
        elapsed_ms = elapsed * 1000.0 / len(pairs)
        per_pair = tuple(
            PairScore(pair.name, int(valid_mask(pair.disparity).sum()),
                      disparity_metrics(pred, pair.disparity.ravel()))
            for pair, pred in zip(pairs, preds, strict=True))
        pred_all = np.concatenate(preds)
        metrics = disparity_metrics(pred_all, gt)
        ranges = []
        for low, high, mask in inside:
            ranges.append(RangeScore(low, high, int(mask.sum()),
                                     disparity_metrics(pred_all, gt, mask)))
        kept = []
        if confidence_thresholds and confidences is not None:
            conf_all = np.concatenate(confidences)
            for threshold in confidence_thresholds:
                mask = valid_mask(gt, conf_all >= np.float32(threshold))
                count = int(mask.sum())
                kept.append(ConfidenceScore(float(threshold), count,
                                            100.0 * count / valid if valid else math.nan,
                                            disparity_metrics(pred_all, gt, mask)))
        by_region = tuple(RegionScore(region, int(mask.sum()),
                                      disparity_metrics(pred_all, gt, mask))
                          for region, mask in in_region)
        scores.append(MethodScore(name, metrics, elapsed_ms, valid, tuple(ranges), per_pair,
                                  tuple(kept), by_region))
    return scores


def format_table(scores: Sequence[MethodScore], *, title: str) -> str:
    """A Markdown table of the scores."""
    lines = [title, '',
             '| method | EPE (px) | D1 (%) | bad-1 (%) | bad-2 (%) | bad-3 (%) | ms / pair |',
             '|---|---:|---:|---:|---:|---:|---:|']
    for s in scores:
        m = s.metrics
        lines.append(f'| {s.method} | {m["epe"]:.3f} | {m["d1"]:.2f} | {m["bad1"]:.2f} | '
                     f'{m["bad2"]:.2f} | {m["bad3"]:.2f} | {s.ms_per_pair:.0f} |')
    return '\n'.join(lines)


def range_bounds(range_edges: Sequence[float]) -> list[tuple[float, float]]:
    """``(low, high]`` ground-truth ranges split at ``range_edges``: (0, e1], ..., (en, inf);
    none for no edges."""
    if not range_edges:
        return []
    return list(itertools.pairwise([0.0, *(float(e) for e in range_edges), math.inf]))


def range_label(low: float, high: float) -> str:
    """``'24-48 px'``, or ``'> 96 px'`` for the open end."""
    return f'> {low:g} px' if math.isinf(high) else f'{low:g}-{high:g} px'


def ranges_json(ranges: Sequence[RangeScore]) -> list[dict[str, Any]]:
    """Range scores for JSON, which has no NaN or infinity: an empty range's metrics and
    the open end are null."""
    return [{'low_px': r.low, 'high_px': None if math.isinf(r.high) else r.high,
             'pixels': r.pixels,
             **finite_metrics(r.metrics)}
            for r in ranges]


def _split_table(scores: Sequence[MethodScore], field: str, *, by: str, needs: str,
                 label: Callable[[Any], str]) -> str:
    """A Markdown table of EPE / bad-3 in each part of a split of the scored pixels (the
    scores' ``field``), with each part's share of them; empty parts show -."""
    if not scores or not getattr(scores[0], field):
        raise InputError(f'no scores by {field[:-1]}: evaluate with {needs}')
    parts: Sequence[RangeScore | RegionScore] = getattr(scores[0], field)
    total = max(1, sum(p.pixels for p in parts))
    lines = [f'EPE (px) / bad-3 (%) by {by}', '',
             '| method | ' + ' | '.join(label(p) for p in parts) + ' |',
             '|---|' + '---:|' * len(parts),
             '| share of pixels | ' + ' | '.join(f'{100.0 * p.pixels / total:.1f} %'
                                                for p in parts) + ' |']
    for s in scores:
        cells = [f'{p.metrics["epe"]:.2f} / {p.metrics["bad3"]:.1f}' if p.pixels else '-'
                 for p in getattr(s, field)]
        lines.append(f'| {s.method} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


def format_range_table(scores: Sequence[MethodScore]) -> str:
    """A Markdown table of EPE / bad-3 by ground-truth disparity range (``evaluate`` with
    ``range_edges``), with each range's share of the scored pixels; empty ranges show -."""
    return _split_table(scores, 'ranges', by='ground-truth disparity', needs='range_edges',
                        label=lambda r: range_label(r.low, r.high))


def format_region_table(scores: Sequence[MethodScore]) -> str:
    """A Markdown table of EPE / bad-3 by region of the ground truth (``evaluate`` with
    ``regions``), with each region's share of the scored pixels; empty regions show -."""
    return _split_table(scores, 'regions', by='region of the ground truth',
                        needs='regions=True', label=lambda r: r.name)


def comparison_picture(pair: EvalPair, predictions: dict[str, npt.NDArray[np.float32]], *,
                       max_width_px: int = 1000) -> npt.NDArray[np.uint8]:
    """A BGR grid, two tiles a row: the left image, each prediction, then the ground truth.

    Every disparity is coloured on the same scale (0 to the largest ground-truth disparity)
    and labelled; unknown ground truth is black. Tiles are shrunk so that a row fits in
    ``max_width_px``.
    """
    gt = pair.disparity
    known = np.isfinite(gt) & (gt > 0)
    top = float(gt[known].max()) if known.any() else None
    tiles = [('left', cv2.cvtColor(pair.left, cv2.COLOR_RGB2BGR))]
    tiles += [(name, colorize_disparity(d, max_disparity_px=top))
              for name, d in predictions.items()]
    tiles.append(('ground truth', colorize_disparity(np.where(known, gt, 0.0), known,
                                                     max_disparity_px=top)))
    if len(tiles) % 2:
        tiles.append(('', np.zeros_like(tiles[0][1])))
    h, w = gt.shape
    scale = min(1.0, max_width_px / (2 * w))
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    shown = []
    for label, tile in tiles:
        small = cv2.resize(tile, size, interpolation=cv2.INTER_AREA) if scale < 1.0 else tile
        small = np.ascontiguousarray(small)
        if label:
            for colour, thickness in (((0, 0, 0), 4), ((255, 255, 255), 1)):
                cv2.putText(small, label, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, colour,
                            thickness, cv2.LINE_AA)
        shown.append(small)
    rows = [np.concatenate(shown[i:i + 2], axis=1) for i in range(0, len(shown), 2)]
    return np.concatenate(rows, axis=0)


def format_confidence_table(scores: Sequence[MethodScore]) -> str:
    """A Markdown table of what each confidence threshold keeps (the share of the scored
    pixels) and its EPE / bad-3 there, for the methods that give a confidence."""
    rated = [s for s in scores if s.confidence]
    if not rated:
        raise InputError('no scores by confidence: evaluate with confidence_thresholds and '
                         'methods that give a confidence')
    thresholds = [c.threshold for c in rated[0].confidence]
    lines = ['kept pixels (%): EPE (px) / bad-3 (%) by confidence threshold', '',
             '| method | ' + ' | '.join(f'>= {t:g}' for t in thresholds) + ' |',
             '|---|' + '---:|' * len(thresholds)]
    for s in rated:
        cells = [f'{c.density:.1f}: {c.metrics["epe"]:.2f} / {c.metrics["bad3"]:.1f}'
                 if c.pixels else f'{c.density:.1f}: -' for c in s.confidence]
        lines.append(f'| {s.method} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


def format_pair_table(scores: Sequence[MethodScore]) -> str:
    """A Markdown table of EPE / bad-3 of each method on each pair, with its scored pixels;
    pairs without valid ground truth show -."""
    if not scores:
        raise InputError('no scores to show')
    lines = ['EPE (px) / bad-3 (%) per pair', '',
             '| pair | scored pixels | ' + ' | '.join(s.method for s in scores) + ' |',
             '|---|---:|' + '---:|' * len(scores)]
    for row in zip(*(s.pairs for s in scores), strict=True):
        cells = [f'{p.metrics["epe"]:.2f} / {p.metrics["bad3"]:.1f}' if p.pixels else '-'
                 for p in row]
        lines.append(f'| {row[0].name} | {row[0].pixels} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)

def finite_metrics(metrics: dict[str, float]) -> dict[str, float | None]:
    """Metrics for JSON, which has no NaN: undefined ones are null."""
    return {k: (v if math.isfinite(v) else None) for k, v in metrics.items()}
