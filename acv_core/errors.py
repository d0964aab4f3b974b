"""Exceptions raised by :mod:`acv_core`.

Every error a user can cause derives from :class:`AcvError`, so command-line tools can
print one line and exit non-zero without a traceback.
"""

from __future__ import annotations

__all__ = [
    'AcvError',
    'DeviceError',
    'InputError',
    'WeightsError',
]


class AcvError(Exception):
    """Base class of every error raised on purpose by acv_core."""


class InputError(AcvError, ValueError):
    """Bad images or arguments given to a network, the session or a metric."""


class WeightsError(AcvError):
    """A weights file is missing, unreadable, unsafe, or does not fit the network."""


class DeviceError(AcvError):
    """A device or precision was requested that this machine cannot provide."""
