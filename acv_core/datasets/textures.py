"""Surface textures for the synthetic stereo scenes of :mod:`acv_core.datasets.synthetic`.

Every generator takes a NumPy ``Generator`` and an output size and returns a float32
``(H, W, 3)`` RGB image in ``[0, 1]``. All of them are vectorised (small random arrays
resized with OpenCV, closed-form patterns), so a full 256x512 texture costs well under a
millisecond or two.

Natural-image crops come from photographs that ship inside installed Python packages
(scikit-image's ``data`` folder, when that package is installed) or from a folder the
caller names; nothing is ever downloaded. Without any photograph the natural kind falls
back to multi-scale noise, and :func:`natural_image_names` says which photographs exist.
"""

from __future__ import annotations

import functools
import importlib.util
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from acv_core.datasets.files import read_image
from acv_core.errors import InputError

__all__ = [
    'PHOTOGRAPHIC_PHOTOS',
    'TEXTURE_KINDS',
    'TRAINING_PHOTOS',
    'VALIDATION_PHOTOS',
    'Texture',
    'flat_texture',
    'load_photos',
    'natural_image_names',
    'natural_texture',
    'noise_texture',
    'pattern_texture',
    'render_texture',
    'stripe_texture',
]

Texture = NDArray[np.float32]

#: Kinds understood by :func:`render_texture`.
TEXTURE_KINDS: tuple[str, ...] = ('natural', 'noise', 'stripes', 'pattern', 'flat')

#: Photographs of scikit-image's data folder used for training scenes (file stems).
TRAINING_PHOTOS: tuple[str, ...] = (
    'astronaut', 'brick', 'camera', 'cell', 'coffee', 'coins', 'color', 'grass', 'gravel',
    'hubble_deep_field', 'ihc', 'moon', 'page', 'retina', 'text',
)
#: The training photographs with texture almost everywhere (no mostly dark, smooth, printed or
#: flat-patch ones): the textures of :meth:`acv_core.datasets.synthetic.SceneConfig.photographic`.
PHOTOGRAPHIC_PHOTOS: tuple[str, ...] = (
    'astronaut', 'brick', 'camera', 'coffee', 'coins', 'grass', 'gravel', 'ihc', 'retina',
)
#: Photographs held out for the validation scenes (never seen in training).
VALIDATION_PHOTOS: tuple[str, ...] = ('chelsea', 'rocket', 'clock_motion')

_PHOTO_SUFFIXES = ('.png', '.jpg', '.jpeg', '.bmp', '.tif', '.tiff', '.webp', '.ppm')
_MAX_PHOTO_SIDE_PX = 1024


def _package_photo_dir() -> Path | None:
    """scikit-image's bundled data folder, located without importing the package."""
    spec = importlib.util.find_spec('skimage')
    if spec is None or spec.origin is None:
        return None
    folder = Path(spec.origin).parent / 'data'
    return folder if folder.is_dir() else None


def _read_photo(path: Path) -> Texture | None:
    try:
        image = read_image(path)  # RGB or grey, 8 or 16 bit; colour profiles dropped
    except InputError:
        return None
    if min(image.shape[:2]) < 64:
        return None
    rgb: NDArray[Any] = (image // 257).astype(np.uint8) if image.dtype == np.uint16 else image
    if rgb.ndim == 2:
        rgb = cv2.cvtColor(rgb, cv2.COLOR_GRAY2RGB)
    scale = _MAX_PHOTO_SIDE_PX / max(rgb.shape[:2])
    if scale < 1.0:
        rgb = cv2.resize(rgb, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return (rgb.astype(np.float32) / 255.0).astype(np.float32)


@functools.cache
def _photos_cached(names: tuple[str, ...], folder: str | None) -> tuple[Texture, ...]:
    photos: list[Texture] = []
    if folder is not None:
        root = Path(folder)
        paths = sorted(p for p in root.rglob('*') if p.suffix.lower() in _PHOTO_SUFFIXES)
    else:
        package_dir = _package_photo_dir()
        if package_dir is None:
            return ()
        paths = []
        for name in names:
            paths.extend(sorted(package_dir.glob(f'{name}.*')))
    for path in paths:
        photo = _read_photo(path)
        if photo is not None:
            photos.append(photo)
    return tuple(photos)


def load_photos(names: Sequence[str], folder: str | Path | None = None) -> tuple[Texture, ...]:
    """Photographs to crop textures from, cached per process.

    With ``folder`` every image below it is used and ``names`` is ignored; otherwise the
    named photographs of the installed scikit-image data folder (empty when absent).
    """
    return _photos_cached(tuple(names), None if folder is None else str(folder))


def natural_image_names() -> list[str]:
    """Stems of the photographs found in installed packages (for reports and metadata)."""
    folder = _package_photo_dir()
    if folder is None:
        return []
    wanted = set(TRAINING_PHOTOS) | set(VALIDATION_PHOTOS)
    return sorted(p.stem for p in folder.iterdir() if p.stem in wanted)


def _random_colour(rng: np.random.Generator) -> NDArray[np.float32]:
    return rng.random(3).astype(np.float32)


def _two_tone(rng: np.random.Generator, t: NDArray[np.float32]) -> Texture:
    """Map a scalar field in [0, 1] onto the segment between two random colours."""
    a = _random_colour(rng)
    b = _random_colour(rng)
    out = a[None, None, :] + t[..., None] * (b - a)[None, None, :]
    return out.astype(np.float32)


def _normalise(field: NDArray[np.float32]) -> NDArray[np.float32]:
    lo = float(field.min())
    hi = float(field.max())
    return ((field - lo) / max(hi - lo, 1e-6)).astype(np.float32)


def noise_texture(rng: np.random.Generator, height: int, width: int) -> Texture:
    """Multi-scale value noise with a random spectral slope, grey or per-channel colour."""
    channels = 3 if rng.random() < 0.5 else 1
    slope = rng.uniform(0.0, 1.6)  # amplitude ~ cell_size**slope: 0 = white-ish, 1.6 = cloudy
    cells = [c for c in (1, 2, 4, 8, 16, 32, 64) if c < max(height, width)]
    field = np.zeros((height, width, channels), np.float32)
    for cell in cells:
        if rng.random() < 0.25:
            continue
        small = rng.random((height // cell + 2, width // cell + 2, channels)).astype(np.float32)
        if cell == 1:
            layer = small[:height, :width]
        else:
            interp = cv2.INTER_CUBIC if rng.random() < 0.5 else cv2.INTER_LINEAR
            big = np.asarray(cv2.resize(small, (small.shape[1] * cell, small.shape[0] * cell),
                                        interpolation=interp), dtype=np.float32)
            layer = big[:height, :width]
        field += float(cell) ** slope * layer.reshape(height, width, channels)
    if not field.any():
        field = rng.random((height, width, channels)).astype(np.float32)
    field = _normalise(field)
    if channels == 3:
        return field
    return _two_tone(rng, field[..., 0])


def stripe_texture(rng: np.random.Generator, height: int, width: int) -> Texture:
    """Straight stripes (sine, square or triangle) at a random angle and period."""
    angle = rng.uniform(0.0, np.pi)
    period = rng.uniform(2.5, 48.0)
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    phase = (x * np.cos(angle) + y * np.sin(angle)) / period + rng.random()
    wave = rng.integers(3)
    if wave == 0:
        t = 0.5 + 0.5 * np.sin(2.0 * np.pi * phase)
    elif wave == 1:
        t = (np.mod(phase, 1.0) < rng.uniform(0.2, 0.8)).astype(np.float32)
    else:
        t = np.abs(2.0 * np.mod(phase, 1.0) - 1.0)
    out = _two_tone(rng, t.astype(np.float32))
    if rng.random() < 0.5:
        out += 0.1 * (noise_texture(rng, height, width) - 0.5)
    return out


def pattern_texture(rng: np.random.Generator, height: int, width: int) -> Texture:
    """Repetitive patterns: (rotated) checkerboards, dot grids or a tiled random tile."""
    kind = rng.integers(3)
    if kind == 2:
        tile_h = int(rng.integers(3, 24))
        tile_w = int(rng.integers(3, 24))
        tile = noise_texture(rng, tile_h, tile_w)
        reps = (height // tile_h + 1, width // tile_w + 1, 1)
        return np.tile(tile, reps)[:height, :width].astype(np.float32)
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    angle = rng.uniform(0.0, np.pi / 2) if rng.random() < 0.5 else 0.0
    u = x * np.cos(angle) + y * np.sin(angle)
    v = -x * np.sin(angle) + y * np.cos(angle)
    cell = rng.uniform(3.0, 32.0)
    if kind == 0:
        t = ((np.floor(u / cell) + np.floor(v / cell)) % 2).astype(np.float32)
    else:
        fu = np.mod(u / cell, 1.0) - 0.5
        fv = np.mod(v / cell, 1.0) - 0.5
        t = (fu * fu + fv * fv < rng.uniform(0.03, 0.2)).astype(np.float32)
    return _two_tone(rng, t)


def flat_texture(rng: np.random.Generator, height: int, width: int) -> Texture:
    """Textureless: one colour with at most a faint gradient and faint noise."""
    colour = _random_colour(rng)
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    gradient = rng.uniform(-0.1, 0.1) * x / max(width, 1) + rng.uniform(-0.1, 0.1) * y / max(
        height, 1
    )
    out = colour[None, None, :] + gradient[..., None]
    noise = rng.normal(0.0, rng.uniform(0.0, 0.01), (height, width, 1))
    return np.asarray(out + noise, dtype=np.float32)


def natural_texture(
    rng: np.random.Generator, height: int, width: int, photos: Sequence[Texture]
) -> Texture:
    """A random crop of a photograph: random scale, rotation, flip and colour jitter."""
    if not photos:
        return noise_texture(rng, height, width)
    photo = photos[int(rng.integers(len(photos)))]
    ph, pw = photo.shape[:2]
    scale = float(np.exp(rng.uniform(np.log(0.35), np.log(2.0))))
    angle = rng.uniform(-30.0, 30.0) if rng.random() < 0.5 else 0.0
    centre = (rng.uniform(0.2, 0.8) * pw, rng.uniform(0.2, 0.8) * ph)
    matrix = cv2.getRotationMatrix2D(centre, angle, scale)
    # Move the chosen centre to the middle of the output.
    matrix[0, 2] += width / 2 - centre[0]
    matrix[1, 2] += height / 2 - centre[1]
    out = cv2.warpAffine(photo, matrix, (width, height), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REFLECT101)
    if rng.random() < 0.5:
        out = out[:, ::-1]
    if rng.random() < 0.3:
        out = out[..., rng.permutation(3)]
    return np.ascontiguousarray(out, dtype=np.float32)


def render_texture(
    kind: str, rng: np.random.Generator, height: int, width: int,
    photos: Sequence[Texture] = (),
) -> Texture:
    """A texture of ``kind`` (one of :data:`TEXTURE_KINDS`), with random contrast."""
    makers: dict[str, Callable[[np.random.Generator, int, int], Texture]] = {
        'noise': noise_texture,
        'stripes': stripe_texture,
        'pattern': pattern_texture,
        'flat': flat_texture,
    }
    if kind == 'natural':
        out = natural_texture(rng, height, width, photos)
    else:
        out = makers[kind](rng, height, width)
    if kind != 'flat':
        contrast = rng.uniform(0.3, 1.2)
        mean = out.mean(axis=(0, 1), keepdims=True)
        out = mean + contrast * (out - mean)
    return np.clip(out, 0.0, 1.0).astype(np.float32)
