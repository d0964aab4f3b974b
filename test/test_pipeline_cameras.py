"""The pipeline with real cameras: compressed inputs, raw inputs rectified, the point cloud.

Compressed and raw pairs go through the one StereoPipeline that the node and ``acv-bag
process`` share. The rectification test feeds the shipped network a synthetic rectified pair
and the same pair distorted through a known calibration: the raw one, rectified by the
pipeline, gives the rectified pair's disparity within 0.5 px in the image interior.
"""

from __future__ import annotations

import array
import math
from types import SimpleNamespace

import numpy as np
import pytest
from test_node_support import (
    BASELINE_M,
    CX_LEFT,
    CX_RIGHT,
    CY,
    DISTORTIONS,
    FX,
    RampMatcher,
    distort,
    header,
    plain_compressed,
    plain_image,
    plain_infos,
    raw_infos,
    ros_image,
    ros_infos,
)

from acv_ros import params as node_params
from acv_ros.camera import Rectifier
from acv_ros.conversions import FrameError, compress_image
from acv_ros.pipeline import (
    POINT_FIELDS,
    PipelineConfig,
    StereoPipeline,
    build_pipeline,
    point_cloud,
    points_message,
)

H, W = 24, 160
OFFSET = CX_LEFT - CX_RIGHT
RNG = np.random.default_rng(11)
RGB = RNG.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
NS = 1_700_000_000_000_000_042


def run(left, right, infos=None, **kwargs):
    matcher = RampMatcher()
    pipeline = StereoPipeline(matcher, config=PipelineConfig(max_disparity_px=30), **kwargs)
    result = pipeline.process(left, right, *(infos or plain_infos(W, H)))
    return result, matcher


# --- compressed inputs ------------------------------------------------------------------------


@pytest.mark.parametrize('encoding', ['rgb8', 'bgr8', 'mono8', 'mono16'])
def test_a_png_pair_gives_what_the_raw_pair_gives(encoding: str) -> None:
    pixels = {'mono8': RGB[:, :, 0], 'mono16': RGB[:, :, 0].astype(np.uint16) * 250}.get(
        encoding, RGB)
    raw, raw_matcher = run(plain_image(pixels, encoding, NS), plain_image(pixels, encoding, NS))
    png, png_matcher = run(plain_compressed(pixels, encoding, 'png', NS),
                           plain_compressed(pixels, encoding, 'png', NS))
    for name in ('disparity', 'valid', 'depth', 'confidence'):
        np.testing.assert_array_equal(getattr(png, name), getattr(raw, name), err_msg=name)
    assert (png.f, png.t, png.max_disparity, png.stamp_ns) == (
        raw.f, raw.t, raw.max_disparity, NS)
    # The matcher saw the same pixels with the same colour order.
    assert png_matcher.calls[-1]['color_order'] == raw_matcher.calls[-1]['color_order']
    np.testing.assert_array_equal(png_matcher.calls[-1]['left'], pixels)


def test_jpeg_of_rgb8_reaches_the_matcher_in_rgb_order() -> None:
    import cv2

    smooth = cv2.GaussianBlur(RGB, (0, 0), 3.0)  # what JPEG keeps well
    _, matcher = run(plain_compressed(smooth, 'rgb8', 'jpeg', NS),
                     plain_compressed(smooth, 'rgb8', 'jpeg', NS))
    call = matcher.calls[-1]
    assert call['color_order'] == 'rgb'
    assert np.abs(call['left'].astype(float) - smooth).mean() < 2.0
    assert np.abs(call['left'][:, :, ::-1].astype(float) - smooth).mean() > 5.0


def test_one_raw_and_one_compressed_side() -> None:
    raw, _ = run(plain_image(RGB, 'rgb8', NS), plain_image(RGB, 'rgb8', NS))
    mixed, _ = run(plain_image(RGB, 'rgb8', NS), plain_compressed(RGB, 'rgb8', 'png', NS))
    np.testing.assert_array_equal(mixed.disparity, raw.disparity)
    # Declared encodings are compared once decoded.
    with pytest.raises(FrameError) as info:
        run(plain_image(RGB, 'rgb8', NS), plain_compressed(RGB, 'bgr8', 'png', NS))
    assert info.value.reason == 'encoding_mismatch'


@pytest.mark.parametrize(('right', 'reason'), [
    (plain_compressed(RGB[:, :-8], 'bgr8', 'png', NS), 'size_mismatch'),
    (plain_compressed(RGB[:, :, 0], 'mono8', 'png', NS), 'encoding_mismatch'),
    (SimpleNamespace(header=header(NS), format='bgr8; jpeg compressed bgr8',
                     data=b'\xff\xd8\xff\xe0 broken'), 'undecodable'),
    (SimpleNamespace(header=header(NS), format='16UC1; compressedDepth png', data=b'\x89PNG'),
     'bad_format'),
])
def test_compressed_pairs_that_cannot_be_matched(right, reason: str) -> None:
    with pytest.raises(FrameError) as info:
        run(plain_compressed(RGB, 'bgr8', 'png', NS), right)
    assert info.value.reason == reason


# --- raw inputs, rectified -------------------------------------------------------------------


def test_rectify_hands_the_matcher_the_rectified_pair() -> None:
    left_info, right_info = raw_infos(W, H)
    raw_left, raw_right = RGB, np.roll(RGB, 3, axis=1)
    result, matcher = run(plain_image(raw_left, 'bgr8', NS), plain_image(raw_right, 'bgr8', NS),
                          (left_info, right_info), rectify=True)
    expected = Rectifier().rectify(raw_left, raw_right, left_info, right_info)
    call = matcher.calls[-1]
    np.testing.assert_array_equal(call['left'], expected[0])
    assert not np.array_equal(call['left'], raw_left)
    np.testing.assert_array_equal(result.left_pixels, expected[0])
    # Everything after rectification is as for rectified input: f, t and cx from P.
    assert result.f == FX and result.t == pytest.approx(BASELINE_M)
    assert result.max_disparity == 30 - OFFSET
    # Without rectify, K, D and R are not used.
    _, plain = run(plain_image(raw_left, 'bgr8', NS), plain_image(raw_right, 'bgr8', NS),
                   (left_info, right_info))
    np.testing.assert_array_equal(plain.calls[-1]['left'], raw_left)


def test_rectify_of_compressed_raw_images() -> None:
    infos = raw_infos(W, H)
    raw, _ = run(plain_image(RGB, 'rgb8', NS), plain_image(RGB, 'rgb8', NS), infos,
                 rectify=True)
    png, _ = run(plain_compressed(RGB, 'rgb8', 'png', NS),
                 plain_compressed(RGB, 'rgb8', 'png', NS), infos, rectify=True)
    np.testing.assert_array_equal(png.left_pixels, raw.left_pixels)
    np.testing.assert_array_equal(png.disparity, raw.disparity)


def test_a_calibration_that_cannot_rectify_drops_the_frame() -> None:
    left_info, right_info = raw_infos(W, H)
    right_info.distortion_model = 'kannala_brandt'
    with pytest.raises(FrameError) as info:
        run(plain_image(RGB, 'bgr8', NS), plain_image(RGB, 'bgr8', NS), (left_info, right_info),
            rectify=True)
    assert info.value.reason == 'bad_calibration'
    assert "'kannala_brandt'" in str(info.value)


def test_build_pipeline_reads_the_rectify_parameter() -> None:
    values = node_params.defaults()
    assert build_pipeline(values, matcher=RampMatcher()).rectifier is None
    pipeline = build_pipeline({**values, 'rectify': True, 'points_max_depth': 7.5},
                              matcher=RampMatcher())
    assert isinstance(pipeline.rectifier, Rectifier)
    assert pipeline.config.points_max_depth_m == 7.5


@pytest.fixture(scope='module')
def shipped_matcher():
    """The shipped weights (what the accuracy depends on) on the CPU, fp32."""
    from acv_core.inference.session import StereoMatcher

    return StereoMatcher('acvnet_fast', device='cpu', precision='fp32', max_disparity_px=32,
                         threads=2)


@pytest.mark.parametrize('model', sorted(DISTORTIONS))
def test_raw_input_rectified_matches_the_rectified_result(shipped_matcher, model: str) -> None:
    from acv_core.datasets.synthetic import SceneConfig, generate_pair

    height, width = 96, 160
    scene = generate_pair(4242, height=height, width=width, max_disparity_px=24,
                          config=SceneConfig.validation())
    cx_left, cy = (width - 1) / 2 - 1.0, (height - 1) / 2
    infos = raw_infos(width, height, model=model, fx=0.7 * width, baseline_m=0.12,
                      cx_left=cx_left, cx_right=cx_left + 2.0, cy=cy)
    raw_left, raw_right = (distort(image, info)
                           for image, info in zip((scene.left, scene.right), infos, strict=True))
    config = PipelineConfig(max_disparity_px=32)
    rectified = StereoPipeline(shipped_matcher, config=config).process(
        plain_image(scene.left, 'rgb8', NS), plain_image(scene.right, 'rgb8', NS), *infos)
    raw = StereoPipeline(shipped_matcher, config=config, rectify=True).process(
        plain_image(raw_left, 'rgb8', NS), plain_image(raw_right, 'rgb8', NS), *infos)
    unrectified = StereoPipeline(shipped_matcher, config=config).process(
        plain_image(raw_left, 'rgb8', NS), plain_image(raw_right, 'rgb8', NS), *infos)
    interior = (slice(12, -12), slice(12, -12))

    def error(result) -> float:
        return float(np.abs(result.disparity - rectified.disparity)[interior].mean())

    assert error(raw) < 0.5
    assert error(unrectified) > 2.0  # the test can tell rectified from not
    # And the rectified pair's own disparity is right (the sample's cx_L - cx_R = -2 px).
    truth = scene.disparity + 2.0
    assert np.abs(rectified.disparity - truth)[interior][scene.non_occluded[interior]].mean() < 2


# --- the point cloud -------------------------------------------------------------------------


def _result(pixels: np.ndarray = RGB, encoding: str = 'bgr8', infos=None, **config):
    pipeline = StereoPipeline(RampMatcher(), config=PipelineConfig(max_disparity_px=30, **config))
    return pipeline.process(plain_image(pixels, encoding, NS), plain_image(pixels, encoding, NS),
                            *(infos or plain_infos(W, H)))


def test_point_cloud_values_follow_the_formulas() -> None:
    left_info, right_info = plain_infos(W, H)
    left_info.p[5] = FX * 1.02  # fy differs from fx: Y uses fy
    result = _result(infos=(left_info, right_info))
    cloud = point_cloud(result)
    assert cloud.shape == (H, W, 4) and cloud.dtype == np.dtype('<f4')
    x, y, z = cloud[:, :, 0], cloud[:, :, 1], cloud[:, :, 2]
    d = result.disparity
    good = result.valid & (d > 0)
    assert good.sum() > 100 and (~good).sum() > 10
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    expected_z = FX * BASELINE_M / d[good]
    np.testing.assert_allclose(z[good], expected_z, rtol=1e-5)
    np.testing.assert_allclose(x[good], (u[good] - CX_LEFT) * expected_z / FX, rtol=1e-5,
                               atol=1e-6)
    np.testing.assert_allclose(y[good], (v[good] - CY) * expected_z / (FX * 1.02), rtol=1e-5,
                               atol=1e-6)
    # NaN exactly where the disparity is invalid (or 0: infinitely far).
    for values in (x, y, z):
        assert np.isnan(values[~good]).all() and np.isfinite(values[good]).all()
    # rgb: 0x00RRGGBB of the left pixel (bgr8 input), everywhere.
    packed = cloud.view('<u4')[:, :, 3]
    b, g, r = (RGB[:, :, i].astype(np.uint32) for i in range(3))
    np.testing.assert_array_equal(packed, (r << 16) | (g << 8) | b)


@pytest.mark.parametrize(('encoding', 'pixels', 'rgb'), [
    ('rgb8', RGB, RGB),
    ('mono8', RGB[:, :, 1], np.repeat(RGB[:, :, 1:2], 3, axis=2)),
    ('mono16', RGB[:, :, 1].astype(np.uint16) * 257, np.repeat(RGB[:, :, 1:2], 3, axis=2)),
])
def test_point_colours_of_other_encodings(encoding: str, pixels: np.ndarray,
                                          rgb: np.ndarray) -> None:
    packed = point_cloud(_result(pixels, encoding)).view('<u4')[:, :, 3]
    r, g, b = (rgb[:, :, i].astype(np.uint32) for i in range(3))
    np.testing.assert_array_equal(packed, (r << 16) | (g << 8) | b)


def test_points_max_depth_and_unusable_calibrations() -> None:
    far = _result()
    depth = far.depth[np.isfinite(far.depth)]
    limit = float(np.median(depth))
    near = point_cloud(_result(points_max_depth_m=limit))
    z = near[:, :, 2]
    assert np.nanmax(z) <= limit
    kept = np.isfinite(far.depth) & (far.depth <= np.float32(limit))
    np.testing.assert_array_equal(np.isfinite(z), kept)
    assert np.isnan(near[:, :, 0][~kept]).all() and np.isnan(near[:, :, 1][~kept]).all()
    with pytest.raises(ValueError, match='points_max_depth_m'):
        PipelineConfig(points_max_depth_m=-1.0)
    # No baseline: no depth, no points (the colours stay).
    left_info, right_info = plain_infos(W, H)
    right_info.p = left_info.p.copy()
    cloud = point_cloud(_result(infos=(left_info, right_info)))
    assert np.isnan(cloud[:, :, :3]).all()
    assert cloud.view('<u4')[:, :, 3].any()


def test_points_message_fields_layout_and_header() -> None:
    from sensor_msgs.msg import PointField

    left_info, right_info = ros_infos(W, H)
    pixels = RGB
    left = ros_image(pixels, 'bgr8', 7_000_000_042, 'cam_left_optical')
    right = ros_image(pixels, 'bgr8', 7_000_000_042, 'cam_right_optical')
    result = StereoPipeline(RampMatcher(), config=PipelineConfig(max_disparity_px=30)).process(
        left, right, left_info, right_info)
    msg = points_message(result)
    assert msg.header.frame_id == 'cam_left_optical'
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (7, 42)
    assert (msg.height, msg.width) == (H, W)
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        (name, 4 * i, PointField.FLOAT32, 1) for i, name in enumerate(POINT_FIELDS)]
    assert POINT_FIELDS == ('x', 'y', 'z', 'rgb')
    assert (msg.point_step, msg.row_step) == (16, 16 * W)
    assert msg.is_bigendian is False and msg.is_dense is False
    assert isinstance(msg.data, array.array) and len(msg.data) == 16 * W * H
    values = np.frombuffer(msg.data, dtype='<f4').reshape(H, W, 4)
    np.testing.assert_array_equal(values.view('<u4'), point_cloud(result).view('<u4'))
    z = values[:, :, 2]
    finite = np.isfinite(z)
    np.testing.assert_allclose(z[finite], FX * BASELINE_M / result.disparity[finite],
                               rtol=1e-5)
    assert math.isnan(float(values[0, 0, 0]))  # behind the principal-point offset: invalid


def test_compress_image_refuses_what_it_cannot_write() -> None:
    with pytest.raises(ValueError, match='cannot compress'):
        compress_image(RGB, 'yuv422', 'jpeg')
    with pytest.raises(ValueError, match='cannot compress'):
        compress_image(RGB, 'bgr8', 'webp')
