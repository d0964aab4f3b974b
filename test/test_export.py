"""Export (ONNX, OpenVINO IR) and the runtime backends: the export-friendly forms equal the
ordinary ones, and ONNX Runtime and OpenVINO give PyTorch's disparities on a textured pair
through the same :class:`StereoMatcher` code (small sizes, so that the exports stay quick)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from acv_core.cli import main
from acv_core.datasets.synthetic import generate_pair
from acv_core.errors import InputError
from acv_core.inference import backends, quantize
from acv_core.inference.export import (
    INPUT_NAMES,
    import_openvino,
    normalised_input,
    padded_size,
    read_metadata,
    state_fingerprint,
)
from acv_core.inference.session import StereoMatcher, StereoResult
from acv_core.nets import heads, refinement, volumes
from acv_core.nets.builder import build_model

pytest.importorskip('onnxruntime')
pytest.importorskip('openvino')

SIZES = ((64, 96), (96, 160))
MAX_DISPARITY = 64


def test_export_forms_equal_the_ordinary_ones() -> None:
    generator = torch.Generator().manual_seed(0)
    left = torch.randn(2, 16, 6, 20, generator=generator)
    right = torch.randn(2, 16, 6, 20, generator=generator)
    ordinary = volumes.groupwise_correlation_volume(left, right, 8, 4)
    concat = volumes.concat_volume(left, right, 8)
    window = refinement._window_sum(left)
    logits = torch.randn(2, 1, 5, 6, 20, generator=generator)
    upsampled = heads.upsample_logits(logits, (10, 12, 40))
    assert not volumes.exporting()
    with volumes.export_forms():
        assert volumes.exporting()
        exported = volumes.groupwise_correlation_volume(left, right, 8, 4)
        concat_exported = volumes.concat_volume(left, right, 8)
        window_exported = refinement._window_sum(left)
        upsampled_exported = heads.upsample_logits(logits, (10, 12, 40))
    assert not volumes.exporting()
    assert exported.shape == ordinary.shape == (2, 4, 8, 6, 20)
    torch.testing.assert_close(exported, ordinary, rtol=0, atol=1e-6)
    torch.testing.assert_close(concat_exported, concat, rtol=0, atol=0)
    torch.testing.assert_close(window_exported, window, rtol=0, atol=1e-5)
    # trilinear, as a linear interpolation along the disparities and a bilinear one
    assert upsampled_exported.shape == upsampled.shape == (2, 10, 12, 40)
    torch.testing.assert_close(upsampled_exported, upsampled, rtol=0, atol=1e-5)
    # zeros left of the shift, as the definition says
    assert torch.all(exported[:, :, 5, :, :5] == 0)


@pytest.mark.parametrize('wide', (False, True))
def test_the_refinements_export_form_gives_its_stem_the_same_input(wide: bool) -> None:
    """Exported, the refinement correlates every warped view in one tensor; its stem's
    114 (or fewer) input channels are the ordinary forward's, in the same order; and its
    softmax-weighted sum of the candidates, spelled out, is the softmax's, also where the
    logits are far beyond what exp takes in float32 (a selection head of random weights)."""
    generator = torch.Generator().manual_seed(3)
    module = refinement.FullResolutionRefinement(wide_correlations=wide).eval()
    with torch.no_grad():
        module.select.weight.normal_(0.0, 2.0, generator=generator)
        module.select.bias.add_(200.0)  # the same softmax; exp(200) is inf in float32
    left = torch.randn(1, 3, 40, 72, generator=generator)
    right = torch.roll(left, shifts=-3, dims=3) + 0.05 * torch.randn(1, 3, 40, 72,
                                                                    generator=generator)
    disparity = 3.0 + torch.rand(1, 40, 72, generator=generator)
    confidence = torch.rand(1, 40, 72, generator=generator)
    seen: list[torch.Tensor] = []
    hook = module.stem.register_forward_pre_hook(lambda _m, args: seen.append(args[0]))
    with torch.no_grad():
        ordinary = module(left, right, disparity, confidence)
        with volumes.export_forms():
            exported = module(left, right, disparity, confidence)
    hook.remove()
    assert seen[0].shape == seen[1].shape == (1, module.stem[0].in_channels, 40, 72)
    torch.testing.assert_close(seen[1], seen[0], rtol=0, atol=1e-4)
    with torch.no_grad():
        logits = module.select(module.blocks(module.stem(seen[0])))
    assert logits.amin() > 100.0
    assert (logits.softmax(1).amax(1) < 0.9).float().mean() > 0.1  # mixtures, not one-hot
    # the residual head is zero: the output is the candidates' mixture, in their range
    assert torch.isfinite(exported).all() and exported.min() > 0.5 and exported.std() > 0.1
    torch.testing.assert_close(exported, ordinary, rtol=0, atol=1e-4)


def test_all_views_warped_in_one_sampling_equal_each_warped_alone() -> None:
    """The export form's one sampling of every view gives what :func:`warp_to_left` gives
    at each disparity map, zeros left of the image included."""
    generator = torch.Generator().manual_seed(4)
    right = torch.randn(2, 3, 9, 30, generator=generator)
    disparities = torch.rand(2, 5, 9, 30, generator=generator) * 12 - 1
    disparities[:, 0] = 40.0  # every pixel sampled left of the image: zeros
    together = refinement.warp_all_to_left(right, disparities)
    assert together.shape == (2, 3, 5, 9, 30)
    for k in range(5):
        alone = refinement.warp_to_left(right, disparities[:, k])
        torch.testing.assert_close(together[:, :, k], alone, rtol=0, atol=1e-5)
    assert torch.all(together[:, :, 0] == 0)


@pytest.fixture(scope='module')
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp('exports')


@pytest.fixture(scope='module')
def pairs() -> list[tuple[np.ndarray, np.ndarray]]:
    scenes = [generate_pair(11 + i, height=h, width=w, max_disparity_px=24.0)
              for i, (h, w) in enumerate(SIZES)]
    return [(s.left, s.right) for s in scenes]


@pytest.fixture(scope='module')
def torch_results(pairs: list[tuple[np.ndarray, np.ndarray]]) -> list[StereoResult]:
    matcher = StereoMatcher('acvnet_fast', device='cpu', precision='fp32',
                            max_disparity_px=MAX_DISPARITY, backend='torch')
    return [matcher.match(left, right) for left, right in pairs]


@pytest.mark.parametrize('backend', ('onnxruntime', 'openvino'))
def test_runtime_backends_match_pytorch(backend: str, cache: Path,
                                        pairs: list[tuple[np.ndarray, np.ndarray]],
                                        torch_results: list[StereoResult]) -> None:
    matcher = StereoMatcher('acvnet_fast', device='cpu', precision='fp32',
                            max_disparity_px=MAX_DISPARITY, backend=backend, cache_dir=cache)
    assert matcher.backend == backend and matcher.fusion is not None
    for (left, right), expected in zip(pairs, torch_results, strict=True):
        got = matcher.match(left, right)
        assert got.disparity.shape == left.shape[:2]
        assert float(np.abs(got.disparity - expected.disparity).mean()) <= 0.05
        assert float(np.abs(got.confidence - expected.confidence).mean()) <= 1e-3
        assert (got.valid != expected.valid).mean() <= 1e-3
        assert abs(got.sgbm_pixels - expected.sgbm_pixels) <= 0.002 * got.valid.size
        assert got.network_max_disparity_px == expected.network_max_disparity_px
    # computed in f32 (OpenVINO's own default on bf16 CPUs is bf16: docs/performance.md)
    details = matcher.backend_details()
    assert details['backend'] == backend and details['precision'] == 'fp32'
    assert details['inference_precision'] == ['f32'] and details['version'][0].isdigit()
    # input_scale and the rounding of the range go through the same session code
    left, right = pairs[1]
    scaled = matcher.match(left, right, input_scale=0.5, max_disparity_px=40)
    reference = StereoMatcher('acvnet_fast', device='cpu', precision='fp32',
                              backend='torch').match(
        left, right, input_scale=0.5, max_disparity_px=40)
    assert float(np.abs(scaled.disparity - reference.disparity).mean()) <= 0.05
    assert np.array_equal(scaled.valid, reference.valid) or (
        (scaled.valid != reference.valid).mean() <= 1e-3)
    # the exports are cached: a second matcher loads them and exports nothing
    again = StereoMatcher('acvnet_fast', device='cpu', precision='fp32',
                          max_disparity_px=MAX_DISPARITY, backend=backend, cache_dir=cache)
    repeat = again.match(*pairs[0])
    runtime = again._runtime
    assert runtime is not None and set(runtime.export_seconds.values()) == {0.0}
    assert np.array_equal(repeat.disparity, matcher.match(*pairs[0]).disparity)
    files = sorted(p.name for p in cache.iterdir() if p.suffix in ('.onnx', '.xml'))
    suffix = '.onnx' if backend == 'onnxruntime' else '-openvino'
    # one dynamic-size export served both sizes and input_scale: the first size exported
    # it, every other size only loaded it
    mine = [name for name in files if suffix in name and 'int8' not in name]
    assert len(mine) == 1 and '-dynamic-d192-' in mine[0], files
    first = matcher._runtime
    assert first is not None
    seconds = list(first.export_seconds.values())  # by padded size, in order of first use
    assert len(seconds) == len(SIZES) and seconds[0] > 0 and seconds[1:] == [0.0]


def test_int8_backend_quantises_the_export_and_stays_close(
        cache: Path, pairs: list[tuple[np.ndarray, np.ndarray]],
        torch_results: list[StereoResult]) -> None:
    """onnxruntime-int8: the cached file is the QDQ form of the fp32 export (int8 weights
    outside the layers kept fp32), its metadata names the recipe, and the disparities stay
    near PyTorch's (not equal: int8 rounding); openvino-int8 runs the same file."""
    import onnx

    from acv_core.inference.quantize import FP32_LAYERS, QUANTIZATION_RECIPE

    matcher = StereoMatcher('acvnet_fast', device='cpu', max_disparity_px=MAX_DISPARITY,
                            backend='onnxruntime-int8', cache_dir=cache)
    left, right = pairs[0]
    got = matcher.match(left, right)
    expected = torch_results[0]
    difference = float(np.abs(got.disparity - expected.disparity).mean())
    assert 0.0 < difference <= 1.5
    assert (got.valid != expected.valid).mean() <= 0.01
    files = [p for p in cache.iterdir() if QUANTIZATION_RECIPE in p.name]
    # one dynamic-size file, calibrated at the validation scenes' size, for every size
    assert len(files) == 1 and '-dynamic-d192-' in files[0].name and files[0].suffix == '.onnx'
    meta = read_metadata(files[0])
    assert meta['format'] == 'onnx-int8' and meta['quantization'] == QUANTIZATION_RECIPE
    assert (meta['height'], meta['calibration_size']) == ('dynamic', '256x512')
    assert meta['weights_sha256'] == state_fingerprint(matcher.model)
    graph = onnx.load(str(files[0])).graph
    producer = {out: node.op_type for node in graph.node for out in node.output}
    convs = [n for n in graph.node if n.op_type in ('Conv', 'ConvTranspose')]
    int8 = {n.name for n in convs if producer.get(n.input[1]) == 'DequantizeLinear'}
    first = {n.name for n in convs if any(f'/{layer}/' in n.name for layer in FP32_LAYERS)}
    grouped = {n.name for n in convs
               if any(a.name == 'group' and a.i > 1 for a in n.attribute)}
    assert len(int8) > len(convs) // 2 and first and grouped
    assert not int8 & (first | grouped)
    # transposed convolutions read int8 without a zero point where their input takes either
    # sign (OpenVINO runs them in int8 only so), uint8 after a ReLU
    zero_points = {i.name: onnx.numpy_helper.to_array(i) for i in graph.initializer}
    dequantise = {n.output[0]: n for n in graph.node if n.op_type == 'DequantizeLinear'}
    quantise = {n.output[0]: n for n in graph.node if n.op_type == 'QuantizeLinear'}
    transposed = [n for n in convs if n.op_type == 'ConvTranspose']
    signs = set()
    for node in transposed:
        dq = dequantise[node.input[0]]
        zero_point = zero_points[dq.input[2]]
        after_relu = producer[quantise[dq.input[0]].input[0]] == 'Relu'
        assert zero_point.dtype == (np.uint8 if after_relu else np.int8), node.name
        assert after_relu or int(zero_point) == 0
        signs.add(after_relu)
    # two in each hourglass: the attention branch's, and the half-resolution aggregation's
    # where the network has it (the shipped one does not)
    hourglasses = 2 if getattr(matcher.model, 'half_aggregation', True) else 1
    assert len(transposed) == 2 * hourglasses and signs == {True, False}
    # matrix products: the projections (weight operands) int8, the attention's products of
    # two activations fp32
    initialised = {i.name for i in graph.initializer}
    by_output = {out: node for node in graph.node for out in node.output}
    weighted, products = [], []
    for node in graph.node:
        if node.op_type == 'MatMul':
            sources = [by_output.get(name) for name in node.input]
            quantised = [s is not None and s.op_type == 'DequantizeLinear' for s in sources]
            has_weight = any(s is not None and s.op_type == 'DequantizeLinear'
                             and s.input[0] in initialised for s in sources)
            (weighted if has_weight else products).append(node.name)
            assert all(quantised) if has_weight else not any(quantised), node.name
    assert len(weighted) == hourglasses and len(products) == 2 * hourglasses
    ov = import_openvino()
    ov_model = ov.Core().read_model(str(files[0]))
    ov_model.reshape({name: [1, 3, *SIZES[0]] for name in INPUT_NAMES})
    compiled = ov.Core().compile_model(ov_model, 'CPU', {'INFERENCE_NUM_THREADS': 1,
                                                         'INFERENCE_PRECISION_HINT': 'f32'})
    runs = [op.get_rt_info()['runtimePrecision'].astype(str)
            for op in compiled.get_runtime_model().get_ops()
            if op.get_rt_info()['layerType'].astype(str) == 'Deconvolution']
    assert len(runs) == 2 * hourglasses and all(run.lower() in ('i8', 'u8') for run in runs), runs
    # the cache holds it: a second matcher loads it and quantises nothing
    again = StereoMatcher('acvnet_fast', device='cpu', max_disparity_px=MAX_DISPARITY,
                          backend='onnxruntime-int8', cache_dir=cache)
    assert np.array_equal(again.match(left, right).disparity, got.disparity)
    runtime = again._runtime
    assert runtime is not None and set(runtime.export_seconds.values()) == {0.0}
    assert again.backend_details()['inference_precision'] == ['int8']
    # OpenVINO runs the same file: nothing quantised afresh, int8 rounding alike
    vino = StereoMatcher('acvnet_fast', device='cpu', max_disparity_px=MAX_DISPARITY,
                         backend='openvino-int8', cache_dir=cache)
    assert vino.precision == 'fp32'
    by_openvino = vino.match(left, right)
    runtime = vino._runtime
    assert runtime is not None and set(runtime.export_seconds.values()) == {0.0}
    assert [p for p in cache.iterdir() if QUANTIZATION_RECIPE in p.name] == files
    details = vino.backend_details()
    assert details['backend'] == 'openvino-int8' and details['inference_precision'] == ['int8']
    assert float(np.abs(by_openvino.disparity - got.disparity).mean()) <= 0.1
    # another size: a session of the same file, nothing quantised
    other = vino.match(*pairs[1])
    assert other.disparity.shape == pairs[1][0].shape[:2]
    assert float(np.abs(other.disparity - torch_results[1].disparity).mean()) <= 1.5
    assert list(runtime.export_seconds.values()) == [0.0, 0.0]
    assert [p for p in cache.iterdir() if QUANTIZATION_RECIPE in p.name] == files
    assert 0.0 < float(np.abs(by_openvino.disparity - expected.disparity).mean()) <= 1.5
    assert (by_openvino.valid != expected.valid).mean() <= 0.01


def test_int8_quantisation_refuses_without_the_memory_it_needs(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        pairs: list[tuple[np.ndarray, np.ndarray]]) -> None:

    info = tmp_path / 'meminfo'
    info.write_text('MemTotal:       24000000 kB\nMemFree:  1000 kB\n'
                    'MemAvailable:    2000000 kB\n')
    assert quantize.available_memory_bytes(info) == 2_048_000_000
    quantize.check_quantization_memory(64, 96, meminfo=info)  # about 0.14 GB
    with pytest.raises(InputError, match=r'^int8 quantisation at 384x1248 needs about 11\.0 GB '
                                         r'of memory and 2\.0 GB is available: use backend '):
        quantize.check_quantization_memory(384, 1248, meminfo=info)
    assert quantize.available_memory_bytes(tmp_path / 'absent') is None
    quantize.check_quantization_memory(384, 1248, meminfo=tmp_path / 'absent')  # unknown: on
    # a matcher's first pair: the one-line error before quantising, no int8 file written
    info.write_text('MemAvailable:      100000 kB\n')
    monkeypatch.setattr(quantize, '_MEMINFO', info)
    cache = tmp_path / 'cache'
    for backend in backends.INT8_BACKENDS:
        matcher = StereoMatcher('acvnet_fast', device='cpu', max_disparity_px=MAX_DISPARITY,
                                backend=backend, cache_dir=cache)
        with pytest.raises(InputError, match=r'int8 quantisation at 256x512 needs about 3\.0 GB'):
            matcher.match(*pairs[0])
    assert not [p for p in cache.iterdir() if quantize.QUANTIZATION_RECIPE in p.name]


def test_acvnet_exports_too(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = build_model('acvnet', max_disparity_px=64).eval()
    scene = generate_pair(5, height=64, width=64, max_disparity_px=16.0)
    expected = StereoMatcher(model=model, device='cpu', precision='fp32', optimize=False).match(
        scene.left, scene.right, max_disparity_px=64)
    got = StereoMatcher(model=model, device='cpu', backend='onnxruntime',
                        cache_dir=tmp_path).match(scene.left, scene.right, max_disparity_px=64)
    assert float(np.abs(got.disparity - expected.disparity).mean()) <= 0.05


def test_export_command_writes_metadata(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                        ) -> None:
    target = tmp_path / 'fast.onnx'
    assert main(['export', '--format', 'onnx', '--output', str(target), '--height', '50',
                 '--width', '90', '--max-disparity', '64']) == 0
    assert 'left/right float32 1x3x64x96' in capsys.readouterr().out
    meta = read_metadata(target)
    assert (meta['variant'], meta['height'], meta['width']) == ('acvnet_fast', '64', '96')
    assert meta['max_disparity_px'] == '192'  # the range the shipped weights run at
    assert meta['requested_max_disparity_px'] == '64' and meta['full_refinement'] == 'true'
    matcher = StereoMatcher('acvnet_fast', device='cpu')
    assert meta['weights_sha256'] == state_fingerprint(matcher.model)
    assert main(['export', '--format', 'openvino', '--output', str(tmp_path / 'x.onnx')]) == 2
    assert main(['export', '--format', 'onnx-int8', '--output', str(tmp_path / 'x.xml')]) == 2
    quantised = tmp_path / 'fast-int8.onnx'
    assert main(['export', '--format', 'onnx-int8', '--output', str(quantised), '--height', '50',
                 '--width', '90', '--max-disparity', '64']) == 0
    meta = read_metadata(quantised)
    assert meta['format'] == 'onnx-int8' and meta['height'] == '64'
    assert meta['calibration_size'] == '64x96'  # a fixed-size file: at its own size
    assert meta['requested_max_disparity_px'] == '64' and 'quantization' in meta


def test_a_dynamic_size_export_gives_the_networks_values_at_every_size(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    """``export --dynamic-size``: one file, free dimensions ``height`` and ``width``, run
    directly by ONNX Runtime and OpenVINO at sizes other than the traced one, each equal to
    PyTorch's forward at that size."""
    import onnxruntime as ort

    from acv_core.inference.export import (
        DYNAMIC_TRACE_SIZE,
        ExportedNetwork,
        openvino_core,
    )
    from acv_core.training.data import normalise_image

    target = tmp_path / 'any.onnx'
    assert main(['export', '--format', 'onnx', '--output', str(target), '--dynamic-size',
                 '--max-disparity', '64']) == 0
    assert 'float32 1x3xHxW (H, W multiples of 32)' in capsys.readouterr().out
    meta = read_metadata(target)
    assert (meta['height'], meta['width']) == ('dynamic', 'dynamic')
    assert meta['traced_size'] == 'x'.join(map(str, DYNAMIC_TRACE_SIZE))
    matcher = StereoMatcher('acvnet_fast', device='cpu', precision='fp32', optimize=False)
    forward = ExportedNetwork(matcher.model, 192).eval()
    session = ort.InferenceSession(str(target), providers=['CPUExecutionProvider'])
    assert session.get_inputs()[0].shape == [1, 3, 'height', 'width']
    core = openvino_core()
    for height, width in ((64, 96), (96, 320)):
        scene = generate_pair(40 + height, height=height, width=width, max_disparity_px=24.0)
        left, right = (normalise_image(view)[None] for view in (scene.left, scene.right))
        with torch.inference_mode(), volumes.export_forms():
            expected = forward(left, right)[0].numpy()
        got = session.run(None, {'left': left.numpy(), 'right': right.numpy()})[0]
        assert got.shape == (1, height, width)
        assert float(np.abs(got - expected).mean()) <= 1e-3
        model = core.read_model(str(target))
        model.reshape({'left': [1, 3, height, width], 'right': [1, 3, height, width]})
        request = core.compile_model(model, 'CPU', {'INFERENCE_PRECISION_HINT': 'f32'}
                                     ).create_infer_request()
        request.infer({0: left.numpy(), 1: right.numpy()})
        assert float(np.abs(request.get_output_tensor(0).data - expected).mean()) <= 1e-3
    assert main(['export', '--format', 'onnx', '--output', str(target), '--dynamic-size',
                 '--height', '64']) == 2
    assert 'leave out --height and --width' in capsys.readouterr().err
    # the int8 form of a dynamic-size export (calibrated at 256x512: the backends test it)
    calls: list[dict[str, object]] = []
    monkeypatch.setattr(quantize, 'export_int8', lambda *a, **k: calls.append(k) or {})
    assert main(['export', '--format', 'onnx-int8', '--output', str(target),
                 '--dynamic-size']) == 0
    assert len(calls) == 1 and calls[0]['dynamic_size'] is True
    assert (calls[0]['height'], calls[0]['width']) == DYNAMIC_TRACE_SIZE


def test_backend_choice(monkeypatch: pytest.MonkeyPatch) -> None:
    cpu = torch.device('cpu')
    installed = backends.available_backends()
    assert backends.resolve_backend('auto', cpu, 'fp32') == next(
        b for b in backends.AUTO_ORDER if b in installed)
    assert backends.resolve_backend('auto', cpu, 'bf16') == 'torch'
    assert backends.resolve_backend('auto', torch.device('cuda'), 'fp16') == 'torch'
    assert backends.resolve_backend('auto', torch.device('cuda'), 'bf16') == 'torch'
    with pytest.raises(InputError, match='unknown backend'):
        backends.resolve_backend('tensorrt', cpu, 'fp32')
    assert backends.resolve_backend('openvino', cpu, 'bf16') == 'openvino'
    for backend in ('onnxruntime', 'onnxruntime-int8'):
        with pytest.raises(InputError, match=f"'{backend}' computes in fp32 only"):
            backends.resolve_backend(backend, cpu, 'bf16')
    with pytest.raises(InputError, match="'openvino' computes in fp32 or bf16 only"):
        backends.resolve_backend('openvino', cpu, 'fp16')
    with pytest.raises(InputError, match='on the CPU'):
        backends.resolve_backend('onnxruntime', torch.device('cuda'), 'fp32')
    assert {'onnxruntime-int8', 'openvino-int8'} <= set(installed)
    assert not set(backends.INT8_BACKENDS) & set(backends.AUTO_ORDER)  # less accurate
    with pytest.raises(InputError, match="'openvino-int8' computes in fp32 only"):
        backends.resolve_backend('openvino-int8', cpu, 'bf16')
    # openvino-int8 needs ONNX Runtime too: its quantiser makes the file
    real_find_spec = backends.importlib.util.find_spec
    monkeypatch.setattr(backends.importlib.util, 'find_spec', lambda name, *a: (
        None if name == 'onnxruntime' else real_find_spec(name, *a)))
    assert backends.available_backends() == ('torch', 'openvino')
    with pytest.raises(InputError, match="'openvino-int8' needs the openvino and onnxruntime "):
        backends.resolve_backend('openvino-int8', cpu, 'fp32')
    monkeypatch.undo()
    # the node's parameter takes every backend there is
    from acv_ros.params import BACKEND_CHOICES

    assert BACKEND_CHOICES == backends.BACKENDS
    # on a CPU with fast bf16, precision 'auto' is bf16 where the backend computes in it
    from acv_core.inference import session

    monkeypatch.setattr(session, 'cpu_has_fast_bf16', lambda: True)
    monkeypatch.setattr(backends, 'cpu_has_fast_int8', lambda: False)
    for backend, precision in (('torch', 'bf16'), ('openvino', 'bf16'),
                               ('onnxruntime', 'fp32'), ('onnxruntime-int8', 'fp32'),
                               ('openvino-int8', 'fp32'), ('auto', 'bf16')):
        matcher = StereoMatcher('acvnet_fast', device='cpu', backend=backend)
        assert matcher.precision == precision, backend
        if backend == 'auto':
            assert matcher.backend == 'torch'
    with pytest.raises(InputError, match="'onnxruntime' computes in fp32 only"):
        StereoMatcher('acvnet_fast', device='cpu', backend='onnxruntime', precision='bf16')
    # and fp32 on one without
    monkeypatch.setattr(session, 'cpu_has_fast_bf16', lambda: False)
    for backend in ('torch', 'openvino', 'auto'):
        assert StereoMatcher('acvnet_fast', device='cpu', backend=backend).precision == 'fp32'
    assert StereoMatcher('acvnet_fast', device='cpu', backend='auto').backend == next(
        b for b in backends.AUTO_ORDER if b in installed)
    # with AVX2 or int8 dot products, auto's own choice of precision runs OpenVINO's int8, and a
    # precision asked for is kept
    monkeypatch.setattr(backends, 'cpu_has_fast_int8', lambda: True)
    for fast_bf16 in (True, False):
        monkeypatch.setattr(session, 'cpu_has_fast_bf16', lambda fast=fast_bf16: fast)
        matcher = StereoMatcher('acvnet_fast', device='cpu', backend='auto')
        assert (matcher.backend, matcher.precision) == ('openvino-int8', 'fp32')
        assert backends.resolve_backend('auto', cpu, 'bf16' if fast_bf16 else 'fp32',
                                        automatic_precision=True) == 'openvino-int8'
    for precision, expected in (('fp32', backends.AUTO_ORDER[0]), ('bf16', 'torch')):
        matcher = StereoMatcher('acvnet_fast', device='cpu', backend='auto',
                                precision=precision)
        assert (matcher.backend, matcher.precision) == (expected, precision)
    assert backends.resolve_backend('auto', torch.device('cuda'), 'fp16',
                                    automatic_precision=True) == 'torch'


def test_cpu_flags(tmp_path: Path) -> None:
    info = tmp_path / 'cpuinfo'
    info.write_text('processor\t: 0\nflags\t\t: fpu sse2 avx2 fma avx512_vnni\n\n'
                    'processor\t: 1\nflags\t\t: fpu\n')
    assert backends.cpu_flags(info) == frozenset({'fpu', 'sse2', 'avx2', 'fma', 'avx512_vnni'})
    assert backends.cpu_has_fast_int8(info)
    info.write_text('flags\t\t: fpu avx2 fma\n')  # AVX2 without VNNI: int8 measured faster too
    assert backends.cpu_has_fast_int8(info)
    info.write_text('flags\t\t: fpu sse2 avx fma\n')
    assert not backends.cpu_has_fast_int8(info)
    info.write_text('Features\t: fp asimd\n')  # Arm: int8 unmeasured
    assert backends.cpu_flags(info) == frozenset({'fp', 'asimd'})
    assert not backends.cpu_has_fast_int8(info)
    assert backends.cpu_flags(tmp_path / 'absent') is None
    assert not backends.cpu_has_fast_int8(tmp_path / 'absent')


def test_openvino_bf16_keeps_the_stage_inputs_in_f32(
        cache: Path, pairs: list[tuple[np.ndarray, np.ndarray]],
        torch_results: list[StereoResult]) -> None:
    """OpenVINO in bf16: its convolutions in bf16, the arithmetic that makes their inputs
    (warps, correlations, volumes) in f32, and the disparities close to PyTorch fp32's."""
    from acv_core.inference.export import openvino_core
    from acv_core.inference.session import cpu_has_fast_bf16

    matcher = StereoMatcher('acvnet_fast', device='cpu', precision='bf16',
                            max_disparity_px=MAX_DISPARITY, backend='openvino', cache_dir=cache)
    left, right = pairs[1]
    got = matcher.match(left, right)
    expected = torch_results[1]
    assert matcher.precision == 'bf16'
    # what the plugin computes in: bf16 where the CPU has it, else it falls back to f32
    native = 'bf16' if cpu_has_fast_bf16() else 'f32'
    assert matcher.backend_details()['inference_precision'] == [native]
    assert float(np.abs(got.disparity - expected.disparity).mean()) <= 0.05
    # the confidence's upsampling is an Interpolate, which the plugin always runs in bf16
    assert float(np.abs(got.confidence - expected.confidence).mean()) <= 0.02
    assert (got.valid != expected.valid).mean() <= 1e-3
    # the outputs kept in f32: each stage's input, none of them a convolution's own output
    runtime = matcher._runtime
    assert runtime is not None
    (key,) = runtime._sessions
    path = runtime.model_path(key[2])
    assert key[:2] == (96, 160)  # a multiple of the stride: the session runs the pair as it is
    model = openvino_core().read_model(str(path))
    model.reshape({name: [1, 3, 96, 160] for name in ('left', 'right')})
    found = backends.stage_inputs(model)
    shapes = {tuple(v.get_shape()) for v in found}
    assert (1, 114, 96, 160) in shapes  # the full-resolution refinement's stem input
    assert (2, 3, 96, 160) in shapes  # both views, batched for the feature trunk
    assert any(len(shape) == 5 for shape in shapes)  # the cost volumes
    kinds = {v.get_node().get_type_name() for v in found}
    assert not kinds & {'Convolution', 'GroupConvolution', 'Relu', 'PRelu'}
    assert len(found) == len({(v.get_node().get_friendly_name(), v.get_index())
                              for v in found})
    if native == 'bf16':
        # without them the plugin lowers the warps' coordinates too, and it shows
        views = [normalised_input(x)[None] for x in (left, right)]
        reference = backends._Session('openvino', path, 2, (96, 160), 'fp32').run(*views)[0]
        kept = backends._Session('openvino', path, 2, (96, 160), 'bf16').run(*views)[0]
        request = openvino_core().compile_model(model, 'CPU', {
            'INFERENCE_NUM_THREADS': 2, 'INFERENCE_PRECISION_HINT': 'bf16'}
        ).create_infer_request()
        request.infer({0: views[0], 1: views[1]})
        lowered = np.asarray(request.get_output_tensor(0).data)
        error_kept = float(np.abs(kept - reference).mean())
        error_lowered = float(np.abs(lowered - reference).mean())
        assert error_kept < 0.5 * error_lowered, (error_kept, error_lowered)


def test_cache_folder(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv(backends.CACHE_ENV, str(tmp_path / 'mine'))
    assert backends.cache_dir() == tmp_path / 'mine'
    monkeypatch.delenv(backends.CACHE_ENV)
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path))
    assert backends.cache_dir() == tmp_path / 'acv_stereo'
    path = backends.cache_path(tmp_path, 'acvnet_fast', 'ab' * 32, (64, 96, 192), 'openvino')
    assert path.suffix == '.xml' and 'openvino' in path.name and '64x96-d192' in path.name
    path = backends.cache_path(tmp_path, 'acvnet_fast', 'ab' * 32, (None, None, 192),
                               'onnxruntime')
    assert path.name.startswith('acvnet_fast-abababababababab-dynamic-d192-torch')
    model = build_model('acvnet_fast', max_disparity_px=64)
    assert padded_size(model, 50, 90) == (64, 96)
    other = build_model('acvnet_fast', max_disparity_px=64)
    assert state_fingerprint(model) != state_fingerprint(other)  # different random weights


def test_openvino_is_imported_with_its_telemetry_off(monkeypatch: pytest.MonkeyPatch) -> None:
    """OpenVINO's converter would report usage over the network without the opt-out."""
    from acv_core.inference.export import import_openvino

    monkeypatch.setenv('OPENVINO_TELEMETRY_OPTOUT', '0')
    module = import_openvino()
    assert os.environ['OPENVINO_TELEMETRY_OPTOUT'] == '1'
    assert hasattr(module, 'convert_model')


_SIGNAL_AFTER_TWO_SESSIONS = """
import gc, os, signal, sys, tempfile
from pathlib import Path
import numpy as np
from acv_core.inference import backends
from acv_core.inference.export import INPUT_NAMES, import_openvino
ov = import_openvino()
from openvino import opset13 as ops
folder = Path(tempfile.mkdtemp())
views = [ops.parameter([1, 3, -1, -1], np.float32, name=name) for name in INPUT_NAMES]
difference = ops.reduce_mean(ops.subtract(*views), [1], False)
ov.save_model(ov.Model([difference, ops.relu(difference)], views), str(folder / 'm.xml'))
x = np.ones((1, 3, 8, 16), np.float32)
first = backends._Session('openvino', folder / 'm.xml', 1, (8, 16))
first.run(x, x)
second = backends._Session('openvino', folder / 'm.xml', 1, (16, 16))
second.run(np.ones((1, 3, 16, 16), np.float32), np.zeros((1, 3, 16, 16), np.float32))
del first; gc.collect()
del second; gc.collect()
caught = []
signal.signal(signal.SIGINT, lambda *_: caught.append(signal.SIGINT))
os.kill(os.getpid(), signal.SIGINT)
print('handled', len(caught))
"""


def test_a_signal_after_openvino_sessions_came_and_went_is_handled() -> None:
    """Two OpenVINO sessions (a size change), both gone, then Ctrl-C: the Python handler runs
    and the process goes on. With a Core per session OpenVINO's CPU plugin left the main
    thread a freed signal stack and this died with SIGSEGV (export.openvino_core)."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, '-c', _SIGNAL_AFTER_TWO_SESSIONS],
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-2000:])
    assert proc.stdout.strip().splitlines()[-1] == 'handled 1'
