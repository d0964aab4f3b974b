"""``acv-bag play`` and ``acv-bag record`` over DDS on this machine (raw CDR both ways)."""

from __future__ import annotations

import signal
import threading
import time

import numpy as np
import pytest
from test_bag_support import read_topic
from test_node_support import random_domain_id

from acv_ros.bag.io import BagError, BagReader
from acv_ros.bag.live import BAG_COMMAND, ChildProcess, dds_environment
from acv_ros.bag.play import play
from acv_ros.bag.record import parse_topic_specs
from acv_ros.bag.sample import write_sample

pytestmark = [pytest.mark.ros, pytest.mark.timeout(240)]

FRAMES = 5
TOPICS = ['/left/image_rect', '/right/image_rect', '/left/camera_info', '/right/camera_info']
START_TIMEOUT_S = 60.0
#: Player start-up and discovery take a few seconds of this; the rest is several passes.
LOOP_S = 8.0


@pytest.fixture(scope='module')
def sample(tmp_path_factory):
    path = tmp_path_factory.mktemp('play') / 'sample'
    write_sample(path, pairs=FRAMES, size=(64, 48), max_disparity_px=12)
    return path


def _record(tmp_path, env, topics, *extra):
    out = tmp_path / 'recorded'
    proc = ChildProcess([*BAG_COMMAND, 'record', str(out), '--topics', *topics, *extra], env,
                   tmp_path / 'record.log')
    return out, proc


def _play(tmp_path, env, bag, *extra, name='play'):
    return ChildProcess([*BAG_COMMAND, 'play', str(bag), '--wait-for-subscribers',
                         str(START_TIMEOUT_S), *extra], env, tmp_path / f'{name}.log')


def test_play_to_record_round_trip_keeps_bytes_and_timing(tmp_path, sample):
    env = dds_environment(random_domain_id())
    # Types given: the recorder subscribes (reliable) before any publisher exists.
    typed = [f'{t}={"sensor_msgs/msg/Image" if "image" in t else "sensor_msgs/msg/CameraInfo"}'
             for t in TOPICS]
    out, recorder = _record(tmp_path, env, typed, '--qos', 'reliable')
    try:
        assert recorder.wait_for('recording /right/camera_info', START_TIMEOUT_S), recorder.text()
        player = _play(tmp_path, env, sample, '--topics', *TOPICS, '--rate', '0.5')
        assert player.wait(120) == 0, player.text()
        assert 'published 20 messages' in player.text()
    finally:
        code = recorder.stop(signal.SIGINT)
    assert code == 0, recorder.text()
    assert 'interrupted; wrote 20 messages' in recorder.text()
    for topic in TOPICS:
        original = read_topic(sample, topic)
        recorded = read_topic(out, topic)
        # Raw CDR both ways: the very bytes of the recording arrive (DDS pads the payload
        # to a multiple of 4 bytes with zeros).
        assert len(recorded) == len(original) == FRAMES
        for (_t, _m, got), (_u, _n, sent) in zip(recorded, original, strict=True):
            assert got[: len(sent)] == sent and got[len(sent):] == bytes(-len(sent) % 4)
        # Original spacing (100 ms) divided by the rate (0.5).
        gaps = np.diff([t for t, _m, _r in recorded]) / 1e6
        assert np.all(np.abs(gaps - 200.0) < 60.0), gaps
    with BagReader(out) as bag:
        assert bag.offered_qos('/left/image_rect')  # the publisher's QoS is recorded


def test_auto_qos_types_from_the_graph_and_max_messages(tmp_path, sample):
    env = dds_environment(random_domain_id())
    out, recorder = _record(tmp_path, env, ['/left/image_rect'], '--max-messages', '3')
    try:
        # The recorder waits for a publisher to learn the type and QoS, the player for it.
        player = _play(tmp_path, env, sample, '--topics', '/left/image_rect', '--qos', 'sensor',
                       '--loop')
        assert recorder.wait(120) == 0, recorder.text()
    finally:
        recorder.stop()
        player_code = player.stop(signal.SIGINT)
    assert player_code == 0, player.text()
    assert 'interrupted' in player.text() or 'done' in player.text()
    text = recorder.text()
    assert 'recording /left/image_rect (sensor_msgs/msg/Image, sensor QoS)' in text
    assert '3 messages recorded' in text
    assert len(read_topic(out, '/left/image_rect')) == 3


def test_loop_repeats_and_sigterm_closes_the_recording(tmp_path, sample):
    env = dds_environment(random_domain_id())
    out, recorder = _record(tmp_path, env, ['/left/camera_info=sensor_msgs/msg/CameraInfo'],
                            '--qos', 'reliable')
    player = None
    try:
        assert recorder.wait_for('recording', START_TIMEOUT_S), recorder.text()
        player = _play(tmp_path, env, sample, '--topics', '/left/camera_info', '--loop',
                       '--rate', '4')
        time.sleep(LOOP_S)  # a few passes over the five frames
    finally:
        if player is not None:
            assert player.stop(signal.SIGINT) == 0, player.text()
        code = recorder.stop(signal.SIGTERM)
    assert code == 0, recorder.text()
    count = len(read_topic(out, '/left/camera_info'))
    assert count > 2 * FRAMES, recorder.text()


def test_duration_stops_recording_and_unseen_topics_are_reported(tmp_path):
    env = dds_environment(random_domain_id())
    out, recorder = _record(tmp_path, env, ['/nobody/publishes'], '--duration', '1')
    assert recorder.wait(60) == 0, recorder.text()
    recorder.stop()
    text = recorder.text()
    assert 'duration of 1 s reached; wrote 0 messages' in text
    assert 'never published: /nobody/publishes' in text
    with BagReader(out) as bag:
        assert bag.message_count == 0


def test_player_refuses_missing_topics_with_one_line(tmp_path, sample):
    env = dds_environment(random_domain_id())
    player = _play(tmp_path, env, sample, '--topics', '/nope')
    assert player.wait(60) == 2
    player.stop()
    lines = [line for line in player.text().splitlines() if line.strip()]
    assert len(lines) == 1 and 'missing topic(s) /nope' in lines[0]


def test_stop_while_waiting_for_subscribers_is_reported_as_interrupted(sample):
    import rclpy
    from rclpy.node import Node
    from test_reliability_support import make_context

    context = make_context(random_domain_id())
    node = Node('player_waiting', context=context)
    stop = threading.Event()
    timer = threading.Timer(0.5, stop.set)
    timer.start()
    started = time.monotonic()
    try:
        stats = play(sample, node=node, topics=['/left/image_rect'], wait_for_subscribers=30.0,
                     stop=stop)
    finally:
        timer.cancel()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    assert time.monotonic() - started < 10.0
    assert stats.interrupted and stats.total == 0 and stats.loops == 0


def test_topic_specs():
    assert parse_topic_specs(['/a', '/b=pkg/msg/T']) == {'/a': None, '/b': 'pkg/msg/T'}
    for bad in ('a', '/a='):
        with pytest.raises(BagError):
            parse_topic_specs([bad])


def test_compressed_images_are_played_unchanged(tmp_path):
    bag = tmp_path / 'jpeg'
    write_sample(bag, pairs=3, size=(64, 48), max_disparity_px=12, compression='jpeg')
    topics = ['/left/image_rect/compressed', '/right/image_rect/compressed']
    env = dds_environment(random_domain_id())
    out, recorder = _record(tmp_path, env, [f'{t}=sensor_msgs/msg/CompressedImage'
                                            for t in topics], '--qos', 'reliable')
    try:
        assert recorder.wait_for(f'recording {topics[1]}', START_TIMEOUT_S), recorder.text()
        player = _play(tmp_path, env, bag, '--topics', *topics, '--rate', '2')
        assert player.wait(120) == 0, player.text()
    finally:
        assert recorder.stop(signal.SIGINT) == 0, recorder.text()
    for topic in topics:
        original, recorded = read_topic(bag, topic), read_topic(out, topic)
        assert len(recorded) == len(original) == 3
        for (_t, got, raw), (_u, sent, sent_raw) in zip(recorded, original, strict=True):
            assert raw[: len(sent_raw)] == sent_raw
            assert got.format == sent.format == 'rgb8; jpeg compressed bgr8'


def test_clock_publishes_the_bag_time_as_it_plays(sample):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import CameraInfo
    from test_reliability_support import make_context

    with BagReader(sample) as bag:
        first_ns = min(m.log_time_ns for m in bag.messages(['/left/camera_info']))
        last_ns = max(m.log_time_ns for m in bag.messages(['/left/camera_info']))
    context = make_context(random_domain_id())
    player = Node('player_with_clock', context=context)
    listener = Node('clock_listener', context=context)
    received: list[int] = []
    listener.create_subscription(  # as a node's time source subscribes
        Clock, '/clock', lambda m: received.append(m.clock.sec * 1_000_000_000 + m.clock.nanosec),
        QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
    # Something to wait for: once it is matched, so is /clock (same participants).
    listener.create_subscription(CameraInfo, '/left/camera_info', lambda m: None, 10)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(listener)
    done = threading.Event()
    spinner = threading.Thread(target=lambda: [executor.spin_once(timeout_sec=0.02)
                                               for _ in iter(done.is_set, True)], daemon=True)
    spinner.start()
    try:
        with pytest.raises(BagError, match='--clock must be in'):
            play(sample, node=player, clock_hz=0.0)
        started = time.monotonic()
        stats = play(sample, node=player, topics=['/left/camera_info'], rate=0.5, clock_hz=50.0,
                     wait_for_subscribers=10.0)
        elapsed = time.monotonic() - started
        time.sleep(0.2)
    finally:
        done.set()
        spinner.join(5)
        executor.shutdown()
        player.destroy_node()
        listener.destroy_node()
        rclpy.try_shutdown(context=context)
    # 0.4 s of recording at half speed: 0.8 s of ticks at 50 Hz.
    assert 35 <= stats.clock_ticks <= 45, stats.clock_ticks
    assert len(received) >= 0.8 * stats.clock_ticks
    assert received == sorted(received)
    assert 0 <= received[0] - first_ns < 5_000_000  # it starts at the first message's time
    assert first_ns < received[-1] <= last_ns + 50_000_000
    # The bag time runs at half the wall clock's speed.
    assert (received[-1] - received[0]) / 1e9 == pytest.approx((last_ns - first_ns) / 1e9,
                                                               abs=0.05)
    assert elapsed < 10.0


def test_clock_ticks_keep_their_rate_and_skip_what_they_missed(monkeypatch):
    from types import SimpleNamespace

    from acv_ros.bag import play as bag_play

    published: list[int] = []
    publisher = SimpleNamespace(
        publish=lambda m: published.append(m.clock.sec * 1_000_000_000 + m.clock.nanosec))
    node = SimpleNamespace(create_publisher=lambda *args, **kwargs: publisher)
    now = [100.0]
    monkeypatch.setattr(bag_play.time, 'monotonic', lambda: now[0])
    stats = bag_play.PlayStats()
    clock = bag_play._BagClock(node, 10.0, 2.0, stats)  # 10 Hz, the bag at twice the speed
    assert clock.tick() == float('inf')  # nothing before the first message
    clock.start(5_000_000_000, 100.0)
    assert published == [5_000_000_000]
    now[0] = 100.05
    assert clock.tick() == pytest.approx(0.05) and len(published) == 1
    now[0] = 100.1
    assert clock.tick() == pytest.approx(0.1)
    assert published[-1] == 5_200_000_000  # 0.1 s of wall time is 0.2 s of bag time
    now[0] = 100.55  # a long publish: four ticks were missed
    assert clock.tick() == pytest.approx(0.1)  # one now, the next a period later
    assert published[-1] == 6_100_000_000 and stats.clock_ticks == 3
    assert clock.tick() == pytest.approx(0.1) and stats.clock_ticks == 3
