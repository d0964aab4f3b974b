"""The rectified stereo camera model read from two ``sensor_msgs/CameraInfo`` messages.

Follows the ROS conventions for ``stereo_msgs/DisparityImage``: the focal length and the
baseline come from the *right* projection matrix (``fx = P_R[0]``, ``Tx = P_R[3]``,
``B = -Tx / fx``), and a principal-point difference between the rectified views
(``cx_L - cx_R``) is subtracted from the network's pixel disparity. Suspicious calibrations
are reported as :class:`CameraWarning` entries, never as exceptions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

__all__ = ['CameraWarning', 'StereoCamera']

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
    depth is all NaN.
    """

    focal_px: float
    baseline_m: float
    cx_offset_px: float
    width: int
    height: int
    warnings: tuple[CameraWarning, ...] = ()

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
