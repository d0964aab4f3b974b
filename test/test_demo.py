"""``make demo``: the picture strip, the untrained fallback and one small run end to end."""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import pytest
from test_bag_support import keep_torch_threads  # noqa: F401
from test_node_support import make_random_weights

from acv_ros import demo
from acv_ros.bag.io import BagReader


def test_picture_strip_layout_and_error_colours():
    height, width = 40, 48
    left = np.full((height, width, 3), 128, np.uint8)
    gt = np.full((height, width), 10.0, np.float32)
    pred = gt.copy()
    pred[:, :8] = np.nan  # invalid
    pred[:, 40:] += 10.0  # far off: saturated error
    strip = demo.picture_strip(left, pred, gt, trained=True)
    label = demo._LABEL_HEIGHT
    assert strip.shape == (height + label, 4 * width, 3) and strip.dtype == np.uint8
    tiles = [strip[label:, i * width:(i + 1) * width] for i in range(4)]
    np.testing.assert_array_equal(tiles[0], left)
    assert not tiles[1][:, :8].any()  # invalid disparity is black
    np.testing.assert_array_equal(tiles[1][:, 10:30], tiles[2][:, 10:30])  # exact = same colour
    saturated = cv2.applyColorMap(np.array([[255]], np.uint8), cv2.COLORMAP_INFERNO)[0, 0]
    zero = cv2.applyColorMap(np.array([[0]], np.uint8), cv2.COLORMAP_INFERNO)[0, 0]
    assert (tiles[3][:, 42] == saturated).all() and (tiles[3][:, 20] == zero).all()


def test_without_shipped_weights_an_untrained_network_is_announced(tmp_path, monkeypatch,
                                                                    capsys):
    monkeypatch.setattr('acv_core.inference.weights.default_weights_path', lambda variant: None)
    args = argparse.Namespace(weights=None, max_disparity=None)
    path, trained = demo._weights(args, tmp_path)
    assert not trained and path.is_file() and 'untrained' in path.name
    assert demo._max_disparity(args, path) == demo.UNTRAINED_MAX_DISPARITY_PX
    out = capsys.readouterr().out
    assert 'UNTRAINED' in out and '--weights' in out


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.usefixtures('keep_torch_threads')
def test_small_demo_end_to_end(tmp_path, capsys):
    weights = make_random_weights(tmp_path / 'w.safetensors', max_disparity_px=16)
    out = tmp_path / 'demo'
    code = demo.main(['--out', str(out), '--pairs', '2', '--size', '64x48',
                      '--scene-max-disparity', '12', '--max-disparity', '16', '--threads', '1',
                      '--weights', str(weights)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert '2 of 2 pairs came back from the node' in text
    assert 'demo: EPE ' in text and 'over 2 frames' in text
    strip = cv2.imread(str(out / 'strip.png'))
    assert strip.shape == (48 + demo._LABEL_HEIGHT, 4 * 64, 3)
    with BagReader(out / 'live') as bag:
        assert bag.message_counts == {'/disparity': 2, '/depth': 2, '/confidence': 2}
    # The recorder stopped by itself once every pair was in, not at a timeout.
    assert '6 messages recorded' in (out / 'logs' / 'record.log').read_text()
    assert 'stopped: 2 left and 2 right images, 2 pairs, 2 published, 0 dropped' in (
        out / 'logs' / 'node.log').read_text()
    # A second run replaces the previous outputs.
    assert demo.main(['--out', str(out), '--pairs', '1', '--size', '64x48',
                      '--scene-max-disparity', '12', '--max-disparity', '16', '--threads', '1',
                      '--weights', str(weights)]) == 0
