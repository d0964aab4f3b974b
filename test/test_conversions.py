"""Image message conversions: every encoding, every layout check, every data container."""

from __future__ import annotations

import array
import time

import numpy as np
import pytest
from test_node_support import plain_image, ros_image

from acv_core.errors import InputError
from acv_ros.conversions import (
    SUPPORTED_ENCODINGS,
    ConversionError,
    check_image,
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
