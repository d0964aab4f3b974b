"""``acv-bag eval``: golden numbers computed by hand, invalid pixels, pairing by stamp."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from acv_ros.bag.cli import main
from acv_ros.bag.eval import disparity_to_array, evaluate_bag, float_image_to_array
from acv_ros.bag.io import BagError, BagWriter
from acv_ros.bag.sample import SampleCamera, disparity_image_message, image_message

NS = 1_000_000_000
SIZE = (40, 32)
CAMERA = SampleCamera.for_size(*SIZE)


def _write(path, frames, *, noc=None, topics=('/disparity', '/gt/disparity')):
    """frames: list of (stamp_ns, prediction or None, ground truth or None)."""
    ts = get_typestore(Stores.ROS2_KILTED)
    with BagWriter(path, typestore=ts) as writer:
        for topic in topics:
            writer.add_topic(topic, 'stereo_msgs/msg/DisparityImage')
        if noc is not None:
            writer.add_topic('/gt/non_occluded', 'sensor_msgs/msg/Image')
        for stamp, pred, gt in frames:
            if gt is not None:
                writer.write(topics[1], stamp + 1, disparity_image_message(
                    ts, gt, CAMERA, stamp, max_disparity=64.0))
            if noc is not None:
                writer.write('/gt/non_occluded', stamp + 2, image_message(
                    ts, np.where(noc, 255, 0).astype(np.uint8), 'mono8', stamp, 'left'))
            if pred is not None:
                msg = disparity_image_message(ts, pred, CAMERA, stamp, max_disparity=64.0)
                msg.min_disparity = 1.0
                writer.write(topics[0], stamp + 3, msg)
    return path


def _gt():
    return np.full((SIZE[1], SIZE[0]), 20.0, np.float32)


def test_golden_numbers(tmp_path):
    gt = _gt()
    pred = gt.copy()
    # 1280 pixels: 640 exact, 320 off by 1.5 px, 160 off by 2.5 px, 160 off by 5 px.
    pred.reshape(-1)[640:960] += 1.5
    pred.reshape(-1)[960:1120] -= 2.5
    pred.reshape(-1)[1120:] += 5.0
    report = evaluate_bag(_write(tmp_path / 'bag', [(NS, pred, gt)]))
    assert report.frames == 1 and report.missing_gt == 0
    assert report.metrics['epe'] == pytest.approx((320 * 1.5 + 160 * 2.5 + 160 * 5) / 1280)
    assert report.metrics['bad1'] == pytest.approx(50.0)
    assert report.metrics['bad2'] == pytest.approx(25.0)
    assert report.metrics['bad3'] == pytest.approx(12.5)
    assert report.metrics['d1'] == pytest.approx(12.5)  # 5 px > 3 px and > 5 % of 20 px
    assert report.density == pytest.approx(100.0)
    assert report.metrics_noc == {}


def test_invalid_predictions_lower_the_density_and_count_as_outliers(tmp_path):
    gt = _gt()
    pred = gt.copy()
    pred[:, :10] = 0.0  # below the message's min_disparity (1): invalid
    report = evaluate_bag(_write(tmp_path / 'bag', [(NS, pred, gt)]))
    assert report.density == pytest.approx(75.0)
    assert report.metrics['epe'] == pytest.approx(0.0)
    assert report.metrics['bad3'] == pytest.approx(25.0)


def test_frames_pair_by_stamp_average_and_non_occluded(tmp_path):
    gt = _gt()
    noc = np.zeros(gt.shape, bool)
    noc[:, 20:] = True
    off_left = gt.copy()
    off_left[:, :20] += 4.0
    frames = [(NS, gt + 1.0, gt), (2 * NS, off_left, gt), (3 * NS, gt, None)]
    report = evaluate_bag(_write(tmp_path / 'bag', frames, noc=noc))
    assert report.frames == 2 and report.missing_gt == 1
    assert report.metrics['epe'] == pytest.approx((1.0 + 2.0) / 2)
    assert report.metrics_noc['epe'] == pytest.approx((1.0 + 0.0) / 2)
    assert [f['stamp_ns'] for f in report.per_frame] == [NS, 2 * NS]


def test_ground_truth_from_another_bag(tmp_path):
    gt = _gt()
    truth = _write(tmp_path / 'truth', [(NS, None, gt), (2 * NS, None, gt)])
    pred = _write(tmp_path / 'pred', [(2 * NS, gt + 0.5, None)])
    report = evaluate_bag(pred, gt_path=truth)
    assert report.frames == 1 and report.metrics['epe'] == pytest.approx(0.5)


def test_errors(tmp_path):
    gt = _gt()
    bag = _write(tmp_path / 'bag', [(NS, None, gt)], topics=('/x', '/gt/disparity'))
    with pytest.raises(BagError, match=r'missing topic\(s\) /disparity'):
        evaluate_bag(bag)
    apart = _write(tmp_path / 'apart', [(NS, gt, None), (2 * NS, None, gt)])
    with pytest.raises(BagError, match='no /disparity frame has a /gt/disparity frame'):
        evaluate_bag(apart)


def test_cli_json(tmp_path, capsys):
    gt = _gt()
    bag = _write(tmp_path / 'bag', [(NS, gt + 2.0, gt)])
    assert main(['eval', str(bag), '--json', '--per-frame']) == 0
    data = json.loads(capsys.readouterr().out)
    assert data['frames'] == 1 and data['all']['epe'] == pytest.approx(2.0)
    assert len(data['per_frame']) == 1
    assert main(['eval', str(bag)]) == 0
    assert 'EPE 2.000 px' in capsys.readouterr().out


def test_float_image_decoding(tmp_path):
    ts = get_typestore(Stores.ROS2_KILTED)
    values = np.arange(12, dtype=np.float32).reshape(3, 4)
    msg = disparity_image_message(ts, values, CAMERA, NS, max_disparity=64.0)
    np.testing.assert_array_equal(float_image_to_array(msg.image), values)
    # Big-endian data with row padding decodes the same.
    padded = np.zeros((3, 6), '>f4')
    padded[:, :4] = values
    msg.image.data = padded.view(np.uint8).reshape(-1)
    msg.image.step, msg.image.is_bigendian = 24, 1
    np.testing.assert_array_equal(float_image_to_array(msg.image), values)
    msg.min_disparity = 5.0
    decoded = disparity_to_array(msg)
    assert math.isnan(decoded[0, 0]) and decoded[1, 1] == 5.0
    msg.image.data = msg.image.data[:10]
    with pytest.raises(BagError, match='bytes'):
        float_image_to_array(msg.image)
    msg.image.encoding = 'mono8'
    with pytest.raises(BagError, match='32FC1'):
        float_image_to_array(msg.image)


def test_ranges_pool_pixels_of_all_frames(tmp_path, capsys):
    near = _gt()  # 20 px everywhere
    far = np.full_like(near, 50.0)
    far[:, :20] = 100.0
    # Frame 1: every 20 px pixel off by 4; frame 2: 50 px exact, 100 px off by 1.
    frames = [(NS, near + 4.0, near), (2 * NS, np.where(far > 60, far + 1.0, far), far)]
    report = evaluate_bag(_write(tmp_path / 'bag', frames), range_edges=(24.0, 64.0))
    assert [(r.low, r.high, r.pixels) for r in report.ranges] == [
        (0.0, 24.0, 1280), (24.0, 64.0, 640), (64.0, math.inf, 640)]
    low, middle, high = (r.metrics for r in report.ranges)
    assert low['epe'] == pytest.approx(4.0) and low['bad3'] == pytest.approx(100.0)
    assert middle['epe'] == pytest.approx(0.0) and middle['bad1'] == pytest.approx(0.0)
    assert high['epe'] == pytest.approx(1.0) and high['bad1'] == pytest.approx(0.0)
    # Frame-averaged overall EPE: (4 + 0.5) / 2.
    assert report.metrics['epe'] == pytest.approx(2.25)
    bag = tmp_path / 'bag'
    assert main(['eval', str(bag), '--ranges', '24,64,200', '--json']) == 0
    data = json.loads(capsys.readouterr().out)
    assert [r['high_px'] for r in data['ranges']] == [24.0, 64.0, 200.0, None]
    assert data['ranges'][3]['pixels'] == 0 and data['ranges'][3]['epe'] is None
    assert data['ranges'][2]['epe'] == pytest.approx(1.0)
    assert main(['eval', str(bag), '--ranges', '24,64']) == 0
    out = capsys.readouterr().out
    assert '0-24 px  50.0 %  EPE 4.000 px  bad3 100.00 %' in out
    assert '> 64 px  25.0 %  EPE 1.000 px' in out
    with pytest.raises(SystemExit):
        main(['eval', str(bag), '--ranges', '64,24'])
    assert 'increasing positive disparities' in capsys.readouterr().err
