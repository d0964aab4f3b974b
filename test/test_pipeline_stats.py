"""Diagnostics building blocks: per-key throttling, timing windows, counters and summaries."""

from __future__ import annotations

import math

from acv_ros.diagnostics import KeyedThrottle, PipelineStats, TimingWindow


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_keyed_throttle_is_per_key_and_counts_what_it_suppressed() -> None:
    clock = FakeClock()
    throttle = KeyedThrottle(5.0, clock=clock)
    assert throttle.allow('bad_encoding:yuv422') == (True, 0)
    assert throttle.allow('bad_encoding:yuv422') == (False, 0)
    assert throttle.allow('bad_encoding:bayer') == (True, 0)  # another key is not silenced
    clock.now = 4.9
    assert throttle.allow('bad_encoding:yuv422') == (False, 0)
    clock.now = 5.0
    assert throttle.allow('bad_encoding:yuv422') == (True, 2)


def test_keyed_throttle_memory_is_bounded() -> None:
    throttle = KeyedThrottle(5.0, clock=FakeClock(), max_keys=8)
    for i in range(1000):
        assert throttle.allow(f'key{i}')[0]
    assert len(throttle._last) == 8
    assert throttle.allow('key999') == (False, 0)


def test_timing_window() -> None:
    window = TimingWindow(size=3)
    assert all(math.isnan(v) for v in window.stats())
    for value in (1.0, 2.0, 9.0, 4.0):
        window.add(value)
    assert window.stats() == (4.0, 5.0, 9.0)


def test_stats_summary_and_key_values() -> None:
    stats = PipelineStats()
    for _ in range(4):
        stats.count_left()
        stats.count_right()
    stats.count_pair()
    stats.count_published(processing_ms=12.0, latency_ms=30.0)
    stats.count_published(processing_ms=14.0, latency_ms=math.nan)  # not a real stamp
    stats.drops.add('superseded', 2)
    stats.right_drops.add('no_partner')
    stats.inference_ms.add(10.0)
    summary = stats.summary(in_progress=1)
    assert (summary.left_images, summary.right_images, summary.pairs, summary.published) == (
        4, 4, 1, 2
    )
    assert summary.dropped == 2
    assert summary.latency_ms == (30.0, 30.0, 30.0)
    assert summary.input_rate_hz > 0.0
    values = dict(summary.key_values())
    assert values['drops.superseded'] == '2'
    assert values['drops.no_partner'] == '0'  # every reason is listed, even at zero
    assert values['right_drops.no_partner'] == '1'
    assert values['in_progress'] == '1'
    assert values['inference_ms.last'] == '10.000'
    assert values['processing_ms.max'] == '14.000'
