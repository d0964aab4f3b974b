"""Weights I/O: safetensors with metadata, official checkpoints, strictness and safety."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file
from torch import nn

from acv_core.errors import InputError, WeightsError
from acv_core.inference import weights as weights_mod
from acv_core.inference.weights import (
    WeightsMetadata,
    check_state_dict,
    default_weights_path,
    load_state_dict_strict,
    load_weights,
    refinement_steps_of,
    save_weights,
    with_fusion_suffix,
    with_refinement_steps,
    without_fusion_suffix,
)

META = WeightsMetadata(
    variant='acvnet_fast',
    max_disparity_px=128,
    training_data='synthetic scenes (seed 0..999)',
    version='0.1.0',
    extra={'recipe': 'adam 1e-3', 'iterations': '2000', 'val_epe_px': '1.23'},
)


class TinyNet(nn.Module):
    """A stand-in network with a parameter, a buffer and an integer buffer (BatchNorm)."""

    def __init__(self, variant: str = 'acvnet_fast', channels: int = 4) -> None:
        super().__init__()
        self.variant = variant
        self.conv = nn.Conv2d(3, channels, 3)
        self.bn = nn.BatchNorm2d(channels)


def _randomised(model: nn.Module) -> nn.Module:
    with torch.no_grad():
        for value in model.state_dict().values():
            if value.is_floating_point():
                value.copy_(torch.rand_like(value) + 0.5)
    return model


def _same_state(a: nn.Module, b: nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


# -- safetensors ---------------------------------------------------------------------------


def test_safetensors_round_trip_with_metadata(tmp_path: Path) -> None:
    model = _randomised(TinyNet())
    path = tmp_path / 'w.safetensors'
    save_weights(path, model, META)
    state, metadata = load_weights(path, variant='acvnet_fast')
    assert metadata == META
    assert metadata is not None and metadata.extra['val_epe_px'] == '1.23'
    fresh = TinyNet()
    load_state_dict_strict(fresh, state, source=str(path))
    assert _same_state(model, fresh)
    assert not list(tmp_path.glob('*.tmp')), 'the temporary file is renamed, not left behind'


def test_save_accepts_a_state_dict_and_strips_prefixes(tmp_path: Path) -> None:
    model = _randomised(TinyNet())
    wrapped = {f'module.{k}': v for k, v in model.state_dict().items()}
    path = tmp_path / 'w.safetensors'
    save_weights(path, wrapped, META)
    state, _ = load_weights(path, variant='acvnet_fast')
    assert set(state) == set(model.state_dict())


def test_wrong_variant_is_refused(tmp_path: Path) -> None:
    path = tmp_path / 'fast.safetensors'
    save_weights(path, TinyNet(), META)
    with pytest.raises(
        WeightsError, match=r'fast\.safetensors.*acvnet_fast.*cannot run as acvnet'
    ):
        load_weights(path, variant='acvnet')


def test_save_refuses_mismatched_variant_and_other_suffixes(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match='metadata says acvnet_fast but the network is acvnet'):
        save_weights(tmp_path / 'w.safetensors', TinyNet(variant='acvnet'), META)
    with pytest.raises(WeightsError, match=r'saved as \.safetensors files only'):
        save_weights(tmp_path / 'w.pth', TinyNet(), META)
    with pytest.raises(WeightsError, match='empty state dict'):
        save_weights(tmp_path / 'w.safetensors', {}, META)
    with pytest.raises(InputError, match='WeightsMetadata'):
        save_weights(tmp_path / 'w.safetensors', TinyNet(), {'variant': 'acvnet_fast'})  # type: ignore[arg-type]


def test_foreign_safetensors_without_metadata(tmp_path: Path) -> None:
    model = TinyNet()
    path = tmp_path / 'foreign.safetensors'
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(path))
    state, metadata = load_weights(path, variant='acvnet')
    assert metadata is None
    assert set(state) == set(model.state_dict())


def test_bad_metadata_in_header(tmp_path: Path) -> None:
    path = tmp_path / 'bad.safetensors'
    header = META.to_header()
    header['acv.max_disparity_px'] = 'many'
    save_file({'x': torch.zeros(1)}, str(path), metadata=header)
    with pytest.raises(WeightsError, match=r"bad\.safetensors.*max_disparity_px.*'many'"):
        load_weights(path, variant='acvnet_fast')
    del header['acv.version']
    header['acv.max_disparity_px'] = '64'
    save_file({'x': torch.zeros(1)}, str(path), metadata=header)
    with pytest.raises(WeightsError, match='lacks version'):
        load_weights(path, variant='acvnet_fast')


@pytest.mark.parametrize(
    ('kwargs', 'match'),
    [
        ({'variant': ''}, 'variant'),
        ({'max_disparity_px': 0}, 'max_disparity_px'),
        ({'max_disparity_px': 12.5}, 'max_disparity_px'),
        ({'version': 1}, 'version'),
        ({'extra': {'iterations': 2000}}, 'extra'),
    ],
)
def test_metadata_validation(kwargs: dict[str, object], match: str) -> None:
    fields: dict[str, object] = {
        'variant': 'acvnet',
        'max_disparity_px': 192,
        'training_data': 'x',
        'version': '1',
    }
    fields.update(kwargs)
    with pytest.raises(InputError, match=match):
        WeightsMetadata(**fields)  # type: ignore[arg-type]


# -- PyTorch checkpoints -------------------------------------------------------------------


@pytest.mark.parametrize('suffix', ['.ckpt', '.pth', '.tar', '.pt'])
def test_official_checkpoint_layout(tmp_path: Path, suffix: str) -> None:
    model = _randomised(TinyNet(variant='acvnet'))
    optimizer = torch.optim.Adam(model.parameters())
    path = tmp_path / f'checkpoint_000063{suffix}'
    torch.save(
        {
            'epoch': 63,
            'model': {f'module.{k}': v for k, v in model.state_dict().items()},
            'optimizer': optimizer.state_dict(),
        },
        path,
    )
    state, metadata = load_weights(path, variant='acvnet')
    assert metadata is None
    fresh = TinyNet(variant='acvnet')
    load_state_dict_strict(fresh, state, source=str(path))
    assert _same_state(model, fresh)


def test_state_dict_entry_compiled_prefix_and_bare_dict(tmp_path: Path) -> None:
    model = _randomised(TinyNet())
    compiled = tmp_path / 'compiled.pt'
    torch.save(
        {'state_dict': {f'_orig_mod.module.{k}': v for k, v in model.state_dict().items()}},
        compiled,
    )
    bare = tmp_path / 'bare.pth'
    torch.save(model.state_dict(), bare)
    for path in (compiled, bare):
        state, _ = load_weights(path, variant='acvnet_fast')
        assert set(state) == set(model.state_dict())


@pytest.mark.parametrize(
    ('content', 'match'),
    [
        ([1, 2, 3], 'holds a list, not a state dict'),
        ({'model': [1, 2]}, "entry 'model' is a list"),
        ({'model': {'conv.weight': 3}}, "'conv.weight' is a int, not a tensor"),
        ({'a': torch.zeros(1), 'module.a': torch.zeros(1)}, "'a' appears twice"),
        ({}, 'holds no tensors'),
    ],
)
def test_checkpoint_content_refused(tmp_path: Path, content: object, match: str) -> None:
    path = tmp_path / 'odd.pth'
    torch.save(content, path)
    with pytest.raises(WeightsError, match=match):
        load_weights(path, variant='acvnet')


# -- strict loading -----------------------------------------------------------------------


def test_missing_keys_named_and_model_untouched(tmp_path: Path) -> None:
    source = _randomised(TinyNet())
    state = source.state_dict()
    del state['bn.running_var']
    del state['conv.bias']
    target = TinyNet()
    before = {k: v.clone() for k, v in target.state_dict().items()}
    with pytest.raises(WeightsError) as info:
        load_state_dict_strict(target, state, source='w.pth')
    message = str(info.value)
    assert message.startswith('w.pth: weights do not fit acvnet_fast')
    assert '2 missing keys: conv.bias, bn.running_var' in message
    after = target.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before), 'no partial load'


def test_unexpected_keys_named() -> None:
    state = dict(TinyNet().state_dict())
    state['head.weight'] = torch.zeros(2)
    with pytest.raises(WeightsError, match=r'1 unexpected keys: head\.weight'):
        check_state_dict(TinyNet(), state, source='w.pth')


def test_wrong_shapes_named_with_both_shapes() -> None:
    state = TinyNet(channels=8).state_dict()
    with pytest.raises(WeightsError) as info:
        check_state_dict(TinyNet(channels=4), state, source='w.pth')
    message = str(info.value)
    assert '6 wrong shapes: conv.weight (file [8, 3, 3, 3], network [4, 3, 3, 3])' in message
    assert 'and 1 more' in message  # five are named, the sixth is counted


def test_wrong_dtype_kind_and_non_finite_values_named() -> None:
    state = dict(TinyNet().state_dict())
    state['bn.num_batches_tracked'] = torch.zeros((), dtype=torch.float32)
    state['conv.weight'] = state['conv.weight'].to(torch.int32)
    with pytest.raises(WeightsError) as info:
        check_state_dict(TinyNet(), state, source='w.pth')
    message = str(info.value)
    assert '2 wrong dtypes: conv.weight (file torch.int32, network torch.float32)' in message
    assert 'bn.num_batches_tracked (file torch.float32, network torch.int64)' in message
    state = dict(TinyNet().state_dict())
    state['bn.running_var'] = torch.full((4,), float('nan'))
    with pytest.raises(WeightsError, match=r'1 tensors with NaN or infinity: bn\.running_var'):
        check_state_dict(TinyNet(), state, source='w.pth')
    # Half precision is fine: it is cast on load.
    half = {k: v.half() if v.is_floating_point() else v for k, v in TinyNet().state_dict().items()}
    check_state_dict(TinyNet(), half, source='w.pth')


def test_all_problems_reported_together() -> None:
    state = dict(TinyNet(channels=8).state_dict())
    del state['conv.bias']
    state['extra'] = torch.zeros(1)
    with pytest.raises(
        WeightsError, match=r'missing keys: conv\.bias; 1 unexpected keys: extra; 5 wrong'
    ):
        check_state_dict(TinyNet(channels=4), state, source='w.pth')


# -- unsafe files -------------------------------------------------------------------------


class _SystemPayload:
    """Pickles as a call to os.system (what a planted checkpoint does)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (os.system, (f'touch {self.marker}',))


class _ExecPayload:
    """Pickles as a call to the builtin exec."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (exec, (f'open({str(self.marker)!r}, "w").close()',))


def test_payload_is_live(tmp_path: Path) -> None:
    """Control: an ordinary unpickler does run the payload, so the tests below mean something."""
    marker = tmp_path / 'ran'
    data = pickle.dumps({'model': _ExecPayload(marker)}, protocol=2)
    pickle.loads(data)  # deliberate: proves the payload works
    assert marker.exists()


@pytest.mark.parametrize('payload_type', [_SystemPayload, _ExecPayload])
def test_malicious_torch_checkpoint_refused_and_not_run(
    tmp_path: Path, payload_type: type
) -> None:
    marker = tmp_path / 'payload_ran'
    path = tmp_path / 'planted.ckpt'
    torch.save({'epoch': 1, 'model': {'conv.weight': payload_type(marker)}}, path)
    with pytest.raises(WeightsError) as info:
        load_weights(path, variant='acvnet')
    message = str(info.value)
    assert 'planted.ckpt: refused' in message
    assert 'none of its code ran' in message
    assert ('posix.system' in message) or ('exec' in message)
    assert '\n' not in message
    assert not marker.exists(), 'the pickle payload ran'


@pytest.mark.parametrize('protocol', [2, 4])
def test_malicious_plain_pickle_refused_and_not_run(tmp_path: Path, protocol: int) -> None:
    marker = tmp_path / 'payload_ran'
    path = tmp_path / 'planted.pth'
    path.write_bytes(pickle.dumps({'model': _ExecPayload(marker)}, protocol=protocol))
    with pytest.raises(WeightsError, match=r'planted\.pth: refused.*none of its code ran'):
        load_weights(path, variant='acvnet')
    assert not marker.exists(), 'the pickle payload ran'


# -- missing and corrupt files ------------------------------------------------------------


def test_missing_file_directory_and_unknown_suffix(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match=r'weights file .*nothere\.pth not found'):
        load_weights(tmp_path / 'nothere.pth', variant='acvnet')
    with pytest.raises(WeightsError, match='not a regular file'):
        load_weights(tmp_path, variant='acvnet')
    odd = tmp_path / 'w.onnx'
    odd.write_bytes(b'1234')
    with pytest.raises(WeightsError, match=r"unknown weights format '\.onnx'"):
        load_weights(odd, variant='acvnet')


def _valid_safetensors(tmp_path: Path) -> bytes:
    path = tmp_path / 'valid.safetensors'
    save_weights(path, TinyNet(), META)
    return path.read_bytes()


def _valid_checkpoint(tmp_path: Path) -> bytes:
    path = tmp_path / 'valid.pth'
    torch.save({'model': TinyNet().state_dict()}, path)
    return path.read_bytes()


@pytest.mark.parametrize('suffix', ['.safetensors', '.pth'])
@pytest.mark.parametrize('damage', ['empty', 'random', 'truncated', 'text'])
def test_corrupt_files(tmp_path: Path, suffix: str, damage: str) -> None:
    valid = (
        _valid_safetensors(tmp_path) if suffix == '.safetensors' else _valid_checkpoint(tmp_path)
    )
    data = {
        'empty': b'',
        'random': bytes(range(256)) * 4,
        'truncated': valid[: len(valid) // 2],
        'text': b'this is not a weights file\n',
    }[damage]
    path = tmp_path / f'broken{suffix}'
    path.write_bytes(data)
    with pytest.raises(WeightsError) as info:
        load_weights(path, variant='acvnet_fast')
    message = str(info.value)
    assert message.startswith(f'{path}: ')
    assert '\n' not in message


# -- shipped defaults ---------------------------------------------------------------------


def test_default_weights_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(weights_mod, 'PRETRAINED_DIR', tmp_path)
    assert default_weights_path('acvnet_fast') is None
    shipped = tmp_path / 'acvnet_fast.safetensors'
    save_weights(shipped, TinyNet(), META)
    assert default_weights_path('acvnet_fast') == shipped
    assert default_weights_path('acvnet') is None


def test_load_model_without_shipped_weights(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(weights_mod, 'PRETRAINED_DIR', tmp_path)
    with pytest.raises(WeightsError, match='no default weights are shipped for acvnet'):
        weights_mod.load_model('acvnet', None)


# -- the real networks ---------------------------------------------------------------------


def _random_official_checkpoint(path: Path) -> dict[str, torch.Tensor]:
    """An official-layout ACVNet checkpoint with random weights; returns the plain state."""
    from acv_core.nets.builder import build_model

    generator = torch.Generator().manual_seed(1)
    state = {}
    for key, value in build_model('acvnet').state_dict().items():
        if value.is_floating_point():
            noise = torch.rand(value.shape, generator=generator)
            # Positive running variances keep BatchNorm finite.
            state[key] = noise + 0.5 if key.endswith('running_var') else (noise - 0.5) * 0.2
        else:
            state[key] = value
    torch.save({'epoch': 63, 'model': {f'module.{k}': v for k, v in state.items()}}, path)
    return state


def test_official_acvnet_checkpoint_loads_strictly_and_runs(tmp_path: Path) -> None:
    from acv_core.nets.builder import run_network

    path = tmp_path / 'sceneflow.ckpt'
    state = _random_official_checkpoint(path)
    model, metadata = weights_mod.load_model('acvnet', path, max_disparity_px=64)
    assert metadata is None
    assert not model.training
    loaded = model.state_dict()
    assert list(loaded) == list(state)
    assert all(torch.equal(loaded[k], state[k]) for k in state)
    image = torch.randn(1, 3, 32, 64)
    with torch.inference_mode():
        out = run_network(model, image, image.roll(-2, dims=3), max_disparity_px=64)
    assert out.disparity.shape == (1, 32, 64)
    assert torch.isfinite(out.disparity).all()


def test_official_checkpoint_with_a_missing_key_is_refused(tmp_path: Path) -> None:
    path = tmp_path / 'cut.ckpt'
    state = _random_official_checkpoint(path)
    dropped = next(k for k in state if k.startswith('classif'))
    checkpoint = torch.load(path, weights_only=True)
    del checkpoint['model'][f'module.{dropped}']
    torch.save(checkpoint, path)
    with pytest.raises(
        WeightsError, match=rf'cut\.ckpt: weights do not fit acvnet: 1 missing keys: {dropped}'
    ):
        weights_mod.load_model('acvnet', path)


def test_fast_weights_without_metadata_do_not_run_as_acvnet(tmp_path: Path) -> None:
    from acv_core.nets.builder import build_model

    path = tmp_path / 'fast_no_meta.safetensors'
    save_file(
        {k: v.contiguous() for k, v in build_model('acvnet_fast').state_dict().items()}, str(path)
    )
    with pytest.raises(WeightsError, match=r'weights do not fit acvnet: .* missing keys'):
        weights_mod.load_model('acvnet', path)


def test_load_model_takes_max_disparity_from_metadata(tmp_path: Path) -> None:
    from acv_core.nets.builder import build_model

    path = tmp_path / 'fast.safetensors'
    save_weights(path, build_model('acvnet_fast', max_disparity_px=128), META)
    model, metadata = weights_mod.load_model('acvnet_fast', path)
    assert metadata == META
    assert model.max_disparity_px == 128
    model, _ = weights_mod.load_model('acvnet_fast', path, max_disparity_px=256)
    assert model.max_disparity_px == 256


@pytest.mark.parametrize(('version', 'base', 'steps'), [
    ('kitti2012-step8220+fullres30000+sgbm-blend16', 'kitti2012-step8220', 30000),
    ('kitti2012-step8220+fullres30000+sgbm-blend', 'kitti2012-step8220', 30000),
    ('synthetic-step8130+fullres700+sgbm-fusion', 'synthetic-step8130', 700),
    ('synthetic-step8130+fullres700', 'synthetic-step8130', 700),
    ('synthetic-step8130', 'synthetic-step8130', None),
    ('v1+sgbm-blend', 'v1', None),
    ('v1+fullresX', 'v1', None),
])
def test_version_names_read_back(version: str, base: str, steps: int | None) -> None:
    """The suffixes train-refinement and train-fusion write are read back by one parser."""
    assert refinement_steps_of(version) == (base, steps)
    if steps is not None:
        assert with_refinement_steps(base, steps) == without_fusion_suffix(version)
    # a refitted fusion replaces the suffix of the one before, never stacks on it
    for near_blend, suffix in ((True, '+sgbm-blend16'), (False, '+sgbm-fusion')):
        refitted = with_fusion_suffix(version, near_blend=near_blend)
        assert refitted == without_fusion_suffix(version) + suffix
        assert with_fusion_suffix(refitted, near_blend=near_blend) == refitted
