"""Array aliases shared by the layers: images of any dtype the session takes, and disparities."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ['FloatImage', 'Image']

#: An image as the session takes it: H x W or H x W x 3, uint8, uint16 or float in [0, 1].
Image = npt.NDArray[Any]
#: A disparity (or confidence) map in float32, H x W.
FloatImage = npt.NDArray[np.float32]
