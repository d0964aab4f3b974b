"""Training precision: bf16 autocast only where it is fast and safe.

bf16 backward of large 3D convolutions crashes some CPU builds of PyTorch, so on CPU the
1/2-resolution volume must stay small and a subprocess probe must survive one backward at
the training shape (:func:`resolve_training_precision`); otherwise fp32.
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import torch

from acv_core.errors import DeviceError, InputError
from acv_core.inference.session import (
    cpu_has_fast_bf16,
)
from acv_core.training.config import (
    _PROBE_CODE,
    CPU_BF16_MAX_VOXELS,
    NUM_HYPOTHESES,
    PROBE_TIMEOUT_S,
)

__all__ = [
    'bf16_volume_is_safe',
    'probe_bf16_backward',
    'resolve_training_precision',
]

# --------------------------------------------------------------------------------------
# Precision guard


def bf16_volume_is_safe(crop: tuple[int, int]) -> bool:
    """Whether the per-sample 1/2-resolution volume is small enough for CPU bf16 backward."""
    return NUM_HYPOTHESES * (crop[0] // 2) * (crop[1] // 2) <= CPU_BF16_MAX_VOXELS


def probe_bf16_backward(batch: int, crop: tuple[int, int], *, code: str = _PROBE_CODE,
                        timeout_s: float = PROBE_TIMEOUT_S) -> bool:
    """Run one bf16 backward of 3D convolutions at the training shape in a subprocess.

    A crash (e.g. a segmentation fault), an error or a timeout means bf16 is unsafe.
    """
    args = [sys.executable, '-c', code, str(batch), str(crop[0] // 2), str(crop[1] // 2)]
    env = dict(os.environ, OMP_NUM_THREADS='1')
    try:
        done = subprocess.run(args, capture_output=True, timeout=timeout_s, env=env, check=False)
    except (subprocess.TimeoutExpired, OSError):
        return False
    return done.returncode == 0


def resolve_training_precision(precision: str, device: torch.device, *, batch: int,
                               crop: tuple[int, int]) -> str:
    """``'fp32'`` or ``'bf16'`` for training (see the module docstring for the rules)."""
    name = precision.strip().lower()
    if name not in ('auto', 'fp32', 'bf16'):
        raise InputError(f"training precision must be 'auto', 'fp32' or 'bf16', got {precision!r}"
                         ' (fp16 would need loss scaling)')
    if name == 'fp32':
        return 'fp32'
    if device.type == 'cuda':
        if torch.cuda.is_bf16_supported():
            return 'bf16'
        if name == 'bf16':
            raise DeviceError(f'bf16 is not supported by {device}')
        return 'fp32'
    if name == 'auto' and not cpu_has_fast_bf16():
        return 'fp32'
    if name == 'bf16' and not cpu_has_fast_bf16():
        warnings.warn('this CPU has no native bf16 (AMX / AVX512-BF16): bf16 training will be '
                      'far slower than fp32', stacklevel=2)
    if not bf16_volume_is_safe(crop):
        warnings.warn(f'bf16 backward of the {crop[0]}x{crop[1]} crop volume is known to crash '
                      'on CPU: training in fp32', stacklevel=2)
        return 'fp32'
    if not probe_bf16_backward(batch, crop):
        warnings.warn('a bf16 backward probe at the training shape failed: training in fp32',
                      stacklevel=2)
        return 'fp32'
    return 'bf16'
