"""Image message <-> NumPy conversions shared by the live node and the bag tools.

Messages are duck-typed: anything with the ``sensor_msgs/msg/Image`` fields ``height``,
``width``, ``encoding``, ``is_bigendian``, ``step`` and ``data`` works, so rclpy messages and
the dataclasses that :mod:`rosbags` deserialises go through the same code. ``data`` may be an
``array('B')`` (rclpy), ``bytes``/``bytearray``/``memoryview``, a NumPy ``uint8`` array
(rosbags) or, slowly, a list of ints.

Every refusal raises :class:`ConversionError` whose :attr:`~ConversionError.reason` is a short
code that the node and the offline processor count frames under.
"""

from __future__ import annotations

import array
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from acv_core.errors import InputError

__all__ = [
    'SUPPORTED_ENCODINGS',
    'ConversionError',
    'FrameError',
    'ImageLayout',
    'MatcherImage',
    'check_image',
    'float_image_fields',
    'image_to_array',
    'stamp_to_ns',
    'to_uint8_buffer',
]

ColorOrder = Literal['rgb', 'bgr', 'mono']


@dataclass(frozen=True)
class _EncodingInfo:
    channels: int
    bytes_per_channel: int
    color_order: ColorOrder
    has_alpha: bool = False


# Encodings the network can consume; the aliases follow cv_bridge's meaning of the OpenCV
# type names (8UC1 is a grey image, 8UC3 is in OpenCV's BGR order).
_ENCODINGS: dict[str, _EncodingInfo] = {
    'mono8': _EncodingInfo(1, 1, 'mono'),
    '8UC1': _EncodingInfo(1, 1, 'mono'),
    'mono16': _EncodingInfo(1, 2, 'mono'),
    'rgb8': _EncodingInfo(3, 1, 'rgb'),
    'bgr8': _EncodingInfo(3, 1, 'bgr'),
    '8UC3': _EncodingInfo(3, 1, 'bgr'),
    'rgba8': _EncodingInfo(4, 1, 'rgb', has_alpha=True),
    'bgra8': _EncodingInfo(4, 1, 'bgr', has_alpha=True),
}

SUPPORTED_ENCODINGS: tuple[str, ...] = tuple(_ENCODINGS)


class FrameError(InputError):
    """A frame that is dropped; :attr:`reason` is the short code it is counted under."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class ConversionError(FrameError):
    """An image message that cannot be converted; :attr:`reason` says which check failed.

    Reason codes: ``'bad_encoding'`` (unsupported or missing encoding), ``'empty_image'``
    (zero width or height), ``'bad_step'`` (``step`` smaller than ``width`` times the bytes
    per pixel, or not a whole number of pixels), ``'short_data'`` (fewer than
    ``step * height`` bytes), ``'bad_message'`` (fields missing or of the wrong type).
    """


@dataclass(frozen=True)
class ImageLayout:
    """The checked geometry of an image message (no pixel data copied)."""

    height: int
    width: int
    encoding: str
    channels: int
    bytes_per_channel: int
    step: int
    color_order: ColorOrder


@dataclass(frozen=True)
class MatcherImage:
    """An image ready for :meth:`acv_core.inference.session.StereoMatcher.match`.

    ``pixels`` is ``(H, W)`` for mono encodings or ``(H, W, 3)`` (alpha dropped), ``uint8`` or
    native-endian ``uint16``; ``color_order`` is ``'rgb'``, ``'bgr'`` or ``'mono'``.
    """

    pixels: np.ndarray
    color_order: ColorOrder
    encoding: str


def stamp_to_ns(stamp: Any) -> int:
    """Nanoseconds of a ``builtin_interfaces/Time``-like object (``sec``, ``nanosec``)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def check_image(msg: Any) -> ImageLayout:
    """Validate an image message's encoding, size, ``step`` and data length without copying."""
    try:
        encoding = str(msg.encoding)
        height = int(msg.height)
        width = int(msg.width)
        step = int(msg.step)
        data = msg.data
    except (AttributeError, TypeError, ValueError) as exc:
        raise ConversionError('bad_message', f'not an image message: {exc}') from exc
    info = _ENCODINGS.get(encoding)
    if info is None:
        shown = repr(encoding) if encoding else 'an empty encoding'
        raise ConversionError(
            'bad_encoding',
            f'unsupported image encoding {shown}; supported: {", ".join(SUPPORTED_ENCODINGS)}',
        )
    if height <= 0 or width <= 0:
        raise ConversionError('empty_image', f'image has zero size ({width}x{height})')
    pixel_bytes = info.channels * info.bytes_per_channel
    if step < width * pixel_bytes:
        raise ConversionError(
            'bad_step',
            f'step {step} is smaller than width {width} x {pixel_bytes} bytes per pixel '
            f'for {encoding}',
        )
    if step % info.bytes_per_channel:
        raise ConversionError(
            'bad_step', f'step {step} is not a multiple of {info.bytes_per_channel} for {encoding}'
        )
    size = _data_length(data)
    if size < step * height:
        raise ConversionError(
            'short_data',
            f'image data has {size} bytes, expected step {step} x height {height} = '
            f'{step * height}',
        )
    return ImageLayout(
        height=height,
        width=width,
        encoding=encoding,
        channels=info.channels,
        bytes_per_channel=info.bytes_per_channel,
        step=step,
        color_order=info.color_order,
    )


def image_to_array(msg: Any) -> MatcherImage:
    """Convert an image message to the array :class:`StereoMatcher` takes (one copy at most)."""
    layout = check_image(msg)
    info = _ENCODINGS[layout.encoding]
    raw = _as_uint8(msg.data)[: layout.step * layout.height]
    rows = raw.reshape(layout.height, layout.step)
    row_bytes = layout.width * layout.channels * layout.bytes_per_channel
    rows = rows[:, :row_bytes]
    if layout.bytes_per_channel == 2:
        big_endian = bool(msg.is_bigendian)
        dtype = np.dtype('>u2' if big_endian else '<u2')
        pixels = np.ascontiguousarray(rows).view(dtype).astype(np.uint16, copy=False)
    else:
        pixels = rows
    pixels = pixels.reshape(layout.height, layout.width, layout.channels)
    if layout.channels == 1:
        pixels = pixels[:, :, 0]
    elif info.has_alpha:
        pixels = pixels[:, :, :3]
    return MatcherImage(
        pixels=np.ascontiguousarray(pixels), color_order=info.color_order, encoding=layout.encoding
    )


def to_uint8_buffer(pixels: np.ndarray) -> array.array[int]:
    """The bytes of ``pixels`` as the ``array('B')`` that rclpy takes without a per-byte check.

    Assigning a list (or even ``bytes``) to a message's ``data`` makes rclpy validate every
    element in Python, which is 30-100x slower for camera-sized images.
    """
    buffer = array.array('B')
    buffer.frombytes(np.ascontiguousarray(pixels).tobytes())
    return buffer


def float_image_fields(values: np.ndarray) -> dict[str, Any]:
    """``sensor_msgs/Image`` fields for an ``(H, W)`` float image as little-endian ``32FC1``.

    ``data`` is a NumPy ``uint8`` array (what rosbags' dataclasses hold); the rclpy builders
    convert it with :func:`to_uint8_buffer`.
    """
    if values.ndim != 2:
        raise ValueError(f'expected an (H, W) array, got shape {values.shape}')
    height, width = values.shape
    little = np.ascontiguousarray(values, dtype='<f4')
    return {
        'height': int(height),
        'width': int(width),
        'encoding': '32FC1',
        'is_bigendian': 0,
        'step': int(width) * 4,
        'data': little.reshape(-1).view(np.uint8),
    }


def _data_length(data: Any) -> int:
    if isinstance(data, np.ndarray):
        return int(data.nbytes)
    if isinstance(data, (bytes, bytearray)):
        return len(data)
    if isinstance(data, (memoryview, array.array)):
        return memoryview(data).nbytes
    try:
        return len(data)
    except TypeError as exc:
        raise ConversionError(
            'bad_message', f'image data of type {type(data).__name__} has no length'
        ) from exc


def _as_uint8(data: Any) -> np.ndarray:
    if isinstance(data, np.ndarray):
        flat = data.reshape(-1)
        return flat if flat.dtype == np.uint8 else flat.view(np.uint8)
    if isinstance(data, (bytes, bytearray, memoryview, array.array)):
        return np.frombuffer(data, dtype=np.uint8)
    try:
        return np.asarray(data, dtype=np.uint8).reshape(-1)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ConversionError('bad_message', f'image data is not bytes: {exc}') from exc
