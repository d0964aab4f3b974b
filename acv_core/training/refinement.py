"""``acv-stereo train-refinement``: train the full-resolution refinement on frozen weights.

The network (``--weights``, default: the shipped ones) stays as it is; only
:class:`~acv_core.nets.refinement.FullResolutionRefinement` learns. Its input is the network's
output, which does not change while it trains, so the network runs once per scene:

1. *Scenes.* ``--scenes`` training scenes (:func:`~acv_core.datasets.synthetic.generate_pair`,
   ``SceneConfig.training()``, seeds ``training_seed(--scene-seed, i)``, 256x512, disparities
   below the network's maximum) go through the network at its maximum disparity, and the
   images, the disparity (float16), the confidence (uint8) and the truth (float16) are kept in
   ``cache/scenes_NNNNN.npz`` shards of the run directory, 50 scenes each (72 MB). A stopped run
   keeps its finished shards. ``--photographic-scenes`` more scenes of
   ``SceneConfig.photographic()`` (seeds ``training_seed(--scene-seed, 2**31 + i)``) go to
   ``cache/photographic_NNNNN.npz`` and join the training scenes. The 16 synthetic-val pairs
   are cached the same way. ``--data`` sources (dataset folders, sparse ground truth
   included) and ``--val-data`` ones are cached pair by pair at their own sizes
   (:mod:`acv_core.training.refinement_data`). ``cache/manifest.json`` records the network
   (a SHA-256 of its tensors), the scene size, range and seed, each scene distribution, the
   validation one included, and each dataset source's folder and pairs; a cache made with
   other ones is refused.
2. *Training.* Random ``--crop`` crops of ``--batch-size`` cached scenes (with ``--data``,
   each crop's source drawn by weight, ``--synthetic-weight`` for the synthetic scenes, and
   a dataset pair's crop placed where its truth is known), flipped
   upside down (both views; a rectified pair stays one) with probability 1/2, both views'
   contrast scaled by a factor in [0.8, 1.2] and the right one's by another in [0.9, 1.1].
   Smooth-L1 loss on the pixels whose truth lies in (0, max disparity) and within ``--span``
   px of the network's disparity (48: a smeared depth edge is in, a pixel where the network
   has no idea is not), those at depth edges (:func:`~acv_core.evaluation.regions.depth_edges` of
   the
   crop's truth, the ``--regions`` definition) weighed ``--edge-weight`` times the others
   (default 1: a plain mean). Adam
   (0.9, 0.999), one-cycle learning rate (5 % warm-up to ``--lr``, cosine decay). The head
   starts from ``torch.manual_seed(--seed)`` and the crops from ``default_rng(--seed)``;
   ``--wide-correlations`` gives it the wide layout
   (:data:`~acv_core.nets.refinement.WIDE_LAYOUT`), and ``--init-refinement`` starts it from the
   refinement ``--weights`` hold, continued into that layout when it is of an earlier one.
3. *Checkpoints and log.* ``last.pt`` (module, optimiser, schedule, random state, step) every
   ``--checkpoint-minutes``, at the end and on Ctrl-C or SIGTERM, loaded with
   ``weights_only=True``:
   a resumed run goes on exactly. One with other settings is refused, naming them (a setting
   the checkpoint predates counts as its default; the run directory may move and
   ``--checkpoint-minutes`` change). ``log.csv`` holds the running loss, and EPE, D1 and
   bad-1/2/3 (:class:`~acv_core.evaluation.metrics.MetricSums`, as ``acv-stereo eval``) on the
   validation pairs of the network and of the refined disparity every ``--validate-every``
   steps, and on each ``--val-data`` source's pairs (``val_<KIND-SPLIT>_<metric>``).
4. *Weights.* ``--out`` gets the network's weights with the module's under ``refine_full.``
   and the network's metadata, its version suffixed ``+fullres<steps>`` and the recipe (the
   sources without their folders) and validation figures added; ``--data`` families join
   the training data's description and the data licences
   (:func:`acv_core.training.refinement_export.export_weights`). Every loader builds the
   module when those keys are there. With ``--without-half-aggregation`` the network runs,
   and ``--out`` is written, without its half-resolution aggregation
   (:func:`~acv_core.inference.weights.without_half_aggregation`): the module then refines the
   attention's peak estimate.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F
from torch import Tensor

from acv_core.errors import InputError
from acv_core.evaluation.metrics import METRIC_KEYS, MetricSums
from acv_core.nets.refinement import (
    LAYOUT,
    WIDE_LAYOUT,
    FullResolutionRefinement,
    Layout,
    describe_layout,
    layout_of,
    layout_words,
    upgrade_state,
)
from acv_core.training.checkpoint import StopSignals
from acv_core.training.config import ADAM_BETAS, CHECKPOINT_NAME, LOG_NAME, changed_fields
from acv_core.training.data import normalise_image
from acv_core.training.refinement_data import (
    MANIFEST_NAME,
    Arrays,
    cache_sources,
    check_crop_fits,
    check_data_manifest,
    data_manifest,
    load_sources,
    parse_sources,
    real_crop,
)

__all__ = [
    'MANIFEST_NAME',
    'RefinementConfig',
    'cache_scenes',
    'load_network',
    'refinement_batch',
    'refinement_loss',
    'source_weights',
    'train_refinement',
]

SHARD_SCENES = 50
PHOTOGRAPHIC_INDEX_BASE = 2**31  # photographic scene i has training_seed(seed, base + i)
SCENE_SIZE = (256, 512)
VAL_NAME = 'validation.npz'
_FIELDS = ('left', 'right', 'd', 'c', 'g')
_LOG_COLUMNS = ('time', 'step', 'lr', 'loss',
                *(f'val_{m}_network' for m in METRIC_KEYS), *(f'val_{m}' for m in METRIC_KEYS))


#: RefinementConfig fields a resumed run may change.
_NOT_IDENTITY = ('run_dir', 'checkpoint_minutes')


@dataclass(frozen=True)
class RefinementConfig:
    run_dir: str
    weights: str | None = None
    scenes: int = 800
    photographic_scenes: int = 0
    scene_seed: int = 777
    steps: int = 4000
    batch_size: int = 4
    crop: tuple[int, int] = (128, 256)
    lr: float = 1e-3
    span_px: float = 48.0
    seed: int = 0
    validate_every: int = 1000
    val_pairs: int = 16
    checkpoint_minutes: float = 5.0
    init_refinement: bool = False
    wide_correlations: bool = False
    edge_weight: float = 1.0
    data: tuple[str, ...] = ()
    val_data: tuple[str, ...] = ()
    synthetic_weight: float = 1.0
    #: False: the network without its half-resolution aggregation (module docstring, 4).
    half_aggregation: bool = True

    @property
    def layout(self) -> Layout:
        """The layout of the module trained."""
        return WIDE_LAYOUT if self.wide_correlations else LAYOUT

    def identity(self) -> dict[str, Any]:
        """The settings a resumed run must share (all but where it runs and how often it
        checkpoints), as plain JSON types."""
        plain = json.loads(json.dumps(asdict(self)))
        return {k: v for k, v in plain.items() if k not in _NOT_IDENTITY}

    def validate(self) -> None:
        if self.scenes < 1 or self.steps < 1 or self.batch_size < 1 or self.val_pairs < 1:
            raise InputError('--scenes, --steps, --batch-size and --val-pairs must be >= 1')
        if self.photographic_scenes < 0:
            raise InputError(f'--photographic-scenes must be >= 0, got '
                             f'{self.photographic_scenes}')
        if not (0 < self.crop[0] <= SCENE_SIZE[0] and 0 < self.crop[1] <= SCENE_SIZE[1]):
            raise InputError(f'--crop must fit in {SCENE_SIZE[0]}x{SCENE_SIZE[1]}, got '
                             f'{self.crop[0]}x{self.crop[1]}')
        if not (self.lr > 0 and self.span_px > 0):
            raise InputError('--lr and --span must be > 0')
        if not (math.isfinite(self.edge_weight) and self.edge_weight > 0):
            raise InputError(f'--edge-weight must be > 0, got {self.edge_weight}')
        if self.validate_every < 1 or self.checkpoint_minutes <= 0:
            raise InputError('--validate-every must be >= 1 and --checkpoint-minutes > 0')
        if not (math.isfinite(self.synthetic_weight) and self.synthetic_weight >= 0):
            raise InputError(f'--synthetic-weight must be >= 0, got {self.synthetic_weight}')
        if self.synthetic_weight == 0 and not self.data:
            raise InputError('--synthetic-weight 0 needs --data: nothing else to train on')
        parse_sources(self.data, '--data')
        parse_sources(self.val_data, '--val-data')

    def sources(self) -> list[tuple[Any, bool]]:
        """The dataset sources, each with whether it is trained on (``--data``) or only
        validated on (``--val-data``)."""
        return ([(spec, True) for spec in parse_sources(self.data, '--data')]
                + [(spec, False) for spec in parse_sources(self.val_data, '--val-data')])

    def log_columns(self) -> tuple[str, ...]:
        """The columns of ``log.csv``: the synthetic validation's, then each --val-data
        source's."""
        real = tuple(f'val_{spec.name}_{m}{suffix}'
                     for spec in parse_sources(self.val_data, '--val-data')
                     for suffix in ('_network', '') for m in METRIC_KEYS)
        return (*_LOG_COLUMNS, *real)


def _normalised(images: npt.NDArray[np.uint8]) -> Tensor:
    """uint8 (B, H, W, 3) -> normalised float32 (B, 3, H, W), as the network's input."""
    return torch.stack([normalise_image(image) for image in images])


def source_weights(weights: str | None) -> Path | str:
    """The weights file a run refines: ``weights``, or the shipped ones when None."""
    from acv_core.inference.weights import default_weights_path

    source = weights if weights is not None else default_weights_path('acvnet_fast')
    if source is None:
        raise InputError('no shipped acvnet_fast weights: give --weights')
    return source


def _given_refinement(weights: str | None, to: Layout = LAYOUT) -> dict[str, Tensor]:
    """The full-resolution refinement ``weights`` hold (``--init-refinement``), as one of
    layout ``to`` (:func:`~acv_core.nets.refinement.upgrade_state` when it is of an earlier
    one)."""
    from acv_core.inference.weights import full_refinement_state, load_weights

    source = source_weights(weights)
    given = full_refinement_state(load_weights(source, variant='acvnet_fast')[0])
    if not given:
        raise InputError(f'{source}: holds no full-resolution refinement to start from '
                         '(--init-refinement)')
    if layout_of(given) == WIDE_LAYOUT and to != WIDE_LAYOUT:
        raise InputError(f'{source}: its full-resolution refinement has '
                         f'{describe_layout(given)}; continue it with --wide-correlations')
    if layout_of(given) == to:
        return given
    try:
        upgraded = upgrade_state(given, to)
    except ValueError as exc:
        raise InputError(f'{source}: its full-resolution refinement has '
                         f'{describe_layout(given)}, a layout this version neither runs '
                         f'nor continues into {layout_words(to)}: {exc}') from None
    print(f'{source}: its full-resolution refinement is of an earlier layout '
          f'({describe_layout(given)}); starting from it with {layout_words(to)} '
          '(acv_core.nets.refinement.upgrade_state)',
          file=sys.stderr)
    return upgraded


def load_network(weights: str | None, *, half_aggregation: bool = True) -> torch.nn.Module:
    """ACVNet-Fast from ``weights`` (None: the shipped ones), in eval mode, without any
    full-resolution refinement they hold: the network a new one is trained for; with
    ``half_aggregation=False``, without its half-resolution aggregation too."""
    from acv_core.inference.weights import load_model

    return load_model('acvnet_fast', weights, full_refinement=False,
                      half_aggregation=half_aggregation)[0]


def _network_outputs(model: torch.nn.Module, pairs: Iterator[Any]) -> dict[str, npt.NDArray[Any]]:
    from acv_core.nets.builder import run_network

    out: dict[str, list[npt.NDArray[Any]]] = {k: [] for k in _FIELDS}
    with torch.inference_mode():
        for pair in pairs:
            result = run_network(model, _normalised(pair.left[None]),
                                 _normalised(pair.right[None]))
            out['left'].append(pair.left)
            out['right'].append(pair.right)
            out['d'].append(result.disparity[0].numpy().astype(np.float16))
            out['c'].append((result.confidence[0].numpy() * 255).astype(np.uint8))  # 1/255 steps
            out['g'].append(pair.disparity.astype(np.float16))
    return {k: np.stack(v) for k, v in out.items()}


def _shard_sets(cfg: RefinementConfig) -> list[tuple[str, Any, int, int]]:
    """(shard file prefix, scene distribution, scene count, first seed index) of each kind of
    training scene."""
    from acv_core.datasets.synthetic import SceneConfig

    sets = [('scenes', SceneConfig.training(), cfg.scenes, 0)]
    if cfg.photographic_scenes:
        sets.append(('photographic', SceneConfig.photographic(), cfg.photographic_scenes,
                     PHOTOGRAPHIC_INDEX_BASE))
    return sets


def _shard_paths(cache: Path, prefix: str, count: int) -> list[Path]:
    return [cache / f'{prefix}_{s:05d}.npz' for s in range(math.ceil(count / SHARD_SCENES))]


def _network_digest(model: torch.nn.Module) -> str:
    """SHA-256 of the network's tensors (names and values): which network a cache is of."""
    digest = hashlib.sha256()
    for key, value in sorted(model.state_dict().items()):
        digest.update(key.encode())
        digest.update(value.detach().cpu().float().contiguous().numpy().tobytes())
    return digest.hexdigest()


def _check_manifest(cfg: RefinementConfig, cache: Path, model: torch.nn.Module,
                    max_disp: float) -> None:
    """Refuse a cache written for another network, scene size, range, seed or scene
    distribution (training or validation); record what this run adds
    (``cache/manifest.json``)."""
    from acv_core.datasets.synthetic import SceneConfig

    wanted: dict[str, Any] = {
        'network': _network_digest(model), 'scene_size': list(SCENE_SIZE),
        'max_disparity_px': max_disp, 'scene_seed': cfg.scene_seed,
        'validation_distribution': asdict(SceneConfig.validation()),
        'distributions': {prefix: asdict(scene_cfg)
                          for prefix, scene_cfg, _, _ in _shard_sets(cfg)}}
    sources = cfg.sources()
    data = data_manifest([s for s, _ in sources], training=[t for _, t in sources])
    wanted = json.loads(json.dumps(wanted))  # tuples as lists, as read back
    path = cache / MANIFEST_NAME
    if path.is_file():
        found = json.loads(path.read_text())
    elif any(cache.glob('*.npz')):
        raise InputError(f'{cache}: holds cached scenes but no {MANIFEST_NAME}, so what they '
                         'were made with is unknown; delete it or use a new --run-dir')
    else:
        found = {**wanted, 'distributions': {}}
    for key in ('network', 'scene_size', 'max_disparity_px', 'scene_seed',
                'validation_distribution'):
        if found.get(key) != wanted[key]:
            raise InputError(f'{cache}: made for a different {key.replace("_", " ")} than '
                             'this run; delete it or use a new --run-dir')
    for prefix, scene_cfg in wanted['distributions'].items():
        if found['distributions'].get(prefix, scene_cfg) != scene_cfg:
            raise InputError(f'{cache}: its {prefix} scenes come from another scene '
                             'distribution (acv_core.datasets.synthetic changed); delete it or '
                             'use a new --run-dir')
    check_data_manifest(found.get('data', {}), data, cache)
    found['distributions'] = {**found['distributions'], **wanted['distributions']}
    if data or 'data' in found:
        found['data'] = {**found.get('data', {}), **data}
    tmp = path.with_suffix('.tmp')
    tmp.write_text(json.dumps(found, indent=1, sort_keys=True) + '\n')
    tmp.replace(path)


def cache_scenes(cfg: RefinementConfig, model: torch.nn.Module, *, quiet: bool = False) -> None:
    """Write the missing scene shards and the validation cache (module docstring, 1)."""
    from tqdm import tqdm

    from acv_core.datasets.synthetic import generate_pair, training_seed, validation_set

    cache = Path(cfg.run_dir) / 'cache'
    cache.mkdir(parents=True, exist_ok=True)
    max_disp = float(getattr(model, 'max_disparity_px', 192))
    _check_manifest(cfg, cache, model, max_disp)
    for prefix, scene_cfg, count, base in _shard_sets(cfg):
        paths = _shard_paths(cache, prefix, count)
        missing = [s for s, path in enumerate(paths) if not path.is_file()]
        done = sum(min(SHARD_SCENES, count - s * SHARD_SCENES)
                   for s in range(len(paths)) if s not in missing)
        with tqdm(total=count, initial=done, unit='scene', disable=quiet,
                  desc=prefix) as progress:
            for shard in missing:
                first, last = shard * SHARD_SCENES, min(count, (shard + 1) * SHARD_SCENES)

                def pairs(first: int = first, last: int = last, scene_cfg: Any = scene_cfg,
                          base: int = base) -> Iterator[Any]:
                    for i in range(first, last):
                        yield generate_pair(training_seed(cfg.scene_seed, base + i),
                                            height=SCENE_SIZE[0], width=SCENE_SIZE[1],
                                            max_disparity_px=max_disp, config=scene_cfg)
                        progress.update(1)

                arrays = _network_outputs(model, pairs())
                tmp = paths[shard].with_suffix('.tmp.npz')
                np.savez(tmp, **cast(dict[str, Any], arrays))
                tmp.replace(paths[shard])
    val_file = cache / VAL_NAME
    if val_file.is_file():
        with np.load(val_file) as archive:
            if len(archive['g']) < cfg.val_pairs:
                val_file.unlink()  # fewer than asked for: write it again
    if not val_file.is_file():
        arrays = _network_outputs(model, iter(validation_set(cfg.val_pairs)))
        tmp = cache / 'validation.tmp.npz'
        np.savez(tmp, **cast(dict[str, Any], arrays))
        tmp.replace(val_file)
    sources = cfg.sources()
    cache_sources([s for s, _ in sources], cache, training=[t for _, t in sources],
                  outputs_of=lambda pairs: _network_outputs(model, pairs), quiet=quiet)


def _load_cache(cfg: RefinementConfig) -> tuple[dict[str, npt.NDArray[Any]],
                                                dict[str, npt.NDArray[Any]]]:
    cache = Path(cfg.run_dir) / 'cache'
    parts: dict[str, list[npt.NDArray[Any]]] = {k: [] for k in _FIELDS}
    for prefix, _, count, _ in _shard_sets(cfg):
        kind: dict[str, list[npt.NDArray[Any]]] = {k: [] for k in _FIELDS}
        for shard in _shard_paths(cache, prefix, count):
            with np.load(shard) as archive:
                for k in _FIELDS:
                    kind[k].append(archive[k])
        for k in _FIELDS:
            parts[k].append(np.concatenate(kind[k])[:count])
    scenes = {k: np.concatenate(v) for k, v in parts.items()}
    with np.load(cache / VAL_NAME) as archive:
        val = {k: archive[k][:cfg.val_pairs] for k in _FIELDS}
    return scenes, val


def refinement_batch(rng: np.random.Generator, scenes: dict[str, npt.NDArray[Any]],
                     batch_size: int, crop: tuple[int, int], *,
                     real: Sequence[Sequence[Arrays]] = (),
                     shares: Sequence[float] = ()) -> tuple[Tensor, ...]:
    """One training batch (module docstring, 2): left, right, disparity, confidence, truth.

    With ``real`` (the cached pairs of each --data source), each crop's source is drawn by
    ``shares`` (synthetic scenes first, then each of ``real``'s), a real pair uniformly from
    its source and its crop where the truth is known (:func:`real_crop`)."""
    synthetic = np.ones(batch_size, bool)
    if real:
        weights = np.asarray(shares, np.float64)
        if len(weights) != len(real) + 1 or not weights.sum() > 0:
            raise ValueError('shares: one per source, synthetic scenes first, not all 0')
        which = np.minimum(np.searchsorted(np.cumsum(weights / weights.sum()),
                                           rng.random(batch_size), side='right'), len(real))
        synthetic = which == 0
    count, height, width = scenes['d'].shape
    n = int(synthetic.sum())
    index = rng.integers(0, count, n)
    y0 = rng.integers(0, height - crop[0] + 1, n)
    x0 = rng.integers(0, width - crop[1] + 1, n)
    crops: list[tuple[npt.NDArray[Any], ...]] = []
    j = 0  # the next synthetic crop's draw
    for i in range(batch_size):
        if synthetic[i]:
            crops.append(tuple(scenes[k][index[j], y0[j]:y0[j] + crop[0],
                                         x0[j]:x0[j] + crop[1]] for k in _FIELDS))
            j += 1
        else:
            pairs = real[int(which[i]) - 1]
            crops.append(real_crop(rng, pairs[int(rng.integers(len(pairs)))], crop))
    left, right, d, c, g = (np.stack([item[f] for item in crops]) for f in range(len(_FIELDS)))
    d, g = d.astype(np.float32), g.astype(np.float32)
    c = c.astype(np.float32) / 255.0
    for flip in np.nonzero(rng.random(batch_size) < 0.5)[0]:
        for array in (left, right, d, c, g):
            array[flip] = array[flip, ::-1]
    gain = torch.from_numpy(rng.uniform(0.8, 1.2, (batch_size, 1, 1, 1)).astype(np.float32))
    right_gain = torch.from_numpy(rng.uniform(0.9, 1.1, (batch_size, 1, 1, 1)).astype(np.float32))
    return (_normalised(left) * gain, _normalised(right) * gain * right_gain,
            torch.from_numpy(np.ascontiguousarray(d)), torch.from_numpy(np.ascontiguousarray(c)),
            torch.from_numpy(np.ascontiguousarray(g)))


def refinement_loss(refined: Tensor, truth: Tensor, mask: Tensor,
                    edge_weight: float = 1.0) -> Tensor:
    """Smooth-L1 loss of ``refined`` against ``truth`` over ``mask`` (module docstring, 2):
    the mean, with the pixels at depth edges of ``truth`` counted ``edge_weight`` times."""
    if edge_weight == 1.0:
        return F.smooth_l1_loss(refined[mask], truth[mask])
    from acv_core.evaluation.regions import depth_edges

    edges = torch.from_numpy(np.stack([depth_edges(t) for t in truth.detach().numpy()]))
    weight = torch.where(edges, edge_weight, 1.0)[mask]
    return (F.smooth_l1_loss(refined[mask], truth[mask], reduction='none') * weight).sum() \
        / weight.sum()


def _validate(head: FullResolutionRefinement, val: dict[str, npt.NDArray[Any]],
              real: dict[str, list[Arrays]] | None = None) -> dict[str, float]:
    """EPE, D1 and bad-N of the network and of the refined disparity, pooled over the
    synthetic validation pairs (``val_<metric>[_network]``) and over each --val-data source's
    (``val_<source>_<metric>[_network]``), as ``acv-stereo eval`` scores them."""
    sets: dict[str, list[Arrays]] = {
        '': [{k: v[i:i + 1] for k, v in val.items()} for i in range(len(val['d']))],
        **{f'{name}_': pairs for name, pairs in (real or {}).items()}}
    figures: dict[str, float] = {}
    head.eval()
    with torch.inference_mode():
        for prefix, pairs in sets.items():
            sums = {'_network': MetricSums(), '': MetricSums()}
            for pair in pairs:
                d = torch.from_numpy(pair['d'].astype(np.float32))
                c = torch.from_numpy(pair['c'].astype(np.float32) / 255.0)
                refined = head(_normalised(pair['left']), _normalised(pair['right']), d, c)
                gt = pair['g'][0].astype(np.float32)
                sums['_network'].add(d[0].numpy(), gt)
                sums[''].add(refined[0].numpy(), gt)
            figures.update({f'val_{prefix}{metric}{suffix}': float(value)
                            for suffix, pooled in sums.items()
                            for metric, value in pooled.metrics().items()})
    head.train()
    return figures


def _rng_state(rng: np.random.Generator) -> dict[str, Any]:
    return {'numpy': json.dumps(rng.bit_generator.state), 'torch': torch.get_rng_state()}


def train_refinement(cfg: RefinementConfig, *, quiet: bool = False) -> dict[str, Any]:
    """Cache, train, checkpoint; return the last validation figures and the step."""
    from tqdm import tqdm

    cfg.validate()
    run_dir = Path(cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    model = load_network(cfg.weights, half_aggregation=cfg.half_aggregation)
    max_disp = float(getattr(model, 'max_disparity_px', 192))
    cache_scenes(cfg, model, quiet=quiet)
    del model
    scenes, val = _load_cache(cfg)
    real, real_val = load_sources(cfg.sources(), Path(cfg.run_dir) / 'cache')
    check_crop_fits(real, cfg.crop)
    shares = [cfg.synthetic_weight, *(s.weight for s, t in cfg.sources() if t)]

    torch.manual_seed(cfg.seed)
    head = FullResolutionRefinement(wide_correlations=cfg.wide_correlations)
    if cfg.init_refinement:
        head.load_state_dict(_given_refinement(cfg.weights, cfg.layout))
    rng = np.random.default_rng(cfg.seed)
    optimizer = torch.optim.Adam(head.parameters(), lr=cfg.lr, betas=ADAM_BETAS)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=cfg.lr,
                                                   total_steps=cfg.steps, pct_start=0.05)
    step, running = 0, math.nan
    ckpt = run_dir / CHECKPOINT_NAME
    if ckpt.is_file():
        state = torch.load(ckpt, map_location='cpu', weights_only=True)
        diff = changed_fields(json.loads(state['config']), cfg.identity(),
                              RefinementConfig(run_dir='').identity())
        if diff:
            raise InputError(f'{ckpt}: the run there differs in {", ".join(diff)}; use another '
                             '--run-dir or the same settings')
        head.load_state_dict(state['head'])
        optimizer.load_state_dict(state['optimizer'])
        schedule.load_state_dict(state['schedule'])
        rng.bit_generator.state = json.loads(state['rng']['numpy'])
        torch.set_rng_state(state['rng']['torch'])
        step, running = int(state['step']), float(state['running_loss'])

    def save() -> None:
        tmp = ckpt.with_suffix('.tmp')
        torch.save({'config': json.dumps(asdict(cfg), sort_keys=True), 'head': head.state_dict(),
                    'optimizer': optimizer.state_dict(), 'schedule': schedule.state_dict(),
                    'rng': _rng_state(rng), 'step': step, 'running_loss': running}, tmp)
        tmp.replace(ckpt)

    log_path = run_dir / LOG_NAME
    new_log = not log_path.is_file()
    figures: dict[str, float] = {}
    with StopSignals() as stop, open(log_path, 'a', newline='') as log_file, \
                tqdm(total=cfg.steps, initial=step, unit='step', disable=quiet) as progress:
        log = csv.DictWriter(log_file, fieldnames=cfg.log_columns())
        if new_log:
            log.writeheader()
        last_save = time.monotonic()
        head.train()
        while step < cfg.steps and not stop.requested:
            left, right, d, c, g = refinement_batch(rng, scenes, cfg.batch_size, cfg.crop,
                                                    real=real, shares=shares)
            mask = (g > 0) & (g < max_disp) & ((d - g).abs() < cfg.span_px)
            loss = refinement_loss(head(left, right, d, c), g, mask, cfg.edge_weight)
            optimizer.zero_grad()
            loss.backward()  # type: ignore[no-untyped-call]
            optimizer.step()
            schedule.step()
            step += 1
            value = loss.item()
            running = value if math.isnan(running) else 0.98 * running + 0.02 * value
            progress.update(1)
            progress.set_postfix(loss=f'{running:.3f}')
            row: dict[str, Any] = {'time': round(time.time(), 1), 'step': step,
                                   'lr': schedule.get_last_lr()[0], 'loss': running}
            if step % cfg.validate_every == 0 or step == cfg.steps:
                figures = _validate(head, val, real_val)
                row.update(figures)
                progress.write(f'step {step}: ' + ', '.join(
                    f'{k} {v:.3f}' for k, v in figures.items()))
            if step % 50 == 0 or 'val_epe' in row:
                log.writerow(row)
                log_file.flush()
            if time.monotonic() - last_save > 60 * cfg.checkpoint_minutes:
                save()
                last_save = time.monotonic()
        save()
    if not figures:  # resumed after the last step
        figures = _validate(head, val, real_val)
    return {'step': step, 'stopped': step < cfg.steps, 'head': head, **figures}
