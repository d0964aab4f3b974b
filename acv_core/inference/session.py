"""Inference session: NumPy images in, disparity in input pixels out.

:class:`StereoMatcher` owns one network on one device and turns a rectified stereo pair of
NumPy images into a :class:`StereoResult`. Per frame it validates the pair, normalises it as
the official ACVNet code does (RGB, divide by 255, ImageNet mean and std), optionally runs
the network on a smaller copy (``input_scale``) and scales the disparity back to input
pixels, all under :func:`torch.inference_mode` and, where chosen, autocast. The network runs
over a disparity range its weights were trained at (:meth:`StereoMatcher.network_disparity_px`)
and pixels beyond the requested maximum are marked invalid.

By default the network runs as an inference-only copy made by
:func:`acv_core.inference.rewrites.optimize_for_inference` (BatchNorm folded into the convolutions,
oneDNN convolutions with fused ReLU, fused attention, channels-last weights): the same
disparities within float rounding, in less time. ``StereoMatcher.model`` stays the network
as loaded.

Images:

- ``H x W`` (mono, replicated to three channels), ``H x W x 1`` or ``H x W x 3`` whose
  channel order is given by ``color_order`` (``'rgb'`` or ``'bgr'``, as OpenCV reads files);
- ``uint8`` (0..255), ``uint16`` (0..65535, scaled to 0..255) or ``float32``/``float64``
  intensities in [0, 1];
- both views of the same shape and dtype, at least 32 x 32 pixels.

Anything else raises :class:`~acv_core.errors.InputError` (a ``ValueError``) that says what
was expected and what was given.
"""

from __future__ import annotations

import math
import os
import time
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.profiler import record_function

from acv_core.errors import DeviceError, InputError
from acv_core.inference.backends import (
    RUNTIME_BACKENDS,
    RUNTIME_PRECISIONS,
    RuntimeForward,
    cpu_flags,
    resolve_backend,
)
from acv_core.inference.export import IMAGENET_MEAN, IMAGENET_STD
from acv_core.inference.fusion import SgbmFusion
from acv_core.inference.rewrites import InferenceOptions, optimize_for_inference
from acv_core.inference.weights import (
    DEFAULT_MAX_DISPARITY_PX,
    WeightsMetadata,
    load_model,
    load_state_dict_strict,
    load_weights,
)
from acv_core.nets.builder import round_max_disparity, run_network

__all__ = [
    'COLOR_ORDERS',
    'IMAGENET_MEAN',
    'IMAGENET_STD',
    'MAX_INPUT_SCALE',
    'MIN_IMAGE_PX',
    'PRECISIONS',
    'StereoMatcher',
    'StereoResult',
    'cpu_has_fast_bf16',
    'resolve_device',
    'resolve_precision',
]

#: Smallest image side the networks accept (after ``input_scale``).
MIN_IMAGE_PX = 32
#: Largest ``input_scale``. Above 1 the network runs on an enlarged copy, for images whose
#: disparities lie well below the range it was trained at (docs/networks.md#input-scale);
#: at 3 Motorcycle (7-60 px) was already worse than at 2, for 2.25 times the pixels.
MAX_INPUT_SCALE = 2.0
PRECISIONS = ('auto', 'fp32', 'bf16', 'fp16')
COLOR_ORDERS = ('rgb', 'bgr')
_UINT8_MAX = 255.0
_UINT16_MAX = 65535.0
_AUTOCAST_DTYPES = {'bf16': torch.bfloat16, 'fp16': torch.float16}
#: CPU flags of the instructions that make bf16 convolutions fast.
_BF16_CPU_FLAGS = frozenset({'amx_bf16', 'avx512_bf16'})
_CPUINFO = Path('/proc/cpuinfo')


@dataclass(frozen=True)
class StereoResult:
    """One disparity map, at the resolution of the input images.

    Attributes:
        disparity: ``H x W`` float32, left-view disparity in input pixels.
        confidence: ``H x W`` float32 in [0, 1], from the network's disparity distribution.
        valid: ``H x W`` bool; False where the disparity exceeds ``max_disparity_px``.
        max_disparity_px: the max disparity asked for, in input pixels.
        network_max_disparity_px: the range the network ran over, in input pixels: the
            request, or wider when its weights were trained over a wider range
            (:meth:`StereoMatcher.network_disparity_px`); scaled by ``1 / input_scale``.
        inference_ms: wall time of :meth:`StereoMatcher.match`, from arrays to arrays.
        sgbm_pixels: how many pixels hold SGBM's disparity, or a blend in which it weighs
            more than half (:mod:`acv_core.inference.fusion`; 0 without it).
    """

    disparity: npt.NDArray[np.float32]
    confidence: npt.NDArray[np.float32]
    valid: npt.NDArray[np.bool_]
    max_disparity_px: float
    network_max_disparity_px: float
    inference_ms: float
    sgbm_pixels: int = 0


def _trained_ranges(variant: str, metadata: WeightsMetadata | None,
                    model: nn.Module | None) -> tuple[int, ...]:
    """The maximum disparities the network was trained at: the metadata's
    ``disparity_ranges`` extra (comma-separated px, written by ``acv-stereo train``), else
    its ``max_disparity_px``; weights without metadata (official checkpoints) were trained
    at 192 px; a network given without weights at the range it was built for."""
    if metadata is not None:
        ranges = list(metadata.disparity_ranges)
    elif model is not None:
        built = getattr(model, 'max_disparity_px', None)
        ranges = [built] if isinstance(built, int) and not isinstance(built, bool) else []
    else:
        ranges = [DEFAULT_MAX_DISPARITY_PX]
    return tuple(sorted({round_max_disparity(variant, r) for r in ranges if r > 0}))


def cpu_has_fast_bf16(cpuinfo: Path = _CPUINFO) -> bool:
    """Whether this CPU has AMX or AVX512-BF16 (bf16 autocast then pays off)."""
    flags = cpu_flags(cpuinfo)
    if flags is not None:
        return bool(_BF16_CPU_FLAGS & flags)
    # No /proc/cpuinfo (not Linux): ask PyTorch's own CPU feature probe.
    probes = ('_is_amx_tile_supported', '_is_avx512_bf16_supported')
    return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in probes)


def _runtime_precision(backend: str, precision: str) -> str:
    """``precision`` (what ``auto`` resolved to) where the runtime computes in it, else fp32."""
    return precision if precision in RUNTIME_PRECISIONS[backend] else 'fp32'


def resolve_device(device: str | torch.device) -> torch.device:
    """``'auto'`` (CUDA when present, else CPU), ``'cpu'``, ``'cuda'`` or ``'cuda:N'``.

    Raises :class:`InputError` for an unknown name and :class:`DeviceError` when CUDA (or
    GPU number N) is asked for but absent.
    """
    name = str(device).strip().lower()
    if name == 'auto':
        return torch.device('cuda' if torch.cuda.is_available() else 'cpu')
    if name == 'cpu':
        return torch.device('cpu')
    kind, _, index_text = name.partition(':')
    if kind != 'cuda' or (index_text and not index_text.isdigit()):
        raise InputError(f"unknown device {device!r}: expected 'auto', 'cpu', 'cuda' or 'cuda:N'")
    if not torch.cuda.is_available():
        raise DeviceError(f'device {device!r} asked for, but CUDA is not available here')
    index = int(index_text) if index_text else torch.cuda.current_device()
    count = torch.cuda.device_count()
    if index >= count:
        raise DeviceError(f'device {device!r} asked for, but this machine has {count} GPU(s)')
    return torch.device('cuda', index)


def resolve_precision(precision: str, device: torch.device) -> str:
    """The precision to run at: ``'fp32'``, ``'bf16'`` or ``'fp16'``.

    ``'auto'`` is fp16 on CUDA, bf16 on CPUs with AMX or AVX512-BF16, fp32 otherwise.
    fp16 is CUDA only; bf16 on CUDA needs a GPU that supports it.
    """
    name = str(precision).strip().lower()
    if name not in PRECISIONS:
        raise InputError(
            f'unknown precision {precision!r}: expected one of {", ".join(PRECISIONS)}'
        )
    if name == 'auto':
        if device.type == 'cuda':
            return 'fp16'
        return 'bf16' if device.type == 'cpu' and cpu_has_fast_bf16() else 'fp32'
    if name == 'fp16' and device.type != 'cuda':
        raise DeviceError(f'fp16 needs a CUDA device (device is {device}); use bf16 or fp32')
    if name == 'bf16' and device.type == 'cuda' and not torch.cuda.is_bf16_supported():
        raise DeviceError(f'bf16 is not supported by {device}; use fp16 or fp32')
    return name


def _check_max_disparity(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise InputError(f'max_disparity_px must be a positive integer: got {value!r}')
    return int(value)


def _check_input_scale(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise InputError(f'input_scale must be a number in (0, {MAX_INPUT_SCALE:g}]: '
                         f'got {value!r}')
    scale = float(value)
    if not 0.0 < scale <= MAX_INPUT_SCALE:
        raise InputError(f'input_scale must be in (0, {MAX_INPUT_SCALE:g}]: got {value!r}')
    return scale


_DTYPES = (np.uint8, np.uint16, np.float32, np.float64)


def _check_image(name: str, image: Any) -> npt.NDArray[Any]:
    """Validate one view on its own; return it as an ndarray."""
    if not isinstance(image, np.ndarray):
        raise InputError(f'{name} image: expected a numpy.ndarray, got {type(image).__name__}')
    array: npt.NDArray[Any] = image
    if not array.dtype.isnative:  # e.g. big-endian 16-bit data
        array = array.astype(array.dtype.newbyteorder('='))
    if array.dtype not in _DTYPES:
        raise InputError(
            f'{name} image: expected dtype uint8, uint16, float32 or float64, got {array.dtype}'
        )
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] not in (1, 3)):
        raise InputError(
            f'{name} image: expected shape H x W, H x W x 1 or H x W x 3, got {array.shape}'
        )
    if array.size == 0:
        raise InputError(f'{name} image: expected a non-empty image, got shape {array.shape}')
    height, width = array.shape[:2]
    if height < MIN_IMAGE_PX or width < MIN_IMAGE_PX:
        raise InputError(
            f'{name} image: expected at least {MIN_IMAGE_PX} x {MIN_IMAGE_PX} pixels, '
            f'got {height} x {width}'
        )
    if array.dtype.kind == 'f':
        if not np.isfinite(array).all():
            raise InputError(f'{name} image: expected finite values, got NaN or infinity')
        low, high = float(array.min()), float(array.max())
        if low < 0.0 or high > 1.0:
            raise InputError(
                f'{name} image: expected float intensities in [0, 1], got [{low:g}, {high:g}]'
            )
    return array


def _check_pair(left: Any, right: Any) -> tuple[npt.NDArray[Any], npt.NDArray[Any]]:
    left = _check_image('left', left)
    right = _check_image('right', right)
    if left.shape != right.shape:
        raise InputError(
            f'left and right images must have the same shape: got {left.shape} and {right.shape}'
        )
    if left.dtype != right.dtype:
        raise InputError(
            f'left and right images must have the same dtype: got {left.dtype} and {right.dtype}'
        )
    return left, right


def scaled_size(height: int, width: int, input_scale: float) -> tuple[int, int]:
    """The size the network runs at for ``input_scale``; InputError below 32 px."""
    if input_scale == 1.0:
        return height, width
    size = (max(1, round(height * input_scale)), max(1, round(width * input_scale)))
    if min(size) < MIN_IMAGE_PX:
        raise InputError(
            f'input_scale {input_scale:g} turns {height} x {width} into {size[0]} x {size[1]}, '
            f'below the {MIN_IMAGE_PX} x {MIN_IMAGE_PX} minimum'
        )
    return size


def _resized(image: Tensor, size: tuple[int, int]) -> Tensor:
    """A normalised ``1 x 3 x H x W`` image at ``size``: bilinear with antialiasing when it
    shrinks, bicubic when it grows (sharper texture to match: Motorcycle at ``input_scale`` 2,
    network alone, bad-2 9.20 % bilinear, 8.95 % bicubic)."""
    if size[0] <= image.shape[-2] and size[1] <= image.shape[-1]:
        return F.interpolate(image, size=size, mode='bilinear', align_corners=False,
                             antialias=True)
    return F.interpolate(image, size=size, mode='bicubic', align_corners=False)


class StereoMatcher:
    """A network on a device, ready to match rectified stereo pairs given as NumPy arrays.

    Args:
        variant: ``'acvnet_fast'`` or ``'acvnet'``.
        weights: weights file (``.safetensors`` or an official checkpoint); ``None`` uses the
            shipped default weights of the variant (:class:`WeightsError` when none are).
        device: ``'auto'``, ``'cpu'``, ``'cuda'`` or ``'cuda:N'``.
        precision: ``'auto'``, ``'fp32'``, ``'bf16'`` or ``'fp16'`` (autocast for PyTorch;
            OpenVINO computes in fp32 or bf16, ONNX Runtime in fp32); ``'auto'`` with a runtime
            backend named is the device's ``auto`` where that runtime computes in it, else
            fp32.
        max_disparity_px: default max disparity in input pixels; each call may override it.
        input_scale: default factor in (0, :data:`MAX_INPUT_SCALE`] to resize the images by
            before the network: below 1 faster, above 1 finer disparities for small ones.
        threads: CPU threads for PyTorch (process wide); ``None`` leaves the setting alone.
        model: an already built network to use instead of building ``variant`` (its
            ``variant`` attribute wins); ``weights``, if given, are loaded into it strictly.
        optimize: run an inference copy of the network made by
            :func:`~acv_core.inference.rewrites.optimize_for_inference` (``True``: the default
            rewrites; an :class:`~acv_core.inference.rewrites.InferenceOptions` chooses them;
            ``False`` runs ``model`` itself). The copy is made here: weights changed in
            ``model`` later do not reach it. Applies to the ``torch`` backend.
        sgbm_fusion: apply the SGBM fusion the weights hold (:mod:`acv_core.inference.fusion`).
        backend: where the network's forward runs (:mod:`acv_core.inference.backends`):
            ``'torch'``, ``'onnxruntime'``, ``'openvino'``, ``'onnxruntime-int8'``,
            ``'openvino-int8'`` or ``'auto'``; everything around
            the forward (normalisation, ``input_scale``, padding, the disparity range, the
            confidence, the fusion) is the same code for each. The runtimes export the
            network (the int8 ones quantise it too) on first use of a disparity range, for
            every image size, and cache the export in ``cache_dir`` (default
            :func:`acv_core.inference.backends.cache_dir`); ``auto`` with ``precision``
            ``auto`` runs int8 on x86 CPUs with AVX2 or int8 dot products (the module's
            docstring).
    """

    def __init__(
        self,
        variant: str = 'acvnet_fast',
        *,
        weights: str | os.PathLike[str] | None = None,
        device: str | torch.device = 'auto',
        precision: str = 'auto',
        max_disparity_px: int = 192,
        input_scale: float = 1.0,
        threads: int | None = None,
        model: nn.Module | None = None,
        optimize: bool | InferenceOptions = True,
        sgbm_fusion: bool = True,
        backend: str = 'torch',
        cache_dir: str | os.PathLike[str] | None = None,
    ) -> None:
        if threads is not None:
            if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
                raise InputError(f'threads must be a positive integer: got {threads!r}')
            torch.set_num_threads(threads)
        self._device = resolve_device(device)
        self._precision = resolve_precision(precision, self._device)
        automatic = str(precision).strip().lower() == 'auto'
        named = str(backend).strip().lower()
        if automatic and named in RUNTIME_BACKENDS:
            self._precision = _runtime_precision(named, self._precision)
        self._max_disparity_px = _check_max_disparity(max_disparity_px)
        self._input_scale = _check_input_scale(input_scale)
        #: The backend the network's forward runs in (``auto`` resolved).
        self.backend: str = resolve_backend(backend, self._device, self._precision,
                                            automatic_precision=automatic)
        if automatic and self.backend in RUNTIME_BACKENDS:  # auto's pick: int8 takes fp32
            self._precision = _runtime_precision(self.backend, self._precision)
        metadata: WeightsMetadata | None = None
        given = model
        if model is None:
            model, metadata = load_model(variant, weights, max_disparity_px=max_disparity_px)
        else:
            variant = str(getattr(model, 'variant', variant))
            if weights is not None:
                state, metadata = load_weights(weights, variant=variant)
                load_state_dict_strict(model, state, source=str(weights))
        self.variant: str = variant
        self.metadata: WeightsMetadata | None = metadata
        #: The fitted choice between the network's and SGBM's disparity the weights hold
        #: (:mod:`acv_core.inference.fusion`), or None: without one, or with ``sgbm_fusion=False``.
        self.fusion: SgbmFusion | None = (
            SgbmFusion.from_metadata(metadata.extra, source=str(weights or 'the weights'))
            if sgbm_fusion and metadata is not None else None)
        self.trained_ranges: tuple[int, ...] = _trained_ranges(
            variant, metadata, given if weights is None else None)
        self.model: nn.Module = model.to(self._device).eval()
        self._runtime: RuntimeForward | None = None
        if self.backend != 'torch':
            self._runtime = RuntimeForward(self.model, self.backend, threads=threads,
                                           folder=cache_dir, precision=self._precision)
            self._network: nn.Module = self.model
        elif optimize is False:
            self._network = self.model
        else:
            options = optimize if isinstance(optimize, InferenceOptions) else None
            self._network = optimize_for_inference(self.model, options)
        # Constants live on the device once; the per-frame path allocates only image tensors.
        self._mean = torch.tensor(IMAGENET_MEAN, device=self._device).view(1, 3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD, device=self._device).view(1, 3, 1, 1)
        self._autocast_dtype = _AUTOCAST_DTYPES.get(self._precision)

    # -- configuration ----------------------------------------------------------------------

    @property
    def device(self) -> torch.device:
        return self._device

    @property
    def precision(self) -> str:
        return self._precision

    @property
    def max_disparity_px(self) -> int:
        """Default max disparity (input pixels); may be changed between frames."""
        return self._max_disparity_px

    @max_disparity_px.setter
    def max_disparity_px(self, value: int) -> None:
        self._max_disparity_px = _check_max_disparity(value)

    @property
    def input_scale(self) -> float:
        """Default input scale in (0, :data:`MAX_INPUT_SCALE`]; may be changed between
        frames."""
        return self._input_scale

    @input_scale.setter
    def input_scale(self, value: float) -> None:
        self._input_scale = _check_input_scale(value)

    def network_disparity_px(self, max_disparity_px: int) -> int:
        """The maximum disparity the network runs at for a requested one (both in the
        network's pixels): the smallest of :attr:`trained_ranges` that covers the request,
        else the request itself (which the network rounds up to its step).

        A network run over a narrower range than it was trained at loses the top of that
        range: its 3D convolutions see the range's end, and weights trained at 192 px on
        scenes up to 160 px learnt that the last 32 px never hold the truth (at 64 px, the
        shipped weights put every Motorcycle pixel above 48 px about 16 px too near). The
        wider run costs little (the 1/8-resolution volume; 64 -> 192 px: ~8 % on a CPU), and
        pixels beyond the request are still marked invalid.
        """
        covering = [r for r in self.trained_ranges if r >= max_disparity_px]
        return min(covering) if covering else max_disparity_px

    def beyond_trained_range(self, max_disparity_px: int,
                             input_scale: float | None = None) -> str | None:
        """Why a request runs the network beyond the widest of :attr:`trained_ranges`, or
        None where it does not: ``max_disparity_px`` input pixels at ``input_scale`` (default:
        :attr:`input_scale`) are that many times as many of the network's, and above its
        widest trained range the network extrapolates."""
        scale = self._input_scale if input_scale is None else _check_input_scale(input_scale)
        widest = max(self.trained_ranges, default=0)
        needed = self.network_range(max_disparity_px, scale)
        if not widest or needed <= widest:
            return None
        return (f'max_disparity {max_disparity_px:g} px at input_scale {scale:g} runs the '
                f'network over {needed} px, beyond the {widest} px its weights were trained '
                f'over: disparities above {widest / scale:g} px are extrapolated')

    def network_range(self, max_disparity_px: int, width_ratio: float = 1.0) -> int:
        """The range the network runs at (its pixels) for a request in input pixels, the
        image's width scaled by ``width_ratio`` (1.0: not resized; else the network's width
        over the input's, :func:`scaled_size`)."""
        scaled = (max(1, math.ceil(max_disparity_px * width_ratio)) if width_ratio != 1.0
                  else max_disparity_px)
        return self.network_disparity_px(scaled)

    def prepare(self, *, max_disparity_px: int | None = None,
                input_scale: float | None = None) -> float | None:
        """Make the runtime backend's cached export for a maximum disparity and input scale
        (default: the matcher's) now, so that the first pair only loads it (the int8
        backends' first start otherwise waits about 25 s in its first pair): the seconds that
        took, 0.0 where it was cached; None for the ``torch`` backend, which exports nothing.
        The range is the one :meth:`match` runs for an image whose width scales exactly by
        ``input_scale``."""
        if self._runtime is None:
            return None
        max_disp = (self._max_disparity_px if max_disparity_px is None
                    else _check_max_disparity(max_disparity_px))
        scale = self._input_scale if input_scale is None else _check_input_scale(input_scale)
        return self._runtime.prepare(
            round_max_disparity(self.variant, self.network_range(max_disp, scale)))

    def backend_details(self) -> dict[str, Any]:
        """Where the network's forward runs, for reports: the backend and precision, and for
        a runtime backend its version, export cache and the precision each loaded session
        computes in (``inference_precision``: ``['f32']`` for ONNX Runtime and OpenVINO)."""
        details: dict[str, Any] = {'backend': self.backend, 'precision': self._precision}
        if self._runtime is not None:
            details.update(self._runtime.describe())
        return details

    def __repr__(self) -> str:
        return (
            f'StereoMatcher(variant={self.variant!r}, device={str(self._device)!r}, '
            f'precision={self._precision!r}, max_disparity_px={self._max_disparity_px}, '
            f'input_scale={self._input_scale:g}, backend={self.backend!r})'
        )

    # -- per frame --------------------------------------------------------------------------

    def _to_tensor(self, image: npt.NDArray[Any], color_order: str) -> Tensor:
        """(1, 3, H, W) float32 on the device, normalised like the official code."""
        if not (image.flags.c_contiguous and image.flags.writeable):
            # A reversed-channel view, or a read-only buffer (e.g. a message's bytes), which
            # torch.from_numpy would warn about on every frame.
            image = np.array(image, order='C', copy=True)
        # Move the compact integer image, convert on the device.
        pixels = torch.from_numpy(image).to(self._device, non_blocking=True)
        if pixels.ndim == 3 and pixels.shape[2] == 1:
            pixels = pixels[:, :, 0]
        if pixels.ndim == 2:
            batch = pixels.unsqueeze(0).unsqueeze(0).expand(1, 3, -1, -1)
        else:
            batch = pixels.permute(2, 0, 1).unsqueeze(0)
        x = batch.to(dtype=torch.float32, memory_format=torch.contiguous_format, copy=True)
        if color_order == 'bgr' and pixels.ndim == 3:
            x = x.flip(1)  # on float32: flip has no kernels for every integer type and device
        if image.dtype == np.uint8:
            x.div_(_UINT8_MAX)
        elif image.dtype == np.uint16:
            x.div_(_UINT16_MAX)
        return x.sub_(self._mean).div_(self._std)

    def _autocast(self) -> AbstractContextManager[Any]:
        if self._autocast_dtype is None:
            return nullcontext()
        return torch.autocast(device_type=self._device.type, dtype=self._autocast_dtype)

    def match(
        self,
        left: npt.NDArray[Any],
        right: npt.NDArray[Any],
        *,
        color_order: str = 'rgb',
        max_disparity_px: int | None = None,
        input_scale: float | None = None,
    ) -> StereoResult:
        """Disparity of the left view for one rectified pair (see the module docstring)."""
        start = time.perf_counter()
        if color_order not in COLOR_ORDERS:
            raise InputError(f"color_order must be 'rgb' or 'bgr': got {color_order!r}")
        max_disp = (
            self._max_disparity_px
            if max_disparity_px is None
            else _check_max_disparity(max_disparity_px)
        )
        scale = self._input_scale if input_scale is None else _check_input_scale(input_scale)
        left, right = _check_pair(left, right)
        height, width = left.shape[:2]
        run_height, run_width = scaled_size(height, width, scale)
        resized = (run_height, run_width) != (height, width)
        # Disparity is horizontal: its scale is the ratio of widths actually used.
        width_ratio = run_width / width if resized else 1.0

        with torch.inference_mode():
            with record_function('preprocess'):
                left_t = self._to_tensor(left, color_order)
                right_t = self._to_tensor(right, color_order)
                if resized:
                    left_t = _resized(left_t, (run_height, run_width))
                    right_t = _resized(right_t, (run_height, run_width))
            network_disp = self.network_range(max_disp, width_ratio)
            if self._runtime is not None:
                with record_function('network'):
                    out = self._runtime(left_t, right_t, max_disparity_px=network_disp)
            else:
                with self._autocast():
                    out = run_network(self._network, left_t, right_t,
                                      max_disparity_px=network_disp)
            with record_function('postprocess'):
                disparity = out.disparity.float()
                confidence = out.confidence.float()
                valid = out.valid
                if resized:
                    size = (height, width)
                    disparity = (
                        F.interpolate(
                            disparity.unsqueeze(1), size=size, mode='bilinear', align_corners=False
                        ).squeeze(1)
                        / width_ratio
                    )
                    confidence = F.interpolate(
                        confidence.unsqueeze(1), size=size, mode='bilinear', align_corners=False
                    ).squeeze(1)
                    valid = F.interpolate(valid.unsqueeze(1).float(), size=size, mode='nearest')
                    valid = valid.squeeze(1) > 0.5
                valid = valid & torch.isfinite(disparity) & (disparity <= max_disp)
                disparity_np = disparity[0].cpu().numpy()
                confidence_np = confidence[0].clamp(0.0, 1.0).cpu().numpy()
                valid_np = valid[0].cpu().numpy()
        sgbm_pixels = 0
        if self.fusion is not None:
            with record_function('sgbm_fusion'):
                disparity_np, confidence_np, taken = self.fusion.fuse(
                    left, right, disparity_np, confidence_np, max_disparity_px=max_disp)
                sgbm_pixels = int(np.count_nonzero(taken & valid_np))
        return StereoResult(
            disparity=disparity_np,
            confidence=confidence_np,
            valid=valid_np,
            max_disparity_px=float(max_disp),
            network_max_disparity_px=(
                round_max_disparity(self.variant, network_disp) / width_ratio
            ),
            inference_ms=(time.perf_counter() - start) * 1000.0,
            sgbm_pixels=sgbm_pixels,
        )
