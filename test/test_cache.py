"""``acv-stereo cache``: which export files this installation still reads, and pruning the rest."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from acv_core.cli import main
from acv_core.inference import backends
from acv_core.inference.export import GRAPH_REVISION
from acv_core.inference.quantize import QUANTIZATION_RECIPE

FINGERPRINT = '0123456789abcdef' * 4


def _fill(folder: Path) -> tuple[set[str], set[str], set[str]]:
    """Current names (what the backends would load now), stale ones, and files of others."""
    current = set()
    for variant in ('acvnet_fast', 'acvnet'):
        for backend in ('onnxruntime', 'openvino', 'onnxruntime-int8'):
            path = backends.cache_path(folder, variant, FINGERPRINT, (None, None, 192), backend)
            current.add(path.name)
            if backend == 'openvino':
                current.add(path.with_suffix('.bin').name)
    now = backends.cache_path(folder, 'acvnet_fast', FINGERPRINT, (None, None, 192),
                              'onnxruntime').name
    int8 = backends.cache_path(folder, 'acvnet_fast', FINGERPRINT, (None, None, 192),
                               'onnxruntime-int8').name
    revision = f'-g{GRAPH_REVISION}'
    stale = {
        now.replace(revision, f'-g{GRAPH_REVISION - 1}'),  # an older graph revision
        now.replace(revision, ''),  # revision 1 had no revision in its name
        now.replace('-torch', '-torch1.0.0x'),  # another PyTorch
        now.replace('-dynamic-', '-384x1248-'),  # a fixed-size export of earlier versions
        int8.replace(QUANTIZATION_RECIPE, 'qdq-u8s8-minmax-c6-f1g'),  # an older int8 recipe
        backends.cache_path(folder, 'acvnet', FINGERPRINT, (None, None, 192), 'openvino')
        .name.replace('-openvino', '-openvino2020.1.0'),  # another OpenVINO
    }
    others = {'notes.txt', 'model.onnx', 'acvnet_fast-short-dynamic.onnx'}
    for name in current | stale | others:
        (folder / name).write_bytes(b'x' * 1000)
    (folder / 'acvnet_fast-0123456789abcdef-tmpdir.onnx').mkdir()  # not a file: left alone
    return current, stale, others


def test_cache_lists_and_prunes_only_what_is_never_read_again(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    current, stale, others = _fill(tmp_path)
    entries = backends.cache_files(tmp_path)
    assert {e.path.name for e in entries} == current | stale  # others are not ours
    assert {e.path.name for e in entries if e.current} == current
    assert all(e.size_bytes == 1000 for e in entries)

    assert main(['cache', '--folder', str(tmp_path)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == len(current | stale) + 1
    assert sum(line.startswith('stale') for line in out) == len(stale)
    assert out[-1] == (f'{tmp_path}: {len(current)} current ({len(current) / 1000:.1f} MB), '
                       f'{len(stale)} never read again ({len(stale) / 1000:.1f} MB; --prune '
                       'removes them)')
    assert {p.name for p in tmp_path.iterdir()} >= current | stale | others  # listing only

    assert main(['cache', '--prune', '--folder', str(tmp_path), '--json']) == 0
    report = json.loads(capsys.readouterr().out)
    assert {e['name'] for e in report['removed']} == stale and report['stale'] == []
    assert {e['name'] for e in report['current']} == current
    left = {p.name for p in tmp_path.iterdir()}
    assert left == current | others | {'acvnet_fast-0123456789abcdef-tmpdir.onnx'}

    assert main(['cache', '--prune', '--folder', str(tmp_path)]) == 0  # nothing left to do
    assert capsys.readouterr().out.splitlines()[-1] == (
        f'{tmp_path}: {len(current)} current ({len(current) / 1000:.1f} MB), 0 removed (0.0 MB)')


def test_cache_folder_missing_or_not_a_folder(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str],
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(backends.CACHE_ENV, str(tmp_path / 'none'))
    assert main(['cache', '--prune']) == 0
    assert capsys.readouterr().out == f'{tmp_path / "none"}: no exports\n'
    (tmp_path / 'file').write_text('x')
    assert main(['cache', '--folder', str(tmp_path / 'file')]) == 2
    assert capsys.readouterr().err == (f'acv-stereo cache: error: {tmp_path / "file"}: '
                                       'not a folder\n')


def test_prepare_makes_what_the_first_pair_would(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """``--prepare`` exports for the backend's first pair, which then only loads the file."""
    import numpy as np

    from acv_core.datasets.synthetic import generate_pair
    from acv_core.inference.session import StereoMatcher

    command = ['cache', '--prepare', '--backend', 'onnxruntime', '--max-disparity', '64',
               '--folder', str(tmp_path)]
    assert main(command) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith('backend onnxruntime, acvnet_fast, max disparity 64: made in ')
    assert len(lines) == 3 and lines[1].startswith('current ') and lines[1].endswith('.onnx')
    assert main([*command, '--json']) == 0  # again: nothing to make
    report = json.loads(capsys.readouterr().out)
    assert report['prepared'].endswith(': already there') and len(report['current']) == 1
    matcher = StereoMatcher('acvnet_fast', device='cpu', precision='fp32', max_disparity_px=64,
                            backend='onnxruntime', cache_dir=tmp_path, sgbm_fusion=False)
    assert matcher.prepare() == 0.0 and matcher.prepare(input_scale=0.5) == 0.0
    scene = generate_pair(5, height=64, width=96, max_disparity_px=20.0)
    result = matcher.match(scene.left, scene.right)
    assert np.isfinite(result.disparity[result.valid]).all() and result.valid.mean() > 0.5
    runtime = matcher._runtime
    assert runtime is not None and list(runtime.export_seconds.values()) == [0.0]
    assert StereoMatcher('acvnet_fast', device='cpu', backend='torch').prepare() is None
    assert main(['cache', '--prepare', '--backend', 'torch', '--folder', str(tmp_path)]) == 0
    assert capsys.readouterr().out.splitlines()[0] == (
        'backend torch: nothing to prepare (it exports nothing)')
    assert main(['cache', '--prepare', '--prune', '--folder', str(tmp_path)]) == 2
    assert capsys.readouterr().err == (
        'acv-stereo cache: error: --prepare and --prune: one at a time\n')
