"""stereo_node with real cameras, over DDS in this process: compressed inputs, raw inputs
rectified in the node, the points2 cloud, and a bag replayed with ``acv-bag play --clock``
into a node with ``use_sim_time``.

The matcher is the deterministic RampMatcher (test_node_support): what is checked is the
node's own work (topics, decoding, rectification, the cloud's values, the drops, the clock).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_node_support import (
    BASELINE_M,
    CX_LEFT,
    CX_RIGHT,
    CY,
    FX,
    check_disparity_fields,
    random_domain_id,
    raw_infos,
    stamp_ns,
)
from test_reliability_support import NodeHarness, harness_factory, make_context

from acv_ros.camera import Rectifier
from acv_ros.pipeline import POINT_FIELDS

rclpy = pytest.importorskip('rclpy')

pytestmark = [pytest.mark.ros, pytest.mark.timeout(180)]

H, W = 32, 160
OFFSET = CX_LEFT - CX_RIGHT
DOMAIN = random_domain_id()


def smooth(seed: int = 0) -> np.ndarray:
    """A texture JPEG keeps well (so decoded values are close to these)."""
    import cv2

    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.integers(0, 256, (H, W, 3), dtype=np.uint8), (0, 0), 2.0)


@pytest.fixture(scope='module')
def context() -> Iterator[Any]:
    ctx = make_context(DOMAIN)
    yield ctx
    rclpy.try_shutdown(context=ctx)


@pytest.fixture
def make_harness(context: Any) -> Iterator[Any]:
    yield from harness_factory(context)


def subscribed(harness: NodeHarness) -> dict[str, str]:
    """The node's image subscriptions: topic -> type."""
    node = harness.stereo
    return {name: types[0] for name, types in node.get_subscriber_names_and_types_by_node(
        node.get_name(), node.get_namespace()) if 'image' in name}


def test_a_jpeg_pair_gives_a_disparity_and_a_points2_cloud(make_harness: Any) -> None:
    harness = make_harness(image_transport='compressed', publish_points=True)
    ns = harness.namespace
    assert subscribed(harness) == {
        f'{ns}/left/image_rect/compressed': 'sensor_msgs/msg/CompressedImage',
        f'{ns}/right/image_rect/compressed': 'sensor_msgs/msg/CompressedImage',
    }
    image = smooth()
    stamps, disparity_msg = harness.request_disparity(1_700_000_000_000_000_000, image,
                                                      encoding='rgb8')
    disparity = check_disparity_fields(disparity_msg, height=H, width=W, max_disparity_px=192)
    # The matcher got the decoded JPEG, in the declared rgb8 order.
    call = harness.matcher.calls[-1]
    assert call['color_order'] == 'rgb' and call['shape'] == (H, W, 3)
    assert np.abs(call['left'].astype(float) - image).mean() < 2.0

    def cloud() -> Any:
        return next((m for m in harness.messages('points2')
                     if stamp_ns(m) == stamp_ns(disparity_msg)), None)

    assert harness.wait(lambda: cloud() is not None)
    points = cloud()
    assert points.header == disparity_msg.header
    assert points.header.frame_id == 'cam_left_optical' and stamp_ns(points) in stamps
    assert (points.height, points.width, points.point_step, points.row_step) == (H, W, 16, 16 * W)
    assert [(f.name, f.offset, f.datatype, f.count) for f in points.fields] == [
        (name, 4 * i, 7, 1) for i, name in enumerate(POINT_FIELDS)]  # 7: FLOAT32
    assert not points.is_dense and not points.is_bigendian
    values = np.frombuffer(points.data, dtype='<f4').reshape(H, W, 4)
    x, y, z = values[:, :, 0], values[:, :, 1], values[:, :, 2]
    good = disparity > 0  # valid and in front of the camera
    assert good.sum() > 100 and (~good).sum() > 10
    np.testing.assert_allclose(z[good], FX * BASELINE_M / disparity[good], rtol=1e-5)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    np.testing.assert_allclose(x[good], (u[good] - CX_LEFT) * z[good] / FX, rtol=1e-5,
                               atol=1e-6)
    np.testing.assert_allclose(y[good], (v[good] - CY) * z[good] / FX, rtol=1e-5, atol=1e-6)
    assert np.isnan(values[:, :, :3][~good]).all()
    rgb = values.view('<u4')[:, :, 3]
    decoded = call['left'].astype(np.uint32)
    np.testing.assert_array_equal(
        rgb, (decoded[:, :, 0] << 16) | (decoded[:, :, 1] << 8) | decoded[:, :, 2])


def test_points_follow_their_runtime_parameters(make_harness: Any) -> None:
    harness = make_harness()
    image = smooth(1)
    harness.request_disparity(10, image)
    time.sleep(0.3)
    assert harness.count('points2') == 0  # off by default
    results = harness.set_params(publish_points=True, points_max_depth=2.0)
    assert all(r.successful for r in results), results
    assert harness.stereo.pipeline_config.points_max_depth_m == 2.0
    _, msg = harness.request_disparity(1_000, image)
    assert harness.wait(lambda: any(stamp_ns(m) == stamp_ns(msg)
                                    for m in harness.messages('points2')))
    points = next(m for m in harness.messages('points2') if stamp_ns(m) == stamp_ns(msg))
    z = np.frombuffer(points.data, dtype='<f4').reshape(H, W, 4)[:, :, 2]
    assert np.nanmax(z) <= 2.0 and np.isfinite(z).sum() > 10
    rejected = harness.set_params(points_max_depth=-1.0)[0]
    assert not rejected.successful and 'out of range' in rejected.reason


def test_raw_images_are_rectified_in_the_node(make_harness: Any) -> None:
    harness = make_harness(rectify=True)
    ns = harness.namespace
    assert subscribed(harness) == {f'{ns}/left/image_raw': 'sensor_msgs/msg/Image',
                                   f'{ns}/right/image_raw': 'sensor_msgs/msg/Image'}
    harness.calibration = raw_infos(W, H)
    raw = smooth(2)
    _, msg = harness.request_disparity(20, raw)
    check_disparity_fields(msg, height=H, width=W, max_disparity_px=192)  # f, t from P
    expected, _ = Rectifier().rectify(raw, raw, *harness.calibration)
    np.testing.assert_array_equal(harness.matcher.calls[-1]['left'], expected)
    assert harness.stereo._pipeline.rectifier.computed == 1  # once for every pair


def test_compressed_raw_images_use_the_image_raw_compressed_topics(make_harness: Any) -> None:
    harness = make_harness(rectify=True, image_transport='compressed')
    harness.compression = 'png'
    ns = harness.namespace
    assert set(subscribed(harness)) == {f'{ns}/left/image_raw/compressed',
                                        f'{ns}/right/image_raw/compressed'}
    harness.calibration = raw_infos(W, H, model='equidistant')
    raw = smooth(3)
    harness.request_disparity(30, raw)
    expected, _ = Rectifier().rectify(raw, raw, *harness.calibration)
    np.testing.assert_array_equal(harness.matcher.calls[-1]['left'], expected)


def test_bad_inputs_of_the_new_kinds_are_counted_and_diagnosed(make_harness: Any) -> None:
    harness = make_harness(rectify=True, image_transport='compressed',
                           diagnostics_period_seconds=0.2)
    left_info, right_info = raw_infos(W, H)
    right_info.distortion_model = 'fov'
    harness.calibration = (left_info, right_info)
    image = smooth(4)
    stats = harness.stereo.stats
    assert harness.publish_until(lambda: stats.summary().drops.get('bad_calibration', 0) > 0,
                                 lambda k: harness.publish_pair(40 + k, image))
    # Undecodable data on a good calibration: dropped too, and the node keeps going.
    harness.calibration = raw_infos(W, H)
    harness.request_disparity(500, image)

    def publish_broken(k: int) -> None:
        broken = harness.image_message(image, 'bgr8', 1_000 + k, 'cam_left_optical')
        broken.data = broken.data[:len(broken.data) // 3]  # truncated
        harness.pubs[harness.image_topics[0]].publish(broken)
        harness.pubs[harness.image_topics[1]].publish(
            harness.image_message(image, 'bgr8', 1_000 + k, 'cam_right_optical'))

    assert harness.publish_until(lambda: stats.summary().drops.get('undecodable', 0) > 0,
                                 publish_broken)
    assert harness.wait(lambda: (s := harness.latest_status()) is not None
                        and int(s['drops.bad_calibration']) > 0
                        and int(s['drops.undecodable']) > 0, 5.0)
    harness.request_disparity(10_000, image)


# --- /clock replay -----------------------------------------------------------------------------


@pytest.mark.timeout(240)
def test_a_bag_replayed_with_clock_drives_a_node_with_use_sim_time(make_harness: Any,
                                                                    tmp_path: Path) -> None:
    from acv_ros.bag.io import BagReader, TopicNames
    from acv_ros.bag.live import BAG_COMMAND, ChildProcess, dds_environment
    from acv_ros.bag.sample import write_sample

    harness = make_harness(use_sim_time=True, diagnostics_period_seconds=0.2)
    ns = harness.namespace
    bag = tmp_path / 'sample'
    topics = TopicNames(f'{ns}/left/image_rect', f'{ns}/right/image_rect',
                        f'{ns}/left/camera_info', f'{ns}/right/camera_info')
    write_sample(bag, pairs=12, size=(64, 48), max_disparity_px=12, topics=topics)
    with BagReader(bag) as reader:
        start_ns, end_ns = reader.start_time_ns, reader.end_time_ns
    first_status = len(harness.messages('diagnostics'))
    player = ChildProcess([*BAG_COMMAND, 'play', str(bag), '--clock', '--rate', '0.5',
                           '--topics', *topics.as_tuple(), '--wait-for-subscribers', '60'],
                          dds_environment(DOMAIN), tmp_path / 'play.log')
    assert player.wait(120) == 0, player.text()
    player.stop()
    assert 'published the bag time' in player.text() and 'at 40 Hz' in player.text()
    assert harness.wait(lambda: harness.stereo.stats.summary().published >= 10, 10.0), (
        harness.stereo.accounting())
    time.sleep(0.5)  # a few more reports, after the last /clock
    stamps = []
    latencies = []
    for array in harness.messages('diagnostics')[first_status:]:
        for status in array.status:
            if status.name == harness.status_name:
                stamps.append(stamp_ns(array))
                values = {kv.key: kv.value for kv in status.values}
                if values['latency_ms.last'] != 'nan':
                    latencies.append(float(values['latency_ms.last']))
    bag_stamps = [s for s in stamps if s != 0]  # 0: no /clock received yet
    assert len(bag_stamps) >= 5, stamps
    # On the bag's clock (2023), not the wall clock's.
    assert all(start_ns <= s <= end_ns + 100_000_000 for s in bag_stamps), (
        [s - start_ns for s in bag_stamps], end_ns - start_ns)
    assert bag_stamps == sorted(bag_stamps) and bag_stamps[-1] > bag_stamps[0]
    assert abs(time.time_ns() - bag_stamps[-1]) > 3600 * 1_000_000_000
    # Latencies on the bag's clock: a clock period, not a year.
    assert latencies and all(-1_000.0 < value < 1_000.0 for value in latencies), latencies
