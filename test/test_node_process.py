"""stereo_node in its own process with the real network, fed and queried over real DDS.

The weights are a randomly initialised ACVNet-Fast saved by the fixture (no training, no
download): the disparities are meaningless, but every field, the stamp, the invalid-pixel
convention, the depth formula, the runtime max disparity, the parameter service, drops and
latency are all checked on what the real node publishes.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_node_support import (
    CX_LEFT,
    CX_RIGHT,
    DdsPeer,
    check_depth,
    check_disparity_fields,
    make_random_weights,
    random_domain_id,
    ros_env,
    stamp_ns,
    start_node_process,
    textured_pair,
)

rclpy = pytest.importorskip('rclpy')

pytestmark = [pytest.mark.ros, pytest.mark.timeout(300)]

H, W = 64, 128
OFFSET = CX_LEFT - CX_RIGHT
START_TIMEOUT_S = 120.0  # importing torch and building the network on a loaded machine


@pytest.fixture(scope='module')
def domain_id() -> int:
    return random_domain_id()


@pytest.fixture(scope='module')
def weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_random_weights(tmp_path_factory.mktemp('weights') / 'random_fast.safetensors')


@pytest.fixture(scope='module')
def context(domain_id: int) -> Iterator[Any]:
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def base_params(weights: Path, **extra: Any) -> dict[str, Any]:
    return {'weights': str(weights), 'device': 'cpu', 'precision': 'fp32', 'threads': 1, **extra}


class Running:
    """A stereo_node process, its log, and the peer talking to it."""

    def __init__(self, process: subprocess.Popen[bytes], log: Path, peer: DdsPeer) -> None:
        self.process, self.log, self.peer = process, log, peer

    def wait_until_up(self) -> None:
        def up() -> bool:
            assert self.process.poll() is None, f'stereo_node exited:\n{self.output()}'
            return self.peer.connected()

        assert self.peer.wait(up, START_TIMEOUT_S), f'not up:\n{self.output()}'

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 60.0) -> int:
        self.process.send_signal(sig)
        return self.process.wait(timeout_s)

    def output(self) -> str:
        return self.log.read_text(errors='replace')


_NAMESPACES = iter(range(1000))


@pytest.fixture
def launch(context: Any, domain_id: int, tmp_path: Path) -> Iterator[Any]:
    started: list[Running] = []

    def start(params: dict[str, Any]) -> Running:
        # The pid keeps a concurrent run of this suite (same domain by chance) apart.
        namespace = f'/acv_proc_{os.getpid()}_{next(_NAMESPACES)}'
        log = tmp_path / f'{namespace.strip("/")}.log'
        process = start_node_process(
            domain_id, params, log_path=log, extra_args=['-r', f'__ns:={namespace}']
        )
        running = Running(process, log, DdsPeer(context, namespace))
        started.append(running)
        running.wait_until_up()
        return running

    yield start
    for running in started:
        if running.process.poll() is None:
            running.process.kill()
            running.process.wait(10)
        running.peer.close()


@pytest.mark.slow
def test_outputs_bgr8_then_mono8_and_runtime_max_disparity(launch: Any, weights: Path) -> None:
    node = launch(base_params(weights, max_disparity=64))
    peer = node.peer
    left, right = textured_pair(H, W, 6)

    stamps, msg = peer.request_disparity(1_700_000_000_000_000_000, left, right)
    assert stamp_ns(msg) in stamps
    disparity = check_disparity_fields(msg, height=H, width=W, max_disparity_px=64)

    def output(topic: str) -> Any:
        return next((m for m in peer.messages(topic) if stamp_ns(m) == stamp_ns(msg)), None)

    assert peer.wait(lambda: output('depth') and output('confidence'), 30.0)
    check_depth(output('depth'), msg, disparity)
    confidence_msg = output('confidence')
    assert confidence_msg.header == msg.header
    confidence = np.frombuffer(confidence_msg.data, dtype='<f4').reshape(H, W)
    assert confidence.min() >= 0.0 and confidence.max() <= 1.0

    mono_left = np.ascontiguousarray(left[:, :, 1])
    mono_right = np.ascontiguousarray(right[:, :, 1])
    stamps, msg = peer.request_disparity(
        1_700_000_010_000_000_000, mono_left, mono_right, 'mono8'
    )
    assert stamp_ns(msg) in stamps
    check_disparity_fields(msg, height=H, width=W, max_disparity_px=64)

    # Runtime max disparity, set from this process through the parameter service.
    results = peer.set_params(max_disparity=24)
    assert results[0].successful, results[0].reason
    stamps, msg = peer.request_disparity(1_700_000_020_000_000_000, left, right)
    disparity = check_disparity_fields(msg, height=H, width=W, max_disparity_px=24)
    assert disparity.max() <= 24 - OFFSET + 1e-3

    # Rejected values change nothing and say why.
    for value, words in ((-5, 'out of range'), (0, 'out of range'), (4096, 'out of range'),
                         ('wide', 'Wrong parameter type'), (12.5, 'Wrong parameter type')):
        result = peer.set_params(max_disparity=value)[0]
        assert not result.successful, value
        assert words in result.reason, result.reason
    result = peer.set_params(model='acvnet')[0]
    assert not result.successful and 'read-only' in result.reason
    assert peer.get_param('max_disparity') == 24
    _, msg = peer.request_disparity(1_700_000_030_000_000_000, left, right)
    check_disparity_fields(msg, height=H, width=W, max_disparity_px=24)

    assert node.stop(signal.SIGINT) == 0
    output_text = node.output()
    assert 'Traceback' not in output_text
    assert 'ready:' in output_text


@pytest.mark.slow
def test_burst_at_30_hz_against_slow_inference(launch: Any, weights: Path) -> None:
    node = launch(base_params(weights, max_disparity=64))
    peer = node.peer
    left, right = textured_pair(H, W, 6)
    # Warm-up (and camera_info in place), stamped like the burst with publish times.
    assert peer.publish_until(
        lambda: peer.count('disparity') > 0,
        lambda _: peer.publish_pair(time.time_ns(), left, right),
        period_s=0.5, timeout_s=90.0,
    )
    before = peer.count('disparity')

    # Stamps are the wall-clock publish times, so ages can be measured on arrival.
    sent: list[int] = []
    start = time.monotonic()
    t0 = time.time_ns()
    while time.monotonic() - start < 6.0:
        sent.append(time.time_ns())
        peer.publish_pair(sent[-1], left, right)
        time.sleep(max(0.0, start + len(sent) / 30.0 - time.monotonic()))
    # Let the last pair finish, then read the counters.
    assert peer.wait(
        lambda: (s := peer.latest_status()) is not None
        and s['in_progress'] == '0'
        and int(s['left_images']) >= len(sent) // 2,
        60.0,
    )
    time.sleep(1.5)
    status = peer.latest_status()
    assert status is not None
    with peer.lock:
        outputs = peer.received['disparity'][before:]
    burst_outputs = [
        (arrival, stamp_ns(msg) * 1e-9) for arrival, msg in outputs if stamp_ns(msg) >= t0
    ]
    inference_ms = float(status['inference_ms.max'])
    mean_ms = float(status['inference_ms.mean'])
    # Inference takes more than two frame periods: pairs are dropped, and counted.
    assert mean_ms > 2 * 1000.0 / 30.0
    assert int(status['drops.superseded']) > len(sent) // 3
    assert 1 <= len(burst_outputs) <= 6000.0 / mean_ms + 3
    accounted = int(status['published']) + int(status['dropped']) + int(status['queued'])
    assert int(status['left_images']) == accounted + int(status['in_progress'])
    # Bounded latency: every published disparity is at most about two inference times old
    # (one waiting for the frame in progress, one of its own), never a queue of old frames.
    bound_s = 2.0 * inference_ms / 1000.0 + 0.5
    for arrival, stamp_s in burst_outputs:
        assert arrival - stamp_s < bound_s, (arrival - stamp_s, inference_ms)
    assert float(status['latency_ms.max']) < bound_s * 1000.0
    assert node.stop(signal.SIGTERM) == 0
    assert 'Traceback' not in node.output()


def test_sigint_during_inference_exits_cleanly(launch: Any, weights: Path) -> None:
    node = launch(base_params(weights, diagnostics_period_seconds=0.1))
    peer = node.peer
    # Large enough that one inference (about half a second on one thread) outlasts the status
    # period and the signal's way: at 64x128 a fast machine could finish the pair between the
    # status that showed it in progress and the SIGINT, leaving nothing in flight to drop.
    # Not larger: best-effort images of 256x512 lose fragments over the default transports.
    left, right = textured_pair(2 * H, 2 * W, 6)

    def busy() -> bool:
        status = peer.latest_status()
        return status is not None and status['in_progress'] != '0'

    first = time.time_ns()
    assert peer.publish_until(
        busy, lambda k: peer.publish_pair(first + k, left, right), period_s=0.3, timeout_s=60.0
    ), 'no inference started'
    assert node.stop(signal.SIGINT) == 0
    output_text = node.output()
    assert 'Traceback' not in output_text and 'KeyboardInterrupt' not in output_text
    assert 'shutting down' in output_text
    # The last line accounts for every left image; the pair in inference is a shutdown drop.
    account = re.search(r'stopped: (\d+) left and (\d+) right images, (\d+) pairs, (\d+) '
                        r'published, (\d+) dropped \(([^)]*)\)', output_text)
    assert account is not None, output_text
    left, right, pairs, published, dropped = (int(v) for v in account.groups()[:5])
    reasons = dict(item.split(' ') for item in account.group(6).split(', '))
    assert left == right == pairs == published + dropped, account.group(0)
    assert int(reasons.get('shutdown', 0)) >= 1, account.group(0)
    assert sum(int(v) for v in reasons.values()) == dropped


def _run_to_exit(domain_id: int, params: dict[str, Any], tmp_path: Path) -> tuple[int, str]:
    log = tmp_path / 'startup.log'
    process = start_node_process(domain_id, params, log_path=log)
    code = process.wait(START_TIMEOUT_S)
    return code, log.read_text(errors='replace')


@pytest.mark.parametrize(
    ('params', 'words'),
    [
        ({'weights': '/nonexistent/fast.safetensors'}, 'not found'),
        ({'weights': 'CORRUPT'}, 'CORRUPT'),
        ({'weights': 'WEIGHTS', 'model': 'acvnet'}, 'acvnet_fast'),
        ({'weights': 'WEIGHTS', 'device': 'cuda'}, 'CUDA'),
        ({'weights': 'WEIGHTS', 'max_disparity': 0}, 'max_disparity'),
        ({'weights': 'WEIGHTS', 'model': 'raft'}, "'acvnet_fast', 'acvnet'"),
    ],
    ids=['missing', 'corrupt', 'wrong_variant', 'no_cuda', 'bad_max_disparity', 'bad_model'],
)
def test_startup_errors_end_with_one_line_and_nonzero_exit(
    domain_id: int, weights: Path, tmp_path: Path, params: dict[str, Any], words: str
) -> None:
    corrupt = tmp_path / 'corrupt.safetensors'
    corrupt.write_bytes(b'\x08\x00\x00\x00\x00\x00\x00\x00{"a": 1}' + b'\x00' * 64)
    resolved = dict(params)
    if resolved['weights'] == 'WEIGHTS':
        resolved['weights'] = str(weights)
    elif resolved['weights'] == 'CORRUPT':
        resolved['weights'] = str(corrupt)
        words = str(corrupt)
    code, output = _run_to_exit(domain_id, {'device': 'cpu', **resolved}, tmp_path)
    assert code != 0
    fatal = [line for line in output.splitlines() if '[FATAL]' in line]
    assert len(fatal) == 1, output
    assert 'cannot start' in fatal[0] and words in fatal[0], fatal[0]
    assert 'Traceback' not in output


def test_environment_for_node_processes(domain_id: int) -> None:
    env = ros_env(domain_id)
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert 0 <= int(env['ROS_DOMAIN_ID']) <= 101
