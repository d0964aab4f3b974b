"""acv_core.nets.builder: variants, builders, max-disparity rounding and run_network on any
size."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from acv_core.errors import InputError
from acv_core.nets.acvnet import ACVNet
from acv_core.nets.acvnet_fast import ACVNetFast
from acv_core.nets.base import StereoNetwork
from acv_core.nets.builder import (
    ACVNET_LOSS_WEIGHTS,
    FAST_LOSS_WEIGHTS,
    LOSS_WEIGHTS,
    VARIANTS,
    StereoOutput,
    build_model,
    count_parameters,
    round_max_disparity,
    run_network,
)

FAST_PARAMETERS = 4_632_176
ACVNET_PARAMETERS = 7_173_488


@pytest.fixture(autouse=True)
def _few_threads() -> None:
    torch.set_num_threads(2)


@pytest.fixture(scope='module')
def fast_model() -> StereoNetwork:
    torch.manual_seed(0)
    return build_model('acvnet_fast').eval()


@pytest.fixture(scope='module')
def acvnet_model() -> StereoNetwork:
    torch.manual_seed(0)
    return build_model('acvnet').eval()


def images(height: int, width: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    left = torch.randn(1, 3, height, width, generator=generator)
    right = torch.randn(1, 3, height, width, generator=generator)
    return left, right


def test_variants_and_builders() -> None:
    assert VARIANTS == ('acvnet_fast', 'acvnet')
    fast = build_model('acvnet_fast', max_disparity_px=100)
    assert isinstance(fast, ACVNetFast)
    assert (fast.variant, fast.stride, fast.max_disparity_px) == ('acvnet_fast', 32, 128)
    full = build_model('acvnet')
    assert isinstance(full, ACVNet)
    assert (full.variant, full.stride, full.max_disparity_px) == ('acvnet', 16, 192)
    assert fast.training and full.training
    with pytest.raises(InputError, match='unknown network variant'):
        build_model('gwcnet')
    with pytest.raises(ValueError, match='unknown network variant'):
        build_model('ACVNet')


def test_parameter_counts() -> None:
    fast = build_model('acvnet_fast')
    assert count_parameters(fast) == FAST_PARAMETERS
    assert count_parameters(build_model('acvnet')) == ACVNET_PARAMETERS
    for p in fast.feature_extraction.parameters():
        p.requires_grad_(False)
    frozen = count_parameters(fast.feature_extraction)
    assert count_parameters(fast, trainable_only=True) == FAST_PARAMETERS - frozen


def test_loss_weights() -> None:
    assert dict(FAST_LOSS_WEIGHTS) == {'d_att': 0.5, 'd': 1.0}
    assert dict(ACVNET_LOSS_WEIGHTS) == {'d_att': 0.5, 'd0': 0.5, 'd1': 0.7, 'd2': 1.0}
    assert LOSS_WEIGHTS['acvnet_fast'] is FAST_LOSS_WEIGHTS
    with pytest.raises(TypeError):
        FAST_LOSS_WEIGHTS['d'] = 2.0  # type: ignore[index]


@pytest.mark.parametrize('variant', VARIANTS)
@pytest.mark.parametrize(
    ('requested', 'expected'),
    [(1, 64), (16, 64), (64, 64), (65, 128), (100, 128), (192, 192), (256, 256), (500, 512)],
)
def test_round_max_disparity(variant: str, requested: int, expected: int) -> None:
    assert round_max_disparity(variant, requested) == expected


@pytest.mark.parametrize('bad', [0, -64, 1.5, '192', True, None])
def test_round_max_disparity_rejects_bad_values(bad: object) -> None:
    with pytest.raises(InputError, match='max_disparity_px'):
        round_max_disparity('acvnet_fast', bad)  # type: ignore[arg-type]


def test_round_max_disparity_accepts_numpy_integers() -> None:
    assert round_max_disparity('acvnet', np.int64(100)) == 128


def test_round_max_disparity_rejects_unknown_variants() -> None:
    with pytest.raises(InputError, match='variant'):
        round_max_disparity('fast', 192)


def check_output(out: StereoOutput, height: int, width: int, requested: int) -> None:
    assert isinstance(out, StereoOutput)
    for tensor in out:
        assert tensor.shape == (1, height, width)
    assert out.disparity.dtype == torch.float32 and out.confidence.dtype == torch.float32
    assert out.valid.dtype == torch.bool
    assert torch.isfinite(out.disparity).all()
    assert out.disparity.min() >= 0
    assert out.disparity.max() <= round_max_disparity('acvnet', requested)
    assert out.confidence.min() >= 0 and out.confidence.max() <= 1
    assert torch.equal(out.valid, out.disparity <= requested)


@pytest.fixture(scope='module')
def models(fast_model: StereoNetwork, acvnet_model: StereoNetwork) -> dict[str, StereoNetwork]:
    return {'acvnet_fast': fast_model, 'acvnet': acvnet_model}


@pytest.mark.parametrize('variant', VARIANTS)
@pytest.mark.parametrize('requested', [16, 100, 192, 256])
def test_runs_at_non_multiple_sizes(
    models: dict[str, StereoNetwork], variant: str, requested: int
) -> None:
    left, right = images(75, 150)
    with torch.inference_mode():
        out = run_network(models[variant], left, right, max_disparity_px=requested)
    check_output(out, 75, 150, requested)


@pytest.mark.parametrize('variant', VARIANTS)
def test_disparities_above_the_requested_maximum_are_invalid(
    models: dict[str, StereoNetwork], variant: str
) -> None:
    model = models[variant]
    left, right = images(64, 96, seed=3)
    with torch.inference_mode():
        out = run_network(model, left, right, max_disparity_px=16)
    above = out.disparity > 16
    assert above.any(), 'a random network at 64 px should exceed 16 px somewhere'
    assert not out.valid[above].any()
    assert out.valid[~above].all()


def test_default_max_disparity_comes_from_the_model(fast_model: StereoNetwork) -> None:
    left, right = images(64, 64)
    with torch.inference_mode():
        default = run_network(fast_model, left, right)
        explicit = run_network(fast_model, left, right, max_disparity_px=192)
    assert torch.equal(default.disparity, explicit.disparity)
    assert torch.equal(default.valid, explicit.valid)


def test_run_network_pads_top_and_right(fast_model: StereoNetwork) -> None:
    # The image content is at the bottom-left of the padded frame: padding the same 64x64
    # image by hand at the top/right and running the raw network gives the same values.
    left, right = images(50, 40, seed=5)
    padded_left = torch.nn.functional.pad(left, (0, 24, 14, 0))
    padded_right = torch.nn.functional.pad(right, (0, 24, 14, 0))
    with torch.inference_mode():
        out = run_network(fast_model, left, right, max_disparity_px=64)
        raw = fast_model(padded_left, padded_right, max_disparity_px=64)
    assert torch.equal(out.disparity, raw.disparity[:, 14:, :40])
    assert torch.equal(out.confidence, raw.confidence[:, 14:, :40])


def test_eval_is_deterministic(fast_model: StereoNetwork) -> None:
    left, right = images(64, 128, seed=7)
    with torch.inference_mode():
        first = run_network(fast_model, left, right, max_disparity_px=64)
        second = run_network(fast_model, left, right, max_disparity_px=64)
    for a, b in zip(first, second, strict=True):
        assert torch.equal(a, b)


def test_batches_run(fast_model: StereoNetwork) -> None:
    left = torch.randn(2, 3, 40, 70)
    with torch.inference_mode():
        out = run_network(fast_model, left, left.flip(0), max_disparity_px=64)
    assert out.disparity.shape == (2, 40, 70)


@pytest.mark.parametrize(
    ('left', 'right', 'message'),
    [
        (torch.zeros(1, 3, 31, 64), torch.zeros(1, 3, 31, 64), 'at least 32'),
        (torch.zeros(1, 3, 64, 20), torch.zeros(1, 3, 64, 20), 'at least 32'),
        (torch.zeros(1, 3, 64, 64), torch.zeros(1, 3, 64, 96), 'shape of left'),
        (torch.zeros(1, 1, 64, 64), torch.zeros(1, 1, 64, 64), r'\(B, 3, H, W\)'),
        (torch.zeros(3, 64, 64), torch.zeros(3, 64, 64), r'\(B, 3, H, W\)'),
        (torch.zeros(1, 3, 64, 64, dtype=torch.uint8), torch.zeros(1, 3, 64, 64), 'float'),
        (torch.zeros(1, 3, 64, 64).numpy(), torch.zeros(1, 3, 64, 64), 'torch.Tensor'),
    ],
)
def test_run_network_rejects_bad_images(
    fast_model: StereoNetwork, left: object, right: object, message: str
) -> None:
    with pytest.raises(InputError, match=message):
        run_network(fast_model, left, right)  # type: ignore[arg-type]


def test_run_network_rejects_train_mode_and_foreign_modules() -> None:
    left, right = images(64, 64)
    with pytest.raises(InputError, match='eval'):
        run_network(build_model('acvnet_fast'), left, right)
    with pytest.raises(InputError, match='acv_core network'):
        run_network(torch.nn.Conv2d(3, 3, 1).eval(), left, right)


@pytest.mark.parametrize('variant', VARIANTS)
def test_forward_rejects_unpadded_sizes_and_bad_disparities(
    models: dict[str, StereoNetwork], variant: str
) -> None:
    model = models[variant]
    with pytest.raises(InputError, match=f'multiples of {model.stride}'):
        model(torch.zeros(1, 3, 40, 64), torch.zeros(1, 3, 40, 64))
    left = torch.zeros(1, 3, 64, 64)
    for bad in (100, 0, 32):
        with pytest.raises(InputError, match='multiple of 64'):
            model(left, left, max_disparity_px=bad)
    with pytest.raises(InputError, match='shape of left'):
        model(left, torch.zeros(1, 3, 64, 96))


def test_profiler_sees_the_stages(fast_model: StereoNetwork) -> None:
    left, right = images(64, 64)
    activities = [torch.profiler.ProfilerActivity.CPU]
    with torch.profiler.profile(activities=activities) as prof, torch.inference_mode():
        run_network(fast_model, left, right, max_disparity_px=64)
    names = {event.key for event in prof.key_averages()}
    assert {'features', 'cost_volumes', 'attention', 'aggregation', 'regression'} <= names


@pytest.mark.slow
def test_bf16_autocast_gives_float32_output(fast_model: StereoNetwork) -> None:
    # Slow on CPUs without native bf16 (PyTorch then falls back to reference convolutions).
    left, right = images(32, 64, seed=2)
    with torch.inference_mode():
        reference = run_network(fast_model, left, right, max_disparity_px=64)
        with torch.autocast('cpu', dtype=torch.bfloat16):
            out = run_network(fast_model, left, right, max_disparity_px=64)
    assert out.disparity.dtype == torch.float32
    assert torch.isfinite(out.disparity).all()
    assert out.confidence.min() >= 0 and out.confidence.max() <= 1
    # bf16 features flip some pixels of a random network; most stay close.
    close = (out.disparity - reference.disparity).abs() < 3.0
    assert close.float().mean() > 0.5
