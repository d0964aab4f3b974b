"""``acv-stereo bench``: inference latency, per stage, against OpenCV SGBM on the same pair.

One synthetic stereo pair of the requested size (:func:`acv_core.datasets.synthetic.generate_pair`)
goes through :meth:`acv_core.inference.session.StereoMatcher.match` -- NumPy images in, NumPy
disparity out, exactly what ``stereo_node`` and ``acv-bag process`` call -- ``--warmup``
times untimed, then ``--runs`` times timed. Reported:

- ``median_ms`` / ``min_ms`` / ``max_ms`` of the whole inference (wall clock, unprofiled),
  with the network over ``network_max_disparity_px``: the requested range, or the wider one
  its weights were trained over, as every caller of the session runs it;
- ``stages``: the median time of each stage, from separate passes under
  :mod:`torch.profiler` (interleaved with the timed ones, so that both see the same machine
  load) that read the ``record_function`` ranges of the session (``preprocess``,
  ``postprocess``) and of the networks (``features``, ``cost_volumes``, ``attention``,
  ``aggregation``, ``regression``, ``full_refinement``; regression includes the upsampling to
  full resolution, and ``full_refinement`` is 0 for weights without that module) and
  ``sgbm_fusion`` (:mod:`acv_core.inference.fusion`: SGBM and the choice, 0 for weights without
  one).
  ``other`` is the rest of a profiled pass (input padding, cropping, Python);
- ``peak_mem_mb``: the process's resident-memory high-water mark (``VmHWM`` of
  ``/proc/self/status``, reset before the first inference where the kernel allows) and
  ``inference_mem_mb``, that peak minus the resident memory before the first inference;
- ``flops``: multiply-adds x 2 of the convolutions and matrix products of one frame
  (:class:`torch.utils.flop_counter.FlopCounterMode` on the network as loaded; elementwise
  work is not counted), the achieved rate, and its fraction of the CPU's nominal peak
  (threads x 2 FMA units x SIMD fp32 lanes x 2 flops x the ``cpu MHz`` of
  ``/proc/cpuinfo``; on CUDA no peak is assumed);
- ``backends``: with ``--backend all`` (the default) every installed backend
  (:mod:`acv_core.inference.backends`: torch, onnxruntime, openvino), each a whole
  :meth:`~acv_core.inference.session.StereoMatcher.match` with the same pre- and
  postprocessing and SGBM fusion, timed round by round interleaved with the others and with
  the reference, with its stages (a runtime's forward is one stage, ``network``) and its
  ratio to the reference; the top-level figures are those of the backend ``auto`` picks
  (``backend``). Exports are made during the warm-up (or found in the cache);
- ``reference``: the official Fast-ACVNet's fp32 forward (:mod:`acv_core.evaluation.reference`,
  a timing reference with random weights, eager PyTorch as its code runs) on the same pair
  at the size the network runs at, interleaved with the backends, and ``reference_rewritten``:
  the same network with this package's inference rewrites, a stricter yardstick;
  ``ratio_to_reference`` is each backend's median over the reference's;
- ``against_cpu_fp32`` (``--against-cpu``): the headline backend's output on the pair
  against PyTorch fp32 on the CPU with the same weights (the equality check of a GPU, a
  reduced precision or a runtime): mean, 99th percentile and largest absolute disparity
  difference over the pixels valid in both, the share of them more than 1 px apart and the
  share whose validity differs;
- ``sgbm_ms``: OpenCV semi-global matching (:func:`acv_core.inference.sgbm.sgbm_disparity`, the
  evaluation's settings) on the same pair with the same number of threads and runs.

The ROS pipeline around the same matcher, DDS and bag processing are timed by ``acv-bag
bench`` (:mod:`acv_ros.bag.bench`), which reuses :func:`build_setup` and :func:`run_benchmark`.

Timings depend on the machine and its load: compare numbers from one run only.
"""

from __future__ import annotations

import argparse
import copy
import math
import os
import platform
import re
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from acv_core.datasets.synthetic import SceneConfig, generate_pair
from acv_core.errors import InputError
from acv_core.evaluation.reference import ReferenceFastACVNet, reference_forward
from acv_core.inference.backends import available_backends, cpuinfo_field, resolve_backend
from acv_core.inference.rewrites import InferenceOptions, optimize_for_inference
from acv_core.inference.session import StereoMatcher, scaled_size
from acv_core.inference.weights import build_for_weights, default_weights_path, load_weights
from acv_core.nets.builder import round_max_disparity, run_network

__all__ = [
    'BENCH_SEED',
    'NETWORK_STAGES',
    'STAGES',
    'BenchSetup',
    'build_setup',
    'count_flops',
    'cpu_peak_gflops',
    'run_benchmark',
    'stage_times_ms',
    'timed_ms',
]

#: Stages in pipeline order: the session's and the networks' record_function ranges.
NETWORK_STAGES = ('features', 'cost_volumes', 'attention', 'aggregation', 'regression',
                  'full_refinement')
STAGES = ('preprocess', 'network', *NETWORK_STAGES, 'postprocess', 'sgbm_fusion')
#: Seed of the benchmark scene (a fixed, reproducible pair).
BENCH_SEED = 20_220_601
#: FMA units per core assumed for the peak (true for AVX2 / AVX-512 server cores).
FMA_UNITS_PER_CORE = 2
_SIMD_FP32_LANES = {'AVX512': 16, 'AVX2': 8}
_DEFAULT_SIMD_LANES = 4
_KIB_PER_MIB = 1024.0
#: On/off options of the command line.


_STATUS = Path('/proc/self/status')
_CLEAR_REFS = Path('/proc/self/clear_refs')
_CPUINFO = Path('/proc/cpuinfo')


def _stats(values_ms: Sequence[float]) -> dict[str, float]:
    return {
        'median_ms': statistics.median(values_ms),
        'min_ms': min(values_ms),
        'max_ms': max(values_ms),
    }


def timed_ms(fn: Callable[[], Any]) -> float:
    """Wall time of one call of ``fn``, in milliseconds."""
    start = time.perf_counter()
    fn()
    return (time.perf_counter() - start) * 1e3


def stage_times_ms(fn: Callable[[], Any]) -> dict[str, float]:
    """Run ``fn`` once under the profiler; milliseconds per stage, plus ``other`` and ``total``.

    A stage's time is the sum of its ``record_function`` ranges (ACVNet-Fast enters
    ``features`` and ``cost_volumes`` twice); ``other`` is the wall time outside all of them.
    """
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        start = time.perf_counter()
        fn()
        total_ms = (time.perf_counter() - start) * 1e3
    times = dict.fromkeys(STAGES, 0.0)
    for event in prof.events():
        if event.name in times:
            times[event.name] += event.time_range.elapsed_us() / 1e3
    times['other'] = max(0.0, total_ms - sum(times.values()))
    times['total'] = total_ms
    return times


def _warm_profiler() -> None:
    """Start and stop the profiler once: its first start takes seconds."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]):
        torch.zeros(1).add_(1)


def _status_kib(field: str) -> int | None:
    try:
        text = _STATUS.read_text(encoding='ascii')
    except OSError:
        return None
    found = re.search(rf'^{field}:\s+(\d+)\s+kB', text, re.MULTILINE)
    return int(found.group(1)) if found else None


def _reset_peak_rss() -> bool:
    """Reset VmHWM to the current resident size (Linux >= 4.0); False where refused."""
    try:
        _CLEAR_REFS.write_text('5', encoding='ascii')
    except OSError:
        return False
    return True


def count_flops(
    model: nn.Module, left: torch.Tensor, right: torch.Tensor, *, max_disparity_px: int
) -> int:
    """Convolution and matrix-product FLOPs of one :func:`run_network` call."""
    counter = FlopCounterMode(display=False)
    with torch.inference_mode(), counter:
        run_network(model, left, right, max_disparity_px=max_disparity_px)
    return int(counter.get_total_flops())


def _cpuinfo_field(name: str) -> str | None:
    """The first ``name : value`` of ``/proc/cpuinfo`` (:data:`_CPUINFO`), None without it."""
    return cpuinfo_field(name, _CPUINFO) or None


def _cpu_mhz() -> float | None:
    value = _cpuinfo_field('cpu MHz')
    try:
        return None if value is None else float(value)
    except ValueError:
        return None


def _cpu_name() -> str:
    return _cpuinfo_field('model name') or platform.processor() or platform.machine()


def cpu_peak_gflops(threads: int) -> tuple[float | None, str]:
    """Nominal fp32 peak of ``threads`` cores and the assumption it rests on."""
    capability = str(torch.backends.cpu.get_cpu_capability())
    lanes = next(
        (n for name, n in _SIMD_FP32_LANES.items() if capability.startswith(name)),
        _DEFAULT_SIMD_LANES,
    )
    mhz = _cpu_mhz()
    if mhz is None:
        return None, 'no cpu MHz in /proc/cpuinfo: peak unknown'
    datapath = ''
    if lanes > _SIMD_FP32_LANES['AVX2'] and _is_zen4():
        # Zen 4 runs AVX-512 on 256-bit units: an FMA unit does 8 fp32 lanes a cycle
        lanes, datapath = _SIMD_FP32_LANES['AVX2'], ', Zen 4: 512-bit operations on 256-bit units'
    peak = threads * FMA_UNITS_PER_CORE * lanes * 2 * mhz / 1e3
    assumption = (
        f'{threads} cores x {FMA_UNITS_PER_CORE} FMA units x {lanes} fp32 lanes ({capability}'
        f'{datapath}) x 2 flops x {mhz:.0f} MHz (/proc/cpuinfo cpu MHz, no boost assumed)'
    )
    return peak, assumption


def _is_zen4() -> bool:
    """An AMD CPU of family 25 (Zen 3 and Zen 4; only Zen 4 has AVX-512)."""
    return (_cpuinfo_field('vendor_id') == 'AuthenticAMD'
            and _cpuinfo_field('cpu family') == '25')


# --------------------------------------------------------------------------------------
# The benchmark


@dataclass
class BenchSetup:
    """What one benchmark times: the matcher and the synthetic pair it runs on."""

    matcher: StereoMatcher
    left: npt.NDArray[np.uint8]
    right: npt.NDArray[np.uint8]
    weights: str
    #: Every backend timed, by name (the headline ``matcher`` among them).
    matchers: dict[str, StereoMatcher] | None = None


def build_setup(args: argparse.Namespace) -> BenchSetup:
    """The matcher and pair that ``args`` (``acv-stereo bench``'s options) ask for."""
    if args.runs < 1 or args.warmup < 0:
        raise InputError(f'--runs must be >= 1 and --warmup >= 0, got {args.runs}, {args.warmup}')
    if args.threads is not None and args.threads < 1:
        raise InputError(f'--threads must be a positive integer, got {args.threads}')
    max_disp = round_max_disparity(args.model, args.max_disparity)
    weights: Path | None = args.weights or default_weights_path(args.model)
    # The network is built here (at the benchmarked range); the weights say whether it has
    # the optional full-resolution refinement, and of which layout.
    state = load_weights(weights, variant=args.model)[0] if weights is not None else {}
    model = build_for_weights(args.model, state, max_disparity_px=max_disp,
                              source=str(weights))
    optimize: bool | InferenceOptions = False
    if not args.no_optimize:
        optimize = InferenceOptions(channels_last=not args.no_channels_last, compile=args.compile)
    requested = getattr(args, 'backend', 'torch')
    names = (available_backends() if requested == 'all' else (requested,))
    matchers: dict[str, StereoMatcher] = {}
    for name in names:
        named = StereoMatcher(
            args.model, weights=weights, device=args.device, precision=args.precision,
            max_disparity_px=args.max_disparity, threads=args.threads, model=model,
            optimize=optimize, backend=name, input_scale=getattr(args, 'input_scale', 1.0),
        )
        matchers[named.backend] = named  # by what it runs: 'auto' resolved
    first = next(iter(matchers.values()))
    headline = resolve_backend('auto' if requested == 'all' else requested, first.device,
                               first.precision, automatic_precision=args.precision == 'auto')
    matcher = matchers.get(headline, first)
    scene = generate_pair(
        BENCH_SEED, height=args.height, width=args.width,
        max_disparity_px=float(min(args.max_disparity, args.width // 4)),
        config=SceneConfig.validation(),
    )
    return BenchSetup(matcher, scene.left, scene.right,
                      'random' if weights is None else str(weights), matchers)


def run_benchmark(args: argparse.Namespace, setup: BenchSetup | None = None) -> dict[str, Any]:
    """Everything ``acv-stereo bench`` reports, as one dictionary (see the module docstring);
    ``setup`` (from :func:`build_setup`) to time a matcher the caller holds too."""
    setup = build_setup(args) if setup is None else setup
    matcher, left, right = setup.matcher, setup.left, setup.right
    matchers = setup.matchers or {matcher.backend: matcher}
    threads = torch.get_num_threads()

    def infer_with(m: StereoMatcher) -> Callable[[], Any]:
        return lambda: m.match(left, right, max_disparity_px=args.max_disparity)

    reference, reference_flops = (_reference(args, matcher, left)
                                  if getattr(args, 'reference', False) else (None, None))
    _warm_profiler()
    rss_before_kib = _status_kib('VmRSS')
    peak_reset = _reset_peak_rss()
    hwm_before_kib = _status_kib('VmHWM')
    for m in matchers.values():  # the first call of a runtime backend exports (or loads)
        infer_with(m)()
    for fn in (reference or {}).values():
        fn()
    for _ in range(max(0, args.warmup - 1)):
        for m in matchers.values():
            infer_with(m)()
        for fn in (reference or {}).values():
            fn()
    times: dict[str, list[float]] = {name: [] for name in (*matchers, *(reference or {}))}
    profiled: dict[str, list[dict[str, float]]] = {name: [] for name in matchers}
    for _ in range(args.runs):  # round by round, so that all see the same machine load
        for name, m in matchers.items():
            times[name].append(timed_ms(infer_with(m)))
        for name, fn in (reference or {}).items():
            times[name].append(timed_ms(fn))
        for name, m in matchers.items():
            profiled[name].append(stage_times_ms(infer_with(m)))
    hwm_kib = _status_kib('VmHWM')
    whole = times[matcher.backend]
    stages = profiled[matcher.backend]

    report: dict[str, Any] = {
        'model': args.model,
        'height': args.height,
        'width': args.width,
        'precision': matcher.precision,
        'requested_precision': args.precision,
        'threads': threads,
        'device': str(matcher.device),
        'runs': args.runs,
        'warmup': args.warmup,
        'max_disparity_px': args.max_disparity,
        'network_max_disparity_px': _network_range(args, matcher, left),
        'weights': setup.weights,
        'optimized': not args.no_optimize,
        'channels_last': not (args.no_optimize or args.no_channels_last),
        'compiled': bool(args.compile) and not args.no_optimize,
        'backend': matcher.backend,
        'input_scale': matcher.input_scale,
        **_stats(whole),
        'stages': {
            name: statistics.median(s[name] for s in stages) for name in (*STAGES, 'other')
        },
        'profiled_median_ms': statistics.median(s['total'] for s in stages),
        'peak_mem_mb': None if hwm_kib is None else hwm_kib / _KIB_PER_MIB,
        'inference_mem_mb': (
            None if hwm_kib is None or rss_before_kib is None
            else (hwm_kib - rss_before_kib) / _KIB_PER_MIB
        ),
        'peak_mem_method': (
            'VmHWM of /proc/self/status, reset before the first inference' if peak_reset
            else 'VmHWM of /proc/self/status (not resettable here: includes loading)'
            if hwm_before_kib is not None else 'unavailable'
        ),
        'machine': {
            'cpu': _cpu_name(),
            'cpu_capability': str(torch.backends.cpu.get_cpu_capability()),
            'cpu_count': os.cpu_count(),
            'torch': torch.__version__,
            'python': platform.python_version(),
        },
    }
    if matcher.device.type == 'cuda':
        report['machine']['gpu'] = torch.cuda.get_device_name(matcher.device)
    report['backends'] = {
        name: {**_stats(times[name]), 'stages': {
            stage: statistics.median(s[stage] for s in profiled[name])
            for stage in (*STAGES, 'other')}, **m.backend_details()}
        for name, m in matchers.items()}
    if reference is not None:
        for name in reference:
            report[name] = _stats(times[name])
        report['reference_flops'] = reference_flops
        base = report['reference']['median_ms']
        report['ratio_to_reference'] = report['median_ms'] / base
        # min over min: the least disturbed run of each, where other work shares the CPU
        report['ratio_to_reference_min'] = report['min_ms'] / report['reference']['min_ms']
        for entry in report['backends'].values():
            entry['ratio_to_reference'] = entry['median_ms'] / base
            entry['ratio_to_reference_min'] = entry['min_ms'] / report['reference']['min_ms']
            entry['ratio_to_reference_rewritten'] = (
                entry['median_ms'] / report['reference_rewritten']['median_ms'])
    _add_flops(report, args, matcher, left, threads)
    if getattr(args, 'against_cpu', False):
        report['against_cpu_fp32'] = against_cpu_fp32(
            matcher, left, right, max_disparity_px=args.max_disparity,
            weights=None if setup.weights == 'random' else Path(setup.weights))
    if not args.no_sgbm:
        report.update(_sgbm(left, right, args, threads))
    return report


def against_cpu_fp32(matcher: StereoMatcher, left: npt.NDArray[np.uint8],
                     right: npt.NDArray[np.uint8], *, max_disparity_px: int,
                     weights: Path | None) -> dict[str, Any]:
    """How far ``matcher``'s output on one pair lies from PyTorch fp32 on the CPU with the
    same network and ``weights`` (None: the network's own, random, weights), on a copy of
    the network, so that ``matcher``'s stays on its device."""
    got = matcher.match(left, right, max_disparity_px=max_disparity_px)
    cpu = StereoMatcher(matcher.variant, weights=weights,
                        model=copy.deepcopy(matcher.model).cpu(), device='cpu',
                        precision='fp32', backend='torch', max_disparity_px=max_disparity_px,
                        input_scale=matcher.input_scale, sgbm_fusion=matcher.fusion is not None)
    expected = cpu.match(left, right, max_disparity_px=max_disparity_px)
    both = got.valid & expected.valid
    diff = np.abs(got.disparity[both].astype(np.float64) - expected.disparity[both])
    return {
        'compared': f'{matcher.backend} {matcher.precision} on {matcher.device}',
        'pixels': int(both.sum()),
        'mean_abs_px': float(diff.mean()) if diff.size else 0.0,
        'p99_abs_px': float(np.percentile(diff, 99)) if diff.size else 0.0,
        'max_abs_px': float(diff.max()) if diff.size else 0.0,
        'over_1px_percent': 100.0 * float((diff > 1.0).mean()) if diff.size else 0.0,
        'validity_differs_percent': 100.0 * float((got.valid != expected.valid).mean()),
    }


def _reference(args: argparse.Namespace, matcher: StereoMatcher, left: npt.NDArray[np.uint8]
               ) -> tuple[dict[str, Callable[[], Any]], int | None]:
    """The reference's forward as loaded and rewritten (:mod:`acv_core.evaluation.reference`)
    at the size and over the range the benchmarked network runs, and its FLOPs (counted as
    :func:`count_flops` does; None with ``--no-flops``)."""
    height, width = scaled_size(left.shape[0], left.shape[1], matcher.input_scale)
    stride = ReferenceFastACVNet.stride
    padded = (1, 3, math.ceil(height / stride) * stride, math.ceil(width / stride) * stride)
    generator = torch.Generator().manual_seed(BENCH_SEED)
    images = torch.randn(padded, generator=generator).to(matcher.device)
    disparity = _network_range(args, matcher, left) if matcher.variant == 'acvnet_fast' else 192
    network = ReferenceFastACVNet(disparity).to(matcher.device).eval()
    rewritten = optimize_for_inference(network)
    flops = None
    if not args.no_flops:
        counter = FlopCounterMode(display=False)
        with counter:
            reference_forward(network, images, images)
        flops = int(counter.get_total_flops())
    return ({'reference': lambda: reference_forward(network, images, images),
             'reference_rewritten': lambda: reference_forward(rewritten, images, images)},
            flops)


def _network_range(args: argparse.Namespace, matcher: StereoMatcher,
                   left: npt.NDArray[np.uint8]) -> int:
    """The disparity range (the network's px) the timed network runs over for ``left``: the
    request at ``input_scale``, or the wider range its weights were trained over
    (:meth:`StereoMatcher.network_range`)."""
    width = left.shape[1]
    run_width = scaled_size(left.shape[0], width, matcher.input_scale)[1]
    return round_max_disparity(args.model,
                               matcher.network_range(args.max_disparity, run_width / width))


def _add_flops(
    report: dict[str, Any], args: argparse.Namespace, matcher: StereoMatcher,
    left: npt.NDArray[np.uint8], threads: int,
) -> None:
    report['flops'] = None
    if args.no_flops:
        return
    height, width = scaled_size(left.shape[0], left.shape[1], matcher.input_scale)
    stride = int(getattr(matcher.model, 'stride', 1))
    padded = (1, 3, math.ceil(height / stride) * stride, math.ceil(width / stride) * stride)
    zeros = torch.zeros(padded, device=matcher.device)
    flops = count_flops(matcher.model, zeros, zeros,
                        max_disparity_px=report['network_max_disparity_px'])
    achieved = flops / (report['median_ms'] / 1e3) / 1e9
    report['flops'] = flops
    report['gflops_per_s'] = achieved
    if matcher.device.type == 'cpu':
        peak, assumption = cpu_peak_gflops(threads)
        report['peak_gflops'] = peak
        report['peak_assumption'] = assumption
        report['fraction_of_peak'] = None if peak is None else achieved / peak


def _sgbm(
    left: npt.NDArray[np.uint8], right: npt.NDArray[np.uint8], args: argparse.Namespace,
    threads: int,
) -> dict[str, Any]:
    import cv2

    from acv_core.inference.sgbm import sgbm_disparity

    previous = cv2.getNumThreads()
    cv2.setNumThreads(threads)
    try:
        def sgbm() -> Any:
            return sgbm_disparity(left, right, max_disparity_px=args.max_disparity)

        for _ in range(args.warmup):
            sgbm()
        times = [timed_ms(sgbm) for _ in range(args.runs)]
    finally:
        cv2.setNumThreads(previous)
    stats = _stats(times)
    return {'sgbm_ms': stats['median_ms'], 'sgbm_min_ms': stats['min_ms'],
            'sgbm_max_ms': stats['max_ms']}


def _fmt(value: float | None, unit: str = 'ms') -> str:
    return 'n/a' if value is None else f'{value:,.1f} {unit}'


def format_report(report: dict[str, Any]) -> str:
    """The human-readable table of a report."""
    lines = [
        f'{report["model"]} {report["height"]}x{report["width"]} (input scale '
        f'{report["input_scale"]:g}), backend {report["backend"]}, {report["precision"]}, '
        f'{report["threads"]} threads on {report["device"]} ({report["machine"]["cpu"]}, '
        f'{report["machine"]["cpu_capability"]}), weights: {report["weights"]}',
        f'max disparity {report["max_disparity_px"]} px, the network runs over '
        f'{report["network_max_disparity_px"]} px',
        f'inference (match, {report["runs"]} runs after {report["warmup"]} warm-up): median '
        f'{_fmt(report["median_ms"])}, min {_fmt(report["min_ms"])}, '
        f'max {_fmt(report["max_ms"])}',
        'stages (median of profiled passes):',
    ]
    for name, value in report['stages'].items():
        lines.append(f'  {name:<14}{_fmt(value):>14}')
    lines.append(f'  {"(profiled)":<14}{_fmt(report["profiled_median_ms"]):>14}')
    lines.append(
        f'peak memory: {_fmt(report["peak_mem_mb"], "MiB")} resident, '
        f'{_fmt(report["inference_mem_mb"], "MiB")} above the loaded model'
    )
    if report.get('flops'):
        lines.append(
            f'FLOPs per frame: {report["flops"] / 1e9:,.1f} G, achieved '
            f'{report["gflops_per_s"]:.1f} GFLOP/s'
        )
        if report.get('peak_gflops'):
            lines.append(
                f'  {100 * report["fraction_of_peak"]:.1f}% of a {report["peak_gflops"]:.0f} '
                f'GFLOP/s peak: {report["peak_assumption"]}'
            )
    for name, entry in report.get('backends', {}).items():
        ratio = entry.get('ratio_to_reference')
        lines.append(f'backend {name:<12} median {_fmt(entry["median_ms"])}'
                     + ('' if ratio is None else f', {ratio:.2f}x the official Fast-ACVNet'))
    if 'reference' in report:
        lines.append(f'official Fast-ACVNet fp32 forward (timing reference, random weights): '
                     f'median {_fmt(report["reference"]["median_ms"])}; with this package\'s '
                     f'rewrites {_fmt(report["reference_rewritten"]["median_ms"])}')
    if 'against_cpu_fp32' in report:
        cmp = report['against_cpu_fp32']
        lines.append(f'{cmp["compared"]} against PyTorch fp32 on the CPU: mean '
                     f'{cmp["mean_abs_px"]:.4f} px, 99th percentile {cmp["p99_abs_px"]:.3f} px, '
                     f'{cmp["over_1px_percent"]:.2f}% over 1 px, validity differs at '
                     f'{cmp["validity_differs_percent"]:.3f}%')
    if 'sgbm_ms' in report:
        lines.append(
            f'OpenCV SGBM: median {_fmt(report["sgbm_ms"])}, min {_fmt(report["sgbm_min_ms"])}'
        )
    return '\n'.join(lines)
