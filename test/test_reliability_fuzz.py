"""Fuzz with a fixed seed: thousands of random valid and invalid Image and CameraInfo messages.

test_sync_fuzz.py drives the conversion, synchroniser and pipeline functions directly. Here
the same kind of stream goes through the two programs users run: the live node (over DDS,
in this process) and ``acv-bag process`` (through a bag, with corrupt CDR records mixed in).
In both no exception escapes, every left image is accounted for (inputs = outputs + drops
by reason), and for the same stream both count exactly the same drops by reason. A second
stream does the same for JPEG / PNG CompressedImage raw camera images rectified from random
calibrations (valid, corrupt, truncated, mislabelled data; unknown distortion models,
degenerate matrices).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_bag_support import fake_pipeline, keep_torch_threads, read_topic  # noqa: F401
from test_reliability_support import (
    NS,
    CompressedSpec,
    FrameSpec,
    ImageSpec,
    InfoSpec,
    NodeHarness,
    good_infos,
    harness_factory,
    rclpy_context,
    write_frames_bag,
)

from acv_ros.bag.io import TopicNames
from acv_ros.bag.process import process_bag
from acv_ros.conversions import SUPPORTED_ENCODINGS

rclpy = pytest.importorskip('rclpy')

FRAMES = 1200
SEED = 20240607
BOGUS_ENCODINGS = ('yuv422', '32FC1', '16UC1', '64FC1', 'bayer_rggb8', '', 'MONO8', 'rgb16')
BYTES_PER_PIXEL = {'mono8': 1, '8UC1': 1, 'mono16': 2, 'rgb8': 3, 'bgr8': 3, '8UC3': 3,
                   'rgba8': 4, 'bgra8': 4, 'yuv422': 2, '32FC1': 4, '16UC1': 2, '64FC1': 8,
                   'rgb16': 6}


def random_image(rng: np.random.Generator, layout: tuple[str, int, int]) -> ImageSpec:
    """Mostly the frame's layout, valid; otherwise any of the ways a message can be wrong."""
    encoding, height, width = layout
    if rng.random() < 0.15:
        encoding = str(rng.choice(BOGUS_ENCODINGS if rng.random() < 0.4 else SUPPORTED_ENCODINGS))
    if rng.random() < 0.08:
        height, width = int(rng.choice([0, 1, 8, 9])), int(rng.choice([0, 3, 12, 13]))
    bpp = BYTES_PER_PIXEL.get(encoding, 1)
    step = width * bpp
    if rng.random() < 0.06:
        step = max(0, step + int(rng.choice([-1, 1, 3, -step])))
    size = step * height
    if rng.random() < 0.06:
        size = max(0, size + int(rng.choice([-1, -size, 7])))
    if encoding in ('32FC1', '64FC1') and rng.random() < 0.5:
        values = rng.choice([np.nan, np.inf, -np.inf, 0.5], size=max(size // 4, 0))
        data = values.astype(np.float32).tobytes()[:size]
    else:
        data = rng.integers(0, 256, size=size, dtype=np.uint8).tobytes()
    return ImageSpec(encoding, height, width, step, data, int(rng.integers(0, 2)))


def random_infos(rng: np.random.Generator) -> tuple[InfoSpec, InfoSpec]:
    width, height = int(rng.choice([12, 12, 13, 0])), int(rng.choice([8, 8, 0]))
    fx = float(rng.choice([100.0, 100.0, 0.0, -5.0, math.nan, math.inf]))
    baseline = float(rng.choice([0.54, 0.54, 0.0, -0.2, math.nan]))
    left, right = good_infos(width, height, fx=fx, baseline_m=baseline)
    if rng.random() < 0.2:
        cx = float(rng.uniform(-50, 50))
        right = InfoSpec(right.width, right.height, (right.p[0], 0.0, cx, *right.p[3:]),
                         right.frame_id)
    return left, right


def random_frames(seed: int = SEED, count: int = FRAMES) -> list[FrameSpec]:
    rng = np.random.default_rng(seed)
    frames: list[FrameSpec] = []
    stamp = 50 * NS
    for index in range(count):
        stamp += int(rng.integers(-2, 40)) * 1_000_000
        jump = rng.random()
        if jump < 0.01:
            stamp -= 5 * NS  # a bag on loop
        elif jump < 0.02:
            stamp -= NS // 3  # a short loop, or out of order
        stamp = max(stamp, NS)
        # No camera_info for the first frames, then now and then a random one.
        infos = random_infos(rng) if index == 20 or (
            index > 20 and rng.random() < 0.08) else None
        layout = (str(rng.choice(SUPPORTED_ENCODINGS)), 8, 12)
        left = random_image(rng, layout) if rng.random() < 0.93 else None
        right = random_image(rng, layout) if rng.random() < 0.93 else None
        offset = int(rng.choice([0] * 12 + [1_000_000, -3_000_000]))
        frames.append(FrameSpec(f'frame {index}', stamp, left, right, infos,
                                right_stamp_ns=stamp + offset if offset else None))
    return frames


#: Format strings a compressed stream may carry instead of its own ({} is an encoding).
FORMATS = ('{}; jpeg compressed bgr8', '{}; png compressed ', 'jpeg', 'png', 'tiff', '',
           '16UC1; compressedDepth png', '{}; webp compressed bgr8', 'yuv422; png compressed ')
DISTORTION_MODELS = ('equidistant', 'rational_polynomial', 'fov', '')


def random_compressed(rng: np.random.Generator, encoding: str) -> CompressedSpec:
    """Mostly a valid JPEG or PNG of the frame's encoding; otherwise truncated, corrupted,
    random, of another size or labelled with another (often unsupported) format."""
    compression = 'jpeg' if rng.random() < 0.5 else 'png'
    width = 12 if rng.random() < 0.93 else int(rng.choice([11, 13]))
    channels = 1 if encoding.startswith(('mono', '8UC1')) else 3
    high = 65536 if encoding == 'mono16' else 256
    pixels = rng.integers(0, high, size=(8, width, channels)[:3 if channels == 3 else 2],
                          dtype=np.uint16 if high > 256 else np.uint8)
    spec = CompressedSpec.of(pixels, encoding, compression)
    fmt, data = spec.format, bytearray(spec.data)
    damage = rng.random()
    if damage < 0.05:
        data = data[: int(rng.integers(0, len(data)))]
    elif damage < 0.10:
        for _ in range(int(rng.integers(1, 8))):
            data[int(rng.integers(0, len(data)))] = int(rng.integers(0, 256))
    elif damage < 0.13:
        data = bytearray(rng.bytes(int(rng.integers(0, 200))))
    if rng.random() < 0.08:
        fmt = str(rng.choice(FORMATS)).format(rng.choice(SUPPORTED_ENCODINGS))
    return CompressedSpec(fmt, bytes(data))


def random_calibration(rng: np.random.Generator) -> tuple[InfoSpec, InfoSpec]:
    """Mostly a good calibration with random distortion; otherwise :func:`random_infos`, an
    unknown distortion model, too many coefficients or a matrix R that is no rotation."""
    left, right = good_infos(12, 8) if rng.random() < 0.8 else random_infos(rng)
    out = []
    for info in (left, right):
        model = 'plumb_bob' if rng.random() < 0.8 else str(rng.choice(DISTORTION_MODELS))
        count = {'equidistant': 4, 'rational_polynomial': 8}.get(model, 5)
        if rng.random() < 0.05:
            count = 9
        d = tuple(float(v) for v in rng.uniform(-0.05, 0.05, count))
        r = info.r if rng.random() < 0.95 else tuple(float(v) for v in rng.uniform(-1, 1, 9))
        out.append(InfoSpec(info.width, info.height, info.p, info.frame_id, model, d, None, r))
    return out[0], out[1]


def random_camera_frames(seed: int = SEED + 3, count: int = 400) -> list[FrameSpec]:
    rng = np.random.default_rng(seed)
    frames: list[FrameSpec] = []
    stamp = 50 * NS
    for index in range(count):
        stamp += int(rng.integers(1, 40)) * 1_000_000
        infos = random_calibration(rng) if index in (5, 40) or (
            index > 5 and rng.random() < 0.06) else None
        encoding = str(rng.choice(SUPPORTED_ENCODINGS))
        left = random_compressed(rng, encoding) if rng.random() < 0.95 else None
        right = random_compressed(rng, encoding) if rng.random() < 0.95 else None
        frames.append(FrameSpec(f'frame {index}', stamp, left, right, infos))
    return frames


def _exercised(drops: dict[str, int]) -> None:
    """The generator reached the paths it is meant to."""
    for reason in ('no_partner', 'bad_encoding', 'bad_step', 'short_data', 'empty_image',
                   'no_camera_info', 'size_mismatch', 'encoding_mismatch', 'stale'):
        assert drops.get(reason, 0) > 0, (reason, drops)


# --- the offline processor -----------------------------------------------------------------


def _with_corrupt_records(source: Path, frames: list[FrameSpec], seed: int) -> Counter[str]:
    """The frames plus garbage CDR records on every input topic; returns what was planted."""
    rng = np.random.default_rng(seed)
    planted: Counter[str] = Counter()

    def damage(side: str, raw: bytes) -> bytes:
        if rng.random() >= 0.03:
            return raw
        planted[side] += 1
        cut = int(rng.integers(0, len(raw)))
        return raw[:cut] if rng.random() < 0.5 else raw[:4] + rng.bytes(cut)

    def extra(writer: Any, log_ns: int) -> None:
        if rng.random() < 0.02:
            writer.write_raw(TopicNames().left_info, log_ns, rng.bytes(int(rng.integers(0, 90))))
            planted['info'] += 1

    write_frames_bag(source, frames, damage=damage, extra=extra)
    return planted


@pytest.mark.usefixtures('keep_torch_threads')
@pytest.mark.timeout(300)
def test_offline_processor_fuzz_with_corrupt_records(tmp_path: Path) -> None:
    frames = random_frames(SEED + 1, 3000)
    source = tmp_path / 'fuzz'
    planted = _with_corrupt_records(source, frames, SEED + 2)
    assert planted['left'] > 10 and planted['info'] > 5, planted
    out = tmp_path / 'out'
    summary = process_bag(source, out, pipeline=fake_pipeline())
    lefts = sum(f.left is not None for f in frames)
    rights = sum(f.right is not None for f in frames)
    assert summary.pairs_found == summary.left_images == lefts
    assert summary.right_images == rights
    assert summary.accounted == summary.pairs_found
    assert all(v > 0 for v in summary.right_unpaired.values()), summary.right_unpaired
    # Some garbage still decodes (as a wrong image); every undecodable one is counted.
    assert 0 < summary.skipped['undecodable'] <= planted['left']
    _exercised(summary.skipped)
    assert summary.processed > 200
    assert len(read_topic(out, '/disparity')) == summary.processed


# --- the live node, and the same stream offline --------------------------------------------


@pytest.fixture(scope='module')
def context() -> Iterator[Any]:
    yield from rclpy_context()


@pytest.fixture
def harness(context: Any) -> Iterator[NodeHarness]:
    factory = harness_factory(context)
    yield next(factory)(queue_size=3)
    next(factory, None)  # closes it


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.usefixtures('keep_torch_threads')
@pytest.mark.timeout(600)
def test_node_fuzz_counts_exactly_what_the_offline_processor_counts(
    harness: NodeHarness, tmp_path: Path
) -> None:
    frames = random_frames()
    for frame in frames:
        harness.send(frame)
    summary = harness.summary()
    queued = harness.stereo._sync.queued
    lefts = sum(f.left is not None for f in frames)
    assert summary.left_images == lefts
    assert summary.left_images == summary.published + summary.dropped + queued
    _exercised(summary.drops)
    assert summary.published > 200

    # Still healthy: a good pair after the storm comes out.
    last = max(f.stamp_ns for f in frames) + 10 * NS
    good = ImageSpec.of(np.full((8, 12, 3), 9, np.uint8), 'bgr8')
    harness.send(FrameSpec('after the fuzz', last, good, good, good_infos(12, 8)))
    assert harness.summary().published == summary.published + 1

    # The same stream through a bag and acv-bag process: the same counts, reason by reason
    # (what the node still holds at the end, the processor counts as no_partner).
    source = tmp_path / 'same_stream'
    write_frames_bag(source, frames)
    offline = process_bag(source, tmp_path / 'out', pipeline=fake_pipeline(),
                          queue_size=3)
    expected = Counter(summary.drops)
    expected['no_partner'] += queued
    assert dict(offline.skipped) == dict(expected)
    assert offline.processed == summary.published


@pytest.fixture
def camera_harness(context: Any) -> Iterator[NodeHarness]:
    factory = harness_factory(context)
    yield next(factory)(queue_size=3, image_transport='compressed', rectify=True)
    next(factory, None)  # closes it


@pytest.mark.ros
@pytest.mark.usefixtures('keep_torch_threads')
@pytest.mark.timeout(300)
def test_camera_fuzz_node_and_offline_processor_count_the_same(
    camera_harness: NodeHarness, tmp_path: Path
) -> None:
    frames = random_camera_frames()
    harness = camera_harness
    for frame in frames:
        harness.send(frame)
    summary = harness.summary()
    queued = harness.stereo._sync.queued
    assert summary.left_images == sum(f.left is not None for f in frames)
    assert summary.left_images == summary.published + summary.dropped + queued
    for reason in ('undecodable', 'bad_format', 'bad_encoding', 'bad_calibration',
                   'size_mismatch', 'encoding_mismatch', 'no_camera_info', 'no_partner'):
        assert summary.drops.get(reason, 0) > 0, (reason, summary.drops)
    assert summary.published > 80

    source = tmp_path / 'cameras'
    topics = write_frames_bag(source, frames, rectify=True)
    offline = process_bag(source, tmp_path / 'out', pipeline=fake_pipeline(rectify=True),
                          topics=topics, queue_size=3)
    expected = Counter(summary.drops)
    expected['no_partner'] += queued
    assert dict(offline.skipped) == dict(expected)
    assert offline.processed == summary.published
