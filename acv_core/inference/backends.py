"""Where the network's forward runs: PyTorch, ONNX Runtime or OpenVINO, on the CPU.

:class:`~acv_core.inference.session.StereoMatcher` normalises, scales, pads, crops, marks
invalid pixels and fuses with SGBM the same way whatever the backend; a backend replaces
only ``model(left, right, max_disparity_px=...)`` inside
:func:`acv_core.nets.builder.run_network` (:class:`RuntimeForward` pads and crops as it does).

- ``torch``: the (rewritten) PyTorch network, any device and precision;
- ``onnxruntime``: the network exported to ONNX (:mod:`acv_core.inference.export`), run by
  ONNX Runtime's CPU execution provider, fp32;
- ``openvino``: the network as OpenVINO IR, run by OpenVINO's CPU plugin in fp32 (inference
  precision hint ``f32``) or, asked for bf16, with its convolutions in bf16 and the arithmetic
  that prepares their inputs (warps, correlations, cost volumes) kept in f32
  (:func:`stage_inputs`);
- ``onnxruntime-int8``: the dynamic-size ONNX export quantised to int8
  (:mod:`acv_core.inference.quantize`: calibrated on synthetic scenes), run by ONNX Runtime:
  faster on an AVX2 CPU, less accurate (docs/performance.md#int8), never picked by ``auto``;
- ``openvino-int8``: the same int8 file (quantised by ONNX Runtime's tools, so both packages
  are needed) run by OpenVINO's CPU plugin, whose int8 convolutions are faster (1.9x its f32
  forward at 384x1248 on 2 Zen 4 cores) and closer to fp32;
- ``auto``: the fastest measured whose accuracy holds (``acv-stereo bench --backend all``;
  docs/performance.md): with ``precision`` ``auto`` on an x86 CPU with AVX2 or int8 dot
  products (:func:`cpu_has_fast_int8`), ``openvino-int8`` where installed (within 0.04 px
  EPE and 0.2 points of bad-3 of fp32 on the validation sets with VNNI and with AVX2 alone;
  the fastest backend on 2 Zen 4 cores, level with or faster than OpenVINO f32 on an AVX2-only
  EPYC); otherwise in fp32 :data:`AUTO_ORDER`
  (on a 2-core AVX2 EPYC), that is installed; PyTorch on a GPU or in another precision (in
  bf16 OpenVINO and PyTorch were level on the Zen 4 EPYC, and PyTorch's first frame waits
  for no export).

Exports are made on first use and cached (:func:`cache_dir`): one file per weights
(:func:`acv_core.inference.export.state_fingerprint`), disparity range, format and versions
of the runtime, PyTorch and this package (:func:`cache_path`), so a second start only loads
them. ONNX Runtime and OpenVINO run a dynamic-size export (seconds to make, traced at
:data:`~acv_core.inference.export.DYNAMIC_TRACE_SIZE`), fixed to each padded size as it is
loaded (:class:`_Session`: free-dimension overrides, ``reshape``), so a new image size or
``input_scale`` costs a session, not an export; the int8 form is that export quantised once
(calibrated at :data:`~acv_core.inference.quantize.DYNAMIC_CALIBRATION_SIZE`) and loaded the
same way. Nothing is downloaded. Files of older versions stay until removed:
:func:`cache_files` tells which this installation still reads, :func:`prune_cache` (``acv-stereo
cache --prune``) removes the others.
"""

from __future__ import annotations

import importlib.util
import os
import re
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor, nn

from acv_core import __version__
from acv_core.errors import InputError
from acv_core.inference.export import (
    DYNAMIC_TRACE_SIZE,
    GRAPH_REVISION,
    INPUT_NAMES,
    SIZE_DIMENSIONS,
    export_onnx,
    onnx_to_openvino,
    openvino_core,
    state_fingerprint,
)
from acv_core.nets.base import StereoNetwork
from acv_core.nets.builder import VARIANTS, StereoOutput, pad_to_stride, round_max_disparity

__all__ = [
    'AUTO_ORDER',
    'BACKENDS',
    'CACHE_ENV',
    'INT8_BACKENDS',
    'INT8_CPU_FLAGS',
    'RUNTIME_BACKENDS',
    'RUNTIME_PRECISIONS',
    'CacheFile',
    'RuntimeForward',
    'available_backends',
    'backend_version',
    'cache_dir',
    'cache_files',
    'cache_path',
    'cpu_flags',
    'cpu_has_fast_int8',
    'cpuinfo_field',
    'prune_cache',
    'resolve_backend',
    'stage_inputs',
]

BACKENDS = ('torch', 'onnxruntime', 'openvino', 'onnxruntime-int8', 'openvino-int8', 'auto')
RUNTIME_BACKENDS = ('onnxruntime', 'openvino', 'onnxruntime-int8', 'openvino-int8')
#: The backends that run the int8 form (one dynamic-size file, shared by both).
INT8_BACKENDS = ('onnxruntime-int8', 'openvino-int8')
#: What ``auto`` picks on a CPU in fp32, first installed wins: the order of the measured
#: latencies at 384x1248 and 256x512 on 2 AVX2 cores (docs/performance.md).
AUTO_ORDER = ('openvino', 'onnxruntime', 'torch')
#: The precisions each runtime backend computes in (``torch``: every one).
RUNTIME_PRECISIONS = {'onnxruntime': ('fp32',), 'openvino': ('fp32', 'bf16'),
                      'onnxruntime-int8': ('fp32',), 'openvino-int8': ('fp32',)}
#: CPU flags where ``auto`` runs int8 (docs/performance.md#int8): int8 dot products (VNNI,
#: AMX; OpenVINO's int8 forward took 0.48x its f32 time on 2 Zen 4 cores) or AVX2 without them
#: (the whole match 0.92x OpenVINO f32's over interleaved passes on a 2-core AVX2-only EPYC,
#: never slower; the same accuracy: the int8 form's 7-bit ranges cannot saturate AVX2's
#: 16-bit sums).
INT8_CPU_FLAGS = frozenset({'avx512_vnni', 'avx_vnni', 'amx_int8', 'avx2'})
#: Overrides the export cache folder.
CACHE_ENV = 'ACV_ROS_CACHE_DIR'
_CPUINFO = Path('/proc/cpuinfo')
#: The packages each runtime backend needs, the one that runs it first.
_MODULES = {'onnxruntime': ('onnxruntime',), 'openvino': ('openvino',),
            'onnxruntime-int8': ('onnxruntime',), 'openvino-int8': ('openvino', 'onnxruntime')}
_SUFFIX = {'onnxruntime': '.onnx', 'openvino': '.xml', 'onnxruntime-int8': '.onnx',
           'openvino-int8': '.onnx'}


def available_backends() -> tuple[str, ...]:
    """The backends whose runtime is installed (``torch`` always)."""
    return ('torch', *(name for name in RUNTIME_BACKENDS
                       if all(importlib.util.find_spec(m) is not None for m in _MODULES[name])))


def cpuinfo_field(name: str, cpuinfo: Path = _CPUINFO) -> str | None:
    """The first ``name : value`` of ``/proc/cpuinfo``; None where the file cannot be read or
    has no such field."""
    try:
        text = cpuinfo.read_text(encoding='ascii', errors='replace')
    except OSError:
        return None
    found = re.search(rf'^{re.escape(name)}\s*:\s*(.*)$', text, re.MULTILINE)
    return found.group(1).strip() if found else None


def cpu_flags(cpuinfo: Path = _CPUINFO) -> frozenset[str] | None:
    """The CPU's feature flags (``/proc/cpuinfo``'s ``flags``, on Arm ``Features``); None
    where the file cannot be read or has neither."""
    for name in ('flags', 'Features'):
        value = cpuinfo_field(name, cpuinfo)
        if value is not None:
            return frozenset(value.split())
    return None


def cpu_has_fast_int8(cpuinfo: Path = _CPUINFO) -> bool:
    """Whether OpenVINO's int8 forward was measured faster than its f32 one on CPUs like this
    (one of :data:`INT8_CPU_FLAGS`: x86 with AVX2 or int8 dot products); False where its flags
    cannot be read (Arm among them: unmeasured)."""
    return bool(INT8_CPU_FLAGS & (cpu_flags(cpuinfo) or frozenset()))


def resolve_backend(backend: str, device: torch.device, precision: str, *,
                    automatic_precision: bool = False) -> str:
    """The backend to run: ``backend`` checked against the device and precision, or what
    ``auto`` picks (module docstring; ``automatic_precision``: ``precision`` is what
    ``auto`` resolved to, so int8 may be chosen). InputError for an unknown name, a runtime
    that is not installed, a non-CPU device or a precision the runtime does not compute in
    (:data:`RUNTIME_PRECISIONS`)."""
    name = str(backend).strip().lower()
    if name not in BACKENDS:
        raise InputError(f'unknown backend {backend!r}: expected one of {", ".join(BACKENDS)}')
    if name == 'auto':
        if device.type != 'cpu':
            return 'torch'
        installed = available_backends()
        if (automatic_precision and 'openvino-int8' in installed
                and cpu_has_fast_int8()):
            return 'openvino-int8'
        if precision != 'fp32':
            return 'torch'
        return next(b for b in AUTO_ORDER if b in installed)
    if name == 'torch':
        return name
    if name not in available_backends():
        raise InputError(f'backend {name!r} needs the {" and ".join(_MODULES[name])} '
                         'packages (pip install acv_ros[runtimes])')
    if device.type != 'cpu':
        raise InputError(f'backend {name!r} runs on the CPU here (device is {device}); '
                         "use backend 'torch' on a GPU (docs/performance.md#gpus)")
    _check_precision(name, precision)
    return name


def _check_precision(backend: str, precision: str) -> None:
    if precision not in RUNTIME_PRECISIONS[backend]:
        raise InputError(f'backend {backend!r} computes in '
                         f'{" or ".join(RUNTIME_PRECISIONS[backend])} only (precision '
                         f'{precision!r} asked for)')


def backend_version(backend: str) -> str:
    """Version of the package that runs a runtime backend."""
    module = __import__(_MODULES[backend][0])
    return str(getattr(module, '__version__', 'unknown')).split('-')[0]


def cache_dir() -> Path:
    """The export cache: ``$ACV_ROS_CACHE_DIR``, else ``$XDG_CACHE_HOME/acv_stereo``, else
    ``~/.cache/acv_stereo``."""
    override = os.environ.get(CACHE_ENV)
    if override:
        return Path(override)
    base = os.environ.get('XDG_CACHE_HOME') or str(Path.home() / '.cache')
    return Path(base) / 'acv_stereo'


def cache_path(folder: Path, variant: str, fingerprint: str,
               shape: tuple[int | None, int | None, int], backend: str) -> Path:
    """The cached export of one weights, size (None, None: a dynamic-size export), range
    and backend, the versions it depends on in its name (a new PyTorch or package version or
    :data:`~acv_core.inference.export.GRAPH_REVISION` exports afresh, a new OpenVINO converts
    afresh): ``<variant>-<weights>-<H>x<W>-d<range>-torch<v>-acv<v>-g<revision>.onnx``
    (``dynamic`` for ``<H>x<W>``), which ONNX Runtime runs and OpenVINO converts, that name with
    ``-openvino<v>.xml``, and with ``-<recipe>-onnxruntime<v>.onnx`` for the int8 form (the
    quantiser's version: both int8 backends run that one file; ``<H>x<W>``: the size of a
    fixed-size int8 export, ``acv-stereo export --height --width``)."""
    height, width, max_disparity_px = shape
    size = 'dynamic' if height is None or width is None else f'{height}x{width}'
    name = (f'{variant}-{fingerprint[:16]}-{size}-d{max_disparity_px}-'
            f'torch{torch.__version__.split("+")[0]}-acv{__version__}-g{GRAPH_REVISION}')
    if backend == 'openvino':
        name += f'-openvino{backend_version(backend)}'
    elif backend in INT8_BACKENDS:
        from acv_core.inference.quantize import QUANTIZATION_RECIPE

        name += f'-{QUANTIZATION_RECIPE}-onnxruntime{backend_version("onnxruntime")}'
    return folder / f'{name}{_SUFFIX[backend]}'


class CacheFile(NamedTuple):
    """One file of the export cache that this package wrote."""

    path: Path
    size_bytes: int
    #: Whether this installation still reads it: a name :func:`cache_path` gives now (for
    #: any weights and range). Files of an older graph revision, int8 recipe or PyTorch,
    #: package, OpenVINO or ONNX Runtime version, and fixed-size exports (which the backends
    #: no longer make), are never read again.
    current: bool


#: The names of the files :func:`cache_path` writes, whatever the versions.
_CACHE_NAME = re.compile(rf'(?:{"|".join(VARIANTS)})-[0-9a-f]{{16}}-.+\.(?:onnx|xml|bin)')


def _version_pattern(backend: str) -> str:
    """The runtime's version as a pattern; any version where it is not installed (its
    files cannot be judged, so they count as current)."""
    if importlib.util.find_spec(_MODULES[backend][0]) is None:
        return r'[^-]+'
    return re.escape(backend_version(backend))


def _current_cache_name() -> re.Pattern[str]:
    from acv_core.inference.quantize import QUANTIZATION_RECIPE

    stem = (rf'(?:{"|".join(VARIANTS)})-[0-9a-f]{{16}}-dynamic-d\d+-'
            rf'torch{re.escape(torch.__version__.split("+")[0])}-acv{re.escape(__version__)}'
            rf'-g{GRAPH_REVISION}')
    endings = (r'\.onnx', rf'-openvino{_version_pattern("openvino")}\.(?:xml|bin)',
               rf'-{re.escape(QUANTIZATION_RECIPE)}-onnxruntime'
               rf'{_version_pattern("onnxruntime")}\.onnx')
    return re.compile(rf'{stem}(?:{"|".join(endings)})')


def cache_files(folder: Path | None = None) -> list[CacheFile]:
    """The files of the export cache (default :func:`cache_dir`) named as this package names
    them, by name; other files are not listed (and never removed)."""
    folder = cache_dir() if folder is None else Path(folder)
    if not folder.is_dir():
        return []
    current = _current_cache_name()
    found = []
    for path in sorted(folder.iterdir()):
        if path.is_file() and _CACHE_NAME.fullmatch(path.name):
            found.append(CacheFile(path, path.stat().st_size,
                                   current.fullmatch(path.name) is not None))
    return found


def prune_cache(folder: Path | None = None) -> list[CacheFile]:
    """Remove the export cache's files that this installation never reads again
    (:attr:`CacheFile.current` false); return them. A file another process removed first
    is skipped."""
    removed = []
    for entry in cache_files(folder):
        if not entry.current:
            try:
                entry.path.unlink()
            except FileNotFoundError:
                continue
            removed.append(entry)
    return removed


def _precision_name(value: Any) -> str:
    """OpenVINO's element type (``<Type: 'float32'>``) or its name as the short name
    (``f32``, ``bf16``, ``f16``)."""
    text = str(getattr(value, 'get_type_name', lambda: value)()).lower()
    return {'float32': 'f32', 'bfloat16': 'bf16', 'float16': 'f16'}.get(text, text)


#: OpenVINO's convolution operations (what its CPU plugin runs in bf16 first).
_OV_CONVOLUTIONS = frozenset({'Convolution', 'GroupConvolution', 'ConvolutionBackpropData',
                              'GroupConvolutionBackpropData'})
#: Operations that pass a convolution's output on as the next one's input (activations, the
#: folded BatchNorms' scale and shift, residual additions).
_OV_PASS_ON = frozenset({'Relu', 'PRelu', 'Clamp', 'Maximum', 'Add', 'Multiply'})


def stage_inputs(model: Any) -> list[Any]:
    """The outputs that feed an OpenVINO model's convolutions and do not come from another
    convolution (through activations, scales, shifts and residual sums): the inputs of the
    stages, made by arithmetic rather than learnt layers (the two views, the cost volumes,
    the full-resolution refinement's warped views, costs and correlations).

    With bf16 inference precision the CPU plugin computes in f32 only the tail of the graph
    that reaches a result without a convolution; everything between convolutions, such as
    the warp coordinates (up to the image width, in steps of 8 px at 1,248 in bf16) and the
    correlations' window variances, goes to bf16. Made results too, these stay f32: on a
    textured 256x512 pair the disparity differs from f32 by 0.008 px on average instead of
    0.097 px (docs/performance.md#precision), at no measured cost in time."""
    from_convolution: dict[int, bool] = {}

    def made_by_convolution(node: Any) -> bool:
        key = id(node)
        if key not in from_convolution:
            kind = node.get_type_name()
            if kind in _OV_CONVOLUTIONS:
                from_convolution[key] = True
            elif kind in _OV_PASS_ON:
                sources = [v.get_node() for v in node.input_values()
                           if v.get_node().get_type_name() != 'Constant']
                from_convolution[key] = bool(sources) and all(
                    made_by_convolution(n) for n in sources)
            else:
                from_convolution[key] = False
        return from_convolution[key]

    found: dict[tuple[str, int], Any] = {}
    for op in model.get_ordered_ops():
        if op.get_type_name() in _OV_CONVOLUTIONS:
            source = op.input_value(0)
            if not made_by_convolution(source.get_node()):
                found.setdefault((source.get_node().get_friendly_name(), source.get_index()),
                                 source)
    return list(found.values())


class _Session:
    """One loaded export: ``run(left, right) -> (disparity, confidence)`` NumPy arrays; a
    dynamic-size export is fixed to ``size`` (padded H, W) as it loads; ``precision``
    ``bf16`` (OpenVINO only) compiles its convolutions in bf16 (:func:`stage_inputs`)."""

    def __init__(self, backend: str, path: Path, threads: int,
                 size: tuple[int, int] | None = None, precision: str = 'fp32') -> None:
        self.backend = backend
        #: The precision the runtime computes in: ``f32`` (OpenVINO as compiled; fp32 ONNX
        #: Runtime), ``bf16`` (OpenVINO's convolutions, when asked for and the CPU has it),
        #: ``int8`` (the quantised form's convolutions and matrix products).
        self.inference_precision = 'int8' if backend in INT8_BACKENDS else 'f32'
        self._run: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
        if backend in ('onnxruntime', 'onnxruntime-int8'):
            import onnxruntime as ort

            options = ort.SessionOptions()
            options.intra_op_num_threads = threads
            options.inter_op_num_threads = 1
            options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            # no busy-waiting threads between frames: they would take the CPU from SGBM,
            # the fusion and whatever else runs on it
            options.add_session_config_entry('session.intra_op.allow_spinning', '0')
            for name, value in zip(SIZE_DIMENSIONS, size or (), strict=False):
                options.add_free_dimension_override_by_name(name, value)
            session = ort.InferenceSession(str(path), options,
                                           providers=['CPUExecutionProvider'])

            def run_ort(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
                disparity, confidence = session.run(
                    None, {INPUT_NAMES[0]: left, INPUT_NAMES[1]: right})
                return disparity, confidence

            self._run = run_ort
        else:
            core = openvino_core()  # one for the process: see its docstring
            model = core.read_model(str(path))
            if size is not None and model.input(0).get_partial_shape().is_dynamic:
                model.reshape({name: [1, 3, *size] for name in INPUT_NAMES})
            if precision == 'bf16':
                # results after the two outputs keep the stages' inputs in f32; never read
                model.add_outputs(stage_inputs(model))
            # the precision explicitly: on CPUs with native bf16 the plugin's own default is
            # bf16 everywhere between convolutions, which also lowers the disparity arithmetic
            # (Motorcycle bad-3 +2.5 points; docs/performance.md#precision)
            compiled = core.compile_model(model, 'CPU', {
                'INFERENCE_NUM_THREADS': threads,
                'INFERENCE_PRECISION_HINT': 'bf16' if precision == 'bf16' else 'f32',
                'PERFORMANCE_HINT': 'LATENCY', 'NUM_STREAMS': 1})
            if backend not in INT8_BACKENDS:  # int8: the quantised convolutions, whatever
                self.inference_precision = _precision_name(  # the hint for the rest
                    compiled.get_property('INFERENCE_PRECISION_HINT'))
            request = compiled.create_infer_request()

            def run_ov(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
                request.infer({0: left, 1: right})
                return (np.array(request.get_output_tensor(0).data, copy=True),
                        np.array(request.get_output_tensor(1).data, copy=True))

            self._run = run_ov

    def run(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._run(left, right)


class RuntimeForward:
    """The network's forward by an exported model: :func:`run_network`'s contract (pad to
    the stride, run over the rounded range, crop, mark pixels above the request invalid)
    with the forward itself in ONNX Runtime or OpenVINO.

    Args:
        network: the eval-mode network as loaded (exported on first use of each disparity
            range).
        backend: one of :data:`RUNTIME_BACKENDS`.
        threads: CPU threads of the runtime; None: PyTorch's current number.
        folder: export cache (default :func:`cache_dir`).
        precision: ``fp32``, or ``bf16`` for OpenVINO (:data:`RUNTIME_PRECISIONS`); the
            export is the same, only its compilation differs.
    """

    def __init__(self, network: nn.Module, backend: str, *, threads: int | None = None,
                 folder: str | os.PathLike[str] | None = None,
                 precision: str = 'fp32') -> None:
        if not isinstance(network, StereoNetwork):
            raise InputError(f'expected an acv_core network, got {type(network).__name__}')
        if backend not in RUNTIME_BACKENDS:
            raise InputError(f'not a runtime backend: {backend!r}')
        _check_precision(backend, precision)
        self.network = network
        self.precision = precision
        self.backend = backend
        self.threads = threads
        self.folder = Path(folder) if folder is not None else cache_dir()
        self.fingerprint = state_fingerprint(network)
        self._sessions: dict[tuple[int, int, int], _Session] = {}
        self._lock = threading.Lock()
        #: Seconds each (size, range) took to export (0: loaded from the cache), for logs.
        self.export_seconds: dict[tuple[int, int, int], float] = {}

    def model_path(self, max_disparity_px: int, backend: str | None = None) -> Path:
        """The cached export for a rounded range (one dynamic-size file serves every padded
        size), of this backend or of ``backend`` (``onnxruntime``: the ONNX export the
        others are made from)."""
        return cache_path(self.folder, self.network.variant, self.fingerprint,
                          (None, None, max_disparity_px), backend or self.backend)

    def prepare(self, max_disparity_px: int) -> float:
        """Make the cached export of a rounded range now where it is not there yet (the
        ONNX export, then its OpenVINO or int8 form), without loading it: the seconds that
        took (0.0: it was there)."""
        with self._lock:
            return self._prepare(max_disparity_px)

    def _prepare(self, max_disparity_px: int) -> float:
        path = self.model_path(max_disparity_px)
        if path.exists():
            return 0.0
        start = time.perf_counter()
        onnx_file = self.model_path(max_disparity_px, 'onnxruntime')
        if not onnx_file.exists():
            export_onnx(self.network, onnx_file, height=DYNAMIC_TRACE_SIZE[0],
                        width=DYNAMIC_TRACE_SIZE[1], max_disparity_px=max_disparity_px,
                        dynamic_size=True)
        if self.backend == 'openvino':
            onnx_to_openvino(onnx_file, path)
        elif self.backend in INT8_BACKENDS:
            from acv_core.inference.quantize import quantize_int8

            quantize_int8(onnx_file, path)
        return time.perf_counter() - start

    def session(self, height: int, width: int, max_disparity_px: int) -> _Session:
        """The loaded export for a padded size and rounded range: from the cache, else
        exported now."""
        key = (height, width, max_disparity_px)
        with self._lock:
            found = self._sessions.get(key)
            if found is not None:
                return found
            self.export_seconds[key] = self._prepare(max_disparity_px)
            path = self.model_path(max_disparity_px)
            threads = self.threads if self.threads is not None else torch.get_num_threads()
            created = _Session(self.backend, path, threads, (height, width), self.precision)
            self._sessions[key] = created
            return created

    def __call__(self, left: Tensor, right: Tensor, *, max_disparity_px: int) -> StereoOutput:
        network = self.network
        assert isinstance(network, StereoNetwork)
        run_disp = round_max_disparity(network.variant, max_disparity_px)
        width = int(left.shape[-1])
        left, right, top = pad_to_stride(left, right, network.stride)
        session = self.session(int(left.shape[-2]), int(left.shape[-1]), run_disp)
        disparity_np, confidence_np = session.run(
            np.ascontiguousarray(left.detach().float().cpu().numpy()),
            np.ascontiguousarray(right.detach().float().cpu().numpy()))
        disparity = torch.from_numpy(disparity_np)[:, top:, :width].float()
        confidence = torch.from_numpy(confidence_np)[:, top:, :width].float()
        valid = torch.isfinite(disparity) & (disparity <= max_disparity_px)
        return StereoOutput(disparity=disparity, confidence=confidence, valid=valid)

    def describe(self) -> dict[str, Any]:
        """The backend, its version and the cache, for reports."""
        return {'backend': self.backend, 'version': backend_version(self.backend),
                'cache_dir': str(self.folder),
                'inference_precision': sorted({s.inference_precision
                                               for s in self._sessions.values()})}
