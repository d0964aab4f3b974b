"""Synthetic stereo scenes: determinism, exact ground truth, ranges and speed."""

from __future__ import annotations

import time
from dataclasses import replace

import cv2
import numpy as np
import pytest

from acv_core.datasets.synthetic import (
    VALIDATION_SEED_BASE,
    SceneConfig,
    generate_pair,
    training_seed,
    validation_set,
)
from acv_core.datasets.textures import TEXTURE_KINDS, load_photos, render_texture
from acv_core.errors import InputError

H, W, MAX_D = 96, 160, 48.0

#: No camera differences and no view-dependent highlights: the views differ only by geometry.
IDEAL = replace(SceneConfig.training(), gain=(1.0, 1.0), view_gain=0.0, channel_gain=0.0,
                gamma=(1.0, 1.0), view_gamma=0.0, vignetting=(0.0, 0.0), view_vignetting=0.0,
                blur_sigma_px=(0.0, 0.0), view_blur_px=0.0, noise_std=(0.0, 0.0),
                highlight_probability=0.0)


def _warp_right_to_left(right: np.ndarray, disparity: np.ndarray) -> np.ndarray:
    h, w = disparity.shape
    xs = np.arange(w, dtype=np.float32)[None, :] - disparity
    ys = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w))
    return cv2.remap(right.astype(np.float32), np.ascontiguousarray(xs),
                     np.ascontiguousarray(ys), cv2.INTER_LINEAR)


def test_same_seed_same_pair_other_seed_other_pair() -> None:
    a = generate_pair(7, height=H, width=W, max_disparity_px=MAX_D)
    b = generate_pair(7, height=H, width=W, max_disparity_px=MAX_D)
    c = generate_pair(8, height=H, width=W, max_disparity_px=MAX_D)
    for name in ('left', 'right', 'disparity', 'non_occluded'):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.left, c.left)


def test_types_shapes_and_disparity_range() -> None:
    for seed in range(12):
        pair = generate_pair(seed, height=H, width=W, max_disparity_px=MAX_D)
        assert pair.left.shape == pair.right.shape == (H, W, 3)
        assert pair.left.dtype == pair.right.dtype == np.uint8
        assert pair.disparity.shape == (H, W) and pair.disparity.dtype == np.float32
        assert pair.non_occluded.shape == (H, W) and pair.non_occluded.dtype == bool
        assert np.isfinite(pair.disparity).all()
        assert pair.disparity.min() >= SceneConfig().min_disparity_px - 1e-6
        assert pair.disparity.max() < MAX_D


def test_disparities_reach_the_maximum_and_are_sub_pixel() -> None:
    peaks = [generate_pair(s, height=H, width=W, max_disparity_px=MAX_D).disparity
             for s in range(16)]
    assert max(float(d.max()) for d in peaks) > 0.8 * MAX_D
    frac = np.concatenate([np.modf(d.ravel())[0] for d in peaks])
    # Slanted surfaces give a spread of fractional parts, not only integers.
    assert 0.2 < float(np.mean((frac > 0.1) & (frac < 0.9))) < 1.0


def test_ground_truth_maps_left_onto_right_on_visible_pixels() -> None:
    errors = []
    for seed in range(6):
        pair = generate_pair(seed, height=H, width=W, max_disparity_px=MAX_D, config=IDEAL)
        warped = _warp_right_to_left(pair.right, pair.disparity)
        # Stay one pixel away from occlusion boundaries (bilinear sampling mixes layers there).
        visible = cv2.erode(pair.non_occluded.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        assert visible.mean() > 0.3
        diff = np.abs(warped - pair.left.astype(np.float32)).max(axis=2)[visible]
        errors.append(diff)
        # Random disparities would leave most pixels far off.
        assert float(np.median(diff)) < 2.5
    all_err = np.concatenate(errors)
    assert float(np.mean(all_err < 16.0)) > 0.95


def test_wrong_disparity_does_not_map_left_onto_right() -> None:
    pair = generate_pair(3, height=H, width=W, max_disparity_px=MAX_D, config=IDEAL)
    good = np.abs(_warp_right_to_left(pair.right, pair.disparity) - pair.left).mean()
    bad = np.abs(_warp_right_to_left(pair.right, pair.disparity + 3.0) - pair.left).mean()
    assert bad > 1.5 * good


def test_occluded_pixels_exist_and_keep_ground_truth() -> None:
    pair = generate_pair(1, height=H, width=W, max_disparity_px=MAX_D)
    occluded = ~pair.non_occluded
    assert 0.0 < occluded.mean() < 0.7
    assert (pair.disparity[occluded] > 0).all()


def test_validation_set_is_fixed_and_disjoint_from_training_seeds() -> None:
    a = validation_set(2, height=64, width=96, max_disparity_px=32)
    b = validation_set(2, height=64, width=96, max_disparity_px=32)
    np.testing.assert_array_equal(a[1].left, b[1].left)
    seeds = [training_seed(run, i) for run in (0, 1, 12345) for i in range(2000)]
    assert max(seeds) < VALIDATION_SEED_BASE
    assert len(set(seeds)) == len(seeds)
    assert SceneConfig.validation() != SceneConfig.training()
    assert set(SceneConfig.validation().photos).isdisjoint(SceneConfig.training().photos)


def test_photographic_scenes_use_rich_training_photographs_and_milder_cameras() -> None:
    photographic, training = SceneConfig.photographic(), SceneConfig.training()
    photographic.validate()
    assert set(photographic.photos) < set(training.photos)
    assert len(load_photos(photographic.photos)) == len(photographic.photos)
    natural = TEXTURE_KINDS.index('natural')
    share = photographic.texture_weights[natural] / sum(photographic.texture_weights)
    assert share >= 0.75 > training.texture_weights[natural] / sum(training.texture_weights)
    for field in ('view_gain', 'channel_gain', 'view_gamma', 'view_blur_px'):
        assert getattr(photographic, field) < getattr(training, field), field
    pair = generate_pair(3, height=64, width=128, max_disparity_px=24, config=photographic)
    assert pair.disparity.min() > 0 and pair.left.std() > 5


@pytest.mark.parametrize('kind', TEXTURE_KINDS)
def test_every_texture_kind_is_an_rgb_image_in_range(kind: str) -> None:
    tex = render_texture(kind, np.random.default_rng(0), 40, 56)
    assert tex.shape == (40, 56, 3) and tex.dtype == np.float32
    assert tex.min() >= 0.0 and tex.max() <= 1.0


def test_bad_arguments_raise_input_error() -> None:
    with pytest.raises(InputError, match='height and width'):
        generate_pair(0, height=4, width=64, max_disparity_px=8)
    with pytest.raises(InputError, match='max_disparity_px'):
        generate_pair(0, height=32, width=64, max_disparity_px=0)
    with pytest.raises(InputError, match='seed'):
        generate_pair(-1, height=32, width=64, max_disparity_px=8)
    with pytest.raises(InputError, match='shape_weights'):
        generate_pair(0, height=32, width=64, max_disparity_px=8,
                      config=replace(SceneConfig(), shape_weights=(1.0,)))
    with pytest.raises(InputError, match='max_slant'):
        generate_pair(0, height=32, width=64, max_disparity_px=8,
                      config=replace(SceneConfig(), max_slant=0.95))
    with pytest.raises(InputError, match='count'):
        validation_set(0)


def test_generation_speed_is_reported() -> None:
    generate_pair(0, height=256, width=512, max_disparity_px=192)  # photographs load once
    times = []
    for seed in range(1, 6):
        start = time.perf_counter()
        generate_pair(seed, height=256, width=512, max_disparity_px=192)
        times.append(time.perf_counter() - start)
    print(f'synthetic 256x512 pair: median {1000 * np.median(times):.1f} ms')


def test_photographs_decode_without_libpng_warnings(capfd: pytest.CaptureFixture[str]) -> None:
    from acv_core.datasets.files import without_png_colour_profile
    from acv_core.datasets.textures import _package_photo_dir, _read_photo

    folder = _package_photo_dir()
    assert folder is not None, 'scikit-image (a declared dependency) is not installed'
    page = folder / 'page.png'  # carries a malformed colour profile
    data = page.read_bytes()
    stripped = without_png_colour_profile(data)
    assert b'iCCP' in data and b'iCCP' not in stripped
    assert without_png_colour_profile(b'\xff\xd8 not a PNG') == b'\xff\xd8 not a PNG'
    reference = cv2.imread(str(page), cv2.IMREAD_UNCHANGED)
    decoded = cv2.imdecode(np.frombuffer(stripped, np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(decoded, reference)  # the same pixels
    capfd.readouterr()
    photo = _read_photo(page)
    assert photo is not None and photo.shape[2] == 3
    assert 'libpng' not in capfd.readouterr().err
