"""Dataset families in their published layouts (KITTI 2012 / 2015, Middlebury, ETH3D,
SceneFlow): tiny trees written here, listed, split, read and evaluated."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from acv_core.cli import main as cli_main
from acv_core.datasets.files import write_disparity, write_pfm
from acv_core.datasets.kitti import kitti_split
from acv_core.datasets.pairs import load_dataset
from acv_core.datasets.record import PairFiles, read_pair
from acv_core.datasets.sources import SourceSpec, detect_family, list_pairs, parse_source
from acv_core.datasets.synthetic import generate_pair
from acv_core.errors import InputError

H, W = 48, 96


def _pair(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pair = generate_pair(seed, height=H, width=W, max_disparity_px=12)
    return pair.left, pair.right, pair.disparity.astype(np.float32)


def _rgb(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), image[..., ::-1] if image.ndim == 3 else image)


def sparse(gt: np.ndarray, seed: int, share: float = 0.3) -> np.ndarray:
    """``gt`` with all but about ``share`` of the pixels unknown (0), like LiDAR."""
    keep = np.random.default_rng(seed).random(gt.shape) < share
    return np.where(keep, gt, 0.0).astype(np.float32)


def write_kitti2012(root: Path, frames: range = range(7), *, colored: bool = False,
                    occ: bool = False) -> dict[str, np.ndarray]:
    """KITTI 2012: grey image_0/image_1 (or colored_0/colored_1), sparse disp_noc (and
    disp_occ, denser); returns the disp_noc ground truth by name."""
    truth = {}
    for frame in frames:
        left, right, gt = _pair(100 + frame)
        name = f'{frame:06d}_10.png'
        if colored:
            _rgb(root / 'colored_0' / name, left)
            _rgb(root / 'colored_1' / name, right)
        else:
            _rgb(root / 'image_0' / name, cv2.cvtColor(left, cv2.COLOR_RGB2GRAY))
            _rgb(root / 'image_1' / name, cv2.cvtColor(right, cv2.COLOR_RGB2GRAY))
        noc = sparse(gt, frame)
        (root / 'disp_noc').mkdir(parents=True, exist_ok=True)
        write_disparity(root / 'disp_noc' / name, noc)
        if occ:
            (root / 'disp_occ').mkdir(parents=True, exist_ok=True)
            write_disparity(root / 'disp_occ' / name, sparse(gt, frame, 0.6))
        truth[name[:-4]] = noc
    return truth


def write_kitti2015(root: Path, frames: range = range(6)) -> None:
    for frame in frames:
        left, right, gt = _pair(200 + frame)
        name = f'{frame:06d}_10.png'
        _rgb(root / 'image_2' / name, left)
        _rgb(root / 'image_3' / name, right)
        for sub, share in (('disp_occ_0', 0.5), ('disp_noc_0', 0.3)):
            (root / sub).mkdir(parents=True, exist_ok=True)
            write_disparity(root / sub / name, sparse(gt, frame, share))


def write_middlebury(root: Path, scenes: int = 6) -> None:
    for i in range(scenes):
        left, right, gt = _pair(300 + i)
        scene = root / f'Scene{i}-perfect'
        _rgb(scene / 'im0.png', left)
        _rgb(scene / 'im1.png', right)
        holes = gt.copy()
        holes[:4, :8] = np.inf  # Middlebury's unknown pixels
        write_pfm(scene / 'disp0.pfm', holes)
        (scene / 'calib.txt').write_text(
            'cam0=[100 0 48; 0 100 24; 0 0 1]\ncam1=[100 0 48; 0 100 24; 0 0 1]\n'
            f'doffs=0\nbaseline=100\nwidth={W}\nheight={H}\nndisp={16 + i}\nvmin=1\n'
            'vmax=12\n')


def write_eth3d(root: Path, scenes: int = 6) -> None:
    for i in range(scenes):
        left, right, gt = _pair(400 + i)
        scene = root / f'delivery_area_{i}l'
        _rgb(scene / 'im0.png', left)
        _rgb(scene / 'im1.png', right)
        holes = gt.copy()
        holes[-3:, :] = np.inf
        write_pfm(scene / 'disp0GT.pfm', holes)
        mask = np.full((H, W), 255, np.uint8)
        mask[:, :10] = 128  # occluded
        mask[-3:, :] = 0
        assert cv2.imwrite(str(scene / 'mask0nocc.png'), mask)


def _sceneflow_frame(family: Path, rel: str, seed: int, passes: tuple[str, ...]) -> None:
    left, right, gt = _pair(seed)
    for p in passes:
        _rgb(family / p / rel / 'left' / '0006.png', left)
        _rgb(family / p / rel / 'right' / '0006.png', right)
    for side in ('left', 'right'):
        (family / 'disparity' / rel / side).mkdir(parents=True, exist_ok=True)
        write_pfm(family / 'disparity' / rel / side / '0006.pfm', gt)


def write_sceneflow(root: Path) -> None:
    """FlyingThings3D (TRAIN and TEST, both passes), Driving and Monkaa (clean pass)."""
    things = root / 'FlyingThings3D'
    both = ('frames_cleanpass', 'frames_finalpass')
    _sceneflow_frame(things, 'TRAIN/A/0000', 500, both)
    _sceneflow_frame(things, 'TRAIN/B/0001', 501, both)
    _sceneflow_frame(things, 'TEST/A/0000', 502, both)
    _sceneflow_frame(root / 'Driving', '35mm_focallength/scene_forwards/fast', 503,
                     ('frames_cleanpass',))
    _sceneflow_frame(root / 'Monkaa', 'a_rain_of_stones_x2', 504, ('frames_cleanpass',))


def write_all(root: Path) -> dict[str, Path]:
    """One tree of every layout under ``root``; family -> folder."""
    trees = {'kitti2012': root / 'kitti2012', 'kitti2015': root / 'kitti2015',
             'middlebury': root / 'middlebury', 'eth3d': root / 'eth3d',
             'sceneflow': root / 'sceneflow'}
    write_kitti2012(trees['kitti2012'])
    write_kitti2015(trees['kitti2015'])
    write_middlebury(trees['middlebury'])
    write_eth3d(trees['eth3d'])
    write_sceneflow(trees['sceneflow'])
    return trees


@pytest.fixture(scope='module')
def trees(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return write_all(tmp_path_factory.mktemp('layouts'))


def test_every_layout_is_detected(trees: dict[str, Path], tmp_path: Path) -> None:
    for family, root in trees.items():
        assert detect_family(root) == family
    with pytest.raises(InputError, match='no known dataset layout'):
        detect_family(tmp_path)


def test_kitti2012_grey_sparse_ground_truth_and_the_fixed_split(trees: dict[str, Path]) -> None:
    root = trees['kitti2012']
    truth = {f'{f:06d}_10': sparse(_pair(100 + f)[2], f) for f in range(7)}
    pairs = list_pairs('kitti2012', root)
    assert [p.name for p in pairs] == sorted(truth)
    # val: frames whose number is a multiple of 5, whatever else the folder holds.
    assert [p.name for p in list_pairs('kitti2012', root, 'val')] == ['000000_10', '000005_10']
    assert len(list_pairs('kitti2012', root, 'train')) == 5
    left, right, gt = read_pair(pairs[3])
    assert left.shape == (H, W) and left.dtype == np.uint8 and right.shape == (H, W)
    expected = truth['000003_10']
    np.testing.assert_array_equal(gt > 0, expected > 0)  # 0 = unknown, kept sparse
    np.testing.assert_allclose(gt, expected, atol=1 / 512)  # uint16 / 256
    assert 0.2 < (gt > 0).mean() < 0.4


def test_kitti2012_colour_folders_and_denser_ground_truth_first(tmp_path: Path) -> None:
    write_kitti2012(tmp_path, range(3), colored=True, occ=True)
    (pair,) = [p for p in list_pairs('kitti2012', tmp_path) if p.name == '000001_10']
    assert pair.left.parent.name == 'colored_0' and pair.disparity.parent.name == 'disp_occ'
    left, _, gt = read_pair(pair)
    assert left.shape == (H, W, 3) and 0.5 < (gt > 0).mean() < 0.7


def test_kitti2015_layout(trees: dict[str, Path]) -> None:
    pairs = list_pairs('kitti2015', trees['kitti2015'], 'train')
    assert [p.name for p in pairs] == [f'{f:06d}_10' for f in range(1, 5)]
    left, _, gt = read_pair(pairs[0])
    assert left.shape == (H, W, 3)
    assert pairs[0].disparity.parent.name == 'disp_occ_0' and 0.4 < (gt > 0).mean() < 0.6
    with pytest.raises(InputError, match='not a KITTI frame name'):
        kitti_split([PairFiles('left', Path('a'), Path('b'), Path('c'))], 'val')


def test_middlebury_layout_ndisp_and_unknown_pixels(trees: dict[str, Path]) -> None:
    pairs = list_pairs('middlebury', trees['middlebury'])
    assert [p.max_disparity_px for p in pairs] == [16.0 + i for i in range(6)]
    assert [p.name for p in list_pairs('middlebury', trees['middlebury'], 'val')] == [
        'Scene0-perfect', 'Scene5-perfect']
    _, _, gt = read_pair(pairs[1])
    assert (gt[:4, :8] == 0).all()  # inf -> unknown
    np.testing.assert_array_equal(gt[4:], _pair(301)[2][4:])


def test_eth3d_non_occluded_mask_for_evaluation_all_pixels_for_training(
        trees: dict[str, Path]) -> None:
    truth = _pair(402)[2]
    evaluated = list_pairs('eth3d', trees['eth3d'])[2]
    trained = list_pairs('eth3d', trees['eth3d'], for_training=True)[2]
    _, _, gt_eval = read_pair(evaluated)
    _, _, gt_train = read_pair(trained)
    assert (gt_eval[:, :10] == 0).all() and (gt_eval[-3:] == 0).all()
    np.testing.assert_array_equal(gt_eval[:-3, 10:], truth[:-3, 10:])
    np.testing.assert_array_equal(gt_train[:-3], truth[:-3])  # occluded pixels kept
    assert (gt_train[-3:] == 0).all()


def test_sceneflow_families_passes_and_published_split(trees: dict[str, Path]) -> None:
    root = trees['sceneflow']
    names = [p.name for p in list_pairs('sceneflow', root)]
    assert names == ['Driving/35mm_focallength/scene_forwards/fast/0006',
                     'FlyingThings3D/TEST/A/0000/0006', 'FlyingThings3D/TRAIN/A/0000/0006',
                     'FlyingThings3D/TRAIN/B/0001/0006', 'Monkaa/a_rain_of_stones_x2/0006']
    (val,) = list_pairs('sceneflow', root, 'val')
    assert val.name == 'FlyingThings3D/TEST/A/0000/0006'
    assert 'frames_finalpass' in val.left.parts  # the final pass where there
    assert len(list_pairs('sceneflow', root, 'train')) == 4
    # One family folder is a root too.
    assert len(list_pairs('sceneflow', root / 'Monkaa')) == 1
    left, _right, gt = read_pair(val)
    np.testing.assert_array_equal(gt, _pair(502)[2])
    assert left.shape == (H, W, 3)


def test_source_specs() -> None:
    assert parse_source('synthetic:0.5') == SourceSpec('synthetic', None, 'all', 0.5)
    assert parse_source('kitti2012-train=/d/k:2') == SourceSpec('kitti2012', '/d/k', 'train', 2.0)
    assert parse_source('eth3d=/d/e') == SourceSpec('eth3d', '/d/e', 'all', 1.0)
    assert parse_source('auto-val=/a:b/c') == SourceSpec('auto', '/a:b/c', 'val', 1.0)
    assert parse_source('kitti2015-val=/d:3').text() == 'kitti2015-val=/d:3'
    for bad, match in (('lidar=/d', 'unknown kind'), ('kitti2012', 'needs a folder'),
                       ('synthetic=/d', 'no folder'), ('synthetic-val', 'no split'),
                       ('kitti2012=/d:0', 'weight must be > 0')):
        with pytest.raises(InputError, match=match):
            parse_source(bad)


def test_evaluation_reads_every_layout_and_split(trees: dict[str, Path]) -> None:
    counts = {'kitti2012': 7, 'kitti2015': 6, 'middlebury': 6, 'eth3d': 6, 'sceneflow': 5}
    for family, root in trees.items():
        assert len(load_dataset(root)) == counts[family], family
    assert [p.name for p in load_dataset(trees['kitti2012'], split='val')] == [
        '000000_10', '000005_10']
    assert [p.name for p in load_dataset(f'kitti2012-val={trees["kitti2012"]}')] == [
        '000000_10', '000005_10']
    assert len(load_dataset(f'auto-train={trees["eth3d"]}')) == 4
    (pair,) = load_dataset(trees['sceneflow'], split='val')
    assert pair.left.shape == (H, W, 3)
    with pytest.raises(InputError, match='split'):
        load_dataset(trees['eth3d'], split='test')


def test_eval_cli_on_a_split(trees: dict[str, Path], tmp_path: Path,
                             capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / 'scores.json'
    assert cli_main(['eval', '--dataset', str(trees['kitti2015']), '--split', 'val',
                     '--methods', 'sgbm', '--max-disparity', '16', '--json', str(out)]) == 0
    scores = json.loads(out.read_text())
    assert scores['pairs'] == 2
    (sgbm,) = scores['scores']
    assert 0.0 <= sgbm['bad3'] <= 100.0 and np.isfinite(sgbm['epe'])
    assert '2 pairs' in capsys.readouterr().out
