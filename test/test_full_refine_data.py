"""``acv-stereo train-refinement --data / --val-data``: dataset pairs (sparse ground truth
included) cached through the network, crops where the truth is known, mixed sampling by
weight, validation per source, exact resume and the exported metadata."""

from __future__ import annotations

import dataclasses
import json
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest
import torch
from test_datasets_real import write_kitti2012, write_middlebury

from acv_core.cli import main as cli_main
from acv_core.datasets.record import read_pair
from acv_core.datasets.sources import list_pairs
from acv_core.errors import InputError
from acv_core.inference import weights as weights_mod
from acv_core.inference.weights import load_model, load_weights, save_weights
from acv_core.training import refinement as tr
from acv_core.training.refinement_data import DATA_DIR, RealPair, load_sources, real_crop
from acv_core.training.refinement_export import export_weights

CROP = (32, 64)  # the tiny trees' pairs are 48x96


@pytest.fixture(autouse=True)
def _few_threads() -> None:
    torch.set_num_threads(2)


@pytest.fixture(scope='module')
def kitti(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp('kitti') / 'kitti2012'
    write_kitti2012(root, range(7))  # val: frames 0 and 5; train: 1-4, 6
    return root


def _cfg(run_dir: Path, kitti: Path, **changes: object) -> tr.RefinementConfig:
    base: dict[str, object] = dict(
        run_dir=str(run_dir), scenes=2, steps=4, crop=CROP, val_pairs=1, validate_every=2,
        checkpoint_minutes=60.0, data=(f'kitti2012-train={kitti}:3',),
        val_data=(f'kitti2012-val={kitti}:1',))
    base.update(changes)
    return tr.RefinementConfig(**base)  # type: ignore[arg-type]


@pytest.fixture(scope='module')
def cached(tmp_path_factory: pytest.TempPathFactory, kitti: Path) -> Path:
    run_dir = tmp_path_factory.mktemp('refine-data') / 'run'
    tr.cache_scenes(_cfg(run_dir, kitti), tr.load_network(None), quiet=True)
    return run_dir


def test_each_pair_is_cached_with_the_networks_output_and_its_sparse_truth(
        cached: Path, kitti: Path) -> None:
    cache = cached / 'cache'
    manifest = json.loads((cache / tr.MANIFEST_NAME).read_text())['data']
    assert manifest['kitti2012-train']['pairs'] == [f'{i:06d}_10' for i in (1, 2, 3, 4, 6)]
    assert manifest['kitti2012-val']['pairs'] == ['000000_10', '000005_10']
    assert manifest['kitti2012-train']['root'] == str(kitti.resolve())
    files = list_pairs('kitti2012', kitti, 'train', for_training=True)
    left, right, truth = read_pair(files[1])
    with np.load(cache / DATA_DIR / 'kitti2012-train' / '000002_10.npz') as archive:
        assert archive['left'].shape == (1, 48, 96, 3) and archive['left'].dtype == np.uint8
        # grey KITTI views replicated to three channels, as the session does
        assert np.array_equal(archive['left'][0, :, :, 1], left)
        assert np.array_equal(archive['right'][0, :, :, 2], right)
        assert np.array_equal(archive['g'][0], truth.astype(np.float16))
        assert 0 < float((archive['g'][0] > 0).mean()) < 0.9  # sparse
        d = archive['d'][0].astype(np.float32)
    model = tr.load_network(None)
    expected = tr._network_outputs(
        model, iter([RealPair(np.repeat(left[:, :, None], 3, 2),
                                 np.repeat(right[:, :, None], 3, 2), truth)]))['d'][0]
    assert np.array_equal(d, expected.astype(np.float32))
    assert float(np.abs(d - truth)[truth > 0].mean()) < 40  # a network's estimate


def test_a_cache_of_another_folder_or_pair_list_is_refused(cached: Path, kitti: Path,
                                                           tmp_path: Path) -> None:
    run_dir = tmp_path / 'run'
    shutil.copytree(cached / 'cache', run_dir / 'cache')
    model = tr.load_network(None)
    tr.cache_scenes(_cfg(run_dir, kitti), model, quiet=True)  # all there: no error
    other = tmp_path / 'other'
    shutil.copytree(kitti, other)
    with pytest.raises(InputError, match='kitti2012-train pairs come from another folder'):
        tr.cache_scenes(_cfg(run_dir, other), model, quiet=True)
    for sub in ('image_0', 'image_1', 'disp_noc'):
        (other / sub / '000006_10.png').unlink()  # one pair fewer
    path = run_dir / 'cache' / tr.MANIFEST_NAME
    manifest = json.loads(path.read_text())
    manifest['data']['kitti2012-train']['root'] = str(other.resolve())
    path.write_text(json.dumps(manifest))
    with pytest.raises(InputError, match='from another list of pairs'):
        tr.cache_scenes(_cfg(run_dir, other), model, quiet=True)


def test_real_crops_lie_where_the_truth_is_and_sources_are_drawn_by_weight(
        cached: Path, kitti: Path) -> None:
    cfg = _cfg(cached, kitti)
    scenes, _ = tr._load_cache(cfg)
    real, val = load_sources(cfg.sources(), cached / 'cache')
    assert [len(p) for p in real] == [5] and list(val) == ['kitti2012-val']
    pair = real[0][0]
    for seed in range(20):
        crop = real_crop(np.random.default_rng(seed), pair, CROP)
        assert [a.shape[:2] for a in crop] == [CROP] * 5
        assert float((crop[4] > 0).mean()) > 0.05  # the crop holds ground truth
    with pytest.raises(InputError, match='smaller than --crop 64x128'):
        real_crop(np.random.default_rng(0), pair, (64, 128))

    def truth_windows(batch: tuple[torch.Tensor, ...]) -> list[str]:
        kinds = []
        for crop in batch[4].numpy():
            found = []
            for kind, pools in (('synthetic', [scenes['g'][i] for i in range(2)]),
                                ('real', [p['g'][0] for p in real[0]])):
                for stored in pools:
                    g = stored.astype(np.float32)
                    for y in range(g.shape[0] - CROP[0] + 1):
                        for x in range(g.shape[1] - CROP[1] + 1):
                            w = g[y:y + CROP[0], x:x + CROP[1]]
                            if np.array_equal(crop, w) or np.array_equal(crop[::-1], w):
                                found.append(kind)
            assert len(set(found)) == 1, found
            kinds.append(found[0])
        return kinds

    only_real = tr.refinement_batch(np.random.default_rng(3), scenes, 6, CROP, real=real,
                                    shares=[0.0, 1.0])
    assert truth_windows(only_real) == ['real'] * 6
    again = tr.refinement_batch(np.random.default_rng(3), scenes, 6, CROP, real=real,
                                shares=[0.0, 1.0])
    for x, y in zip(only_real, again, strict=True):
        assert torch.equal(x, y)
    mixed = tr.refinement_batch(np.random.default_rng(8), scenes, 400, CROP, real=real,
                                shares=[1.0, 3.0])
    assert bool((scenes['g'] > 0).all())  # synthetic truth is dense, the KITTI tree's sparse
    real_share = float((mixed[4] == 0).flatten(1).any(1).float().mean())
    assert real_share == pytest.approx(0.75, abs=0.08)
    with pytest.raises(ValueError, match='one per source'):
        tr.refinement_batch(np.random.default_rng(0), scenes, 2, CROP, real=real, shares=[1.0])


def test_train_with_data_resumes_exactly_and_records_the_sources(
        cached: Path, kitti: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    straight_dir, resumed_dir = tmp_path / 'straight', tmp_path / 'resumed'
    for d in (straight_dir, resumed_dir):
        shutil.copytree(cached / 'cache', d / 'cache')
    straight = tr.train_refinement(_cfg(straight_dir, kitti), quiet=True)
    assert straight['step'] == 4
    for key in ('val_kitti2012-val_epe', 'val_kitti2012-val_epe_network',
                'val_kitti2012-val_bad1', 'val_epe'):
        assert np.isfinite(straight[key]) and straight[key] > 0, key
    # the network's own figure on the validation pairs does not depend on the head
    assert straight['val_kitti2012-val_epe'] != straight['val_kitti2012-val_epe_network']

    batch = tr.refinement_batch
    calls = {'n': 0}

    def interrupting(*args: object, **kwargs: object):  # type: ignore[no-untyped-def]
        calls['n'] += 1
        if calls['n'] == 3:
            signal.raise_signal(signal.SIGINT)
        return batch(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(tr, 'refinement_batch', interrupting)
    first = tr.train_refinement(_cfg(resumed_dir, kitti), quiet=True)
    assert first['stopped'] and first['step'] == 3
    monkeypatch.setattr(tr, 'refinement_batch', batch)
    second = tr.train_refinement(_cfg(resumed_dir, kitti), quiet=True)
    for key, value in straight['head'].state_dict().items():
        assert torch.equal(value, second['head'].state_dict()[key]), key
    header = (resumed_dir / 'log.csv').read_text().splitlines()[0].split(',')
    assert header[-1] == 'val_kitti2012-val_bad3' and 'val_kitti2012-val_d1_network' in header
    with pytest.raises(InputError, match='differs in data;'):
        tr.train_refinement(_cfg(resumed_dir, kitti, data=(f'kitti2012-train={kitti}:1',)),
                            quiet=True)
    with pytest.raises(InputError, match='differs in synthetic_weight;'):
        tr.train_refinement(_cfg(resumed_dir, kitti, synthetic_weight=0.5), quiet=True)

    # weights whose refinement came from another network's run (as attach_full_refinement
    # writes them): the exported one is this network's own
    shipped_state, shipped_meta = load_weights(tr.source_weights(None), variant='acvnet_fast')
    assert shipped_meta is not None
    donor = tmp_path / 'donor.safetensors'
    clause = 'full-resolution refinement trained on kitti2012-train and synthetic scenes'
    save_weights(donor, shipped_state, dataclasses.replace(  # a refinement trained so before
        shipped_meta, extra={**shipped_meta.extra, 'full_refinement_from': 'other+fullres9'},
        training_data=f'synthetic scenes; {clause}. Data licences: x'))
    out = tmp_path / 'w.safetensors'
    version = export_weights(_cfg(resumed_dir, kitti, weights=str(donor)), second['head'],
                                out, second)
    model, meta = load_model('acvnet_fast', out)
    assert meta is not None and version.endswith('+fullres4')
    recipe = json.loads(meta.extra['full_refinement_recipe'])
    assert recipe['data'] == ['kitti2012-train=<dir>:3']  # no folder of this machine
    assert recipe['val_data'] == ['kitti2012-val=<dir>:1'] and recipe['synthetic_weight'] == 1
    assert str(kitti) not in json.dumps(meta.extra) + meta.training_data
    assert meta.training_data.startswith(f'synthetic scenes; {clause}. ')  # said once
    assert meta.training_data.endswith(f'Data licences: {meta.extra["data_licence"]}')
    assert 'KITTI 2012, CC BY-NC-SA 3.0' in meta.extra['data_licence']
    figures = json.loads(meta.extra['full_refinement_validation'])
    assert figures['val_kitti2012-val_epe'] == pytest.approx(second['val_kitti2012-val_epe'],
                                                             abs=1e-4)
    assert getattr(model, 'refine_full', None) is not None
    assert 'full_refinement_from' not in meta.extra
    shipped = tmp_path / 'shipped'
    shipped.mkdir()
    shutil.copy(out, shipped / 'acvnet_fast.safetensors')
    monkeypatch.setattr(weights_mod, 'PRETRAINED_DIR', shipped)
    assert cli_main(['info']) == 0
    lines = capsys.readouterr().out.splitlines()
    at = lines.index(next(line for line in lines if 'validation       kitti2012-val: EPE' in line))
    expected = f'{second["val_kitti2012-val_epe"]:.2f} px'
    assert expected in lines[at] and 'before the refinement: EPE' in lines[at + 1]
    assert 'synthetic validation, 1 pairs: EPE' in lines[at + 2]
    assert not any(line.startswith('  refinement ') for line in lines)


def test_a_family_new_to_the_weights_adds_its_licence(tmp_path: Path) -> None:
    root = tmp_path / 'middlebury'
    write_middlebury(root, 2)
    cfg = tr.RefinementConfig(run_dir=str(tmp_path / 'run'), scenes=1, steps=1, crop=CROP,
                              val_pairs=1, data=(f'middlebury={root}:1',), synthetic_weight=0)
    result = tr.train_refinement(cfg, quiet=True)
    out = tmp_path / 'w.safetensors'
    export_weights(cfg, result['head'], out, result)
    meta = load_weights(out, variant='acvnet_fast')[1]
    assert meta is not None
    assert meta.extra['data_licence'].split('; ')[-1].startswith('Middlebury stereo')
    assert 'refinement trained on middlebury.' in meta.training_data  # no synthetic scenes


@pytest.mark.parametrize(('extra', 'message'), [
    (['--data', 'synthetic:1'], '--data synthetic:1: name a dataset folder'),
    (['--data', 'kitti2012-train={k}', '--data', 'kitti2012-train={k}:2'],
     'kitti2012-train is given twice'),
    (['--synthetic-weight', '0'], '--synthetic-weight 0 needs --data'),
    (['--synthetic-weight', '-1'], '--synthetic-weight must be >= 0'),
    (['--data', 'kitti2012-train={k}', '--crop', '64x128'],
     'a --data pair of 48x96 is smaller than --crop 64x128'),
])
def test_cli_refuses_bad_sources_in_one_line(kitti: Path, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str],
                                             extra: list[str], message: str) -> None:
    code = cli_main(['train-refinement', '--run-dir', str(tmp_path / 'run'), '--out',
                     str(tmp_path / 'w.safetensors'), '--scenes', '1', '--val-pairs', '1',
                     '--quiet', *(a.format(k=kitti) for a in extra)])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
