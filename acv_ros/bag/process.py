"""``acv-bag process``: the node's disparity for every stereo pair of a bag, without DDS.

The recording is read in log-time order and fed to the same
:class:`~acv_ros.sync.StereoSynchronizer` and :class:`~acv_ros.pipeline.StereoPipeline` as
``stereo_node`` uses, with the node's parameter defaults; the results are built by the
node's message builders and stored as their serialized CDR. Each input image topic may hold
``sensor_msgs/Image`` or JPEG / PNG ``sensor_msgs/CompressedImage`` (told apart by its type;
one side raw and the other compressed works too); ``--rectify`` takes raw camera images and
rectifies them from their camera_info, as the node's ``rectify`` parameter does; ``--points``
also writes the node's ``points2`` cloud. What differs from the live node
is only that no pair is ever dropped for being late: every pair is processed, so a run is
deterministic and does not depend on the machine's speed.

Every left image is accounted for: processed, or skipped with the reason the node would
count it under (``no_partner``, ``bad_encoding``, ``short_data``...), or ``undecodable``
(corrupt CDR), or ``not_read`` when the run was interrupted. SIGINT / SIGTERM stop after
the pair in progress; the output is closed properly and stays a readable bag.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

from acv_core.cli import EXIT_INTERRUPTED
from acv_ros import params as node_params
from acv_ros.bag.io import (
    IMAGE_TYPES,
    STORAGES,
    BagError,
    BagMessage,
    BagReader,
    BagWriter,
    TopicNames,
    add_topic_arguments,
    qos_profile,
)
from acv_ros.conversions import FrameError
from acv_ros.pipeline import (
    StereoPipeline,
    build_pipeline,
    confidence_message,
    depth_message,
    disparity_message,
    points_message,
)
from acv_ros.sync import StereoFrame, StereoSynchronizer

__all__ = [
    'OutputTopics',
    'ProcessSummary',
    'build_pipeline',
    'configure_parser',
    'input_topics',
    'process_bag',
    'run',
]

IMAGE_TYPE = 'sensor_msgs/msg/Image'
INFO_TYPE = 'sensor_msgs/msg/CameraInfo'
DISPARITY_TYPE = 'stereo_msgs/msg/DisparityImage'
POINTS_TYPE = 'sensor_msgs/msg/PointCloud2'
#: The QoS recorded for the outputs: the node's publishers (reliable, keep last 1).
OUTPUT_QOS = qos_profile(reliable=True, depth=1)


@dataclass(frozen=True)
class OutputTopics:
    """Where results go; None disables an optional output."""

    disparity: str = '/disparity'
    confidence: str | None = None
    depth: str | None = None
    points: str | None = None

    def as_tuple(self) -> tuple[str | None, ...]:
        return (self.disparity, self.confidence, self.depth, self.points)


@dataclass
class ProcessSummary:
    """The account of one run: every left image is processed or skipped with a reason."""

    left_images: int = 0
    right_images: int = 0
    left_in_bag: int = 0
    processed: int = 0
    skipped: Counter[str] = field(default_factory=Counter)
    right_unpaired: Counter[str] = field(default_factory=Counter)
    #: camera_info records that could not be decoded (skipped; the previous one stays in use).
    camera_info_undecodable: int = 0
    camera_warnings: dict[str, str] = field(default_factory=dict)
    examples: dict[str, str] = field(default_factory=dict)
    interrupted: bool = False
    stopped_at_ns: int | None = None
    messages_read: int = 0
    elapsed_s: float = 0.0
    inference_ms_total: float = 0.0
    #: Processed pairs by (requested max disparity, range the network ran over), in pixels.
    disparity_ranges: Counter[tuple[float, float]] = field(default_factory=Counter)

    @property
    def pairs_found(self) -> int:
        """Left images in the bag: each is one candidate stereo pair."""
        return self.left_in_bag

    @property
    def accounted(self) -> int:
        return self.processed + sum(self.skipped.values())

    def lines(self, out: str | Path) -> list[str]:
        def reasons(counts: Counter[str]) -> str:
            return ', '.join(f'{k} {v}' for k, v in sorted(counts.items())) or 'none'

        skipped = sum(self.skipped.values())
        lines = [
            f'pairs found {self.pairs_found} (left images), processed {self.processed}, '
            f'skipped {skipped}: {reasons(self.skipped)}',
            f'right images {self.right_images}, unpaired {sum(self.right_unpaired.values())}: '
            f'{reasons(self.right_unpaired)}',
        ]
        if self.camera_info_undecodable:
            lines.append(f'camera_info undecodable {self.camera_info_undecodable} (skipped)')
        if self.processed:
            mean_ms = self.inference_ms_total / self.processed
            lines.append(
                f'{self.elapsed_s:.1f} s, {mean_ms:.0f} ms inference per pair; wrote {out}'
            )
            ranges = sorted(self.disparity_ranges.items())
            if ranges:  # empty only for a summary built by hand
                lines.append('; '.join(
                    f'max disparity {asked:g} px, network over {ran:g} px'
                    + ('' if len(ranges) == 1 else f' ({n} pair{"s" * (n != 1)})')
                    for (asked, ran), n in ranges
                ))
        else:
            lines.append(f'{self.elapsed_s:.1f} s; wrote {out} (no disparity)')
        if self.interrupted:
            where = (
                f'at bag time {_format_ns(self.stopped_at_ns)}'
                if self.stopped_at_ns is not None
                else 'before the first message'
            )
            lines.append(
                f'interrupted {where} after {self.messages_read} messages '
                f'({self.left_images} of {self.left_in_bag} left images read); '
                f'{out} is complete up to there'
            )
        for reason, message in sorted(self.examples.items()):
            lines.append(f'first {reason}: {message}')
        for key, message in self.camera_warnings.items():
            lines.append(f'camera_info warning ({key}): {message}')
        return lines


def _format_ns(stamp_ns: int) -> str:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return f'{sec}.{nsec:09d} s'


def _rclpy_header(header: Any) -> Any:
    """An rclpy ``std_msgs/Header`` copy of a rosbags (or rclpy) header."""
    from builtin_interfaces.msg import Time
    from std_msgs.msg import Header

    return Header(
        stamp=Time(sec=int(header.stamp.sec), nanosec=int(header.stamp.nanosec)),
        frame_id=str(header.frame_id),
    )


class _StopRequest:
    """SIGINT / SIGTERM set a flag; the loop stops between two pairs. A second one aborts."""

    def __init__(self) -> None:
        self.requested = False

    def __call__(self, signum: int, _frame: FrameType | None) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True


@contextmanager
def _stop_on_signals(stop: _StopRequest) -> Iterator[None]:
    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _check_types(bag: BagReader, topics: TopicNames) -> None:
    have = bag.topics
    images = ' or '.join(IMAGE_TYPES)
    expected = {
        topics.left: (IMAGE_TYPES, images),
        topics.right: (IMAGE_TYPES, images),
        topics.left_info: ((INFO_TYPE,), INFO_TYPE),
        topics.right_info: ((INFO_TYPE,), INFO_TYPE),
    }
    wrong = [f'{t} is {have[t]}, expected {shown}' for t, (types, shown) in expected.items()
             if have[t] not in types]
    if wrong:
        raise BagError(f'{bag.path}: {"; ".join(wrong)}')


def input_topics(bag: BagReader, args: argparse.Namespace) -> TopicNames:
    """The command line's input topics; an image topic not given is the node's default for
    ``--rectify`` (``/left/image_rect`` or ``/left/image_raw``), or its ``/compressed`` twin
    when only that one is in the bag."""
    raw = TopicNames.for_inputs(rectify=args.rectify)
    compressed = TopicNames.for_inputs(rectify=args.rectify, compressed=True)
    have = bag.topics
    images = tuple(
        twin if base not in have and twin in have else base
        for base, twin in ((raw.left, compressed.left), (raw.right, compressed.right))
    )
    return TopicNames.from_args(args, images=(images[0], images[1]))


def _check_paths(in_path: Path, out_path: Path) -> None:
    source, target = in_path.resolve(), out_path.resolve()
    if source == target or target in source.parents:
        raise BagError(f'{out_path}: the output would replace the input bag {in_path}')


class _Processor:
    """One run: reads, synchronises, processes and writes, counting everything."""

    def __init__(self, bag: BagReader, writer: BagWriter, *, topics: TopicNames,
                 outputs: OutputTopics, pipeline: StereoPipeline, summary: ProcessSummary,
                 copy_inputs: bool, approximate_sync: bool, sync_tolerance_s: float,
                 queue_size: int) -> None:
        self.bag = bag
        self.writer = writer
        self.topics = topics
        self.outputs = outputs
        self.pipeline = pipeline
        self.sync = StereoSynchronizer(approximate=approximate_sync, tolerance_s=sync_tolerance_s,
                                       queue_size=queue_size, on_problem=self.on_problem)
        self.summary = summary
        self.copy_inputs = copy_inputs
        self.pairs_completed = 0

    def on_problem(self, reason: str, message: str) -> None:
        """The synchroniser completed a pair and dropped it (both images consumed)."""
        self.pairs_completed += 1
        self.summary.examples.setdefault(reason, message)

    @property
    def read_topics(self) -> list[str]:
        """Every topic with ``copy_inputs``, else the four inputs."""
        return list(self.bag.topics) if self.copy_inputs else list(self.topics.as_tuple())

    def declare(self) -> None:
        produced = [t for t in self.outputs.as_tuple() if t is not None]
        if self.copy_inputs:
            clash = [t for t in produced if t in self.bag.topics]
            if clash:
                raise BagError(
                    f'{self.bag.path} already has {", ".join(clash)}; with --copy-inputs '
                    'choose other output topics (--disparity-topic, --confidence, --depth, '
                    '--points)'
                )
            for topic, msgtype in self.bag.topics.items():
                self.writer.add_topic(topic, msgtype, qos=self.bag.offered_qos(topic))
        self.writer.add_topic(self.outputs.disparity, DISPARITY_TYPE, qos=[OUTPUT_QOS])
        for extra in (self.outputs.confidence, self.outputs.depth):
            if extra is not None:
                self.writer.add_topic(extra, IMAGE_TYPE, qos=[OUTPUT_QOS])
        if self.outputs.points is not None:
            self.writer.add_topic(self.outputs.points, POINTS_TYPE, qos=[OUTPUT_QOS])

    def feed(self, message: BagMessage) -> bool:
        """Handle one input message; True when it was a left image (progress)."""
        t = self.topics
        is_left = message.topic == t.left
        if self.copy_inputs:
            self.writer.write_raw(message.topic, message.log_time_ns, message.raw)
        if is_left:
            self.summary.left_images += 1
        elif message.topic == t.right:
            self.summary.right_images += 1
        elif message.topic not in (t.left_info, t.right_info):
            return False
        try:
            msg = self.bag.deserialize(message)
        except BagError:
            if is_left:
                self.sync.drops.add('undecodable')
            elif message.topic == t.right:
                self.sync.right_drops.add('undecodable')
            else:
                self.summary.camera_info_undecodable += 1
            return is_left
        frame: StereoFrame | None = None
        if message.topic == t.left_info:
            frame = self.sync.add_left_info(msg)
        elif message.topic == t.right_info:
            frame = self.sync.add_right_info(msg)
        elif is_left:
            frame = self.sync.add_left(msg)
        else:
            frame = self.sync.add_right(msg)
        if frame is not None:
            self.process(frame, message.log_time_ns)
        return is_left

    def process(self, frame: StereoFrame, log_time_ns: int) -> None:
        self.pairs_completed += 1
        try:
            result = self.pipeline.process(
                frame.left, frame.right, frame.left_info, frame.right_info
            )
        except FrameError as exc:
            self.summary.skipped[exc.reason] += 1
            self.summary.examples.setdefault(exc.reason, str(exc))
            return
        except Exception as exc:  # the node's worker counts any failure the same way
            self.summary.skipped['inference_error'] += 1
            self.summary.examples.setdefault('inference_error', f'{type(exc).__name__}: {exc}')
            return
        header = _rclpy_header(frame.left.header)
        self._write(self.outputs.disparity, log_time_ns, disparity_message(result, header))
        if self.outputs.confidence is not None:
            self._write(self.outputs.confidence, log_time_ns, confidence_message(result, header))
        if self.outputs.depth is not None:
            self._write(self.outputs.depth, log_time_ns, depth_message(result, header))
        if self.outputs.points is not None:
            self._write(self.outputs.points, log_time_ns, points_message(result, header))
        self.summary.processed += 1
        self.summary.inference_ms_total += result.inference_ms
        self.summary.disparity_ranges[
            (float(result.config.max_disparity_px), result.network_max_disparity)] += 1

    def _write(self, topic: str, log_time_ns: int, message: Any) -> None:
        """Store an rclpy message built by the node's builders, as canonical CDR.

        rclpy's serializer leaves alignment padding uninitialised; one pass through the
        rosbags codec zeroes it, so that the same input gives the same output bytes.
        """
        from rclpy.serialization import serialize_message

        msgtype = self.writer.topics[topic]
        decoded = self.writer.typestore.deserialize_cdr(serialize_message(message), msgtype)
        self.writer.write(topic, log_time_ns, decoded)

    def finish(self, *, interrupted: bool) -> None:
        """Count what the synchroniser still holds, and what was never read."""
        s = self.summary
        self.sync.drop_held()  # a pair still waiting for camera_info (through on_problem)
        drops = Counter(self.sync.drops.snapshot())
        queued_left = self.sync.queued
        drops['no_partner'] += queued_left
        if interrupted:
            drops['not_read'] += s.left_in_bag - s.left_images
        s.skipped.update(+drops)
        right = Counter(self.sync.right_drops.snapshot())
        # Right images still waiting for a partner at the end of the bag.
        right['no_partner'] += s.right_images - self.pairs_completed - sum(right.values())
        s.right_unpaired.update(+right)


def process_bag(
    in_path: str | Path,
    out_path: str | Path,
    *,
    pipeline: StereoPipeline,
    topics: TopicNames | None = None,
    outputs: OutputTopics | None = None,
    storage: str = 'mcap',
    overwrite: bool = False,
    copy_inputs: bool = False,
    approximate_sync: bool = False,
    sync_tolerance_s: float = 0.0,
    queue_size: int = 5,
    progress: bool = False,
    handle_signals: bool = False,
) -> ProcessSummary:
    """Process every stereo pair of ``in_path`` into the new bag ``out_path``.

    Missing or mistyped input topics, an unreadable input and an existing output (unless
    ``overwrite``) raise :class:`BagError` before anything is written. A corrupt input
    found part-way raises :class:`BagError` too, after the output has been closed.
    """
    in_path, out_path = Path(in_path), Path(out_path)
    topics = topics or TopicNames()
    outputs = outputs or OutputTopics()
    _check_paths(in_path, out_path)
    summary = ProcessSummary()
    stop = _StopRequest()
    started = time.monotonic()
    with BagReader(in_path) as bag:
        bag.require_topics(topics.as_tuple())
        _check_types(bag, topics)
        summary.left_in_bag = bag.message_counts.get(topics.left, 0)
        with BagWriter(out_path, storage=storage, overwrite=overwrite) as writer:
            run = _Processor(bag, writer, topics=topics, outputs=outputs, pipeline=pipeline,
                             summary=summary, copy_inputs=copy_inputs,
                             approximate_sync=approximate_sync,
                             sync_tolerance_s=sync_tolerance_s, queue_size=queue_size)
            run.declare()
            bar = _progress_bar(summary.left_in_bag) if progress else None
            failure: BagError | None = None
            signals = _stop_on_signals(stop) if handle_signals else _nothing()
            try:
                with signals:
                    for message in bag.messages(run.read_topics):
                        if stop.requested:
                            break
                        summary.messages_read += 1
                        summary.stopped_at_ns = message.log_time_ns
                        if run.feed(message) and bar is not None:
                            bar.update(1)
            except BagError as exc:
                failure = exc
            finally:
                if bar is not None:
                    bar.close()
            summary.interrupted = stop.requested
            run.finish(interrupted=stop.requested or failure is not None)
            summary.elapsed_s = time.monotonic() - started
    if failure is not None:
        raise BagError(
            f'{failure}; {out_path} holds the {summary.processed} pairs processed before it'
        )
    return summary


@contextmanager
def _nothing() -> Iterator[None]:
    yield


def _progress_bar(total: int) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc='process', unit='pair', file=sys.stderr,
                dynamic_ncols=True)


def configure_parser(parser: argparse.ArgumentParser) -> None:
    defaults = node_params.defaults()
    parser.add_argument('input', type=Path, help='rosbag2 directory, .mcap or .db3 file')
    parser.add_argument('output', type=Path, help='rosbag2 directory to create')
    add_topic_arguments(parser, image_default=' or /compressed as in the bag; image_raw with '
                        '--rectify')
    model = parser.add_argument_group('network (stereo_node parameters of the same name)')
    model.add_argument('--model', choices=node_params.spec('model').choices,
                       default=defaults['model'])
    model.add_argument('--weights', default=defaults['weights'] or None,
                       help='weights file (default: the shipped weights of --model)')
    model.add_argument('--max-disparity', type=int, default=defaults['max_disparity'],
                       metavar='PX', help=f'({defaults["max_disparity"]})')
    model.add_argument('--min-disparity', type=int, default=defaults['min_disparity'],
                       metavar='PX', help=f'({defaults["min_disparity"]})')
    model.add_argument('--input-scale', type=float, default=defaults['input_scale'],
                       help=f'({defaults["input_scale"]:g})')
    model.add_argument('--confidence-threshold', type=float,
                       default=defaults['confidence_threshold'],
                       help=f'({defaults["confidence_threshold"]:g})')
    model.add_argument('--device', default=defaults['device'], help='auto, cpu, cuda or cuda:N')
    model.add_argument('--precision', choices=node_params.spec('precision').choices,
                       default=defaults['precision'])
    model.add_argument('--threads', type=int, default=defaults['threads'],
                       help='PyTorch CPU threads (0: PyTorch default)')
    model.add_argument('--backend', choices=node_params.spec('backend').choices,
                       default=defaults['backend'],
                       help="where the network's forward runs (stereo_node's backend)")
    model.add_argument('--no-sgbm-fusion', action='store_true',
                       help="the network alone (sgbm_fusion: false): without the choice of "
                            "SGBM's disparity the weights may hold")
    model.add_argument('--rectify', action='store_true',
                       help='the images are raw camera images: rectify them from their '
                            'camera_info first (rectify: true)')
    sync = parser.add_argument_group('synchronisation (as stereo_node)')
    sync.add_argument('--approximate-sync', action='store_true',
                      default=defaults['approximate_sync'])
    sync.add_argument('--sync-tolerance', type=float, metavar='SECONDS',
                      default=defaults['approximate_sync_tolerance_seconds'],
                      help='approximate_sync_tolerance_seconds')
    sync.add_argument('--queue-size', type=int, default=defaults['queue_size'])
    out = parser.add_argument_group('output')
    out.add_argument('--storage', choices=tuple(STORAGES), default='mcap')
    out.add_argument('--disparity-topic', default='/disparity', metavar='TOPIC')
    out.add_argument('--confidence', nargs='?', const='/confidence', metavar='TOPIC',
                     help='also write the confidence map (on /confidence by default)')
    out.add_argument('--depth', nargs='?', const='/depth', metavar='TOPIC',
                     help='also write depth in metres (on /depth by default)')
    out.add_argument('--points', nargs='?', const='/points2', metavar='TOPIC',
                     help='also write the point cloud, sensor_msgs/PointCloud2 (on /points2 '
                          'by default)')
    out.add_argument('--points-max-depth', type=float, metavar='METRES',
                     default=defaults['points_max_depth'],
                     help='points farther than this are NaN (points_max_depth; 0: no limit)')
    out.add_argument('--copy-inputs', action='store_true',
                     help='copy every topic of the input (ground truth included) into the output')
    out.add_argument('--overwrite', action='store_true', help='replace an existing output bag')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')


def parameter_values(args: argparse.Namespace) -> dict[str, Any]:
    """The ``stereo_node`` parameter values that the command line stands for (validated)."""
    values = node_params.defaults()
    values.update(
        model=args.model,
        weights=args.weights or '',
        device=args.device,
        precision=args.precision,
        threads=args.threads,
        sgbm_fusion=not args.no_sgbm_fusion,
        backend=args.backend,
        rectify=args.rectify,
        points_max_depth=args.points_max_depth,
        max_disparity=args.max_disparity,
        min_disparity=args.min_disparity,
        input_scale=args.input_scale,
        confidence_threshold=args.confidence_threshold,
        approximate_sync=args.approximate_sync,
        approximate_sync_tolerance_seconds=args.sync_tolerance,
        queue_size=args.queue_size,
    )
    reason = node_params.validate(values)
    if reason is not None:
        raise BagError(reason)
    return values


def run(args: argparse.Namespace) -> int:
    values = parameter_values(args)
    # Fail on the bag (missing topics, existing output) before loading a network.
    _check_paths(args.input, args.output)
    with BagReader(args.input) as bag:
        topics = input_topics(bag, args)
        bag.require_topics(topics.as_tuple())
        _check_types(bag, topics)
    if args.output.exists() and not args.overwrite:
        raise BagError(f'{args.output}: exists already; pass --overwrite to replace it')
    if not args.output.parent.is_dir():
        raise BagError(f'{args.output}: parent directory {args.output.parent} does not exist')
    outputs = OutputTopics(args.disparity_topic, args.confidence, args.depth, args.points)
    for topic in outputs.as_tuple():
        if topic is not None and not topic.startswith('/'):
            raise BagError(f'output topic {topic!r} must be absolute (start with /)')

    warnings: dict[str, str] = {}

    def on_warning(key: str, message: str) -> None:
        warnings.setdefault(key, message)

    pipeline = build_pipeline(values, on_warning=on_warning)
    summary = process_bag(
        args.input,
        args.output,
        pipeline=pipeline,
        topics=topics,
        outputs=outputs,
        storage=args.storage,
        overwrite=args.overwrite,
        copy_inputs=args.copy_inputs,
        approximate_sync=values['approximate_sync'],
        sync_tolerance_s=values['approximate_sync_tolerance_seconds'],
        queue_size=values['queue_size'],
        progress=not args.no_progress,
        handle_signals=True,
    )
    summary.camera_warnings = {**warnings, **summary.camera_warnings}
    for line in summary.lines(args.output):
        print(f'acv-bag process: {line}', file=sys.stderr)
    beyond = pipeline.beyond_trained_range()
    if beyond is not None:
        print(f'acv-bag process: warning: {beyond}', file=sys.stderr)
    return EXIT_INTERRUPTED if summary.interrupted else 0
