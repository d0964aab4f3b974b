"""Evaluation: row-neighbour hole filling, SGBM, dataset layouts and the eval table."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from acv_core.cli import main as cli_main
from acv_core.cli.args import parse_ranges, parse_thresholds
from acv_core.datasets.files import write_disparity, write_pfm
from acv_core.datasets.pairs import EvalPair, load_dataset
from acv_core.datasets.synthetic import SceneConfig, generate_pair
from acv_core.errors import InputError
from acv_core.evaluation.evaluate import (
    Prediction,
    comparison_picture,
    evaluate,
    format_confidence_table,
    format_pair_table,
    format_range_table,
    format_region_table,
    format_table,
)
from acv_core.evaluation.metrics import disparity_metrics
from acv_core.evaluation.regions import NO_REGION, REGION_NAMES, region_labels
from acv_core.inference.sgbm import fill_row_holes, sgbm_disparity
from acv_core.inference.weights import WeightsMetadata, save_weights
from acv_core.nets.builder import build_model

#: Richly textured scenes with small disparities, which SGBM should handle well.
TEXTURED = replace(SceneConfig.training(), texture_weights=(0.0, 1.0, 0.0, 0.0, 0.0),
                   noise_std=(0.0, 0.0), blur_sigma_px=(0.0, 0.0), highlight_probability=0.0)


def test_fill_row_holes_takes_the_farther_neighbour() -> None:
    disp = np.array([[5.0, 0.0, 0.0, 3.0, 0.0],
                     [0.0, 0.0, 7.0, 0.0, 9.0],
                     [0.0, 0.0, 0.0, 0.0, 0.0]], np.float32)
    valid = disp > 0
    filled = fill_row_holes(disp, valid)
    np.testing.assert_array_equal(filled, [[5, 3, 3, 3, 3], [7, 7, 7, 7, 9], [0, 0, 0, 0, 0]])
    nan_row = np.array([[1.0, np.nan, 2.0]], np.float32)
    np.testing.assert_array_equal(fill_row_holes(nan_row, np.ones((1, 3), bool)), [[1, 1, 2]])
    with pytest.raises(InputError, match='H x W'):
        fill_row_holes(np.zeros(4), np.ones(4, bool))


def test_sgbm_is_accurate_on_textured_synthetic_scenes() -> None:
    for seed in (2, 3):
        pair = generate_pair(seed, height=96, width=160, max_disparity_px=24, config=TEXTURED)
        disp, valid = sgbm_disparity(pair.left, pair.right, max_disparity_px=32)
        assert disp.shape == pair.disparity.shape and disp.dtype == np.float32
        assert np.isfinite(disp).all() and 0.5 < valid.mean() < 1.0
        m = disparity_metrics(disp, pair.disparity)
        assert m['epe'] < 1.5 and m['bad3'] < 8.0
    grey = cv2.cvtColor(pair.left, cv2.COLOR_RGB2GRAY)
    grey_right = cv2.cvtColor(pair.right, cv2.COLOR_RGB2GRAY)
    disp16, _ = sgbm_disparity(grey.astype(np.uint16) * 257, grey_right.astype(np.uint16) * 257,
                               max_disparity_px=32)
    assert disparity_metrics(disp16, pair.disparity)['epe'] < 2.0


def test_sgbm_input_scale_matches_resized_views_in_input_pixels() -> None:
    pair = generate_pair(4, height=96, width=160, max_disparity_px=24, config=TEXTURED)
    native = sgbm_disparity(pair.left, pair.right, max_disparity_px=32)
    same = sgbm_disparity(pair.left, pair.right, max_disparity_px=32, input_scale=1.0)
    np.testing.assert_array_equal(native[0], same[0])
    for scale, bad3 in ((2.0, 12.0), (0.5, 30.0)):
        disp, valid = sgbm_disparity(pair.left, pair.right, max_disparity_px=32,
                                     input_scale=scale)
        assert disp.shape == valid.shape == pair.disparity.shape and disp.dtype == np.float32
        assert 0.3 < valid.mean() < 1.0
        # in the input's pixels, not the resized views' (bad-3 near 100 % if it were those)
        m = disparity_metrics(disp, pair.disparity)
        assert m['epe'] < 2.5 and m['bad3'] < bad3, (scale, m)
    with pytest.raises(InputError, match='input_scale must be a positive number'):
        sgbm_disparity(pair.left, pair.right, max_disparity_px=32, input_scale=0.0)


def _write_pair(folder: Path, pair: object, *, names: tuple[str, str, str] = (
        'left.png', 'right.png', 'disp.pfm')) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / names[0]), pair.left[..., ::-1])  # type: ignore[attr-defined]
    cv2.imwrite(str(folder / names[1]), pair.right[..., ::-1])  # type: ignore[attr-defined]
    gt = pair.disparity  # type: ignore[attr-defined]
    if names[2].endswith('.pfm'):
        write_pfm(folder / names[2], gt)
    else:
        write_disparity(folder / names[2], gt)


def test_folder_layouts(tmp_path: Path) -> None:
    pairs = [generate_pair(s, height=32, width=48, max_disparity_px=8) for s in range(2)]
    _write_pair(tmp_path / 'single', pairs[0])
    (one,) = load_dataset(tmp_path / 'single')
    np.testing.assert_array_equal(one.left, pairs[0].left)
    np.testing.assert_array_equal(one.disparity, pairs[0].disparity)
    _write_pair(tmp_path / 'many' / 'b', pairs[1], names=('im0.png', 'im1.png', 'disp0GT.pfm'))
    _write_pair(tmp_path / 'many' / 'a', pairs[0], names=('left.png', 'right.png', 'disp.png'))
    many = load_dataset(tmp_path / 'many')
    assert [p.name for p in many] == ['a', 'b']
    np.testing.assert_allclose(many[0].disparity, pairs[0].disparity, atol=1 / 512)
    kitti = tmp_path / 'kitti'
    for sub in ('image_2', 'image_3', 'disp_occ_0'):
        (kitti / sub).mkdir(parents=True)
    cv2.imwrite(str(kitti / 'image_2' / '000000_10.png'), pairs[1].left)
    cv2.imwrite(str(kitti / 'image_3' / '000000_10.png'), pairs[1].right)
    write_disparity(kitti / 'disp_occ_0' / '000000_10.png', pairs[1].disparity)
    (k,) = load_dataset(kitti)
    assert k.name == '000000_10' and k.left.shape == (32, 48, 3)


def test_folder_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match='not one of'):
        load_dataset(tmp_path / 'absent')
    with pytest.raises(InputError, match='no stereo pairs'):
        load_dataset(tmp_path)
    pair = generate_pair(0, height=32, width=48, max_disparity_px=8)
    _write_pair(tmp_path / 'p', pair)
    (tmp_path / 'p' / 'disp.pfm').unlink()
    with pytest.raises(InputError, match='no ground-truth disparity'):
        load_dataset(tmp_path / 'p')
    write_pfm(tmp_path / 'p' / 'disp.pfm', np.ones((8, 8), np.float32))
    with pytest.raises(InputError, match='ground truth is 8x8'):
        load_dataset(tmp_path / 'p')


def test_motorcycle_is_a_real_pair_with_ground_truth() -> None:
    """scikit-image is a dependency: its data folder ships the Middlebury Motorcycle pair."""
    (pair,) = load_dataset('motorcycle')
    assert pair.left.shape == pair.right.shape and pair.left.shape[2] == 3
    assert pair.disparity.shape == pair.left.shape[:2]
    valid = np.isfinite(pair.disparity) & (pair.disparity > 0)
    assert valid.mean() > 0.8
    assert 5.0 < float(np.median(pair.disparity[valid])) < float(pair.disparity[valid].max()) < 64
    # The pair is rectified: SGBM matches most pixels to within 3 px.
    sgbm, _matched = sgbm_disparity(pair.left, pair.right, max_disparity_px=64)
    assert np.mean(np.abs(sgbm[valid] - pair.disparity[valid]) < 3.0) > 0.8


def test_comparison_picture_tiles_share_the_ground_truth_scale() -> None:
    gt = np.full((100, 1000), 20.0, np.float32)
    gt[:, :10] = np.inf  # unknown
    left = np.full((100, 1000, 3), 100, np.uint8)
    pair = EvalPair('p', left, left, gt)
    pic = comparison_picture(pair, {'same': gt.clip(0, 20), 'half': gt.clip(0, 10)},
                             max_width_px=1000)
    # Four tiles, 2 a row, each shrunk to 500x50.
    assert pic.shape == (100, 1000, 3) and pic.dtype == np.uint8
    same, half, truth = pic[:50, 500:], pic[50:, :500], pic[50:, 500:]
    # Well away from the labels: the exact prediction looks like the ground truth, the
    # half-disparity one does not, and unknown ground truth is black.
    np.testing.assert_array_equal(same[35:, 100:], truth[35:, 100:])
    assert np.abs(half[35:, 100:].astype(int) - truth[35:, 100:].astype(int)).max() > 50
    assert truth[35:, :4].max() == 0
    # An odd number of tiles is padded with a black one.
    assert comparison_picture(pair, {'one': gt}, max_width_px=2000).shape == (200, 2000, 3)


def test_evaluate_scores_both_methods_on_the_same_pixels() -> None:
    gt = np.array([[10.0, 20.0, 0.0, np.inf]], np.float32)
    pair = EvalPair('x', np.zeros((1, 4, 3), np.uint8), np.zeros((1, 4, 3), np.uint8), gt)
    scores = evaluate([pair], {'exact': lambda p: p.disparity.copy(),
                               'off': lambda p: p.disparity + 4.0})
    assert scores[0].metrics['epe'] == 0.0 and scores[0].pixels == 2
    assert scores[1].metrics['epe'] == pytest.approx(4.0) and scores[1].metrics['bad3'] == 100.0
    table = format_table(scores, title='t')
    assert '| exact | 0.000 |' in table and '| off | 4.000 |' in table


def test_evaluate_by_ground_truth_range() -> None:
    gt = np.array([[5.0, 10.0, 30.0, 0.0, 100.0, np.inf]], np.float32)
    pair = EvalPair('x', np.zeros((1, 6, 3), np.uint8), np.zeros((1, 6, 3), np.uint8), gt)
    # Errors 1, 2, 4 and 8 px on the four known pixels.
    errors = np.array([[1.0, 2.0, 4.0, 0.0, 8.0, 0.0]], np.float32)
    scores = evaluate([pair], {'m': lambda p: p.disparity + errors},
                      range_edges=(10.0, 50.0, 80.0))
    ranges = scores[0].ranges
    assert [(r.low, r.high, r.pixels) for r in ranges] == [
        (0.0, 10.0, 2), (10.0, 50.0, 1), (50.0, 80.0, 0), (80.0, float('inf'), 1)]
    assert ranges[0].metrics['epe'] == pytest.approx(1.5) and ranges[0].metrics['bad3'] == 0.0
    assert ranges[1].metrics['epe'] == pytest.approx(4.0) and ranges[1].metrics['bad3'] == 100.0
    assert ranges[3].metrics['epe'] == pytest.approx(8.0)
    assert sum(r.pixels for r in ranges) == scores[0].pixels == 4
    table = format_range_table(scores)
    assert '| method | 0-10 px | 10-50 px | 50-80 px | > 80 px |' in table
    assert '| share of pixels | 50.0 % | 25.0 % | 0.0 % | 25.0 % |' in table
    assert '| m | 1.50 / 0.0 | 4.00 / 100.0 | - | 8.00 / 100.0 |' in table
    # Without edges, no ranges (and no table of them).
    plain = evaluate([pair], {'m': lambda p: p.disparity})
    assert plain[0].ranges == ()
    with pytest.raises(InputError, match='range_edges'):
        format_range_table(plain)


def _square_scene() -> EvalPair:
    """20x60: background at 10 px, a 10x15 square (rows 5-14, columns 30-44) at 20 px, one
    unknown pixel; the left image is noise in columns 0-19 and grey elsewhere."""
    gt = np.full((20, 60), 10.0, np.float32)
    gt[5:15, 30:45] = 20.0
    gt[19, 59] = 0.0
    left = np.full((20, 60, 3), 128, np.uint8)
    left[:, :20] = np.random.default_rng(0).integers(0, 256, (20, 20, 3), dtype=np.uint8)
    return EvalPair('square', left, left.copy(), gt)


def test_region_labels_of_a_square_in_front_of_a_wall() -> None:
    pair = _square_scene()
    labels = region_labels(pair.left, pair.disparity)
    index = {name: REGION_NAMES.index(name) for name in REGION_NAMES}
    counts = {name: int((labels == index[name]).sum()) for name in REGION_NAMES}
    # x - 10 < 0: the first 10 columns match left of the right image
    assert (labels[:, :10] == index['out of frame']).all() and counts['out of frame'] == 200
    # the wall in the 10 columns left of the square lands where the square does
    assert (labels[5:15, 20:30] == index['occluded']).all() and counts['occluded'] == 100
    # within 4 px of the square's outline (rows 1-18, columns 26-48, less its 2x7 core),
    # less the 40 occluded pixels among them
    assert counts['depth edges'] == 18 * 23 - 2 * 7 - 40
    assert (labels[9:11, 34:41] == index['flat']).all()
    assert (labels[:, 10:20] == index['textured']).all()
    assert (labels[:19, 50:] == index['flat']).all()
    assert labels[19, 59] == NO_REGION and (labels != NO_REGION).sum() == 20 * 60 - 1
    assert sum(counts.values()) == 20 * 60 - 1
    assert counts['textured'] <= 20 * 15  # columns 10-24 at most: grey beyond the noise


def test_evaluate_by_region() -> None:
    pair = _square_scene()
    textured = region_labels(pair.left, pair.disparity) == REGION_NAMES.index('textured')
    scores = evaluate([pair], {'m': lambda p: p.disparity + 5.0 * textured}, regions=True)
    regions = {r.name: r for r in scores[0].regions}
    assert list(regions) == list(REGION_NAMES)
    assert regions['textured'].metrics['bad3'] == 100.0
    assert regions['textured'].metrics['epe'] == pytest.approx(5.0)
    for name in ('out of frame', 'occluded', 'depth edges', 'flat'):
        assert regions[name].metrics['bad3'] == 0.0 and regions[name].metrics['epe'] == 0.0
    assert sum(r.pixels for r in regions.values()) == scores[0].pixels == 20 * 60 - 1
    share = 100.0 * regions['occluded'].pixels / scores[0].pixels
    table = format_region_table(scores)
    assert ('| method | out of frame | occluded | depth edges | textured | flat |' in table)
    assert f'| share of pixels | 16.7 % | {share:.1f} % |' in table
    assert '| m | 0.00 / 0.0 | 0.00 / 0.0 | 0.00 / 0.0 | 5.00 / 100.0 | 0.00 / 0.0 |' in table
    plain = evaluate([pair], {'m': lambda p: p.disparity})
    assert plain[0].regions == ()
    with pytest.raises(InputError, match='regions=True'):
        format_region_table(plain)


def test_evaluate_per_pair() -> None:
    def pair(name: str, gt: list[float]) -> EvalPair:
        image = np.zeros((1, len(gt), 3), np.uint8)
        return EvalPair(name, image, image, np.array([gt], np.float32))

    pairs = [pair('a', [10.0, 20.0, 0.0]), pair('b', [5.0, 5.0, 5.0]), pair('c', [0.0, 0.0, 0.0])]
    # 'a' off by 1 px, 'b' by 4 px, 'c' has no ground truth.
    offsets = {'a': 1.0, 'b': 4.0, 'c': 9.0}
    scores = evaluate(pairs, {'m': lambda p: p.disparity + offsets[p.name]})
    rows = scores[0].pairs
    assert [(r.name, r.pixels) for r in rows] == [('a', 2), ('b', 3), ('c', 0)]
    assert rows[0].metrics['epe'] == pytest.approx(1.0) and rows[0].metrics['bad3'] == 0.0
    assert rows[1].metrics['epe'] == pytest.approx(4.0) and rows[1].metrics['bad3'] == 100.0
    assert np.isnan(rows[2].metrics['epe'])
    # The pooled score weighs pixels, not pairs: (2 * 1 + 3 * 4) / 5.
    assert scores[0].metrics['epe'] == pytest.approx(14.0 / 5)
    table = format_pair_table(scores)
    assert '| pair | scored pixels | m |' in table
    assert '| a | 2 | 1.00 / 0.0 |' in table and '| b | 3 | 4.00 / 100.0 |' in table
    assert '| c | 0 | - |' in table


def test_evaluate_by_confidence_threshold() -> None:
    gt = np.array([[10.0, 20.0, 30.0, 40.0, 0.0]], np.float32)
    pair = EvalPair('x', np.zeros((1, 5, 3), np.uint8), np.zeros((1, 5, 3), np.uint8), gt)
    # Errors 0, 1, 5 and 8 px on the four known pixels; the unknown one is never scored.
    errors = np.array([[0.0, 1.0, 5.0, 8.0, 50.0]], np.float32)
    confidence = np.array([[0.95, 0.9, 0.5, 0.2, 1.0]], np.float32)
    methods = {'rated': lambda p: Prediction(p.disparity + errors, confidence),
               'plain': lambda p: p.disparity + errors}
    scores = evaluate([pair], methods, confidence_thresholds=(0.0, 0.5, 0.9, 0.99))
    rated, plain = scores
    assert plain.confidence == ()  # no confidence, no rows
    assert [(c.threshold, c.pixels, c.density) for c in rated.confidence] == [
        (0.0, 4, 100.0), (0.5, 3, 75.0), (0.9, 2, 50.0), (0.99, 0, 0.0)]
    assert rated.confidence[0].metrics == rated.metrics
    assert rated.confidence[1].metrics['epe'] == pytest.approx(2.0)
    assert rated.confidence[1].metrics['bad3'] == pytest.approx(100.0 / 3)
    assert rated.confidence[2].metrics['epe'] == pytest.approx(0.5)
    assert rated.confidence[2].metrics['bad3'] == 0.0
    assert np.isnan(rated.confidence[3].metrics['epe'])
    table = format_confidence_table(scores)
    assert '| method | >= 0 | >= 0.5 | >= 0.9 | >= 0.99 |' in table
    assert ('| rated | 100.0: 3.50 / 50.0 | 75.0: 2.00 / 33.3 | 50.0: 0.50 / 0.0 | 0.0: - |'
            in table)
    assert '| plain |' not in table
    with pytest.raises(InputError, match='no scores by confidence'):
        format_confidence_table([plain])
    with pytest.raises(InputError, match=r'confidence \(1, 2\) for x does not match'):
        evaluate([pair], {'m': lambda p: Prediction(p.disparity, confidence[:, :2])},
                 confidence_thresholds=(0.5,))


def test_parse_thresholds() -> None:
    assert parse_thresholds('0.9,0.5, 0') == (0.0, 0.5, 0.9)
    for bad in ('', '1.5', '-0.1', '0.5,0.5', 'x', 'nan'):
        with pytest.raises(argparse.ArgumentTypeError, match='confidence thresholds'):
            parse_thresholds(bad)


def test_parse_ranges() -> None:
    assert parse_ranges('24,48,96') == (24.0, 48.0, 96.0)
    assert parse_ranges('12.5') == (12.5,)
    for bad in ('', '48,24', '24,24', '0,10', '-5', 'a,b', 'inf', '10,nan'):
        with pytest.raises(argparse.ArgumentTypeError, match='increasing positive'):
            parse_ranges(bad)


def test_eval_cli_prints_network_and_sgbm_rows(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    weights = tmp_path / 'w.safetensors'
    save_weights(weights, build_model('acvnet_fast', max_disparity_px=64),
                 WeightsMetadata('acvnet_fast', 64, 'none', 'test-random'))
    out_json = tmp_path / 'scores.json'
    code = cli_main(['eval', '--dataset', 'synthetic-val', '--pairs', '2', '--size', '64x128',
                     '--max-disparity', '64', '--weights', str(weights), '--device', 'cpu',
                     '--precision', 'fp32', '--threads', '1', '--json', str(out_json),
                     '--ranges', '8,24', '--picture', str(tmp_path / 'pic' / 'first.png'),
                     '--per-pair', '--confidence', '0.5,1', '--regions'])
    assert code == 0
    # left | network, SGBM | ground truth, each 64x128 (no shrinking below 1000 px a row).
    picture = cv2.imread(str(tmp_path / 'pic' / 'first.png'))
    assert picture is not None and picture.shape == (128, 256, 3)
    text = capsys.readouterr().out
    assert '| acvnet_fast (test-random) |' in text
    assert '| OpenCV SGBM (3-way, filled) |' in text
    assert '| method | 0-8 px | 8-24 px | > 24 px |' in text
    assert '| method | out of frame | occluded | depth edges | textured | flat |' in text
    assert ('| pair | scored pixels | acvnet_fast (test-random) | OpenCV SGBM (3-way, filled) |'
            in text)
    scores = json.loads(out_json.read_text())['scores']
    for score in scores:
        ranges = score['ranges']
        assert [(r['low_px'], r['high_px']) for r in ranges] == [(0, 8), (8, 24), (24, None)]
        pixels = [r['pixels'] for r in ranges]
        assert sum(pixels) == int(text.split(' scored pixels')[0].split()[-1]) and min(pixels) > 0
        assert [r['name'] for r in score['regions']] == ['out of frame', 'occluded',
                                                         'depth edges', 'textured', 'flat']
        assert sum(r['pixels'] for r in score['regions']) == sum(pixels)
        assert min(r['pixels'] for r in score['regions']) > 0
    assert [s['method'] for s in scores] == ['acvnet_fast (test-random)',
                                             'OpenCV SGBM (3-way, filled)']
    for score in scores:  # the pairs' pixels add up, and their bad-3 average the pooled
        pairs = score['pairs']
        assert [p['name'] for p in pairs] == ['synthetic-val-0', 'synthetic-val-1']
        assert sum(p['pixels'] for p in pairs) == sum(r['pixels'] for r in score['ranges'])
        pooled = sum(p['bad3'] * p['pixels'] for p in pairs) / sum(p['pixels'] for p in pairs)
        assert pooled == pytest.approx(score['bad3'], rel=1e-6)
        assert f"| {pairs[0]['name']} | {pairs[0]['pixels']} |" in text
    network, sgbm = scores
    # SGBM's confidence is its own match mask: any threshold above 0 keeps its matches.
    kept = sgbm['confidence']
    assert [c['threshold'] for c in kept] == [0.5, 1.0]
    assert kept[0] == {**kept[1], 'threshold': 0.5}
    scored = sum(r['pixels'] for r in sgbm['ranges'])
    assert 20.0 < kept[0]['density'] < 100.0
    assert kept[0]['pixels'] == round(kept[0]['density'] / 100 * scored)
    assert kept[0]['bad3'] < sgbm['bad3']  # its matches are better than its filled holes
    assert [c['threshold'] for c in network['confidence']] == [0.5, 1.0]
    assert network['confidence'][0]['pixels'] >= network['confidence'][1]['pixels']
    assert '| method | >= 0.5 | >= 1 |' in text
    # Plausible figures: far better than chance on these scenes, not perfect.
    assert 0.3 < sgbm['epe'] < 15.0 and 1.0 < sgbm['bad3'] < 80.0
    assert sgbm['bad1'] >= sgbm['bad2'] >= sgbm['bad3']


def test_eval_cli_input_scale_resizes_both_methods(tmp_path: Path) -> None:
    weights = tmp_path / 'w.safetensors'
    save_weights(weights, build_model('acvnet_fast', max_disparity_px=64),
                 WeightsMetadata('acvnet_fast', 64, 'none', 'test-random'))
    out_json = tmp_path / 'scores.json'
    assert cli_main(['eval', '--dataset', 'synthetic-val', '--pairs', '1', '--size', '64x128',
                     '--max-disparity', '64', '--weights', str(weights), '--device', 'cpu',
                     '--precision', 'fp32', '--threads', '1', '--input-scale', '0.5',
                     '--json', str(out_json)]) == 0
    network, sgbm = json.loads(out_json.read_text())['scores']
    assert network['method'] == 'acvnet_fast (test-random, input scale 0.5)'
    assert sgbm['method'] == 'OpenCV SGBM (3-way, filled, input scale 0.5)'
    pair = load_dataset('synthetic-val', pairs=1, size=(64, 128), max_disparity_px=64)[0]
    disparity, _ = sgbm_disparity(pair.left, pair.right, max_disparity_px=64, input_scale=0.5)
    direct = disparity_metrics(disparity, pair.disparity)
    assert sgbm['epe'] == pytest.approx(direct['epe'], rel=1e-6)
    assert sgbm['bad3'] == pytest.approx(direct['bad3'], rel=1e-6)


def test_eval_cli_names_a_runtime_backend(tmp_path: Path,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip('openvino')
    monkeypatch.setenv('ACV_ROS_CACHE_DIR', str(tmp_path / 'cache'))
    weights = tmp_path / 'w.safetensors'
    save_weights(weights, build_model('acvnet_fast', max_disparity_px=64),
                 WeightsMetadata('acvnet_fast', 64, 'none', 'test-random'))
    common = ['eval', '--dataset', 'synthetic-val', '--pairs', '1', '--size', '64x128',
              '--max-disparity', '64', '--weights', str(weights), '--device', 'cpu',
              '--precision', 'fp32', '--threads', '1', '--methods', 'network']
    scores = {}
    for backend in ('torch', 'openvino'):
        out_json = tmp_path / f'{backend}.json'
        assert cli_main([*common, '--backend', backend, '--json', str(out_json)]) == 0
        scores[backend] = json.loads(out_json.read_text())['scores'][0]
    assert scores['torch']['method'] == 'acvnet_fast (test-random)'
    assert scores['openvino']['method'] == 'acvnet_fast (test-random, openvino)'
    assert scores['openvino']['epe'] == pytest.approx(scores['torch']['epe'], abs=0.05)


def test_eval_cli_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        cli_main(['eval', '--ranges', '48,24', '--methods', 'sgbm'])
    assert exit_info.value.code == 2
    assert 'increasing positive disparities' in capsys.readouterr().err
    assert cli_main(['eval', '--methods', 'sgbm,magic']) == 2
    assert 'expected network and/or sgbm' in capsys.readouterr().err
    assert cli_main(['eval', '--dataset', str(tmp_path / 'nowhere'), '--methods', 'sgbm']) == 2
    assert 'not one of' in capsys.readouterr().err
    assert cli_main(['eval', '--methods', 'sgbm', '--input-scale', '3']) == 2
    assert '--input-scale must be in (0, 2], got 3' in capsys.readouterr().err
