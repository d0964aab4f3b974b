"""acv_core: ACVNet-Fast and ACVNet stereo matching in pure PyTorch and NumPy.

This package never imports rclpy; the ROS 2 side lives in :mod:`acv_ros`.
"""

from __future__ import annotations

__all__ = [
    '__version__',
]

__version__ = '0.1.0'
