"""Message factories, a deterministic matcher and DDS helpers for the node tests.

Imported by the other test modules (pytest puts this folder on ``sys.path``); it holds no tests.
"""

from __future__ import annotations

import array
import math
import os
import random
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]

# A realistic rectified calibration (KITTI-like): fx, different principal points, Tx != 0.
FX = 120.0
CY = 40.0
CX_LEFT = 82.0
CX_RIGHT = 79.0
BASELINE_M = 0.54


def stamp(ns: int) -> SimpleNamespace:
    return SimpleNamespace(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def header(ns: int, frame_id: str = 'left_optical') -> SimpleNamespace:
    return SimpleNamespace(stamp=stamp(ns), frame_id=frame_id)


def plain_image(
    pixels: np.ndarray, encoding: str, ns: int = 0, *, data: Any = None, step: int | None = None
) -> SimpleNamespace:
    """A duck-typed Image (like a rosbags dataclass) holding ``pixels``."""
    height, width = pixels.shape[:2]
    raw = np.ascontiguousarray(pixels)
    return SimpleNamespace(
        header=header(ns),
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=0,
        step=raw.strides[0] if step is None else step,
        data=raw.reshape(-1).view(np.uint8) if data is None else data,
    )


def plain_compressed(pixels: np.ndarray, encoding: str, compression: str, ns: int = 0,
                     ) -> SimpleNamespace:
    """A duck-typed CompressedImage (like a rosbags dataclass), as image_transport writes it."""
    from acv_ros.conversions import compress_image

    fmt, data = compress_image(pixels, encoding, compression)
    return SimpleNamespace(header=header(ns), format=fmt, data=data)


def projection(cx: float, tx: float, *, fx: float = FX, cy: float = CY) -> list[float]:
    return [fx, 0.0, cx, tx, 0.0, fx, cy, 0.0, 0.0, 0.0, 1.0, 0.0]


def plain_infos(
    width: int,
    height: int,
    *,
    fx: float = FX,
    baseline_m: float = BASELINE_M,
    cx_left: float = CX_LEFT,
    cx_right: float = CX_RIGHT,
) -> tuple[SimpleNamespace, SimpleNamespace]:
    left = SimpleNamespace(
        header=header(0), width=width, height=height, p=np.array(projection(cx_left, 0.0, fx=fx))
    )
    right = SimpleNamespace(
        header=header(0, 'right_optical'),
        width=width,
        height=height,
        p=np.array(projection(cx_right, -fx * baseline_m, fx=fx)),
    )
    return left, right


def ros_image(pixels: np.ndarray, encoding: str, ns: int, frame_id: str = 'left_optical') -> Any:
    """An rclpy ``sensor_msgs/msg/Image`` (``data`` assigned as ``array('B')``)."""
    from sensor_msgs.msg import Image

    msg = Image()
    msg.header.stamp.sec = ns // 1_000_000_000
    msg.header.stamp.nanosec = ns % 1_000_000_000
    msg.header.frame_id = frame_id
    raw = np.ascontiguousarray(pixels)
    msg.height, msg.width = pixels.shape[:2]
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = raw.strides[0]
    buffer = array.array('B')
    buffer.frombytes(raw.tobytes())
    msg.data = buffer
    return msg


def ros_infos(width: int, height: int, ns: int = 0, **kwargs: Any) -> tuple[Any, Any]:
    """rclpy ``CameraInfo`` messages of the realistic calibration."""
    from sensor_msgs.msg import CameraInfo

    plain = plain_infos(width, height, **kwargs)
    out = []
    for side, src in zip(('left_optical', 'right_optical'), plain, strict=True):
        msg = CameraInfo()
        msg.header.stamp.sec = ns // 1_000_000_000
        msg.header.stamp.nanosec = ns % 1_000_000_000
        msg.header.frame_id = side
        msg.width, msg.height = width, height
        msg.p = [float(v) for v in src.p]
        out.append(msg)
    return out[0], out[1]


# --- raw camera images: a known calibration, and images distorted through it ---------------

#: Distortion coefficients of the raw test cameras, per ROS distortion model.
DISTORTIONS = {
    'plumb_bob': (-0.15, 0.05, 0.002, -0.001, 0.0),
    'rational_polynomial': (-0.1, 0.02, 0.001, 0.001, 0.0, 0.05, 0.01, 0.0),
    'equidistant': (-0.05, 0.01, 0.0, 0.0),
}


def raw_infos(
    width: int, height: int, *, model: str = 'plumb_bob', fx: float = FX,
    baseline_m: float = BASELINE_M, cx_left: float = CX_LEFT, cx_right: float = CX_RIGHT,
    cy: float = CY,
) -> tuple[SimpleNamespace, SimpleNamespace]:
    """CameraInfo-likes of a raw stereo camera: each view rotated and distorted (``model``),
    with intrinsics K other than its rectified P; the P matrices are those of
    :func:`plain_infos`."""
    rotations = {'left': (0.6, -0.8, 0.3), 'right': (-0.5, 0.7, -0.2)}  # degrees
    intrinsics = {'left': (1.04, 1.03, 3.0, -2.0), 'right': (1.02, 1.05, -2.0, 1.5)}
    out = []
    for side, cx, tx in (('left', cx_left, 0.0), ('right', cx_right, -fx * baseline_m)):
        r = cv2.Rodrigues(np.radians(rotations[side]))[0]
        sx, sy, dx, dy = intrinsics[side]
        k = np.array([fx * sx, 0.0, cx + dx, 0.0, fx * sy, cy + dy, 0.0, 0.0, 1.0])
        out.append(SimpleNamespace(
            header=header(0, f'{side}_optical'), width=width, height=height,
            distortion_model=model, d=np.array(DISTORTIONS[model]), k=k, r=r.reshape(-1),
            p=np.array(projection(cx, tx, fx=fx, cy=cy)), binning_x=0, binning_y=0,
        ))
    return out[0], out[1]


def distort(rectified: np.ndarray, info: Any) -> np.ndarray:
    """The raw camera image whose rectification through ``info`` is ``rectified``.

    Each raw pixel takes the rectified pixel it maps to (``cv2.undistortPoints`` with ``R`` and
    ``P``: the inverse of the rectification maps), so rectifying gives ``rectified`` back up to
    interpolation and the border.
    """
    height, width = rectified.shape[:2]
    k, r = np.reshape(info.k, (3, 3)), np.reshape(info.r, (3, 3))
    p = np.reshape(info.p, (3, 4))[:, :3]
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    raw = np.stack([u, v], axis=-1).reshape(-1, 1, 2)
    undistort = cv2.fisheye.undistortPoints if info.distortion_model == 'equidistant' else (
        cv2.undistortPoints)
    where = undistort(raw, k, np.asarray(info.d), R=r, P=p).reshape(height, width, 2)
    where = where.astype(np.float32)
    return cv2.remap(rectified, where[..., 0], where[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REFLECT)


def ros_info(plain: Any, ns: int) -> Any:
    """An rclpy ``CameraInfo`` with every field of a CameraInfo-like ``plain``."""
    from sensor_msgs.msg import CameraInfo

    msg = CameraInfo()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)
    msg.header.frame_id = plain.header.frame_id
    msg.width, msg.height = plain.width, plain.height
    msg.distortion_model = plain.distortion_model
    msg.d = [float(v) for v in plain.d]
    for name in ('k', 'r', 'p'):
        setattr(msg, name, [float(v) for v in getattr(plain, name)])
    return msg


def ros_compressed(pixels: np.ndarray, encoding: str, compression: str, ns: int,
                   frame_id: str = 'left_optical') -> Any:
    """An rclpy ``sensor_msgs/msg/CompressedImage`` as image_transport would publish it."""
    from sensor_msgs.msg import CompressedImage

    from acv_ros.conversions import compress_image, to_uint8_buffer

    fmt, data = compress_image(pixels, encoding, compression)
    msg = CompressedImage(format=fmt)
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)
    msg.header.frame_id = frame_id
    msg.data = to_uint8_buffer(data)
    return msg


def textured_pair(
    height: int, width: int, shift_px: int, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """An RGB random texture and the same shifted left by ``shift_px`` (constant disparity)."""
    rng = np.random.default_rng(seed)
    wide = rng.integers(0, 256, size=(height, width + shift_px, 3), dtype=np.uint8)
    left = np.ascontiguousarray(wide[:, shift_px:])
    right = np.ascontiguousarray(wide[:, :width])
    return left, right


@dataclass(frozen=True)
class FakeResult:
    disparity: np.ndarray
    confidence: np.ndarray
    valid: np.ndarray
    max_disparity_px: float
    network_max_disparity_px: float
    inference_ms: float


class RampMatcher:
    """A deterministic stand-in for StereoMatcher: disparity = column index / 4.

    Records the arguments of each call; ``delay_s`` simulates slow inference. Like weights
    trained at 192 px only, it runs over 192 px for any request up to that.
    """

    variant = 'ramp'
    device = 'cpu'
    precision = 'fp32'

    def __init__(self, delay_s: float = 0.0) -> None:
        self.delay_s = delay_s
        self.calls: list[dict[str, Any]] = []

    def beyond_trained_range(self, max_disparity_px: float, input_scale: float) -> str | None:
        needed = math.ceil(max_disparity_px * input_scale)
        return f'over {needed} px, trained 192' if needed > 192 else None

    def match(
        self,
        left: np.ndarray,
        right: np.ndarray,
        *,
        color_order: str = 'rgb',
        max_disparity_px: int | None = None,
        input_scale: float | None = None,
    ) -> FakeResult:
        assert left.shape == right.shape
        self.calls.append(
            {
                'shape': left.shape,
                'dtype': left.dtype,
                'color_order': color_order,
                'max_disparity_px': max_disparity_px,
                'input_scale': input_scale,
                'left': left,
            }
        )
        if self.delay_s:
            time.sleep(self.delay_s)
        height, width = left.shape[:2]
        max_disp = 192 if max_disparity_px is None else max_disparity_px
        disparity = np.tile(np.arange(width, dtype=np.float32) / 4.0, (height, 1))
        confidence = np.tile(np.linspace(0.0, 1.0, width, dtype=np.float32), (height, 1))
        return FakeResult(
            disparity=disparity,
            confidence=confidence,
            valid=disparity <= max_disp,
            max_disparity_px=float(max_disp),
            network_max_disparity_px=float(max(max_disp, 192)),
            inference_ms=1.0,
        )


# --- DDS helpers -------------------------------------------------------------------------


def random_domain_id() -> int:
    """A domain in 0..101 (ports stay valid) away from the default 0, per test module."""
    return random.SystemRandom().randint(1, 101)


def ros_env(domain_id: int, **extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    env['PYTHONUNBUFFERED'] = '1'
    env['OMP_NUM_THREADS'] = '1'
    env.update(extra)
    return env


def wait_for(predicate: Callable[[], bool], timeout_s: float, spin: Callable[[], None]) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        spin()
    return predicate()


def start_node_process(
    domain_id: int,
    params: dict[str, Any],
    *,
    node_name: str = 'stereo_node',
    executable: list[str] | None = None,
    env: dict[str, str] | None = None,
    log_path: Path | None = None,
    extra_args: list[str] | None = None,
) -> subprocess.Popen[bytes]:
    """Start ``stereo_node`` in its own process with ``-p`` overrides."""
    command = executable or [sys.executable, '-m', 'acv_ros.node']
    args = [*command, '--ros-args', '-r', f'__node:={node_name}', *(extra_args or [])]
    for name, value in params.items():
        shown = str(value).lower() if isinstance(value, bool) else value
        if isinstance(value, str):
            shown = value if value else "''"
        args += ['-p', f'{name}:={shown}']
    out = open(log_path, 'wb') if log_path is not None else subprocess.DEVNULL  # noqa: SIM115
    return subprocess.Popen(
        args,
        env=env if env is not None else ros_env(domain_id),
        stdout=out,
        stderr=subprocess.STDOUT,
        cwd=str(REPO),
    )


def make_random_weights(
    path: Path, variant: str = 'acvnet_fast', max_disparity_px: int = 192
) -> Path:
    """A strict-loadable weights file of randomly initialised ``variant`` (no training)."""
    import torch

    from acv_core.inference.weights import WeightsMetadata, save_weights
    from acv_core.nets.builder import build_model

    torch.manual_seed(0)
    model = build_model(variant, max_disparity_px=max_disparity_px)
    save_weights(
        path,
        model,
        WeightsMetadata(
            variant=variant,
            max_disparity_px=max_disparity_px,
            training_data='none (random initialisation, for tests)',
            version='test',
            extra={},
        ),
    )
    return path


def parameter_value(value: Any) -> Any:
    """An ``rcl_interfaces/ParameterValue`` holding ``value`` with its ROS type."""
    from rcl_interfaces.msg import ParameterType, ParameterValue

    if isinstance(value, bool):
        return ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=value)
    if isinstance(value, int):
        return ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=value)
    if isinstance(value, float):
        return ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
    return ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=str(value))


def stamp_ns(msg: Any) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


class DdsPeer:
    """The test side of a stereo node: input publishers, output subscribers, parameter clients.

    ``namespace`` is the node's namespace and ``node_name`` its name; ``extra_nodes`` are
    spun by the same background executor (a StereoNode in this process). ``image_topics``
    are the node's two image inputs (CompressedImage where they end in ``/compressed``,
    written with ``compression`` by :meth:`publish_pair`); ``calibration``, when set, is the
    pair of CameraInfo-likes :meth:`publish_pair` publishes.
    """

    OUTPUTS = ('disparity', 'depth', 'confidence', 'points2')

    def __init__(
        self,
        context: Any,
        namespace: str,
        node_name: str = 'stereo_node',
        *,
        extra_nodes: tuple[Any, ...] = (),
        image_topics: tuple[str, str] = ('left/image_rect', 'right/image_rect'),
        compression: str = 'jpeg',
    ) -> None:
        import threading

        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rcl_interfaces.srv import GetParameters, SetParameters
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import qos_profile_sensor_data
        from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
        from stereo_msgs.msg import DisparityImage

        self.namespace = namespace
        self.status_name = f'{namespace}/{node_name}: stereo matching'
        self.node = rclpy.create_node(f'peer_{namespace.strip("/")}', context=context)
        self.executor = SingleThreadedExecutor(context=context)
        for node in (*extra_nodes, self.node):
            self.executor.add_node(node)
        self.lock = threading.Lock()
        self.received: dict[str, list[tuple[float, Any]]] = {
            topic: [] for topic in (*self.OUTPUTS, 'diagnostics')
        }
        self.published_stamps: list[int] = []
        self.image_topics = image_topics
        self.compression = compression
        self.calibration: tuple[Any, Any] | None = None
        image_kind = CompressedImage if image_topics[0].endswith('/compressed') else Image
        self.pubs = {
            topic: self.node.create_publisher(
                kind, f'{namespace}/{topic}', qos_profile_sensor_data
            )
            for topic, kind in (
                (image_topics[0], image_kind), (image_topics[1], image_kind),
                ('left/camera_info', CameraInfo), ('right/camera_info', CameraInfo),
            )
        }
        for topic, kind in zip(self.OUTPUTS, (DisparityImage, Image, Image, PointCloud2),
                               strict=True):
            self.node.create_subscription(kind, f'{namespace}/{topic}', self._keep(topic), 10)
        self.node.create_subscription(
            DiagnosticArray, '/diagnostics', self._keep('diagnostics'), 10
        )
        service = f'{namespace}/{node_name}'
        self.set_client = self.node.create_client(SetParameters, f'{service}/set_parameters')
        self.get_client = self.node.create_client(GetParameters, f'{service}/get_parameters')
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _keep(self, topic: str) -> Callable[[Any], None]:
        def keep(msg: Any) -> None:
            with self.lock:
                self.received[topic].append((time.time(), msg))
        return keep

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def messages(self, topic: str) -> list[Any]:
        with self.lock:
            return [msg for _, msg in self.received[topic]]

    def count(self, topic: str) -> int:
        with self.lock:
            return len(self.received[topic])

    @staticmethod
    def wait(predicate: Callable[[], Any], timeout_s: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(0.01)
        return bool(predicate())

    def connected(self) -> bool:
        return (
            all(p.get_subscription_count() > 0 for p in self.pubs.values())
            and self.node.count_publishers(f'{self.namespace}/disparity') > 0
            and self.node.count_publishers(f'{self.namespace}/depth') > 0
            and self.set_client.service_is_ready()
            and self.get_client.service_is_ready()
        )

    def publish_pair(
        self,
        ns: int,
        left: np.ndarray,
        right: np.ndarray | None = None,
        encoding: str = 'bgr8',
        *,
        infos: bool = True,
    ) -> None:
        right = left if right is None else right
        height, width = left.shape[:2]
        self.published_stamps.append(ns)
        if infos:
            if self.calibration is None:
                left_info, right_info = ros_infos(width, height, ns)
            else:
                left_info, right_info = (ros_info(info, ns) for info in self.calibration)
            self.pubs['left/camera_info'].publish(left_info)
            self.pubs['right/camera_info'].publish(right_info)
        left_topic, right_topic = self.image_topics
        self.pubs[left_topic].publish(self.image_message(left, encoding, ns, 'cam_left_optical'))
        self.pubs[right_topic].publish(
            self.image_message(right, encoding, ns, 'cam_right_optical'))

    def image_message(self, pixels: np.ndarray, encoding: str, ns: int, frame_id: str) -> Any:
        """An Image, or a CompressedImage when the node takes those."""
        if self.image_topics[0].endswith('/compressed'):
            return ros_compressed(pixels, encoding, self.compression, ns, frame_id)
        return ros_image(pixels, encoding, ns, frame_id)

    def publish_until(
        self, predicate: Callable[[], Any], publish: Callable[[int], None],
        *, period_s: float = 0.25, timeout_s: float = 30.0,
    ) -> bool:
        """Publish (a new stamp each attempt: a repeated one is stale) until ``predicate``."""
        deadline = time.monotonic() + timeout_s
        attempt = 0
        while time.monotonic() < deadline:
            publish(attempt)
            attempt += 1
            if self.wait(predicate, period_s):
                return True
        return False

    def request_disparity(
        self, first_ns: int, left: np.ndarray, right: np.ndarray | None = None,
        encoding: str = 'bgr8', *, period_s: float = 0.5, timeout_s: float = 90.0,
    ) -> tuple[list[int], Any]:
        """Publish new stamps until the disparity of one of them arrives: (stamps, msg)."""
        stamps: list[int] = []

        def answer() -> Any:
            for msg in self.messages('disparity'):
                if stamp_ns(msg) in stamps:
                    return msg
            return None

        def publish(attempt: int) -> None:
            stamps.append(first_ns + attempt)
            self.publish_pair(stamps[-1], left, right, encoding)

        assert self.publish_until(
            lambda: answer() is not None, publish, period_s=period_s, timeout_s=timeout_s
        ), 'no disparity received'
        return stamps, answer()

    def set_params(self, **values: Any) -> list[Any]:
        from rcl_interfaces.msg import Parameter as ParameterMsg
        from rcl_interfaces.srv import SetParameters

        request = SetParameters.Request()
        for name, value in values.items():
            request.parameters.append(ParameterMsg(name=name, value=parameter_value(value)))
        future = self.set_client.call_async(request)
        assert self.wait(future.done, 30.0), 'set_parameters timed out'
        return list(future.result().results)

    def get_param(self, name: str) -> Any:
        from rcl_interfaces.msg import ParameterType
        from rcl_interfaces.srv import GetParameters

        future = self.get_client.call_async(GetParameters.Request(names=[name]))
        assert self.wait(future.done, 30.0), 'get_parameters timed out'
        value = future.result().values[0]
        return {
            ParameterType.PARAMETER_INTEGER: value.integer_value,
            ParameterType.PARAMETER_DOUBLE: value.double_value,
            ParameterType.PARAMETER_BOOL: value.bool_value,
            ParameterType.PARAMETER_STRING: value.string_value,
        }[value.type]

    def latest_status(self) -> dict[str, str] | None:
        """The key/values of the node's newest /diagnostics status."""
        for diagnostics in reversed(self.messages('diagnostics')):
            for status in diagnostics.status:
                if status.name == self.status_name:
                    return {kv.key: kv.value for kv in status.values}
        return None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.executor.shutdown()
        self.node.destroy_node()


def check_disparity_fields(
    msg: Any, *, height: int, width: int, max_disparity_px: float, min_disparity: float = 0.0,
    frame_id: str = 'cam_left_optical',
) -> np.ndarray:
    """Assert every DisparityImage field for the realistic calibration; returns the values."""
    import pytest

    offset = CX_LEFT - CX_RIGHT
    assert msg.header.frame_id == frame_id
    assert msg.image.header == msg.header
    assert (msg.image.encoding, msg.image.is_bigendian) == ('32FC1', 0)
    assert (msg.image.height, msg.image.width, msg.image.step) == (height, width, 4 * width)
    assert msg.f == FX
    assert msg.t == pytest.approx(BASELINE_M)
    assert msg.min_disparity == min_disparity
    assert msg.max_disparity == pytest.approx(max_disparity_px - offset)
    assert 0.0 < msg.delta_d <= 1.0
    window = msg.valid_window
    assert (window.x_offset, window.y_offset, window.width, window.height) == (0, 0, width, height)
    disparity = np.frombuffer(msg.image.data, dtype='<f4').reshape(height, width)
    assert np.isfinite(disparity).all()
    invalid = disparity < msg.min_disparity
    # One value for invalid pixels, strictly below min_disparity; valid ones within range.
    assert np.all(disparity[invalid] == msg.min_disparity - 1.0)
    assert np.all(disparity[~invalid] <= msg.max_disparity + 1e-3)
    return disparity


def check_depth(depth_msg: Any, disparity_msg: Any, disparity: np.ndarray) -> None:
    """Depth shares the header and is f t / d where d > 0, NaN elsewhere."""
    assert depth_msg.header == disparity_msg.header
    assert depth_msg.encoding == '32FC1'
    depth = np.frombuffer(depth_msg.data, dtype='<f4').reshape(disparity.shape)
    positive = disparity > 0
    np.testing.assert_allclose(depth[positive], FX * BASELINE_M / disparity[positive], rtol=1e-5)
    assert np.isnan(depth[~positive]).all()
