"""``acv-bag sample``: contents, calibration, ground-truth convention and determinism."""

from __future__ import annotations

import numpy as np
import pytest
from test_bag_support import NS, read_topic, stamp_ns

from acv_core.datasets.synthetic import SceneConfig, generate_pair
from acv_ros.bag.cli import main
from acv_ros.bag.eval import disparity_to_array
from acv_ros.bag.io import BagError, BagReader, TopicNames
from acv_ros.bag.sample import (
    CX_SHIFT_PX,
    START_STAMP_S,
    parse_size,
    scene_seed,
    write_sample,
)
from acv_ros.camera import StereoCamera
from acv_ros.conversions import image_to_array

SIZE = (64, 48)


@pytest.fixture(scope='module')
def sample(tmp_path_factory):
    path = tmp_path_factory.mktemp('sample') / 'bag'
    write_sample(path, pairs=3, size=SIZE, seed=4, max_disparity_px=12)
    return path


def test_topics_counts_and_stamps(sample):
    with BagReader(sample) as bag:
        assert bag.topics == {
            '/gt/disparity': 'stereo_msgs/msg/DisparityImage',
            '/gt/non_occluded': 'sensor_msgs/msg/Image',
            '/left/camera_info': 'sensor_msgs/msg/CameraInfo',
            '/left/image_rect': 'sensor_msgs/msg/Image',
            '/right/camera_info': 'sensor_msgs/msg/CameraInfo',
            '/right/image_rect': 'sensor_msgs/msg/Image',
        }
        assert set(bag.message_counts.values()) == {3}
        order = [m.topic for m in bag.messages()][:4]
    # camera_info precedes the images of a frame, so the first pair can be used.
    assert order == ['/left/camera_info', '/right/camera_info', '/left/image_rect',
                     '/right/image_rect']
    expected = [START_STAMP_S * NS + i * NS // 10 for i in range(3)]
    for topic in ('/left/image_rect', '/right/image_rect', '/left/camera_info',
                  '/right/camera_info', '/gt/disparity'):
        rows = read_topic(sample, topic)
        assert [stamp_ns(msg) for _t, msg, _raw in rows] == expected
        assert all(t > stamp_ns(msg) for t, msg, _raw in rows)  # logged after capture


def test_calibration_is_a_real_rectified_pair(sample):
    (_t, left, _r), *_ = read_topic(sample, '/left/camera_info')
    (_t, right, _r), *_ = read_topic(sample, '/right/camera_info')
    assert (left.width, left.height) == SIZE
    assert left.p[3] == 0.0 and right.p[3] < 0.0  # Tx = -fx * B on the right only
    assert right.p[2] - left.p[2] == pytest.approx(CX_SHIFT_PX)
    camera = StereoCamera.from_camera_info(left, right, image_size=SIZE)
    assert camera.warnings == ()
    assert camera.baseline_m == pytest.approx(0.12)
    assert camera.cx_offset_px == pytest.approx(-CX_SHIFT_PX)
    assert list(left.k) == [left.p[0], 0, left.p[2], 0, left.p[5], left.p[6], 0, 0, 1]


def test_ground_truth_follows_the_principal_point_convention(sample):
    """GT = image disparity - (cx_L - cx_R): the same scene rendered directly, shifted."""
    scene = generate_pair(scene_seed(4, 0), height=SIZE[1], width=SIZE[0],
                          max_disparity_px=12, config=SceneConfig.validation())
    (_t, gt_msg, _r), *_ = read_topic(sample, '/gt/disparity')
    gt = disparity_to_array(gt_msg)
    np.testing.assert_allclose(gt, scene.disparity + CX_SHIFT_PX, atol=1e-6)
    assert gt_msg.image.encoding == '32FC1' and gt_msg.min_disparity == 0.0
    assert gt_msg.max_disparity == pytest.approx(12 + CX_SHIFT_PX)
    assert gt_msg.f == pytest.approx(0.7 * SIZE[0]) and gt_msg.t == pytest.approx(0.12)
    # Photometric check: the image disparity is d_img = d + (cx_L - cx_R), so the right
    # view shows left pixel x at x_R = x - d - (cx_L - cx_R) = x - d + CX_SHIFT_PX.
    (_t, left_msg, _r), *_ = read_topic(sample, '/left/image_rect')
    (_t, right_msg, _r), *_ = read_topic(sample, '/right/image_rect')
    left = image_to_array(left_msg).pixels.astype(np.float32)
    right = image_to_array(right_msg).pixels.astype(np.float32)
    (_t, noc_msg, _r), *_ = read_topic(sample, '/gt/non_occluded')
    visible = image_to_array(noc_msg).pixels > 0
    ys, xs = np.nonzero(visible)

    def residual(shift_px: float) -> float:
        x_right = np.rint(xs - gt[ys, xs] + shift_px).astype(int)
        inside = (x_right >= 0) & (x_right < SIZE[0])
        return float(np.abs(left[ys[inside], xs[inside]] -
                            right[ys[inside], x_right[inside]]).mean())

    # (views differ in gain, blur and noise: the residual is smallest, not zero, there)
    wrong = [residual(CX_SHIFT_PX + offset) for offset in (-2, -1, 1, 2)]
    assert residual(CX_SHIFT_PX) < 0.9 * min(wrong)


def test_same_seed_same_bytes_other_seed_other_scenes(tmp_path, sample):
    again = tmp_path / 'again'
    write_sample(again, pairs=3, size=SIZE, seed=4, max_disparity_px=12, storage='sqlite3')
    other = tmp_path / 'other'
    write_sample(other, pairs=3, size=SIZE, seed=5, max_disparity_px=12)
    for topic in ('/left/image_rect', '/right/image_rect', '/gt/disparity'):
        first = [raw for _t, _m, raw in read_topic(sample, topic)]
        assert first == [raw for _t, _m, raw in read_topic(again, topic)]
        assert first != [raw for _t, _m, raw in read_topic(other, topic)]


@pytest.mark.parametrize('encoding', ['bgr8', 'mono8', 'mono16', 'rgba8'])
def test_encodings_hold_the_same_scene(tmp_path, sample, encoding):
    path = tmp_path / encoding
    write_sample(path, pairs=1, size=SIZE, seed=4, max_disparity_px=12, encoding=encoding)
    (_t, msg, _r), = read_topic(path, '/left/image_rect')
    (_t, rgb_msg, _r), *_ = read_topic(sample, '/left/image_rect')
    assert msg.encoding == encoding
    pixels = image_to_array(msg)
    rgb = image_to_array(rgb_msg).pixels
    if encoding == 'bgr8':
        np.testing.assert_array_equal(pixels.pixels[:, :, ::-1], rgb)
    elif encoding == 'rgba8':
        np.testing.assert_array_equal(pixels.pixels, rgb)
    else:
        grey = rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
        scale = 257.0 if encoding == 'mono16' else 1.0
        assert np.abs(pixels.pixels / scale - grey).max() <= 1.0


def test_other_topic_names(tmp_path):
    topics = TopicNames('/cam/l/image', '/cam/r/image', '/cam/l/info', '/cam/r/info')
    path = tmp_path / 'bag'
    write_sample(path, pairs=1, size=SIZE, topics=topics)
    with BagReader(path) as bag:
        assert set(topics.as_tuple()) < set(bag.topics)


@pytest.mark.parametrize(
    ('kwargs', 'match'),
    [
        ({'pairs': 0}, '--pairs'),
        ({'seed': -1}, '--seed'),
        ({'rate_hz': 0.0}, '--rate'),
        ({'encoding': 'yuv422'}, 'unsupported sample encoding'),
        ({'max_disparity_px': 64}, '--max-disparity'),
    ],
)
def test_bad_arguments(tmp_path, kwargs, match):
    with pytest.raises(BagError, match=match):
        write_sample(tmp_path / 'bag', size=SIZE, **kwargs)
    assert not (tmp_path / 'bag').exists()


def test_parse_size():
    assert parse_size('320x192') == (320, 192)
    for bad in ('320', 'axb', '16x16', '320x'):
        with pytest.raises(BagError, match='WIDTHxHEIGHT'):
            parse_size(bad)


def test_cli_refuses_to_overwrite(tmp_path, capsys, sample):
    out = tmp_path / 'bag'
    assert main(['sample', str(out), '--pairs', '1', '--size', '64x48']) == 0
    assert main(['sample', str(out), '--pairs', '1', '--size', '64x48']) == 2
    err = capsys.readouterr().err
    assert 'exists already; pass --overwrite' in err and 'Traceback' not in err
    assert main(['sample', str(out), '--pairs', '2', '--size', '64x48', '--overwrite']) == 0
    with BagReader(out) as bag:
        assert bag.message_counts['/left/image_rect'] == 2
