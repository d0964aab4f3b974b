"""Disparity metrics against values worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from acv_core.errors import InputError
from acv_core.evaluation.metrics import (
    MetricSums,
    bad_pixel_rate,
    d1,
    disparity_metrics,
    epe,
    valid_mask,
)

# Ground truth with two invalid pixels (0 = no measurement, nan) and six valid ones.
GT = np.array(
    [
        [10.0, 20.0, 0.0, 100.0],
        [50.0, np.nan, 4.0, 80.0],
    ],
    dtype=np.float32,
)
PRED = np.array(
    [
        [10.5, 22.5, 7.0, 104.5],
        [50.0, 3.0, 7.5, 83.5],
    ],
    dtype=np.float32,
)
# Errors at the six valid pixels, in reading order:
#   (10 -> 10.5) 0.5, (20 -> 22.5) 2.5, (100 -> 104.5) 4.5, (50 -> 50) 0.0, (4 -> 7.5) 3.5,
#   (80 -> 83.5) 3.5
# EPE = (0.5 + 2.5 + 4.5 + 0 + 3.5 + 3.5) / 6 = 14.5 / 6
# bad1 (> 1 px): 2.5, 4.5, 3.5, 3.5 -> 4/6;  bad2: the same 4/6
# bad3 (> 3 px): 4.5, 3.5, 3.5 -> 3/6
# D1 (> 3 px and > 5 % of truth): 4.5 > 5.0? no; 3.5 > 0.2 yes; 3.5 > 4.0 no -> 1/6


def test_valid_mask_excludes_zero_and_nan() -> None:
    expected = np.array([[True, True, False, True], [True, False, True, True]])
    np.testing.assert_array_equal(valid_mask(GT), expected)


def test_golden_values() -> None:
    assert epe(PRED, GT) == pytest.approx(14.5 / 6)
    assert bad_pixel_rate(PRED, GT, 1.0) == pytest.approx(100 * 4 / 6)
    assert bad_pixel_rate(PRED, GT, 2.0) == pytest.approx(100 * 4 / 6)
    assert bad_pixel_rate(PRED, GT, 3.0) == pytest.approx(100 * 3 / 6)
    assert d1(PRED, GT) == pytest.approx(100 * 1 / 6)


def test_disparity_metrics_keys_and_values() -> None:
    metrics = disparity_metrics(PRED, GT)
    assert set(metrics) == {'epe', 'd1', 'bad1', 'bad2', 'bad3'}
    assert metrics['epe'] == pytest.approx(14.5 / 6)
    assert metrics['d1'] == pytest.approx(100 / 6)
    assert metrics['bad3'] == pytest.approx(50.0)


def test_threshold_is_strict() -> None:
    # An error of exactly 3 px is not "more than 3 px".
    gt = np.array([10.0, 10.0])
    pred = np.array([13.0, 13.25])
    assert bad_pixel_rate(pred, gt, 3.0) == pytest.approx(50.0)
    # D1 with a large disparity: 4.5 px error on 100 px is > 3 px but not > 5 px (5 %),
    # 5.75 px is both.
    assert d1(np.array([104.5]), np.array([100.0])) == 0.0
    assert d1(np.array([105.75]), np.array([100.0])) == 100.0


def test_user_mask() -> None:
    mask = np.array([[True, True, True, True], [False, False, False, False]])
    # Valid: 10, 20, 100 with errors 0.5, 2.5, 4.5.
    assert epe(PRED, GT, mask) == pytest.approx(7.5 / 3)
    assert bad_pixel_rate(PRED, GT, 3.0, mask) == pytest.approx(100 / 3)
    assert d1(PRED, GT, mask) == 0.0


def test_non_finite_prediction_is_an_outlier_not_skipped() -> None:
    gt = np.array([10.0, 10.0, 10.0, 10.0])
    pred = np.array([10.0, np.nan, np.inf, 10.5])
    assert bad_pixel_rate(pred, gt, 1.0) == pytest.approx(50.0)
    assert d1(pred, gt) == pytest.approx(50.0)
    assert epe(pred, gt) == pytest.approx(0.25)  # mean over the finite predictions


def test_no_valid_pixel_gives_nan() -> None:
    gt = np.zeros((3, 3))
    for value in disparity_metrics(np.ones((3, 3)), gt).values():
        assert math.isnan(value)


def test_shape_mismatch_raises() -> None:
    with pytest.raises(InputError, match=r'same shape.*\(2, 4\).*\(4, 2\)'):
        epe(np.zeros((2, 4)), np.zeros((4, 2)))
    with pytest.raises(InputError, match='mask'):
        d1(PRED, GT, np.ones((3, 3), dtype=bool))
    with pytest.raises(InputError, match='mask'):
        valid_mask(GT, np.ones((1, 4), dtype=bool))


def test_negative_threshold_raises() -> None:
    with pytest.raises(InputError, match='threshold_px'):
        bad_pixel_rate(PRED, GT, -1.0)


def test_metric_sums_pool_parts_like_one_array() -> None:
    rng = np.random.default_rng(3)
    preds, gts, masks = [], [], []
    sums = MetricSums()
    assert all(math.isnan(v) for v in sums.metrics().values())
    for size in (50, 1, 200):
        gt = rng.uniform(0.0, 80.0, size)
        gt[rng.random(size) < 0.2] = np.nan  # unknown truth
        pred = gt + rng.normal(0.0, 3.0, size)
        pred[rng.random(size) < 0.1] = np.inf  # missing predictions: outliers, not in EPE
        mask = rng.random(size) < 0.8
        sums.add(pred, gt, mask)
        preds.append(pred)
        gts.append(gt)
        masks.append(mask)
    pred_all, gt_all, mask_all = (np.concatenate(x) for x in (preds, gts, masks))
    expected = {'epe': epe(pred_all, gt_all, mask_all), 'd1': d1(pred_all, gt_all, mask_all),
                **{f'bad{n}': bad_pixel_rate(pred_all, gt_all, float(n), mask_all)
                   for n in (1, 2, 3)}}
    assert sums.pixels == int(valid_mask(gt_all, mask_all).sum())
    assert list(sums.metrics()) == list(expected)
    for key, value in expected.items():
        assert sums.metrics()[key] == pytest.approx(value, rel=1e-12), key
