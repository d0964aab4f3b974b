"""``acv-bag process``: values, stamps and counts, other distributions, bad bags, interrupts."""

from __future__ import annotations

import os
import signal
from collections import Counter

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore
from test_bag_support import (
    NS,
    FakeMatcher,
    fake_pipeline,
    humble_stereo_bag,
    keep_torch_threads,  # noqa: F401 -- a fixture, used through pytestmark
    read_topic,
    stamp_ns,
    stereo_messages,
)
from test_node_support import make_random_weights

from acv_core.errors import InputError
from acv_ros.bag import process as bag_process
from acv_ros.bag.cli import main
from acv_ros.bag.eval import disparity_to_array, float_image_to_array
from acv_ros.bag.io import BagError, BagReader, BagWriter, TopicNames
from acv_ros.bag.process import OutputTopics, ProcessSummary, build_pipeline, process_bag
from acv_ros.bag.sample import write_sample
from acv_ros.conversions import image_to_array
from acv_ros.pipeline import PipelineConfig, StereoPipeline
from acv_ros.sync import StereoSynchronizer

pytestmark = pytest.mark.usefixtures('keep_torch_threads')

SIZE = (64, 48)
PAIRS = 3
OTHER = TopicNames('/stereo/left/image', '/stereo/right/image', '/stereo/left/info',
                   '/stereo/right/info')


@pytest.fixture(scope='module')
def samples(tmp_path_factory):
    root = tmp_path_factory.mktemp('samples')
    bags = {}
    for storage in ('mcap', 'sqlite3'):
        bags[storage] = root / storage
        write_sample(bags[storage], pairs=PAIRS, size=SIZE, storage=storage, seed=1,
                     max_disparity_px=12)
    return bags


def _expected(pipeline: StereoPipeline, bag_path, topics=None):
    """What the pipeline gives for each stereo frame of the bag, called directly."""
    topics = topics or TopicNames()
    rows = {name: read_topic(bag_path, name) for name in topics.as_tuple()}
    return [
        pipeline.process(left, right, linfo, rinfo)
        for (_a, left, _b), (_c, right, _d), (_e, linfo, _f), (_g, rinfo, _h) in zip(
            rows[topics.left], rows[topics.right], rows[topics.left_info],
            rows[topics.right_info], strict=True)
    ]


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_sample_bag_values_stamps_and_counts(tmp_path, samples, storage):
    out = tmp_path / 'out'
    summary = process_bag(samples[storage], out, pipeline=fake_pipeline(), storage=storage,
                          outputs=OutputTopics(confidence='/confidence', depth='/depth'))
    assert (summary.pairs_found, summary.processed, dict(summary.skipped)) == (PAIRS, PAIRS, {})
    assert summary.right_images == PAIRS and not summary.right_unpaired
    expected = _expected(fake_pipeline(), samples[storage])
    inputs = read_topic(samples[storage], '/left/image_rect')
    with BagReader(out) as bag:
        assert bag.topics == {'/confidence': 'sensor_msgs/msg/Image',
                              '/depth': 'sensor_msgs/msg/Image',
                              '/disparity': 'stereo_msgs/msg/DisparityImage'}
        assert set(bag.message_counts.values()) == {PAIRS}
    disparities = read_topic(out, '/disparity')
    for (log_t, msg, _raw), want, (in_t, left, _r) in zip(disparities, expected, inputs,
                                                         strict=True):
        assert stamp_ns(msg) == stamp_ns(left) and msg.header.frame_id == left.header.frame_id
        assert log_t >= in_t  # written when the pair was complete
        assert (msg.image.encoding, msg.image.is_bigendian, msg.image.step) == (
            '32FC1', 0, 4 * SIZE[0])
        assert (msg.image.width, msg.image.height) == SIZE
        assert msg.image.header.stamp == msg.header.stamp
        assert msg.f == pytest.approx(want.f) and msg.f == pytest.approx(0.7 * SIZE[0])
        assert msg.t == pytest.approx(0.12)
        assert msg.min_disparity == 0.0 and msg.max_disparity == pytest.approx(194.0)
        assert msg.delta_d > 0.0
        window = msg.valid_window
        assert (window.x_offset, window.y_offset, window.width, window.height) == (0, 0, *SIZE)
        np.testing.assert_array_equal(float_image_to_array(msg.image), want.disparity)
        # The fake matcher's disparity is 2 + grey/32; the sample's cx_L - cx_R is -2 px.
        grey = image_to_array(left).pixels.astype(np.float32).mean(axis=2)
        np.testing.assert_allclose(disparity_to_array(msg), 4.0 + grey / 32.0, rtol=1e-6)
    for (_t, conf, _r), want in zip(read_topic(out, '/confidence'), expected, strict=True):
        np.testing.assert_array_equal(float_image_to_array(conf), want.confidence)
    for (_t, depth, _r), want, (_u, disparity, _s) in zip(
            read_topic(out, '/depth'), expected, disparities, strict=True):
        values = float_image_to_array(depth)
        np.testing.assert_array_equal(values, want.depth)
        # Z = f t / d with the right camera's f and t.
        np.testing.assert_allclose(values * disparity_to_array(disparity),
                                   0.7 * SIZE[0] * 0.12, rtol=1e-5)


def test_real_network_deterministic_and_equal_to_the_session(tmp_path, samples):
    from acv_core.inference.session import StereoMatcher

    weights = make_random_weights(tmp_path / 'tiny.safetensors', max_disparity_px=16)
    values = {'weights': str(weights), 'max_disparity': 16, 'precision': 'fp32',
              'device': 'cpu', 'threads': 1}
    outs = []
    for name in ('a', 'b'):
        pipeline = build_pipeline({**bag_process.node_params.defaults(), **values})
        outs.append(tmp_path / name)
        summary = process_bag(samples['mcap'], outs[-1], pipeline=pipeline)
        assert summary.processed == PAIRS
    first = [raw for _t, _m, raw in read_topic(outs[0], '/disparity')]
    assert first == [raw for _t, _m, raw in read_topic(outs[1], '/disparity')]
    matcher = StereoMatcher(weights=weights, device='cpu', precision='fp32',
                            max_disparity_px=16)
    (_t, left, _r), *_ = read_topic(samples['mcap'], '/left/image_rect')
    (_t, right, _r), *_ = read_topic(samples['mcap'], '/right/image_rect')
    direct = matcher.match(image_to_array(left).pixels, image_to_array(right).pixels)
    (_t, msg, _r), *_ = read_topic(outs[0], '/disparity')
    got = float_image_to_array(msg.image)
    rectified = direct.disparity + 2.0  # minus cx_L - cx_R = -2
    np.testing.assert_allclose(got[direct.valid], rectified[direct.valid], atol=1e-5)
    assert np.all(got[~direct.valid] == -1.0)  # min_disparity - 1


def test_cli_end_to_end_with_weights_file_and_copy_inputs(tmp_path, samples, capsys):
    weights = make_random_weights(tmp_path / 'tiny.safetensors', max_disparity_px=16)
    out = tmp_path / 'out'
    code = main(['process', str(samples['sqlite3']), str(out), '--weights', str(weights),
                 '--max-disparity', '8', '--precision', 'fp32', '--device', 'cpu',
                 '--threads', '1', '--copy-inputs', '--storage', 'sqlite3', '--no-progress'])
    err = capsys.readouterr().err
    assert code == 0, err
    assert f'pairs found {PAIRS} (left images), processed {PAIRS}, skipped 0' in err
    # ACVNet-Fast's smallest range is 64 px (round_max_disparity); the summary says so.
    assert 'acv-bag process: max disparity 8 px, network over 64 px\n' in err
    assert 'warning' not in err
    with BagReader(out) as bag, BagReader(samples['sqlite3']) as source:
        assert set(bag.topics) == {*source.topics, '/disparity'}
        assert bag.message_counts['/gt/disparity'] == PAIRS
    # The copied ground truth makes the output bag scorable on its own.
    assert main(['eval', str(out), '--json']) == 0
    assert '"frames": 3' in capsys.readouterr().out
    # 40 px at twice the size are 80 px of the network's, beyond the 64 it was trained at
    assert main(['process', str(samples['sqlite3']), str(tmp_path / 'wide'), '--weights',
                 str(weights), '--max-disparity', '40', '--input-scale', '2', '--precision',
                 'fp32', '--device', 'cpu', '--threads', '1', '--no-progress']) == 0
    assert capsys.readouterr().err.splitlines()[-1] == (
        'acv-bag process: warning: max_disparity 40 px at input_scale 2 runs the network '
        'over 80 px, beyond the 64 px its weights were trained over: disparities above 32 px '
        'are extrapolated')


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_humble_bag_with_other_topic_names(tmp_path, storage):
    """A bag as Humble records it (sqlite3: no definitions at all; mcap: Humble's own)."""
    source = tmp_path / 'humble'
    if storage == 'sqlite3':
        lefts = humble_stereo_bag(source, OTHER, 4, encoding='bgr8')
    else:
        humble = get_typestore(Stores.ROS2_HUMBLE)
        rows = stereo_messages(humble, 4, encoding='bgr8')
        names = dict(zip(('left', 'right', 'left_info', 'right_info'), OTHER.as_tuple(),
                         strict=True))
        with BagWriter(source, storage='mcap', typestore=humble) as writer:
            for side, _t, _m, msgtype in rows[:4]:
                writer.add_topic(names[side], msgtype)
            for side, t, msg, _type in rows:
                writer.write(names[side], t, msg)
        lefts = [msg for side, _t, msg, _type in rows if side == 'left']
    with BagReader(source) as bag:
        has_defs = all(c.msgdef.data for c in bag.reader.connections)
    assert has_defs == (storage == 'mcap')
    out = tmp_path / 'out'
    fake = FakeMatcher()
    values = dict(bag_process.node_params.defaults())
    summary = process_bag(source, out, pipeline=build_pipeline(values, matcher=fake),
                          topics=OTHER)
    assert summary.processed == 4
    assert {order for _shape, order in fake.calls} == {'bgr'}
    stamps = [stamp_ns(msg) for _t, msg, _r in read_topic(out, '/disparity')]
    assert stamps == [stamp_ns(m) for m in lefts]


def _bad_bag(path):
    """Six frames: ok, unsupported encoding, truncated data, undecodable CDR, no right, ok.

    The last frame's right camera_info is undecodable too: the previous one stays in use.
    """
    ts = get_typestore(Stores.ROS2_KILTED)
    rows = stereo_messages(ts, 6, size=SIZE)
    topics = TopicNames()
    names = dict(zip(('left', 'right', 'left_info', 'right_info'), topics.as_tuple(),
                     strict=True))
    with BagWriter(path, typestore=ts) as writer:
        for side, _t, _m, msgtype in rows[:4]:
            writer.add_topic(names[side], msgtype)
        for side, t, msg, msgtype in rows:
            frame = (t - 100 * NS) // (NS // 10)
            raw = bytes(ts.serialize_cdr(msg, msgtype))
            if side == 'left' and frame == 1:
                msg.encoding = 'yuv422'
                raw = bytes(ts.serialize_cdr(msg, msgtype))
            elif side == 'right' and frame == 2:
                msg.data = msg.data[: len(msg.data) // 2]
                raw = bytes(ts.serialize_cdr(msg, msgtype))
            elif side == 'left' and frame == 3:
                raw = raw[:40]
            elif side == 'right' and frame == 4:
                continue
            elif side == 'right_info' and frame == 5:
                raw = raw[:20]
            writer.write_raw(names[side], t, raw)


def test_bad_frames_are_skipped_with_reasons_and_every_pair_accounted(tmp_path):
    source = tmp_path / 'bad'
    _bad_bag(source)
    summary = process_bag(source, tmp_path / 'out', pipeline=fake_pipeline())
    assert summary.pairs_found == 6 and summary.processed == 2
    assert dict(summary.skipped) == {'bad_encoding': 1, 'short_data': 1, 'undecodable': 1,
                                     'no_partner': 1}
    assert summary.accounted == summary.pairs_found
    # The right image of the undecodable left one never finds its partner.
    assert summary.right_images == 5 and dict(summary.right_unpaired) == {'no_partner': 1}
    assert 'yuv422' in summary.examples['bad_encoding']
    assert summary.camera_info_undecodable == 1
    assert dict(summary.disparity_ranges) == {(192.0, 192.0): 2}  # processed pairs only
    stamps = [stamp_ns(m) for _t, m, _r in read_topic(tmp_path / 'out', '/disparity')]
    assert stamps == [100 * NS, 100 * NS + 5 * NS // 10]


def test_summary_names_each_range_the_network_ran_over(tmp_path):
    summary = ProcessSummary(left_in_bag=3, processed=3, inference_ms_total=30.0,
                             disparity_ranges=Counter({(64.0, 192.0): 2, (300.0, 300.0): 1}))
    assert ('max disparity 64 px, network over 192 px (2 pairs); '
            'max disparity 300 px, network over 300 px (1 pair)') in summary.lines('out')
    assert not any('network over' in line for line in ProcessSummary().lines('out'))


def test_cli_summary_of_bad_frames(tmp_path, capsys, monkeypatch):
    source = tmp_path / 'bad'
    _bad_bag(source)
    monkeypatch.setattr(bag_process, 'build_pipeline',
                        lambda values, on_warning=None: fake_pipeline())
    assert main(['process', str(source), str(tmp_path / 'out'), '--no-progress']) == 0
    err = capsys.readouterr().err
    assert ('pairs found 6 (left images), processed 2, skipped 4: bad_encoding 1, '
            'no_partner 1, short_data 1, undecodable 1') in err
    assert 'right images 5, unpaired 1: no_partner 1' in err
    assert 'camera_info undecodable 1 (skipped)' in err


def test_missing_topics_one_line_listing_the_bag(tmp_path, samples, capsys):
    out = tmp_path / 'out'
    code = main(['process', str(samples['mcap']), str(out), '--left-topic', '/cam/left'])
    err = capsys.readouterr().err
    assert code == 2 and not out.exists()
    (line,) = err.strip().splitlines()
    assert line.startswith('acv-bag process: error: ')
    assert 'missing topic(s) /cam/left' in line
    for topic in ('/left/image_rect', '/right/image_rect', '/gt/disparity'):
        assert topic in line


def test_wrong_topic_type_is_refused(tmp_path, samples, capsys):
    code = main(['process', str(samples['mcap']), str(tmp_path / 'out'),
                 '--left-topic', '/gt/disparity'])
    err = capsys.readouterr().err
    assert code == 2 and 'expected sensor_msgs/msg/Image' in err


@pytest.mark.parametrize('damage', ['truncate', 'garbage', 'no-metadata', 'not-a-bag'])
def test_unreadable_or_corrupt_input_one_line_no_traceback(tmp_path, samples, capsys, damage):
    source = tmp_path / 'broken'
    write_sample(source, pairs=4, size=SIZE)
    data_file = source / 'broken.mcap'
    blob = data_file.read_bytes()
    if damage == 'truncate':
        data_file.write_bytes(blob[: len(blob) * 2 // 3])
    elif damage == 'garbage':
        data_file.write_bytes(blob[:1000] + np.random.default_rng(0).bytes(len(blob) - 1000))
    elif damage == 'no-metadata':
        (source / 'metadata.yaml').unlink()
    else:
        source = tmp_path / 'notes.txt'
        source.write_text('hello')
    out = tmp_path / 'out'
    code = main(['process', str(source), str(out), '--no-progress'])
    err = capsys.readouterr().err
    assert code == 2, err
    assert 'Traceback' not in err
    error_lines = [line for line in err.splitlines() if 'error:' in line]
    assert len(error_lines) == 1 and str(source) in error_lines[0]


def test_output_never_overwritten_silently(tmp_path, samples, capsys, monkeypatch):
    monkeypatch.setattr(bag_process, 'build_pipeline',
                        lambda values, on_warning=None: fake_pipeline())
    out = tmp_path / 'out'
    write_sample(out, pairs=1, size=SIZE)
    before = sorted(p.name for p in out.iterdir())
    assert main(['process', str(samples['mcap']), str(out), '--no-progress']) == 2
    assert 'exists already; pass --overwrite' in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == before
    assert main(['process', str(samples['mcap']), str(out), '--no-progress',
                 '--overwrite']) == 0
    with BagReader(out) as bag:
        assert bag.message_counts == {'/disparity': PAIRS}
    # Never the input itself, even with --overwrite.
    assert main(['process', str(out), str(out), '--left-topic', '/disparity',
                 '--overwrite']) == 2
    assert 'would replace the input' in capsys.readouterr().err


class _SignalAfter(FakeMatcher):
    def __init__(self, calls: int, signum: int) -> None:
        super().__init__()
        self.after, self.signum = calls, signum

    def match(self, left, right, **kwargs):
        result = super().match(left, right, **kwargs)
        if len(self.calls) == self.after:
            os.kill(os.getpid(), self.signum)
        return result


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM])
def test_interrupt_leaves_a_valid_partial_bag(tmp_path, signum):
    source = tmp_path / 'long'
    write_sample(source, pairs=6, size=SIZE)
    pipeline = StereoPipeline(_SignalAfter(2, signum), config=PipelineConfig())
    out = tmp_path / 'out'
    before = signal.getsignal(signal.SIGINT)
    summary = process_bag(source, out, pipeline=pipeline, handle_signals=True)
    assert summary.interrupted and summary.processed == 2
    assert dict(summary.skipped) == {'not_read': 4}
    assert summary.accounted == summary.pairs_found == 6
    assert summary.stopped_at_ns is not None
    lines = '\n'.join(summary.lines(out))
    assert 'interrupted at bag time 1700000000.' in lines and '2 of 6 left images' in lines
    assert len(read_topic(out, '/disparity')) == 2  # closed properly: readable
    assert signal.getsignal(signal.SIGINT) is before


def test_cli_interrupt_exit_code_and_summary(tmp_path, capsys, monkeypatch):
    source = tmp_path / 'long'
    write_sample(source, pairs=5, size=SIZE)
    monkeypatch.setattr(
        bag_process, 'build_pipeline',
        lambda values, on_warning=None: StereoPipeline(_SignalAfter(1, signal.SIGINT)),
    )
    code = main(['process', str(source), str(tmp_path / 'out'), '--no-progress'])
    err = capsys.readouterr().err
    assert code == 130
    assert 'processed 1, skipped 4: not_read 4' in err
    assert 'is complete up to there' in err and 'Traceback' not in err


def test_bad_parameter_values_are_refused_like_the_node(tmp_path, samples, capsys):
    code = main(['process', str(samples['mcap']), str(tmp_path / 'out'),
                 '--max-disparity', '10', '--min-disparity', '20'])
    err = capsys.readouterr().err
    assert code == 2 and 'min_disparity (20) must be less than max_disparity (10)' in err


def test_missing_parent_or_existing_output_checked_before_loading_a_network(
        tmp_path, samples, capsys, monkeypatch):
    def no_network(*args, **kwargs):
        raise AssertionError('the network must not be loaded')

    monkeypatch.setattr(bag_process, 'build_pipeline', no_network)
    out = tmp_path / 'exists'
    out.mkdir()
    assert main(['process', str(samples['mcap']), str(out)]) == 2
    assert 'exists already' in capsys.readouterr().err
    with pytest.raises(BagError):
        process_bag(samples['mcap'], tmp_path / 'a' / 'b', pipeline=fake_pipeline())


def _write_rows(path, rows, topics=None):
    """rows: (side, log time, rosbags message, type) as stereo_messages gives them."""
    topics = topics or TopicNames()
    names = dict(zip(('left', 'right', 'left_info', 'right_info'), topics.as_tuple(),
                     strict=True))
    with BagWriter(path) as writer:
        for side, _t, _m, msgtype in rows[:4]:
            writer.add_topic(names[side], msgtype)
        for side, t, msg, _type in sorted(rows, key=lambda row: row[1]):
            writer.write(names[side], t, msg)
    return path


@pytest.mark.parametrize('period_ns', [
    NS // 2,  # 2 s back: the synchroniser resets, the second pass is processed
    NS // 20,  # 0.15 s back: older than what was paired (stale, until it resets)
])
def test_a_bag_recorded_from_a_looping_player(tmp_path, period_ns):
    ts = get_typestore(Stores.ROS2_KILTED)
    rows = stereo_messages(ts, 4, size=SIZE, period_ns=period_ns)
    again = stereo_messages(ts, 4, size=SIZE, period_ns=period_ns, start_ns=100 * NS)
    shift = 10 * NS  # the second pass is logged later, with the same header stamps
    played = rows + [(side, t + shift, msg, kind) for side, t, msg, kind in again]
    source = _write_rows(tmp_path / 'loop', played)
    summary = process_bag(source, tmp_path / 'out', pipeline=fake_pipeline())
    assert summary.processed >= 4 and set(summary.skipped) <= {'stale'}
    if period_ns == NS // 2:
        assert summary.processed == 8
    assert summary.accounted == summary.pairs_found == 8
    # The node's synchroniser, fed the same messages, gives the same account.
    sync = StereoSynchronizer()
    for side, _t, msg, _type in sorted(played, key=lambda row: row[1]):
        getattr(sync, f'add_{side}')(msg)
    assert sync.drops.snapshot() == dict(summary.skipped)


def test_camera_info_arriving_late_and_a_zero_baseline(tmp_path):
    ts = get_typestore(Stores.ROS2_KILTED)
    rows = stereo_messages(ts, 6, size=SIZE, period_ns=NS // 2)
    late_ns = 2 * NS  # the first camera_info comes with the fifth frame
    moved = []
    for side, t, msg, msgtype in rows:
        if side.endswith('info'):
            msg.p[3] = 0.0  # right P copied from the left: no baseline
        moved.append((side, t + late_ns if side.endswith('info') else t, msg, msgtype))
    source = _write_rows(tmp_path / 'late', moved)
    warnings: dict[str, str] = {}
    pipeline = build_pipeline(bag_process.node_params.defaults(), matcher=FakeMatcher(),
                              on_warning=warnings.setdefault)
    summary = process_bag(source, tmp_path / 'out', pipeline=pipeline)
    # Frames 1-3 are dropped; frame 4, the newest without camera_info, waits for it.
    assert (summary.processed, dict(summary.skipped)) == (3, {'no_camera_info': 3})
    assert summary.accounted == summary.pairs_found == 6
    assert 'camera_info' in summary.examples['no_camera_info']
    assert 'baseline_nonpositive' in warnings
    outputs = read_topic(tmp_path / 'out', '/disparity')
    assert [stamp_ns(m) for _t, m, _r in outputs] == [
        100 * NS + 3 * NS // 2, 100 * NS + 2 * NS, 100 * NS + 5 * NS // 2]
    assert all(m.t == 0.0 for _t, m, _r in outputs)


class _Refusing(FakeMatcher):
    """Refuses small images like the session does, and fails on one frame like a device."""

    def match(self, left, right, **kwargs):
        if left.shape[1] < 48:
            raise InputError(f'left image: expected at least 48 pixels wide, got {left.shape}')
        if len(self.calls) == 1:
            self.calls.append((left.shape, 'failed'))
            raise RuntimeError('device lost')
        return super().match(left, right, **kwargs)


def test_matcher_refusals_and_failures_are_counted_like_the_node(tmp_path):
    ts = get_typestore(Stores.ROS2_KILTED)
    small = stereo_messages(ts, 2, size=(40, 40))
    large = stereo_messages(ts, 3, size=SIZE, start_ns=200 * NS)
    source = _write_rows(tmp_path / 'mixed', small + large)
    pipeline = StereoPipeline(_Refusing(), config=PipelineConfig())
    summary = process_bag(source, tmp_path / 'out', pipeline=pipeline)
    assert summary.processed == 2
    assert dict(summary.skipped) == {'bad_input': 2, 'inference_error': 1}
    assert 'device lost' in summary.examples['inference_error']
    assert summary.accounted == summary.pairs_found == 5


def test_no_sgbm_fusion_sets_the_node_parameter() -> None:
    import argparse

    parser = argparse.ArgumentParser()
    bag_process.configure_parser(parser)
    assert bag_process.parameter_values(parser.parse_args(['in', 'out']))['sgbm_fusion'] is True
    off = parser.parse_args(['in', 'out', '--no-sgbm-fusion'])
    assert bag_process.parameter_values(off)['sgbm_fusion'] is False
