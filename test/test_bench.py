"""``acv-stereo bench``: the structure of its report on a tiny input (never its timings)."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch
from torch.profiler import record_function

from acv_core.cli import main
from acv_core.evaluation import bench
from acv_core.inference.weights import has_half_aggregation

TINY = ['--height', '64', '--width', '128', '--max-disparity', '64', '--threads', '1',
        '--backend', 'torch']


def run_json(capsys: pytest.CaptureFixture[str], *extra: str,
             command: Callable[[list[str]], int] = main) -> dict[str, Any]:
    """``bench`` of ``command`` (``acv-stereo``, or ``acv-bag``'s) on :data:`TINY`, parsed."""
    before = torch.get_num_threads()
    try:
        code = command(['bench', *TINY, '--runs', '1', '--warmup', '0', '--json', *extra])
    finally:
        torch.set_num_threads(before)
    out = capsys.readouterr().out
    assert code == 0
    lines = out.strip().splitlines()
    assert len(lines) == 1, 'the JSON report is one line on stdout, nothing else'
    report: dict[str, Any] = json.loads(lines[0])
    return report


def positive(value: Any) -> bool:
    return isinstance(value, int | float) and math.isfinite(value) and value > 0


def test_json_report(capsys: pytest.CaptureFixture[str]) -> None:
    report = run_json(capsys)
    assert report['model'] == 'acvnet_fast'
    assert (report['height'], report['width']) == (64, 128)
    from acv_core.inference.session import cpu_has_fast_bf16

    # auto: bf16 on a CPU with AMX or AVX512-BF16, fp32 otherwise
    assert report['precision'] == ('bf16' if cpu_has_fast_bf16() else 'fp32')
    assert report['threads'] == 1
    # Timed (and FLOPs counted) over the range the session runs: the shipped weights were
    # trained over 192 px, so the requested 64 px runs over 192.
    shipped = report['weights'] != 'random'
    assert report['max_disparity_px'] == 64
    assert report['network_max_disparity_px'] == (192 if shipped else 64)
    assert report['weights'] in ('random', str(bench.default_weights_path('acvnet_fast')))
    assert report['optimized'] is True and report['channels_last'] is True
    assert list(report['stages']) == [*bench.STAGES, 'other']
    assert bench.STAGES == (
        'preprocess', 'network', 'features', 'cost_volumes', 'attention', 'aggregation',
        'regression', 'full_refinement', 'postprocess', 'sgbm_fusion',
    )
    assert report['stages']['network'] == 0.0  # a runtime backend's forward, one stage
    lean = shipped and not has_half_aggregation(
        bench.load_weights(bench.default_weights_path('acvnet_fast'), variant='acvnet_fast')[0])
    for name in bench.STAGES[2:]:
        # random weights have no refinement and no fusion; the shipped ones both, and no
        # half-resolution aggregation
        if ((name in ('full_refinement', 'sgbm_fusion') and not shipped)
                or (name in ('aggregation', 'regression') and lean)):
            assert report['stages'][name] == 0.0
            continue
        assert positive(report['stages'][name]), name
    for key in ('median_ms', 'min_ms', 'max_ms', 'sgbm_ms', 'peak_mem_mb', 'flops',
                'gflops_per_s', 'peak_gflops', 'fraction_of_peak', 'profiled_median_ms'):
        assert positive(report[key]), key
    assert report['min_ms'] <= report['median_ms'] <= report['max_ms']
    assert isinstance(report['flops'], int)
    zeros = torch.zeros(1, 3, 64, 128)
    state = bench.load_weights(bench.default_weights_path('acvnet_fast'),
                               variant='acvnet_fast')[0] if shipped else {}
    network = bench.build_for_weights('acvnet_fast', state, max_disparity_px=64,
                                      source='shipped').eval()  # with the shipped refinement
    assert report['flops'] == bench.count_flops(
        network, zeros, zeros, max_disparity_px=report['network_max_disparity_px'])
    assert report['inference_mem_mb'] is not None
    assert 'FMA' in report['peak_assumption'] and 'MHz' in report['peak_assumption']
    assert report['machine']['cpu_capability'] == str(torch.backends.cpu.get_cpu_capability())
    assert 'node' not in report and 'bag' not in report
    assert report['backend'] == 'torch' and list(report['backends']) == ['torch']
    assert report['backends']['torch']['median_ms'] == report['median_ms']
    # the official Fast-ACVNet timing reference, in the same run
    for key in ('reference', 'reference_rewritten'):
        assert positive(report[key]['median_ms']), key
    assert report['ratio_to_reference'] == pytest.approx(
        report['median_ms'] / report['reference']['median_ms'])


def test_input_scale_above_one_runs_a_wider_range(capsys: pytest.CaptureFixture[str]) -> None:
    # 192 px of the 64 x 128 input are 384 px of its enlarged copy, beyond any trained range
    report = run_json(capsys, '--input-scale', '2', '--max-disparity', '192', '--no-sgbm')
    assert report['input_scale'] == 2.0 and (report['height'], report['width']) == (64, 128)
    assert report['max_disparity_px'] == 192 and report['network_max_disparity_px'] == 384
    assert positive(report['flops']) and positive(report['reference']['median_ms'])


def test_backend_auto_reports_what_it_resolved_to(capsys: pytest.CaptureFixture[str],
                                                   tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip('openvino')
    from acv_core.inference.backends import CACHE_ENV

    monkeypatch.setenv(CACHE_ENV, str(tmp_path))
    report = run_json(capsys, '--backend', 'auto', '--no-flops', '--no-sgbm', '--no-reference',
                      '--precision', 'fp32')
    assert report['backend'] == 'openvino'  # what auto picks in fp32 where it is installed
    assert list(report['backends']) == ['openvino']
    assert report['backends']['openvino']['median_ms'] == report['median_ms']


def test_every_backend_side_by_side(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                    monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip('onnxruntime')
    pytest.importorskip('openvino')
    from acv_core.cli.bench import markdown_table
    from acv_core.inference.backends import CACHE_ENV, available_backends

    monkeypatch.setenv(CACHE_ENV, str(tmp_path))
    report = run_json(capsys, '--backend', 'all', '--no-flops', '--no-sgbm', '--precision',
                      'fp32', '--against-cpu')
    assert list(report['backends']) == list(available_backends())
    assert 'onnxruntime-int8' in report['backends']
    assert report['backend'] == 'openvino'  # what auto picks in fp32
    # the headline's equality check against PyTorch fp32 on the CPU, on the benchmark's pair
    against = report['against_cpu_fp32']
    assert against['compared'] == 'openvino fp32 on cpu'
    assert against['pixels'] > 0.9 * report['height'] * report['width']
    assert 0 < against['mean_abs_px'] <= 0.05 and against['p99_abs_px'] <= against['max_abs_px']
    assert against['over_1px_percent'] <= 1.0 and against['validity_differs_percent'] <= 0.1
    for name, entry in report['backends'].items():
        assert positive(entry['median_ms']) and positive(entry['ratio_to_reference']), name
        assert entry['backend'] == name and entry['precision'] == 'fp32', name
        if name != 'torch':
            assert positive(entry['stages']['network']) and entry['stages']['features'] == 0
            assert entry['inference_precision'] == ['int8' if 'int8' in name else 'f32']
    assert any(p.suffix == '.xml' for p in tmp_path.iterdir())
    table = markdown_table([report])
    header, _rule, row = table.splitlines()
    assert header.count('|') == len(report['backends']) + 4 and '`openvino` (`auto`)' in header
    assert header.endswith('| official Fast-ACVNet fp32 | OpenCV SGBM |')
    ref_min = report['reference']['min_ms']
    ratios = [float(cell.split('(')[1].rstrip('×) ')) for cell in row.split('|')[2:-3]]
    assert ratios == [round(report['backends'][name]['min_ms'] / ref_min, 2)
                      for name in report['backends']]
    saved = tmp_path / 'report.json'
    saved.write_text(json.dumps(report), encoding='utf-8')
    assert main(['bench', '--markdown', '--from-json', str(saved)]) == 0
    assert capsys.readouterr().out.strip() == table


def test_json_report_without_extras(capsys: pytest.CaptureFixture[str]) -> None:
    report = run_json(capsys, '--no-sgbm', '--no-flops', '--no-optimize', '--no-reference')
    assert 'sgbm_ms' not in report
    assert report['flops'] is None and 'fraction_of_peak' not in report
    assert report['optimized'] is False and report['channels_last'] is False
    assert 'reference' not in report


def test_text_report(capsys: pytest.CaptureFixture[str]) -> None:
    before = torch.get_num_threads()
    try:
        assert main(['bench', *TINY, '--runs', '1', '--warmup', '0', '--no-flops']) == 0
    finally:
        torch.set_num_threads(before)
    out = capsys.readouterr().out
    for name in (*bench.STAGES, 'OpenCV SGBM', 'peak memory', 'median'):
        assert name in out, name


@pytest.mark.parametrize(
    'args, message',
    [
        (['--runs', '0'], '--runs must be >= 1'),
        (['--warmup', '-1'], '--warmup >= 0'),
        (['--threads', '0'], '--threads must be a positive integer'),
    ],
)
def test_bad_arguments(capsys: pytest.CaptureFixture[str], args: list[str], message: str) -> None:
    assert main(['bench', '--height', '64', '--width', '128', *args]) == 2
    assert message in capsys.readouterr().err


def test_stage_times_sum_the_ranges() -> None:
    def work() -> None:
        with record_function('features'):
            torch.ones(64, 64).matmul(torch.ones(64, 64))
        with record_function('features'):
            torch.ones(8)
        with record_function('regression'):
            torch.ones(8)

    times = bench.stage_times_ms(work)
    assert set(times) == {*bench.STAGES, 'other', 'total'}
    assert times['features'] > 0 and times['regression'] > 0
    assert times['attention'] == 0.0 and times['preprocess'] == 0.0
    parts = sum(times[name] for name in (*bench.STAGES, 'other'))
    assert parts == pytest.approx(times['total'], rel=1e-6)


def test_cpu_peak(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cpuinfo = tmp_path / 'cpuinfo'
    cpuinfo.write_text('processor\t: 0\nmodel name\t: Test CPU\ncpu MHz\t\t: 2000.000\n')
    monkeypatch.setattr(bench, '_CPUINFO', cpuinfo)
    monkeypatch.setattr(torch.backends.cpu, 'get_cpu_capability', lambda: 'AVX2')
    peak, assumption = bench.cpu_peak_gflops(2)
    assert peak == pytest.approx(2 * 2 * 8 * 2 * 2.0)  # 128 GFLOP/s
    assert '2 cores' in assumption and '8 fp32 lanes' in assumption and '2000 MHz' in assumption
    monkeypatch.setattr(torch.backends.cpu, 'get_cpu_capability', lambda: 'AVX512')
    assert bench.cpu_peak_gflops(1)[0] == pytest.approx(2 * 16 * 2 * 2.0)
    # Zen 4 (AMD family 25) runs AVX-512 on 256-bit units: AVX2's lanes
    cpuinfo.write_text('processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\n'
                       'cpu MHz\t\t: 2000.000\n')
    peak, assumption = bench.cpu_peak_gflops(1)
    assert peak == pytest.approx(2 * 8 * 2 * 2.0) and 'Zen 4' in assumption
    cpuinfo.write_text('processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 26\n'
                       'cpu MHz\t\t: 2000.000\n')
    assert bench.cpu_peak_gflops(1)[0] == pytest.approx(2 * 16 * 2 * 2.0)  # Zen 5: 512-bit
    cpuinfo.write_text('processor\t: 0\n')
    assert bench.cpu_peak_gflops(1)[0] is None


def test_markdown_table_names_each_backends_arithmetic() -> None:
    """A backend that ran outside fp32 (PyTorch in bf16 under precision auto on CPUs with
    native bf16) says so in its column title; ratios are fastest over fastest."""
    from acv_core.cli.bench import markdown_table

    def report(height: int, width: int, scale: float) -> dict[str, object]:
        return {'height': height, 'width': width, 'input_scale': scale, 'backend': 'torch',
                'reference': {'min_ms': 2000.0}, 'sgbm_min_ms': 95.0,
                'backends': {'torch': {'min_ms': 3000.0, 'precision': 'bf16'},
                             'openvino': {'min_ms': 4000.0, 'precision': 'fp32'},
                             'onnxruntime': {'min_ms': 5000.0}}}  # a report before the field

    header, rule, first, second = markdown_table(
        [report(384, 1248, 1.0), report(384, 1248, 0.5)]).splitlines()
    assert header == ('| Input | `torch` bf16 (`auto`) | `openvino` | `onnxruntime` '
                      '| official Fast-ACVNet fp32 | OpenCV SGBM |')
    assert rule.count('---:') == 5
    assert first == ('| 384×1248 | 3.00 s (1.50×) | 4.00 s (2.00×) | 5.00 s (2.50×) '
                     '| 2.00 s | 95 ms |')
    assert second.startswith('| 384×1248, input_scale 0.5 | 3.00 s (1.50×) |')
