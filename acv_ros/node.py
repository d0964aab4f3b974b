"""``stereo_node``: dense disparity, depth, confidence and points from a stereo pair.

A drop-in replacement for ``stereo_image_proc``'s disparity node (and its point cloud node).

Subscribes (relative, remappable): ``left/image_rect``, ``left/camera_info``,
``right/image_rect``, ``right/camera_info``; with ``rectify`` the raw ``left/image_raw`` and
``right/image_raw`` instead, and with ``image_transport`` ``compressed`` the
``sensor_msgs/CompressedImage`` topics ``<image topic>/compressed``. Publishes ``disparity``
(``stereo_msgs/DisparityImage``), ``depth`` and ``confidence`` (``sensor_msgs/Image``
32FC1) and, with ``publish_points``, ``points2`` (``sensor_msgs/PointCloud2``) with the left
image's header, and a status on ``/diagnostics``.

The subscription callbacks only pair images and hand the newest pair to a worker thread
(:class:`~acv_ros.sync.LatestPairWorker`); inference never blocks the executor, so parameter
services, camera_info and diagnostics stay responsive, and a pair that waits while a newer
one arrives is dropped and counted. Parameters are listed in :mod:`acv_ros.params`.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from types import FrameType
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from stereo_msgs.msg import DisparityImage

from acv_core.errors import AcvError
from acv_ros import params as node_params
from acv_ros import qos
from acv_ros.conversions import FrameError
from acv_ros.diagnostics import KeyedThrottle, PipelineStats
from acv_ros.pipeline import (
    PipelineResult,
    StereoPipeline,
    build_pipeline,
    confidence_message,
    depth_message,
    disparity_message,
    points_message,
)
from acv_ros.sync import LatestPairWorker, StereoFrame, StereoSynchronizer

__all__ = ['EXIT_STARTUP_ERROR', 'UNPAIRED_IMAGES', 'StereoNode', 'main']

# Exit status when the node cannot start (bad weights, device, or parameter values).
EXIT_STARTUP_ERROR = 2

_LOG_PERIOD_S = 5.0
#: Images of one side arriving without a new pair before diagnostics warn that none form.
UNPAIRED_IMAGES = 3
# Drop reasons logged as errors (the sender is wrong); the others are warnings.
_INPUT_ERRORS = frozenset({'bad_encoding', 'bad_step', 'short_data', 'bad_input', 'bad_message',
                           'bad_format', 'undecodable', 'bad_calibration'})
_WORKER_STOP_TIMEOUT_S = 10.0
_RUNTIME_FIELDS = {
    'max_disparity': 'max_disparity_px',
    'min_disparity': 'min_disparity',
    'input_scale': 'input_scale',
    'confidence_threshold': 'confidence_threshold',
    'points_max_depth': 'points_max_depth_m',
}


class StereoNode(Node):
    """The stereo matching node; ``matcher`` injects a ready matcher (tests, embedding).

    Without ``matcher`` the node builds an :class:`acv_core.inference.session.StereoMatcher` from
    its
    ``model``, ``weights``, ``device``, ``precision`` and ``threads`` parameters; any
    :class:`~acv_core.errors.AcvError` from that propagates out of the constructor.
    """

    def __init__(
        self, node_name: str = 'stereo_node', *, matcher: Any = None, **kwargs: Any
    ) -> None:
        super().__init__(node_name, **kwargs)
        self._pipeline: StereoPipeline | None = None
        self._throttle = KeyedThrottle(_LOG_PERIOD_S)
        try:
            self._setup(matcher)
        except BaseException:
            self.stop(1.0)
            self.destroy_node()
            raise

    # --- set-up ----------------------------------------------------------------------------

    def _setup(self, matcher: Any) -> None:
        # Registered before declaring: YAML files and -p overrides are checked as
        # `ros2 param set` is.
        self.add_on_set_parameters_callback(self._on_set_parameters)
        for param in node_params.PARAMETERS:
            self.declare_parameter(param.name, param.default, node_params.descriptor(param))
        values = self._values()

        self.stats = PipelineStats()
        self._pipeline = build_pipeline(values, matcher=matcher, on_warning=self._warn_camera)
        self.matcher = self._pipeline.matcher
        self._prepare_backend()
        self._sync_lock = threading.Lock()
        self._sync = StereoSynchronizer(
            approximate=values['approximate_sync'],
            tolerance_s=values['approximate_sync_tolerance_seconds'],
            queue_size=values['queue_size'],
            drops=self.stats.drops,
            right_drops=self.stats.right_drops,
            on_problem=self._log_frame_problem,
        )
        self._last_stamps: dict[str, int] = {}
        self._camera_warnings: tuple[str, ...] = ()
        #: Range (input px) the network ran over for the last processed frame.
        self._network_range_px: float | None = None
        #: Why max_disparity at input_scale runs the network beyond its trained range, or None.
        self._range_note: str | None = None
        self._check_trained_range()
        # (pairs, left images, right images) when the pair count last changed.
        self._pairing_mark = (0, 0, 0)

        overriding = qos.overriding_options()
        self.disparity_pub = self.create_publisher(
            DisparityImage, 'disparity', qos.output_qos(), qos_overriding_options=overriding
        )
        self.depth_pub = self.create_publisher(
            Image, 'depth', qos.output_qos(), qos_overriding_options=overriding
        )
        self.confidence_pub = self.create_publisher(
            Image, 'confidence', qos.output_qos(), qos_overriding_options=overriding
        )
        self.points_pub = self.create_publisher(
            PointCloud2, 'points2', qos.output_qos(), qos_overriding_options=overriding
        )
        self.diagnostics_pub = self.create_publisher(
            DiagnosticArray, '/diagnostics', qos.DIAGNOSTICS_QOS
        )

        self._worker: LatestPairWorker[StereoFrame] = LatestPairWorker(
            self._process_frame,
            on_superseded=self._on_superseded,
            on_error=self._on_worker_error,
        )
        self._worker.start()

        system_default = values['use_system_default_qos']
        input_qos = qos.input_qos(use_system_default=system_default)
        overridden: list[str] = []
        image_topics: list[str] = []
        transport, rectify = values['image_transport'], values['rectify']
        image_kind = CompressedImage if transport == 'compressed' else Image
        left_topic, right_topic = (
            node_params.image_topic(side, rectify=rectify, transport=transport)
            for side in ('left', 'right')
        )
        for kind, topic, callback in (
            (image_kind, left_topic, self._on_left),
            (image_kind, right_topic, self._on_right),
            (CameraInfo, 'left/camera_info', self._on_left_info),
            (CameraInfo, 'right/camera_info', self._on_right_info),
        ):
            subscription = self.create_subscription(
                kind, topic, callback, qos.input_qos(use_system_default=system_default),
                qos_overriding_options=overriding,
            )
            if subscription.qos_profile != input_qos:
                overridden.append(f'{subscription.topic_name} {_describe_qos(subscription)}')
            if kind is image_kind:
                image_topics.append(subscription.topic_name)
        # Steady time: diagnostics keep coming with use_sim_time and a paused or looping bag.
        self.create_timer(
            values['diagnostics_period_seconds'], self._publish_diagnostics,
            clock=Clock(clock_type=ClockType.STEADY_TIME),
        )
        self.get_logger().info(
            f'ready: {_describe_matcher(self.matcher)}, max_disparity {values["max_disparity"]}, '
            f'{transport} {"raw images rectified here" if rectify else "rectified images"} on '
            f'{" and ".join(image_topics)}, '
            f'{"approximate" if values["approximate_sync"] else "exact"} sync, '
            f'{"system default" if values["use_system_default_qos"] else "SensorData"} '
            'input QoS' + (f' (overridden: {"; ".join(overridden)})' if overridden else '')
        )

    def _prepare_backend(self) -> None:
        """A runtime backend's export made before any image is subscribed to (a first start
        exports and, for int8, quantises: about 25 s), so that no pair waits for it; where
        that fails the first pair tries again and counts what it drops."""
        backend = getattr(self.matcher, 'backend', 'torch')
        prepare = getattr(self.matcher, 'prepare', None)
        if backend == 'torch' or prepare is None:
            return
        try:
            seconds = prepare()
        except AcvError as exc:
            self.get_logger().warning(
                f'backend {backend}: the export could not be prepared ({exc}); the first '
                'pair tries again')
            return
        if seconds:
            self.get_logger().info(f'backend {backend}: export made in {seconds:.1f} s '
                                   '(cached for the next start)')

    def _check_trained_range(self) -> None:
        """Logs once, when it starts to, that the request runs the network beyond the
        range its weights were trained over (diagnostics keep saying so)."""
        assert self._pipeline is not None
        note = self._pipeline.beyond_trained_range()
        if note is not None and note != self._range_note:
            self.get_logger().warning(note)
        self._range_note = note

    def _values(self) -> dict[str, Any]:
        return {p.name: self.get_parameter(p.name).value for p in node_params.PARAMETERS}

    # --- parameters ------------------------------------------------------------------------

    def _on_set_parameters(self, parameters: list[Parameter[Any]]) -> SetParametersResult:
        candidate = node_params.defaults()
        for param in node_params.PARAMETERS:
            if self.has_parameter(param.name):
                candidate[param.name] = self.get_parameter(param.name).value
        changed = {p.name: p.value for p in parameters if p.name in candidate}
        candidate.update(changed)
        reason = node_params.validate(candidate)
        if reason is not None:
            if self._pipeline is not None:  # at start-up the exception says it once
                self.get_logger().warning(f'parameter change rejected: {reason}')
            return SetParametersResult(successful=False, reason=reason)
        pipeline = self._pipeline
        if pipeline is not None:
            updates = {
                _RUNTIME_FIELDS[name]: value
                for name, value in changed.items()
                if name in _RUNTIME_FIELDS
            }
            if updates:
                pipeline.update(**updates)
                shown = ', '.join(f'{name}={changed[name]}' for name in changed)
                self.get_logger().info(f'applies to the next pair: {shown}')
                self._check_trained_range()
        return SetParametersResult(successful=True)

    # --- input -----------------------------------------------------------------------------

    def _on_left(self, msg: Any) -> None:
        self.stats.count_left()
        self._remember_stamp('left', msg)
        with self._sync_lock:
            frame = self._sync.add_left(msg)
        self._submit(frame)

    def _on_right(self, msg: Any) -> None:
        self.stats.count_right()
        self._remember_stamp('right', msg)
        with self._sync_lock:
            frame = self._sync.add_right(msg)
        self._submit(frame)

    def _on_left_info(self, msg: Any) -> None:
        with self._sync_lock:
            frame = self._sync.add_left_info(msg)
        self._submit(frame)

    def _on_right_info(self, msg: Any) -> None:
        with self._sync_lock:
            frame = self._sync.add_right_info(msg)
        self._submit(frame)

    def _submit(self, frame: StereoFrame | None) -> None:
        if frame is not None:
            self.stats.count_pair()
            self._worker.submit(frame)

    def _remember_stamp(self, side: str, msg: Any) -> None:
        stamp = msg.header.stamp
        self._last_stamps[side] = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)

    # --- worker ----------------------------------------------------------------------------

    def _process_frame(self, frame: StereoFrame) -> None:
        assert self._pipeline is not None
        try:
            result = self._pipeline.process(
                frame.left, frame.right, frame.left_info, frame.right_info
            )
        except FrameError as exc:
            self.stats.drops.add(exc.reason)
            self._log_frame_problem(exc.reason, str(exc))
            return
        self._camera_warnings = tuple(w.message for w in result.warnings)
        self._network_range_px = result.network_max_disparity
        if self._worker.stopping:
            self.stats.drops.add('shutdown')
            return
        self._publish(result, frame)

    def _on_superseded(self, _frame: StereoFrame) -> None:
        # The worker drops its waiting pair when it stops, too.
        self.stats.drops.add('shutdown' if self._worker.stopping else 'superseded')

    def _on_worker_error(self, frame: StereoFrame, exc: BaseException) -> None:
        self.stats.drops.add('inference_error')
        self._log_throttled(
            'error', f'inference_error:{type(exc).__name__}',
            f'frame dropped, inference failed: {type(exc).__name__}: {exc}',
        )

    def _publish(self, result: PipelineResult, frame: StereoFrame) -> None:
        self.disparity_pub.publish(disparity_message(result))
        if self.get_parameter('publish_depth').value:
            self.depth_pub.publish(depth_message(result))
        if self.get_parameter('publish_confidence').value:
            self.confidence_pub.publish(confidence_message(result))
        if self.get_parameter('publish_points').value:
            self.points_pub.publish(points_message(result))
        now_ns = self.get_clock().now().nanoseconds
        self.stats.inference_ms.add(result.inference_ms)
        self.stats.count_published(
            processing_ms=(time.monotonic_ns() - frame.received_ns) / 1e6,
            latency_ms=(now_ns - frame.stamp_ns) / 1e6,
        )

    # --- logging and diagnostics -----------------------------------------------------------

    def _log_throttled(self, level: str, key: str, message: str) -> None:
        allowed, suppressed = self._throttle.allow(key)
        if not allowed:
            return
        if suppressed:
            message += f' ({suppressed} more since the last report)'
        # rclpy fixes the severity of each call site on first use and raises ValueError if
        # it changes, so each severity has a call of its own.
        logger = self.get_logger()
        if level == 'error':
            logger.error(message)
        else:
            logger.warning(message)

    def _log_frame_problem(self, reason: str, message: str) -> None:
        level = 'error' if reason in _INPUT_ERRORS else 'warning'
        # A refused encoding is keyed by its name, so a second bad encoding is reported too.
        key = f'{reason}:{message}' if reason == 'bad_encoding' else reason
        self._log_throttled(level, key, f'frame dropped ({reason}): {message}')

    def _warn_camera(self, key: str, message: str) -> None:
        self._log_throttled('warning', f'camera_info:{key}', f'camera_info: {message}')

    def _publish_diagnostics(self) -> None:
        summary = self.stats.summary(in_progress=self._worker.in_flight)
        with self._sync_lock:
            queued = self._sync.queued
            resets = self._sync.resets
        status = DiagnosticStatus()
        status.name = f'{self.get_fully_qualified_name()}: stereo matching'
        status.hardware_id = _describe_matcher(self.matcher)
        values = summary.key_values()
        camera_warnings = self._camera_warnings
        network_range = self._network_range_px
        values += [
            ('max_disparity_px', str(self.get_parameter('max_disparity').value)),
            # Wider than asked when the weights were trained over a wider range.
            ('network_max_disparity_px',
             'none yet' if network_range is None else f'{network_range:g}'),
            ('beyond_trained_range', self._range_note or 'no'),
            ('queued', str(queued)),
            ('sync_resets', str(resets)),
            ('camera_info_warnings', '; '.join(camera_warnings) or 'none'),
        ]
        status.values = [KeyValue(key=k, value=v) for k, v in values]
        if summary.left_images == 0:
            status.level = DiagnosticStatus.WARN
            status.message = 'no input images'
        elif self._unpaired(summary.pairs, summary.left_images, summary.right_images):
            status.level = DiagnosticStatus.WARN
            status.message = self._no_pair_message(summary.drops)
            self._log_throttled('warning', 'no_pairs', status.message)
        else:
            status.level = DiagnosticStatus.WARN if camera_warnings else DiagnosticStatus.OK
            status.message = (
                f'{summary.input_rate_hz:.1f} Hz in, {summary.output_rate_hz:.1f} Hz out, '
                f'{summary.dropped} dropped'
            ) + ('; suspicious camera_info' if camera_warnings else '')
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [status]
        self.diagnostics_pub.publish(array)

    def _unpaired(self, pairs: int, left: int, right: int) -> bool:
        """Whether :data:`UNPAIRED_IMAGES` images of one side came since the last new pair.

        Counting images, not diagnostics periods, keeps a slow but healthy stream (pairs
        further apart than the diagnostics period) from being reported as unpaired.
        """
        mark_pairs, mark_left, mark_right = self._pairing_mark
        if pairs != mark_pairs:
            self._pairing_mark = (pairs, left, right)
            return False
        return max(left - mark_left, right - mark_right) >= UNPAIRED_IMAGES

    def _no_pair_message(self, drops: dict[str, int]) -> str:
        left, right = self._last_stamps.get('left'), self._last_stamps.get('right')
        if right is None:
            return 'no right images'
        if left is None:
            return 'no left images'
        top = max(drops.items(), key=lambda item: item[1])[0] if drops else 'none'
        return (
            f'images arrive but no pairs are formed (most drops: {top}); newest stamps differ '
            f'by {(left - right) / 1e6:.3f} ms (approximate_sync for unsynchronised cameras)'
        )

    @property
    def pipeline_config(self) -> Any:
        """The :class:`~acv_ros.pipeline.PipelineConfig` the next pair is processed with."""
        assert self._pipeline is not None
        return self._pipeline.config

    @property
    def in_flight(self) -> int:
        """Pairs waiting for or in inference (0, 1 or 2)."""
        return self._worker.in_flight

    # --- shutdown --------------------------------------------------------------------------

    def stop(self, timeout: float | None = _WORKER_STOP_TIMEOUT_S) -> bool:
        """Stop the worker after the frame in progress; False if it is still running.

        The pairs it had not published yet are counted as dropped (``shutdown``, or
        ``no_camera_info`` for a pair still waiting for camera_info).
        """
        worker = getattr(self, '_worker', None)
        if worker is None:
            return True
        with self._sync_lock:
            self._sync.drop_held()
        return worker.stop(timeout)

    def accounting(self) -> str:
        """One line that accounts for every image received (logged when the node stops)."""
        summary = self.stats.summary(in_progress=self._worker.in_flight)
        with self._sync_lock:
            queued = self._sync.queued
        parts = [
            f'{summary.left_images} left and {summary.right_images} right images',
            f'{summary.pairs} pairs',
            f'{summary.published} published',
            f'{summary.dropped} dropped' + _by_reason(summary.drops),
        ]
        if queued:
            parts.append(f'{queued} left images never paired')
        if summary.in_progress:
            parts.append(f'{summary.in_progress} still in inference')
        unpaired = sum(summary.right_drops.values())
        if unpaired:
            parts.append(f'{unpaired} right images dropped' + _by_reason(summary.right_drops))
        return ', '.join(parts)


def _by_reason(counts: dict[str, int]) -> str:
    shown = ', '.join(f'{reason} {count}' for reason, count in sorted(counts.items()) if count)
    return f' ({shown})' if shown else ''


def _describe_qos(endpoint: Any) -> str:
    profile = endpoint.qos_profile
    return f'{profile.reliability.name.lower()}, {profile.history.name.lower()} {profile.depth}'


def _describe_matcher(matcher: Any) -> str:
    variant = getattr(matcher, 'variant', type(matcher).__name__)
    device = getattr(matcher, 'device', '?')
    precision = getattr(matcher, 'precision', '?')
    return f'{variant} on {device} ({precision})'


def _reason(exc: BaseException) -> str:
    """One line saying why the node cannot start."""
    text = str(exc) or type(exc).__name__
    if isinstance(exc, ParameterException):
        # rclpy words it '... Reason: <reason>: <parameter name>'.
        text = text.split('Reason: ', 1)[-1]
        head, _, name = text.rpartition(': ')
        if head and name in node_params.defaults():
            text = f'parameter {name}: {head}'
    return ' '.join(text.split())


def main(args: list[str] | None = None) -> int:
    """Run ``stereo_node`` until SIGINT or SIGTERM (exit 0); start-up errors exit non-zero."""
    # Own handlers instead of rclpy's, installed first: both signals end the spin loop the
    # same way, with exit status 0 and no KeyboardInterrupt traceback, even while the
    # network is still loading. (No ``with rclpy.init()``: that form is missing on Jazzy.)
    stop = threading.Event()

    def request_stop(signum: int, _frame: FrameType | None) -> None:
        stop.set()

    previous = {
        sig: signal.signal(sig, request_stop) for sig in (signal.SIGINT, signal.SIGTERM)
    }
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node: StereoNode | None = None
    stopped_cleanly = True
    try:
        try:
            node = StereoNode()
        except (AcvError, ParameterException, OSError) as exc:
            rclpy.logging.get_logger('stereo_node').fatal(f'cannot start: {_reason(exc)}')
            return EXIT_STARTUP_ERROR
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
        node.get_logger().info('shutting down')
        return 0
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        if node is not None:
            stopped_cleanly = node.stop()
            node.get_logger().info(f'stopped: {node.accounting()}')
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if not stopped_cleanly:
            # Inference is still running in the worker thread; do not wait for it.
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(0)


if __name__ == '__main__':
    sys.exit(main())
