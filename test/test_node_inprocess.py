"""StereoNode over real DDS inside the test process, with a deterministic matcher.

The matcher is injected through the constructor, so these tests check the node's own logic
(every output value, parameter validation, drop counting, diagnostics) in a few seconds;
test_node_process.py runs the real network in a separate process.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from test_node_support import (
    CX_LEFT,
    CX_RIGHT,
    DdsPeer,
    RampMatcher,
    check_depth,
    check_disparity_fields,
    random_domain_id,
    stamp_ns,
)

from acv_core.errors import InputError

rclpy = pytest.importorskip('rclpy')

from acv_ros.node import StereoNode  # noqa: E402
from acv_ros.pipeline import DELTA_D_NET_PX  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.timeout(120)]

H, W = 24, 160
OFFSET = CX_LEFT - CX_RIGHT


class Harness(DdsPeer):
    """A StereoNode (own namespace, so topics never cross between tests) and its peer."""

    def __init__(self, context: Any, name: str, matcher: RampMatcher, **params: Any) -> None:
        from rclpy.parameter import Parameter

        self.matcher = matcher
        self.stereo = StereoNode(
            name, matcher=matcher, context=context, namespace=f'/{name}_ns',
            parameter_overrides=[Parameter(k, value=v) for k, v in params.items()],
        )
        super().__init__(context, f'/{name}_ns', name, extra_nodes=(self.stereo,))
        assert self.wait(self.connected), 'the node and its peer did not discover each other'

    def close(self) -> None:
        super().close()
        assert self.stereo.stop(5)
        self.stereo.destroy_node()


@pytest.fixture(scope='module')
def context() -> Iterator[Any]:
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=random_domain_id())
    yield ctx
    rclpy.try_shutdown(context=ctx)


_COUNTER = iter(range(1000))
_PID = os.getpid()  # keeps a concurrent run of this suite apart


@pytest.fixture
def make_harness(context: Any) -> Iterator[Any]:
    made: list[Harness] = []

    def make(delay_s: float = 0.0, **params: Any) -> Harness:
        name = f'stereo_test_{_PID}_{next(_COUNTER)}'
        h = Harness(context, name, RampMatcher(delay_s), **params)
        made.append(h)
        return h

    yield make
    for h in made:
        h.close()


@pytest.fixture
def harness(make_harness: Any) -> Harness:
    return make_harness()


def pixels(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(H, W, 3), dtype=np.uint8)


def ramp_disparity(max_disparity_px: int) -> np.ndarray:
    """What the node must publish for RampMatcher (d_net = column / 4)."""
    d_net = np.tile(np.arange(W, dtype=np.float32) / 4.0, (H, 1))
    d = d_net - np.float32(OFFSET)
    return np.where((d >= 0) & (d_net <= max_disparity_px), d, np.float32(-1.0))


def test_every_output_value(harness: Harness) -> None:
    image = pixels()
    stamp = 1_700_000_000_123_456_789
    stamps, msg = harness.request_disparity(stamp, image)
    # The left header, to the nanosecond (the first attempt may beat its camera_info).
    assert stamp_ns(msg) in stamps
    assert msg.header.stamp.sec == 1_700_000_000
    disparity = check_disparity_fields(msg, height=H, width=W, max_disparity_px=192)
    assert msg.delta_d == DELTA_D_NET_PX
    np.testing.assert_array_equal(disparity, ramp_disparity(192))
    # bgr8 reaches the matcher unchanged, with its colour order.
    call = harness.matcher.calls[-1]
    assert call['color_order'] == 'bgr'
    np.testing.assert_array_equal(call['left'], image)

    def output(topic: str) -> Any:
        return next((m for m in harness.messages(topic) if stamp_ns(m) == stamp_ns(msg)), None)

    assert harness.wait(lambda: output('depth') and output('confidence'))
    check_depth(output('depth'), msg, disparity)
    confidence_msg = output('confidence')
    assert confidence_msg.header == msg.header
    confidence = np.frombuffer(confidence_msg.data, dtype='<f4').reshape(H, W)
    np.testing.assert_allclose(confidence[0], np.linspace(0.0, 1.0, W), atol=1e-6)


def test_mono8_input(harness: Harness) -> None:
    mono = pixels(1)[:, :, 0].copy()
    harness.request_disparity(5, mono, encoding='mono8')
    call = harness.matcher.calls[-1]
    assert call['shape'] == (H, W)
    np.testing.assert_array_equal(call['left'], mono)


def test_runtime_max_disparity_applies_to_the_next_pair(harness: Harness) -> None:
    results = harness.set_params(max_disparity=24)
    assert results[0].successful, results[0].reason
    assert harness.get_param('max_disparity') == 24
    _, msg = harness.request_disparity(10, pixels())
    disparity = check_disparity_fields(msg, height=H, width=W, max_disparity_px=24)
    np.testing.assert_array_equal(disparity, ramp_disparity(24))
    assert harness.matcher.calls[-1]['max_disparity_px'] == 24


def test_runtime_outputs_can_be_switched_off(harness: Harness) -> None:
    assert all(r.successful for r in harness.set_params(publish_depth=False,
                                                        publish_confidence=False))
    harness.request_disparity(10, pixels())
    time.sleep(0.3)
    assert harness.count('depth') == 0 and harness.count('confidence') == 0


@pytest.mark.parametrize(
    ('values', 'words'),
    [
        ({'max_disparity': -5}, 'out of range'),
        ({'max_disparity': 0}, 'out of range'),
        ({'max_disparity': 100000}, 'out of range'),
        ({'max_disparity': 'wide'}, 'Wrong parameter type'),
        ({'max_disparity': 64.0}, 'Wrong parameter type'),
        ({'min_disparity': 300}, 'must be less than max_disparity'),
        ({'input_scale': 0.0}, 'out of range'),
        ({'confidence_threshold': 2.0}, 'out of range'),
        ({'model': 'acvnet'}, 'read-only'),
        ({'queue_size': 3}, 'read-only'),
        ({'publish_depth': 'yes'}, 'Wrong parameter type'),
    ],
)
def test_invalid_parameter_values_are_rejected_with_a_reason(
    harness: Harness, values: dict[str, Any], words: str
) -> None:
    name = next(iter(values))
    before = harness.get_param(name)
    results = harness.set_params(**values)
    assert not results[0].successful
    assert words in results[0].reason
    assert harness.get_param(name) == before
    assert harness.stereo.pipeline_config.max_disparity_px == 192


def test_unsupported_encoding_is_counted_and_the_node_keeps_going(harness: Harness) -> None:
    image = pixels()
    assert harness.publish_until(
        lambda: harness.stereo.stats.summary().drops.get('bad_encoding', 0) > 0,
        lambda k: harness.publish_pair(20 + k, image[:, :, :2].copy(), encoding='yuv422'),
    )
    harness.request_disparity(40, image)


def test_frames_without_camera_info_are_counted(harness: Harness) -> None:
    assert harness.publish_until(
        lambda: harness.stereo.stats.summary().drops.get('no_camera_info', 0) >= 1,
        lambda k: harness.publish_pair(7 + k, pixels(), infos=False),
    )
    assert harness.count('disparity') == 0


def test_diagnostics_report_counts_and_timings(make_harness: Any) -> None:
    harness = make_harness(diagnostics_period_seconds=0.2, max_disparity=64)
    assert harness.wait(lambda: harness.latest_status() is not None, 5.0)
    before = harness.latest_status()
    assert before is not None
    assert (before['max_disparity_px'], before['network_max_disparity_px']) == ('64', 'none yet')
    image = pixels()
    for i in range(3):
        harness.request_disparity(100 + 10 * i, image, period_s=0.25)
    assert harness.wait(
        lambda: (s := harness.latest_status()) is not None and int(s['published']) >= 3, 5.0
    )
    values = harness.latest_status()
    assert values is not None
    for key in ('input_rate_hz', 'left_images', 'right_images', 'pairs', 'published', 'dropped',
                'drops.no_partner', 'drops.superseded', 'drops.bad_encoding', 'queued',
                'inference_ms.mean', 'latency_ms.max', 'processing_ms.last', 'sync_resets'):
        assert key in values, key
    assert float(values['inference_ms.last']) == 1.0
    # The matcher runs its weights' trained 192 px for the requested 64.
    assert (values['max_disparity_px'], values['network_max_disparity_px']) == ('64', '192')
    accounted = int(values['published']) + int(values['dropped']) + int(values['queued'])
    assert int(values['left_images']) == accounted + int(values['in_progress'])


def test_a_request_beyond_the_trained_range_is_reported(make_harness: Any) -> None:
    """max_disparity at input_scale over the weights' trained range: what the matcher says
    of it is in diagnostics from the change on, and gone when the request fits again."""
    harness = make_harness(diagnostics_period_seconds=0.2, max_disparity=64)

    def reported(expected: str) -> bool:
        status = harness.latest_status()
        return status is not None and status['beyond_trained_range'] == expected

    assert harness.wait(lambda: reported('no'), 5.0)
    results = harness.set_params(input_scale=2.0, max_disparity=100)
    assert all(r.successful for r in results), results
    assert harness.wait(lambda: reported('over 200 px, trained 192'), 5.0)
    results = harness.set_params(max_disparity=96)  # 192 px at input_scale 2: covered
    assert results[0].successful, results[0].reason
    assert harness.wait(lambda: reported('no'), 5.0)


def test_pairs_slower_than_the_diagnostics_period_are_not_reported_unpaired(
    make_harness: Any,
) -> None:
    """A healthy 2 Hz stream against a 0.2 s diagnostics period: every status is OK."""
    harness = make_harness(diagnostics_period_seconds=0.2)
    image = pixels()
    harness.request_disparity(1, image)  # camera_info in place
    first = len(harness.messages('diagnostics'))
    for i in range(5):
        harness.publish_pair(2_000_000_000 + i * 500_000_000, image)
        time.sleep(0.5)
    assert harness.wait(lambda: harness.count('disparity') >= 6, 5.0)
    statuses = [status for array in harness.messages('diagnostics')[first:]
                for status in array.status if status.name == harness.status_name]
    assert len(statuses) >= 8  # about 12 reports in 2.5 s, several between two pairs
    assert [s.message for s in statuses if s.level != s.OK] == []


def test_slow_inference_drops_superseded_pairs_and_never_blocks(make_harness: Any) -> None:
    harness = make_harness(delay_s=0.3)
    image = pixels()
    harness.request_disparity(1, image)  # camera_info in place
    start = time.monotonic()
    for i in range(30):  # 1 s at 30 Hz against 0.3 s per frame
        harness.publish_pair(1_000_000 + i * 33_333_333, image)
        time.sleep(1 / 30)
    # The parameter service answers while inference runs.
    assert harness.get_param('max_disparity') == 192
    stats = harness.stereo.stats
    assert harness.wait(lambda: stats.summary().left_images >= 30, 5.0)
    assert harness.wait(lambda: harness.stereo.in_flight == 0, 5.0)
    summary = stats.summary()
    assert summary.drops.get('superseded', 0) > 10
    assert summary.published <= 8
    assert summary.published + summary.dropped == summary.left_images
    # Every output is at most about two inference times old when it is published.
    assert summary.processing_ms[2] < 2 * 300 + 300
    assert time.monotonic() - start < 10


def test_qos_defaults_and_overrides(make_harness: Any) -> None:
    from rclpy.parameter import Parameter
    from rclpy.qos import ReliabilityPolicy, qos_profile_sensor_data

    def reliability(node: StereoNode, topic: str) -> Any:
        infos = node.get_subscriptions_info_by_topic(topic)
        ours = [i for i in infos if i.node_name == node.get_name()]
        assert len(ours) == 1
        return ours[0].qos_profile.reliability

    default = make_harness()
    for topic in ('left/image_rect', 'right/image_rect', 'left/camera_info',
                  'right/camera_info'):
        assert reliability(default.stereo, f'{default.namespace}/{topic}') == (
            ReliabilityPolicy.BEST_EFFORT
        )
    system = make_harness(use_system_default_qos=True)
    key = f'qos_overrides.{system.namespace}/left/image_rect.subscription.reliability'
    assert system.stereo.get_parameter(key).value == 'system_default'
    default_key = key.replace(system.namespace, default.namespace)
    assert default.stereo.get_parameter(default_key).value == 'best_effort'

    name = f'stereo_test_{_PID}_{next(_COUNTER)}'
    topic = f'/{name}_ns/right/image_rect'
    node = StereoNode(
        name, matcher=RampMatcher(), context=default.stereo.context, namespace=f'/{name}_ns',
        parameter_overrides=[
            Parameter(f'qos_overrides.{topic}.subscription.reliability', value='reliable')
        ],
    )
    try:
        assert reliability(node, topic) == ReliabilityPolicy.RELIABLE
        # The override stays on its topic: not the subscriptions made after it, nor rclpy's
        # shared SensorData profile.
        for other in ('left/image_rect', 'left/camera_info', 'right/camera_info'):
            assert reliability(node, f'/{name}_ns/{other}') == ReliabilityPolicy.BEST_EFFORT
        assert qos_profile_sensor_data.reliability == ReliabilityPolicy.BEST_EFFORT
    finally:
        node.stop(5)
        node.destroy_node()


def test_bag_loop_resets_the_synchroniser(make_harness: Any) -> None:
    harness = make_harness(diagnostics_period_seconds=0.2)
    image = pixels()
    harness.request_disparity(50_000_000_000, image)
    # The bag starts again: stamps go back by 50 s and frames must keep coming.
    stamps, msg = harness.request_disparity(1_000, image)
    assert stamp_ns(msg) in stamps
    assert harness.wait(
        lambda: (s := harness.latest_status()) is not None and int(s['sync_resets']) == 1, 5.0
    )


def test_suspicious_camera_info_is_reported_in_diagnostics(make_harness: Any) -> None:
    from test_node_support import ros_image, ros_infos

    harness = make_harness(diagnostics_period_seconds=0.2)
    image = pixels()
    left_info, right_info = ros_infos(W, H)
    right_info.p = list(left_info.p)  # baseline 0: the right P copied from the left

    def publish(k: int) -> None:
        harness.pubs['left/camera_info'].publish(left_info)
        harness.pubs['right/camera_info'].publish(right_info)
        harness.pubs['left/image_rect'].publish(ros_image(image, 'bgr8', 10 + k))
        harness.pubs['right/image_rect'].publish(ros_image(image, 'bgr8', 10 + k))

    assert harness.publish_until(lambda: harness.count('disparity') > 0, publish)
    depth = harness.messages('disparity')[0]
    assert depth.t == 0.0

    def warned() -> bool:
        status = harness.latest_status()
        return status is not None and 'baseline' in status['camera_info_warnings']

    assert harness.wait(warned, 5.0)


def test_parameter_change_during_inference_applies_to_the_next_pair(make_harness: Any) -> None:
    harness = make_harness(delay_s=0.5)
    image = pixels()
    harness.request_disparity(1, image, period_s=1.0)  # camera_info in place
    done = harness.count('disparity')
    harness.publish_pair(1_000_000, image)
    assert harness.wait(lambda: len(harness.matcher.calls) >= 2, 5.0)  # inference running
    assert harness.set_params(max_disparity=24)[0].successful
    assert harness.wait(lambda: harness.count('disparity') > done, 5.0)
    in_progress = harness.messages('disparity')[done]
    assert stamp_ns(in_progress) == 1_000_000
    assert in_progress.max_disparity == 192.0 - OFFSET  # started before the change
    _, msg = harness.request_disparity(2_000_000, image, period_s=1.0)
    assert msg.max_disparity == 24.0 - OFFSET


class _PreparingMatcher(RampMatcher):
    """A runtime backend's stand-in: ``prepare`` is what StereoMatcher.prepare does first."""

    backend = 'openvino-int8'

    def __init__(self, fails: bool = False) -> None:
        super().__init__()
        self.fails = fails
        self.prepared = 0

    def prepare(self) -> float:
        self.prepared += 1
        assert not self.calls  # before any pair
        if self.fails:
            raise InputError('not enough memory to quantise')
        return 3.5


@pytest.mark.parametrize('fails', (False, True))
def test_a_runtime_backend_is_prepared_before_the_images_come(context: Any, fails: bool) -> None:
    """The node makes a runtime backend's export as it starts, once; where that fails it
    starts anyway (the first pair tries again)."""
    matcher = _PreparingMatcher(fails)
    name = f'stereo_test_{_PID}_{next(_COUNTER)}'
    node = StereoNode(name, matcher=matcher, context=context, namespace=f'/{name}_ns')
    try:
        assert matcher.prepared == 1 and not matcher.calls
        assert node.matcher is matcher
        assert len(list(node.subscriptions)) == 4  # it starts either way
    finally:
        node.stop(5)
        node.destroy_node()
    ramp = RampMatcher()  # the torch backend, or a matcher without prepare: nothing to do
    node = StereoNode(f'{name}_torch', matcher=ramp, context=context, namespace=f'/{name}_t')
    try:
        assert not ramp.calls and not hasattr(ramp, 'prepared')
    finally:
        node.stop(5)
        node.destroy_node()
