"""The live path: ``acv-bag play`` -> ``stereo_node`` -> ``acv-bag record`` over DDS, compared
with ``acv-bag process`` on the same bag: the same pairs come back with the same disparity
(and, for a JPEG recording with ``image_transport: compressed``, the same point cloud)."""

from __future__ import annotations

import numpy as np
import pytest
from test_bag_support import keep_torch_threads, read_topic, stamp_ns  # noqa: F401
from test_node_support import make_random_weights, random_domain_id

from acv_ros import params as node_params
from acv_ros.bag.eval import float_image_to_array
from acv_ros.bag.io import TopicNames
from acv_ros.bag.live import dds_environment, run_live
from acv_ros.bag.process import OutputTopics, build_pipeline, process_bag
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


@pytest.mark.parametrize(('compression', 'pairs'), [(None, PAIRS), ('jpeg', 8)])
def test_live_round_trip_equals_offline_processing(tmp_path, compression, pairs):
    sample = tmp_path / 'sample'
    write_sample(sample, pairs=pairs, size=SIZE, max_disparity_px=12, seed=3,
                 compression=compression)
    weights = make_random_weights(tmp_path / 'tiny.safetensors',
                                  max_disparity_px=MAX_DISPARITY_PX)
    network = {**NETWORK, 'weights': str(weights)}
    topics = TopicNames.for_inputs(compressed=compression is not None)
    outputs = OutputTopics(points='/points2' if compression else None)
    if compression:
        network.update(image_transport='compressed', publish_points=True)
    values = {**node_params.defaults(), **network}

    offline = tmp_path / 'offline'
    summary = process_bag(sample, offline, pipeline=build_pipeline(values), topics=topics,
                          outputs=outputs)
    assert summary.processed == pairs
    inference_s = summary.inference_ms_total / summary.processed / 1e3
    period_s = max(MIN_PERIOD_S, PERIOD_PER_INFERENCE * inference_s)
    rate = SAMPLE_PERIOD_S / period_s

    live = tmp_path / 'live'
    produced = tuple(t for t in (outputs.disparity, outputs.points) if t is not None)
    run = run_live(sample, live, node_parameters=network, rate=rate, log_dir=tmp_path,
                   env=dds_environment(random_domain_id()), topics=topics,
                   record_topics=produced)
    node_log = run.logs['node']
    assert (run.node_exit, run.recorder_exit, run.player_exit) == (0, 0, 0), run.logs
    assert run.played_pairs == pairs
    assert 'Traceback' not in node_log

    expected = {stamp_ns(msg): msg for _t, msg, _r in read_topic(offline, '/disparity')}
    received = read_topic(live, '/disparity')
    assert len(received) >= 0.95 * pairs, (len(received), node_log)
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
    if outputs.points is None:
        return
    # The point cloud too: the same fields, the same points (NaN at the same pixels).
    clouds = {stamp_ns(msg): msg for _t, msg, _r in read_topic(offline, '/points2')}
    live_clouds = read_topic(live, '/points2')
    assert {stamp_ns(msg) for _t, msg, _r in live_clouds} == set(stamps)
    for _t, msg, _r in live_clouds:
        want = clouds[stamp_ns(msg)]
        assert msg.header.frame_id == want.header.frame_id
        assert [(f.name, f.offset, f.datatype) for f in msg.fields] == [
            (f.name, f.offset, f.datatype) for f in want.fields]
        assert (msg.height, msg.width, msg.point_step, msg.row_step) == (
            want.height, want.width, want.point_step, want.row_step)
        live_xyz = np.frombuffer(bytes(msg.data), '<f4').reshape(-1, 4)[:, :3]
        offline_xyz = np.frombuffer(bytes(want.data), '<f4').reshape(-1, 4)[:, :3]
        np.testing.assert_allclose(live_xyz, offline_xyz, rtol=1e-4, atol=1e-5)
        assert np.isfinite(live_xyz).any()
