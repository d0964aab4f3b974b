"""Message factories, a deterministic matcher and DDS helpers for the node tests.

Imported by the other test modules (pytest puts this folder on ``sys.path``); it holds no tests.
"""

from __future__ import annotations

import array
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
    inference_ms: float


class RampMatcher:
    """A deterministic stand-in for StereoMatcher: disparity = column index / 4.

    Records the arguments of each call; ``delay_s`` simulates slow inference.
    """

    variant = 'ramp'
    device = 'cpu'
    precision = 'fp32'

    def __init__(self, delay_s: float = 0.0) -> None:
        self.delay_s = delay_s
        self.calls: list[dict[str, Any]] = []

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
) -> subprocess.Popen[bytes]:
    """Start ``stereo_node`` in its own process with ``-p`` overrides."""
    command = executable or [sys.executable, '-m', 'acv_ros.node']
    args = [*command, '--ros-args', '-r', f'__node:={node_name}']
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

    from acv_core.models import build_model
    from acv_core.weights import WeightsMetadata, save_weights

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
