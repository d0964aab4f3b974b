"""Pure-Python stereo synchronisation and the latest-pair-wins worker.

:class:`StereoSynchronizer` pairs left and right images by their header stamps, exactly
(the default, like ``message_filters.ExactTime``) or approximately within a tolerance, and
attaches the newest camera_info of each side; a pair completed before the first camera_info
of a side has arrived waits for it (only the newest such pair waits, an older one is dropped as
``'no_camera_info'``), and the camera_info call that completes it returns it. Every left image
that does not become a
:class:`StereoFrame` is counted in a :class:`DropCounter` under its reason; right images
that find no partner are counted separately. A stamp that jumps back by more than
``reset_threshold_s`` (a bag played on loop, a restarted player) resets the queues, and so
does a run of ``stale_reset_frames`` images in a row on one side that are all older than
what that side last paired (a loop or restart shorter than ``reset_threshold_s``, which
would otherwise be refused as stale for ever).

:class:`LatestPairWorker` runs the slow work on its own thread: the producer only stores the
newest item, an item still waiting when a newer one arrives is dropped as ``'superseded'``,
so memory is bounded (one waiting, one in progress) at any input rate.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from acv_ros.conversions import ConversionError, ImageLayout, check_input, stamp_to_ns

__all__ = [
    'DROP_REASONS',
    'DropCounter',
    'LatestPairWorker',
    'StereoFrame',
    'StereoSynchronizer',
]

# Reasons a stereo frame (counted per left image) is dropped, in the order diagnostics list
# them. The conversion checks add their own codes (see ConversionError).
DROP_REASONS: tuple[str, ...] = (
    'no_partner',
    'size_mismatch',
    'encoding_mismatch',
    'no_camera_info',
    'stale',
    'time_jump',
    'bad_encoding',
    'bad_step',
    'short_data',
    'empty_image',
    'bad_message',
    'bad_format',
    'undecodable',
    'bad_calibration',
    'superseded',
    'bad_input',
    'inference_error',
    'shutdown',
)

_NS_PER_S = 1_000_000_000


class DropCounter:
    """Thread-safe counts of dropped frames by reason."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()

    def add(self, reason: str, count: int = 1) -> None:
        if count <= 0:
            return
        with self._lock:
            self._counts[reason] += count

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())


@dataclass(frozen=True)
class StereoFrame:
    """A synchronised stereo pair with the camera_info of each side.

    ``stamp_ns`` is the left header stamp; ``received_ns`` is the :func:`time.monotonic_ns`
    time at which the pair was completed (for latency inside the process).
    """

    left: Any
    right: Any
    left_info: Any
    right_info: Any
    stamp_ns: int
    received_ns: int


@dataclass
class _Side:
    queue: OrderedDict[int, Any] = field(default_factory=OrderedDict)
    newest_ns: int | None = None
    last_paired_ns: int | None = None
    info: Any = None
    older_run: int = 0


class StereoSynchronizer:
    """Pairs left and right images by stamp; not thread-safe (call it from one thread).

    ``tolerance_s`` only applies with ``approximate=True``; 0 there means "the closest
    queued partner, however far". ``queue_size`` images wait per side for a partner.
    ``stale_reset_frames`` images in a row older than the last pair of their side mean the
    stream started again: the synchroniser resets and pairs from there.
    """

    def __init__(
        self,
        *,
        approximate: bool = False,
        tolerance_s: float = 0.0,
        queue_size: int = 5,
        drops: DropCounter | None = None,
        right_drops: DropCounter | None = None,
        reset_threshold_s: float = 1.0,
        stale_reset_frames: int = 5,
        clock: Callable[[], int] = time.monotonic_ns,
        on_problem: Callable[[str, str], None] | None = None,
    ) -> None:
        if queue_size < 1:
            raise ValueError(f'queue_size must be at least 1, got {queue_size}')
        if tolerance_s < 0.0:
            raise ValueError(f'tolerance_s must be >= 0, got {tolerance_s}')
        if stale_reset_frames < 1:
            raise ValueError(f'stale_reset_frames must be at least 1, got {stale_reset_frames}')
        self.approximate = approximate
        self.tolerance_ns = round(tolerance_s * _NS_PER_S)
        self.queue_size = queue_size
        self.drops = drops if drops is not None else DropCounter()
        self.right_drops = right_drops if right_drops is not None else DropCounter()
        self.reset_threshold_ns = round(reset_threshold_s * _NS_PER_S)
        self.stale_reset_frames = stale_reset_frames
        self.resets = 0
        self._clock = clock
        self._on_problem = on_problem
        self._left = _Side()
        self._right = _Side()
        # The newest pair that found no camera_info yet: (left, right, left stamp).
        self._held: tuple[Any, Any, int] | None = None

    # camera_info: the newest of each side is used for every pair (calibrations are static,
    # and drivers and bag tools often stamp camera_info differently from the images).
    def add_left_info(self, msg: Any) -> StereoFrame | None:
        """Set the left camera_info; returns the pair that waited for it, if now complete."""
        self._left.info = msg
        return self._release_held()

    def add_right_info(self, msg: Any) -> StereoFrame | None:
        """Set the right camera_info; returns the pair that waited for it, if now complete."""
        self._right.info = msg
        return self._release_held()

    @property
    def queued(self) -> int:
        """Left images waiting for a partner, or (at most one pair) for camera_info."""
        return len(self._left.queue) + int(self._held is not None)

    def drop_held(self, reason: str = 'no_camera_info') -> int:
        """Drop the pair waiting for camera_info (at the end, or on a reset); 1 if there was one.

        It is reported like any dropped pair (counted, and passed to ``on_problem``).
        """
        if self._held is None:
            return 0
        self._held = None
        if reason == 'no_camera_info':
            self._report(self._no_info_problem())
        else:
            self._report((reason, 'a pair waiting for camera_info was dropped by a reset'))
        return 1

    def add_left(self, msg: Any) -> StereoFrame | None:
        """Add a left image; returns the completed frame, if this image completed one."""
        return self._add(msg, is_left=True)

    def add_right(self, msg: Any) -> StereoFrame | None:
        """Add a right image; returns the completed frame, if this image completed one."""
        return self._add(msg, is_left=False)

    def reset(self) -> None:
        """Forget every queued image (counted as ``'time_jump'``) and the stamp history."""
        self.drops.add('time_jump', len(self._left.queue))
        self.right_drops.add('time_jump', len(self._right.queue))
        self.drop_held('time_jump')
        for side in (self._left, self._right):
            side.queue.clear()
            side.newest_ns = None
            side.last_paired_ns = None
            side.older_run = 0
        self.resets += 1

    def _drop(self, is_left: bool, reason: str, count: int = 1) -> None:
        (self.drops if is_left else self.right_drops).add(reason, count)

    def _add(self, msg: Any, *, is_left: bool) -> StereoFrame | None:
        try:
            stamp = stamp_to_ns(msg.header.stamp)
        except (AttributeError, TypeError, ValueError):
            self._drop(is_left, 'bad_message')
            return None
        own, other = (self._left, self._right) if is_left else (self._right, self._left)
        if own.newest_ns is not None and stamp < own.newest_ns - self.reset_threshold_ns:
            self.reset()
        if own.last_paired_ns is not None and stamp < own.last_paired_ns:
            own.older_run += 1
            if own.older_run >= self.stale_reset_frames:
                self.reset()  # the stream started again, less than reset_threshold_s back
        elif own.last_paired_ns is not None and stamp > own.last_paired_ns:
            own.older_run = 0
        if own.last_paired_ns is not None and stamp <= own.last_paired_ns:
            self._drop(is_left, 'stale')
            return None
        own.newest_ns = stamp if own.newest_ns is None else max(own.newest_ns, stamp)

        partner_stamp = self._find_partner(stamp, other)
        if partner_stamp is None:
            if stamp in own.queue:
                del own.queue[stamp]
                self._drop(is_left, 'stale')
            own.queue[stamp] = msg
            _sort_tail(own.queue)
            while len(own.queue) > self.queue_size:
                own.queue.popitem(last=False)
                self._drop(is_left, 'no_partner')
            return None

        partner = other.queue.pop(partner_stamp)
        # Whatever is older than the pair on either side can no longer be paired.
        self._drop_older(own, stamp, is_left)
        self._drop_older(other, partner_stamp, not is_left)
        own.last_paired_ns = stamp
        other.last_paired_ns = partner_stamp
        left, right = (msg, partner) if is_left else (partner, msg)
        left_stamp = stamp if is_left else partner_stamp
        return self._complete(left, right, left_stamp)

    def _find_partner(self, stamp: int, other: _Side) -> int | None:
        if not self.approximate:
            return stamp if stamp in other.queue else None
        best: int | None = None
        for candidate in other.queue:
            gap = abs(candidate - stamp)
            if self.tolerance_ns and gap > self.tolerance_ns:
                continue
            if best is None or gap < abs(best - stamp):
                best = candidate
        return best

    def _drop_older(self, side: _Side, stamp: int, is_left: bool) -> None:
        older = [s for s in side.queue if s < stamp]
        for s in older:
            del side.queue[s]
        self._drop(is_left, 'no_partner', len(older))

    def _complete(self, left: Any, right: Any, stamp: int) -> StereoFrame | None:
        problem = _pair_problem(left, right)
        if problem is not None:
            self._report(problem)
            return None
        if self._left.info is None or self._right.info is None:
            # Drivers publish camera_info just after the image, and an executor may take the
            # images first: the newest pair waits for it, an older waiting pair is dropped.
            if self._held is not None:
                self._report(self._no_info_problem())
            self._held = (left, right, stamp)
            return None
        return self._frame(left, right, stamp)

    def _release_held(self) -> StereoFrame | None:
        if self._held is None or self._left.info is None or self._right.info is None:
            return None
        left, right, stamp = self._held
        self._held = None
        return self._frame(left, right, stamp)

    def _no_info_problem(self) -> tuple[str, str]:
        missing = ' and '.join(
            side
            for side, info in (('left', self._left.info), ('right', self._right.info))
            if info is None
        )
        return ('no_camera_info', f'no {missing} camera_info received yet')

    def _report(self, problem: tuple[str, str]) -> None:
        self.drops.add(problem[0])
        if self._on_problem is not None:
            self._on_problem(*problem)

    def _frame(self, left: Any, right: Any, stamp: int) -> StereoFrame:
        return StereoFrame(
            left=left,
            right=right,
            left_info=self._left.info,
            right_info=self._right.info,
            stamp_ns=stamp,
            received_ns=self._clock(),
        )


def _pair_problem(left: Any, right: Any) -> tuple[str, str] | None:
    """``(reason, message)`` for a pair whose images cannot be matched together, or None.

    Compressed images are checked as far as their ``format`` goes; their size and decoded
    encoding are compared by the pipeline once decoded.
    """
    layouts = []
    for side, msg in (('left', left), ('right', right)):
        try:
            layouts.append(check_input(msg))
        except ConversionError as exc:
            return exc.reason, f'{side} image: {exc}'
    left_layout, right_layout = layouts
    if not (isinstance(left_layout, ImageLayout) and isinstance(right_layout, ImageLayout)):
        return None
    if (left_layout.width, left_layout.height) != (right_layout.width, right_layout.height):
        return 'size_mismatch', (
            f'left image is {left_layout.width}x{left_layout.height}, '
            f'right is {right_layout.width}x{right_layout.height}'
        )
    if left_layout.encoding != right_layout.encoding:
        return 'encoding_mismatch', (
            f'left image is {left_layout.encoding}, right is {right_layout.encoding}'
        )
    return None


def _sort_tail(queue: OrderedDict[int, Any]) -> None:
    """Keep the queue in stamp order after appending (out-of-order arrivals are rare)."""
    keys = list(queue)
    if len(keys) >= 2 and keys[-1] < keys[-2]:
        items = sorted(queue.items())
        queue.clear()
        queue.update(items)


T = TypeVar('T')


class LatestPairWorker(Generic[T]):
    """A thread that processes the newest submitted item; older waiting items are dropped.

    ``process`` runs on the worker thread; exceptions from it go to ``on_error`` and never end
    the thread. ``on_superseded`` is called (on the submitting thread) for an item replaced
    before it was started.
    """

    def __init__(
        self,
        process: Callable[[T], None],
        *,
        on_superseded: Callable[[T], None] | None = None,
        on_error: Callable[[T, BaseException], None] | None = None,
        name: str = 'acv-stereo-worker',
    ) -> None:
        self._process = process
        self._on_superseded = on_superseded
        self._on_error = on_error
        self._condition = threading.Condition()
        self._pending: T | None = None
        self._busy = False
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> None:
        self._thread.start()

    @property
    def in_flight(self) -> int:
        """Items waiting or being processed (0, 1 or 2)."""
        with self._condition:
            return int(self._pending is not None) + int(self._busy)

    def submit(self, item: T) -> None:
        with self._condition:
            replaced = self._pending
            self._pending = item
            self._condition.notify()
        if replaced is not None and self._on_superseded is not None:
            self._on_superseded(replaced)

    def stop(self, timeout: float | None = None) -> bool:
        """Stop after the item in progress; returns False if the thread is still running."""
        with self._condition:
            self._stopping = True
            dropped = self._pending
            self._pending = None
            self._condition.notify_all()
        if dropped is not None and self._on_superseded is not None:
            self._on_superseded(dropped)
        if self._thread.is_alive():
            self._thread.join(timeout)
        return not self._thread.is_alive()

    @property
    def stopping(self) -> bool:
        return self._stopping

    def _run(self) -> None:
        while True:
            with self._condition:
                while self._pending is None and not self._stopping:
                    self._condition.wait()
                item = self._pending
                if self._stopping or item is None:
                    return
                self._pending = None
                self._busy = True
            try:
                self._process(item)
            except BaseException as exc:  # reported; the worker keeps going
                if self._on_error is not None:
                    self._on_error(item, exc)
            finally:
                with self._condition:
                    self._busy = False
