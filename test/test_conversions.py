"""Image message conversions: every encoding, every layout check, every data container, and
CompressedImage decoding (every encoding, both compressions, image_transport's formats)."""

from __future__ import annotations

import array
import struct
import time
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np
import pytest
from test_node_support import header, plain_image, ros_image

from acv_core.errors import InputError
from acv_ros.conversions import (
    SUPPORTED_ENCODINGS,
    CompressedLayout,
    ConversionError,
    ImageLayout,
    check_image,
    check_input,
    compress_image,
    float_image_fields,
    image_to_array,
    to_uint8_buffer,
)

RNG = np.random.default_rng(7)
RGB = RNG.integers(0, 256, size=(6, 5, 3), dtype=np.uint8)
MONO = RNG.integers(0, 256, size=(6, 5), dtype=np.uint8)
MONO16 = RNG.integers(0, 65536, size=(6, 5), dtype=np.uint16)


def test_supported_encodings_are_the_documented_ones() -> None:
    assert set(SUPPORTED_ENCODINGS) == {
        'mono8', 'mono16', 'rgb8', 'bgr8', 'rgba8', 'bgra8', '8UC1', '8UC3'
    }


@pytest.mark.parametrize(
    ('encoding', 'pixels', 'expected', 'order'),
    [
        ('mono8', MONO, MONO, 'mono'),
        ('8UC1', MONO, MONO, 'mono'),
        ('mono16', MONO16, MONO16, 'mono'),
        ('rgb8', RGB, RGB, 'rgb'),
        ('bgr8', RGB, RGB, 'bgr'),
        ('8UC3', RGB, RGB, 'bgr'),
        ('rgba8', np.dstack([RGB, np.full(RGB.shape[:2], 9, np.uint8)]), RGB, 'rgb'),
        ('bgra8', np.dstack([RGB, np.full(RGB.shape[:2], 9, np.uint8)]), RGB, 'bgr'),
    ],
)
def test_each_encoding_converts(
    encoding: str, pixels: np.ndarray, expected: np.ndarray, order: str
) -> None:
    out = image_to_array(plain_image(pixels, encoding))
    assert out.color_order == order
    assert out.encoding == encoding
    assert out.pixels.dtype == expected.dtype
    np.testing.assert_array_equal(out.pixels, expected)
    assert out.pixels.flags.c_contiguous


@pytest.mark.parametrize(
    'container',
    [
        lambda raw: raw,  # numpy uint8 (rosbags)
        lambda raw: raw.tobytes(),
        lambda raw: bytearray(raw.tobytes()),
        lambda raw: memoryview(raw.tobytes()),
        lambda raw: array.array('B', raw.tobytes()),  # rclpy
        lambda raw: list(raw.tobytes()),
    ],
    ids=['numpy', 'bytes', 'bytearray', 'memoryview', 'array', 'list'],
)
def test_every_data_container(container) -> None:
    raw = np.ascontiguousarray(RGB).reshape(-1)
    msg = plain_image(RGB, 'rgb8', data=container(raw))
    np.testing.assert_array_equal(image_to_array(msg).pixels, RGB)


def test_rclpy_message_converts() -> None:
    msg = ros_image(RGB, 'bgr8', 5)
    out = image_to_array(msg)
    np.testing.assert_array_equal(out.pixels, RGB)
    assert out.color_order == 'bgr'


def test_rosbags_dataclass_converts() -> None:
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    image_type = store.types['sensor_msgs/msg/Image']
    header_type = store.types['std_msgs/msg/Header']
    time_type = store.types['builtin_interfaces/msg/Time']
    msg = image_type(
        header=header_type(stamp=time_type(sec=1, nanosec=2), frame_id='left'),
        height=6, width=5, encoding='mono16', is_bigendian=0, step=10,
        data=MONO16.astype('<u2').reshape(-1).view(np.uint8),
    )
    # A CDR round trip gives the container the bag reader hands out.
    decoded = store.deserialize_cdr(store.serialize_cdr(msg, msg.__msgtype__), msg.__msgtype__)
    np.testing.assert_array_equal(image_to_array(decoded).pixels, MONO16)


def test_mono16_big_endian() -> None:
    msg = plain_image(MONO16, 'mono16', data=MONO16.astype('>u2').reshape(-1).view(np.uint8))
    msg.is_bigendian = 1
    out = image_to_array(msg)
    assert out.pixels.dtype == np.uint16
    np.testing.assert_array_equal(out.pixels, MONO16)


def test_row_padding_in_step_is_skipped() -> None:
    padded = np.zeros((6, 5 * 3 + 7), dtype=np.uint8)
    padded[:, :15] = RGB.reshape(6, 15)
    msg = plain_image(RGB, 'rgb8', data=padded.reshape(-1), step=22)
    np.testing.assert_array_equal(image_to_array(msg).pixels, RGB)


def test_trailing_bytes_beyond_step_times_height_are_ignored() -> None:
    raw = np.concatenate([MONO.reshape(-1), np.full(11, 255, np.uint8)])
    out = image_to_array(plain_image(MONO, 'mono8', data=raw))
    np.testing.assert_array_equal(out.pixels, MONO)


@pytest.mark.parametrize(
    ('mutate', 'reason', 'words'),
    [
        (lambda m: setattr(m, 'encoding', 'yuv422'), 'bad_encoding', "'yuv422'"),
        (lambda m: setattr(m, 'encoding', '32FC1'), 'bad_encoding', "'32FC1'"),
        (lambda m: setattr(m, 'encoding', 'bayer_rggb8'), 'bad_encoding', 'bayer_rggb8'),
        (lambda m: setattr(m, 'encoding', ''), 'bad_encoding', 'empty encoding'),
        (lambda m: setattr(m, 'width', 0), 'empty_image', '0x6'),
        (lambda m: setattr(m, 'height', 0), 'empty_image', '5x0'),
        (lambda m: setattr(m, 'step', 14), 'bad_step', 'step 14'),
        (lambda m: setattr(m, 'data', m.data[:-1]), 'short_data', '89 bytes'),
        (lambda m: setattr(m, 'data', b''), 'short_data', '0 bytes'),
        (lambda m: setattr(m, 'data', None), 'bad_message', 'NoneType'),
        (lambda m: setattr(m, 'height', 'tall'), 'bad_message', 'not an image'),
        (lambda m: delattr(m, 'encoding'), 'bad_message', 'not an image'),
    ],
)
def test_bad_messages_are_refused_with_a_reason(mutate, reason: str, words: str) -> None:
    msg = plain_image(RGB, 'rgb8')
    mutate(msg)
    with pytest.raises(ConversionError) as info:
        image_to_array(msg)
    assert info.value.reason == reason
    assert words in str(info.value)
    assert isinstance(info.value, InputError)
    assert isinstance(info.value, ValueError)


def test_mono16_step_must_be_whole_pixels() -> None:
    msg = plain_image(MONO16, 'mono16', step=11, data=np.zeros(66, np.uint8))
    with pytest.raises(ConversionError) as info:
        check_image(msg)
    assert info.value.reason == 'bad_step'


def test_list_data_with_out_of_range_values_is_refused() -> None:
    msg = plain_image(MONO, 'mono8', data=[300] * MONO.size)
    with pytest.raises(ConversionError) as info:
        image_to_array(msg)
    assert info.value.reason == 'bad_message'


def test_check_image_copies_nothing_and_reports_layout() -> None:
    layout = check_image(plain_image(MONO16, 'mono16'))
    assert (layout.width, layout.height, layout.channels, layout.bytes_per_channel) == (5, 6, 1, 2)
    assert layout.step == 10


def test_float_image_fields_are_little_endian_32fc1() -> None:
    values = np.array([[1.5, np.nan], [-2.0, np.inf]], dtype=np.float64)
    fields = float_image_fields(values)
    assert fields['encoding'] == '32FC1'
    assert (fields['height'], fields['width'], fields['step']) == (2, 2, 8)
    assert fields['is_bigendian'] == 0
    back = fields['data'].view('<f4').reshape(2, 2)
    np.testing.assert_array_equal(back, values.astype(np.float32))
    with pytest.raises(ValueError, match='shape'):
        float_image_fields(np.zeros(3))


def test_uint8_buffer_is_the_fast_rclpy_container() -> None:
    from sensor_msgs.msg import Image

    big = np.zeros((375, 1242, 4), dtype=np.uint8)  # a 32FC1 KITTI-sized result
    msg = Image()
    start = time.perf_counter()
    msg.data = to_uint8_buffer(big)
    elapsed = time.perf_counter() - start
    assert isinstance(msg.data, array.array)
    assert len(msg.data) == big.size
    # A list (or bytes) takes rclpy's per-element check: seconds, not milliseconds.
    assert elapsed < 0.1


# --- CompressedImage ----------------------------------------------------------------------

SMOOTH = cv2.GaussianBlur(
    np.random.default_rng(3).integers(0, 256, size=(24, 32, 3), dtype=np.uint8), (0, 0), 2.0)


def compressed(fmt: str, data: Any) -> SimpleNamespace:
    """A duck-typed CompressedImage (like a rosbags dataclass)."""
    return SimpleNamespace(header=header(7), format=fmt, data=data)


def _pixels(encoding: str) -> np.ndarray:
    grey = cv2.cvtColor(SMOOTH, cv2.COLOR_RGB2GRAY)
    return {
        'rgb8': SMOOTH, 'bgr8': SMOOTH, '8UC3': SMOOTH,
        'rgba8': np.dstack([SMOOTH, np.full(grey.shape, 7, np.uint8)]),
        'bgra8': np.dstack([SMOOTH, np.full(grey.shape, 7, np.uint8)]),
        'mono8': grey, '8UC1': grey, 'mono16': grey.astype(np.uint16) * 257 + 3,
    }[encoding]


@pytest.mark.parametrize('compression', ['jpeg', 'png'])
@pytest.mark.parametrize('encoding', sorted(SUPPORTED_ENCODINGS))
def test_compressed_images_decode_into_their_declared_encoding(encoding: str,
                                                               compression: str) -> None:
    pixels = _pixels(encoding)
    fmt, data = compress_image(pixels, encoding, compression)
    out = image_to_array(compressed(fmt, data))
    expected = pixels[:, :, :3] if pixels.ndim == 3 else pixels
    assert out.encoding == encoding
    assert out.color_order == {'rgb8': 'rgb', 'rgba8': 'rgb', 'mono8': 'mono', '8UC1': 'mono',
                               'mono16': 'mono'}.get(encoding, 'bgr')
    assert out.pixels.dtype == expected.dtype and out.pixels.shape == expected.shape
    assert out.pixels.flags.c_contiguous
    if compression == 'png':  # lossless, 16-bit kept 16-bit
        np.testing.assert_array_equal(out.pixels, expected)
    elif encoding == 'mono16':  # a JPEG holds the high byte, scaled back by 256
        assert np.all(out.pixels % 256 == 0)
        assert np.abs(out.pixels.astype(float) - expected).mean() < 3 * 256
    else:  # lossy, but the colour order is right: a swapped order is off by far more
        assert np.abs(out.pixels.astype(float) - expected).mean() < 3.0
        if expected.ndim == 3:
            assert np.abs(out.pixels[:, :, ::-1].astype(float) - expected).mean() > 10.0


@pytest.mark.parametrize(('encoding', 'compression', 'fmt'), [
    ('rgb8', 'jpeg', 'rgb8; jpeg compressed bgr8'),
    ('bgra8', 'jpeg', 'bgra8; jpeg compressed bgr8'),
    ('bgr8', 'png', 'bgr8; png compressed bgr8'),
    ('mono8', 'jpeg', 'mono8; jpeg compressed '),
    ('mono16', 'png', 'mono16; png compressed '),
])
def test_compress_image_writes_the_formats_of_image_transport(encoding, compression,
                                                               fmt) -> None:
    written, data = compress_image(_pixels(encoding), encoding, compression)
    assert written == fmt
    assert data.dtype == np.uint8 and data.ndim == 1
    magic = b'\xff\xd8' if compression == 'jpeg' else b'\x89PNG'
    assert data[:len(magic)].tobytes() == magic
    # image_transport stores colour as BGR: decoding the bytes alone gives BGR pixels.
    if encoding == 'rgb8':
        decoded = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        assert np.abs(decoded[:, :, ::-1].astype(float) - SMOOTH).mean() < 3.0


def test_colour_stored_as_rgb_is_reordered_as_the_format_says() -> None:
    """Without 'compressed bgr' the stored channels are RGB (image_transport's reading)."""
    ok, data = cv2.imencode('.png', SMOOTH)  # the RGB pixels, as they are
    assert ok
    out = image_to_array(compressed('bgr8; png compressed rgb8', data))
    np.testing.assert_array_equal(out.pixels, SMOOTH[:, :, ::-1])
    assert out.color_order == 'bgr'
    out = image_to_array(compressed('rgb8; png compressed rgb8', data))
    np.testing.assert_array_equal(out.pixels, SMOOTH)


@pytest.mark.parametrize(('fmt', 'pixels', 'encoding'), [
    ('jpeg', SMOOTH, 'bgr8'),
    ('png', SMOOTH, 'bgr8'),
    ('PNG', SMOOTH[:, :, 0], 'mono8'),
    ('png', SMOOTH[:, :, 0].astype(np.uint16) * 200, 'mono16'),
])
def test_bare_formats_of_older_publishers(fmt: str, pixels: np.ndarray, encoding: str) -> None:
    ok, data = cv2.imencode('.jpg' if fmt == 'jpeg' else '.png', pixels)
    assert ok
    out = image_to_array(compressed(fmt, data))
    assert out.encoding == encoding
    if fmt != 'jpeg':
        np.testing.assert_array_equal(out.pixels, pixels)


def test_declared_mono_of_a_colour_image_and_colour_of_a_grey_one() -> None:
    _, colour = cv2.imencode('.png', SMOOTH)
    # No 'compressed bgr' in the format: the stored channels are read as RGB.
    out = image_to_array(compressed('mono8; png compressed ', colour))
    np.testing.assert_array_equal(out.pixels, cv2.cvtColor(SMOOTH, cv2.COLOR_RGB2GRAY))
    out = image_to_array(compressed('mono8; png compressed bgr8', colour))
    np.testing.assert_array_equal(out.pixels, cv2.cvtColor(SMOOTH, cv2.COLOR_BGR2GRAY))
    _, grey = cv2.imencode('.png', SMOOTH[:, :, 1])
    out = image_to_array(compressed('rgb8; png compressed bgr8', grey))
    assert out.pixels.shape == SMOOTH.shape
    np.testing.assert_array_equal(out.pixels[:, :, 2], SMOOTH[:, :, 1])


def _forged_size(data: np.ndarray, width: int, height: int) -> np.ndarray:
    raw = bytearray(data.tobytes())
    if raw.startswith(b'\x89PNG'):
        raw[16:24] = struct.pack('>II', width, height)
    else:
        at = raw.index(b'\xff\xc0')  # baseline start-of-frame
        raw[at + 5:at + 9] = struct.pack('>HH', height, width)
    return np.frombuffer(bytes(raw), np.uint8)


@pytest.mark.parametrize(('make', 'reason', 'words'), [
    (lambda: compressed('bgr8; compressedDepth png', b'\x89PNG'), 'bad_format',
     'compressedDepth is for depth images'),
    (lambda: compressed('tiff', b'II*\x00'), 'bad_format', "'tiff'"),
    (lambda: compressed('', b'\xff\xd8'), 'bad_format', "''"),
    (lambda: compressed('yuv422; jpeg compressed bgr8', b'\xff\xd8'), 'bad_encoding',
     "'yuv422'"),
    (lambda: compressed('; png compressed ', b'\x89PNG'), 'bad_encoding', 'empty encoding'),
    (lambda: compressed('bgr8; jpeg compressed bgr8', b''), 'undecodable', 'no data'),
    (lambda: compressed('bgr8; jpeg compressed bgr8',
                        compress_image(SMOOTH, 'bgr8', 'jpeg')[1][:100]),
     'undecodable', 'do not decode'),
    (lambda: compressed('bgr8; png compressed bgr8',
                        compress_image(SMOOTH, 'bgr8', 'png')[1][:-30]),
     'undecodable', 'do not decode'),
    (lambda: compressed('png', np.random.default_rng(0).integers(0, 256, 500, np.uint8)),
     'undecodable', '500 bytes of PNG'),
    (lambda: compressed('mono8; png compressed ',
                        compress_image(_pixels('mono16'), 'mono16', 'png')[1]),
     'undecodable', 'holds uint16 pixels'),
    (lambda: compressed('png', cv2.imencode('.png', SMOOTH.astype(np.uint16))[1]),
     'undecodable', '16-bit colour'),
    (lambda: compressed('bgr8; png compressed bgr8',
                        _forged_size(compress_image(SMOOTH, 'bgr8', 'png')[1], 100_000, 90_000)),
     'undecodable', '100000x90000 pixels, more than'),
    (lambda: compressed('bgr8; jpeg compressed bgr8',
                        _forged_size(compress_image(SMOOTH, 'bgr8', 'jpeg')[1], 60_000, 60_000)),
     'undecodable', '60000x60000 pixels, more than'),
    (lambda: SimpleNamespace(format='jpeg'), 'bad_message', 'not a compressed image'),
    (lambda: compressed('jpeg', None), 'bad_message', 'NoneType'),
])
def test_bad_compressed_images_are_refused_with_a_reason(make, reason: str, words: str) -> None:
    with pytest.raises(ConversionError) as info:
        image_to_array(make())
    assert info.value.reason == reason
    assert words in str(info.value)


def test_check_input_tells_the_two_kinds_apart_without_decoding() -> None:
    layout = check_input(plain_image(MONO, 'mono8'))
    assert isinstance(layout, ImageLayout) and layout.width == 5
    fmt, data = compress_image(SMOOTH, 'rgb8', 'jpeg')
    parsed = check_input(compressed(fmt, data))
    assert isinstance(parsed, CompressedLayout)
    assert (parsed.compression, parsed.encoding, parsed.stored_order) == ('jpeg', 'rgb8', 'bgr')
    # The format alone is checked: corrupt data passes, decoding refuses it later.
    assert check_input(compressed(fmt, b'\xff\xd8 not a jpeg')).encoding == 'rgb8'


def test_rclpy_and_rosbags_compressed_messages() -> None:
    from rosbags.typesys import Stores, get_typestore
    from sensor_msgs.msg import CompressedImage

    fmt, data = compress_image(SMOOTH, 'rgb8', 'png')
    msg = CompressedImage(format=fmt)
    msg.data = to_uint8_buffer(data)
    np.testing.assert_array_equal(image_to_array(msg).pixels, SMOOTH)
    store = get_typestore(Stores.ROS2_KILTED)
    kind = 'sensor_msgs/msg/CompressedImage'
    stamp = store.types['builtin_interfaces/msg/Time'](sec=1, nanosec=2)
    rosbags_msg = store.types[kind](
        header=store.types['std_msgs/msg/Header'](stamp=stamp, frame_id='left'),
        format=fmt, data=data)
    decoded = store.deserialize_cdr(store.serialize_cdr(rosbags_msg, kind), kind)
    np.testing.assert_array_equal(image_to_array(decoded).pixels, SMOOTH)
