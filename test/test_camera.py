"""StereoCamera: f and t from the right P, the principal-point offset, calibration warnings."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from test_node_support import BASELINE_M, CX_LEFT, CX_RIGHT, FX, plain_infos, projection, ros_infos

from acv_ros.camera import StereoCamera


def keys(camera: StereoCamera) -> set[str]:
    return {w.key for w in camera.warnings}


def test_realistic_calibration() -> None:
    left, right = plain_infos(160, 96)
    camera = StereoCamera.from_camera_info(left, right, image_size=(160, 96))
    assert camera.focal_px == FX
    assert camera.baseline_m == pytest.approx(BASELINE_M)
    assert camera.cx_offset_px == CX_LEFT - CX_RIGHT
    assert (camera.width, camera.height) == (160, 96)
    assert camera.warnings == ()
    assert camera.usable_for_depth


def test_rclpy_camera_info() -> None:
    left, right = ros_infos(160, 96)
    camera = StereoCamera.from_camera_info(left, right, image_size=(160, 96))
    assert camera.baseline_m == pytest.approx(BASELINE_M)
    assert camera.warnings == ()


def test_baseline_read_from_the_right_p_not_the_left() -> None:
    left, right = plain_infos(160, 96, baseline_m=0.12)
    left.p = np.array(projection(CX_LEFT, 0.0))  # the left P always has Tx = 0
    camera = StereoCamera.from_camera_info(left, right)
    assert camera.baseline_m == pytest.approx(0.12)


def test_zero_baseline_warns_and_disables_depth() -> None:
    left, right = plain_infos(160, 96)
    right.p = np.array(projection(CX_RIGHT, 0.0))  # copied from the left
    camera = StereoCamera.from_camera_info(left, right)
    assert 'baseline_nonpositive' in keys(camera)
    assert not camera.usable_for_depth
    message = next(w.message for w in camera.warnings if w.key == 'baseline_nonpositive')
    assert '0 m' in message and '120' in message


def test_swapped_cameras_warn_twice() -> None:
    left, right = plain_infos(160, 96)
    camera = StereoCamera.from_camera_info(right, left)
    assert {'baseline_nonpositive', 'left_tx_nonzero'} <= keys(camera)
    assert camera.baseline_m == pytest.approx(0.0)


@pytest.mark.parametrize(
    ('left_p', 'right_p', 'key'),
    [
        (projection(CX_LEFT, 0.0, fx=FX * 1.1), projection(CX_RIGHT, -FX * 0.5), 'fx_mismatch'),
        (projection(CX_LEFT, 0.0, cy=50.0), projection(CX_RIGHT, -FX * 0.5), 'cy_mismatch'),
        (projection(CX_LEFT, 0.0), projection(CX_RIGHT, -FX * 0.5, fx=0.0), 'focal_nonpositive'),
        (projection(CX_LEFT, 0.0), [math.nan] * 12, 'non_finite'),
        (projection(CX_LEFT, 0.0), [1.0, 2.0], 'bad_projection'),
    ],
)
def test_suspicious_calibrations_warn_never_raise(left_p, right_p, key: str) -> None:
    left, right = plain_infos(160, 96)
    left.p, right.p = np.array(left_p), np.array(right_p)
    camera = StereoCamera.from_camera_info(left, right, image_size=(160, 96))
    assert key in keys(camera)
    assert math.isfinite(camera.cx_offset_px)


def test_size_mismatch_warns_and_zero_size_is_unset() -> None:
    left, right = plain_infos(320, 192)
    camera = StereoCamera.from_camera_info(left, right, image_size=(160, 96))
    assert 'size_mismatch' in keys(camera)
    assert any('320x192' in w.message and '160x96' in w.message for w in camera.warnings)
    left.width = left.height = right.width = right.height = 0
    camera = StereoCamera.from_camera_info(left, right, image_size=(160, 96))
    assert camera.warnings == ()


def test_garbage_objects_do_not_raise() -> None:
    camera = StereoCamera.from_camera_info(SimpleNamespace(), None, image_size=(8, 8))
    assert not camera.usable_for_depth
    assert 'bad_projection' in keys(camera)
