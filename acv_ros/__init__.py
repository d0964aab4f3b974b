"""acv_ros: the ROS 2 stereo depth node and bag tools built on :mod:`acv_core`."""

from __future__ import annotations

from acv_core import __version__

__all__ = ['__version__']
