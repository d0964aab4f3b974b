"""Reading images and reading/writing disparity maps (``.npy``, ``.pfm``, KITTI ``.png``).

Conventions:

- Images are returned as NumPy arrays in **RGB** order (``H x W x 3``) or ``H x W`` for
  single-channel files, ``uint8`` or ``uint16`` as stored; an alpha channel is dropped.
- Disparity maps are ``float32`` ``H x W`` in pixels. Invalid pixels are written as **0** in
  every format (the KITTI convention: a disparity of 0 means "no estimate"). KITTI PNGs
  store ``round(disparity * 256)`` as ``uint16``; a valid disparity below 1/256 px is
  stored as 1 so that it is not read back as invalid.
- PFM follows the Middlebury/Scene Flow layout: little-endian ``float32``, rows bottom to
  top, a negative scale line.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np
import numpy.typing as npt

from acv_core.errors import InputError

__all__ = [
    'DISPARITY_SUFFIXES',
    'KITTI_DISPARITY_SCALE',
    'colorize_disparity',
    'read_disparity',
    'read_image',
    'read_pfm',
    'without_png_colour_profile',
    'write_color',
    'write_disparity',
    'write_pfm',
]

#: Output formats of :func:`write_disparity`, chosen by file name ending.
DISPARITY_SUFFIXES = ('.npy', '.pfm', '.png')
#: KITTI disparity PNGs store disparity x 256 as uint16.
KITTI_DISPARITY_SCALE = 256.0
_UINT16_MAX = 65535

FloatImage = npt.NDArray[np.float32]
BoolImage = npt.NDArray[np.bool_]
Image = npt.NDArray[np.uint8] | npt.NDArray[np.uint16]


def _suffix(path: Path, allowed: tuple[str, ...], what: str) -> str:
    suffix = path.suffix.lower()
    if suffix not in allowed:
        raise InputError(f'{path}: unsupported {what} format {suffix!r}; use {", ".join(allowed)}')
    return suffix


_PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'


def without_png_colour_profile(data: bytes) -> bytes:
    """``data`` without its iCCP chunks if it is a PNG (else unchanged).

    Nothing here applies colour profiles (OpenCV ignores them too), and OpenCV's libpng
    prints a warning for each malformed one (scikit-image's ``page.png``, many phone and
    editor exports): dropping the chunk keeps the pixels and silences it.
    """
    if not data.startswith(_PNG_SIGNATURE):
        return data
    kept = [_PNG_SIGNATURE]
    pos = len(_PNG_SIGNATURE)
    while pos + 8 <= len(data):
        length = int.from_bytes(data[pos:pos + 4], 'big')
        end = pos + 12 + length  # length, type, data, CRC
        if data[pos + 4:pos + 8] != b'iCCP':
            kept.append(data[pos:end])
        pos = end
    kept.append(data[pos:])
    return b''.join(kept)


DecodedImage = npt.NDArray[np.integer[Any] | np.floating[Any]]


def _decode(file: Path) -> DecodedImage | None:
    """``cv2.imread(file, IMREAD_UNCHANGED)`` without libpng's colour-profile warnings."""
    try:
        data = without_png_colour_profile(file.read_bytes())
    except OSError as exc:
        raise InputError(f'{file}: cannot read ({exc.strerror or exc})') from None
    if not data:
        return None
    image: DecodedImage | None = cv2.imdecode(np.frombuffer(data, np.uint8),
                                              cv2.IMREAD_UNCHANGED)
    return image


def read_image(path: str | os.PathLike[str]) -> Image:
    """Read an 8- or 16-bit image file as RGB ``H x W x 3`` or single-channel ``H x W``."""
    file = Path(path)
    if not file.is_file():
        raise InputError(f'image {file} not found' if not file.exists() else f'{file}: not a file')
    image = _decode(file)
    if image is None:
        raise InputError(f'{file}: not a readable image')
    if image.dtype not in (np.uint8, np.uint16):
        raise InputError(f'{file}: expected an 8- or 16-bit image, got {image.dtype}')
    if image.ndim == 3:
        channels = image.shape[2]
        if channels == 1:
            image = image[:, :, 0]
        elif channels == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        elif channels == 4:
            image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
        else:
            raise InputError(f'{file}: expected 1, 3 or 4 channels, got {channels}')
    return cast(Image, np.ascontiguousarray(image))


def _invalid_to_zero(disparity: npt.ArrayLike, valid: npt.ArrayLike | None) -> FloatImage:
    disp = np.array(disparity, dtype=np.float32, copy=True)
    if disp.ndim != 2:
        raise InputError(f'disparity must be H x W, got shape {disp.shape}')
    keep = np.isfinite(disp)
    if valid is not None:
        valid_a = np.asarray(valid, dtype=bool)
        if valid_a.shape != disp.shape:
            raise InputError(
                f'valid mask must have the disparity shape {disp.shape}, got {valid_a.shape}'
            )
        keep &= valid_a
    disp[~keep] = 0.0
    return disp


def write_pfm(path: str | os.PathLike[str], image: npt.ArrayLike) -> None:
    """Write a single-channel float32 PFM (little-endian, rows bottom to top)."""
    data = np.asarray(image, dtype='<f4')
    if data.ndim != 2:
        raise InputError(f'PFM writer expects H x W, got shape {data.shape}')
    height, width = data.shape
    with open(path, 'wb') as stream:
        stream.write(f'Pf\n{width} {height}\n-1.0\n'.encode('ascii'))
        stream.write(np.ascontiguousarray(np.flipud(data)).tobytes())


_PFM_HEADER = re.compile(rb'^(PF|Pf)\s+(\d+)\s+(\d+)\s+(-?[0-9.eE+-]+)\s')


def read_pfm(path: str | os.PathLike[str]) -> FloatImage:
    """Read a PFM file (``Pf`` single channel or ``PF`` colour) as float32, top row first."""
    file = Path(path)
    raw = file.read_bytes()
    match = _PFM_HEADER.match(raw)
    if match is None:
        raise InputError(f'{file}: not a PFM file')
    kind, width, height, scale_text = match.groups()
    channels = 3 if kind == b'PF' else 1
    try:
        scale = float(scale_text)
    except ValueError:
        raise InputError(f'{file}: bad PFM scale {scale_text!r}') from None
    dtype = '<f4' if scale < 0 else '>f4'
    count = int(width) * int(height) * channels
    body = raw[match.end() :]
    if len(body) < count * 4:
        raise InputError(f'{file}: PFM data is truncated')
    data = np.frombuffer(body, dtype=dtype, count=count).astype(np.float32)
    shape = (int(height), int(width), channels) if channels == 3 else (int(height), int(width))
    result: FloatImage = np.ascontiguousarray(np.flipud(data.reshape(shape)))
    return result


def write_disparity(
    path: str | os.PathLike[str],
    disparity: npt.ArrayLike,
    valid: npt.ArrayLike | None = None,
) -> None:
    """Write a disparity map by file ending: ``.npy``, ``.pfm`` or KITTI ``.png`` (0 = invalid)."""
    file = Path(path)
    suffix = _suffix(file, DISPARITY_SUFFIXES, 'disparity')
    disp = _invalid_to_zero(disparity, valid)
    if suffix == '.npy':
        np.save(file, disp)
    elif suffix == '.pfm':
        write_pfm(file, disp)
    else:
        scaled = np.rint(disp.astype(np.float64) * KITTI_DISPARITY_SCALE)
        encoded = np.clip(scaled, 0, _UINT16_MAX).astype(np.uint16)
        encoded[(disp > 0) & (encoded == 0)] = 1
        _imwrite(file, encoded)


def read_disparity(path: str | os.PathLike[str]) -> FloatImage:
    """Read a disparity map written by :func:`write_disparity` (or KITTI / Scene Flow GT)."""
    file = Path(path)
    suffix = _suffix(file, DISPARITY_SUFFIXES, 'disparity')
    if not file.is_file():
        raise InputError(f'disparity file {file} not found')
    if suffix == '.npy':
        data = np.load(file, allow_pickle=False)
        if data.ndim != 2:
            raise InputError(f'{file}: expected an H x W array, got shape {data.shape}')
        result: FloatImage = data.astype(np.float32, copy=False)
        return result
    if suffix == '.pfm':
        pfm = read_pfm(file)
        return pfm if pfm.ndim == 2 else np.ascontiguousarray(pfm[:, :, 0])
    encoded = _decode(file)
    if encoded is None or encoded.dtype != np.uint16 or encoded.ndim != 2:
        raise InputError(f'{file}: not a 16-bit single-channel KITTI disparity PNG')
    return (encoded.astype(np.float32) / np.float32(KITTI_DISPARITY_SCALE)).astype(np.float32)


def colorize_disparity(
    disparity: npt.ArrayLike,
    valid: npt.ArrayLike | None = None,
    *,
    max_disparity_px: float | None = None,
) -> npt.NDArray[np.uint8]:
    """Colour-map a disparity (TURBO, near = warm) as BGR ``uint8``; invalid pixels are black.

    The colour scale runs from 0 to ``max_disparity_px``, by default the largest valid
    disparity of this map.
    """
    disp = _invalid_to_zero(disparity, valid)
    shown = disp > 0
    top = max_disparity_px
    if top is None:
        top = float(disp[shown].max()) if shown.any() else 1.0
    if not top > 0:
        raise InputError(f'max_disparity_px must be > 0, got {top}')
    levels = np.clip(np.rint(disp * (255.0 / top)), 0, 255).astype(np.uint8)
    colored: npt.NDArray[np.uint8] = cv2.applyColorMap(levels, cv2.COLORMAP_TURBO)
    colored[~shown] = 0
    return colored


def write_color(
    path: str | os.PathLike[str],
    disparity: npt.ArrayLike,
    valid: npt.ArrayLike | None = None,
    *,
    max_disparity_px: float | None = None,
) -> None:
    """Write :func:`colorize_disparity` output as an image file (``.png`` recommended)."""
    _imwrite(Path(path), colorize_disparity(disparity, valid, max_disparity_px=max_disparity_px))


def _imwrite(file: Path, image: Image) -> None:
    if not file.parent.is_dir():
        raise FileNotFoundError(f'cannot write {file}: folder {file.parent} does not exist')
    try:
        written = cv2.imwrite(str(file), image)
    except cv2.error as exc:
        raise InputError(f'cannot write {file}: {str(exc).strip().splitlines()[-1]}') from None
    if not written:
        raise OSError(f'cannot write {file}')
