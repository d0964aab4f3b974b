"""Training data: synthetic scenes generated in DataLoader workers and pairs of datasets on
disk (:mod:`acv_core.datasets.sources`), mixed by weight; random crops, asymmetric colour
augmentation, flips and occlusion patches, and for real images the differences of real
cameras (:func:`augment_real`). Sample ``k`` of a run depends only on ``(seed, k)``, so the
data position is one integer.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from acv_core.datasets.record import PairFiles, read_pair
from acv_core.datasets.sources import SourceSpec, list_pairs, parse_source
from acv_core.datasets.synthetic import (
    VALIDATION_SEED_BASE,
    SceneConfig,
    generate_pair,
    training_seed,
)
from acv_core.errors import InputError
from acv_core.inference.export import normalised_input, normalised_unit_input
from acv_core.training.config import (
    ASYMMETRIC_JITTER_PROBABILITY,
    ASYMMETRIC_JITTER_SPREAD,
    CROP_MARGIN,
    REAL_ASYMMETRIC_PROBABILITY,
    REAL_CROP_TRIES,
    REAL_GREY_PROBABILITY,
    REAL_MIN_VALID_SHARE,
    REAL_NOISE_MAX,
    REAL_NOISE_PROBABILITY,
    REAL_SCALE_RANGE,
    REAL_VERTICAL_SHIFT_PROBABILITY,
    REAL_VERTICAL_SHIFT_PX,
    TrainConfig,
)

__all__ = [
    'MixedStereoDataset',
    'SyntheticStereoDataset',
    'augment_real',
    'crop_origin',
    'micro_batch_range',
    'resize_disparity',
]

# --------------------------------------------------------------------------------------
# Data

def normalise_image(image: NDArray[np.uint8]) -> Tensor:
    """uint8 (H, W, 3) RGB -> normalised float32 (3, H, W), as the official code
    (:func:`acv_core.inference.export.normalised_input`)."""
    return torch.from_numpy(normalised_input(image))


def _colour_jitter(rng: np.random.Generator, image: NDArray[np.float32],
                   params: tuple[float, float, float, float]) -> NDArray[np.float32]:
    brightness, contrast, saturation, gamma = params
    grey = image.mean(axis=2, keepdims=True)
    out = grey + saturation * (image - grey)
    mean = float(out.mean())
    out = mean + contrast * (out - mean)
    out = np.clip(out * brightness, 0.0, 1.0)
    return np.asarray(np.power(out, gamma), dtype=np.float32)


def _jitter_params(rng: np.random.Generator) -> tuple[float, float, float, float]:
    return (float(rng.uniform(0.7, 1.3)), float(rng.uniform(0.7, 1.3)),
            float(rng.uniform(0.5, 1.5)), float(rng.uniform(0.8, 1.25)))


def _jittered_views(rng: np.random.Generator, left: NDArray[np.float32],
                    right: NDArray[np.float32], asymmetric_probability: float
                    ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Both views colour-jittered alike, or with ``asymmetric_probability`` each off the shared
    parameters by up to their spread (photometric differences between the cameras)."""
    params = _jitter_params(rng)
    if rng.random() < asymmetric_probability:
        return (_colour_jitter(rng, left, _perturbed(rng, params)),
                _colour_jitter(rng, right, _perturbed(rng, params)))
    return _colour_jitter(rng, left, params), _colour_jitter(rng, right, params)


def _perturbed(rng: np.random.Generator, params: tuple[float, float, float, float],
               ) -> tuple[float, float, float, float]:
    """One view's jitter: the shared parameters, each off by up to its spread."""
    return tuple(p * (1.0 + float(rng.uniform(-d, d)))  # type: ignore[return-value]
                 for p, d in zip(params, ASYMMETRIC_JITTER_SPREAD, strict=True))


def augment_pair(rng: np.random.Generator, left: NDArray[np.uint8], right: NDArray[np.uint8],
                 disparity: NDArray[np.float32], crop: tuple[int, int],
                 ) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """Random crop, colour jitter (slightly different per view 20 % of the time), vertical
    flip of both views and right-image occlusion patches. Images come back as float32 in
    [0, 1]."""
    h, w = crop
    y0 = int(rng.integers(0, left.shape[0] - h + 1))
    x0 = int(rng.integers(0, left.shape[1] - w + 1))
    lf = left[y0:y0 + h, x0:x0 + w].astype(np.float32) / 255.0
    rf = right[y0:y0 + h, x0:x0 + w].astype(np.float32) / 255.0
    gt = disparity[y0:y0 + h, x0:x0 + w]
    lf, rf = _jittered_views(rng, lf, rf, ASYMMETRIC_JITTER_PROBABILITY)
    if rng.random() < 0.5:
        lf, rf, gt = lf[::-1], rf[::-1], gt[::-1]
    if rng.random() < 0.5:
        rf = _occlusion_patches(rng, rf)
    return (np.ascontiguousarray(lf), np.ascontiguousarray(rf),
            np.ascontiguousarray(gt, dtype=np.float32))


def _occlusion_patches(rng: np.random.Generator, rf: NDArray[np.float32],
                       ) -> NDArray[np.float32]:
    h, w = rf.shape[:2]
    fill = rf.reshape(-1, 3).mean(axis=0)
    rf = rf.copy()
    for _ in range(int(rng.integers(1, 3))):
        ph = int(rng.integers(h // 10, h // 3 + 1))
        pw = int(rng.integers(w // 10, w // 3 + 1))
        py = int(rng.integers(0, h - ph + 1))
        px = int(rng.integers(0, w - pw + 1))
        rf[py:py + ph, px:px + pw] = fill
    return rf


def as_float_rgb(image: NDArray[np.generic]) -> NDArray[np.float32]:
    """An 8- or 16-bit RGB or grey image -> float32 (H, W, 3) in [0, 1]; grey is replicated
    to three channels, as the session does."""
    scale = 65535.0 if image.dtype == np.uint16 else 255.0
    out = image.astype(np.float32) / np.float32(scale)
    if out.ndim == 3 and out.shape[2] == 1:
        out = out[:, :, 0]
    if out.ndim == 2:
        out = np.repeat(out[:, :, None], 3, axis=2)
    return np.ascontiguousarray(out)


def resize_disparity(disparity: NDArray[np.float32], scale: float,
                     shape: tuple[int, int]) -> NDArray[np.float32]:
    """Ground truth (0 = unknown) of an image resized by ``scale`` to ``shape`` (H, W): the
    values times ``scale``, never interpolated across unknown pixels. Enlarging takes each
    new pixel's nearest source pixel (unknown stays unknown); shrinking moves each known
    pixel to its new position, keeping the largest (nearest) disparity where several meet,
    so sparse ground truth keeps its points instead of losing them to nearest sampling."""
    h, w = shape
    if scale >= 1.0:
        near = cv2.resize(disparity, (w, h), interpolation=cv2.INTER_NEAREST)
        return np.ascontiguousarray(near * np.float32(scale), dtype=np.float32)
    ys, xs = np.nonzero(disparity > 0)
    out = np.zeros((h, w), np.float32)
    ty = np.minimum(((ys + 0.5) * (h / disparity.shape[0])).astype(np.int64), h - 1)
    tx = np.minimum(((xs + 0.5) * (w / disparity.shape[1])).astype(np.int64), w - 1)
    np.maximum.at(out, (ty, tx), disparity[ys, xs] * np.float32(scale))
    return out


def crop_origin(rng: np.random.Generator, valid: NDArray[np.bool_],
                 crop: tuple[int, int]) -> tuple[int, int]:
    """A random crop position whose crop holds at least :data:`REAL_MIN_VALID_SHARE` of
    pixels with ground truth (at most half the image's share): of :data:`REAL_CROP_TRIES`
    tries, the first uniformly anywhere and the others about a random pixel with ground
    truth, the first that holds enough, else the one with the most."""
    h, w = crop
    total = np.zeros((valid.shape[0] + 1, valid.shape[1] + 1), np.int64)
    total[1:, 1:] = valid.cumsum(0).cumsum(1)
    known = np.flatnonzero(valid)
    need = min(REAL_MIN_VALID_SHARE, 0.5 * float(valid.mean())) * h * w
    best, best_count = (0, 0), -1
    for attempt in range(REAL_CROP_TRIES):
        if attempt == 0 or not known.size:
            y0 = int(rng.integers(0, valid.shape[0] - h + 1))
            x0 = int(rng.integers(0, valid.shape[1] - w + 1))
        else:
            cy, cx = divmod(int(known[int(rng.integers(known.size))]), valid.shape[1])
            y0 = min(max(cy - int(rng.integers(h)), 0), valid.shape[0] - h)
            x0 = min(max(cx - int(rng.integers(w)), 0), valid.shape[1] - w)
        count = int(total[y0 + h, x0 + w] - total[y0, x0 + w] - total[y0 + h, x0]
                    + total[y0, x0])
        if count >= need:
            return y0, x0
        if count > best_count:
            best, best_count = (y0, x0), count
    return best


def augment_real(rng: np.random.Generator, left: NDArray[np.generic],
                 right: NDArray[np.generic], disparity: NDArray[np.float32],
                 crop: tuple[int, int],
                 ) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """A training crop of a real pair (ground truth 0 = unknown, sparse or dense): random
    scale (:func:`resize_disparity`; at least what the crop needs), a crop with enough
    ground truth (:func:`crop_origin`), colour jitter (different per view half of the
    time), grey views for some colour pairs, the right view shifted vertically by up to
    :data:`REAL_VERTICAL_SHIFT_PX` (ground truth unchanged), sensor noise per view, then the
    synthetic data's vertical flip of both views and right-image occlusion patches. Images
    come back as float32 (H, W, 3) in [0, 1]."""
    grey_source = left.ndim == 2 or (left.ndim == 3 and left.shape[2] == 1)
    lf, rf = as_float_rgb(left), as_float_rgb(right)
    gt = np.asarray(disparity, np.float32)
    h, w = crop
    need = max(h / lf.shape[0], w / lf.shape[1])
    low, high = max(REAL_SCALE_RANGE[0], need), max(REAL_SCALE_RANGE[1], need)
    scale = float(np.exp(rng.uniform(np.log(low), np.log(high))))
    size = (max(h, round(lf.shape[0] * scale)), max(w, round(lf.shape[1] * scale)))
    if size != lf.shape[:2]:
        inter = cv2.INTER_AREA if scale < 1.0 else cv2.INTER_LINEAR
        lf = np.asarray(cv2.resize(lf, (size[1], size[0]), interpolation=inter), np.float32)
        rf = np.asarray(cv2.resize(rf, (size[1], size[0]), interpolation=inter), np.float32)
        gt = resize_disparity(gt, size[1] / disparity.shape[1], size)
    y0, x0 = crop_origin(rng, gt > 0, crop)
    lf, rf = lf[y0:y0 + h, x0:x0 + w], rf[y0:y0 + h, x0:x0 + w]
    gt = gt[y0:y0 + h, x0:x0 + w]
    lf, rf = _jittered_views(rng, lf, rf, REAL_ASYMMETRIC_PROBABILITY)
    if not grey_source and rng.random() < REAL_GREY_PROBABILITY:
        lf = np.repeat(lf.mean(axis=2, keepdims=True), 3, axis=2)
        rf = np.repeat(rf.mean(axis=2, keepdims=True), 3, axis=2)
    if rng.random() < REAL_VERTICAL_SHIFT_PROBABILITY:
        dy = float(rng.uniform(-REAL_VERTICAL_SHIFT_PX, REAL_VERTICAL_SHIFT_PX))
        shift = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, dy]], np.float32)
        rf = np.asarray(cv2.warpAffine(np.ascontiguousarray(rf), shift, (w, h),
                                       flags=cv2.INTER_LINEAR,
                                       borderMode=cv2.BORDER_REPLICATE), np.float32)
    if rng.random() < REAL_NOISE_PROBABILITY:
        for view in (lf, rf):
            sigma = float(rng.uniform(0.0, REAL_NOISE_MAX))
            np.add(view, rng.normal(0.0, sigma, view.shape).astype(np.float32), out=view)
            np.clip(view, 0.0, 1.0, out=view)
    if rng.random() < 0.5:
        lf, rf, gt = lf[::-1], rf[::-1], gt[::-1]
    if rng.random() < 0.5:
        rf = _occlusion_patches(rng, np.ascontiguousarray(rf))
    return (np.ascontiguousarray(lf, dtype=np.float32),
            np.ascontiguousarray(rf, dtype=np.float32),
            np.ascontiguousarray(gt, dtype=np.float32))


def micro_batch_range(seed: int, micro_batch: int, ranges: Sequence[int]) -> int:
    """The network maximum disparity of global micro-batch ``micro_batch`` of a run that
    trains at several (``--disparity-ranges``): drawn uniformly, by ``(seed, micro_batch)``."""
    if not ranges:
        raise InputError('no disparity ranges to draw from')
    rng = np.random.default_rng([seed, micro_batch, 2])
    return int(ranges[int(rng.integers(len(ranges)))])


class SyntheticStereoDataset(torch.utils.data.Dataset[tuple[Tensor, Tensor, Tensor, Tensor]]):
    """Training sample ``k``: a scene of seed ``training_seed(seed, k)``, augmented with
    the same seed; (left, right) normalised (3, H, W), the disparity (H, W) and the network
    maximum disparity the sample is trained at (a 0-d int64 tensor).

    Without ``ranges`` that maximum is ``network_max_disparity_px`` and scenes reach
    ``max_disparity_px``. With ``ranges``, sample ``k`` belongs to micro-batch
    ``k // batch_size``, whose maximum :func:`micro_batch_range` draws, and its scene reaches
    the smaller of that maximum and ``max_disparity_px``: the top of every range gets
    ground truth, which a single range whose scenes stop short of it never does.
    """

    def __init__(self, *, seed: int, crop: tuple[int, int], max_disparity_px: float,
                 config: SceneConfig | None = None, network_max_disparity_px: int = 192,
                 ranges: Sequence[int] = (), batch_size: int = 1) -> None:
        self.seed = seed
        self.crop = crop
        self.max_disparity_px = max_disparity_px
        self.config = SceneConfig.training() if config is None else config
        self.network_max_disparity_px = network_max_disparity_px
        self.ranges = tuple(ranges)
        self.batch_size = batch_size

    def sample_range(self, index: int) -> tuple[int, float]:
        """(network maximum disparity, scene maximum disparity) of sample ``index``."""
        if not self.ranges:
            return self.network_max_disparity_px, self.max_disparity_px
        network = micro_batch_range(self.seed, index // self.batch_size, self.ranges)
        return network, min(float(network), self.max_disparity_px)

    def __len__(self) -> int:
        return VALIDATION_SEED_BASE  # effectively endless; the sampler picks indices

    def __getitem__(self, index: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        seed = training_seed(self.seed, index)
        h = self.crop[0] + round(self.crop[0] * CROP_MARGIN)
        w = self.crop[1] + round(self.crop[1] * CROP_MARGIN)
        network_max, scene_max = self.sample_range(index)
        pair = generate_pair(seed, height=h, width=w, max_disparity_px=scene_max,
                             config=self.config)
        rng = np.random.default_rng([seed, 1])
        lf, rf, gt = augment_pair(rng, pair.left, pair.right, pair.disparity, self.crop)
        return _to_tensors(lf, rf, gt, network_max)


def _to_tensors(lf: NDArray[np.float32], rf: NDArray[np.float32], gt: NDArray[np.float32],
                network_max: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    left = torch.from_numpy(normalised_unit_input(lf))
    right = torch.from_numpy(normalised_unit_input(rf))
    return left, right, torch.from_numpy(gt), torch.tensor(network_max, dtype=torch.int64)


class MixedStereoDataset(torch.utils.data.Dataset[tuple[Tensor, Tensor, Tensor, Tensor]]):
    """Training sample ``k`` of several sources (:mod:`acv_core.datasets.sources`), drawn by
    weight with ``(seed, k)``: a synthetic scene exactly as :class:`SyntheticStereoDataset`
    makes sample ``k``, or a pair of a dataset folder, picked with ``(seed, k)`` too and
    augmented by :func:`augment_real`. The network maximum disparity of each sample is the
    synthetic dataset's (one per micro-batch with ``ranges``); ground truth at or above it
    does not count in the loss."""

    def __init__(self, specs: Sequence[SourceSpec | str], *, seed: int, crop: tuple[int, int],
                 max_disparity_px: float, network_max_disparity_px: int = 192,
                 ranges: Sequence[int] = (), batch_size: int = 1) -> None:
        if not specs:
            raise InputError('no training sources')
        self.specs = [parse_source(s) if isinstance(s, str) else s for s in specs]
        self.seed, self.crop = seed, crop
        self.synthetic = SyntheticStereoDataset(
            seed=seed, crop=crop, max_disparity_px=max_disparity_px,
            network_max_disparity_px=network_max_disparity_px, ranges=ranges,
            batch_size=batch_size)
        self.pairs: list[list[PairFiles] | None] = [
            None if spec.kind == 'synthetic' else
            list_pairs(spec.family(), Path(str(spec.root)), spec.split, for_training=True)
            for spec in self.specs]
        weights = np.asarray([spec.weight for spec in self.specs], np.float64)
        self.cumulative = np.cumsum(weights / weights.sum())

    def source_of(self, index: int) -> int:
        """The source (index into ``specs``) of sample ``index``."""
        u = float(np.random.default_rng([self.seed, index, 3]).random())
        return min(int(np.searchsorted(self.cumulative, u, side='right')),
                   len(self.specs) - 1)

    def __len__(self) -> int:
        return VALIDATION_SEED_BASE

    def __getitem__(self, index: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        source = self.source_of(index)
        pairs = self.pairs[source]
        if pairs is None:
            return self.synthetic[index]
        rng = np.random.default_rng([self.seed, index, 4])
        files = pairs[int(rng.integers(len(pairs)))]
        left, right, gt = read_pair(files)
        lf, rf, g = augment_real(rng, left, right, gt, self.crop)
        return _to_tensors(lf, rf, g, self.synthetic.sample_range(index)[0])


class _IndexStream(torch.utils.data.Sampler[int]):
    """Endless sample indices of one process from a global position: micro-batch ``n`` of
    rank ``r`` takes ``start + (n * world + r) * batch + j``, ``j < batch``."""

    def __init__(self, *, start: int, rank: int, world: int, batch: int) -> None:
        self.start, self.rank, self.world, self.batch = start, rank, world, batch

    def __iter__(self) -> Iterator[int]:
        n = 0
        while True:
            base = self.start + (n * self.world + self.rank) * self.batch
            yield from range(base, base + self.batch)
            n += 1

    def __len__(self) -> int:
        return VALIDATION_SEED_BASE


def _worker_init(_worker_id: int) -> None:
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    # Ctrl-C (and a SIGTERM to the process group, as service managers send) reaches the
    # workers too: only the main process stops, at a step boundary with a checkpoint, and
    # then ends its workers itself.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)


def _loader(cfg: TrainConfig, *, start: int, rank: int, world: int,
            pin: bool) -> Iterator[tuple[Tensor, Tensor, Tensor, Tensor]]:
    dataset: torch.utils.data.Dataset[tuple[Tensor, Tensor, Tensor, Tensor]]
    if cfg.data:
        dataset = MixedStereoDataset(cfg.data, seed=cfg.seed, crop=cfg.crop,
                                     max_disparity_px=cfg.scene_max_disparity_px,
                                     network_max_disparity_px=cfg.max_disparity_px,
                                     ranges=cfg.disparity_ranges, batch_size=cfg.batch_size)
    else:
        dataset = SyntheticStereoDataset(seed=cfg.seed, crop=cfg.crop,
                                         max_disparity_px=cfg.scene_max_disparity_px,
                                         network_max_disparity_px=cfg.max_disparity_px,
                                         ranges=cfg.disparity_ranges, batch_size=cfg.batch_size)
    sampler = _IndexStream(start=start, rank=rank, world=world, batch=cfg.batch_size)
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=cfg.batch_size, sampler=sampler, num_workers=cfg.workers,
        pin_memory=pin, worker_init_fn=_worker_init if cfg.workers else None,
        prefetch_factor=2 if cfg.workers else None, persistent_workers=cfg.workers > 0,
        # Forked workers can inherit OpenCV / OpenMP thread pools mid-use and hang.
        multiprocessing_context='spawn' if cfg.workers else None,
        generator=torch.Generator().manual_seed(cfg.seed))
    return iter(loader)
