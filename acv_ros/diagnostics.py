"""Counters, timing statistics and per-key log throttling for the stereo pipeline.

Pure Python (no rclpy): the node turns :meth:`PipelineStats.summary` into a
``diagnostic_msgs/DiagnosticArray``, the bag processor prints it.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from acv_ros.sync import DROP_REASONS, DropCounter

__all__ = ['KeyedThrottle', 'PipelineStats', 'StatsSummary', 'TimingWindow']


class KeyedThrottle:
    """Lets a message through at most once per ``period_s`` for each key.

    Unlike rclpy's ``throttle_duration_sec`` (one budget per call site), different keys (a
    bad encoding name, a camera_info check) do not silence each other. At most ``max_keys``
    are remembered (the stalest is forgotten), so arbitrary keys cannot grow memory.
    """

    def __init__(
        self,
        period_s: float = 5.0,
        *,
        clock: Callable[[], float] = time.monotonic,
        max_keys: int = 256,
    ) -> None:
        self.period_s = period_s
        self.max_keys = max_keys
        self._clock = clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def allow(self, key: str) -> tuple[bool, int]:
        """Whether to log ``key`` now, and how many were suppressed since it last was."""
        now = self._clock()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self.period_s:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return False, 0
            self._last.pop(key, None)
            self._last[key] = now  # insertion order = order of last report
            while len(self._last) > self.max_keys:
                stalest = next(iter(self._last))
                del self._last[stalest]
                self._suppressed.pop(stalest, None)
            return True, self._suppressed.pop(key, 0)


class TimingWindow:
    """The last ``size`` durations (ms): mean, max and last value."""

    def __init__(self, size: int = 100) -> None:
        self._values: deque[float] = deque(maxlen=size)
        self._lock = threading.Lock()

    def add(self, value_ms: float) -> None:
        with self._lock:
            self._values.append(value_ms)

    def stats(self) -> tuple[float, float, float]:
        """``(last, mean, max)``; NaN when empty."""
        with self._lock:
            if not self._values:
                return math.nan, math.nan, math.nan
            values = list(self._values)
        return values[-1], sum(values) / len(values), max(values)


@dataclass(frozen=True)
class StatsSummary:
    """A consistent snapshot of the counters (frames are counted per left image)."""

    left_images: int
    right_images: int
    pairs: int
    published: int
    in_progress: int
    drops: dict[str, int]
    right_drops: dict[str, int]
    input_rate_hz: float
    output_rate_hz: float
    inference_ms: tuple[float, float, float]
    latency_ms: tuple[float, float, float]
    processing_ms: tuple[float, float, float]

    @property
    def dropped(self) -> int:
        return sum(self.drops.values())

    def key_values(self) -> list[tuple[str, str]]:
        """Flat ``(key, value)`` strings for ``diagnostic_msgs/KeyValue``."""
        pairs: list[tuple[str, str]] = [
            ('input_rate_hz', _fmt(self.input_rate_hz)),
            ('output_rate_hz', _fmt(self.output_rate_hz)),
            ('left_images', str(self.left_images)),
            ('right_images', str(self.right_images)),
            ('pairs', str(self.pairs)),
            ('published', str(self.published)),
            ('in_progress', str(self.in_progress)),
            ('dropped', str(self.dropped)),
        ]
        reasons = list(DROP_REASONS) + sorted(set(self.drops) - set(DROP_REASONS))
        pairs += [(f'drops.{reason}', str(self.drops.get(reason, 0))) for reason in reasons]
        pairs += [
            (f'right_drops.{reason}', str(count))
            for reason, count in sorted(self.right_drops.items())
        ]
        for name, (last, mean, peak) in (
            ('inference_ms', self.inference_ms),
            ('latency_ms', self.latency_ms),
            ('processing_ms', self.processing_ms),
        ):
            pairs += [(f'{name}.last', _fmt(last)), (f'{name}.mean', _fmt(mean)),
                      (f'{name}.max', _fmt(peak))]
        return pairs


class PipelineStats:
    """Thread-safe counters shared by the subscription callbacks and the worker thread.

    ``drops`` and ``right_drops`` are the counters the synchroniser and worker write to.
    """

    def __init__(self, *, rate_window_s: float = 5.0) -> None:
        self.drops = DropCounter()
        self.right_drops = DropCounter()
        self.inference_ms = TimingWindow()
        self.latency_ms = TimingWindow()
        self.processing_ms = TimingWindow()
        self._rate_window_s = rate_window_s
        self._lock = threading.Lock()
        self._left = 0
        self._right = 0
        self._pairs = 0
        self._published = 0
        self._left_times: deque[float] = deque()
        self._published_times: deque[float] = deque()

    def count_left(self) -> None:
        now = time.monotonic()
        with self._lock:
            self._left += 1
            _push(self._left_times, now, self._rate_window_s)

    def count_right(self) -> None:
        with self._lock:
            self._right += 1

    def count_pair(self) -> None:
        with self._lock:
            self._pairs += 1

    def count_published(self, *, processing_ms: float, latency_ms: float) -> None:
        now = time.monotonic()
        with self._lock:
            self._published += 1
            _push(self._published_times, now, self._rate_window_s)
        self.processing_ms.add(processing_ms)
        if math.isfinite(latency_ms):
            self.latency_ms.add(latency_ms)

    def summary(self, *, in_progress: int = 0) -> StatsSummary:
        now = time.monotonic()
        with self._lock:
            input_rate = _rate(self._left_times, now, self._rate_window_s)
            output_rate = _rate(self._published_times, now, self._rate_window_s)
            counts = (self._left, self._right, self._pairs, self._published)
        return StatsSummary(
            left_images=counts[0],
            right_images=counts[1],
            pairs=counts[2],
            published=counts[3],
            in_progress=in_progress,
            drops=self.drops.snapshot(),
            right_drops=self.right_drops.snapshot(),
            input_rate_hz=input_rate,
            output_rate_hz=output_rate,
            inference_ms=self.inference_ms.stats(),
            latency_ms=self.latency_ms.stats(),
            processing_ms=self.processing_ms.stats(),
        )


def _push(times: deque[float], now: float, window_s: float) -> None:
    times.append(now)
    while times and now - times[0] > window_s:
        times.popleft()


def _rate(times: deque[float], now: float, window_s: float) -> float:
    while times and now - times[0] > window_s:
        times.popleft()
    if len(times) < 2:
        return 0.0
    return (len(times) - 1) / max(times[-1] - times[0], 1e-9)


def _fmt(value: float) -> str:
    return 'nan' if math.isnan(value) else f'{value:.3f}'
