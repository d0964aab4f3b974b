"""StereoMatcher: input validation, normalisation, device/precision choice, scaling."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from acv_core.errors import DeviceError, InputError
from acv_core.inference import session as session_mod
from acv_core.inference.session import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    StereoMatcher,
    StereoResult,
    cpu_has_fast_bf16,
    resolve_device,
    resolve_precision,
)
from acv_core.inference.weights import WeightsMetadata, save_weights
from acv_core.nets.builder import StereoOutput, build_model

HEIGHT, WIDTH = 32, 64  # the smallest size the networks take: keeps the tests fast
MAX_DISP = 64
CPU = torch.device('cpu')


def _pair(
    seed: int = 0, dtype: type = np.uint8, size: tuple[int, int] = (HEIGHT, WIDTH)
) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    left = rng.integers(0, 256, size=(*size, 3), dtype=np.uint8)
    right = np.roll(left, -4, axis=1)
    if dtype is np.uint16:
        return left.astype(np.uint16) * 257, right.astype(np.uint16) * 257
    return left, right


@pytest.fixture(scope='module')
def matcher() -> StereoMatcher:
    torch.manual_seed(0)
    model = build_model('acvnet_fast', max_disparity_px=MAX_DISP)
    return StereoMatcher(model=model, device='cpu', precision='fp32', max_disparity_px=MAX_DISP)


# -- results -----------------------------------------------------------------------------


def test_result_types_and_ranges(matcher: StereoMatcher) -> None:
    left, right = _pair()
    result = matcher.match(left, right)
    assert isinstance(result, StereoResult)
    assert result.disparity.shape == (HEIGHT, WIDTH) and result.disparity.dtype == np.float32
    assert result.confidence.shape == (HEIGHT, WIDTH) and result.confidence.dtype == np.float32
    assert result.valid.shape == (HEIGHT, WIDTH) and result.valid.dtype == np.bool_
    assert np.isfinite(result.disparity).all()
    assert (result.confidence >= 0).all() and (result.confidence <= 1).all()
    assert (result.disparity[result.valid] <= MAX_DISP).all()
    assert result.max_disparity_px == float(MAX_DISP)
    assert result.inference_ms > 0
    assert matcher.variant == 'acvnet_fast'
    assert matcher.device == CPU and matcher.precision == 'fp32'


def test_colour_orders_mono_and_uint16_agree(matcher: StereoMatcher) -> None:
    left, right = _pair()
    rgb = matcher.match(left, right)
    bgr = matcher.match(left[..., ::-1], right[..., ::-1], color_order='bgr')
    np.testing.assert_array_equal(rgb.disparity, bgr.disparity)
    left16, right16 = _pair(dtype=np.uint16)
    deep = matcher.match(left16, right16)
    np.testing.assert_allclose(rgb.disparity, deep.disparity, atol=1e-4)
    gray_l, gray_r = left[..., 1], right[..., 1]
    mono = matcher.match(gray_l, gray_r)
    assert mono.disparity.shape == (HEIGHT, WIDTH) and np.isfinite(mono.disparity).all()
    # Mono (H x W or H x W x 1) is the grey value in all three channels.
    replicated = matcher._to_tensor(np.repeat(gray_l[..., None], 3, 2), 'rgb')
    assert torch.equal(matcher._to_tensor(gray_l, 'rgb'), replicated)
    assert torch.equal(matcher._to_tensor(gray_l[..., None], 'bgr'), replicated)


def test_normalisation_matches_the_official_code(matcher: StereoMatcher) -> None:
    left, _ = _pair()
    got = matcher._to_tensor(left, 'rgb')
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    # torchvision ToTensor + Normalize: /255, then (x - mean) / std.
    expected = (torch.from_numpy(left).permute(2, 0, 1)[None].float() / 255 - mean) / std
    assert got.shape == (1, 3, HEIGHT, WIDTH) and got.is_contiguous()
    torch.testing.assert_close(got, expected, rtol=0, atol=0)
    floats = matcher._to_tensor(left.astype(np.float32) / 255, 'rgb')
    torch.testing.assert_close(floats, expected, rtol=0, atol=1e-6)
    gray = matcher._to_tensor(left[..., 0], 'rgb')
    for channel in range(3):
        raw = (torch.from_numpy(left[..., 0]).float() / 255 - IMAGENET_MEAN[channel]) / (
            IMAGENET_STD[channel]
        )
        torch.testing.assert_close(gray[0, channel], raw, rtol=0, atol=1e-6)
    uint16 = matcher._to_tensor(left.astype(np.uint16) * 257, 'rgb')
    torch.testing.assert_close(uint16, expected, rtol=0, atol=1e-6)


def test_max_disparity_per_call_and_at_runtime(matcher: StereoMatcher) -> None:
    left, right = _pair()
    small = matcher.match(left, right, max_disparity_px=16)
    assert small.max_disparity_px == 16.0
    assert (small.disparity[small.valid] <= 16).all()
    original = matcher.max_disparity_px
    try:
        matcher.max_disparity_px = 32
        assert matcher.match(left, right).max_disparity_px == 32.0
    finally:
        matcher.max_disparity_px = original


def test_input_scale_returns_input_resolution(matcher: StereoMatcher) -> None:
    left, right = _pair(size=(64, 96))
    result = matcher.match(left, right, input_scale=0.5)
    assert result.disparity.shape == (64, 96)
    assert result.confidence.shape == (64, 96)
    assert (result.disparity[result.valid] <= MAX_DISP).all()


def test_the_network_runs_over_a_range_it_was_trained_at(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int | None] = []

    def fake_run_network(
        model: nn.Module, left: Tensor, right: Tensor, *, max_disparity_px: int | None = None
    ) -> StereoOutput:
        calls.append(max_disparity_px)
        batch, _, height, width = left.shape
        disparity = torch.full((batch, height, width), 50.0)
        disparity[:, :, : width // 2] = 100.0
        return StereoOutput(disparity, torch.ones_like(disparity), disparity <= 192.0)

    model = build_model('acvnet_fast', max_disparity_px=64)
    plain = tmp_path / 'plain.safetensors'
    save_weights(plain, model, WeightsMetadata('acvnet_fast', 192, 'synthetic', 'v1'))
    ranged = tmp_path / 'ranged.safetensors'
    save_weights(ranged, model, WeightsMetadata('acvnet_fast', 192, 'synthetic', 'v2',
                                                extra={'disparity_ranges': '64,128,192'}))
    monkeypatch.setattr(session_mod, 'run_network', fake_run_network)
    left, right = _pair(size=(64, 96))
    # Weights trained at 192 px only: any request up to 192 px runs over all of it ...
    single = StereoMatcher(weights=plain, device='cpu', precision='fp32', max_disparity_px=64)
    assert single.trained_ranges == (192,)
    result = single.match(left, right)
    assert calls == [192]
    # ... and what lies beyond the request is still invalid.
    assert result.max_disparity_px == 64.0
    assert result.network_max_disparity_px == 192.0
    assert result.valid[:, -40:].all() and not result.valid[:, :40].any()
    result = single.match(left, right, max_disparity_px=256)
    assert calls[-1] == 256  # beyond the trained range: the request (rounded by the network)
    assert result.network_max_disparity_px == 256.0
    # At half scale the request is 32 network pixels: still the trained 192, which covers
    # 384 input pixels.
    result = single.match(left, right, input_scale=0.5)
    assert calls[-1] == 192
    assert result.network_max_disparity_px == 384.0
    # Which requests run the network beyond the widest trained range, and what is said of it
    assert single.beyond_trained_range(192) is None
    assert single.beyond_trained_range(384, 0.5) is None
    assert single.beyond_trained_range(96, 2.0) is None
    assert single.beyond_trained_range(256) == (
        'max_disparity 256 px at input_scale 1 runs the network over 256 px, beyond the 192 '
        'px its weights were trained over: disparities above 192 px are extrapolated')
    assert single.beyond_trained_range(100, 2.0) == (
        'max_disparity 100 px at input_scale 2 runs the network over 200 px, beyond the 192 '
        'px its weights were trained over: disparities above 96 px are extrapolated')
    single.input_scale = 2.0  # the default scale is the matcher's
    assert '200 px' in (single.beyond_trained_range(100) or '')
    single.input_scale = 1.0
    with pytest.raises(InputError, match='input_scale must be in'):
        single.beyond_trained_range(64, 3.0)
    # Weights trained at several ranges run at the smallest that covers the request.
    multi = StereoMatcher(weights=ranged, device='cpu', precision='fp32', max_disparity_px=64)
    assert multi.trained_ranges == (64, 128, 192)
    assert [multi.network_disparity_px(d) for d in (1, 64, 65, 128, 150, 192, 200)] == [
        64, 64, 128, 128, 192, 192, 200]
    result = multi.match(left, right, max_disparity_px=96)
    assert calls[-1] == 128
    assert (result.max_disparity_px, result.network_max_disparity_px) == (96.0, 128.0)
    # A network given without weights: the range it was built for; official checkpoints
    # (no metadata) were trained at 192 px.
    built = StereoMatcher(model=build_model('acvnet_fast', max_disparity_px=128),
                          device='cpu', precision='fp32')
    assert built.trained_ranges == (128,) and built.network_disparity_px(64) == 128
    assert session_mod._trained_ranges('acvnet', None, None) == (192,)
    broken = WeightsMetadata('acvnet_fast', 192, 'x', 'v', extra={'disparity_ranges': 'a,b'})
    assert session_mod._trained_ranges('acvnet_fast', broken, None) == (192,)
    assert broken.disparity_ranges == (192,)
    listed = WeightsMetadata('acvnet_fast', 192, 'x', 'v', extra={'disparity_ranges': '128,64'})
    assert listed.disparity_ranges == (64, 128)


def test_input_scale_rescales_disparity(monkeypatch: pytest.MonkeyPatch) -> None:
    """Network runs at half size; its 10 px (and 40 px) come back as 20 px (and 80 px)."""
    calls: list[dict[str, Any]] = []

    def fake_run_network(
        model: nn.Module, left: Tensor, right: Tensor, *, max_disparity_px: int | None = None
    ) -> StereoOutput:
        calls.append({'shape': tuple(left.shape), 'max_disparity_px': max_disparity_px})
        batch, _, height, width = left.shape
        disparity = torch.full((batch, height, width), 10.0)
        disparity[:, :, : width // 2] = 40.0
        confidence = torch.full((batch, height, width), 0.75)
        valid = disparity <= float(max_disparity_px or 0)
        return StereoOutput(disparity, confidence, valid)

    monkeypatch.setattr(session_mod, 'run_network', fake_run_network)
    matcher = StereoMatcher(
        model=nn.Identity(), device='cpu', precision='fp32', max_disparity_px=64
    )
    left, right = _pair(size=(64, 96))
    result = matcher.match(left, right, input_scale=0.5)
    assert calls == [{'shape': (1, 3, 32, 48), 'max_disparity_px': 32}]
    # The network rounds 32 up to its 64-px step: 128 input pixels.
    assert result.network_max_disparity_px == 128.0
    np.testing.assert_allclose(result.disparity[:, -20:], 20.0)
    np.testing.assert_allclose(result.disparity[:, :20], 80.0)
    np.testing.assert_allclose(result.confidence, 0.75)
    # 80 px exceeds the requested 64 px: invalid; 20 px is valid.
    assert result.valid[:, -20:].all() and not result.valid[:, :20].any()
    # Full scale passes the request through unchanged.
    matcher.match(left, right, max_disparity_px=48)
    assert calls[-1] == {'shape': (1, 3, 64, 96), 'max_disparity_px': 48}


def test_input_scale_above_one_enlarges_bicubically(monkeypatch: pytest.MonkeyPatch) -> None:
    """At 2 the network sees a bicubic enlargement over twice the range; its 10 px come back
    as 5 px of the input."""
    seen: list[Tensor] = []

    def fake_run_network(
        model: nn.Module, left: Tensor, right: Tensor, *, max_disparity_px: int | None = None
    ) -> StereoOutput:
        seen.append(left.clone())
        batch, _, height, width = left.shape
        disparity = torch.full((batch, height, width), 10.0)
        disparity[:, :, : width // 2] = 160.0
        return StereoOutput(disparity, torch.full_like(disparity, 0.5),
                            disparity <= float(max_disparity_px or 0))

    monkeypatch.setattr(session_mod, 'run_network', fake_run_network)
    matcher = StereoMatcher(model=nn.Identity(), device='cpu', precision='fp32',
                            max_disparity_px=64, input_scale=2.0)
    left, right = _pair(size=(40, 56))
    result = matcher.match(left, right)
    assert seen[0].shape == (1, 3, 80, 112)
    expected = F.interpolate(matcher._to_tensor(left, 'rgb'), size=(80, 112), mode='bicubic',
                             align_corners=False)
    torch.testing.assert_close(seen[0], expected)
    # 64 px of the input are 128 of the enlarged views, a range the network runs as it is
    assert result.network_max_disparity_px == 64.0
    assert result.disparity.shape == (40, 56)
    np.testing.assert_allclose(result.disparity[:, -20:], 5.0)
    # 80 px of the input: beyond the requested 64, invalid
    np.testing.assert_allclose(result.disparity[:, :20], 80.0)
    assert result.valid[:, -20:].all() and not result.valid[:, :20].any()


def test_bf16_autocast_runs_on_cpu() -> None:
    model = build_model('acvnet_fast', max_disparity_px=MAX_DISP)
    matcher = StereoMatcher(model=model, device='cpu', precision='bf16', max_disparity_px=MAX_DISP)
    result = matcher.match(*_pair())
    assert matcher.precision == 'bf16'
    assert result.disparity.dtype == np.float32 and np.isfinite(result.disparity).all()


def test_weights_file_is_loaded_into_the_session(tmp_path: Path) -> None:
    source = build_model('acvnet_fast', max_disparity_px=MAX_DISP)
    meta = WeightsMetadata('acvnet_fast', MAX_DISP, 'random', 'test')
    path = tmp_path / 'w.safetensors'
    save_weights(path, source, meta)
    assert path.stat().st_mode & 0o777 == 0o644  # not the temp file's 0600
    assert [p.name for p in tmp_path.iterdir()] == ['w.safetensors']
    matcher = StereoMatcher('acvnet_fast', weights=path, device='cpu', precision='fp32')
    assert matcher.metadata == meta
    for key, value in source.state_dict().items():
        assert torch.equal(matcher.model.state_dict()[key], value)
    injected = StereoMatcher(model=build_model('acvnet_fast'), weights=path, device='cpu')
    assert injected.metadata == meta


# -- validation: every path --------------------------------------------------------------

GOOD = np.zeros((HEIGHT, WIDTH, 3), dtype=np.uint8)


@pytest.mark.parametrize(
    ('left', 'right', 'match'),
    [
        (GOOD.tolist(), GOOD, r'left image: expected a numpy\.ndarray, got list'),
        (GOOD, None, r'right image: expected a numpy\.ndarray, got NoneType'),
        (
            GOOD.astype(np.int32),
            GOOD,
            'expected dtype uint8, uint16, float32 or float64, got int32',
        ),
        (GOOD, GOOD.astype(bool), 'got bool'),
        (np.zeros((HEIGHT, WIDTH, 4), np.uint8), GOOD, r'H x W x 3, got \(32, 64, 4\)'),
        (np.zeros((1, HEIGHT, WIDTH, 3), np.uint8), GOOD, r'got \(1, 32, 64, 3\)'),
        (np.zeros((HEIGHT,), np.uint8), GOOD, r'got \(32,\)'),
        (
            np.zeros((0, 0, 3), np.uint8),
            GOOD,
            r'expected a non-empty image, got shape \(0, 0, 3\)',
        ),
        (
            np.zeros((31, 64), np.uint8),
            np.zeros((31, 64), np.uint8),
            'at least 32 x 32 pixels, got 31 x 64',
        ),
        (np.zeros((64, 20), np.uint8), np.zeros((64, 20), np.uint8), 'got 64 x 20'),
        (GOOD, GOOD[:, :-1], r'same shape: got \(32, 64, 3\) and \(32, 63, 3\)'),
        (GOOD, GOOD[..., 0], r'same shape: got \(32, 64, 3\) and \(32, 64\)'),
        (GOOD, GOOD.astype(np.uint16), 'same dtype: got uint8 and uint16'),
    ],
)
def test_bad_images(matcher: StereoMatcher, left: Any, right: Any, match: str) -> None:
    with pytest.raises(InputError, match=match) as info:
        matcher.match(left, right)
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize('bad', [np.nan, np.inf, -np.inf])
def test_non_finite_float_images(matcher: StereoMatcher, bad: float) -> None:
    left = np.full((HEIGHT, WIDTH), 0.5, dtype=np.float32)
    left[3, 7] = bad
    with pytest.raises(
        InputError, match='left image: expected finite values, got NaN or infinity'
    ):
        matcher.match(left, np.full_like(left, 0.5))
    with pytest.raises(InputError, match='right image: expected finite'):
        matcher.match(np.full_like(left, 0.5), left.astype(np.float64).astype(np.float32))


def test_float_images_outside_unit_range(matcher: StereoMatcher) -> None:
    left = np.full((HEIGHT, WIDTH), 200.0)
    with pytest.raises(
        InputError, match=r'expected float intensities in \[0, 1\], got \[200, 200\]'
    ):
        matcher.match(left, left)


@pytest.mark.parametrize(
    ('kwargs', 'match'),
    [
        ({'color_order': 'rgba'}, "color_order must be 'rgb' or 'bgr': got 'rgba'"),
        ({'max_disparity_px': 0}, 'max_disparity_px must be a positive integer: got 0'),
        ({'max_disparity_px': -4}, 'got -4'),
        ({'max_disparity_px': 12.5}, 'got 12.5'),
        ({'max_disparity_px': True}, 'got True'),
        ({'input_scale': 0}, r'input_scale must be in \(0, 2\]: got 0'),
        ({'input_scale': 2.5}, 'got 2.5'),
        ({'input_scale': float('nan')}, 'got nan'),
        ({'input_scale': '0.5'}, "must be a number in \\(0, 2\\]: got '0.5'"),
        ({'input_scale': 0.25}, r'turns 32 x 64 into 8 x 16, below the 32 x 32 minimum'),
    ],
)
def test_bad_call_arguments(matcher: StereoMatcher, kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(InputError, match=match):
        matcher.match(GOOD, GOOD, **kwargs)


def test_bad_settings_are_refused(matcher: StereoMatcher) -> None:
    with pytest.raises(InputError, match='max_disparity_px'):
        matcher.max_disparity_px = 0
    with pytest.raises(InputError, match='input_scale'):
        matcher.input_scale = 2.01
    with pytest.raises(InputError, match='threads must be a positive integer: got 0'):
        StereoMatcher(model=nn.Identity(), device='cpu', threads=0)
    with pytest.raises(InputError, match='max_disparity_px'):
        StereoMatcher(model=nn.Identity(), device='cpu', max_disparity_px=0)
    with pytest.raises(InputError, match='input_scale'):
        StereoMatcher(model=nn.Identity(), device='cpu', input_scale=0.0)


def test_threads_setting(matcher: StereoMatcher) -> None:
    before = torch.get_num_threads()
    try:
        StereoMatcher(model=nn.Identity(), device='cpu', threads=1)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


# -- device and precision ---------------------------------------------------------------


def test_resolve_device() -> None:
    assert resolve_device('cpu') == CPU
    assert resolve_device(' CPU ') == CPU
    assert resolve_device(torch.device('cpu')) == CPU
    assert resolve_device('auto') == torch.device('cuda' if torch.cuda.is_available() else 'cpu')
    for name in ('tpu', 'cuda:x', 'cuda:-1', 'gpu'):
        with pytest.raises(InputError, match=f'unknown device {name!r}'):
            resolve_device(name)


@pytest.mark.skipif(torch.cuda.is_available(), reason='needs a machine without CUDA')
def test_cuda_absent_is_a_device_error() -> None:
    for name in ('cuda', 'cuda:0', 'cuda:3'):
        with pytest.raises(DeviceError, match='CUDA is not available'):
            resolve_device(name)
    with pytest.raises(DeviceError, match='CUDA is not available'):
        StereoMatcher(model=nn.Identity(), device='cuda')


def test_resolve_precision(monkeypatch: pytest.MonkeyPatch) -> None:
    assert resolve_precision('fp32', CPU) == 'fp32'
    assert resolve_precision('BF16', CPU) == 'bf16'
    monkeypatch.setattr(session_mod, 'cpu_has_fast_bf16', lambda: True)
    assert resolve_precision('auto', CPU) == 'bf16'
    monkeypatch.setattr(session_mod, 'cpu_has_fast_bf16', lambda: False)
    assert resolve_precision('auto', CPU) == 'fp32'
    assert resolve_precision('auto', torch.device('cuda')) == 'fp16'
    with pytest.raises(DeviceError, match='fp16 needs a CUDA device'):
        resolve_precision('fp16', CPU)
    with pytest.raises(InputError, match="unknown precision 'int8'"):
        resolve_precision('int8', CPU)


def test_cpu_bf16_detection(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    info = tmp_path / 'cpuinfo'
    info.write_text('processor\t: 0\nflags\t\t: fpu sse avx2 avx512f amx_bf16 amx_tile\n')
    assert cpu_has_fast_bf16(info)
    info.write_text('processor\t: 0\nflags\t\t: fpu sse avx2 avx512f avx512_bf16\n')
    assert cpu_has_fast_bf16(info)
    info.write_text('processor\t: 0\nflags\t\t: fpu sse avx2 avx512f\n')
    assert not cpu_has_fast_bf16(info)
    # Without /proc/cpuinfo, PyTorch's own probe decides.
    monkeypatch.setattr(torch.cpu, '_is_amx_tile_supported', lambda: True, raising=False)
    assert cpu_has_fast_bf16(tmp_path / 'absent')
    monkeypatch.setattr(torch.cpu, '_is_amx_tile_supported', lambda: False, raising=False)
    monkeypatch.setattr(torch.cpu, '_is_avx512_bf16_supported', lambda: False, raising=False)
    assert not cpu_has_fast_bf16(tmp_path / 'absent')


def test_read_only_big_endian_and_strided_inputs(matcher: StereoMatcher) -> None:
    left, _ = _pair()
    expected = matcher._to_tensor(left, 'rgb')
    frozen = np.frombuffer(left.tobytes(), dtype=np.uint8).reshape(left.shape)
    assert not frozen.flags.writeable
    with warnings.catch_warnings():
        warnings.simplefilter('error')  # torch warns about non-writable arrays
        assert torch.equal(matcher._to_tensor(frozen, 'rgb'), expected)
    big_endian = (left.astype(np.uint16) * 257).astype('>u2')
    checked, _ = session_mod._check_pair(big_endian, big_endian)
    torch.testing.assert_close(matcher._to_tensor(checked, 'rgb'), expected, rtol=0, atol=1e-6)
    bgr16 = np.ascontiguousarray((left.astype(np.uint16) * 257)[..., ::-1])
    torch.testing.assert_close(matcher._to_tensor(bgr16, 'bgr'), expected, rtol=0, atol=1e-6)
    wide = np.zeros((HEIGHT, WIDTH * 2, 3), dtype=np.uint8)
    wide[:, ::2] = left
    assert torch.equal(matcher._to_tensor(wide[:, ::2], 'rgb'), expected)
