"""The live path: ``acv-bag play`` -> ``stereo_node`` -> ``acv-bag record`` over DDS, compared
with ``acv-bag process`` on the same bag: the same pairs come back with the same disparity."""

from __future__ import annotations

import numpy as np
import pytest
from test_bag_support import keep_torch_threads, read_topic, stamp_ns  # noqa: F401
from test_node_support import make_random_weights, random_domain_id

from acv_ros import params as node_params
from acv_ros.bag.eval import float_image_to_array
from acv_ros.bag.live import dds_environment, run_live
from acv_ros.bag.process import build_pipeline, process_bag
from acv_ros.bag.sample import write_sample

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(900),
              pytest.mark.usefixtures('keep_torch_threads')]

PAIRS = 20
SIZE = (64, 48)
SAMPLE_PERIOD_S = 0.1  # write_sample's default 10 Hz
MAX_DISPARITY_PX = 16
#: Pairs are played this many inference times apart, so the CPU keeps up even when the
#: machine is busy (the node drops a pair only when two newer ones arrive during inference).
PERIOD_PER_INFERENCE = 3.0
MIN_PERIOD_S = 0.3
#: The network's settings in both paths: bf16 would differ between runs on other CPUs.
NETWORK = {'max_disparity': MAX_DISPARITY_PX, 'precision': 'fp32', 'device': 'cpu',
           'threads': 1}


def test_live_round_trip_equals_offline_processing(tmp_path):
    sample = tmp_path / 'sample'
    write_sample(sample, pairs=PAIRS, size=SIZE, max_disparity_px=12, seed=3)
    weights = make_random_weights(tmp_path / 'tiny.safetensors',
                                  max_disparity_px=MAX_DISPARITY_PX)
    values = {**node_params.defaults(), **NETWORK, 'weights': str(weights)}

    offline = tmp_path / 'offline'
    summary = process_bag(sample, offline, pipeline=build_pipeline(values))
    assert summary.processed == PAIRS
    inference_s = summary.inference_ms_total / summary.processed / 1e3
    period_s = max(MIN_PERIOD_S, PERIOD_PER_INFERENCE * inference_s)
    rate = SAMPLE_PERIOD_S / period_s

    live = tmp_path / 'live'
    run = run_live(sample, live, node_parameters={**NETWORK, 'weights': str(weights)},
                   rate=rate, log_dir=tmp_path,
                   env=dds_environment(random_domain_id()))
    node_log = run.logs['node']
    assert (run.node_exit, run.recorder_exit, run.player_exit) == (0, 0, 0), run.logs
    assert run.played_pairs == PAIRS
    assert 'Traceback' not in node_log

    expected = {stamp_ns(msg): msg for _t, msg, _r in read_topic(offline, '/disparity')}
    received = read_topic(live, '/disparity')
    assert len(received) >= 0.95 * PAIRS, (len(received), node_log)
    stamps = [stamp_ns(msg) for _t, msg, _r in received]
    assert len(set(stamps)) == len(stamps) and set(stamps) <= set(expected)
    for _t, msg, _r in received:
        want = expected[stamp_ns(msg)]
        assert msg.header.frame_id == want.header.frame_id
        for name in ('f', 't', 'min_disparity', 'max_disparity', 'delta_d'):
            assert getattr(msg, name) == pytest.approx(getattr(want, name), rel=1e-6), name
        live_px = float_image_to_array(msg.image)
        offline_px = float_image_to_array(want.image)
        assert live_px.shape == (SIZE[1], SIZE[0])
        np.testing.assert_allclose(live_px, offline_px, rtol=0, atol=1e-4)
