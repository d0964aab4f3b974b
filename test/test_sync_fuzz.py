"""Fuzz: thousands of random valid and invalid Image/CameraInfo messages, fixed seed.

Through the conversion, camera, synchroniser and pipeline code no exception escapes other than
the documented FrameError refusals, and every left image is accounted for.
"""

from __future__ import annotations

import array
import math
from types import SimpleNamespace
from typing import Any

import numpy as np
from test_node_support import RampMatcher, header

from acv_ros.camera import StereoCamera
from acv_ros.conversions import SUPPORTED_ENCODINGS, FrameError, image_to_array
from acv_ros.pipeline import StereoPipeline
from acv_ros.sync import StereoFrame, StereoSynchronizer

MESSAGES = 4000
BOGUS_ENCODINGS = ('yuv422', '32FC1', '16UC1', 'bayer_rggb8', '', 'MONO8', 'rgb16', '8UC4')
BYTES_PER_PIXEL = {'mono8': 1, '8UC1': 1, 'mono16': 2, 'rgb8': 3, 'bgr8': 3, '8UC3': 3,
                   'rgba8': 4, 'bgra8': 4}


def random_image(
    rng: np.random.Generator, stamp: int, layout: tuple[str, int, int] | None = None
) -> Any:
    """A random image message; with ``layout`` ``(encoding, height, width)``, mostly valid."""
    if layout is None or rng.random() < 0.2:
        encoding = str(rng.choice(SUPPORTED_ENCODINGS if rng.random() < 0.8 else BOGUS_ENCODINGS))
        height = int(rng.choice([0, 1, 3, 8, 8, 8, 9]))
        width = int(rng.choice([0, 2, 12, 12, 12, 13]))
    else:
        encoding, height, width = layout
    bpp = BYTES_PER_PIXEL.get(encoding, 1)
    valid = layout is not None and rng.random() < 0.8
    step = width * bpp + (0 if valid else int(rng.choice([0, 3, -1, -width * bpp - 1])))
    size = max(step, 0) * height + (0 if valid else int(rng.choice([0, -1, 5, -10_000])))
    raw = rng.integers(0, 256, size=max(size, 0), dtype=np.uint8)
    data: Any = {
        0: raw, 1: raw.tobytes(), 2: array.array('B', raw.tobytes()), 3: list(raw.tobytes()),
        4: memoryview(raw.tobytes()), 5: None, 6: 'text',
    }[int(rng.choice(7, p=[0.3, 0.2, 0.3, 0.05, 0.1, 0.025, 0.025]))]
    msg = SimpleNamespace(
        header=header(stamp), height=height, width=width, encoding=encoding,
        is_bigendian=int(rng.integers(0, 2)), step=step, data=data,
    )
    if rng.random() < 0.01:
        del msg.header
    if rng.random() < 0.01:
        msg.height = 'tall'
    return msg


def random_info(rng: np.random.Generator, right: bool) -> Any:
    fx = float(rng.choice([100.0, 100.0, 0.0, -5.0, math.nan, math.inf]))
    tx = float(rng.choice([-54.0, -54.0, 0.0, 54.0, math.nan])) if right else float(
        rng.choice([0.0, 0.0, 3.0])
    )
    p = [fx, 0.0, float(rng.uniform(0, 12)), tx, 0.0, fx, 4.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    if rng.random() < 0.05:
        p = p[: int(rng.integers(0, 12))]
    return SimpleNamespace(
        header=header(0), width=int(rng.choice([0, 12, 13])), height=int(rng.choice([0, 8])),
        p=np.array(p),
    )


class TinyMatcher(RampMatcher):
    """RampMatcher without the shape assertion: the pipeline must check shapes itself."""


def test_fuzz_conversion_sync_and_pipeline() -> None:
    rng = np.random.default_rng(20240601)
    sync = StereoSynchronizer(
        approximate=bool(rng.integers(0, 2)), tolerance_s=0.002, queue_size=3
    )
    pipeline = StereoPipeline(TinyMatcher(), on_warning=lambda key, message: None)
    lefts = pairs = processed = refused = 0

    def handle(frame: StereoFrame | None) -> None:
        nonlocal pairs, processed
        if frame is None:
            return
        pairs += 1
        StereoCamera.from_camera_info(frame.left_info, frame.right_info, image_size=(12, 8))
        try:
            result = pipeline.process(frame.left, frame.right, frame.left_info, frame.right_info)
        except FrameError as exc:
            assert exc.reason
            return
        processed += 1
        assert np.isfinite(result.disparity).all()
        assert np.all(result.disparity[~result.valid] < result.min_disparity)
        if result.camera.usable_for_depth:
            assert not np.isnan(result.depth[result.valid & (result.disparity > 0)]).any()
        else:
            assert np.isnan(result.depth).all()

    stamp = 10_000_000_000
    for _ in range(MESSAGES // 2):
        stamp += int(rng.integers(-2, 40)) * 1_000_000
        if rng.random() < 0.01:
            stamp -= 5_000_000_000  # a bag on loop
        stamp = max(stamp, 0)
        if rng.random() < 0.05:
            handle(sync.add_left_info(random_info(rng, right=False)))
        if rng.random() < 0.05:
            handle(sync.add_right_info(random_info(rng, right=True)))
        layout = (str(rng.choice(SUPPORTED_ENCODINGS)), 8, 12)
        messages = []
        for is_left in (True, False):
            if rng.random() < 0.1:
                continue  # a lost message
            jitter = int(rng.choice([0, 0, 0, 0, 1_000_000, -3_000_000]))
            messages.append((is_left, random_image(rng, stamp + jitter, layout)))
        if rng.random() < 0.5:
            messages.reverse()
        for is_left, msg in messages:
            try:
                image_to_array(msg)
            except FrameError:
                refused += 1
            if is_left:
                lefts += 1
            handle(sync.add_left(msg) if is_left else sync.add_right(msg))
    assert lefts == pairs + sync.drops.total() + sync.queued
    # The generator exercised the paths it is meant to.
    assert processed > 200 and refused > 300 and sync.resets > 5, (processed, refused)
    drops = sync.drops.snapshot()
    for reason in ('no_partner', 'bad_encoding', 'bad_step', 'short_data', 'empty_image',
                   'no_camera_info', 'size_mismatch'):
        assert drops.get(reason, 0) > 0, (reason, drops)
