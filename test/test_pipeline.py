"""StereoPipeline with a deterministic matcher: every DisparityImage field, by hand."""

from __future__ import annotations

import array
import logging
import math

import numpy as np
import pytest
from test_node_support import (
    BASELINE_M,
    CX_LEFT,
    CX_RIGHT,
    FX,
    RampMatcher,
    plain_image,
    plain_infos,
    ros_image,
    ros_infos,
)

from acv_ros.conversions import FrameError
from acv_ros.pipeline import (
    DELTA_D_NET_PX,
    PipelineConfig,
    StereoPipeline,
    confidence_message,
    depth_message,
    disparity_message,
)

H, W = 8, 160
OFFSET = CX_LEFT - CX_RIGHT  # 3 px
RGB = np.random.default_rng(1).integers(0, 256, size=(H, W, 3), dtype=np.uint8)


def frame(encoding: str = 'bgr8', pixels: np.ndarray = RGB, ns: int = 1_500_000_123):
    left_info, right_info = plain_infos(W, H)
    left, right = plain_image(pixels, encoding, ns), plain_image(pixels, encoding, ns)
    return left, right, left_info, right_info


def expected_disparity(max_disp: int, min_disp: int = 0, threshold: float = 0.0) -> np.ndarray:
    d_net = np.tile(np.arange(W, dtype=np.float32) / 4.0, (H, 1))
    conf = np.tile(np.linspace(0.0, 1.0, W, dtype=np.float32), (H, 1))
    d = d_net - np.float32(OFFSET)
    valid = (d_net <= max_disp) & (d >= min_disp) & (conf >= threshold)
    return np.where(valid, d, np.float32(min_disp - 1))


def test_every_field_by_hand() -> None:
    matcher = RampMatcher()
    pipeline = StereoPipeline(matcher, config=PipelineConfig(max_disparity_px=30))
    result = pipeline.process(*frame())
    call = matcher.calls[-1]
    assert call['color_order'] == 'bgr'
    assert call['max_disparity_px'] == 30
    assert call['input_scale'] == 1.0
    np.testing.assert_array_equal(call['left'], RGB)

    assert result.f == FX
    assert result.t == pytest.approx(BASELINE_M)
    assert result.min_disparity == 0.0
    assert result.max_disparity == 30.0 - OFFSET
    assert result.delta_d == DELTA_D_NET_PX > 0.0
    assert result.valid_window == (0, 0, W, H)
    assert result.stamp_ns == 1_500_000_123
    assert (result.width, result.height) == (W, H)
    np.testing.assert_array_equal(result.disparity, expected_disparity(30))
    # Invalid pixels are strictly below min_disparity: the left columns (behind the
    # principal-point offset) and the right ones (beyond the max disparity).
    assert result.invalid_value == -1.0
    assert np.all(result.disparity[~result.valid] == -1.0)
    assert np.all(result.disparity[result.valid] >= result.min_disparity)
    assert np.all(result.disparity[result.valid] <= result.max_disparity)
    assert result.valid[:, : int(OFFSET * 4)].sum() == 0
    assert result.valid[:, 121:].sum() == 0
    # Depth: Z = f t / d, NaN where invalid or d = 0.
    d = result.disparity
    positive = result.valid & (d > 0)
    np.testing.assert_allclose(
        result.depth[positive], FX * BASELINE_M / d[positive], rtol=1e-6
    )
    assert np.isnan(result.depth[~positive]).all()
    assert result.confidence.dtype == np.float32 and result.depth.dtype == np.float32
    assert result.warnings == ()


def test_min_disparity_and_confidence_threshold() -> None:
    pipeline = StereoPipeline(
        RampMatcher(),
        config=PipelineConfig(max_disparity_px=40, min_disparity=5, confidence_threshold=0.5),
    )
    result = pipeline.process(*frame())
    np.testing.assert_array_equal(result.disparity, expected_disparity(40, 5, 0.5))
    assert result.min_disparity == 5.0
    assert result.invalid_value == 4.0
    assert np.all(result.disparity[~result.valid] == 4.0)
    assert np.all(result.confidence[result.valid] >= 0.5)


def test_runtime_config_applies_to_the_next_frame() -> None:
    matcher = RampMatcher()
    pipeline = StereoPipeline(matcher, config=PipelineConfig(max_disparity_px=30))
    first = pipeline.process(*frame())
    pipeline.update(max_disparity_px=12, input_scale=0.5)
    second = pipeline.process(*frame())
    assert first.max_disparity == 30 - OFFSET
    assert second.max_disparity == 12 - OFFSET
    assert matcher.calls[-1]['max_disparity_px'] == 12
    assert matcher.calls[-1]['input_scale'] == 0.5
    assert second.delta_d == DELTA_D_NET_PX / 0.5
    assert second.disparity[second.valid].max() <= second.max_disparity
    with pytest.raises(ValueError, match='max_disparity_px'):
        pipeline.update(max_disparity_px=0)
    assert pipeline.config.max_disparity_px == 12


def test_the_current_config_is_checked_against_the_trained_range() -> None:
    pipeline = StereoPipeline(RampMatcher(), config=PipelineConfig(max_disparity_px=192))
    assert pipeline.beyond_trained_range() is None
    pipeline.update(max_disparity_px=100, input_scale=2.0)
    assert pipeline.beyond_trained_range() == 'over 200 px, trained 192'
    pipeline.update(input_scale=1.5)  # 150 px
    assert pipeline.beyond_trained_range() is None

    class Silent:  # a matcher that cannot say: nothing to report
        def match(self, *args: object, **kwargs: object) -> None: ...

    silent = StereoPipeline(Silent(), config=PipelineConfig(max_disparity_px=512))
    assert silent.beyond_trained_range() is None


@pytest.mark.parametrize(
    ('encoding', 'pixels', 'order', 'dtype'),
    [
        ('mono8', RGB[:, :, 0], 'rgb', np.uint8),
        ('mono16', RGB[:, :, 0].astype(np.uint16) * 200, 'rgb', np.uint16),
        ('rgb8', RGB, 'rgb', np.uint8),
        ('rgba8', np.dstack([RGB, RGB[:, :, :1]]), 'rgb', np.uint8),
        ('bgra8', np.dstack([RGB, RGB[:, :, :1]]), 'bgr', np.uint8),
    ],
)
def test_encodings_reach_the_matcher(encoding, pixels, order, dtype) -> None:
    matcher = RampMatcher()
    StereoPipeline(matcher).process(*frame(encoding, pixels))
    call = matcher.calls[-1]
    assert call['color_order'] == order
    assert call['dtype'] == dtype
    assert call['shape'][:2] == (H, W)


def test_bad_camera_info_never_raises_and_depth_is_nan() -> None:
    warnings: list[tuple[str, str]] = []
    pipeline = StereoPipeline(RampMatcher(), on_warning=lambda k, m: warnings.append((k, m)))
    left, right, left_info, right_info = frame()
    right_info.p = left_info.p.copy()  # zero baseline
    result = pipeline.process(left, right, left_info, right_info)
    assert np.isnan(result.depth).all()
    assert result.t == 0.0
    assert result.valid.any()
    assert 'baseline_nonpositive' in {k for k, _ in warnings}
    right_info.p = np.full(12, np.nan)
    result = pipeline.process(left, right, left_info, right_info)
    assert result.f == 0.0 and result.t == 0.0
    assert np.isnan(result.depth).all()
    assert math.isfinite(result.max_disparity)


def test_default_warning_log_is_throttled_per_key(caplog) -> None:
    pipeline = StereoPipeline(RampMatcher())
    left, right, left_info, right_info = frame()
    right_info.p = left_info.p.copy()
    with caplog.at_level(logging.WARNING, logger='acv_ros.pipeline'):
        for _ in range(5):
            pipeline.process(left, right, left_info, right_info)
    assert len([r for r in caplog.records if 'baseline' in r.getMessage()]) == 1


def test_mismatched_pairs_raise_frame_errors() -> None:
    pipeline = StereoPipeline(RampMatcher())
    left, right, left_info, right_info = frame()
    with pytest.raises(FrameError) as info:
        pipeline.process(left, plain_image(RGB[:, :-1], 'bgr8'), left_info, right_info)
    assert info.value.reason == 'size_mismatch'
    with pytest.raises(FrameError) as info:
        pipeline.process(left, plain_image(RGB, 'rgb8'), left_info, right_info)
    assert info.value.reason == 'encoding_mismatch'
    with pytest.raises(FrameError) as info:
        pipeline.process(plain_image(RGB, 'yuv422'), right, left_info, right_info)
    assert info.value.reason == 'bad_encoding'


def test_non_finite_network_output_is_invalid() -> None:
    class NanMatcher(RampMatcher):
        def match(self, left, right, **kwargs):
            result = super().match(left, right, **kwargs)
            result.disparity[:, 60] = np.nan
            result.disparity[:, 61] = np.inf
            return result

    result = StereoPipeline(NanMatcher()).process(*frame())
    assert not result.valid[:, 60:62].any()
    assert np.all(result.disparity[:, 60:62] == -1.0)
    assert np.isfinite(result.disparity).all()


def test_rclpy_builders_fill_every_field() -> None:
    left_info, right_info = ros_infos(W, H)
    left = ros_image(RGB, 'bgr8', 7_000_000_042, 'cam_left_optical')
    right = ros_image(RGB, 'bgr8', 7_000_000_042, 'cam_right_optical')
    result = StereoPipeline(RampMatcher(), config=PipelineConfig(max_disparity_px=30)).process(
        left, right, left_info, right_info
    )
    msg = disparity_message(result)
    assert msg.header.frame_id == 'cam_left_optical'
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (7, 42)
    assert msg.image.header == msg.header
    assert msg.image.encoding == '32FC1'
    assert (msg.image.height, msg.image.width, msg.image.step) == (H, W, 4 * W)
    assert msg.image.is_bigendian == 0
    assert isinstance(msg.image.data, array.array)
    values = np.frombuffer(msg.image.data, dtype='<f4').reshape(H, W)
    np.testing.assert_array_equal(values, expected_disparity(30))
    assert msg.f == FX
    assert msg.t == pytest.approx(BASELINE_M)
    assert msg.min_disparity == 0.0
    assert msg.max_disparity == 30.0 - OFFSET
    assert msg.delta_d == DELTA_D_NET_PX
    window = msg.valid_window
    assert (window.x_offset, window.y_offset, window.width, window.height) == (0, 0, W, H)

    depth = depth_message(result)
    assert depth.header.frame_id == 'cam_left_optical' and depth.encoding == '32FC1'
    np.testing.assert_array_equal(
        np.frombuffer(depth.data, dtype='<f4').reshape(H, W), result.depth
    )
    confidence = confidence_message(result)
    np.testing.assert_array_equal(
        np.frombuffer(confidence.data, dtype='<f4').reshape(H, W), result.confidence
    )


def test_rosbags_messages_in_the_same_pipeline() -> None:
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types = store.types
    stamp = types['builtin_interfaces/msg/Time'](sec=3, nanosec=4)
    header = types['std_msgs/msg/Header'](stamp=stamp, frame_id='left')
    image = types['sensor_msgs/msg/Image'](
        header=header, height=H, width=W, encoding='rgb8', is_bigendian=0, step=3 * W,
        data=RGB.reshape(-1).copy(),
    )
    roi = types['sensor_msgs/msg/RegionOfInterest'](
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    plain_left, plain_right = plain_infos(W, H)
    infos = [
        types['sensor_msgs/msg/CameraInfo'](
            header=header, height=H, width=W, distortion_model='plumb_bob',
            d=np.zeros(5), k=np.zeros(9), r=np.eye(3).reshape(-1), p=src.p.astype(np.float64),
            binning_x=0, binning_y=0, roi=roi,
        )
        for src in (plain_left, plain_right)
    ]
    result = StereoPipeline(RampMatcher(), config=PipelineConfig(max_disparity_px=30)).process(
        image, image, *infos
    )
    assert result.header is header
    assert result.stamp_ns == 3_000_000_004
    np.testing.assert_array_equal(result.disparity, expected_disparity(30))


def test_config_validation() -> None:
    with pytest.raises(ValueError, match='input_scale'):
        PipelineConfig(input_scale=0.0)
    with pytest.raises(ValueError, match='confidence_threshold'):
        PipelineConfig(confidence_threshold=1.5)


def test_images_the_matcher_refuses_are_bad_input() -> None:
    from acv_core.errors import InputError

    class Picky(RampMatcher):
        def match(self, left, right, **kwargs):
            raise InputError('left image: expected at least 32 x 32 pixels, got 8 x 160')

    with pytest.raises(FrameError) as info:
        StereoPipeline(Picky()).process(*frame())
    assert info.value.reason == 'bad_input'
    assert '32 x 32' in str(info.value)
