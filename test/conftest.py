"""Shared pytest fixtures and settings for the acv_ros test suite."""

from __future__ import annotations

import os

import pytest
import torch

# Every process that starts rclpy (this one and the ones the tests spawn) keeps DDS
# discovery on this machine.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
# OpenVINO's converter reports usage over the network without this (export.import_openvino).
os.environ['OPENVINO_TELEMETRY_OPTOUT'] = '1'


@pytest.fixture(autouse=True)
def _deterministic_torch() -> None:
    torch.manual_seed(0)
