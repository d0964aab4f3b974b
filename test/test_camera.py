"""StereoCamera: f and t from the right P, the principal-point offset, calibration warnings;
Rectifier: a known distortion undone for each model, maps cached per calibration, refusals."""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from test_node_support import (
    BASELINE_M,
    CX_LEFT,
    CX_RIGHT,
    CY,
    DISTORTIONS,
    FX,
    distort,
    plain_infos,
    projection,
    raw_infos,
    ros_infos,
)

from acv_ros.camera import Rectifier, StereoCamera
from acv_ros.conversions import FrameError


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


def test_left_intrinsics_come_from_the_left_p() -> None:
    left, right = plain_infos(160, 96)
    left.p = np.array(projection(CX_LEFT, 0.0, fx=FX, cy=CY))
    left.p[5] = FX * 1.01  # fy
    camera = StereoCamera.from_camera_info(left, right)
    assert (camera.left_fx_px, camera.left_fy_px) == (FX, FX * 1.01)
    assert (camera.left_cx_px, camera.left_cy_px) == (CX_LEFT, CY)


# --- Rectifier ------------------------------------------------------------------------------

RAW_W, RAW_H = 160, 96


def smooth_pair(seed: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """A smooth texture (so interpolation barely changes it) and a shifted copy."""
    import cv2

    rng = np.random.default_rng(seed)
    wide = cv2.GaussianBlur(rng.integers(0, 256, (RAW_H, RAW_W + 6, 3), dtype=np.uint8),
                            (0, 0), 2.5)
    return np.ascontiguousarray(wide[:, 6:]), np.ascontiguousarray(wide[:, :RAW_W])


@pytest.mark.parametrize('model', sorted(DISTORTIONS))
def test_rectifier_undoes_a_known_distortion(model: str) -> None:
    left, right = smooth_pair()
    left_info, right_info = raw_infos(RAW_W, RAW_H, model=model)
    raw_left, raw_right = distort(left, left_info), distort(right, right_info)
    rectifier = Rectifier()
    out_left, out_right = rectifier.rectify(raw_left, raw_right, left_info, right_info)
    assert out_left.shape == left.shape and out_left.dtype == np.uint8
    interior = (slice(12, -12), slice(12, -12))

    def error(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.abs(a[interior].astype(float) - b[interior]).mean())

    for rectified, raw, original in ((out_left, raw_left, left), (out_right, raw_right, right)):
        # The raw view is far from the rectified one; rectification brings it back.
        assert error(raw, original) > 4.0
        assert error(rectified, original) < 1.0
    assert rectifier.computed == 1


def test_rectifier_maps_are_computed_once_per_calibration() -> None:
    left, right = smooth_pair()
    left_info, right_info = raw_infos(RAW_W, RAW_H)
    rectifier = Rectifier()
    for _ in range(3):
        first = rectifier.rectify(left, right, left_info, right_info)
    assert rectifier.computed == 1
    # A new calibration (a new message with other values) gives new maps.
    moved = SimpleNamespace(**{**vars(left_info), 'k': left_info.k * np.array(
        [1.1, 1, 1, 1, 1.1, 1, 1, 1, 1])})
    second = rectifier.rectify(left, right, moved, right_info)
    assert rectifier.computed == 2
    assert not np.array_equal(first[0], second[0])
    np.testing.assert_array_equal(first[1], second[1])
    # The same values in other containers (rclpy lists) are the same calibration.
    same = SimpleNamespace(**{**vars(right_info), **{k: list(getattr(right_info, k))
                                                      for k in ('d', 'k', 'r', 'p')}})
    rectifier.rectify(left, right, moved, same)
    assert rectifier.computed == 2


def test_identity_calibration_leaves_rectified_images_unchanged() -> None:
    left, right = smooth_pair()
    infos = raw_infos(RAW_W, RAW_H)
    for info in infos:
        info.d = np.zeros(5)
        info.r = np.eye(3).reshape(-1)
        info.k = np.reshape(info.p, (3, 4))[:, :3].reshape(-1)
    out = Rectifier().rectify(left, right, *infos)
    np.testing.assert_array_equal(out[0], left)
    np.testing.assert_array_equal(out[1], right)


def test_16_bit_and_mono_images_keep_their_type() -> None:
    left, _ = smooth_pair()
    infos = raw_infos(RAW_W, RAW_H)
    mono16 = left[:, :, 0].astype(np.uint16) * 257
    out_left, _ = Rectifier().rectify(mono16, mono16, *infos)
    assert out_left.dtype == np.uint16 and out_left.shape == mono16.shape
    assert out_left[48, 80] > 256  # not scaled down to 8 bits


def _changed(info: SimpleNamespace, **fields: Any) -> SimpleNamespace:
    return SimpleNamespace(**{**vars(info), **fields})


@pytest.mark.parametrize(('change', 'words'), [
    ({'distortion_model': 'fov'}, "distortion_model 'fov' is not one of plumb_bob"),
    ({'distortion_model': ''}, "distortion_model ''"),
    ({'d': np.zeros(6)}, 'D has 6 values for plumb_bob (at most 5'),
    ({'d': np.array([np.nan, 0, 0, 0, 0])}, 'D has 5 values'),
    ({'k': np.zeros(9)}, 'focal lengths must be positive'),
    ({'k': np.zeros(4)}, 'K is not 3x3 finite numbers'),
    ({'r': np.zeros(9)}, 'R is not a rotation'),
    ({'r': np.diag([1.0, 1.0, -1.0]).reshape(-1)}, 'R is not a rotation'),
    ({'p': [np.inf] * 12}, 'P is not 3x4 finite numbers'),
    ({'width': 320}, 'camera_info is 320x96 but the images are 160x96'),
    ({'width': 0, 'height': 0}, 'camera_info is 0x0'),
    ({'binning_x': 2}, 'binning 2x0 is not supported'),
])
def test_unusable_calibrations_drop_the_frame_with_a_reason(change: dict[str, Any],
                                                            words: str) -> None:
    left, right = smooth_pair()
    left_info, right_info = raw_infos(RAW_W, RAW_H)
    rectifier = Rectifier()
    for _ in range(2):  # refused again for the next pair, without recomputing anything
        with pytest.raises(FrameError) as info:
            rectifier.rectify(left, right, left_info, _changed(right_info, **change))
        assert info.value.reason == 'bad_calibration'
        assert words in str(info.value) and 'right camera_info' in str(info.value)
    assert rectifier.computed == 0
    rectifier.rectify(left, right, left_info, right_info)  # a good one works again
    assert rectifier.computed == 1


def test_garbage_camera_info_is_a_bad_calibration() -> None:
    left, _ = smooth_pair()
    with pytest.raises(FrameError) as info:
        Rectifier().rectify(left, left, SimpleNamespace(), None)
    assert info.value.reason == 'bad_calibration'
