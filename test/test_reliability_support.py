"""Message specs, an in-process node harness, planted pickles and socket listings for the
reliability tests.

Imported by the test_reliability_* modules (pytest puts this folder on ``sys.path``); it
holds no tests. Run as a script it is the 30 Hz publisher of the load test (see
:func:`publisher_main`), a process of its own so that it can load the shared-memory DDS
profile without changing the test process.
"""

from __future__ import annotations

import argparse
import array
import json
import math
import os
import pickle
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

# Run as a script, the folder of the other test helpers is not on the path yet.
sys.path.insert(0, str(Path(__file__).resolve().parent))

from test_node_support import (
    BASELINE_M,
    CX_LEFT,
    CX_RIGHT,
    FX,
    DdsPeer,
    projection,
)

NS = 1_000_000_000


# --- neutral message specs: one description, built as rclpy or rosbags messages ----------


@dataclass(frozen=True)
class ImageSpec:
    """The fields of a ``sensor_msgs/Image``, whatever they say (valid or not)."""

    encoding: str
    height: int
    width: int
    step: int
    data: bytes
    is_bigendian: int = 0
    frame_id: str = 'cam_left_optical'

    @classmethod
    def of(cls, pixels: np.ndarray, encoding: str, **changes: Any) -> ImageSpec:
        """The consistent message for ``pixels`` (rows packed), then ``changes`` applied."""
        raw = np.ascontiguousarray(pixels)
        height, width = raw.shape[:2]
        fields: dict[str, Any] = {
            'encoding': encoding, 'height': height, 'width': width, 'step': raw.strides[0],
            'data': raw.tobytes(),
        }
        fields.update(changes)
        return cls(**fields)


@dataclass(frozen=True)
class CompressedSpec:
    """The fields of a ``sensor_msgs/CompressedImage``, whatever they say (valid or not)."""

    format: str
    data: bytes
    frame_id: str = 'cam_left_optical'

    @classmethod
    def of(cls, pixels: np.ndarray, encoding: str, compression: str,
           **changes: Any) -> CompressedSpec:
        """As image_transport compresses ``pixels``, then ``changes`` applied."""
        from acv_ros.conversions import compress_image

        fmt, data = compress_image(pixels, encoding, compression)
        fields: dict[str, Any] = {'format': fmt, 'data': data.tobytes()}
        fields.update(changes)
        return cls(**fields)


@dataclass(frozen=True)
class InfoSpec:
    """The fields of a ``sensor_msgs/CameraInfo`` that the pipeline reads (``k`` None: the
    left 3x3 of ``p``; the defaults describe a camera without distortion)."""

    width: int
    height: int
    p: tuple[float, ...]
    frame_id: str = 'cam_left_optical'
    distortion_model: str = 'plumb_bob'
    d: tuple[float, ...] = (0.0,) * 5
    k: tuple[float, ...] | None = None
    r: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)

    @property
    def k_values(self) -> tuple[float, ...]:
        if self.k is not None:
            return self.k
        p = self.p
        return (p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]) if len(p) == 12 else ()


def good_infos(width: int, height: int, *, baseline_m: float = BASELINE_M,
               fx: float = FX) -> tuple[InfoSpec, InfoSpec]:
    """The realistic calibration of the node tests (different cx, Tx != 0)."""
    return (
        InfoSpec(width, height, tuple(projection(CX_LEFT, 0.0, fx=fx)), 'cam_left_optical'),
        InfoSpec(width, height, tuple(projection(CX_RIGHT, -fx * baseline_m, fx=fx)),
                 'cam_right_optical'),
    )


def rclpy_image(spec: ImageSpec, stamp_ns: int) -> Any:
    from sensor_msgs.msg import Image

    msg = Image()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), NS)
    msg.header.frame_id = spec.frame_id
    msg.height, msg.width, msg.step = spec.height, spec.width, spec.step
    msg.encoding = spec.encoding
    msg.is_bigendian = spec.is_bigendian
    buffer = array.array('B')
    buffer.frombytes(spec.data)
    msg.data = buffer
    return msg


def rclpy_compressed(spec: CompressedSpec, stamp_ns: int) -> Any:
    from sensor_msgs.msg import CompressedImage

    msg = CompressedImage(format=spec.format)
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), NS)
    msg.header.frame_id = spec.frame_id
    buffer = array.array('B')
    buffer.frombytes(spec.data)
    msg.data = buffer
    return msg


def rclpy_input(spec: ImageSpec | CompressedSpec, stamp_ns: int) -> Any:
    return rclpy_compressed(spec, stamp_ns) if isinstance(spec, CompressedSpec) else (
        rclpy_image(spec, stamp_ns))


def rclpy_info(spec: InfoSpec, stamp_ns: int) -> Any:
    from sensor_msgs.msg import CameraInfo

    msg = CameraInfo()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), NS)
    msg.header.frame_id = spec.frame_id
    msg.width, msg.height = spec.width, spec.height
    msg.distortion_model = spec.distortion_model
    msg.d = [float(v) for v in spec.d]
    for name, values in (('k', spec.k_values), ('r', spec.r), ('p', spec.p)):
        if len(values) == {'k': 9, 'r': 9, 'p': 12}[name]:  # rclpy refuses other lengths
            setattr(msg, name, [float(v) for v in values])
    return msg


def _rosbags_header(ts: Any, stamp_ns: int, frame_id: str) -> Any:
    sec, nanosec = divmod(int(stamp_ns), NS)
    return ts.types['std_msgs/msg/Header'](
        stamp=ts.types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec),
        frame_id=frame_id,
    )


def rosbags_image(ts: Any, spec: ImageSpec, stamp_ns: int) -> Any:
    return ts.types['sensor_msgs/msg/Image'](
        header=_rosbags_header(ts, stamp_ns, spec.frame_id), height=spec.height,
        width=spec.width, encoding=spec.encoding, is_bigendian=spec.is_bigendian,
        step=spec.step, data=np.frombuffer(spec.data, dtype=np.uint8).copy(),
    )


def rosbags_compressed(ts: Any, spec: CompressedSpec, stamp_ns: int) -> Any:
    return ts.types['sensor_msgs/msg/CompressedImage'](
        header=_rosbags_header(ts, stamp_ns, spec.frame_id), format=spec.format,
        data=np.frombuffer(spec.data, dtype=np.uint8).copy(),
    )


def rosbags_info(ts: Any, spec: InfoSpec, stamp_ns: int) -> Any:
    roi = ts.types['sensor_msgs/msg/RegionOfInterest'](
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    def fixed(values: tuple[float, ...], size: int) -> np.ndarray:
        # A fixed-size CDR array: what rclpy refuses is sent as zeros by both paths.
        return np.array(values if len(values) == size else (0.0,) * size, dtype=np.float64)

    return ts.types['sensor_msgs/msg/CameraInfo'](
        header=_rosbags_header(ts, stamp_ns, spec.frame_id), height=spec.height,
        width=spec.width, distortion_model=spec.distortion_model,
        d=np.array(spec.d, dtype=np.float64), k=fixed(spec.k_values, 9), r=fixed(spec.r, 9),
        p=fixed(spec.p, 12), binning_x=0, binning_y=0, roi=roi,
    )


@dataclass(frozen=True)
class FrameSpec:
    """One stereo frame: camera_info published first (if any), then the images present.

    ``expect`` is ``'output'`` or the reason its left image is dropped under.
    """

    name: str
    stamp_ns: int
    left: ImageSpec | CompressedSpec | None
    right: ImageSpec | CompressedSpec | None
    infos: tuple[InfoSpec, InfoSpec] | None = None
    expect: str = 'output'
    right_stamp_ns: int | None = None


#: ``damage(side, cdr) -> cdr``: changes the serialized bytes of an image before storing.
Damage = Callable[[str, bytes], bytes]
#: ``extra(writer, log_ns)``: writes more records after a frame.
Extra = Callable[[Any, int], None]


def write_frames_bag(path: Path, frames: list[FrameSpec], *, storage: str = 'mcap',
                     damage: Damage | None = None, extra: Extra | None = None,
                     rectify: bool = False) -> Any:
    """The frames as a bag on the default topics, log times in list order; returns the topics.

    A side whose images are CompressedSpec goes to ``/left/image_rect/compressed`` (or right)
    as ``sensor_msgs/CompressedImage``; with ``rectify``, ``image_raw`` instead of
    ``image_rect``.
    """
    from acv_ros.bag.io import BagWriter, TopicNames

    compressed = [any(isinstance(getattr(f, side), CompressedSpec) for f in frames)
                  for side in ('left', 'right')]
    raw = TopicNames.for_inputs(rectify=rectify)
    packed = TopicNames.for_inputs(rectify=rectify, compressed=True)
    topics = TopicNames(packed.left if compressed[0] else raw.left,
                        packed.right if compressed[1] else raw.right)
    with BagWriter(path, storage=storage) as writer:
        ts = writer.typestore
        for topic in (topics.left_info, topics.right_info):
            writer.add_topic(topic, 'sensor_msgs/msg/CameraInfo')
        for topic, is_compressed in zip((topics.left, topics.right), compressed, strict=True):
            writer.add_topic(topic, 'sensor_msgs/msg/CompressedImage' if is_compressed
                             else 'sensor_msgs/msg/Image')
        log_ns = 1_000 * NS
        for frame in frames:
            log_ns += NS // 10
            if frame.infos is not None:
                writer.write(topics.left_info, log_ns + 1,
                             rosbags_info(ts, frame.infos[0], frame.stamp_ns))
                writer.write(topics.right_info, log_ns + 2,
                             rosbags_info(ts, frame.infos[1], frame.stamp_ns))
            right_stamp = frame.stamp_ns if frame.right_stamp_ns is None else frame.right_stamp_ns
            for side, spec, stamp, topic, delay in (
                    ('left', frame.left, frame.stamp_ns, topics.left, 3),
                    ('right', frame.right, right_stamp, topics.right, 4)):
                if spec is None:
                    continue
                if isinstance(spec, CompressedSpec):
                    cdr = writer.serialize(rosbags_compressed(ts, spec, stamp),
                                           'sensor_msgs/msg/CompressedImage')
                else:
                    cdr = writer.serialize(rosbags_image(ts, spec, stamp), 'sensor_msgs/msg/Image')
                writer.write_raw(topic, log_ns + delay, cdr if damage is None else damage(
                    side, cdr))
            if extra is not None:
                extra(writer, log_ns + 5)
    return topics


# --- an in-process StereoNode with its DDS peer -------------------------------------------


class NodeHarness(DdsPeer):
    """A StereoNode (own namespace, injected matcher) spun with its peer in this process."""

    def __init__(self, context: Any, name: str, matcher: Any, **params: Any) -> None:
        from rclpy.parameter import Parameter

        from acv_ros.node import StereoNode
        from acv_ros.params import image_topic

        self.matcher = matcher
        self.stereo = StereoNode(
            name, matcher=matcher, context=context, namespace=f'/{name}_ns',
            parameter_overrides=[Parameter(k, value=v) for k, v in params.items()],
        )
        topics = tuple(image_topic(side, rectify=bool(params.get('rectify', False)),
                                   transport=str(params.get('image_transport', 'raw')))
                       for side in ('left', 'right'))
        super().__init__(context, f'/{name}_ns', name, extra_nodes=(self.stereo,),
                         image_topics=(topics[0], topics[1]))
        self.lefts_sent = 0
        self.rights_sent = 0
        assert self.wait(self.connected, 30.0), 'the node and its peer did not meet'

    def summary(self) -> Any:
        return self.stereo.stats.summary(in_progress=self.stereo.in_flight)

    def accounted(self) -> bool:
        """Every left image sent has arrived and is published, dropped or waiting."""
        s = self.summary()
        queued = self.stereo._sync.queued
        return (
            s.left_images == self.lefts_sent
            and s.right_images == self.rights_sent
            and s.in_progress == 0
            and s.left_images == s.published + s.dropped + queued
        )

    def _infos_in_place(self, infos: tuple[InfoSpec, InfoSpec]) -> bool:
        sync = self.stereo._sync
        have = (sync._left.info, sync._right.info)
        return all(
            msg is not None and msg.width == spec.width
            and np.array_equal(np.asarray(msg.p), np.asarray(spec.p), equal_nan=True)
            and msg.distortion_model == spec.distortion_model
            and all(np.array_equal(np.asarray(getattr(msg, name)), np.asarray(want),
                                   equal_nan=True)
                    for name, want in (('d', spec.d), ('k', spec.k_values), ('r', spec.r)))
            for msg, spec in zip(have, infos, strict=True)
        )

    def send(self, frame: FrameSpec, *, timeout_s: float = 20.0) -> None:
        """Publish one frame and wait until the node has accounted for it."""
        if frame.infos is not None:
            self.pubs['left/camera_info'].publish(rclpy_info(frame.infos[0], frame.stamp_ns))
            self.pubs['right/camera_info'].publish(rclpy_info(frame.infos[1], frame.stamp_ns))
            assert self.wait(lambda: self._infos_in_place(frame.infos), timeout_s), frame.name
            # A pair that waited for camera_info may be in inference now.
            assert self.wait(self.accounted, timeout_s), (frame.name, self.summary())
        right_stamp = frame.stamp_ns if frame.right_stamp_ns is None else frame.right_stamp_ns
        left_topic, right_topic = self.image_topics
        if frame.left is not None:
            self.lefts_sent += 1
            self.pubs[left_topic].publish(rclpy_input(frame.left, frame.stamp_ns))
        if frame.right is not None:
            self.rights_sent += 1
            self.pubs[right_topic].publish(rclpy_input(frame.right, right_stamp))
        assert self.wait(self.accounted, timeout_s), (frame.name, self.summary())

    def close(self) -> None:
        super().close()
        assert self.stereo.stop(5)
        self.stereo.destroy_node()


def make_context(domain_id: int) -> Any:
    import rclpy

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    return ctx


def rclpy_context() -> Iterator[Any]:
    """An rclpy context on a random domain (the body of a module-scoped fixture)."""
    import rclpy
    from test_node_support import random_domain_id

    ctx = make_context(random_domain_id())
    yield ctx
    rclpy.try_shutdown(context=ctx)


_HARNESSES = iter(range(10_000))


def harness_factory(context: Any) -> Iterator[Callable[..., NodeHarness]]:
    """``make(matcher=None, **params)`` making NodeHarness objects, closed afterwards
    (the body of a fixture)."""
    from test_node_support import RampMatcher

    made: list[NodeHarness] = []

    def make(matcher: Any = None, **params: Any) -> NodeHarness:
        # The pid keeps a concurrent run of this suite (same domain by chance) apart.
        name = f'reliability_{os.getpid()}_{next(_HARNESSES)}'
        harness = NodeHarness(context, name, matcher or RampMatcher(), **params)
        made.append(harness)
        return harness

    yield make
    for harness in made:
        harness.close()



# --- planted pickles ----------------------------------------------------------------------


class FileMarkerPayload:
    """Pickles as a call that creates ``marker``: what a planted checkpoint would run."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self) -> tuple[Any, tuple[str]]:
        return (exec, (f'open({self.marker!r}, "w").close()',))


def plant_pickle(path: Path, marker: Path, *, kind: str = 'torch') -> Path:
    """A weights file whose unpickling (without weights_only) creates ``marker``.

    ``kind``: ``'torch'`` (torch.save zip, a state dict with one poisoned entry) or
    ``'pickle'`` (a bare pickle, as the legacy ``.tar``/``.pth`` format).
    """
    payload = {'model': {'feature.weight': FileMarkerPayload(marker)}}
    if kind == 'torch':
        import torch

        torch.save(payload, path)
    else:
        path.write_bytes(pickle.dumps(payload, protocol=2))
    return path


# --- sockets of a process -----------------------------------------------------------------


@dataclass(frozen=True)
class SocketEntry:
    """One socket a process holds: its protocol, and where bound, its addresses and state."""

    protocol: str
    local: str = ''
    remote: str = ''
    state: str = ''


_TCP_STATES = {'01': 'ESTABLISHED', '02': 'SYN_SENT', '03': 'SYN_RECV', '0A': 'LISTEN',
               '06': 'TIME_WAIT', '08': 'CLOSE_WAIT'}


def _address(text: str, v6: bool) -> str:
    import ipaddress

    host, port = text.split(':')
    raw = bytes.fromhex(host)
    if v6:  # four little-endian 32-bit words
        ip = str(ipaddress.IPv6Address(b''.join(raw[i:i + 4][::-1] for i in range(0, 16, 4))))
    else:
        ip = str(ipaddress.IPv4Address(raw[::-1]))
    return f'{ip}:{int(port, 16)}'


def process_sockets(pid: int) -> list[SocketEntry]:
    """The sockets ``pid`` holds, read from /proc (no ``ss`` or ``lsof`` needed).

    The protocol comes from each descriptor's ``system.sockprotoname`` attribute (so sockets
    not bound yet count too); addresses from the /proc/<pid>/net tables.
    """
    protocols: dict[str, str] = {}
    for fd in Path(f'/proc/{pid}/fd').iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if not target.startswith('socket:['):
            continue
        try:
            name = os.getxattr(fd, 'system.sockprotoname').rstrip(b'\0').decode()
        except OSError:
            name = 'unknown'
        protocols[target[8:-1]] = name
    addresses: dict[str, tuple[str, str, str]] = {}
    for table in ('tcp', 'tcp6', 'udp', 'udp6'):
        try:
            lines = Path(f'/proc/{pid}/net/{table}').read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            if len(cols) > 9 and cols[9] in protocols:
                v6 = table.endswith('6')
                state = _TCP_STATES.get(cols[3], cols[3]) if table.startswith('tcp') else ''
                addresses[cols[9]] = (_address(cols[1], v6), _address(cols[2], v6), state)
    return [SocketEntry(name, *addresses.get(inode, ('', '', '')))
            for inode, name in sorted(protocols.items())]


def is_loopback(address: str) -> bool:
    host = address.rsplit(':', 1)[0]
    return host.startswith('127.') or host in ('::1', '::ffff:127.0.0.1')


def is_unspecified(address: str) -> bool:
    host = address.rsplit(':', 1)[0]
    return host in ('0.0.0.0', '::')


def memory_kb(pid: int) -> tuple[int, int]:
    """``(VmRSS, VmHWM)`` of ``pid`` in kB: resident memory now, and its peak so far."""
    values = {}
    for line in Path(f'/proc/{pid}/status').read_text().splitlines():
        key, _, rest = line.partition(':')
        if key in ('VmRSS', 'VmHWM'):
            values[key] = int(rest.split()[0])
    return values['VmRSS'], values['VmHWM']


# --- the load-test publisher (its own process) --------------------------------------------


def textured_kitti_pair(height: int, width: int, shift_px: int = 8) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(7)
    wide = rng.integers(0, 256, size=(height, width + shift_px, 3), dtype=np.uint8)
    return np.ascontiguousarray(wide[:, shift_px:]), np.ascontiguousarray(wide[:, :width])


def publisher_main(argv: list[str] | None = None) -> int:
    """Publish stereo pairs at ``--rate`` for ``--duration`` s after a warm-up, record the
    node's outputs and diagnostics, and write them to ``--out`` as JSON.

    Stamps are wall-clock publish times, so the age of each disparity is its arrival time
    minus its stamp (both on this machine's clock). Warm-up: pairs at 2 Hz until the first
    disparity arrives. At the end it waits for the node to finish and report.
    """
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, Image
    from stereo_msgs.msg import DisparityImage

    parser = argparse.ArgumentParser()
    parser.add_argument('--namespace', required=True)
    parser.add_argument('--width', type=int, default=1242)
    parser.add_argument('--height', type=int, default=375)
    parser.add_argument('--rate', type=float, default=30.0)
    parser.add_argument('--duration', type=float, default=60.0)
    parser.add_argument('--warmup-timeout', type=float, default=120.0)
    parser.add_argument('--out', type=Path, required=True)
    args = parser.parse_args(argv)

    rclpy.init()
    node = rclpy.create_node('load_publisher')
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    ns = args.namespace
    pubs = {
        name: node.create_publisher(kind, f'{ns}/{name}', qos_profile_sensor_data)
        for name, kind in (('left/image_rect', Image), ('right/image_rect', Image),
                           ('left/camera_info', CameraInfo), ('right/camera_info', CameraInfo))
    }
    outputs: list[tuple[float, int]] = []
    statuses: list[dict[str, str]] = []
    status_name = f'{ns}/stereo_node: stereo matching'

    def on_disparity(msg: Any) -> None:
        stamp = msg.header.stamp.sec * NS + msg.header.stamp.nanosec
        outputs.append((time.time(), stamp))

    def on_diagnostics(msg: Any) -> None:
        for status in msg.status:
            if status.name == status_name:
                statuses.append({kv.key: kv.value for kv in status.values})

    node.create_subscription(DisparityImage, f'{ns}/disparity', on_disparity, 10)
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diagnostics, 10)

    left, right = textured_kitti_pair(args.height, args.width)
    left_spec, right_spec = ImageSpec.of(left, 'bgr8'), ImageSpec.of(right, 'bgr8')
    left_msg, right_msg = rclpy_image(left_spec, 0), rclpy_image(right_spec, 0)
    right_msg.header.frame_id = 'cam_right_optical'
    infos = [rclpy_info(spec, 0) for spec in good_infos(args.width, args.height)]

    def spin_for(seconds: float) -> None:
        end = time.monotonic() + seconds
        while True:
            remaining = end - time.monotonic()
            if remaining <= 0:
                return
            executor.spin_once(timeout_sec=min(remaining, 0.005))

    def publish(stamp_ns: int) -> None:
        sec, nanosec = divmod(stamp_ns, NS)
        for msg in (*infos, left_msg, right_msg):
            msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
        pubs['left/camera_info'].publish(infos[0])
        pubs['right/camera_info'].publish(infos[1])
        pubs['left/image_rect'].publish(left_msg)
        pubs['right/image_rect'].publish(right_msg)

    report: dict[str, Any] = {}
    try:
        deadline = time.monotonic() + args.warmup_timeout
        while not all(p.get_subscription_count() > 0 for p in pubs.values()):
            assert time.monotonic() < deadline, 'the node never subscribed'
            spin_for(0.1)
        warm_sent = 0
        while not outputs:
            assert time.monotonic() < deadline, 'no disparity during warm-up'
            publish(time.time_ns())
            warm_sent += 1
            spin_for(0.5)
        spin_for(1.0)
        report['warmup_pairs'] = warm_sent
        report['warmup_outputs'] = len(outputs)
        print('load: warm', flush=True)
        sent: list[int] = []
        start = time.monotonic()
        period = 1.0 / args.rate
        while time.monotonic() - start < args.duration:
            sent.append(time.time_ns())
            publish(sent[-1])
            spin_for(max(0.0, start + len(sent) * period - time.monotonic()))
        report['sent'] = len(sent)
        report['first_sent_ns'] = sent[0]
        report['publish_s'] = time.monotonic() - start
        print('load: sent', flush=True)
        # Let the frame in progress finish and two more reports come in.
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            spin_for(0.2)
            if statuses and statuses[-1]['in_progress'] == '0' and int(
                    statuses[-1]['left_images']) >= warm_sent + len(sent) // 2:
                break
        settled = len(statuses)
        while len(statuses) < settled + 2 and time.monotonic() < deadline + 10:
            spin_for(0.2)
        report['outputs'] = outputs
        report['final_status'] = statuses[-1] if statuses else None
        report['statuses'] = len(statuses)
    finally:
        args.out.write_text(json.dumps(report))
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def finite(value: str) -> float:
    number = float(value)
    assert math.isfinite(number), value
    return number


if __name__ == '__main__':
    sys.exit(publisher_main())
