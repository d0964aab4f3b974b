"""StereoSynchronizer and LatestPairWorker: pairing, every drop reason, bounded memory."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from test_node_support import plain_image, plain_infos

from acv_ros.sync import LatestPairWorker, StereoSynchronizer

MS = 1_000_000
PIXELS = np.zeros((4, 6), dtype=np.uint8)


def img(ns: int, *, encoding: str = 'mono8', pixels: np.ndarray = PIXELS):
    return plain_image(pixels, encoding, ns)


def ready_sync(**kwargs) -> StereoSynchronizer:
    problems: list[tuple[str, str]] = []
    sync = StereoSynchronizer(on_problem=lambda r, m: problems.append((r, m)), **kwargs)
    left, right = plain_infos(6, 4)
    sync.add_left_info(left)
    sync.add_right_info(right)
    sync.problems = problems  # type: ignore[attr-defined]
    return sync


def test_exact_pairs_in_either_arrival_order() -> None:
    sync = ready_sync()
    assert sync.add_left(img(10 * MS)) is None
    frame = sync.add_right(img(10 * MS))
    assert frame is not None and frame.stamp_ns == 10 * MS
    assert sync.add_right(img(20 * MS)) is None
    frame = sync.add_left(img(20 * MS))
    assert frame is not None and frame.stamp_ns == 20 * MS
    assert frame.left_info is not None and frame.right_info is not None
    assert sync.drops.snapshot() == {}
    assert sync.queued == 0


def test_exact_does_not_pair_different_stamps() -> None:
    sync = ready_sync()
    for i in range(8):
        assert sync.add_left(img(i * 33 * MS)) is None
        assert sync.add_right(img(i * 33 * MS + 1)) is None
    # queue_size 5 per side: the oldest ones were evicted as having no partner.
    assert sync.drops.snapshot() == {'no_partner': 3}
    assert sync.right_drops.snapshot() == {'no_partner': 3}
    assert sync.queued == 5


def test_older_unpaired_images_are_dropped_once_a_newer_pair_forms() -> None:
    sync = ready_sync()
    sync.add_left(img(1 * MS))
    sync.add_left(img(2 * MS))  # its right is lost
    sync.add_right(img(3 * MS))
    assert sync.add_left(img(3 * MS)) is not None
    assert sync.drops.snapshot() == {'no_partner': 2}
    assert sync.queued == 0


def test_approximate_pairs_the_closest_within_tolerance() -> None:
    sync = ready_sync(approximate=True, tolerance_s=0.005)
    sync.add_left(img(100 * MS))
    assert sync.add_right(img(110 * MS)) is None  # 10 ms apart: beyond tolerance
    frame = sync.add_right(img(103 * MS))
    assert frame is not None and frame.stamp_ns == 100 * MS
    assert frame.right.header.stamp.nanosec == 103 * MS
    frame = sync.add_left(img(111 * MS))  # the waiting right image at 110 ms
    assert frame is not None and frame.stamp_ns == 111 * MS
    assert frame.right.header.stamp.nanosec == 110 * MS
    assert sync.drops.total() == 0


def test_approximate_pairs_within_tolerance_in_arrival_order() -> None:
    sync = ready_sync(approximate=True, tolerance_s=0.005)
    frames = []
    for i in range(10):
        t = i * 33 * MS
        frames.append(sync.add_left(img(t)))
        frames.append(sync.add_right(img(t + 2 * MS)))
    stamps = [f.stamp_ns for f in frames if f is not None]
    assert stamps == [i * 33 * MS for i in range(10)]
    assert sync.drops.total() == 0


def test_approximate_zero_tolerance_takes_the_closest() -> None:
    sync = ready_sync(approximate=True, tolerance_s=0.0)
    sync.add_right(img(500 * MS))
    frame = sync.add_left(img(100 * MS))
    assert frame is not None and frame.right.header.stamp.nanosec == 500 * MS


def test_stale_images_are_dropped() -> None:
    sync = ready_sync()
    sync.add_left(img(50 * MS))
    assert sync.add_right(img(50 * MS)) is not None
    assert sync.add_left(img(40 * MS)) is None  # older than the last pair
    assert sync.add_left(img(50 * MS)) is None  # the same stamp again
    assert sync.drops.snapshot() == {'stale': 2}


def test_time_going_backwards_resets_the_synchroniser() -> None:
    sync = ready_sync()
    for i in range(30):
        sync.add_left(img(1000 * MS + i * 100 * MS))
        sync.add_right(img(1000 * MS + i * 100 * MS))
    sync.add_left(img(4000 * MS))  # waits for its partner when the bag loops
    # The bag loops: stamps restart from the beginning and must pair again.
    frame = sync.add_left(img(1000 * MS))
    assert sync.resets == 1
    assert frame is None
    assert sync.add_right(img(1000 * MS)) is not None
    assert sync.drops.snapshot() == {'time_jump': 1}


def test_size_and_encoding_mismatch_and_bad_images() -> None:
    sync = ready_sync()
    sync.add_left(img(1 * MS))
    assert sync.add_right(img(1 * MS, pixels=np.zeros((4, 7), np.uint8))) is None
    sync.add_left(img(2 * MS))
    assert sync.add_right(img(2 * MS, encoding='8UC1')) is None
    sync.add_left(img(3 * MS, encoding='yuv422'))
    assert sync.add_right(img(3 * MS)) is None
    bad_step = img(4 * MS)
    bad_step.step = 3
    sync.add_left(bad_step)
    assert sync.add_right(img(4 * MS)) is None
    assert sync.drops.snapshot() == {
        'size_mismatch': 1, 'encoding_mismatch': 1, 'bad_encoding': 1, 'bad_step': 1
    }
    reasons = [r for r, _ in sync.problems]  # type: ignore[attr-defined]
    assert reasons == ['size_mismatch', 'encoding_mismatch', 'bad_encoding', 'bad_step']
    messages = dict(sync.problems)  # type: ignore[attr-defined]
    assert "left image: unsupported image encoding 'yuv422'" in messages['bad_encoding']
    assert '6x4' in messages['size_mismatch'] and '7x4' in messages['size_mismatch']


def test_no_camera_info_yet_then_late_camera_info() -> None:
    problems: list[tuple[str, str]] = []
    sync = StereoSynchronizer(on_problem=lambda r, m: problems.append((r, m)))
    sync.add_left(img(1 * MS))
    assert sync.add_right(img(1 * MS)) is None  # waits for camera_info
    assert sync.queued == 1 and not problems
    left, right = plain_infos(6, 4)
    assert sync.add_left_info(left) is None  # the right one is still missing
    sync.add_left(img(2 * MS))
    assert sync.add_right(img(2 * MS)) is None  # replaces the waiting pair, which is dropped
    assert problems == [('no_camera_info', 'no right camera_info received yet')]
    frame = sync.add_right_info(right)
    assert frame is not None and frame.stamp_ns == 2 * MS
    assert (frame.left_info, frame.right_info) == (left, right)
    assert sync.queued == 0 and sync.add_right_info(right) is None  # released once only
    sync.add_left(img(3 * MS))
    assert sync.add_right(img(3 * MS)) is not None
    assert sync.drops.snapshot() == {'no_camera_info': 1}


def test_images_taken_before_their_camera_info_are_not_dropped() -> None:
    """An executor may hand over a frame's images before the camera_info sent just before
    (or, as drivers do, just after) them: the first pair waits instead of being lost."""
    sync = StereoSynchronizer()
    left_info, right_info = plain_infos(6, 4)
    sync.add_left(img(1 * MS))
    assert sync.add_right(img(1 * MS)) is None
    assert sync.add_right_info(right_info) is None
    frame = sync.add_left_info(left_info)
    assert frame is not None and frame.stamp_ns == 1 * MS and frame.left.header.stamp.sec == 0
    assert sync.drops.total() == 0


def test_a_pair_still_waiting_for_camera_info_is_counted_at_the_end_and_on_reset() -> None:
    problems: list[tuple[str, str]] = []
    sync = StereoSynchronizer(on_problem=lambda r, m: problems.append((r, m)))
    sync.add_left(img(5_000 * MS))
    sync.add_right(img(5_000 * MS))
    assert sync.drop_held() == 1 and sync.drop_held() == 0
    assert problems == [('no_camera_info', 'no left and right camera_info received yet')]
    sync.add_left(img(6_000 * MS))
    sync.add_right(img(6_000 * MS))
    sync.add_left(img(1 * MS))  # more than reset_threshold_s back: the stream restarted
    assert sync.resets == 1 and sync.queued == 1  # the new left image
    assert sync.drops.snapshot() == {'no_camera_info': 1, 'time_jump': 1}
    assert problems[-1][0] == 'time_jump'


def test_message_without_header_is_counted() -> None:
    sync = ready_sync()
    broken = img(1)
    del broken.header
    assert sync.add_left(broken) is None
    assert sync.drops.snapshot() == {'bad_message': 1}


def test_invalid_constructor_arguments() -> None:
    with pytest.raises(ValueError, match='queue_size'):
        StereoSynchronizer(queue_size=0)
    with pytest.raises(ValueError, match='tolerance'):
        StereoSynchronizer(tolerance_s=-1.0)


def test_every_left_image_is_accounted_for() -> None:
    """inputs = pairs + drops + queued, whatever the arrival pattern."""
    rng = np.random.default_rng(3)
    sync = ready_sync(approximate=True, tolerance_s=0.004, queue_size=3)
    pairs = lefts = 0
    t = 0
    for _ in range(2000):
        t += int(rng.integers(-5, 40)) * MS
        if rng.random() < 0.02:
            t -= 5000 * MS  # bag loop
        if rng.random() < 0.55:
            lefts += 1
            frame = sync.add_left(img(max(t, 0)))
        else:
            frame = sync.add_right(img(max(t + int(rng.integers(-3, 4)) * MS, 0)))
        pairs += frame is not None
    assert lefts == pairs + sync.drops.total() + sync.queued
    assert sync.queued <= 3


# --- LatestPairWorker --------------------------------------------------------------------


def test_worker_processes_the_newest_and_counts_superseded() -> None:
    release = threading.Event()
    done: list[int] = []
    superseded: list[int] = []

    def process(item: int) -> None:
        release.wait(5)
        done.append(item)

    worker: LatestPairWorker[int] = LatestPairWorker(process, on_superseded=superseded.append)
    worker.start()
    worker.submit(0)
    deadline = time.monotonic() + 5
    while worker.in_flight != 1 or not worker._busy:
        assert time.monotonic() < deadline
        time.sleep(0.001)
    for i in range(1, 50):
        worker.submit(i)  # arrives while 0 is processed: only the newest waits
    assert worker.in_flight == 2
    release.set()
    while worker.in_flight:
        assert time.monotonic() < deadline
        time.sleep(0.001)
    assert done == [0, 49]
    assert superseded == list(range(1, 49))
    assert worker.stop(1.0)


def test_worker_survives_exceptions() -> None:
    errors: list[tuple[int, str]] = []
    done: list[int] = []

    def process(item: int) -> None:
        if item == 1:
            raise RuntimeError('boom')
        done.append(item)

    worker: LatestPairWorker[int] = LatestPairWorker(
        process, on_error=lambda item, exc: errors.append((item, str(exc)))
    )
    worker.start()
    for item in (1, 2):
        worker.submit(item)
        deadline = time.monotonic() + 5
        while worker.in_flight:
            assert time.monotonic() < deadline
            time.sleep(0.001)
    assert errors == [(1, 'boom')]
    assert done == [2]
    assert worker.stop(1.0)


def test_worker_stop_drops_the_waiting_item() -> None:
    release = threading.Event()
    superseded: list[int] = []
    worker: LatestPairWorker[int] = LatestPairWorker(
        lambda item: release.wait(5), on_superseded=superseded.append
    )
    worker.start()
    worker.submit(1)
    time.sleep(0.05)
    worker.submit(2)
    assert not worker.stop(0.05)  # item 1 still running
    release.set()
    assert worker.stop(2.0)
    assert superseded == [2]
