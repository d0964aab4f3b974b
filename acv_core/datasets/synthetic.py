"""Synthetic rectified stereo pairs with exact ground truth: layered 2.5D scenes.

A scene is a stack of textured surface layers seen by a rectified camera pair: a full-frame
background (slanted or curved), optionally a ground plane, and many foreground objects
(polygons, ellipses, thin bars, shapes with holes), each with its own, possibly slanted or
curved, disparity field ``d(u, y)`` in left-image pixels, and its own texture (photograph
crops, multi-scale noise, stripes, repetitive patterns, textureless colour; see
:mod:`acv_core.datasets.textures`), sometimes with view-dependent specular highlights.

Rendering is exact and occlusion-correct: each layer's mask and texture live in the left
camera's coordinates ``(u, y)`` on a canvas that extends ``max_disparity_px`` beyond the
right border. The left view shows, at every pixel, the layer with the largest disparity
(z-buffer). The right view is rendered layer by layer in depth order the same way: for a
right pixel ``x`` each layer is sampled where ``u - d(u, y) = x`` (solved by Newton's method,
closed-form for planes), so the right view also shows surfaces hidden in the left view,
and sub-pixel disparities are exact. Ground truth is the left view's disparity at every
pixel, occluded ones included, as in SceneFlow; ``non_occluded`` marks left pixels whose
surface point is visible in the right view.

Both views then pass through the same kind of camera: scene-wide gain, gamma, vignetting
and blur, each view off by a small random amount (as two cameras of one rig differ), and
independent noise. Everything is drawn from ``numpy.random.default_rng(seed)``, so a seed
fixes the pair.
:class:`SceneConfig` sets the distribution; :meth:`SceneConfig.training` and
:meth:`SceneConfig.validation` differ on purpose (other photographs, object counts, sizes,
texture mix and photometrics), and :func:`validation_set` uses seeds that training never
draws (:func:`training_seed` stays below :data:`VALIDATION_SEED_BASE`).
:meth:`SceneConfig.photographic` is a training distribution whose good matches are as
trustworthy as a photograph's (mostly photograph crops, milder camera differences).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from acv_core.datasets.textures import (
    PHOTOGRAPHIC_PHOTOS,
    TEXTURE_KINDS,
    TRAINING_PHOTOS,
    VALIDATION_PHOTOS,
    Texture,
    load_photos,
    render_texture,
)
from acv_core.errors import InputError

__all__ = [
    'SHAPE_KINDS',
    'VALIDATION_PAIRS',
    'VALIDATION_SEED_BASE',
    'SceneConfig',
    'SyntheticPair',
    'generate_pair',
    'training_seed',
    'validation_set',
]

#: Foreground shape kinds understood by :class:`SceneConfig`.
SHAPE_KINDS: tuple[str, ...] = ('polygon', 'ellipse', 'bar', 'holed')
#: Validation scenes use seeds from here on; training seeds stay below it.
VALIDATION_SEED_BASE = 2**40
#: Default size of the held-out validation set.
VALIDATION_PAIRS = 24

_NEWTON_STEPS = 4
_MAX_TOTAL_SLOPE = 0.8  # |d d / d u| stays below this, so u -> u - d(u) is monotonic
_NOISE_BANK_SIZE = 3 * 2**20
_NOISE_BANK_SEED = 20220319
_NOISE_BANK_UNIT = 64.0


@dataclass(frozen=True)
class SceneConfig:
    """Distribution of synthetic scenes. Ranges are ``(low, high)``, drawn uniformly.

    Attributes:
        objects: number of foreground objects.
        object_size: object radius as a fraction of the image height (log-uniform).
        shape_weights: relative frequency of each of :data:`SHAPE_KINDS`.
        texture_weights: relative frequency of each of
        :data:`~acv_core.datasets.textures.TEXTURE_KINDS`.
        scene_depth: the scene's largest disparity as a fraction of ``max_disparity_px``.
        background_depth: background disparity as a fraction of the scene's largest.
        min_disparity_px: smallest disparity anywhere (ground truth stays > 0).
        slant_probability: chance that an object's disparity is a slanted plane.
        max_slant: largest disparity gradient of a slanted object (px per px).
        curved_probability: chance that an object or the background is curved.
        ground_probability: chance of a ground plane rising towards the bottom.
        highlight_probability: chance that a layer carries view-dependent highlights.
        photos: photograph names (scikit-image data stems) to crop textures from.
        photo_dir: a folder of photographs to use instead of ``photos``.
        gain: brightness gain of the scene's cameras.
        view_gain: per-view gain difference (1 +- this).
        channel_gain: per-view, per-channel gain difference (1 +- this).
        gamma: gamma of the scene's cameras.
        view_gamma: per-view gamma difference (+- this).
        vignetting: corner darkening of the scene's cameras (fraction).
        view_vignetting: per-view vignetting difference (+- this).
        blur_sigma_px: Gaussian blur sigma of the scene's cameras.
        view_blur_px: per-view blur sigma difference (+- this).
        noise_std: per-view additive Gaussian noise (image range 0..1), drawn per view.
    """

    objects: tuple[int, int] = (6, 22)
    object_size: tuple[float, float] = (0.04, 0.5)
    shape_weights: tuple[float, ...] = (0.35, 0.25, 0.2, 0.2)
    texture_weights: tuple[float, ...] = (0.35, 0.3, 0.12, 0.13, 0.1)
    scene_depth: tuple[float, float] = (0.15, 1.0)
    background_depth: tuple[float, float] = (0.0, 0.4)
    min_disparity_px: float = 0.5
    slant_probability: float = 0.5
    max_slant: float = 0.3
    curved_probability: float = 0.25
    ground_probability: float = 0.3
    highlight_probability: float = 0.15
    photos: tuple[str, ...] = TRAINING_PHOTOS
    photo_dir: str | None = None
    gain: tuple[float, float] = (0.6, 1.3)
    view_gain: float = 0.04
    channel_gain: float = 0.015
    gamma: tuple[float, float] = (0.8, 1.25)
    view_gamma: float = 0.03
    vignetting: tuple[float, float] = (0.0, 0.3)
    view_vignetting: float = 0.05
    blur_sigma_px: tuple[float, float] = (0.0, 1.0)
    view_blur_px: float = 0.2
    noise_std: tuple[float, float] = (0.0, 0.02)

    @classmethod
    def training(cls) -> SceneConfig:
        """The distribution used for training."""
        return cls()

    @classmethod
    def photographic(cls) -> SceneConfig:
        """Training scenes that match like photographs: mostly crops of the richer training
        photographs, few stripes, repetitive patterns or textureless patches, and two cameras
        that differ less. Where the generator's hardest textures teach that a good match
        means little, these teach where it means much (``acv-stereo train-refinement
        --photographic-scenes``)."""
        return replace(
            cls(),
            texture_weights=(0.8, 0.12, 0.02, 0.03, 0.03),
            highlight_probability=0.08,
            photos=PHOTOGRAPHIC_PHOTOS,
            view_gain=0.02,
            channel_gain=0.008,
            view_gamma=0.015,
            view_vignetting=0.03,
            blur_sigma_px=(0.0, 0.8),
            view_blur_px=0.1,
            noise_std=(0.0, 0.01),
        )

    @classmethod
    def validation(cls) -> SceneConfig:
        """The held-out distribution: other photographs, counts, sizes and photometrics."""
        return replace(
            cls(),
            objects=(4, 14),
            object_size=(0.06, 0.4),
            shape_weights=(0.3, 0.35, 0.15, 0.2),
            texture_weights=(0.5, 0.25, 0.08, 0.1, 0.07),
            scene_depth=(0.2, 0.9),
            background_depth=(0.02, 0.3),
            slant_probability=0.6,
            max_slant=0.25,
            curved_probability=0.3,
            ground_probability=0.4,
            highlight_probability=0.2,
            photos=VALIDATION_PHOTOS,
            gain=(0.7, 1.2),
            view_gain=0.03,
            channel_gain=0.01,
            gamma=(0.85, 1.2),
            view_gamma=0.02,
            vignetting=(0.05, 0.25),
            view_vignetting=0.04,
            blur_sigma_px=(0.2, 0.8),
            view_blur_px=0.15,
            noise_std=(0.003, 0.015),
        )

    def validate(self) -> None:
        """Raise :class:`InputError` for an inconsistent configuration."""
        if len(self.shape_weights) != len(SHAPE_KINDS) or sum(self.shape_weights) <= 0:
            raise InputError(f'shape_weights needs {len(SHAPE_KINDS)} weights with a '
                             f'positive sum {SHAPE_KINDS}, got {self.shape_weights}')
        if len(self.texture_weights) != len(TEXTURE_KINDS) or sum(self.texture_weights) <= 0:
            raise InputError(f'texture_weights needs {len(TEXTURE_KINDS)} weights with a '
                             f'positive sum {TEXTURE_KINDS}, got {self.texture_weights}')
        if self.objects[0] < 0 or self.objects[1] < self.objects[0]:
            raise InputError(f'objects must be 0 <= low <= high, got {self.objects}')
        if not 0 < self.object_size[0] <= self.object_size[1]:
            raise InputError(f'object_size must be 0 < low <= high, got {self.object_size}')
        if not 0 < self.scene_depth[0] <= self.scene_depth[1] <= 1:
            raise InputError(f'scene_depth must be 0 < low <= high <= 1, got {self.scene_depth}')
        if self.min_disparity_px <= 0:
            raise InputError(f'min_disparity_px must be > 0, got {self.min_disparity_px}')
        if not 0 <= self.max_slant < _MAX_TOTAL_SLOPE:
            raise InputError(f'max_slant must be in [0, {_MAX_TOTAL_SLOPE}), got {self.max_slant}')


@dataclass(frozen=True)
class SyntheticPair:
    """One rendered pair: ``left``/``right`` uint8 (H, W, 3) RGB, ``disparity`` float32
    (H, W) left-view ground truth (> 0 everywhere, occluded pixels included) and
    ``non_occluded`` bool (H, W): the left pixel's surface point is visible in the right view.
    """

    left: NDArray[np.uint8]
    right: NDArray[np.uint8]
    disparity: NDArray[np.float32]
    non_occluded: NDArray[np.bool_]


@dataclass(frozen=True)
class _Field:
    """Disparity of a layer in left-image pixels:
    ``clip(a + bx*du + by*dy + qxx*du^2 + qxy*du*dy + qyy*dy^2 + amp*sin(wx*u + wy*y + phase))``
    with ``du = u - cu``, ``dy = y - cy``, clipped to ``[lo, hi]``.
    """

    a: float
    cu: float
    cy: float
    lo: float
    hi: float
    bx: float = 0.0
    by: float = 0.0
    qxx: float = 0.0
    qxy: float = 0.0
    qyy: float = 0.0
    amp: float = 0.0
    wx: float = 0.0
    wy: float = 0.0
    phase: float = 0.0

    def raw(self, u: NDArray[np.float32], y: NDArray[np.float32]) -> NDArray[np.float32]:
        du = u - np.float32(self.cu)
        dy = y - np.float32(self.cy)
        d = self.a + self.bx * du + self.by * dy
        if self.qxx or self.qxy or self.qyy:
            d = d + (self.qxx * du + self.qxy * dy) * du + self.qyy * dy * dy
        if self.amp:
            d = d + self.amp * np.sin(self.wx * u + self.wy * y + self.phase)
        return np.asarray(d, dtype=np.float32)

    def value(self, u: NDArray[np.float32], y: NDArray[np.float32]) -> NDArray[np.float32]:
        return np.clip(self.raw(u, y), self.lo, self.hi).astype(np.float32)

    def slope(self, u: NDArray[np.float32], y: NDArray[np.float32]) -> NDArray[np.float32]:
        """d d / d u, zero where the field is clipped."""
        du = u - np.float32(self.cu)
        dy = y - np.float32(self.cy)
        s = self.bx + 2.0 * self.qxx * du + self.qxy * dy
        if self.amp:
            s = s + self.amp * self.wx * np.cos(self.wx * u + self.wy * y + self.phase)
        raw = self.raw(u, y)
        s = np.where((raw < self.lo) | (raw > self.hi), 0.0, s)
        return np.asarray(s, dtype=np.float32)

    def solve_left_u(self, x: NDArray[np.float32], y: NDArray[np.float32]) -> NDArray[np.float32]:
        """The left coordinate ``u`` seen at right coordinate ``x``: ``u - d(u, y) = x``."""
        if not (self.qxx or self.qxy or self.amp):
            # Planar in u: solve the unclipped plane, then clipping is exact because
            # u - d(u) is increasing (u = x + clip(raw(u_plane))).
            u_plane = (x + self.a - self.bx * self.cu + self.by * (y - self.cy)
                       + self.qyy * (y - self.cy) ** 2) / (1.0 - self.bx)
            return np.asarray(x + self.value(u_plane, y), dtype=np.float32)
        u = x + self.value(x, y)
        for _ in range(_NEWTON_STEPS):
            g = u - self.value(u, y) - x
            u = u - g / (1.0 - self.slope(u, y))
        return np.asarray(u, dtype=np.float32)


@dataclass
class _Highlight:
    cu: float
    cy: float
    radius: float
    strength: float
    shift_px: float  # extra displacement in the right view: not a surface point
    colour: NDArray[np.float32]


@dataclass
class _Layer:
    y0: int
    x0: int
    mask: NDArray[np.float32]  # (h, w) 0/1 in canvas coordinates from (y0, x0)
    texture: Texture  # (h, w, 3)
    field: _Field
    highlights: list[_Highlight]


def training_seed(run_seed: int, index: int) -> int:
    """Seed of training sample ``index`` of a run; always below :data:`VALIDATION_SEED_BASE`."""
    mixed = np.random.SeedSequence([run_seed, index]).generate_state(2, np.uint32)
    return (int(mixed[0]) << 8 ^ int(mixed[1])) % VALIDATION_SEED_BASE


def _choice(rng: np.random.Generator, names: tuple[str, ...], weights: tuple[float, ...]) -> str:
    p = np.asarray(weights, dtype=np.float64)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def _uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    return float(rng.uniform(bounds[0], bounds[1])) if bounds[1] > bounds[0] else bounds[0]


def _shape_mask(rng: np.random.Generator, kind: str, radius: float,
                ) -> tuple[NDArray[np.float32], float, float]:
    """A shape's 0/1 mask and the offset of its centre inside the mask."""
    if kind == 'bar':
        length = radius * rng.uniform(2.0, 6.0)
        thickness = rng.uniform(1.2, max(2.0, min(10.0, 0.3 * radius)))
        angle = rng.uniform(0.0, np.pi)
        c, s = math.cos(angle), math.sin(angle)
        half = np.array([[length / 2, thickness / 2], [-length / 2, thickness / 2],
                         [-length / 2, -thickness / 2], [length / 2, -thickness / 2]])
        pts = half @ np.array([[c, s], [-s, c]])
    else:
        n = int(rng.integers(3, 11)) if kind != 'ellipse' else 48
        angles = np.sort(rng.uniform(0.0, 2 * np.pi, n)) if kind != 'ellipse' else (
            np.linspace(0.0, 2 * np.pi, n, endpoint=False))
        if kind == 'ellipse':
            ax_a, ax_b = radius, radius * rng.uniform(0.3, 1.0)
            rot = rng.uniform(0.0, np.pi)
            ex, ey = ax_a * np.cos(angles), ax_b * np.sin(angles)
            pts = np.stack([ex * np.cos(rot) - ey * np.sin(rot),
                            ex * np.sin(rot) + ey * np.cos(rot)], axis=1)
        else:
            radii = radius * rng.uniform(0.45, 1.0, n)
            pts = np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)
    lo = np.floor(pts.min(axis=0)) - 1
    hi = np.ceil(pts.max(axis=0)) + 2
    w, h = int(hi[0] - lo[0]), int(hi[1] - lo[1])
    mask = np.zeros((h, w), np.uint8)
    shift = 4  # sub-pixel vertex precision for fillPoly
    poly = np.round((pts - lo) * (1 << shift)).astype(np.int32)
    cv2.fillPoly(mask, [poly], 1, lineType=cv2.LINE_8, shift=shift)
    if kind == 'holed':
        inner = rng.uniform(0.25, 0.6)
        offset = rng.uniform(-0.15, 0.15, 2) * radius
        hole = np.round((pts * inner + offset - lo) * (1 << shift)).astype(np.int32)
        if rng.random() < 0.5:  # an elliptical hole instead of a scaled copy
            centre = (round((offset[0] - lo[0]) * (1 << shift)),
                      round((offset[1] - lo[1]) * (1 << shift)))
            axes = (int(radius * inner * (1 << shift)), int(radius * inner * 0.7 * (1 << shift)))
            cv2.ellipse(mask, centre, axes, float(rng.uniform(0, 180)), 0, 360, 0, -1,
                        lineType=cv2.LINE_8, shift=shift)
        else:
            cv2.fillPoly(mask, [hole], 0, lineType=cv2.LINE_8, shift=shift)
    return mask.astype(np.float32), float(-lo[0]), float(-lo[1])


def _object_field(rng: np.random.Generator, cfg: SceneConfig, *, d0: float, cu: float,
                  cy: float, radius: float, lo: float, hi: float) -> _Field:
    bx = by = qxx = qxy = qyy = 0.0
    if rng.random() < cfg.slant_probability:
        g = rng.uniform(0.0, cfg.max_slant)
        theta = rng.uniform(0.0, 2 * np.pi)
        bx, by = g * math.cos(theta), g * math.sin(theta)
    if rng.random() < cfg.curved_probability:
        # Curvature bounded so the slope grows by at most 0.15 across the object.
        k = 0.15 / max(radius, 1.0) / 2.0
        qxx, qxy, qyy = (float(v) for v in rng.uniform(-k, k, 3))
    return _Field(a=d0, cu=cu, cy=cy, lo=lo, hi=hi, bx=bx, by=by, qxx=qxx, qxy=qxy, qyy=qyy)


def _background_field(rng: np.random.Generator, cfg: SceneConfig, *, level: float, height: int,
                      canvas_w: int, lo: float, hi: float, scene_max: float) -> _Field:
    span = max(scene_max - level, 0.0)
    bx = rng.uniform(-1.0, 1.0) * min(0.1, 0.5 * span / canvas_w)
    by = rng.uniform(-0.3, 1.0) * min(0.3, 0.5 * span / height)
    qxx = qxy = qyy = amp = wx = wy = phase = 0.0
    if rng.random() < cfg.curved_probability:
        qxx = rng.uniform(-1.0, 1.0) * min(0.2 / canvas_w, span / canvas_w**2)
        qyy = rng.uniform(-1.0, 1.0) * min(0.2 / height, span / height**2)
        if rng.random() < 0.5:
            wavelength = rng.uniform(0.3, 1.5) * canvas_w
            wx = 2 * np.pi / wavelength * math.cos(rng.uniform(0, np.pi))
            wy = 2 * np.pi / wavelength * math.sin(rng.uniform(0, np.pi))
            amp = min(0.15 * span + 0.5, 0.2 / max(abs(wx), 1e-6))
            phase = rng.uniform(0, 2 * np.pi)
    return _Field(a=level, cu=canvas_w / 2, cy=height / 2, lo=lo, hi=hi, bx=bx, by=by,
                  qxx=qxx, qyy=qyy, qxy=qxy, amp=amp, wx=wx, wy=wy, phase=phase)


def _highlights(rng: np.random.Generator, cfg: SceneConfig,
                box: tuple[int, int, int, int]) -> list[_Highlight]:
    """Highlights on a layer whose box is ``(y0, x0, h, w)`` in canvas coordinates."""
    y0, x0, h, w = box
    if rng.random() >= cfg.highlight_probability:
        return []
    out = []
    for _ in range(int(rng.integers(1, 4))):
        radius = rng.uniform(2.0, max(3.0, 0.3 * min(h, w)))
        out.append(_Highlight(
            cu=x0 + rng.uniform(0, w), cy=y0 + rng.uniform(0, h), radius=radius,
            strength=rng.uniform(0.3, 0.9), shift_px=rng.uniform(-1.0, 1.0) * radius,
            colour=(0.85 + 0.15 * rng.random(3)).astype(np.float32)))
    return out


def _build_layers(rng: np.random.Generator, cfg: SceneConfig, height: int, width: int,
                  max_disparity_px: float) -> tuple[list[_Layer], int]:
    photos = load_photos(cfg.photos, cfg.photo_dir)
    lo = cfg.min_disparity_px
    hi = max(float(max_disparity_px) - 1e-3, lo)
    canvas_w = width + math.ceil(hi) + 2
    scene_max = max(hi * _uniform(rng, cfg.scene_depth), lo)
    bg_level = lo + (scene_max - lo) * _uniform(rng, cfg.background_depth)

    def texture(h: int, w: int) -> Texture:
        return render_texture(_choice(rng, TEXTURE_KINDS, cfg.texture_weights), rng, h, w,
                              photos)

    layers: list[_Layer] = []
    bg = _background_field(rng, cfg, level=bg_level, height=height, canvas_w=canvas_w, lo=lo,
                          hi=hi, scene_max=scene_max)
    layers.append(_Layer(0, 0, np.ones((height, canvas_w), np.float32), texture(height, canvas_w),
                         bg, _highlights(rng, cfg, (0, 0, height, canvas_w))))
    if rng.random() < cfg.ground_probability:
        horizon = int(rng.uniform(0.35, 0.8) * height)
        rise = rng.uniform(0.2, 1.0) * (scene_max - bg_level) / max(height - horizon, 1)
        rise = min(rise, 0.6)
        gh = height - horizon
        ground = _Field(a=bg_level, cu=0.0, cy=float(horizon), lo=lo, hi=hi, by=rise,
                        bx=rng.uniform(-0.05, 0.05) * rise)
        layers.append(_Layer(horizon, 0, np.ones((gh, canvas_w), np.float32),
                             texture(gh, canvas_w), ground, []))

    count = int(rng.integers(cfg.objects[0], cfg.objects[1] + 1))
    log_size = (math.log(cfg.object_size[0]), math.log(cfg.object_size[1]))
    for _ in range(count):
        kind = _choice(rng, SHAPE_KINDS, cfg.shape_weights)
        radius = max(2.0, height * math.exp(rng.uniform(*log_size)))
        mask, off_x, off_y = _shape_mask(rng, kind, radius)
        d0 = lo + (scene_max - lo) * math.sqrt(rng.random())  # objects lean to the front
        # Centres where the object can show in at least one view (u - d < width on the right).
        cu = rng.uniform(-0.2 * radius, min(width + d0, canvas_w) + 0.2 * radius)
        cy = rng.uniform(-0.2 * radius, height + 0.2 * radius)
        x0 = round(cu - off_x)
        y0 = round(cy - off_y)
        # Clip the mask to the canvas.
        cx0, cy0 = max(x0, 0), max(y0, 0)
        cx1 = min(x0 + mask.shape[1], canvas_w)
        cy1 = min(y0 + mask.shape[0], height)
        if cx1 - cx0 < 1 or cy1 - cy0 < 1:
            continue
        mask = np.ascontiguousarray(mask[cy0 - y0:cy1 - y0, cx0 - x0:cx1 - x0])
        if not mask.any():
            continue
        fld = _object_field(rng, cfg, d0=d0, cu=cu, cy=cy, radius=radius, lo=lo, hi=hi)
        h, w = mask.shape
        layers.append(_Layer(cy0, cx0, mask, texture(h, w), fld,
                             _highlights(rng, cfg, (cy0, cx0, h, w))))
    return layers, canvas_w


def _add_highlights(colour: NDArray[np.float32], highlights: list[_Highlight],
                    u: NDArray[np.float32], y: NDArray[np.float32], right: bool) -> None:
    for hl in highlights:
        cu = hl.cu + (hl.shift_px if right else 0.0)
        r2 = ((u - cu) ** 2 + (y - hl.cy) ** 2) / (hl.radius * hl.radius)
        colour += (hl.strength * np.exp(-r2))[..., None] * hl.colour


def _render(layers: list[_Layer], height: int, width: int,
            ) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32],
                       NDArray[np.float32], NDArray[np.int16], NDArray[np.int16]]:
    zl = np.full((height, width), -np.inf, np.float32)
    zr = np.full((height, width), -np.inf, np.float32)
    cl = np.zeros((height, width, 3), np.float32)
    cr = np.zeros((height, width, 3), np.float32)
    il = np.full((height, width), -1, np.int16)
    ir = np.full((height, width), -1, np.int16)
    for index, layer in enumerate(layers):
        h, w = layer.mask.shape
        y0, x0 = layer.y0, layer.x0
        ys = np.arange(y0, y0 + h, dtype=np.float32)[:, None]
        us = np.arange(x0, x0 + w, dtype=np.float32)[None, :]
        d_box = layer.field.value(np.broadcast_to(us, (h, w)), np.broadcast_to(ys, (h, w)))
        inside = layer.mask > 0.5
        d_lo = float(d_box.min())
        d_hi = float(d_box.max())
        # Left view: the canvas columns [0, width).
        wl = min(w, width - x0)
        if wl > 0:
            d = d_box[:, :wl]
            win = inside[:, :wl] & (d > zl[y0:y0 + h, x0:x0 + wl])
            colour = layer.texture[:, :wl].copy()
            if layer.highlights:
                _add_highlights(colour, layer.highlights, np.broadcast_to(us[:, :wl], (h, wl)),
                                np.broadcast_to(ys, (h, wl)), right=False)
            np.copyto(zl[y0:y0 + h, x0:x0 + wl], d, where=win)
            np.copyto(cl[y0:y0 + h, x0:x0 + wl], colour, where=win[..., None])
            np.copyto(il[y0:y0 + h, x0:x0 + wl], np.int16(index), where=win)
        # Right view: right column x sees left coordinate u with u - d(u) = x.
        xr0 = max(0, math.floor(x0 - d_hi) - 1)
        xr1 = min(width, math.ceil(x0 + w - d_lo) + 1)
        if xr1 <= xr0:
            continue
        xr = np.broadcast_to(np.arange(xr0, xr1, dtype=np.float32)[None, :], (h, xr1 - xr0))
        yr = np.broadcast_to(ys, xr.shape)
        u = layer.field.solve_left_u(xr, yr)
        map_x = np.ascontiguousarray(u - np.float32(x0))
        map_y = np.ascontiguousarray(yr - np.float32(y0))
        m = cv2.remap(layer.mask, map_x, map_y, cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_CONSTANT, borderValue=0.0) > 0.5
        d = layer.field.value(u, yr)
        win = m & (d > zr[y0:y0 + h, xr0:xr1])
        if not win.any():
            continue
        seen = np.asarray(cv2.remap(layer.texture, map_x, map_y, cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_REFLECT101), dtype=np.float32)
        if layer.highlights:
            _add_highlights(seen, layer.highlights, u, yr, right=True)
        np.copyto(zr[y0:y0 + h, xr0:xr1], d, where=win)
        np.copyto(cr[y0:y0 + h, xr0:xr1], seen, where=win[..., None])
        np.copyto(ir[y0:y0 + h, xr0:xr1], np.int16(index), where=win)
    return cl, cr, zl, zr, il, ir


@functools.cache
def _noise_bank() -> NDArray[np.int16]:
    """Fixed standard-normal samples (x ``_NOISE_BANK_UNIT``) that views take slices of."""
    bank = np.random.default_rng(_NOISE_BANK_SEED).standard_normal(_NOISE_BANK_SIZE)
    return np.round(bank * _NOISE_BANK_UNIT).astype(np.int16)


@dataclass(frozen=True)
class _Camera:
    """Photometric settings shared by both views of a scene."""

    gain: float
    gamma: float
    vignetting: float
    blur_sigma_px: float

    @classmethod
    def draw(cls, rng: np.random.Generator, cfg: SceneConfig) -> _Camera:
        return cls(gain=_uniform(rng, cfg.gain), gamma=_uniform(rng, cfg.gamma),
                   vignetting=_uniform(rng, cfg.vignetting),
                   blur_sigma_px=_uniform(rng, cfg.blur_sigma_px))


def _photometric(rng: np.random.Generator, cfg: SceneConfig, image: NDArray[np.float32],
                 camera: _Camera) -> NDArray[np.uint8]:
    """One view through the scene's camera, off by this view's small differences:
    per-channel gain and gamma, vignetting, blur, then noise; to uint8."""
    h, w = image.shape[:2]
    view_gain = camera.gain * (1.0 + rng.uniform(-cfg.view_gain, cfg.view_gain))
    channel_gain = view_gain * (1.0 + rng.uniform(-cfg.channel_gain, cfg.channel_gain, 3))
    gamma = max(0.1, camera.gamma + rng.uniform(-cfg.view_gamma, cfg.view_gamma))
    ramp = np.linspace(0.0, 1.0, 256)[:, None]
    lut = np.power(np.clip(ramp * channel_gain[None, :], 0.0, 1.0), gamma) * 255.0 + 0.5
    out = cv2.LUT(cv2.convertScaleAbs(image, alpha=255.0), lut.astype(np.uint8)[None])
    strength = camera.vignetting + rng.uniform(-cfg.view_vignetting, cfg.view_vignetting)
    if strength > 0:
        cy = h / 2 + rng.uniform(-0.05, 0.05) * h
        cx = w / 2 + rng.uniform(-0.05, 0.05) * w
        yy = ((np.arange(h, dtype=np.float32) - cy) / (h / 2)) ** 2
        xx = ((np.arange(w, dtype=np.float32) - cx) / (w / 2)) ** 2
        falloff = 1.0 - strength * np.minimum((yy[:, None] + xx[None, :]) / 2.0, 1.5)
        out = cv2.multiply(out, cv2.merge([falloff.astype(np.float32)] * 3), dtype=cv2.CV_8U)
    sigma = camera.blur_sigma_px + rng.uniform(-cfg.view_blur_px, cfg.view_blur_px)
    if sigma > 0.25:
        out = cv2.GaussianBlur(out, (0, 0), sigma)
    std = _uniform(rng, cfg.noise_std)
    if std > 0:
        bank = _noise_bank()
        n = h * w * 3
        start = int(rng.integers(0, bank.size - n)) if bank.size > n else 0
        raw = np.resize(bank[start:start + n], n).reshape(h, w * 3)
        noise = cv2.multiply(raw, std * 255.0 / _NOISE_BANK_UNIT, dtype=cv2.CV_16S)
        out = cv2.add(out.reshape(h, w * 3), noise, dtype=cv2.CV_8U).reshape(h, w, 3)
    return np.ascontiguousarray(out, dtype=np.uint8)


def _non_occluded(disparity: NDArray[np.float32], il: NDArray[np.int16], ir: NDArray[np.int16],
                  zr: NDArray[np.float32]) -> NDArray[np.bool_]:
    h, w = disparity.shape
    xr = np.arange(w, dtype=np.float32)[None, :] - disparity
    inside = xr >= 0
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    out = np.zeros((h, w), bool)
    for col in (np.floor(xr), np.ceil(xr)):
        c = np.clip(col, 0, w - 1).astype(np.int64)
        same = (ir[rows, c] == il) & (np.abs(zr[rows, c] - disparity) < 1.0)
        out |= same
    return out & inside


def generate_pair(seed: int, *, height: int, width: int, max_disparity_px: float,
                  config: SceneConfig | None = None) -> SyntheticPair:
    """Render the stereo pair of ``seed`` (deterministic) at ``height`` x ``width``.

    Disparities lie in ``[config.min_disparity_px, max_disparity_px)``.
    """
    if height < 8 or width < 8:
        raise InputError(f'height and width must be >= 8, got {height}x{width}')
    if not max_disparity_px > 0:
        raise InputError(f'max_disparity_px must be > 0, got {max_disparity_px}')
    if seed < 0:
        raise InputError(f'seed must be >= 0, got {seed}')
    cfg = SceneConfig.training() if config is None else config
    cfg.validate()
    rng = np.random.default_rng(seed)
    layers, _canvas_w = _build_layers(rng, cfg, height, width, max_disparity_px)
    cl, cr, zl, zr, il, ir = _render(layers, height, width)
    camera = _Camera.draw(rng, cfg)
    left = _photometric(rng, cfg, cl, camera)
    right = _photometric(rng, cfg, cr, camera)
    disparity = zl.astype(np.float32)
    return SyntheticPair(left=left, right=right, disparity=disparity,
                         non_occluded=_non_occluded(disparity, il, ir, zr))


def validation_set(count: int = VALIDATION_PAIRS, *, height: int = 256, width: int = 512,
                   max_disparity_px: float = 192.0,
                   config: SceneConfig | None = None) -> list[SyntheticPair]:
    """The fixed held-out set: seeds ``VALIDATION_SEED_BASE + i`` and, by default, the
    :meth:`SceneConfig.validation` distribution."""
    if count < 1:
        raise InputError(f'count must be >= 1, got {count}')
    cfg = SceneConfig.validation() if config is None else config
    return [generate_pair(VALIDATION_SEED_BASE + i, height=height, width=width,
                          max_disparity_px=max_disparity_px, config=cfg) for i in range(count)]
