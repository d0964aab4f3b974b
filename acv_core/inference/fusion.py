"""SGBM fusion: a learned per-pixel combination of the network's disparity and OpenCV SGBM's.

Not in the paper. The network is ahead of SGBM where matching needs context (flat and
out-of-frame regions, occlusions) and behind it where matching is easy and precise (depth
edges and textured surfaces of real photographs: on the Middlebury Motorcycle pair SGBM's
bad-3 there is 17.3 and 0.8 % against the network's 30.8 and 2.6 %), and SGBM's sub-pixel
estimates on textured real surfaces are often the closer ones (its bad-1 on the held-out KITTI
2012 frames is 16.6 % against the network's 21.3 %). Where SGBM matched (its uniqueness,
left-right and speckle checks passed) two logistic regressions over :data:`FEATURE_NAMES`
combine them:

* **the far choice**, where the two disagree by :data:`MIN_GAP_PX` or more (a gross error of
  one of them): it keeps one of the two values, SGBM's where its probability that SGBM's is
  the closer one is over 0.5 (the confidence is then that probability);
* **the near blend** (:attr:`SgbmFusion.near`), where they agree within :data:`MIN_GAP_PX`:
  the output is ``(1 - p) * network + p * sgbm`` with ``p`` the near regression's probability
  that SGBM's is the closer one, the network's confidence kept. This is what carries SGBM's
  sub-pixel accuracy into the output; weights fitted before it existed have no near blend and
  keep the network's value there.

The features:

* the network's confidence;
* for each of the two disparities, the 7x7 zero-mean normalised cross-correlation of the
  left grey image with the right one warped at it, and the 3x3 mean absolute colour
  difference of the same (:func:`acv_core.nets.refinement.window_correlation`, the refinement's
  own measures), and how much better SGBM's is by each;
* the distance between the two disparities, and each (/32, /64 px);
* the left image's texture: the mean absolute horizontal grey step over 9x9 pixels;
* for each disparity, where it lands in the right image: ``(x - d) / 32``, clipped to
  [-1, 1] (negative: outside it, where no match exists);
* for each disparity, its roughness: how far it lies from the median of its 5x5
  neighbourhood (px, at most 4), where SGBM's noisy sub-pixel estimates and the network's
  smeared edges show;
* how many of the 7x7 pixels around SGBM matched (isolated matches are the doubtful ones).

A fusion lists the features it was fitted on (:attr:`SgbmFusion.features`): those fitted
before the roughness and density existed list the first 13 of :data:`FEATURE_NAMES` and run as
they were fitted.

Both regressions are fitted by ``acv-stereo train-fusion`` (:mod:`acv_core.training.fusion`) on
synthetic scenes and dataset pairs with ground truth, and stored in the weights' metadata
(:data:`METADATA_KEY`, a JSON object); weights without it run the network alone. SGBM runs on
the CPU at the input resolution, also when the network runs on a GPU.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F

from acv_core.errors import WeightsError
from acv_core.types import FloatImage

__all__ = [
    'FEATURE_NAMES',
    'METADATA_KEY',
    'MIN_GAP_PX',
    'LogisticChoice',
    'SgbmFusion',
    'fusion_features',
]

METADATA_KEY = 'sgbm_fusion'
#: The per-pixel inputs of the choice, in order (module docstring).
FEATURE_NAMES: tuple[str, ...] = (
    'confidence', 'network_correlation', 'network_cost', 'sgbm_correlation', 'sgbm_cost',
    'gap', 'network_disparity', 'sgbm_disparity', 'texture', 'correlation_gain', 'cost_gain',
    'network_in_frame', 'sgbm_in_frame', 'sgbm_roughness', 'network_roughness',
    'sgbm_density')
#: Where SGBM's value is this far (px) from the network's or more, the far choice keeps one
#: of the two; closer, the near blend mixes them (both are right or wrong together at the
#: 3-px tolerance robots care about, and the blend is about sub-pixel accuracy).
MIN_GAP_PX = 3.0
_GAP_SCALE_PX = 32.0
_DISPARITY_SCALE_PX = 64.0
_TEXTURE_WINDOW_PX = 9
_TEXTURE_SCALE = 10.0
_ROUGHNESS_WINDOW_PX = 5
_ROUGHNESS_CAP_PX = 4.0
_DENSITY_WINDOW_PX = 7
#: The largest error difference (px) a training pixel weighs in :func:`fit_fusion`.
_WEIGHT_CAP_PX = 32.0



def _unknown_features(names: Sequence[str]) -> list[str]:
    """The names of ``names`` that are not in :data:`FEATURE_NAMES`."""
    return [name for name in names if name not in FEATURE_NAMES]


def _check_features(names: Sequence[str]) -> None:
    """ValueError unless ``names`` are distinct names of :data:`FEATURE_NAMES`, at least one."""
    unknown = _unknown_features(names)
    if unknown or not names or len(set(names)) != len(names):
        raise ValueError(f'unknown or repeated features: {", ".join(unknown or names) or "none"}'
                         ' (expected distinct names of FEATURE_NAMES)')


def _unit_float(image: npt.NDArray[np.uint8]) -> torch.Tensor:
    """(1, C, H, W) float32 in [0, 1] of a uint8 H x W (x C) image."""
    array = np.asarray(image, dtype=np.float32) / 255.0
    if array.ndim == 2:
        array = array[:, :, None]
    return torch.from_numpy(np.ascontiguousarray(array.transpose(2, 0, 1)))[None]


def fusion_features(left: npt.NDArray[Any], right: npt.NDArray[Any], disparity: FloatImage,
                    confidence: FloatImage, sgbm: FloatImage, *,
                    matched: npt.NDArray[np.bool_] | None = None,
                    names: tuple[str, ...] = FEATURE_NAMES) -> FloatImage:
    """The H x W x len(``names``) inputs of the choice for one pair, in the order of ``names``
    (a selection of :data:`FEATURE_NAMES`): the images (uint8, grey or colour, either channel
    order: :func:`acv_core.inference.sgbm.as_uint8`) and the network's disparity and
    confidence and SGBM's (filled) disparity at their resolution, with where SGBM matched
    (None: everywhere)."""
    return np.stack(_feature_planes(left, right, disparity, confidence, sgbm, matched=matched,
                                    names=names), axis=-1)


def _feature_planes(left: npt.NDArray[Any], right: npt.NDArray[Any], disparity: FloatImage,
                    confidence: FloatImage, sgbm: FloatImage, *,
                    matched: npt.NDArray[np.bool_] | None,
                    names: tuple[str, ...]) -> list[FloatImage]:
    """:func:`fusion_features` as one H x W float32 map per name."""
    from acv_core.nets.refinement import warp_to_left, window_correlation

    unknown = _unknown_features(names)
    if unknown:
        raise ValueError(f'unknown fusion features: {", ".join(unknown)}')
    network = np.asarray(disparity, dtype=np.float32)
    sgbm_values = np.asarray(sgbm, dtype=np.float32)
    with torch.inference_mode():
        left_t, right_t = _unit_float(left), _unit_float(right)
        grey = left_t.mean(1, keepdim=True)
        measures = []
        for values in (network, sgbm_values):
            warped = warp_to_left(right_t, torch.from_numpy(values)[None])
            correlation = window_correlation(grey, warped.mean(1, keepdim=True))[0, 0]
            cost = F.avg_pool2d((left_t - warped).abs().mean(1, keepdim=True), 3, stride=1,
                                padding=1, count_include_pad=False)[0, 0]
            measures += [correlation.numpy(), cost.numpy()]
        grey_np = grey[0, 0].numpy()
    steps = np.abs(np.diff(grey_np, axis=1, append=grey_np[:, -1:]))
    texture = cv2.blur(steps, (_TEXTURE_WINDOW_PX, _TEXTURE_WINDOW_PX)) * _TEXTURE_SCALE
    net_corr, net_cost, sgbm_corr, sgbm_cost = measures
    columns = np.arange(network.shape[-1], dtype=np.float32)

    def in_frame(values: FloatImage) -> FloatImage:
        clipped: FloatImage = np.clip((columns - values) / _GAP_SCALE_PX, -1.0, 1.0)
        return clipped.astype(np.float32)

    def roughness(values: FloatImage) -> FloatImage:
        median = cv2.medianBlur(np.ascontiguousarray(values), _ROUGHNESS_WINDOW_PX)
        rough: FloatImage = np.minimum(np.abs(values - median), _ROUGHNESS_CAP_PX)
        return rough

    where_matched = (np.ones(network.shape, np.float32) if matched is None
                     else np.asarray(matched, dtype=np.float32))
    columns_of: dict[str, Callable[[], npt.NDArray[Any]]] = {
        'confidence': lambda: np.asarray(confidence, dtype=np.float32),
        'network_correlation': lambda: net_corr, 'network_cost': lambda: net_cost,
        'sgbm_correlation': lambda: sgbm_corr, 'sgbm_cost': lambda: sgbm_cost,
        'gap': lambda: np.abs(network - sgbm_values) / _GAP_SCALE_PX,
        'network_disparity': lambda: network / _DISPARITY_SCALE_PX,
        'sgbm_disparity': lambda: sgbm_values / _DISPARITY_SCALE_PX,
        'texture': lambda: texture,
        'correlation_gain': lambda: sgbm_corr - net_corr,
        'cost_gain': lambda: net_cost - sgbm_cost,
        'network_in_frame': lambda: in_frame(network),
        'sgbm_in_frame': lambda: in_frame(sgbm_values),
        'sgbm_roughness': lambda: roughness(sgbm_values),
        'network_roughness': lambda: roughness(network),
        'sgbm_density': lambda: cv2.blur(where_matched, (_DENSITY_WINDOW_PX,) * 2),
    }
    return [np.asarray(columns_of[name](), dtype=np.float32) for name in names]


def _numbers(value: Any, count: int, name: str) -> tuple[float, ...]:
    if (not isinstance(value, list) or len(value) != count
            or not all(isinstance(v, int | float) and not isinstance(v, bool)
                       and math.isfinite(v) for v in value)):
        raise ValueError(f'{name} must be a list of {count} finite numbers')
    return tuple(float(v) for v in value)


def _logistic(features: FloatImage, weight: tuple[float, ...], bias: float,
              mean: tuple[float, ...], scale: tuple[float, ...]) -> FloatImage:
    """``sigmoid(((features - mean) / scale) . weight + bias)`` of features N x K (or any
    shape ending in K): :func:`_planar_logistic` of their K columns, as :meth:`SgbmFusion.fuse`
    evaluates them."""
    return _planar_logistic([features[..., k] for k in range(features.shape[-1])], weight,
                            bias, mean, scale)


def _planar_logistic(planes: Sequence[FloatImage], weight: tuple[float, ...], bias: float,
                     mean: tuple[float, ...], scale: tuple[float, ...]) -> FloatImage:
    """The regression of features given as one map per feature: ``(f - mean) / scale .
    weight + bias`` folded into one factor a map and one constant, summed map by map (no
    pixel-by-feature array made or gathered), through the sigmoid."""
    factors = np.asarray(weight, np.float64) / np.asarray(scale, np.float64)
    z = np.full(planes[0].shape, bias - float(factors @ np.asarray(mean, np.float64)),
                np.float32)
    term = np.empty_like(z)
    for plane, factor in zip(planes, factors, strict=True):
        z += np.multiply(plane, np.float32(factor), out=term)
    np.clip(z, -60.0, 60.0, out=z)
    np.negative(z, out=z)
    np.exp(z, out=z)
    z += 1.0
    return np.reciprocal(z, out=z)


def _regression_json(weight: tuple[float, ...], bias: float, mean: tuple[float, ...],
                     scale: tuple[float, ...]) -> dict[str, Any]:
    return {'weight': list(weight), 'bias': bias, 'mean': list(mean), 'scale': list(scale)}


def _regression_of(data: Mapping[str, Any], where: str, count: int
                   ) -> tuple[tuple[float, ...], float, tuple[float, ...], tuple[float, ...]]:
    scale = _numbers(data.get('scale'), count, f'{where}scale')
    if min(scale) <= 0:
        raise ValueError(f'{where}scale must be positive')
    bias = _numbers([data.get('bias')], 1, f'{where}bias')[0]
    return (_numbers(data.get('weight'), count, f'{where}weight'), bias,
            _numbers(data.get('mean'), count, f'{where}mean'), scale)


@dataclass(frozen=True)
class LogisticChoice:
    """A logistic regression over the features of its :class:`SgbmFusion`: the probability
    that SGBM's disparity is the closer one is
    ``sigmoid(((features - mean) / scale) . weight + bias)``."""

    weight: tuple[float, ...]
    bias: float
    mean: tuple[float, ...]
    scale: tuple[float, ...]

    def probability(self, features: FloatImage) -> FloatImage:
        """Per pixel (features N x the fusion's features), the probability that SGBM's
        disparity is the closer one."""
        return _logistic(features, self.weight, self.bias, self.mean, self.scale)


@dataclass(frozen=True)
class SgbmFusion:
    """A fitted combination (module docstring). The far choice keeps SGBM's disparity where
    ``sigmoid(((features - mean) / scale) . weight + bias) > 0.5``, SGBM matched and the two
    differ by :attr:`min_gap_px` or more; the :attr:`near` blend, when there, mixes the two
    where SGBM matched and they differ by less."""

    weight: tuple[float, ...]
    bias: float
    mean: tuple[float, ...]
    scale: tuple[float, ...]
    min_gap_px: float = MIN_GAP_PX
    near: LogisticChoice | None = None
    #: The measures it was fitted on, in the order of its weights (a selection of
    #: :data:`FEATURE_NAMES`; fusions fitted before the roughness and density: the first 13).
    features: tuple[str, ...] = FEATURE_NAMES

    def __post_init__(self) -> None:
        _check_features(self.features)
        count = len(self.features)
        regressions = [(self.weight, self.mean, self.scale)]
        if self.near is not None:
            regressions.append((self.near.weight, self.near.mean, self.near.scale))
        if any(len(part) != count for regression in regressions for part in regression):
            raise ValueError(f'each regression needs {count} weights, means and scales')

    def to_json(self) -> str:
        data: dict[str, Any] = {'features': list(self.features),
                                **_regression_json(self.weight, self.bias, self.mean, self.scale),
                                'min_gap_px': self.min_gap_px}
        if self.near is not None:
            near = self.near
            data['near'] = _regression_json(near.weight, near.bias, near.mean, near.scale)
        return json.dumps(data)

    @classmethod
    def from_json(cls, text: str) -> SgbmFusion:
        """Parse :meth:`to_json`'s output; ValueError naming what is wrong."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f'not JSON ({exc.msg})') from None
        if not isinstance(data, dict):
            raise ValueError('not a JSON object')
        features = data.get('features')
        if (not isinstance(features, list) or not features
                or not all(isinstance(name, str) for name in features)):
            raise ValueError('features must be a non-empty list of names')
        _check_features(features)  # before the regressions' lengths are read against them
        count = len(features)
        weight, bias, mean, scale = _regression_of(data, '', count)
        gap = _numbers([data.get('min_gap_px')], 1, 'min_gap_px')[0]
        if gap < 0:
            raise ValueError('min_gap_px must be >= 0')
        near = None
        if 'near' in data:
            if not isinstance(data['near'], dict):
                raise ValueError('near must be a JSON object')
            near = LogisticChoice(*_regression_of(data['near'], 'near.', count))
        return cls(weight, bias, mean, scale, gap, near, tuple(features))

    @classmethod
    def from_metadata(cls, extra: Mapping[str, str], *, source: str) -> SgbmFusion | None:
        """The fusion a weights file's metadata ``extra`` holds, or None;
        :class:`WeightsError` when it is there and unreadable."""
        text = extra.get(METADATA_KEY)
        if text is None:
            return None
        try:
            return cls.from_json(text)
        except ValueError as exc:
            raise WeightsError(f'{source}: metadata {METADATA_KEY!r} is unreadable: {exc}') \
                from None

    def probability(self, features: FloatImage) -> FloatImage:
        """Per pixel, the far choice's probability that SGBM's disparity is the closer one."""
        return _logistic(features, self.weight, self.bias, self.mean, self.scale)

    def fuse(self, left: npt.NDArray[Any], right: npt.NDArray[Any], disparity: FloatImage,
             confidence: FloatImage, *, max_disparity_px: int
             ) -> tuple[FloatImage, FloatImage, npt.NDArray[np.bool_]]:
        """The fused disparity and confidence of one pair (images as
        :class:`~acv_core.inference.session.StereoMatcher` takes them), and where SGBM's value
        prevails: kept by the far choice, or weighing more than half in the near blend."""
        sgbm = _Sgbm.of(left, right, disparity, max_disparity_px, self.min_gap_px)
        network = np.asarray(disparity, dtype=np.float32)
        fused = np.array(network, copy=True)
        fused_confidence = np.array(confidence, dtype=np.float32, copy=True)
        near = sgbm.matched & ~sgbm.considered
        near_fit = self.near if near.any() else None  # the near blend, where it has pixels
        taken = np.zeros_like(sgbm.considered)
        if not (sgbm.considered.any() or near_fit is not None):
            return fused, fused_confidence, taken
        # over the whole image, as the fit saw them (the windows at 1 % of the pixels only,
        # from integral images, took as long on a 370 x 1226 frame), one map per feature
        planes = _feature_planes(sgbm.left, sgbm.right, network, confidence, sgbm.disparity,
                                 matched=sgbm.matched, names=self.features)
        if sgbm.considered.any():
            p = _planar_logistic(planes, self.weight, self.bias, self.mean, self.scale)
            keep = sgbm.considered & (p > 0.5)
            fused[keep] = sgbm.disparity[keep]
            fused_confidence[keep] = p[keep]
            taken |= keep
        if near_fit is not None:
            q = _planar_logistic(planes, near_fit.weight, near_fit.bias, near_fit.mean,
                                 near_fit.scale)
            blend = network + q * (sgbm.disparity - network)
            fused[near] = blend[near]
            taken |= near & (q > 0.5)
        return fused, fused_confidence, taken


@dataclass(frozen=True)
class _Sgbm:
    """SGBM on one pair: where it matched, and the pixels the far choice considers (SGBM
    matched there and differs from the network's ``disparity`` by ``min_gap_px`` or more)."""

    left: npt.NDArray[np.uint8]
    right: npt.NDArray[np.uint8]
    disparity: FloatImage
    matched: npt.NDArray[np.bool_]
    considered: npt.NDArray[np.bool_]

    @classmethod
    def of(cls, left: npt.NDArray[Any], right: npt.NDArray[Any], disparity: FloatImage,
           max_disparity_px: int, min_gap_px: float) -> _Sgbm:
        from acv_core.inference.sgbm import as_uint8, sgbm_disparity

        left, right = as_uint8(left), as_uint8(right)
        sgbm, matched = sgbm_disparity(left, right, max_disparity_px=max_disparity_px)
        return cls(left, right, sgbm, matched,
                   matched & (np.abs(disparity - sgbm) >= min_gap_px))

    def features(self, disparity: FloatImage, confidence: FloatImage,
                 names: tuple[str, ...] = FEATURE_NAMES) -> FloatImage:
        return fusion_features(self.left, self.right, disparity, confidence, self.disparity,
                               matched=self.matched, names=names)
