"""Faults: a player killed and restarted, late camera_info, interrupts of real processes.

Already covered elsewhere and not repeated here: SIGINT during inference and start-up errors
(test_node_process.py), a parameter change during inference (test_node_inprocess.py, with a
slow stand-in matcher), SIGINT/SIGTERM of ``acv-bag play``/``record`` between messages
(test_bag_play_record.py), a signal inside ``process_bag`` (test_bag_process.py) and late
camera_info in a bag (test_bag_process.py).

Added: the real ``acv-bag play`` SIGKILLed mid-stream and started again while the real node
(its own process) keeps going, a parameter change through the service while that node runs
inference, SIGTERM to the node and to the player while frames flow; camera_info arriving
seconds after the images in the live node; ``acv-bag process`` as a real process interrupted
by SIGINT or SIGTERM in the middle of inference (valid partial output, a summary saying
where it stopped, no traceback).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_bag_support import keep_torch_threads, read_topic, stamp_ns  # noqa: F401
from test_node_support import DdsPeer, make_random_weights, random_domain_id
from test_reliability_support import (
    NS,
    FrameSpec,
    ImageSpec,
    good_infos,
    harness_factory,
    make_context,
    rclpy_context,
)

from acv_ros.bag.io import BagReader, TopicNames
from acv_ros.bag.live import BAG_COMMAND, ChildProcess, dds_environment, node_command
from acv_ros.bag.sample import write_sample

rclpy = pytest.importorskip('rclpy')

START_TIMEOUT_S = 120.0
SIZE = (64, 48)
MAX_DISPARITY_PX = 32
NETWORK = {'device': 'cpu', 'precision': 'fp32', 'threads': 1,
           'max_disparity': MAX_DISPARITY_PX}


@pytest.fixture(scope='module')
def weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_random_weights(tmp_path_factory.mktemp('weights') / 'random_fast.safetensors',
                               max_disparity_px=MAX_DISPARITY_PX)


def _status(peer: DdsPeer) -> dict[str, str]:
    status = peer.latest_status()
    assert status is not None, 'no diagnostics from the node'
    return status


def _accounted(status: dict[str, str]) -> bool:
    return int(status['left_images']) == (
        int(status['published']) + int(status['dropped']) + int(status['queued'])
        + int(status['in_progress']))


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.usefixtures('keep_torch_threads')
@pytest.mark.timeout(420)
def test_player_killed_and_restarted_while_the_node_keeps_going(
    weights: Path, tmp_path: Path
) -> None:
    namespace = f'/acv_faults_{os.getpid()}'
    topics = TopicNames(*(f'{namespace}/{t}' for t in (
        'left/image_rect', 'right/image_rect', 'left/camera_info', 'right/camera_info')))
    sample = tmp_path / 'sample'
    camera = write_sample(sample, pairs=20, size=SIZE, max_disparity_px=12, topics=topics)
    offset = camera.cx_offset_px
    env = dds_environment(random_domain_id())
    node = ChildProcess(
        [*node_command({**NETWORK, 'weights': str(weights),
                        'diagnostics_period_seconds': 0.5}), '-r', f'__ns:={namespace}'],
        env, tmp_path / 'node.log')
    context = make_context(int(env['ROS_DOMAIN_ID']))
    peer = DdsPeer(context, namespace)
    players: list[ChildProcess] = []

    def play() -> ChildProcess:
        player = ChildProcess(
            [*BAG_COMMAND, 'play', str(sample), '--loop', '--topics', *topics.as_tuple(),
             '--wait-for-subscribers', str(START_TIMEOUT_S)],
            env, tmp_path / f'play{len(players)}.log')
        players.append(player)
        return player

    try:
        assert peer.wait(lambda: node.running() and peer.connected(), START_TIMEOUT_S), (
            node.text())
        first = play()
        assert peer.wait(lambda: peer.count('disparity') >= 3, 90.0), (node.text(),
                                                                       first.text())
        first.popen.kill()  # no chance to clean up
        assert first.wait(10) == -signal.SIGKILL
        before = peer.count('disparity')
        time.sleep(2.0)  # the node idles with a publisher gone without a goodbye
        assert node.running(), node.text()
        status = _status(peer)
        assert _accounted(status), status

        second = play()
        assert peer.wait(lambda: peer.count('disparity') >= before + 3, 90.0), (
            node.text(), second.text())
        assert node.running()
        # The restarted player's stamps went back: the synchroniser started again.
        assert peer.wait(lambda: int(_status(peer)['sync_resets']) >= 1, 10.0)

        # A runtime parameter change while inference runs applies to the next pairs.
        results = peer.set_params(max_disparity=24)
        assert results[0].successful, results[0].reason
        changed = peer.count('disparity')
        assert peer.wait(lambda: any(
            m.max_disparity == pytest.approx(24 - offset)
            for m in peer.messages('disparity')[changed:]), 60.0)
        bag_stamps = {stamp_ns(m) for _t, m, _r in read_topic(sample, topics.left)}
        assert all(stamp_ns(m) in bag_stamps for m in peer.messages('disparity'))

        # SIGTERM while frames keep coming: exit 0, no traceback; then the player.
        assert node.stop(signal.SIGTERM, timeout_s=60.0) == 0
        assert second.stop(signal.SIGTERM) == 0
    finally:
        for player in players:
            player.stop(signal.SIGKILL, timeout_s=5.0)
        node.stop(signal.SIGKILL, timeout_s=5.0)
        peer.close()
        rclpy.try_shutdown(context=context)
    node_output = node.text()
    assert 'Traceback' not in node_output and 'shutting down' in node_output, node_output
    player_output = players[1].text()
    assert 'Traceback' not in player_output
    assert 'acv-bag play: interrupted, published' in player_output, player_output


# --- camera_info seconds after the images, in the live node ---------------------------------


@pytest.fixture(scope='module')
def context() -> Iterator[Any]:
    yield from rclpy_context()


@pytest.fixture
def make_harness(context: Any) -> Iterator[Any]:
    yield from harness_factory(context)


@pytest.mark.ros
@pytest.mark.timeout(120)
def test_node_camera_info_seconds_after_the_images(make_harness: Any) -> None:
    harness = make_harness()
    height, width = 24, 40
    pixels = np.random.default_rng(0).integers(0, 256, (height, width, 3), np.uint8)
    image = ImageSpec.of(pixels, 'bgr8')
    started = time.monotonic()
    stamp = 100 * NS
    waiting = 0
    while time.monotonic() - started < 3.0:  # 3 s of images, no camera_info yet
        stamp += NS // 10
        harness.send(FrameSpec('no info yet', stamp, image, image))
        waiting += 1
        time.sleep(0.1)
    # The newest pair waits for camera_info; the older ones are dropped.
    assert harness.summary().drops == {'no_camera_info': waiting - 1}
    assert harness.stereo._sync.queued == 1
    assert harness.count('disparity') == 0
    last_waiting = stamp
    infos = good_infos(width, height)
    for _ in range(5):
        stamp += NS // 10
        harness.send(FrameSpec('with info', stamp, image, image, infos))
    summary = harness.summary()
    assert summary.published == 6 and summary.drops == {'no_camera_info': waiting - 1}
    assert harness.wait(lambda: harness.count('disparity') == 6, 10.0)
    published = [stamp_ns(m) for m in harness.messages('disparity')]
    assert published == [last_waiting + k * NS // 10 for k in range(6)]


# --- acv-bag process interrupted from outside, mid-inference ------------------------------


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_acv_bag_process_interrupted_in_a_real_process(
    weights: Path, tmp_path: Path, signum: int
) -> None:
    pairs = 40
    source = tmp_path / 'long'
    write_sample(source, pairs=pairs, size=(96, 64), max_disparity_px=12)
    out = tmp_path / 'out'
    log = tmp_path / 'process.log'
    with open(log, 'wb') as stderr:
        process = subprocess.Popen(
            [sys.executable, '-m', 'acv_ros.bag.cli', 'process', str(source), str(out),
             '--weights', str(weights), '--device', 'cpu', '--precision', 'fp32',
             '--threads', '1', '--max-disparity', str(MAX_DISPARITY_PX)],
            stdout=subprocess.DEVNULL, stderr=stderr, env=dict(os.environ, PYTHONUNBUFFERED='1'))
        try:
            # Wait for the progress bar to show a few processed pairs, then interrupt.
            deadline = time.monotonic() + 180.0
            done = 0
            while done < 3:
                assert time.monotonic() < deadline, log.read_text(errors='replace')
                assert process.poll() is None, log.read_text(errors='replace')
                counts = re.findall(r'(\d+)/' + str(pairs), log.read_text(errors='replace'))
                done = int(counts[-1]) if counts else 0
                time.sleep(0.05)
            process.send_signal(signum)
            code = process.wait(120)
        finally:
            if process.poll() is None:
                process.kill()
                process.wait(10)
    text = log.read_text(errors='replace')
    assert code == 130, text
    assert 'Traceback' not in text and 'KeyboardInterrupt' not in text
    summary = re.search(r'pairs found (\d+) \(left images\), processed (\d+), skipped (\d+)',
                        text)
    assert summary is not None, text
    found, processed, skipped = map(int, summary.groups())
    assert found == pairs and processed + skipped == pairs and 3 <= processed < pairs, text
    # Stopped after the pair in progress: what follows was never read.
    assert f'skipped {skipped}: not_read {skipped}' in text, text
    where = re.search(r'interrupted at bag time (\d+)\.(\d{9}) s after (\d+) messages', text)
    assert where is not None, text
    # The partial output is a closed, readable bag with exactly the processed pairs, and the
    # last of them is no later than where the summary says the run stopped.
    with BagReader(out) as bag:
        assert bag.message_counts == {'/disparity': processed}
    stamps = [stamp_ns(m) for _t, m, _r in read_topic(out, '/disparity')]
    stopped_ns = int(where.group(1)) * NS + int(where.group(2))
    assert stamps == sorted(stamps) and stamps[-1] <= stopped_ns
    left_stamps = [stamp_ns(m) for _t, m, _r in read_topic(source, '/left/image_rect')]
    assert stamps == left_stamps[:processed]
