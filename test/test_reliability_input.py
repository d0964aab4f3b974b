"""Bad input: the same table of broken frames through the live node and ``acv-bag process``.

Every case is accounted for with the same reason in both (frames are counted per left
image): unsupported encodings (float and 16-bit ones with NaN/inf pixels among them),
``step`` inconsistent with the width, short data, zero sizes, left/right size or encoding
mismatch, no camera_info yet, stamps going back a little (stale) and a lot (reset), partners
that never come or never match. Calibrations that are suspicious but usable (camera_info of
another size, zero or negative baseline, NaN in P) still give a disparity, with depth
disabled where it cannot be computed.

A second table does the same for compressed raw camera images rectified in the node:
corrupt, truncated, empty, oversized and mislabelled JPEG / PNG data, unsupported formats and
encodings, and calibrations that cannot rectify.
"""

from __future__ import annotations

import dataclasses
import struct
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from test_bag_support import fake_pipeline, keep_torch_threads, read_topic  # noqa: F401
from test_node_support import BASELINE_M, plain_image, plain_infos
from test_reliability_support import (
    NS,
    CompressedSpec,
    FrameSpec,
    ImageSpec,
    InfoSpec,
    good_infos,
    harness_factory,
    rclpy_context,
    write_frames_bag,
)

from acv_ros.bag.process import OutputTopics, process_bag
from acv_ros.sync import StereoSynchronizer

rclpy = pytest.importorskip('rclpy')

H, W = 24, 40
T0 = 100 * NS
STEP_NS = NS // 10

# Encodings the network cannot take; the float and 16-bit ones carry NaN/inf or extreme
# pixels, so a refusal by name is what keeps those values out of the network.
UNSUPPORTED = (
    ('32FC1', 4, 'nan'), ('64FC1', 8, 'inf'), ('32FC3', 12, 'nan'), ('16UC1', 2, 'max'),
    ('16SC1', 2, 'max'), ('rgb16', 6, 'max'), ('bgra16', 8, 'max'), ('mono32', 4, 'max'),
    ('yuv422', 2, 'max'), ('bayer_rggb8', 1, 'max'), ('8UC4', 4, 'max'), ('8SC3', 3, 'max'),
    ('', 3, 'max'), ('MONO8', 1, 'max'), ('jpeg', 1, 'max'),
)


def _pixels(seed: int, channels: int = 3, dtype: Any = np.uint8) -> np.ndarray:
    rng = np.random.default_rng(seed)
    high = 256 if dtype == np.uint8 else 65536
    shape = (H, W) if channels == 1 else (H, W, channels)
    return rng.integers(0, high, size=shape, dtype=dtype)


def _unsupported(encoding: str, bytes_per_pixel: int, fill: str) -> ImageSpec:
    step = W * bytes_per_pixel
    if fill in ('nan', 'inf'):
        values = np.full(step * H // (8 if encoding.startswith('64') else 4),
                         np.nan if fill == 'nan' else np.inf,
                         dtype=np.float64 if encoding.startswith('64') else np.float32)
        data = values.tobytes()
    else:
        data = b'\xff' * (step * H)
    return ImageSpec(encoding=encoding, height=H, width=W, step=step, data=data)


def bad_input_frames() -> list[FrameSpec]:
    """The table, in publishing order; stamps mostly 0.1 s apart."""
    infos = good_infos(W, H)
    left, right = ImageSpec.of(_pixels(1), 'bgr8'), ImageSpec.of(_pixels(2), 'bgr8')
    frames: list[FrameSpec] = []
    stamp = T0

    def add(name: str, left_spec: ImageSpec | None, right_spec: ImageSpec | None,
            expect: str, *, cal: tuple[InfoSpec, InfoSpec] | None = infos,
            step_ns: int = STEP_NS, right_offset_ns: int | None = None) -> None:
        nonlocal stamp
        stamp += step_ns
        right_stamp = None if right_offset_ns is None else stamp + right_offset_ns
        frames.append(FrameSpec(name, stamp, left_spec, right_spec, cal, expect, right_stamp))

    add('no camera_info yet', left, right, 'no_camera_info', cal=None)
    # The newest pair without camera_info waits: the next frame's camera_info completes it.
    add('no camera_info yet, waits for it', left, right, 'output', cal=None)
    add('good bgr8', left, right, 'output')
    for encoding, bpp, fill in UNSUPPORTED:
        bad = _unsupported(encoding, bpp, fill)
        add(f'unsupported {encoding!r} ({fill})', bad, bad, 'bad_encoding')
    add('step below width x bpp', ImageSpec.of(_pixels(1), 'bgr8', step=3 * W - 1), right,
        'bad_step')
    mono16 = ImageSpec.of(_pixels(3, 1, np.uint16), 'mono16')
    add('mono16 step not whole pixels',
        ImageSpec.of(_pixels(3, 1, np.uint16), 'mono16', step=2 * W + 1,
                     data=b'\0' * ((2 * W + 1) * H)), mono16, 'bad_step')
    add('data one byte short', ImageSpec.of(_pixels(1), 'bgr8', data=left.data[:-1]), right,
        'short_data')
    add('no data at all', left, ImageSpec.of(_pixels(2), 'bgr8', data=b''), 'short_data')
    add('zero width', ImageSpec('bgr8', H, 0, 0, b''), ImageSpec('bgr8', H, 0, 0, b''),
        'empty_image')
    add('zero height', ImageSpec('mono8', 0, W, W, b''), ImageSpec('mono8', 0, W, W, b''),
        'empty_image')
    add('left/right size mismatch', left,
        ImageSpec.of(_pixels(2)[:, : W - 2], 'bgr8'), 'size_mismatch')
    add('left/right encoding mismatch', left, ImageSpec.of(_pixels(2), 'rgb8'),
        'encoding_mismatch')
    padded = np.zeros((H, 3 * W + 8), np.uint8)
    padded[:, : 3 * W] = _pixels(1).reshape(H, -1)
    add('rows padded in step (valid)', ImageSpec('bgr8', H, W, 3 * W + 8, padded.tobytes()),
        right, 'output')
    extremes = np.where(_pixels(4, 1, np.uint16) > 32767, 65535, 0).astype('>u2')
    add('mono16 big-endian, only 0 and 65535',
        ImageSpec.of(extremes, 'mono16', is_bigendian=1),
        ImageSpec.of(extremes[:, ::-1], 'mono16', is_bigendian=1), 'output')
    for encoding, channels in (('mono8', 1), ('8UC1', 1), ('rgb8', 3), ('8UC3', 3),
                               ('rgba8', 4), ('bgra8', 4)):
        add(f'supported {encoding}', ImageSpec.of(_pixels(5, channels), encoding),
            ImageSpec.of(_pixels(6, channels), encoding), 'output')
    add('camera_info size differs from the images', left, right, 'output',
        cal=good_infos(2 * W, 2 * H))
    add('zero baseline', left, right, 'output', cal=good_infos(W, H, baseline_m=0.0))
    add('negative baseline', left, right, 'output', cal=good_infos(W, H, baseline_m=-0.3))
    nan_right = InfoSpec(W, H, (*infos[1].p[:3], float('nan'), *infos[1].p[4:]),
                         'cam_right_optical')
    add('NaN in the right P', left, right, 'output', cal=(infos[0], nan_right))
    add('zero focal length', left, right, 'output', cal=good_infos(W, H, fx=0.0))
    add('left whose right never comes', left, None, 'no_partner')
    add('right whose left never comes', None, right, 'none')
    add('stamps 1 ms apart (exact sync)', left, right, 'no_partner', right_offset_ns=NS // 1000)
    add('good after the unpaired ones', left, right, 'output')
    add('stamp 0.5 s back: stale', left, right, 'stale', step_ns=-NS // 2 - STEP_NS)
    add('stamp 5 s back: a new stream', left, right, 'output', step_ns=-5 * NS)
    add('good after the reset', left, right, 'output')
    return frames


#: Right images that never pair in the table, by reason.
RIGHT_UNPAIRED = {'no_partner': 2, 'stale': 1}
#: Checks of the outputs with suspicious calibrations: frame name -> (t, depth all NaN).
CALIBRATION_CASES = {
    'good bgr8': (BASELINE_M, False),
    'camera_info size differs from the images': (BASELINE_M, False),
    'zero baseline': (0.0, True),
    'negative baseline': (-0.3, True),
    'NaN in the right P': (0.0, True),
    'zero focal length': (0.0, True),
}


def expected_drops(frames: list[FrameSpec]) -> dict[str, int]:
    return dict(Counter(f.expect for f in frames if f.expect not in ('output', 'none')))


def output_stamps(frames: list[FrameSpec]) -> list[int]:
    return [f.stamp_ns for f in frames if f.expect == 'output']


def _depth_all_nan(data: Any) -> bool:
    return bool(np.isnan(np.frombuffer(bytes(data), dtype='<f4')).all())


def test_the_table_covers_every_input_check() -> None:
    drops = expected_drops(bad_input_frames())
    for reason in ('no_camera_info', 'bad_encoding', 'bad_step', 'short_data', 'empty_image',
                   'size_mismatch', 'encoding_mismatch', 'no_partner', 'stale'):
        assert drops.get(reason, 0) >= 1, reason
    assert drops['bad_encoding'] == len(UNSUPPORTED)


# --- the offline processor -------------------------------------------------------------------


@pytest.mark.usefixtures('keep_torch_threads')
@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_offline_processor_accounts_for_every_bad_frame(tmp_path: Path, storage: str) -> None:
    frames = bad_input_frames()
    source = tmp_path / 'bad_inputs'
    write_frames_bag(source, frames, storage=storage)
    out = tmp_path / 'out'
    summary = process_bag(source, out, pipeline=fake_pipeline(),
                          outputs=OutputTopics(depth='/depth'))
    lefts = sum(f.left is not None for f in frames)
    assert summary.pairs_found == lefts
    assert dict(summary.skipped) == expected_drops(frames)
    assert summary.processed == len(output_stamps(frames))
    assert summary.accounted == summary.pairs_found
    assert dict(summary.right_unpaired) == RIGHT_UNPAIRED
    assert 'unsupported image encoding' in summary.examples['bad_encoding']
    outputs = read_topic(out, '/disparity')
    assert [o[1].header.stamp.sec * NS + o[1].header.stamp.nanosec for o in outputs] == (
        output_stamps(frames))
    depth = {m.header.stamp.sec * NS + m.header.stamp.nanosec: m
             for _t, m, _r in read_topic(out, '/depth')}
    by_name = {f.name: f for f in frames}
    for name, (t, nan_depth) in CALIBRATION_CASES.items():
        stamp = by_name[name].stamp_ns
        disparity = next(m for _t, m, _r in outputs
                         if m.header.stamp.sec * NS + m.header.stamp.nanosec == stamp)
        assert disparity.t == pytest.approx(t), name
        assert _depth_all_nan(depth[stamp].data) == nan_depth, name
        assert np.isfinite(np.frombuffer(bytes(disparity.image.data), '<f4')).all(), name


# --- the live node ---------------------------------------------------------------------------


@pytest.fixture(scope='module')
def context() -> Iterator[Any]:
    yield from rclpy_context()


@pytest.fixture
def make_harness(context: Any) -> Iterator[Any]:
    yield from harness_factory(context)


def _stamp(msg: Any) -> int:
    return int(msg.header.stamp.sec) * NS + int(msg.header.stamp.nanosec)


@pytest.mark.ros
@pytest.mark.timeout(180)
def test_node_accounts_for_every_bad_frame_and_keeps_going(make_harness: Any) -> None:
    frames = bad_input_frames()
    harness = make_harness()
    for frame in frames:
        harness.send(frame)
    summary = harness.summary()
    assert summary.drops == expected_drops(frames)
    assert summary.published == len(output_stamps(frames))
    assert summary.left_images == summary.published + summary.dropped
    assert summary.right_drops == RIGHT_UNPAIRED
    assert harness.stereo._sync.resets == 1
    expected = output_stamps(frames)
    assert harness.wait(lambda: harness.count('disparity') == len(expected)
                        and harness.count('depth') == len(expected), 10.0)
    disparities = harness.messages('disparity')
    assert [_stamp(m) for m in disparities] == expected
    depth = {_stamp(m): m for m in harness.messages('depth')}
    by_name = {f.name: f for f in frames}
    for name, (t, nan_depth) in CALIBRATION_CASES.items():
        stamp = by_name[name].stamp_ns
        disparity = next(m for m in disparities if _stamp(m) == stamp)
        assert disparity.t == pytest.approx(t), name
        assert _depth_all_nan(depth[stamp].data) == nan_depth, name
        assert np.isfinite(np.frombuffer(bytes(disparity.image.data), '<f4')).all(), name
    # Inputs refused before the matcher never reached it.
    assert len(harness.matcher.calls) == len(expected)


@pytest.mark.ros
@pytest.mark.timeout(120)
def test_node_with_a_partner_that_never_comes(make_harness: Any) -> None:
    harness = make_harness(diagnostics_period_seconds=0.2, queue_size=3)
    infos = good_infos(W, H)
    left = ImageSpec.of(_pixels(1), 'bgr8')
    for k in range(10):
        harness.send(FrameSpec(f'left only {k}', T0 + k * STEP_NS, left, None, infos))
    summary = harness.summary()
    # Memory stays bounded: queue_size images wait, the older ones are counted.
    assert harness.stereo._sync.queued == 3
    assert summary.drops == {'no_partner': 7}
    assert summary.published == 0

    def warned() -> bool:
        for array in reversed(harness.messages('diagnostics')):
            for status in array.status:
                if status.name == harness.status_name:
                    return status.level == status.WARN and status.message == 'no right images'
        return False

    assert harness.wait(warned, 10.0)


# --- a loop shorter than the reset threshold --------------------------------------------------


def short_loop_frames(passes: int, frames_per_pass: int = 8) -> list[FrameSpec]:
    """A 0.8 s recording played on loop: each pass goes back 0.7 s, under the 1 s reset."""
    infos = good_infos(W, H)
    left, right = ImageSpec.of(_pixels(1), 'bgr8'), ImageSpec.of(_pixels(2), 'bgr8')
    return [
        FrameSpec(f'pass {p} frame {k}', T0 + k * STEP_NS, left, right, infos)
        for p in range(passes) for k in range(frames_per_pass)
    ]


def _calibrated_synchroniser() -> StereoSynchronizer:
    sync = StereoSynchronizer()
    left_info, right_info = plain_infos(W, H)
    sync.add_left_info(left_info)
    sync.add_right_info(right_info)
    return sync


def test_a_short_loop_resets_the_synchroniser() -> None:
    """Without the stale-run reset every pass after the first would be refused as stale."""
    sync = _calibrated_synchroniser()
    pixels = _pixels(1)
    paired = []
    for frame in short_loop_frames(3):
        sync.add_left(plain_image(pixels, 'bgr8', frame.stamp_ns))
        paired.append(sync.add_right(plain_image(pixels, 'bgr8', frame.stamp_ns)) is not None)
    # Each later pass: the first frames are stale until five in a row prove the restart.
    assert paired == [True] * 8 + ([False] * 4 + [True] * 4) * 2
    assert sync.resets == 2
    assert sync.drops.snapshot() == {'stale': 8}
    assert sync.right_drops.snapshot() == {'stale': 8}


def test_a_repeated_stamp_is_stale_but_does_not_reset() -> None:
    """A frozen driver re-sending its last stamp is refused, not paired again and again."""
    sync = _calibrated_synchroniser()
    pixels = _pixels(1)
    assert sync.add_left(plain_image(pixels, 'bgr8', T0)) is None
    assert sync.add_right(plain_image(pixels, 'bgr8', T0)) is not None
    for _ in range(20):
        assert sync.add_left(plain_image(pixels, 'bgr8', T0)) is None
        assert sync.add_right(plain_image(pixels, 'bgr8', T0)) is None
    assert sync.resets == 0
    assert sync.drops.snapshot() == {'stale': 20}


@pytest.mark.usefixtures('keep_torch_threads')
def test_offline_processor_on_a_short_loop(tmp_path: Path) -> None:
    source = tmp_path / 'loop'
    write_frames_bag(source, short_loop_frames(3))
    summary = process_bag(source, tmp_path / 'out', pipeline=fake_pipeline())
    assert (summary.processed, dict(summary.skipped)) == (16, {'stale': 8})
    assert summary.accounted == summary.pairs_found == 24


@pytest.mark.ros
@pytest.mark.timeout(120)
def test_node_on_a_short_loop_keeps_publishing(make_harness: Any) -> None:
    harness = make_harness(diagnostics_period_seconds=0.2)
    for frame in short_loop_frames(3):
        harness.send(frame)
    summary = harness.summary()
    assert (summary.published, summary.drops) == (16, {'stale': 8})
    assert harness.stereo._sync.resets == 2


# --- compressed and raw camera inputs -------------------------------------------------------


def _jpeg(seed: int, encoding: str = 'bgr8', channels: int = 3) -> CompressedSpec:
    return CompressedSpec.of(_pixels(seed, channels), encoding, 'jpeg')


def _png(pixels: np.ndarray, encoding: str) -> CompressedSpec:
    return CompressedSpec.of(pixels, encoding, 'png')


def _forged_png(width: int, height: int) -> CompressedSpec:
    """A PNG whose header claims ``width`` x ``height`` pixels."""
    spec = _png(_pixels(1), 'bgr8')
    raw = bytearray(spec.data)
    raw[16:24] = struct.pack('>II', width, height)
    return CompressedSpec(spec.format, bytes(raw))


def camera_frames() -> list[FrameSpec]:
    """Compressed raw camera images, rectified: good ones, bad data, bad calibrations.

    For a node with ``image_transport: compressed`` and ``rectify: true`` and ``acv-bag
    process --rectify`` on the ``image_raw/compressed`` topics.
    """
    infos = good_infos(W, H)  # no distortion: the rectification maps are the identity
    left, right = _jpeg(1), _jpeg(2)
    mono16 = _pixels(3, 1, np.uint16)
    frames: list[FrameSpec] = []
    stamp = T0

    def add(name: str, left_spec: CompressedSpec, right_spec: CompressedSpec, expect: str,
            cal: tuple[InfoSpec, InfoSpec] = infos) -> None:
        nonlocal stamp
        stamp += STEP_NS
        frames.append(FrameSpec(name, stamp, left_spec, right_spec, cal, expect))

    def right_info(**changes: Any) -> tuple[InfoSpec, InfoSpec]:
        return infos[0], dataclasses.replace(infos[1], **changes)

    add('good jpeg bgr8', left, right, 'output')
    add('good png rgb8', _png(_pixels(4), 'rgb8'), _png(_pixels(5), 'rgb8'), 'output')
    add('good png mono16', _png(mono16, 'mono16'), _png(mono16[:, ::-1], 'mono16'), 'output')
    add('good jpeg mono8', _jpeg(6, 'mono8', 1), _jpeg(7, 'mono8', 1), 'output')
    bare = cv2.imencode('.jpg', _pixels(8))[1].tobytes()
    add('bare jpeg of older publishers', CompressedSpec('jpeg', bare),
        CompressedSpec('jpeg', bare), 'output')
    add('truncated jpeg', dataclasses.replace(left, data=left.data[: len(left.data) // 2]),
        right, 'undecodable')
    add('random bytes as png', left, CompressedSpec('bgr8; png compressed bgr8',
                                                    bytes(range(256)) * 4), 'undecodable')
    add('no data', CompressedSpec(left.format, b''), right, 'undecodable')
    add('declares 100000x90000 pixels', _forged_png(100_000, 90_000), right, 'undecodable')
    add('16-bit png declared mono8',
        CompressedSpec('mono8; png compressed ', _png(mono16, 'mono16').data),
        _jpeg(9, 'mono8', 1), 'undecodable')
    add('compressedDepth', CompressedSpec('16UC1; compressedDepth png', left.data), right,
        'bad_format')
    add('tiff', CompressedSpec('tiff', b'II*\x00' * 10), right, 'bad_format')
    add('declared yuv422', CompressedSpec('yuv422; jpeg compressed bgr8', left.data), right,
        'bad_encoding')
    add('left/right size mismatch', left, CompressedSpec.of(_pixels(2)[:, : W - 8], 'bgr8',
                                                            'jpeg'), 'size_mismatch')
    add('left/right encoding mismatch', left, _jpeg(2, 'mono8', 1), 'encoding_mismatch')
    add('unknown distortion model', left, right, 'bad_calibration',
        right_info(distortion_model='fov'))
    add('too many plumb_bob coefficients', left, right, 'bad_calibration',
        right_info(d=(0.1,) * 9))
    add('R not a rotation', left, right, 'bad_calibration', right_info(r=(0.0,) * 9))
    add('camera_info of another size', left, right, 'bad_calibration', good_infos(2 * W, H))
    add('zero focal length', left, right, 'bad_calibration', good_infos(W, H, fx=0.0))
    add('good again', left, right, 'output')
    return frames


def test_the_camera_table_covers_every_new_check() -> None:
    drops = expected_drops(camera_frames())
    for reason in ('undecodable', 'bad_format', 'bad_encoding', 'size_mismatch',
                   'encoding_mismatch', 'bad_calibration'):
        assert drops.get(reason, 0) >= 1, reason


@pytest.mark.usefixtures('keep_torch_threads')
def test_offline_processor_accounts_for_every_bad_camera_frame(tmp_path: Path) -> None:
    frames = camera_frames()
    source = tmp_path / 'cameras'
    topics = write_frames_bag(source, frames, rectify=True)
    assert topics.left == '/left/image_raw/compressed'
    summary = process_bag(source, tmp_path / 'out', pipeline=fake_pipeline(rectify=True),
                          topics=topics)
    assert summary.pairs_found == len(frames)
    assert dict(summary.skipped) == expected_drops(frames)
    assert summary.processed == len(output_stamps(frames))
    assert not summary.right_unpaired
    assert "'fov'" in summary.examples['bad_calibration']
    outputs = read_topic(tmp_path / 'out', '/disparity')
    assert [_stamp(m) for _t, m, _r in outputs] == output_stamps(frames)


@pytest.mark.ros
@pytest.mark.timeout(180)
def test_node_accounts_for_every_bad_camera_frame(make_harness: Any) -> None:
    frames = camera_frames()
    harness = make_harness(image_transport='compressed', rectify=True)
    assert harness.image_topics == ('left/image_raw/compressed', 'right/image_raw/compressed')
    for frame in frames:
        harness.send(frame)
    summary = harness.summary()
    assert summary.drops == expected_drops(frames)
    assert summary.published == len(output_stamps(frames))
    assert summary.left_images == summary.published + summary.dropped
    assert harness.wait(lambda: harness.count('disparity') == len(output_stamps(frames)), 10.0)
    assert [_stamp(m) for m in harness.messages('disparity')] == output_stamps(frames)
    assert len(harness.matcher.calls) == len(output_stamps(frames))
