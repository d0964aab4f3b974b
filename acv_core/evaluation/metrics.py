"""Disparity error metrics: end-point error, KITTI D1 and bad-N pixel rates.

All functions take NumPy arrays of the same shape (any number of dimensions) and score only
the *valid* pixels: ground truth finite and strictly positive (0 means "no measurement" in
KITTI's PNGs), the prediction finite, and ``mask`` true where one is given. A prediction that
is not finite where ground truth exists is not silently skipped: it counts as an outlier for
the rate metrics and is excluded from the EPE mean only (an infinite error has no mean).

Rates are returned in percent, as the KITTI benchmark reports them. When no pixel is valid
every metric is ``nan``.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from acv_core.errors import InputError

__all__ = [
    'D1_ABSOLUTE_PX',
    'D1_RELATIVE',
    'METRIC_KEYS',
    'MetricSums',
    'bad_pixel_rate',
    'd1',
    'disparity_metrics',
    'epe',
    'valid_mask',
]

#: KITTI 2015 D1 outlier: error above 3 px ...
D1_ABSOLUTE_PX = 3.0
#: ... and above 5 % of the true disparity.
D1_RELATIVE = 0.05
#: The keys of :func:`disparity_metrics`, in order.
METRIC_KEYS = ('epe', 'd1', 'bad1', 'bad2', 'bad3')
#: The bad-N rates and their thresholds (px; an error strictly above counts).
_BAD_THRESHOLDS_PX = {'bad1': 1.0, 'bad2': 2.0, 'bad3': 3.0}

ArrayLike = npt.ArrayLike
BoolArray = npt.NDArray[np.bool_]
FloatArray = npt.NDArray[np.float64]


def _as_arrays(pred: ArrayLike, gt: ArrayLike) -> tuple[FloatArray, FloatArray]:
    pred_a = np.asarray(pred, dtype=np.float64)
    gt_a = np.asarray(gt, dtype=np.float64)
    if pred_a.shape != gt_a.shape:
        raise InputError(
            f'prediction and ground truth must have the same shape: '
            f'got {pred_a.shape} and {gt_a.shape}'
        )
    return pred_a, gt_a


def valid_mask(gt: ArrayLike, mask: ArrayLike | None = None) -> BoolArray:
    """Pixels with a measurement: ground truth finite and > 0, and ``mask`` where given."""
    gt_a = np.asarray(gt, dtype=np.float64)
    valid: BoolArray = np.isfinite(gt_a) & (gt_a > 0)
    if mask is not None:
        mask_a = np.asarray(mask, dtype=bool)
        if mask_a.shape != gt_a.shape:
            raise InputError(
                f'mask must have the shape of the ground truth {gt_a.shape}: got {mask_a.shape}'
            )
        valid &= mask_a
    return valid


def _errors(
    pred: ArrayLike, gt: ArrayLike, mask: ArrayLike | None
) -> tuple[FloatArray, FloatArray]:
    """Absolute errors and true disparities at valid pixels (non-finite predictions -> inf)."""
    pred_a, gt_a = _as_arrays(pred, gt)
    valid = valid_mask(gt_a, mask)
    err = np.abs(pred_a[valid] - gt_a[valid])
    err[~np.isfinite(err)] = np.inf
    return err, gt_a[valid]


def _d1_outliers(err: FloatArray, true: FloatArray) -> BoolArray:
    outlier: BoolArray = (err > D1_ABSOLUTE_PX) & (err > D1_RELATIVE * true)
    return outlier


def epe(pred: ArrayLike, gt: ArrayLike, mask: ArrayLike | None = None) -> float:
    """Mean absolute disparity error in pixels over valid pixels with a finite prediction."""
    err, _ = _errors(pred, gt, mask)
    err = err[np.isfinite(err)]
    return float(err.mean()) if err.size else math.nan


def bad_pixel_rate(
    pred: ArrayLike, gt: ArrayLike, threshold_px: float, mask: ArrayLike | None = None
) -> float:
    """Percentage of valid pixels whose error is strictly greater than ``threshold_px``."""
    if not threshold_px >= 0:
        raise InputError(f'threshold_px must be >= 0: got {threshold_px}')
    err, _ = _errors(pred, gt, mask)
    return float(100.0 * np.mean(err > threshold_px)) if err.size else math.nan


def d1(pred: ArrayLike, gt: ArrayLike, mask: ArrayLike | None = None) -> float:
    """KITTI D1: percentage of valid pixels with error > 3 px **and** > 5 % of the truth."""
    err, true = _errors(pred, gt, mask)
    if not err.size:
        return math.nan
    return float(100.0 * np.mean(_d1_outliers(err, true)))


def disparity_metrics(
    pred: ArrayLike, gt: ArrayLike, mask: ArrayLike | None = None
) -> dict[str, float]:
    """All metrics at once: keys :data:`METRIC_KEYS`, ``epe`` in px, the rates in %."""
    sums = MetricSums()
    sums.add(pred, gt, mask)
    return sums.metrics()


class MetricSums:
    """The metrics pooled over pixels that arrive in parts (frames of a bag).

    Keeps counts only, so any number of frames can be added; ``metrics()`` is
    :func:`disparity_metrics` of all the added parts concatenated.
    """

    def __init__(self) -> None:
        self.pixels = 0
        self._finite = 0
        self._error_sum = 0.0
        self._over = dict.fromkeys(_BAD_THRESHOLDS_PX, 0)
        self._d1 = 0

    def add(self, pred: ArrayLike, gt: ArrayLike, mask: ArrayLike | None = None) -> None:
        err, true = _errors(pred, gt, mask)
        finite = np.isfinite(err)
        self.pixels += int(err.size)
        self._finite += int(finite.sum())
        self._error_sum += float(err[finite].sum())
        for key, threshold in _BAD_THRESHOLDS_PX.items():
            self._over[key] += int((err > threshold).sum())
        self._d1 += int(_d1_outliers(err, true).sum())

    def metrics(self) -> dict[str, float]:
        """The keys of :func:`disparity_metrics`; ``nan`` while no valid pixel was added."""
        if not self.pixels:
            return dict.fromkeys(METRIC_KEYS, math.nan)
        rate = 100.0 / self.pixels
        return {
            'epe': self._error_sum / self._finite if self._finite else math.nan,
            'd1': self._d1 * rate,
            **{key: count * rate for key, count in self._over.items()},
        }
