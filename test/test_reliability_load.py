"""Load: 1242x375 pairs at 30 Hz for 60 s into stereo_node running slow CPU inference.

The node (its own process) runs a randomly initialised ACVNet-Fast from a temporary
safetensors file at ``input_scale`` 0.25 on one thread: a few seconds per pair, so almost
every pair is superseded while one is in progress. The publisher is a process of its own
(test_reliability_support.py run as a script); both load the Fast DDS shared-memory profile
(config/fastdds_shm.xml), on a random domain with discovery kept on this machine.

Asserted: the node's resident memory grows by less than 50 MB after the warm-up; every
published disparity is at most about two inference times old when it arrives; and the final
/diagnostics report balances exactly: inputs - outputs = drops (by reason) + still queued.
The figures are printed (``pytest -s``) for the README.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_node_support import REPO, make_random_weights, start_node_process
from test_reliability_support import memory_kb

from acv_ros.bag.live import dds_environment, shm_profile

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(420)]

WIDTH, HEIGHT = 1242, 375
RATE_HZ = 30.0
LOAD_S = 60.0
INPUT_SCALE = 0.25
RSS_GROWTH_LIMIT_MB = 50.0
#: The first seconds of load whose peak RSS is the baseline (at least 2.5 inferences).
WARM_WINDOW_S = 10.0
#: Age bound: one inference waiting for the pair in progress, one of its own, plus this
#: much for transport, conversion and the depth and confidence messages.
AGE_MARGIN_S = 1.0
START_TIMEOUT_S = 120.0
SUPPORT = Path(__file__).resolve().parent / 'test_reliability_support.py'


def test_30_hz_kitti_sized_pairs_for_a_minute_against_slow_inference(tmp_path: Path) -> None:
    profile = shm_profile()
    assert profile is not None, 'config/fastdds_shm.xml not found'
    weights = make_random_weights(tmp_path / 'random_fast.safetensors')
    env = dds_environment()  # random domain, LOCALHOST discovery, the shared-memory profile
    assert env['FASTDDS_DEFAULT_PROFILES_FILE'] == str(profile)
    env['OMP_NUM_THREADS'] = '1'
    domain = int(env['ROS_DOMAIN_ID'])
    namespace = f'/acv_load_{os.getpid()}'
    node_log, publisher_log = tmp_path / 'node.log', tmp_path / 'publisher.log'
    node = start_node_process(
        domain,
        {'weights': str(weights), 'device': 'cpu', 'precision': 'fp32', 'threads': 1,
         'input_scale': INPUT_SCALE},
        env=env, log_path=node_log, extra_args=['-r', f'__ns:={namespace}'])
    report_path = tmp_path / 'report.json'
    publisher = None
    samples: list[tuple[float, str, int, int]] = []  # (time, phase, VmRSS, VmHWM) in kB
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while 'ready:' not in node_log.read_text(errors='replace'):
            assert node.poll() is None and time.monotonic() < deadline, node_log.read_text()
            time.sleep(0.2)
        with open(publisher_log, 'wb') as out:
            publisher = subprocess.Popen(
                [sys.executable, str(SUPPORT), '--namespace', namespace, '--width', str(WIDTH),
                 '--height', str(HEIGHT), '--rate', str(RATE_HZ), '--duration', str(LOAD_S),
                 '--out', str(report_path)],
                env=env, stdout=out, stderr=subprocess.STDOUT, cwd=str(REPO))
        phase = 'warm-up'
        while publisher.poll() is None:
            assert node.poll() is None, node_log.read_text(errors='replace')
            text = publisher_log.read_text(errors='replace')
            phase = 'done' if 'load: sent' in text else 'load' if 'load: warm' in text else (
                'warm-up')
            samples.append((time.monotonic(), phase, *memory_kb(node.pid)))
            time.sleep(0.2)
        assert publisher.wait() == 0, publisher_log.read_text(errors='replace')
        assert node.poll() is None, node_log.read_text(errors='replace')
        node.send_signal(signal.SIGINT)
        assert node.wait(60) == 0
    finally:
        for process in (publisher, node):
            if process is not None and process.poll() is None:
                process.kill()
                process.wait(10)
    node_output = node_log.read_text(errors='replace')
    assert 'Traceback' not in node_output, node_output
    report = json.loads(report_path.read_text())
    status = report['final_status']
    assert status is not None, report

    # The publisher kept its rate, and shared memory delivered (nearly) every image.
    sent = report['sent']
    publish_rate = sent / report['publish_s']
    assert publish_rate > 0.9 * RATE_HZ, publish_rate
    inputs = int(status['left_images'])
    offered = sent + report['warmup_pairs']
    assert inputs >= 0.9 * offered, (inputs, offered)

    # Accounting: every input is an output, a drop with its reason, or still queued.
    outputs = int(status['published'])
    dropped = int(status['dropped'])
    queued = int(status['queued'])
    by_reason = {k[len('drops.'):]: int(v) for k, v in status.items()
                 if k.startswith('drops.') and int(v)}
    assert status['in_progress'] == '0'
    assert inputs - outputs == dropped + queued, status
    assert sum(by_reason.values()) == dropped
    assert by_reason.get('superseded', 0) > 0.8 * dropped, by_reason
    assert len(report['outputs']) == outputs  # every disparity the node published arrived

    # Bounded age: arrival minus stamp (the wall-clock publish time) of every disparity.
    inference_max_s = float(status['inference_ms.max']) / 1000.0
    inference_mean_s = float(status['inference_ms.mean']) / 1000.0
    ages = [arrival - stamp / 1e9 for arrival, stamp in report['outputs']
            if stamp >= report['first_sent_ns']]
    assert len(ages) >= 5, ages
    bound_s = 2.0 * inference_max_s + AGE_MARGIN_S
    assert max(ages) < bound_s, (max(ages), inference_max_s)
    assert float(status['latency_ms.max']) / 1000.0 < bound_s

    # Memory: no growth under load once warm. RSS swings by the network's working set
    # within each inference, so like is compared with like: the peak so far (VmHWM) at the
    # end of the first seconds of load (two inferences or more) with the peak at the end,
    # and the trough (between inferences) of the first seconds with that of the last.
    load = [(t, rss, hwm) for t, phase, rss, hwm in samples if phase == 'load']
    assert load and load[-1][0] - load[0][0] > 0.9 * LOAD_S, len(load)
    window_s = max(WARM_WINDOW_S, 2.5 * inference_mean_s)
    first = [(rss, hwm) for t, rss, hwm in load if t <= load[0][0] + window_s]
    last = [(rss, hwm) for t, rss, hwm in load if t >= load[-1][0] - window_s]
    assert len(first) > 10 and len(last) > 10
    peak_kb = first[-1][1]
    peak_growth_mb = (last[-1][1] - peak_kb) / 1024.0
    trough_kb = min(rss for rss, _hwm in first)
    trough_growth_mb = (min(rss for rss, _hwm in last) - trough_kb) / 1024.0
    trace = [round(rss / 1024) for _t, rss, _hwm in load[:: 25]]
    assert peak_growth_mb < RSS_GROWTH_LIMIT_MB, (peak_growth_mb, trace)
    assert trough_growth_mb < RSS_GROWTH_LIMIT_MB, (trough_growth_mb, trace)

    print(
        f'\nload: {sent} pairs sent at {publish_rate:.1f} Hz over {report["publish_s"]:.1f} s '
        f'(+{report["warmup_pairs"]} warm-up), node got {inputs} left images, published '
        f'{outputs}, dropped {dropped} {by_reason}, queued {queued}; '
        f'inference mean {inference_mean_s:.2f} s max {inference_max_s:.2f} s; '
        f'age max {max(ages):.2f} s mean {sum(ages) / len(ages):.2f} s '
        f'({max(ages) / inference_mean_s:.2f} x mean inference); RSS after warm-up: peak '
        f'{peak_kb / 1024:.0f} MB then {peak_growth_mb:+.1f} MB, trough '
        f'{trough_kb / 1024:.0f} MB then {trough_growth_mb:+.1f} MB; every 5 s (MB): {trace}'
    )
