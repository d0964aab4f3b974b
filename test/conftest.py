"""Shared pytest fixtures and settings for the acv_ros test suite."""

from __future__ import annotations

import os

import pytest
import torch

# Every process that starts rclpy (this one and the ones the tests spawn) keeps DDS
# discovery on this machine.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')


@pytest.fixture(autouse=True)
def _deterministic_torch() -> None:
    torch.manual_seed(0)


# OpenVINO's CPU runtime, once loaded into a process, can make a later in-process SIGINT
# (the interrupt tests of acv-bag process and train-refinement) end that process with a
# segmentation fault. Tests marked ``isolated`` therefore run in a pytest child process of
# their own, and this process only reports the child's result.
os.environ['OPENVINO_TELEMETRY_OPTOUT'] = '1'
ISOLATED_CHILD = 'ACV_TEST_ISOLATED_CHILD'


@pytest.hookimpl(tryfirst=True)
def pytest_pyfunc_call(pyfuncitem: pytest.Function) -> bool | None:
    if pyfuncitem.get_closest_marker('isolated') is None or os.environ.get(ISOLATED_CHILD):
        return None
    import subprocess
    import sys

    env = {**os.environ, ISOLATED_CHILD: '1'}
    proc = subprocess.run(
        [sys.executable, '-m', 'pytest', '-q', '-p', 'no:cacheprovider', '--no-header',
         '-rN', pyfuncitem.nodeid],
        cwd=pyfuncitem.config.rootpath, env=env, capture_output=True, text=True, check=False,
    )
    if proc.returncode != 0:
        pytest.fail(f'isolated run of {pyfuncitem.nodeid} failed (exit {proc.returncode}):\n'
                    f'{proc.stdout[-4000:]}{proc.stderr[-2000:]}', pytrace=False)
    return True
