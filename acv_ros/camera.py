"""The stereo camera model read from two ``sensor_msgs/CameraInfo`` messages.

:class:`StereoCamera` follows the ROS conventions for ``stereo_msgs/DisparityImage``: the
focal length and the baseline come from the *right* projection matrix (``fx = P_R[0]``,
``Tx = P_R[3]``, ``B = -Tx / fx``), and a principal-point difference between the rectified
views (``cx_L - cx_R``) is subtracted from the network's pixel disparity; the left ``P`` gives
the intrinsics that back-project pixels to points. Suspicious calibrations are reported as
:class:`CameraWarning` entries, never as exceptions.

:class:`Rectifier` turns raw (distorted, unrectified) images into the rectified views those
``P`` matrices describe, from each side's ``K``, ``D``, ``R`` and ``P`` (OpenCV's
``initUndistortRectifyMap``, or its fisheye variant for ``equidistant``), as
``stereo_image_proc``'s rectification does. A calibration it cannot use raises a
:class:`~acv_ros.conversions.FrameError` with reason ``'bad_calibration'``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from acv_ros.conversions import FrameError

__all__ = ['DISTORTION_MODELS', 'CameraWarning', 'Rectifier', 'StereoCamera']

# Relative tolerance when comparing the focal lengths and rows of the two rectified views.
_MATCH_RTOL = 1e-3


@dataclass(frozen=True)
class CameraWarning:
    """A suspicious calibration: ``key`` names the check, ``message`` gives the numbers."""

    key: str
    message: str


@dataclass(frozen=True)
class StereoCamera:
    """The quantities the pipeline needs from a rectified stereo calibration.

    ``focal_px`` and ``baseline_m`` are ``f`` and ``t`` of ``DisparityImage`` (``Z = f t / d``);
    ``cx_offset_px = cx_L - cx_R`` is subtracted from the network disparity. ``usable_for_depth``
    is False when ``f`` or ``t`` are not finite and positive: the disparity is still valid, the
    depth is all NaN. ``left_fx_px``, ``left_fy_px``, ``left_cx_px`` and ``left_cy_px`` are the
    left ``P``'s intrinsics (``X = (u - cx) Z / fx``, ``Y = (v - cy) Z / fy``).
    """

    focal_px: float
    baseline_m: float
    cx_offset_px: float
    width: int
    height: int
    warnings: tuple[CameraWarning, ...] = ()
    left_fx_px: float = math.nan
    left_fy_px: float = math.nan
    left_cx_px: float = math.nan
    left_cy_px: float = math.nan

    @property
    def usable_for_depth(self) -> bool:
        return (
            math.isfinite(self.focal_px)
            and math.isfinite(self.baseline_m)
            and self.focal_px > 0.0
            and self.baseline_m > 0.0
        )

    @classmethod
    def from_camera_info(
        cls, left: Any, right: Any, *, image_size: tuple[int, int] | None = None
    ) -> StereoCamera:
        """Build the model from two CameraInfo-like objects (fields ``p``, ``width``, ``height``).

        ``image_size`` is the ``(width, height)`` of the images being matched; a camera_info of
        another size is reported (a zero size in camera_info means "not set" and is skipped).
        """
        warnings: list[CameraWarning] = []
        p_left = _projection(left, 'left', warnings)
        p_right = _projection(right, 'right', warnings)
        fx_right, tx_right = p_right[0], p_right[3]
        fx_left, tx_left = p_left[0], p_left[3]
        cx_left, cx_right = p_left[2], p_right[2]
        cy_left, cy_right = p_left[6], p_right[6]

        if not all(math.isfinite(v) for v in (*p_left, *p_right)):
            warnings.append(
                CameraWarning('non_finite', 'camera_info P contains NaN or inf; depth disabled')
            )
        if not fx_right > 0.0:
            warnings.append(
                CameraWarning(
                    'focal_nonpositive',
                    f'right camera_info fx = P[0] = {fx_right:g} must be positive; depth disabled',
                )
            )
            baseline = math.nan
        else:
            baseline = -tx_right / fx_right
            if not baseline > 0.0:
                warnings.append(
                    CameraWarning(
                        'baseline_nonpositive',
                        f'baseline -Tx/fx = -({tx_right:g})/{fx_right:g} = {baseline:g} m is not '
                        'positive (cameras swapped, or the right P copied from the left?); '
                        'depth disabled',
                    )
                )
        if tx_left != 0.0 and math.isfinite(tx_left):
            warnings.append(
                CameraWarning(
                    'left_tx_nonzero',
                    f'left camera_info Tx = P[3] = {tx_left:g} should be 0 for the left view '
                    '(left and right swapped?)',
                )
            )
        if not _close(fx_left, fx_right):
            warnings.append(
                CameraWarning(
                    'fx_mismatch',
                    f'rectified fx differ: left {fx_left:g}, right {fx_right:g} '
                    '(are the images rectified?)',
                )
            )
        if not _close(cy_left, cy_right):
            warnings.append(
                CameraWarning(
                    'cy_mismatch',
                    f'rectified cy differ: left {cy_left:g}, right {cy_right:g} '
                    '(rows do not correspond; are the images rectified?)',
                )
            )

        info_size = _size(left)
        width, height = image_size if image_size is not None else info_size
        if image_size is not None:
            for side, msg in (('left', left), ('right', right)):
                size = _size(msg)
                if size not in ((0, 0), image_size):
                    warnings.append(
                        CameraWarning(
                            'size_mismatch',
                            f'{side} camera_info is {size[0]}x{size[1]} but the images are '
                            f'{image_size[0]}x{image_size[1]}',
                        )
                    )
        cx_offset = cx_left - cx_right if math.isfinite(cx_left - cx_right) else 0.0
        return cls(
            focal_px=float(fx_right),
            baseline_m=float(baseline),
            cx_offset_px=float(cx_offset),
            width=int(width),
            height=int(height),
            warnings=tuple(warnings),
            left_fx_px=float(fx_left),
            left_fy_px=float(p_left[5]),
            left_cx_px=float(cx_left),
            left_cy_px=float(cy_left),
        )


def _projection(msg: Any, side: str, warnings: list[CameraWarning]) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in msg.p)
    except (AttributeError, TypeError, ValueError):
        values = ()
    if len(values) != 12:
        warnings.append(
            CameraWarning('bad_projection', f'{side} camera_info has no 3x4 projection matrix P')
        )
        return (math.nan,) * 12
    return values


def _size(msg: Any) -> tuple[int, int]:
    try:
        return int(msg.width), int(msg.height)
    except (AttributeError, TypeError, ValueError):
        return 0, 0


def _close(a: float, b: float) -> bool:
    if not (math.isfinite(a) and math.isfinite(b)):
        return True  # reported once as non-finite
    return abs(a - b) <= _MATCH_RTOL * max(abs(a), abs(b), 1.0)


# --- rectification --------------------------------------------------------------------------

#: Distortion models :class:`Rectifier` understands, with their number of coefficients
#: (shorter ``D`` vectors are zero-padded, as OpenCV does).
DISTORTION_MODELS: dict[str, int] = {'plumb_bob': 5, 'rational_polynomial': 8, 'equidistant': 4}
# How far R may be from a rotation (R R^T = I, det R = 1), element-wise.
_ROTATION_ATOL = 1e-3


class Rectifier:
    """Remaps raw stereo pairs into the rectified frame of their camera_info.

    The maps are computed once per calibration (both camera_infos and the image size) and
    again when it changes; :attr:`computed` counts how often. A calibration that cannot be
    used (an unknown distortion model, a ``D`` too long, non-finite or degenerate ``K``,
    ``R`` or ``P``, another size than the images, binning) raises :class:`FrameError`
    ``'bad_calibration'`` for every pair until it changes. Not thread-safe.
    """

    def __init__(self) -> None:
        self.computed = 0
        self._key: tuple[Any, ...] | None = None
        self._maps: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
        self._error: FrameError | None = None

    def rectify(
        self, left: np.ndarray, right: np.ndarray, left_info: Any, right_info: Any
    ) -> tuple[np.ndarray, np.ndarray]:
        """The rectified ``(left, right)`` of a raw pair (same shape and dtype)."""
        height, width = left.shape[:2]
        key = (_calibration_key(left_info), _calibration_key(right_info), width, height)
        if key != self._key:
            self._key, self._maps, self._error = key, (), None
            try:
                self._maps = (_side_maps(left_info, 'left', (width, height)),
                              _side_maps(right_info, 'right', (width, height)))
                self.computed += 1
            except FrameError as exc:
                self._error = exc
        if self._error is not None:
            raise FrameError(self._error.reason, str(self._error))
        (left_map, left_weights), (right_map, right_weights) = self._maps
        return _remap(left, left_map, left_weights), _remap(right, right_map, right_weights)


def _remap(image: np.ndarray, map1: np.ndarray, map2: np.ndarray) -> np.ndarray:
    # Pixels that come from outside the raw image are black, as in stereo_image_proc.
    return cv2.remap(image, map1, map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=0)


def _calibration_key(msg: Any) -> tuple[Any, ...]:
    """What the maps depend on, as hashable values (whatever the message holds)."""
    fields = []
    for name in ('distortion_model', 'd', 'k', 'r', 'p', 'width', 'height', 'binning_x',
                 'binning_y'):
        value = getattr(msg, name, None)
        if isinstance(value, str) or value is None:
            fields.append(value)
        else:
            try:
                fields.append(tuple(float(v) for v in np.ravel(np.asarray(value, dtype=float))))
            except (TypeError, ValueError):
                fields.append(repr(value))
    return tuple(fields)


def _bad(message: str) -> FrameError:
    return FrameError('bad_calibration', message)


def _matrix(msg: Any, name: str, shape: tuple[int, int], side: str) -> np.ndarray:
    try:
        values = np.asarray(getattr(msg, name), dtype=np.float64).reshape(-1)
    except (AttributeError, TypeError, ValueError):
        values = np.zeros(0)
    if values.size != shape[0] * shape[1] or not np.isfinite(values).all():
        raise _bad(f'{side} camera_info {name.upper()} is not {shape[0]}x{shape[1]} finite '
                   'numbers')
    return values.reshape(shape)


def _side_maps(msg: Any, side: str, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.remap`` maps (fixed point) from one raw view to its rectified view."""
    model = str(getattr(msg, 'distortion_model', ''))
    if model not in DISTORTION_MODELS:
        raise _bad(f'{side} camera_info distortion_model {model!r} is not one of '
                   f'{", ".join(DISTORTION_MODELS)}; cannot rectify')
    k = _matrix(msg, 'k', (3, 3), side)
    r = _matrix(msg, 'r', (3, 3), side)
    p = _matrix(msg, 'p', (3, 4), side)
    try:
        d = np.asarray(msg.d, dtype=np.float64).reshape(-1)
    except (AttributeError, TypeError, ValueError):
        d = np.full(1, np.nan)
    count = DISTORTION_MODELS[model]
    if d.size > count or not np.isfinite(d).all():
        raise _bad(f'{side} camera_info D has {d.size} values for {model} (at most {count} '
                   'finite ones)')
    d = np.concatenate([d, np.zeros(count - d.size)])
    if not (k[0, 0] > 0 and k[1, 1] > 0 and p[0, 0] > 0 and p[1, 1] > 0):
        raise _bad(f'{side} camera_info focal lengths must be positive: K fx {k[0, 0]:g}, '
                   f'fy {k[1, 1]:g}; P fx {p[0, 0]:g}, fy {p[1, 1]:g} (uncalibrated camera?)')
    if not (np.allclose(r @ r.T, np.eye(3), atol=_ROTATION_ATOL)
            and abs(np.linalg.det(r) - 1.0) < _ROTATION_ATOL):
        raise _bad(f'{side} camera_info R is not a rotation: {np.round(r, 4).tolist()}')
    info_size = _size(msg)
    if info_size != size:
        raise _bad(f'{side} camera_info is {info_size[0]}x{info_size[1]} but the images are '
                   f'{size[0]}x{size[1]}; rectification needs the calibrated resolution')
    try:
        binning = (int(getattr(msg, 'binning_x', 0)), int(getattr(msg, 'binning_y', 0)))
    except (TypeError, ValueError):
        binning = (-1, -1)
    if max(binning) > 1 or min(binning) < 0:
        raise _bad(f'{side} camera_info binning {binning[0]}x{binning[1]} is not supported')
    init = cv2.fisheye.initUndistortRectifyMap if model == 'equidistant' else (
        cv2.initUndistortRectifyMap)
    try:
        map1, map2 = init(k, d, r, p[:, :3], size, cv2.CV_16SC2)
    except cv2.error as exc:  # a degenerate K or P that the checks above let through
        raise _bad(f'{side} camera_info cannot rectify: {" ".join(str(exc).split())}') from None
    return map1, map2
