"""``acv-bag bench``: the node, DDS and bag sections of the report on a tiny input (never its
timings), around the same figures as ``acv-stereo bench``."""

from __future__ import annotations

from typing import Any

import pytest
from test_bench import positive
from test_bench import run_json as bench_json

from acv_ros.bag.cli import main


def run_json(capsys: pytest.CaptureFixture[str], *extra: str) -> dict[str, Any]:
    return bench_json(capsys, *extra, command=main)


def test_dds_needs_node(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(['bench', '--height', '64', '--width', '128', '--dds']) == 2
    assert '--dds needs --node' in capsys.readouterr().err


def test_core_stereo_bench_has_no_ros_flags(capsys: pytest.CaptureFixture[str]) -> None:
    from acv_core.cli import main as stereo_main

    with pytest.raises(SystemExit):
        stereo_main(['bench', '--node'])
    assert 'unrecognized arguments: --node' in capsys.readouterr().err


@pytest.mark.ros
def test_node_and_bag_reports(capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip('rclpy')
    report = run_json(capsys, '--no-sgbm', '--no-flops')  # neither flag: both sections
    assert report['model'] == 'acvnet_fast' and report['median_ms'] > 0
    node = report['node']
    for key in ('pure_inference_ms', 'sync_ms', 'pipeline_ms', 'inference_ms', 'messages_ms',
                'end_to_end_ms', 'conversion_and_depth_ms', 'ratio'):
        assert isinstance(node[key], float), key
    assert node['end_to_end_ms'] >= node['pipeline_ms'] >= node['inference_ms'] > 0
    bag = report['bag']
    assert bag['pairs'] == 1
    for key in ('elapsed_s', 'pairs_per_s', 'inference_pairs_per_s', 'ratio'):
        assert positive(bag[key]), key


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_dds_report(capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip('rclpy')
    report = run_json(capsys, '--node', '--dds', '--no-sgbm', '--no-flops')
    node = report['node']
    assert positive(node['dds_end_to_end_ms']) and positive(node['dds_ratio'])
