"""The bag tools with real cameras: JPEG / PNG CompressedImage recordings (a foreign bag
written with rosbags alone, a mixed raw/compressed bag, ``acv-bag sample --compressed``),
raw camera recordings with ``--rectify``, and the point cloud written by ``--points``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from rosbags.interfaces import ConnectionExtRosbag2
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from test_bag_support import (
    NS,
    FakeMatcher,
    fake_pipeline,
    keep_torch_threads,  # noqa: F401 -- a fixture, used through pytestmark
    read_topic,
    stamp_ns,
    stereo_messages,
)
from test_node_support import distort, raw_infos

from acv_ros.bag import process as bag_process
from acv_ros.bag.cli import main
from acv_ros.bag.eval import disparity_to_array, float_image_to_array
from acv_ros.bag.info import describe
from acv_ros.bag.io import BagReader, BagWriter, TopicNames
from acv_ros.bag.process import OutputTopics, build_pipeline, process_bag
from acv_ros.bag.sample import SampleCamera, camera_info_message, write_sample
from acv_ros.conversions import compress_image, image_to_array
from acv_ros.pipeline import POINT_FIELDS

pytestmark = pytest.mark.usefixtures('keep_torch_threads')

SIZE = (64, 48)
FOREIGN = TopicNames('/cam/left/image_rect/compressed', '/cam/right/image_rect/compressed',
                     '/cam/left/camera_info', '/cam/right/camera_info')


def _use_fake_pipeline(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bag_process, 'build_pipeline',
                        lambda values, on_warning=None: build_pipeline(values,
                                                                       matcher=FakeMatcher()))


def _fake_disparity(pixels: np.ndarray) -> np.ndarray:
    """What FakeMatcher + the sample calibration (cx_L - cx_R = -2 px) give for a left image."""
    grey = pixels.astype(np.float32)
    if grey.ndim == 3:
        grey = grey.mean(axis=2)
    return 4.0 + grey / 32.0


def write_foreign_jpeg_bag(path: Path, frames: int, *, broken: int) -> list[tuple[int, bytes]]:
    """A bag as another tool records a JPEG stereo camera: rosbags' own Writer, Jazzy types,
    image_transport's format strings; frame ``broken`` has a truncated left JPEG.
    Returns (stamp, left JPEG bytes) of each frame."""
    ts = get_typestore(Stores.ROS2_JAZZY)
    camera = SampleCamera.for_size(*SIZE)
    compressed = ts.types['sensor_msgs/msg/CompressedImage']
    rng = np.random.default_rng(5)
    lefts = []
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {
            topic: writer.add_connection(topic, msgtype, typestore=ts)
            for topic, msgtype in ((FOREIGN.left_info, 'sensor_msgs/msg/CameraInfo'),
                                   (FOREIGN.right_info, 'sensor_msgs/msg/CameraInfo'),
                                   (FOREIGN.left, 'sensor_msgs/msg/CompressedImage'),
                                   (FOREIGN.right, 'sensor_msgs/msg/CompressedImage'))
        }
        assert all(isinstance(c.ext, ConnectionExtRosbag2) for c in connections.values())
        for index in range(frames):
            stamp = 50 * NS + index * NS // 15
            texture = cv2.GaussianBlur(
                rng.integers(0, 256, (SIZE[1], SIZE[0] + 4, 3), dtype=np.uint8), (0, 0), 1.5)
            left, right = texture[:, :-4], texture[:, 4:]  # x_L - x_R = 4 px
            messages = []
            for side, pixels in (('left', left), ('right', right)):
                fmt, data = compress_image(pixels, 'bgr8', 'jpeg')
                if side == 'left' and index == broken:
                    data = data[: len(data) // 2]
                header = ts.types['std_msgs/msg/Header'](
                    stamp=ts.types['builtin_interfaces/msg/Time'](sec=stamp // NS,
                                                                  nanosec=stamp % NS),
                    frame_id=f'cam_{side}_optical')
                messages.append((getattr(FOREIGN, side), compressed(
                    header=header, format=fmt, data=data), 'sensor_msgs/msg/CompressedImage'))
                if side == 'left':
                    lefts.append((stamp, data.tobytes()))
            for side in ('left', 'right'):
                info = camera_info_message(ts, camera, side, stamp)
                messages.insert(0, (getattr(FOREIGN, f'{side}_info'), info,
                                    'sensor_msgs/msg/CameraInfo'))
            for offset, (topic, msg, msgtype) in enumerate(messages):
                writer.write(connections[topic], stamp + 1000 * offset,
                             ts.serialize_cdr(msg, msgtype))
    return lefts


def test_a_foreign_jpeg_bag_gives_one_disparity_per_good_pair(tmp_path, capsys, monkeypatch):
    source = tmp_path / 'foreign'
    lefts = write_foreign_jpeg_bag(source, 5, broken=2)
    _use_fake_pipeline(monkeypatch)
    out = tmp_path / 'out'
    assert main(['process', str(source), str(out), '--no-progress',
                 '--left-topic', FOREIGN.left, '--right-topic', FOREIGN.right,
                 '--left-info-topic', FOREIGN.left_info,
                 '--right-info-topic', FOREIGN.right_info]) == 0
    err = capsys.readouterr().err
    assert 'pairs found 5 (left images), processed 4, skipped 1: undecodable 1' in err
    assert 'do not decode' in err  # the first undecodable frame is shown
    disparities = read_topic(out, '/disparity')
    good = [(stamp, data) for index, (stamp, data) in enumerate(lefts) if index != 2]
    assert [stamp_ns(m) for _t, m, _r in disparities] == [stamp for stamp, _ in good]
    for (_t, msg, _r), (_stamp, data) in zip(disparities, good, strict=True):
        assert msg.header.frame_id == 'cam_left_optical'
        assert msg.f == pytest.approx(0.7 * SIZE[0]) and msg.t == pytest.approx(0.12)
        decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        np.testing.assert_allclose(disparity_to_array(msg), _fake_disparity(decoded),
                                   rtol=1e-6)


def test_a_foreign_jpeg_bag_through_the_shipped_network_gives_the_true_disparity(tmp_path):
    """The texture moves 4 px between the views; the sample calibration's cx_L - cx_R is
    -2 px, so the rectified disparity is 6 px everywhere and the depth f t / 6."""
    source = tmp_path / 'foreign'
    write_foreign_jpeg_bag(source, 4, broken=2)
    values = {**bag_process.node_params.defaults(), 'device': 'cpu', 'precision': 'fp32',
              'threads': 1, 'max_disparity': 32}
    out = tmp_path / 'out'
    summary = process_bag(source, out, pipeline=build_pipeline(values), topics=FOREIGN,
                          outputs=OutputTopics(points='/points2'))
    assert (summary.processed, dict(summary.skipped)) == (3, {'undecodable': 1})
    camera = SampleCamera.for_size(*SIZE)
    interior = (slice(8, -8), slice(8, -8))
    for (_t, msg, _r), (_u, cloud, _s) in zip(read_topic(out, '/disparity'),
                                              read_topic(out, '/points2'), strict=True):
        disparity = disparity_to_array(msg)[interior]
        assert np.abs(disparity - 6.0).mean() < 0.5
        z = np.frombuffer(bytes(cloud.data), '<f4').reshape(SIZE[1], SIZE[0], 4)[:, :, 2]
        assert np.abs(np.median(z[interior]) - camera.focal_px * camera.baseline_m / 6.0) < (
            0.05 * camera.focal_px * camera.baseline_m / 6.0)


def test_compressed_topics_are_found_by_type_and_a_mixed_bag_works(tmp_path, capsys,
                                                                   monkeypatch):
    """Left raw, right PNG: the defaults find /right/image_rect/compressed by itself."""
    ts = get_typestore(Stores.ROS2_KILTED)
    rows = stereo_messages(ts, 3, size=SIZE, encoding='bgr8')
    sides = ('left', 'right', 'left_info', 'right_info')
    raw_names = dict(zip(sides, TopicNames().as_tuple(), strict=True))
    names = {**raw_names, 'right': '/right/image_rect/compressed'}
    raw, source = tmp_path / 'raw', tmp_path / 'mixed'
    with BagWriter(raw, typestore=ts) as raw_bag, BagWriter(source, typestore=ts) as mixed:
        for side, _t, _m, msgtype in rows[:4]:
            raw_bag.add_topic(raw_names[side], msgtype)
            mixed.add_topic(names[side], 'sensor_msgs/msg/CompressedImage' if side == 'right'
                            else msgtype)
        for side, t, msg, _type in rows:
            raw_bag.write(raw_names[side], t, msg)
            if side == 'right':
                fmt, data = compress_image(image_to_array(msg).pixels, 'bgr8', 'png')
                mixed.write(names[side], t, mixed.message_type(
                    'sensor_msgs/msg/CompressedImage')(header=msg.header, format=fmt, data=data))
            else:
                mixed.write(names[side], t, msg)
    _use_fake_pipeline(monkeypatch)
    out = tmp_path / 'out'
    assert main(['process', str(source), str(out), '--no-progress']) == 0
    assert 'processed 3, skipped 0' in capsys.readouterr().err
    process_bag(raw, tmp_path / 'raw_out', pipeline=fake_pipeline())
    assert [r for _t, _m, r in read_topic(out, '/disparity')] == [
        r for _t, _m, r in read_topic(tmp_path / 'raw_out', '/disparity')]


@pytest.mark.parametrize('compression', ['png', 'jpeg'])
def test_compressed_sample_through_process_eval_and_info(tmp_path, capsys,
                                                                     monkeypatch, compression):
    sample, raw_sample = tmp_path / 'sample', tmp_path / 'raw_sample'
    assert main(['sample', str(sample), '--pairs', '3', '--size', '64x48', '--seed', '2',
                 '--compressed', compression]) == 0
    assert f'{compression.upper()} pairs' in capsys.readouterr().err
    write_sample(raw_sample, pairs=3, size=SIZE, seed=2)
    with BagReader(sample) as bag:
        topics = bag.topics
    assert topics['/left/image_rect/compressed'] == 'sensor_msgs/msg/CompressedImage'
    assert topics['/right/image_rect/compressed'] == 'sensor_msgs/msg/CompressedImage'
    assert '/left/image_rect' not in topics and topics['/gt/non_occluded'] == (
        'sensor_msgs/msg/Image')
    (_t, left, _r), *_ = read_topic(sample, '/left/image_rect/compressed')
    assert left.format == f'rgb8; {compression} compressed bgr8'
    (_t, raw_left, _r), *_ = read_topic(raw_sample, '/left/image_rect')
    decoded, expected = image_to_array(left).pixels, image_to_array(raw_left).pixels
    if compression == 'png':
        np.testing.assert_array_equal(decoded, expected)
    else:
        assert np.abs(decoded.astype(float) - expected).mean() < 8.0
    assert 'sensor_msgs/msg/CompressedImage' in describe(sample)

    _use_fake_pipeline(monkeypatch)
    out = tmp_path / 'out'
    assert main(['process', str(sample), str(out), '--no-progress', '--copy-inputs']) == 0
    assert 'processed 3, skipped 0' in capsys.readouterr().err
    assert main(['eval', str(out), '--json']) == 0
    assert '"frames": 3' in capsys.readouterr().out
    raw_out = tmp_path / 'raw_out'
    process_bag(raw_sample, raw_out, pipeline=fake_pipeline())
    got = [float_image_to_array(m.image) for _t, m, _r in read_topic(out, '/disparity')]
    want = [float_image_to_array(m.image) for _t, m, _r in read_topic(raw_out, '/disparity')]
    for a, b in zip(got, want, strict=True):
        if compression == 'png':  # lossless: the same disparity as the raw recording
            np.testing.assert_array_equal(a, b)
        else:
            assert np.abs(a - b).mean() < 0.3


def _raw_camera_bag(path: Path, frames: int) -> tuple[Any, list[np.ndarray]]:
    """Raw camera images (distorted, unrectified) on /left/image_raw and /right/image_raw."""
    ts = get_typestore(Stores.ROS2_KILTED)
    rows = stereo_messages(ts, frames, size=SIZE, encoding='bgr8')
    infos = raw_infos(*SIZE, fx=0.7 * SIZE[0], cx_left=30.0, cx_right=32.0, cy=23.5)
    topics = TopicNames.for_inputs(rectify=True)
    names = dict(zip(('left', 'right', 'left_info', 'right_info'), topics.as_tuple(),
                     strict=True))
    lefts = []
    with BagWriter(path, typestore=ts) as writer:
        for side, _t, _m, msgtype in rows[:4]:
            writer.add_topic(names[side], msgtype)
        for side, t, msg, _type in rows:
            if side.endswith('info'):
                plain = infos[0 if side == 'left_info' else 1]
                msg.distortion_model = plain.distortion_model
                msg.d, msg.k, msg.r, msg.p = (np.asarray(getattr(plain, n), dtype=np.float64)
                                              for n in ('d', 'k', 'r', 'p'))
            else:
                raw = distort(image_to_array(msg).pixels, infos[0 if side == 'left' else 1])
                msg.data = np.ascontiguousarray(raw).reshape(-1)
                if side == 'left':
                    lefts.append(raw)
            writer.write(names[side], t, msg)
    return infos, lefts


def test_rectify_takes_image_raw_and_equals_the_pipeline(tmp_path, capsys, monkeypatch):
    source = tmp_path / 'raw'
    _raw_camera_bag(source, 3)
    _use_fake_pipeline(monkeypatch)
    out = tmp_path / 'out'
    assert main(['process', str(source), str(out), '--no-progress', '--rectify']) == 0
    assert 'processed 3, skipped 0' in capsys.readouterr().err
    pipeline = build_pipeline({**bag_process.node_params.defaults(), 'rectify': True},
                              matcher=FakeMatcher())
    topics = TopicNames.for_inputs(rectify=True)
    rows = [read_topic(source, topic) for topic in topics.as_tuple()]
    for (_t, msg, _r), frame in zip(read_topic(out, '/disparity'), zip(*rows, strict=True),
                                    strict=True):
        expected = pipeline.process(*(m for _t, m, _r in frame))
        np.testing.assert_array_equal(float_image_to_array(msg.image), expected.disparity)
    # Without --rectify the image_raw topics are not the defaults.
    assert main(['process', str(source), str(tmp_path / 'no'), '--no-progress']) == 2
    assert 'missing topic(s) /left/image_rect, /right/image_rect' in capsys.readouterr().err


def test_rectify_with_an_unusable_calibration_skips_with_a_reason(tmp_path):
    source = tmp_path / 'raw'
    _raw_camera_bag(source, 2)
    with BagReader(source) as bag, BagWriter(tmp_path / 'bad') as writer:
        for topic, msgtype in bag.topics.items():
            writer.add_topic(topic, msgtype)
        for message in bag.messages():
            msg = bag.deserialize(message)
            if message.topic == '/right/camera_info':
                msg.distortion_model = 'fov'
            writer.write(message.topic, message.log_time_ns, msg)
    summary = process_bag(tmp_path / 'bad', tmp_path / 'out',
                          pipeline=fake_pipeline(rectify=True),
                          topics=TopicNames.for_inputs(rectify=True))
    assert (summary.processed, dict(summary.skipped)) == (0, {'bad_calibration': 2})
    assert "'fov'" in summary.examples['bad_calibration']


def test_points_are_written_with_the_disparity(tmp_path, capsys, monkeypatch):
    sample = tmp_path / 'sample'
    write_sample(sample, pairs=2, size=SIZE, seed=1)
    _use_fake_pipeline(monkeypatch)
    out = tmp_path / 'out'
    assert main(['process', str(sample), str(out), '--no-progress', '--points',
                 '--points-max-depth', '0.7']) == 0
    with BagReader(out) as bag:
        assert bag.topics['/points2'] == 'sensor_msgs/msg/PointCloud2'
    camera = SampleCamera.for_size(*SIZE)
    clouds = read_topic(out, '/points2')
    for (_t, cloud, _r), (_u, disparity, _s) in zip(clouds, read_topic(out, '/disparity'),
                                                    strict=True):
        assert cloud.header.stamp == disparity.header.stamp
        assert cloud.header.frame_id == disparity.header.frame_id == 'left_camera_optical_frame'
        assert [(f.name, f.offset) for f in cloud.fields] == [
            (n, 4 * i) for i, n in enumerate(POINT_FIELDS)]
        assert (cloud.height, cloud.width, cloud.point_step) == (SIZE[1], SIZE[0], 16)
        values = np.frombuffer(bytes(cloud.data), '<f4').reshape(SIZE[1], SIZE[0], 4)
        d = disparity_to_array(disparity)
        z = camera.focal_px * camera.baseline_m / d
        kept = np.isfinite(z) & (z <= 0.7)
        assert 0 < kept.sum() < kept.size  # the points beyond 0.7 m are NaN
        np.testing.assert_allclose(values[:, :, 2][kept], z[kept], rtol=1e-5)
        u = np.arange(SIZE[0])[np.newaxis, :]
        np.testing.assert_allclose(values[:, :, 0][kept],
                                   ((u - camera.cx_left_px) * z / camera.focal_px)[kept],
                                   rtol=1e-5, atol=1e-6)
        assert np.isnan(values[:, :, :3][~kept]).all()
    # A points topic is an output like the others: --copy-inputs refuses a clash.
    assert main(['process', str(out), str(tmp_path / 'again'), '--no-progress',
                 '--copy-inputs', '--points', '--left-topic', '/disparity']) == 2
