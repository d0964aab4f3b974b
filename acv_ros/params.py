"""The parameters of ``stereo_node``: one table, one validation function.

:data:`PARAMETERS` is the single place where names, defaults, ranges, descriptions and
read-only flags are written. :func:`descriptor` turns an entry into the rclpy
``ParameterDescriptor`` (so ``ros2 param describe`` shows the range) and :func:`validate`
checks a full set of candidate values; the node calls it from the one
``on_set_parameters`` callback that it registers *before* declaring, so YAML files,
``-p`` overrides and ``ros2 param set`` go through the same checks. rclpy itself rejects
wrong types, values outside the descriptor ranges and changes to read-only parameters, each
with a reason; :func:`validate` repeats those checks (so they hold outside rclpy too) and adds
the ones a descriptor cannot express (choices, ``min_disparity < max_disparity``).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

__all__ = [
    'IMAGE_TRANSPORTS',
    'MAX_DISPARITY_LIMIT_PX',
    'PARAMETERS',
    'ParamSpec',
    'defaults',
    'descriptor',
    'image_topic',
    'spec',
    'validate',
]

# The largest disparity search range accepted; the cost volumes grow linearly with it.
MAX_DISPARITY_LIMIT_PX = 512

# The largest points_max_depth accepted, in metres (0 is "no limit").
MAX_POINTS_DEPTH_M = 1e6

VARIANT_CHOICES = ('acvnet_fast', 'acvnet')
#: Values of ``image_transport``: the input message kind, named as image_transport's plugins.
IMAGE_TRANSPORTS = ('raw', 'compressed')
PRECISION_CHOICES = ('auto', 'fp32', 'bf16', 'fp16')
BACKEND_CHOICES = ('torch', 'onnxruntime', 'openvino', 'onnxruntime-int8', 'openvino-int8',
                   'auto')
_DEVICE_PATTERN = re.compile(r'^(auto|cpu|cuda(:\d+)?)$')

ParamValue = bool | int | float | str


@dataclass(frozen=True)
class ParamSpec:
    """One node parameter: ``read_only`` ones are read at start-up only."""

    name: str
    default: ParamValue
    description: str
    read_only: bool
    int_range: tuple[int, int] | None = None
    float_range: tuple[float, float] | None = None
    choices: tuple[str, ...] | None = None
    constraints: str = ''

    @property
    def type_name(self) -> str:
        return type(self.default).__name__

    def allowed(self) -> str:
        """What values are allowed, in words (used in rejection reasons and the docs)."""
        if self.choices is not None:
            return 'one of ' + ', '.join(repr(c) for c in self.choices)
        if self.int_range is not None:
            return f'an integer in [{self.int_range[0]}, {self.int_range[1]}]'
        if self.float_range is not None:
            return f'a double in [{self.float_range[0]:g}, {self.float_range[1]:g}]'
        return f'a {self.type_name}'


PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec(
        'model',
        'acvnet_fast',
        'Network variant: acvnet_fast (real time) or acvnet (more accurate).',
        read_only=True,
        choices=VARIANT_CHOICES,
    ),
    ParamSpec(
        'weights',
        '',
        'Weights file (.safetensors, or a .ckpt/.pth/.tar/.pt state dict); empty: the '
        'weights shipped for the chosen model.',
        read_only=True,
    ),
    ParamSpec(
        'device',
        'auto',
        'Inference device: auto (CUDA if available, else CPU), cpu, cuda or cuda:N.',
        read_only=True,
        constraints='auto, cpu, cuda or cuda:N',
    ),
    ParamSpec(
        'precision',
        'auto',
        'Inference precision: auto, fp32, bf16 or fp16 (fp16 on CUDA only).',
        read_only=True,
        choices=PRECISION_CHOICES,
    ),
    ParamSpec(
        'backend',
        'torch',
        "Where the network's forward runs: torch, onnxruntime, openvino (CPU; fp32 or bf16), "
        'onnxruntime-int8, openvino-int8 or auto (the fastest installed). The runtimes export '
        'the network on the first pair of each max disparity (int8: and quantise it; up to a '
        'minute) and cache the export.',
        read_only=True,
        choices=BACKEND_CHOICES,
    ),
    ParamSpec(
        'threads',
        0,
        'CPU threads used by PyTorch for inference; 0 keeps the PyTorch default.',
        read_only=True,
        int_range=(0, 256),
    ),
    ParamSpec(
        'sgbm_fusion',
        True,
        "Keep OpenCV SGBM's disparity where the choice fitted into the weights says it is the "
        'better one (weights without one: no effect); false: the network alone, without '
        "SGBM's CPU time.",
        read_only=True,
    ),
    ParamSpec(
        'image_transport',
        'raw',
        'Input images: raw (sensor_msgs/Image) or compressed (sensor_msgs/CompressedImage, '
        'JPEG or PNG, on the image topics + /compressed as image_transport names them, e.g. '
        'left/image_rect/compressed).',
        read_only=True,
        choices=IMAGE_TRANSPORTS,
    ),
    ParamSpec(
        'rectify',
        False,
        'The inputs are raw camera images (left/image_raw, right/image_raw): rectify them '
        'first from each camera_info (K, D, R, P; plumb_bob, rational_polynomial or '
        'equidistant), the maps computed once per calibration; false: they are rectified '
        'already (left/image_rect, right/image_rect).',
        read_only=True,
    ),
    ParamSpec(
        'max_disparity',
        192,
        'Largest disparity searched, in input pixels (x_left - x_right); applies to the next '
        'pair processed. Larger values see closer objects and cost more time and memory.',
        read_only=False,
        int_range=(1, MAX_DISPARITY_LIMIT_PX),
        constraints='greater than min_disparity',
    ),
    ParamSpec(
        'min_disparity',
        0,
        'Smallest valid disparity in the rectified frame; pixels below it are invalid and '
        'published as min_disparity - 1.',
        read_only=False,
        int_range=(0, MAX_DISPARITY_LIMIT_PX - 1),
        constraints='less than max_disparity',
    ),
    ParamSpec(
        'input_scale',
        1.0,
        'Resize factor applied to the images before the network (0.5 = half width and '
        'height: faster; 2 = twice: finer disparities where they lie well below the trained '
        '192 px, at 4 times the cost); outputs stay at input resolution.',
        read_only=False,
        float_range=(0.1, 2.0),  # acv_core.inference.session.MAX_INPUT_SCALE
    ),
    ParamSpec(
        'confidence_threshold',
        0.0,
        'Pixels whose network confidence is below this are published as invalid (0 keeps '
        'every pixel the network resolved).',
        read_only=False,
        float_range=(0.0, 1.0),
    ),
    ParamSpec(
        'publish_confidence',
        True,
        'Publish the confidence map (32FC1, 0..1) on the confidence topic.',
        read_only=False,
    ),
    ParamSpec(
        'publish_depth',
        True,
        'Publish depth in metres (32FC1, NaN where invalid) on the depth topic.',
        read_only=False,
    ),
    ParamSpec(
        'publish_points',
        False,
        'Publish an organised point cloud (sensor_msgs/PointCloud2, H x W, fields x y z rgb '
        'in the left optical frame, NaN where invalid) on points2.',
        read_only=False,
    ),
    ParamSpec(
        'points_max_depth',
        0.0,
        'Points of points2 farther than this (metres) are NaN; 0 keeps every valid point.',
        read_only=False,
        float_range=(0.0, MAX_POINTS_DEPTH_M),
    ),
    ParamSpec(
        'approximate_sync',
        False,
        'Pair left and right images whose stamps differ (by at most '
        'approximate_sync_tolerance_seconds); false: identical stamps only.',
        read_only=True,
    ),
    ParamSpec(
        'approximate_sync_tolerance_seconds',
        0.0,
        'Largest stamp difference paired when approximate_sync is true; 0: the closest '
        'waiting image, however far (keep it below half the frame period).',
        read_only=True,
        float_range=(0.0, 10.0),
    ),
    ParamSpec(
        'queue_size',
        5,
        'Images kept per side while waiting for a partner.',
        read_only=True,
        int_range=(1, 100),
    ),
    ParamSpec(
        'use_system_default_qos',
        False,
        'Subscribe with the RMW default QoS instead of SensorData (best effort, keep last '
        '5), as stereo_image_proc does; qos_overrides.<topic>.subscription.* parameters '
        'refine either.',
        read_only=True,
    ),
    ParamSpec(
        'diagnostics_period_seconds',
        1.0,
        'Period of the status published on /diagnostics.',
        read_only=True,
        float_range=(0.1, 60.0),
    ),
)

_BY_NAME = {p.name: p for p in PARAMETERS}


def image_topic(side: str, *, rectify: bool, transport: str) -> str:
    """The node's relative input topic of one side's images, as stereo_image_proc and
    image_transport name it: ``left/image_rect``, ``left/image_raw`` (``rectify``), each with
    ``/compressed`` for the compressed transport."""
    base = f'{side}/{"image_raw" if rectify else "image_rect"}'
    return f'{base}/compressed' if transport == 'compressed' else base


def spec(name: str) -> ParamSpec:
    return _BY_NAME[name]


def defaults() -> dict[str, ParamValue]:
    return {p.name: p.default for p in PARAMETERS}


def validate(values: Mapping[str, Any]) -> str | None:
    """Check a complete set of values; returns None, or a reason saying what is allowed.

    ``values`` maps every parameter name to its candidate value (the current values merged
    with the ones being set). Unknown names are ignored.
    """
    for name, value in values.items():
        param = _BY_NAME.get(name)
        if param is None:
            continue
        reason = _check_one(param, value)
        if reason is not None:
            return reason
    low, high = values.get('min_disparity'), values.get('max_disparity')
    if isinstance(low, int) and isinstance(high, int) and low >= high:
        return (
            f'min_disparity ({low}) must be less than max_disparity ({high}); '
            f'set max_disparity above {low} or min_disparity below {high}'
        )
    return None


def _check_one(param: ParamSpec, value: Any) -> str | None:
    # bool is an int subclass in Python; ROS keeps them apart.
    if type(value) is not type(param.default):
        return (
            f'{param.name} must be {param.allowed()}, got {type(value).__name__} {value!r}'
        )
    shown = f'{param.name} must be {param.allowed()}, got {value!r}'
    if param.int_range is not None:
        low, high = param.int_range
        if not low <= int(value) <= high:
            return shown
    if param.float_range is not None:
        number = float(value)
        if not (math.isfinite(number) and param.float_range[0] <= number <= param.float_range[1]):
            return shown
    if param.choices is not None and value not in param.choices:
        return shown
    if param.name == 'device' and not _DEVICE_PATTERN.match(str(value)):
        return f'device must be auto, cpu, cuda or cuda:N, got {value!r}'
    return None


def descriptor(param: ParamSpec) -> Any:
    """The rclpy ``ParameterDescriptor`` of ``param`` (type, description, range, read-only)."""
    from rcl_interfaces.msg import (
        FloatingPointRange,
        IntegerRange,
        ParameterDescriptor,
        ParameterType,
    )

    types = {
        bool: ParameterType.PARAMETER_BOOL,
        int: ParameterType.PARAMETER_INTEGER,
        float: ParameterType.PARAMETER_DOUBLE,
        str: ParameterType.PARAMETER_STRING,
    }
    result = ParameterDescriptor(
        name=param.name,
        type=types[type(param.default)],
        description=param.description,
        read_only=param.read_only,
    )
    constraints = []
    if param.choices is not None:
        constraints.append(param.allowed())
    if param.constraints:
        constraints.append(param.constraints)
    result.additional_constraints = '; '.join(constraints)
    if param.int_range is not None:
        result.integer_range = [
            IntegerRange(from_value=param.int_range[0], to_value=param.int_range[1], step=1)
        ]
    if param.float_range is not None:
        result.floating_point_range = [
            FloatingPointRange(
                from_value=param.float_range[0], to_value=param.float_range[1], step=0.0
            )
        ]
    return result
