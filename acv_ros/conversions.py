"""Image message <-> NumPy conversions shared by the live node and the bag tools.

Messages are duck-typed: anything with the ``sensor_msgs/msg/Image`` fields ``height``,
``width``, ``encoding``, ``is_bigendian``, ``step`` and ``data`` works, so rclpy messages and
the dataclasses that :mod:`rosbags` deserialises go through the same code. ``data`` may be an
``array('B')`` (rclpy), ``bytes``/``bytearray``/``memoryview``, a NumPy ``uint8`` array
(rosbags) or, slowly, a list of ints.

``sensor_msgs/msg/CompressedImage`` messages (``format`` and ``data``, no ``encoding``) go
through the same entry points (:func:`check_input`, :func:`image_to_array`): JPEG and PNG with
the ``format`` strings of image_transport's compressed transport (``'bgr8; jpeg compressed
bgr8'``, ``'mono16; png compressed '``, the bare ``'jpeg'`` / ``'png'`` of older publishers)
are decoded with OpenCV into the declared encoding, as image_transport's compressed
subscriber does: colour order restored (an ``rgb8`` image is stored as BGR), 16-bit PNG kept
16-bit, a JPEG of a 16-bit image scaled by 256. :func:`compress_image` writes them the same
way.

Every refusal raises :class:`ConversionError` whose :attr:`~ConversionError.reason` is a short
code that the node and the offline processor count frames under.
"""

from __future__ import annotations

import array
import struct
from dataclasses import dataclass
from typing import Any, Literal

import cv2
import numpy as np

from acv_core.errors import InputError

__all__ = [
    'COMPRESSIONS',
    'MAX_DECODED_PIXELS',
    'SUPPORTED_ENCODINGS',
    'CompressedLayout',
    'ConversionError',
    'FrameError',
    'ImageLayout',
    'MatcherImage',
    'check_compressed',
    'check_image',
    'check_input',
    'compress_image',
    'float_image_fields',
    'image_to_array',
    'is_compressed',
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
    Compressed images add ``'bad_format'`` (not JPEG or PNG, e.g. ``compressedDepth``) and
    ``'undecodable'`` (no data, corrupt or truncated data, a declared size over
    :data:`MAX_DECODED_PIXELS`, or pixels that do not fit the declared encoding).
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
    """Convert an Image or CompressedImage message to the array :class:`StereoMatcher` takes.

    A raw image is copied once at most; a compressed one is decoded (:func:`check_compressed`).
    """
    if is_compressed(msg):
        return _decode_compressed(msg)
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


# --- sensor_msgs/CompressedImage (image_transport's compressed transport) -----------------

#: Compressions decoded (the ``format`` word after the ``;``, or the whole bare format).
COMPRESSIONS: tuple[str, ...] = ('jpeg', 'png')
#: Largest image decoded, in pixels, as the JPEG or PNG header declares it: a small message
#: cannot make the decoder allocate gigabytes.
MAX_DECODED_PIXELS = 1 << 26

_PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'
# JPEG start-of-frame markers (every coding process), which carry the image size.
_JPEG_SOF = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD,
                       0xCE, 0xCF})
_JPEG_QUALITY = 95  # image_transport's default jpeg_quality
_PNG_LEVEL = 3  # image_transport's default png_level


@dataclass(frozen=True)
class CompressedLayout:
    """A CompressedImage's parsed ``format`` (nothing decoded).

    ``encoding`` is the declared encoding, None for a bare ``'jpeg'`` / ``'png'`` (then the
    decoded image is ``mono8``, ``mono16`` or ``bgr8``, as image_transport reads it);
    ``stored_order`` is the channel order of the compressed colour pixels: ``'bgr'`` when the
    format says ``compressed bgr...`` (what image_transport writes for every colour image) or
    is bare, else ``'rgb'``.
    """

    format: str
    compression: str
    encoding: str | None
    stored_order: Literal['rgb', 'bgr']


def is_compressed(msg: Any) -> bool:
    """Whether ``msg`` is a CompressedImage (``format``, no ``encoding``) rather than an Image."""
    return hasattr(msg, 'format') and not hasattr(msg, 'encoding')


def check_compressed(msg: Any) -> CompressedLayout:
    """Parse a CompressedImage's ``format`` and check it has data, without decoding."""
    try:
        fmt = str(msg.format)
        size = _data_length(msg.data)
    except AttributeError as exc:
        raise ConversionError('bad_message', f'not a compressed image message: {exc}') from exc
    declared, sep, rest = fmt.partition(';')
    words = (rest if sep else fmt).lower().split()
    compression = {'jpg': 'jpeg'}.get(words[0], words[0]) if words else ''
    if compression not in COMPRESSIONS:
        hint = ' (compressedDepth is for depth images)' if 'compresseddepth' in words else ''
        raise ConversionError(
            'bad_format',
            f'unsupported compressed format {fmt!r}{hint}; expected JPEG or PNG as '
            "image_transport writes them, e.g. 'bgr8; jpeg compressed bgr8'",
        )
    encoding = declared.strip() if sep else None
    if encoding is not None and encoding not in _ENCODINGS:
        shown = repr(encoding) if encoding else 'an empty encoding'
        raise ConversionError(
            'bad_encoding',
            f'unsupported image encoding {shown} in format {fmt!r}; supported: '
            f'{", ".join(SUPPORTED_ENCODINGS)}',
        )
    if size == 0:
        raise ConversionError('undecodable', f'compressed image ({fmt!r}) has no data')
    stored: Literal['rgb', 'bgr'] = (
        'bgr' if encoding is None or 'compressed bgr' in fmt.lower() else 'rgb'
    )
    return CompressedLayout(format=fmt, compression=compression, encoding=encoding,
                            stored_order=stored)


def check_input(msg: Any) -> ImageLayout | CompressedLayout:
    """The cheap checks of an Image (:func:`check_image`) or CompressedImage message."""
    return check_compressed(msg) if is_compressed(msg) else check_image(msg)


def _decode_compressed(msg: Any) -> MatcherImage:
    layout = check_compressed(msg)
    data = _as_uint8(msg.data)
    declared = _declared_size(data)
    if declared is not None and declared[0] * declared[1] > MAX_DECODED_PIXELS:
        raise ConversionError(
            'undecodable',
            f'compressed image declares {declared[0]}x{declared[1]} pixels, more than '
            f'{MAX_DECODED_PIXELS}',
        )
    try:
        pixels = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    except cv2.error:
        pixels = None
    if pixels is None or pixels.size == 0:
        raise ConversionError(
            'undecodable',
            f'{len(data)} bytes of {layout.compression.upper()} ({layout.format!r}) do not '
            'decode (corrupt or truncated?)',
        )
    return _as_declared(pixels, layout)


def _as_declared(pixels: np.ndarray, layout: CompressedLayout) -> MatcherImage:
    """The decoded pixels in the declared encoding's depth, channels and colour order."""
    if pixels.ndim == 3 and pixels.shape[2] in (1, 4):  # alpha is not matched
        pixels = pixels[:, :, 0] if pixels.shape[2] == 1 else pixels[:, :, :3]
    sixteen = pixels.dtype == np.uint16
    encoding = layout.encoding
    if encoding is None:  # a bare format: what the pixels are
        if pixels.ndim == 3 and sixteen:
            raise ConversionError('undecodable', f'a 16-bit colour {layout.compression.upper()} '
                                  f'({layout.format!r}) has no supported encoding')
        encoding = 'bgr8' if pixels.ndim == 3 else 'mono16' if sixteen else 'mono8'
    info = _ENCODINGS[encoding]
    if info.bytes_per_channel == 2 and pixels.dtype == np.uint8 and layout.compression == 'jpeg':
        pixels = pixels.astype(np.uint16) << 8  # image_transport's JPEG of a 16-bit image
    expected = np.uint16 if info.bytes_per_channel == 2 else np.uint8
    if pixels.dtype != expected:
        raise ConversionError(
            'undecodable',
            f'{layout.format!r} declares {encoding}, the {layout.compression.upper()} holds '
            f'{pixels.dtype} pixels',
        )
    if info.channels == 1 and pixels.ndim == 3:
        to_grey = cv2.COLOR_BGR2GRAY if layout.stored_order == 'bgr' else cv2.COLOR_RGB2GRAY
        pixels = cv2.cvtColor(pixels, to_grey)
    elif info.channels > 1 and pixels.ndim == 2:
        pixels = np.repeat(pixels[:, :, np.newaxis], 3, axis=2)
    elif info.channels > 1 and layout.stored_order != info.color_order:
        pixels = pixels[:, :, ::-1]
    return MatcherImage(pixels=np.ascontiguousarray(pixels), color_order=info.color_order,
                        encoding=encoding)


def _declared_size(data: np.ndarray) -> tuple[int, int] | None:
    """``(width, height)`` from a PNG or JPEG header, None when it cannot be read."""
    view = memoryview(data)
    if bytes(view[:8]) == _PNG_SIGNATURE and len(view) >= 24:
        width, height = struct.unpack('>II', view[16:24])
        return int(width), int(height)
    if bytes(view[:2]) != b'\xff\xd8':
        return None
    i = 2
    while i + 9 <= len(view):
        if view[i] != 0xFF:
            return None
        marker = view[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
        elif marker == 0x01 or 0xD0 <= marker <= 0xD7:  # markers without a length
            i += 2
        elif marker in _JPEG_SOF:
            height, width = struct.unpack('>HH', view[i + 5:i + 9])
            return int(width), int(height)
        elif marker in (0xD9, 0xDA):  # end of image, or a scan before any frame header
            return None
        else:
            i += 2 + ((view[i + 2] << 8) | view[i + 3])
    return None


def compress_image(
    pixels: np.ndarray, encoding: str, compression: str, *, jpeg_quality: int = _JPEG_QUALITY,
    png_level: int = _PNG_LEVEL,
) -> tuple[str, np.ndarray]:
    """``(format, data)`` of a CompressedImage holding ``pixels`` as ``encoding``.

    As image_transport's compressed publisher writes them: colour images stored as BGR
    (``'rgb8; jpeg compressed bgr8'``), mono ones as they are (``'mono16; png compressed '``,
    with its trailing space), a 16-bit image in a JPEG as its high byte. ``data`` is uint8.
    """
    info = _ENCODINGS.get(encoding)
    if info is None or compression not in COMPRESSIONS:
        raise ValueError(f'cannot compress {encoding!r} as {compression!r}')
    image = np.asarray(pixels)
    target = ''
    if info.channels > 1:
        image = image[:, :, :3] if info.color_order == 'bgr' else image[:, :, 2::-1]
        target = 'bgr8'
    if compression == 'jpeg':
        if image.dtype == np.uint16:
            image = (image >> 8).astype(np.uint8)
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
    else:
        params = [cv2.IMWRITE_PNG_COMPRESSION, int(png_level)]
    ok, data = cv2.imencode('.jpg' if compression == 'jpeg' else '.png',
                            np.ascontiguousarray(image), params)
    if not ok:
        raise ValueError(f'OpenCV could not encode a {image.shape} {image.dtype} image')
    return f'{encoding}; {compression} compressed {target}', data.reshape(-1)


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
