"""``acv-bag bench``: ``acv-stereo bench`` plus the ROS side, ``--node``, ``--dds`` and ``--bag``.

The command takes every option of ``acv-stereo bench`` (:mod:`acv_core.cli.bench`) and reports
the same figures, with ``node`` and ``bag`` sections added; without ``--node`` or ``--bag`` it
runs both. Each measures the code around one :class:`~acv_core.inference.session.StereoMatcher`
against pure
inference (``matcher.match`` on the same NumPy pair), interleaved frame by frame so that
both see the same machine load:

- :func:`node_benchmark`: per frame, the synchroniser, :class:`~acv_ros.pipeline.
  StereoPipeline` (message to array conversion, inference, masks and depth) and the three
  output messages, exactly as ``stereo_node``'s worker runs them, minus DDS; with
  ``dds=True`` also ``stereo_node`` itself in this process over real DDS (localhost only):
  from publishing a pair to receiving its disparity.
- :func:`bag_benchmark`: ``acv-bag process``'s :func:`~acv_ros.bag.process.process_bag` on a
  synthetic bag (reading, synchronising, processing, writing), in pairs per second.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from acv_core.cli import bench as bench_cli
from acv_core.errors import AcvError, InputError
from acv_core.evaluation.bench import build_setup, format_report, run_benchmark, timed_ms
from acv_ros.bag.io import default_typestore
from acv_ros.bag.process import process_bag
from acv_ros.bag.sample import (
    LEFT_FRAME,
    RIGHT_FRAME,
    SampleCamera,
    camera_info_message,
    image_message,
    write_sample,
)
from acv_ros.params import defaults
from acv_ros.pipeline import (
    build_pipeline,
    confidence_message,
    depth_message,
    disparity_message,
)
from acv_ros.sync import StereoSynchronizer

__all__ = ['bag_benchmark', 'configure_parser', 'format_ros_report', 'node_benchmark', 'run']

_FIRST_STAMP_NS = 1_700_000_000 * 1_000_000_000
_PERIOD_NS = 100_000_000
_DDS_TIMEOUT_S = 120.0
_DISCOVERY_TIMEOUT_S = 30.0
#: Longest wait of one executor turn (stereo_node's main() waits 0.1 s).
_SPIN_TIMEOUT_S = 0.1
_NS_PER_S = 1_000_000_000


class BenchmarkError(AcvError):
    """The pipeline did not produce what the benchmark waited for."""


def _values(matcher: Any, max_disparity_px: int) -> dict[str, Any]:
    values = defaults()
    values.update(max_disparity=max_disparity_px, precision=matcher.precision)
    return values


def _sample_messages(left: np.ndarray, right: np.ndarray, stamp_ns: int) -> dict[str, Any]:
    """rosbags messages of one frame: rgb8 images and the sample calibration."""
    typestore = default_typestore()
    height, width = left.shape[:2]
    camera = SampleCamera.for_size(width, height)
    return {
        'left': image_message(typestore, left, 'rgb8', stamp_ns, LEFT_FRAME),
        'right': image_message(typestore, right, 'rgb8', stamp_ns, RIGHT_FRAME),
        'left_info': camera_info_message(typestore, camera, 'left', stamp_ns),
        'right_info': camera_info_message(typestore, camera, 'right', stamp_ns),
    }


def _rclpy_header(stamp_ns: int, frame_id: str) -> Any:
    from builtin_interfaces.msg import Time
    from std_msgs.msg import Header

    sec, nanosec = divmod(int(stamp_ns), _NS_PER_S)
    return Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=frame_id)


def _stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * _NS_PER_S + int(header.stamp.nanosec)


def node_benchmark(
    matcher: Any,
    left: np.ndarray,
    right: np.ndarray,
    *,
    runs: int,
    warmup: int,
    max_disparity_px: int,
    dds: bool = False,
) -> dict[str, Any]:
    """Median per-frame times (ms) of the node's work around ``matcher``, and the ratio."""
    pipeline = build_pipeline(_values(matcher, max_disparity_px), matcher=matcher)
    sync = StereoSynchronizer()
    parts: dict[str, list[float]] = {
        key: [] for key in ('pure_inference_ms', 'sync_ms', 'pipeline_ms', 'inference_ms',
                            'messages_ms', 'end_to_end_ms')
    }
    for index in range(warmup + runs):
        messages = _sample_messages(left, right, _FIRST_STAMP_NS + index * _PERIOD_NS)
        pure = timed_ms(lambda: matcher.match(left, right, max_disparity_px=max_disparity_px))
        start = time.perf_counter()
        sync.add_left_info(messages['left_info'])
        sync.add_right_info(messages['right_info'])
        sync.add_left(messages['left'])
        frame = sync.add_right(messages['right'])
        synced = time.perf_counter()
        if frame is None:
            raise BenchmarkError(f'the synchroniser paired nothing: {sync.drops.snapshot()}')
        result = pipeline.process(frame.left, frame.right, frame.left_info, frame.right_info)
        processed = time.perf_counter()
        header = _rclpy_header(frame.stamp_ns, str(frame.left.header.frame_id))
        disparity_message(result, header)
        depth_message(result, header)
        confidence_message(result, header)
        done = time.perf_counter()
        if index < warmup:
            continue
        parts['pure_inference_ms'].append(pure)
        parts['sync_ms'].append((synced - start) * 1e3)
        parts['pipeline_ms'].append((processed - synced) * 1e3)
        parts['inference_ms'].append(result.inference_ms)
        parts['messages_ms'].append((done - processed) * 1e3)
        parts['end_to_end_ms'].append((done - start) * 1e3)
    report: dict[str, Any] = {key: statistics.median(v) for key, v in parts.items()}
    report['conversion_and_depth_ms'] = report['pipeline_ms'] - report['inference_ms']
    report['ratio'] = report['end_to_end_ms'] / report['pure_inference_ms']
    if dds:
        report.update(_dds_benchmark(matcher, left, right, runs=runs, warmup=warmup,
                                     max_disparity_px=max_disparity_px))
    return report


@dataclass
class _DdsRig:
    """``stereo_node`` and a driver node (publishers in, disparity subscriber) in one context."""

    context: Any
    executor: Any
    stereo: Any
    driver: Any
    publishers: dict[str, Any]
    received: dict[int, float]

    def spin_until(self, done: Callable[[], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not done():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=_SPIN_TIMEOUT_S)
        return True

    def close(self) -> None:
        self.stereo.stop(10.0)
        self.executor.shutdown()
        self.stereo.destroy_node()
        self.driver.destroy_node()


def _dds_rig(matcher: Any, max_disparity_px: int) -> _DdsRig:
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, Image
    from stereo_msgs.msg import DisparityImage

    from acv_ros.node import StereoNode

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=100 + os.getpid() % 100)
    namespace = f'/acv_bench_{os.getpid()}'
    stereo = StereoNode(
        'stereo_node', matcher=matcher, context=context, namespace=namespace,
        parameter_overrides=[Parameter('max_disparity', value=max_disparity_px)],
    )
    driver = rclpy.create_node('acv_bench_driver', namespace=namespace, context=context)
    publishers = {
        name: driver.create_publisher(kind, topic, qos_profile_sensor_data)
        for name, kind, topic in (
            ('left', Image, 'left/image_rect'),
            ('right', Image, 'right/image_rect'),
            ('left_info', CameraInfo, 'left/camera_info'),
            ('right_info', CameraInfo, 'right/camera_info'),
        )
    }
    received: dict[int, float] = {}

    def on_disparity(msg: Any) -> None:
        received[_stamp_ns(msg.header)] = time.perf_counter()

    driver.create_subscription(DisparityImage, 'disparity', on_disparity, 1)
    # As stereo_node's main(): one executor thread; inference runs in the node's worker.
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(stereo)
    executor.add_node(driver)
    return _DdsRig(context, executor, stereo, driver, publishers, received)


def _rclpy_image(pixels: np.ndarray, stamp_ns: int, frame_id: str) -> Any:
    from sensor_msgs.msg import Image

    msg = Image()
    msg.header = _rclpy_header(stamp_ns, frame_id)
    msg.height, msg.width = int(pixels.shape[0]), int(pixels.shape[1])
    msg.encoding = 'rgb8'
    msg.is_bigendian = 0
    msg.step = int(pixels.shape[1] * 3)
    msg.data = pixels.tobytes()
    return msg


def _rclpy_camera_info(camera: SampleCamera, side: str, stamp_ns: int) -> Any:
    from sensor_msgs.msg import CameraInfo

    p = camera.projection(side)
    msg = CameraInfo()
    msg.header = _rclpy_header(stamp_ns, LEFT_FRAME if side == 'left' else RIGHT_FRAME)
    msg.height, msg.width = int(camera.height), int(camera.width)
    msg.distortion_model = 'plumb_bob'
    msg.d = [0.0] * 5
    msg.k = [float(p[0]), 0.0, float(p[2]), 0.0, float(p[5]), float(p[6]), 0.0, 0.0, 1.0]
    msg.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    msg.p = [float(v) for v in p]
    return msg


def _dds_benchmark(
    matcher: Any, left: np.ndarray, right: np.ndarray, *, runs: int, warmup: int,
    max_disparity_px: int,
) -> dict[str, Any]:
    """Publish a pair to ``stereo_node`` over DDS, wait for its disparity; per frame."""
    import rclpy

    height, width = left.shape[:2]
    camera = SampleCamera.for_size(width, height)
    rig = _dds_rig(matcher, max_disparity_px)
    dds_ms: list[float] = []
    pure_ms: list[float] = []
    try:
        pubs = rig.publishers
        if not rig.spin_until(lambda: all(p.get_subscription_count() for p in pubs.values()),
                              _DISCOVERY_TIMEOUT_S):
            raise BenchmarkError('stereo_node did not discover the benchmark publishers')
        for index in range(warmup + runs):
            stamp = _FIRST_STAMP_NS + index * _PERIOD_NS
            infos = [_rclpy_camera_info(camera, side, stamp) for side in ('left', 'right')]
            images = (
                _rclpy_image(left, stamp, LEFT_FRAME), _rclpy_image(right, stamp, RIGHT_FRAME)
            )
            pure = timed_ms(lambda: matcher.match(left, right, max_disparity_px=max_disparity_px))
            pubs['left_info'].publish(infos[0])
            pubs['right_info'].publish(infos[1])
            rig.spin_until(lambda: False, 0.05)  # camera_info first, as a camera driver does
            sent = time.perf_counter()
            pubs['left'].publish(images[0])
            pubs['right'].publish(images[1])
            if not rig.spin_until(lambda s=stamp: s in rig.received, _DDS_TIMEOUT_S):
                raise BenchmarkError(
                    f'no disparity from stereo_node within {_DDS_TIMEOUT_S:.0f} s'
                )
            if index >= warmup:
                dds_ms.append((rig.received[stamp] - sent) * 1e3)
                pure_ms.append(pure)
        rig.close()
    finally:
        rclpy.try_shutdown(context=rig.context)
    dds = statistics.median(dds_ms)
    pure_median = statistics.median(pure_ms)
    return {
        'dds_end_to_end_ms': dds,
        'dds_pure_inference_ms': pure_median,
        'dds_ratio': dds / pure_median,
    }


def bag_benchmark(
    matcher: Any, left: np.ndarray, right: np.ndarray, *, pairs: int, max_disparity_px: int
) -> dict[str, Any]:
    """``acv-bag process`` on a synthetic bag of ``pairs`` pairs, against pure inference.

    Pure inference is timed before and after the bag (half of ``pairs`` each, at least one)
    on the benchmark pair; the bag holds other scenes of the same size.
    """
    height, width = left.shape[:2]

    def pure() -> list[float]:
        return [
            timed_ms(lambda: matcher.match(left, right, max_disparity_px=max_disparity_px))
            for _ in range(max(1, pairs // 2))
        ]

    with tempfile.TemporaryDirectory(prefix='acv-bench-') as tmp:
        source = Path(tmp) / 'input'
        write_sample(source, pairs=pairs, size=(width, height),
                     max_disparity_px=float(min(max_disparity_px, width // 4)))
        pipeline = build_pipeline(_values(matcher, max_disparity_px), matcher=matcher)
        # One untimed pass over a one-pair bag: imports and first-use costs of the readers,
        # writers and serialisers are not per pair.
        first = Path(tmp) / 'first'
        write_sample(first, pairs=1, size=(width, height),
                     max_disparity_px=float(min(max_disparity_px, width // 4)))
        process_bag(first, Path(tmp) / 'first_output', pipeline=pipeline)
        before = pure()
        summary = process_bag(source, Path(tmp) / 'output', pipeline=pipeline)
        after = pure()
    if summary.processed != pairs:
        raise BenchmarkError(f'bag processing handled {summary.processed} of {pairs} pairs')
    pure_ms = statistics.median(before + after)
    rate = summary.processed / summary.elapsed_s
    return {
        'pairs': summary.processed,
        'elapsed_s': summary.elapsed_s,
        'pairs_per_s': rate,
        'mean_inference_ms': summary.inference_ms_total / summary.processed,
        'pure_inference_ms': pure_ms,
        'inference_pairs_per_s': 1e3 / pure_ms,
        'ratio': rate * pure_ms / 1e3,
    }


# --------------------------------------------------------------------------------------
# Command line


def configure_parser(parser: argparse.ArgumentParser) -> None:
    bench_cli.configure_parser(parser)
    parser.add_argument('--node', action='store_true',
                        help='time the ROS pipeline (sync, conversion, messages) around the '
                             'matcher (default: with --bag, both)')
    parser.add_argument('--dds', action='store_true',
                        help='with --node: also run stereo_node in this process over DDS '
                             '(localhost)')
    parser.add_argument('--bag', action='store_true',
                        help='process a synthetic bag of --runs pairs as acv-bag process does')


def format_ros_report(report: dict[str, Any]) -> str:
    """The lines of the ``node`` and ``bag`` sections of a report."""
    lines = []
    node = report.get('node')
    if node:
        lines.append('node pipeline (median per frame):')
        for key, value in node.items():
            if key.endswith('_ms'):
                lines.append(f'  {key[:-3]:<22}{value:>11,.1f} ms')
        lines.append(f'  end-to-end / pure inference: {node["ratio"]:.3f}')
        if 'dds_ratio' in node:
            lines.append(f'  DDS end-to-end / pure inference: {node["dds_ratio"]:.3f}')
    bag = report.get('bag')
    if bag:
        lines.append(
            f'bag processing: {bag["pairs"]} pairs, {bag["pairs_per_s"]:.3f} pairs/s against '
            f'{bag["inference_pairs_per_s"]:.3f} for pure inference (ratio {bag["ratio"]:.3f})'
        )
    return '\n'.join(lines)


def run(args: argparse.Namespace) -> int:
    if args.dds and not args.node:
        raise InputError('--dds needs --node')
    node, bag = (args.node, args.bag) if args.node or args.bag else (True, True)
    with bench_cli.quiet_stdout(args.json):
        setup = build_setup(args)
        report = run_benchmark(args, setup)
        if node:
            report['node'] = node_benchmark(
                setup.matcher, setup.left, setup.right, runs=args.runs, warmup=args.warmup,
                max_disparity_px=args.max_disparity, dds=args.dds)
        if bag:
            report['bag'] = bag_benchmark(setup.matcher, setup.left, setup.right,
                                          pairs=args.runs, max_disparity_px=args.max_disparity)
    if args.json:
        print(json.dumps(report, sort_keys=False))
    else:
        print(format_report(report))
        print(format_ros_report(report))
    return 0
