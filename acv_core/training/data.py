"""Training data: synthetic scenes generated in DataLoader workers, random crops, asymmetric
colour augmentation, flips and occlusion patches; sample ``k`` of a run depends only on
``(seed, k)``, so the data position is one integer.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator, Sequence

import cv2
import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from acv_core.datasets.synthetic import (
    VALIDATION_SEED_BASE,
    SceneConfig,
    generate_pair,
    training_seed,
)
from acv_core.errors import InputError
from acv_core.inference.session import (
    IMAGENET_MEAN,
    IMAGENET_STD,
)
from acv_core.training.config import (
    ASYMMETRIC_JITTER_PROBABILITY,
    ASYMMETRIC_JITTER_SPREAD,
    CROP_MARGIN,
    TrainConfig,
)

__all__ = [
    'SyntheticStereoDataset',
    'micro_batch_range',
]

# --------------------------------------------------------------------------------------
# Data

_MEAN = np.asarray(IMAGENET_MEAN, np.float32)
_STD = np.asarray(IMAGENET_STD, np.float32)


def normalise_image(image: NDArray[np.uint8]) -> Tensor:
    """uint8 (H, W, 3) RGB -> normalised float32 (3, H, W), as the official code."""
    x = (image.astype(np.float32) / 255.0 - _MEAN) / _STD
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))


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
    params = _jitter_params(rng)
    if rng.random() < ASYMMETRIC_JITTER_PROBABILITY:
        lf = _colour_jitter(rng, lf, _perturbed(rng, params))
        rf = _colour_jitter(rng, rf, _perturbed(rng, params))
    else:
        lf = _colour_jitter(rng, lf, params)
        rf = _colour_jitter(rng, rf, params)
    if rng.random() < 0.5:
        lf, rf, gt = lf[::-1], rf[::-1], gt[::-1]
    if rng.random() < 0.5:
        fill = rf.reshape(-1, 3).mean(axis=0)
        rf = rf.copy()
        for _ in range(int(rng.integers(1, 3))):
            ph = int(rng.integers(h // 10, h // 3 + 1))
            pw = int(rng.integers(w // 10, w // 3 + 1))
            py = int(rng.integers(0, h - ph + 1))
            px = int(rng.integers(0, w - pw + 1))
            rf[py:py + ph, px:px + pw] = fill
    return (np.ascontiguousarray(lf), np.ascontiguousarray(rf),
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
        mean, std = _MEAN, _STD
        left = torch.from_numpy(np.ascontiguousarray(((lf - mean) / std).transpose(2, 0, 1)))
        right = torch.from_numpy(np.ascontiguousarray(((rf - mean) / std).transpose(2, 0, 1)))
        return left, right, torch.from_numpy(gt), torch.tensor(network_max, dtype=torch.int64)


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
