"""``acv-stereo infer`` and ``acv-stereo info``: outputs, and one-line errors with exit 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from acv_core.cli import main
from acv_core.datasets.files import read_disparity
from acv_core.inference import weights as weights_mod
from acv_core.inference.weights import WeightsMetadata, save_weights
from acv_core.nets.builder import build_model

HEIGHT, WIDTH = 32, 64  # the smallest size the networks take: keeps the tests fast
MAX_DISP = 64
META = WeightsMetadata(
    'acvnet_fast', MAX_DISP, 'random initialisation', 'test', extra={'iterations': '0'}
)


@pytest.fixture(scope='module')
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp('infer')
    torch.manual_seed(0)
    weights = folder / 'fast.safetensors'
    save_weights(weights, build_model('acvnet_fast', max_disparity_px=MAX_DISP), META)
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, size=(HEIGHT, WIDTH, 3), dtype=np.uint8)
    paths = {'weights': weights, 'left': folder / 'left.png', 'right': folder / 'right.png'}
    cv2.imwrite(str(paths['left']), left)
    cv2.imwrite(str(paths['right']), np.roll(left, -5, axis=1))
    paths['small'] = folder / 'small.png'
    cv2.imwrite(str(paths['small']), left[:, :48])
    big = rng.integers(0, 256, size=(64, 96, 3), dtype=np.uint8)
    paths['big_left'], paths['big_right'] = folder / 'big_left.png', folder / 'big_right.png'
    cv2.imwrite(str(paths['big_left']), big)
    cv2.imwrite(str(paths['big_right']), np.roll(big, -5, axis=1))
    return paths


def _infer(files: dict[str, Path], output: Path, *extra: str, pair: str = '') -> int:
    argv = [
        'infer',
        str(files[f'{pair}left']),
        str(files[f'{pair}right']),
        '--output',
        str(output),
        '--weights',
        str(files['weights']),
        '--max-disparity',
        str(MAX_DISP),
        '--device',
        'cpu',
        '--precision',
        'fp32',
        *extra,
    ]
    return main(argv)


def test_infer_writes_all_formats(
    files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    npy, pfm, png, color = (tmp_path / n for n in ('d.npy', 'd.pfm', 'd.png', 'c.png'))
    assert _infer(files, npy, '--color', str(color)) == 0
    out = capsys.readouterr().out
    assert f'{npy}: {WIDTH}x{HEIGHT} disparity' in out
    assert 'acvnet_fast on cpu (fp32)' in out
    assert 'max disparity 64 px (network over 64 px)' in out  # the weights' trained range
    assert _infer(files, pfm) == 0
    assert _infer(files, png) == 0
    reference = np.load(npy)
    assert reference.dtype == np.float32 and reference.shape == (HEIGHT, WIDTH)
    assert (reference >= 0).all() and (reference <= MAX_DISP).all()
    np.testing.assert_array_equal(read_disparity(pfm), reference)
    raw = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (HEIGHT, WIDTH)
    # KITTI: round(d * 256) / 256, and a valid disparity below 1/256 px kept as 1/256.
    expected = np.where(reference > 0, np.maximum(np.rint(reference * 256), 1) / 256, 0)
    np.testing.assert_allclose(read_disparity(png), expected, atol=1e-6)
    picture = cv2.imread(str(color))
    assert picture.shape == (HEIGHT, WIDTH, 3)
    assert (picture[reference == 0] == 0).all()


def test_infer_input_scale(
    files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / 'half.npy'
    assert _infer(files, out, '--input-scale', '0.5', pair='big_') == 0
    assert np.load(out).shape == (64, 96)
    # At half scale the network's 64 px cover 128 input pixels.
    assert 'max disparity 64 px (network over 128 px)' in capsys.readouterr().out
    # Twice the size: 64 px are 128 of the network's, beyond the 64 it was trained at
    assert _infer(files, out, '--input-scale', '2') == 0
    captured = capsys.readouterr()
    assert 'max disparity 64 px (network over 64 px)' in captured.out
    assert captured.err == (
        'warning: max_disparity 64 px at input_scale 2 runs the network over 128 px, beyond '
        'the 64 px its weights were trained over: disparities above 32 px are extrapolated\n')


def _error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert 'Traceback' not in err
    assert lines[0].startswith('acv-stereo infer: error: ')
    return lines[0]


def test_missing_image(
    files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [
        'infer',
        str(tmp_path / 'nope.png'),
        str(files['right']),
        '-o',
        str(tmp_path / 'd.npy'),
    ]
    assert main([*argv, '--weights', str(files['weights'])]) == 2
    assert 'nope.png not found' in _error_line(capsys)


def test_size_mismatch(
    files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ['infer', str(files['left']), str(files['small']), '-o', str(tmp_path / 'd.npy')]
    assert main([*argv, '--weights', str(files['weights']), '--device', 'cpu']) == 2
    assert 'same shape: got (32, 64, 3) and (32, 48, 3)' in _error_line(capsys)


@pytest.mark.parametrize(
    'case',
    [
        ('d.jpg', (), "unsupported format '.jpg'; use .npy, .pfm, .png"),
        ('d', (), "unsupported format '(none)'"),
        ('missing/d.npy', (), 'folder'),
        ('d.npy', ('--color', 'c.gif'), "unsupported image format '.gif'"),
        ('d.npy', ('--max-disparity', '0'), 'max_disparity_px must be a positive integer'),
        ('d.npy', ('--input-scale', '3'), 'input_scale must be in (0, 2]'),
        ('d.npy', ('--device', 'tpu'), "unknown device 'tpu'"),
    ],
)
def test_argument_errors(
    files: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    case: tuple[str, tuple[str, ...], str],
) -> None:
    output, extra, message = case
    extra = tuple(str(tmp_path / v) if v.endswith('.gif') else v for v in extra)
    assert _infer(files, tmp_path / output, *extra) == 2
    assert message in _error_line(capsys)
    assert not (tmp_path / output).exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason='needs a machine without CUDA')
def test_cuda_absent(
    files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _infer(files, tmp_path / 'd.npy', '--device', 'cuda') == 2
    assert 'CUDA is not available' in _error_line(capsys)


def test_weights_errors(
    files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ['infer', str(files['left']), str(files['right']), '-o', str(tmp_path / 'd.npy')]
    assert main([*base, '--weights', str(tmp_path / 'none.safetensors')]) == 2
    assert 'none.safetensors not found' in _error_line(capsys)
    assert main([*base, '--model', 'acvnet', '--weights', str(files['weights'])]) == 2
    assert 'holds acvnet_fast weights, which cannot run as acvnet' in _error_line(capsys)
    broken = tmp_path / 'broken.safetensors'
    broken.write_bytes(b'\x00' * 64)
    assert main([*base, '--weights', str(broken)]) == 2
    assert 'unreadable or corrupt' in _error_line(capsys)


class _Payload:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (os.system, (f'touch {self.marker}',))


def test_planted_pickle_refused_by_the_cli(
    files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    marker = tmp_path / 'payload_ran'
    planted = tmp_path / 'planted.pth'
    torch.save({'epoch': 1, 'model': _Payload(marker)}, planted)
    base = ['infer', str(files['left']), str(files['right']), '-o', str(tmp_path / 'd.npy')]
    assert main([*base, '--weights', str(planted), '--device', 'cpu']) == 2
    line = _error_line(capsys)
    assert 'refused' in line and 'none of its code ran' in line
    assert not marker.exists()


def test_no_shipped_weights(
    files: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(weights_mod, 'PRETRAINED_DIR', tmp_path / 'empty')
    base = ['infer', str(files['left']), str(files['right']), '-o', str(tmp_path / 'd.npy')]
    assert main(base) == 2
    assert 'no default weights are shipped for acvnet_fast' in _error_line(capsys)


def test_shipped_weights_are_the_default(
    files: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    data = tmp_path / 'data'
    data.mkdir()
    (data / 'acvnet_fast.safetensors').write_bytes(files['weights'].read_bytes())
    monkeypatch.setattr(weights_mod, 'PRETRAINED_DIR', data)
    out = tmp_path / 'd.npy'
    argv = ['infer', str(files['left']), str(files['right']), '-o', str(out), '--device', 'cpu']
    assert main([*argv, '--max-disparity', str(MAX_DISP)]) == 0
    assert out.exists()


def test_errors_from_a_real_process(files: dict[str, Path], tmp_path: Path) -> None:
    env = {**os.environ, 'PYTHONWARNINGS': 'ignore'}
    proc = subprocess.run(
        [
            sys.executable,
            '-m',
            'acv_core.cli',
            'infer',
            str(tmp_path / 'a.png'),
            str(files['right']),
            '-o',
            str(tmp_path / 'd.npy'),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().count('\n') == 0 and 'Traceback' not in proc.stderr
    assert 'a.png not found' in proc.stderr


# -- info ---------------------------------------------------------------------------------


def test_info_into_a_closed_pipe_ends_quietly() -> None:
    read_end, write_end = os.pipe()
    os.close(read_end)  # the reader has gone before the first line is written
    try:
        proc = subprocess.run(
            [sys.executable, '-m', 'acv_core.cli', 'info'],
            env={**os.environ, 'PYTHONWARNINGS': 'ignore'},
            stdout=write_end,
            stderr=subprocess.PIPE,
            text=True,
            timeout=120,
            check=False,
        )
    finally:
        os.close(write_end)
    assert proc.returncode == 141, proc.stderr
    assert proc.stderr == ''


def test_a_broken_pipe_other_than_stdout_is_an_error_line(tmp_path: Path) -> None:
    (tmp_path / 'pipe_command.py').write_text(
        'import os\n'
        'def configure_parser(parser):\n'
        '    pass\n'
        'def run(args):\n'
        '    print("started")\n'
        '    read_end, write_end = os.pipe()\n'
        '    os.close(read_end)\n'
        '    os.write(write_end, b"x")  # BrokenPipeError: not stdout\'s pipe\n')
    script = ('import sys; from acv_core.cli import dispatch; '
              "sys.exit(dispatch('tool', 'd', {'go': ('pipe_command', 'h')}, ['go']))")
    proc = subprocess.run(
        [sys.executable, '-c', script],
        env={**os.environ, 'PYTHONPATH': os.pathsep.join([str(tmp_path), *sys.path])},
        capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 2
    assert proc.stdout == 'started\n'
    assert proc.stderr == 'tool go: error: [Errno 32] Broken pipe\n'


def test_info_without_shipped_weights(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(weights_mod, 'PRETRAINED_DIR', tmp_path)
    assert main(['info']) == 0
    out = capsys.readouterr().out
    for variant in ('acvnet_fast', 'acvnet'):
        assert f'{variant}: ' in out
    assert out.count('shipped weights  none (give --weights') == 2
    assert 'parameters       4,632,176\n' in out  # no refinement without weights
    assert main(['info', '--json']) == 0
    info = json.loads(capsys.readouterr().out)
    assert set(info['variants']) == {'acvnet_fast', 'acvnet'}
    fast = info['variants']['acvnet_fast']
    assert fast['parameters'] == sum(p.numel() for p in build_model('acvnet_fast').parameters())
    assert fast['default_weights'] is None and fast['metadata'] is None
    assert fast['full_refinement_parameters'] == 0


def test_info_with_shipped_weights(
    files: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    (tmp_path / 'acvnet_fast.safetensors').write_bytes(files['weights'].read_bytes())
    monkeypatch.setattr(weights_mod, 'PRETRAINED_DIR', tmp_path)
    assert main(['info']) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith('acvnet_fast: '))
    fast = lines[start:]
    assert '  shipped weights  test' in fast
    assert '  training data    random initialisation' in fast
    assert '  trained ranges   64 px (max disparity)' in fast
    assert 'full-resolution refinement' not in out  # the test weights have none
    assert 'SGBM fusion' not in out and 'validation' not in out  # nor a fusion or figures
    assert 'iterations' not in out  # raw metadata only with --json
    assert main(['info', '--json']) == 0
    meta = json.loads(capsys.readouterr().out)['variants']['acvnet_fast']['metadata']
    assert meta == {
        'variant': 'acvnet_fast',
        'max_disparity_px': 64,
        'training_data': 'random initialisation',
        'version': 'test',
        'extra': {'iterations': '0'},
    }


@pytest.mark.parametrize(('version', 'recipe', 'shown'), [
    ('v1+fullres2500+sgbm-blend', {'steps': 500, 'init_refinement': 'v1+fullres2000'},
     '10 steps; refinement 2,500 steps (the last 500 continuing v1+fullres2000)'),
    ('v1+fullres700', {'steps': 700}, '10 steps; refinement 700 steps'),
    ('v1', {'steps': 300}, '10 steps; refinement 300 steps'),  # written before the suffix
    ('v1', {}, '10 steps'),
])
def test_info_counts_every_refinement_step(
    version: str, recipe: dict[str, object], shown: str, *, tmp_path: Path,
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
) -> None:
    extra = {'total_iterations': '10'}
    if recipe:
        extra['full_refinement_recipe'] = json.dumps(recipe)
    save_weights(tmp_path / 'acvnet_fast.safetensors', build_model('acvnet_fast'),
                 WeightsMetadata('acvnet_fast', 192, 'synthetic', version, extra=extra))
    monkeypatch.setattr(weights_mod, 'PRETRAINED_DIR', tmp_path)
    assert main(['info']) == 0
    assert f'  training         {shown}\n' in capsys.readouterr().out


@pytest.mark.parametrize(('fusion', 'shown'), [
    (None, 'far choice and near blend over 16 measures fitted on 2 synthetic scenes'),
    ('{', 'far choice and near blend (unreadable: these weights do not load) fitted on 2'),
])
def test_info_names_the_fusions_measures(
    fusion: str | None, shown: str, *, tmp_path: Path, capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from acv_core.inference.fusion import FEATURE_NAMES, LogisticChoice, SgbmFusion

    count = len(FEATURE_NAMES)
    fitted = SgbmFusion((0.0,) * count, 0.0, (0.0,) * count, (1.0,) * count,
                        near=LogisticChoice((0.0,) * count, 0.0, (0.0,) * count, (1.0,) * count))
    extra = {'sgbm_fusion': fitted.to_json() if fusion is None else fusion,
             'sgbm_fusion_recipe': json.dumps({'scenes': 1, 'photographic_scenes': 1,
                                               'near_blend': True})}
    save_weights(tmp_path / 'acvnet_fast.safetensors', build_model('acvnet_fast'),
                 WeightsMetadata('acvnet_fast', 192, 'synthetic', 'v1', extra=extra))
    monkeypatch.setattr(weights_mod, 'PRETRAINED_DIR', tmp_path)
    assert main(['info']) == 0
    assert f'  SGBM fusion      {shown}' in capsys.readouterr().out


def test_info_counts_a_shipped_refinement(capsys: pytest.CaptureFixture[str]) -> None:
    from acv_core.nets.builder import count_parameters
    from acv_core.nets.refinement import FullResolutionRefinement

    assert main(['info', '--json']) == 0
    fast = json.loads(capsys.readouterr().out)['variants']['acvnet_fast']
    assert fast['full_refinement_parameters'] == count_parameters(
        FullResolutionRefinement(wide_correlations=True))  # the shipped layout
    assert main(['info']) == 0
    out = capsys.readouterr().out
    assert ('3,331,984 (without the half-resolution aggregation) + 48,250 in the '
            'full-resolution refinement') in out
    assert ('  SGBM fusion      far choice and near blend over 16 measures fitted on 48 '
            'synthetic scenes and kitti2012-train (43 pairs);') in out
    # the refinement's own validation, on the whole held-out frames, before the synthetic
    assert ('validation       kitti2012-val: EPE 1.05 px, D1 4.77 %, bad-3 5.02 %\n'
            '                   (before the refinement: EPE 1.58 px, D1 8.31 %, bad-3 8.72 %)\n'
            '  validation       synthetic validation, 16 pairs: EPE 5.54 px') in out
    assert '  refinement ' not in out  # trained on this network's output
    # ... which is the network without the aggregation: no caveat about figures measured with it
    assert '  aggregation ' not in out
    assert 'data licence     KITTI 2012, CC BY-NC-SA 3.0 (non-commercial)' in out
