"""Image reading and disparity writing used by ``acv-stereo infer``."""

from __future__ import annotations

import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from acv_core.datasets.files import (
    colorize_disparity,
    read_disparity,
    read_image,
    read_pfm,
    write_color,
    write_disparity,
    write_pfm,
)
from acv_core.errors import InputError


def test_read_image_returns_rgb(tmp_path: Path) -> None:
    bgr = np.zeros((4, 5, 3), dtype=np.uint8)
    bgr[..., 0] = 10  # blue
    bgr[..., 2] = 200  # red
    path = tmp_path / 'c.png'
    cv2.imwrite(str(path), bgr)
    rgb = read_image(path)
    assert rgb.shape == (4, 5, 3) and rgb.dtype == np.uint8
    assert rgb[0, 0].tolist() == [200, 0, 10]


def test_read_image_mono_16bit_and_alpha(tmp_path: Path) -> None:
    mono16 = (np.arange(20, dtype=np.uint16) * 3000).reshape(4, 5)
    cv2.imwrite(str(tmp_path / 'm.png'), mono16)
    got = read_image(tmp_path / 'm.png')
    assert got.dtype == np.uint16
    np.testing.assert_array_equal(got, mono16)
    bgra = np.full((4, 5, 4), (1, 2, 3, 4), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / 'a.png'), bgra)
    assert read_image(tmp_path / 'a.png')[0, 0].tolist() == [3, 2, 1]


def test_read_image_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r'image .*missing\.png not found'):
        read_image(tmp_path / 'missing.png')
    (tmp_path / 'text.png').write_text('not an image')
    with pytest.raises(InputError, match='not a readable image'):
        read_image(tmp_path / 'text.png')
    with pytest.raises(InputError, match='not a file'):
        read_image(tmp_path)


DISP = np.array([[0.0, 1.5, 2.25], [100.123, np.nan, 0.001]], dtype=np.float32)
VALID = np.array([[True, True, False], [True, True, True]])


@pytest.mark.parametrize('suffix', ['.npy', '.pfm'])
def test_float_formats_round_trip_with_invalid_as_zero(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f'd{suffix}'
    write_disparity(path, DISP, VALID)
    got = read_disparity(path)
    assert got.dtype == np.float32 and got.shape == DISP.shape
    # (0, 2) is masked invalid, (1, 1) is NaN: both written as 0.
    expected = np.array([[0.0, 1.5, 0.0], [100.123, 0.0, 0.001]], dtype=np.float32)
    np.testing.assert_array_equal(got, expected)


def test_kitti_png_encoding(tmp_path: Path) -> None:
    path = tmp_path / 'd.png'
    write_disparity(path, DISP, VALID)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    # round(d * 256); invalid -> 0; a valid 0.001 px (0.256 -> 0) is kept as 1.
    assert raw.tolist() == [[0, 384, 0], [25631, 0, 1]]
    np.testing.assert_allclose(read_disparity(path), raw / 256.0)


def test_kitti_png_clips_large_disparity(tmp_path: Path) -> None:
    path = tmp_path / 'd.png'
    write_disparity(path, np.full((2, 2), 300.0, dtype=np.float32))
    assert int(cv2.imread(str(path), cv2.IMREAD_UNCHANGED).max()) == 65535


def test_pfm_layout(tmp_path: Path) -> None:
    data = np.arange(6, dtype=np.float32).reshape(2, 3)
    path = tmp_path / 'x.pfm'
    write_pfm(path, data)
    raw = path.read_bytes()
    assert raw.startswith(b'Pf\n3 2\n-1.0\n')
    body = np.frombuffer(raw[len(b'Pf\n3 2\n-1.0\n') :], dtype='<f4')
    assert body.tolist() == [3, 4, 5, 0, 1, 2]  # bottom row first
    np.testing.assert_array_equal(read_pfm(path), data)


def test_read_pfm_big_endian_colour(tmp_path: Path) -> None:
    data = np.arange(12, dtype=np.float32).reshape(2, 2, 3)
    path = tmp_path / 'c.pfm'
    path.write_bytes(b'PF\n2 2\n1.0\n' + np.flipud(data).astype('>f4').tobytes())
    np.testing.assert_array_equal(read_pfm(path), data)
    assert read_disparity(path).tolist() == data[:, :, 0].tolist()


def test_read_pfm_errors(tmp_path: Path) -> None:
    path = tmp_path / 'bad.pfm'
    path.write_bytes(b'P6\n2 2\n255\n')
    with pytest.raises(InputError, match='not a PFM file'):
        read_pfm(path)
    path.write_bytes(b'Pf\n2 2\n-1.0\n' + b'\0' * 8)
    with pytest.raises(InputError, match='truncated'):
        read_pfm(path)


def test_write_disparity_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"unsupported disparity format '\.jpg'"):
        write_disparity(tmp_path / 'd.jpg', DISP)
    with pytest.raises(InputError, match='H x W'):
        write_disparity(tmp_path / 'd.npy', np.zeros((2, 2, 2)))
    with pytest.raises(InputError, match='valid mask'):
        write_disparity(tmp_path / 'd.npy', DISP, np.ones((3, 3), dtype=bool))
    with pytest.raises(OSError, match='does not exist'):
        write_disparity(tmp_path / 'no' / 'd.png', DISP)


def test_colorize_marks_invalid_black(tmp_path: Path) -> None:
    colored = colorize_disparity(DISP, VALID)
    assert colored.shape == (2, 3, 3) and colored.dtype == np.uint8
    assert colored[0, 0].tolist() == [0, 0, 0]  # disparity 0
    assert colored[0, 2].tolist() == [0, 0, 0]  # masked
    assert colored[1, 1].tolist() == [0, 0, 0]  # NaN
    assert colored[1, 0].any()  # the largest disparity is coloured
    path = tmp_path / 'c.png'
    write_color(path, DISP, VALID, max_disparity_px=192)
    assert cv2.imread(str(path)).shape == (2, 3, 3)
    with pytest.raises(InputError, match='max_disparity_px'):
        colorize_disparity(DISP, max_disparity_px=0)


def _with_bad_colour_profile(png: bytes) -> bytes:
    """``png`` with an iCCP chunk whose profile is not one (libpng warns about it)."""
    body = b'iCCP' + b'broken\x00\x00' + zlib.compress(b'not an ICC profile' * 8)
    chunk = (len(body) - 4).to_bytes(4, 'big') + body + zlib.crc32(body).to_bytes(4, 'big')
    after_header = 8 + 25  # signature, then IHDR: length, type, 13 bytes, CRC
    return png[:after_header] + chunk + png[after_header:]


def test_read_image_ignores_a_malformed_colour_profile_silently(
        tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    bgr = np.random.default_rng(0).integers(0, 256, (6, 7, 3), dtype=np.uint8)
    ok, encoded = cv2.imencode('.png', bgr)
    assert ok
    path = tmp_path / 'profiled.png'
    path.write_bytes(_with_bad_colour_profile(encoded.tobytes()))
    capfd.readouterr()
    assert cv2.imread(str(path), cv2.IMREAD_UNCHANGED) is not None
    assert 'iCCP' in capfd.readouterr().err  # OpenCV's own reader complains ...
    np.testing.assert_array_equal(read_image(path), bgr[..., ::-1])
    assert capfd.readouterr().err == ''  # ... read_image does not
