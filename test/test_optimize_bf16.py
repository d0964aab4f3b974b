"""bf16 autocast against float32 on the held-out synthetic set: EPE drift <= 0.05 px.

With the shipped ACVNet-Fast weights when they exist; otherwise with random weights whose
classifier outputs are scaled down (see test_optimize.tempered_network): raw random weights
make a network so sharp that a 1e-6 change of the input moves single pixels by a pixel, and
the drift would measure that chaos, not the precision of the bf16 path.

On CPUs without AMX / AVX512-BF16 PyTorch runs bf16 convolutions through slow reference
kernels (tens of times slower than float32), hence the tiny images and the ``slow`` mark.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_optimize import MAX_DISP, tempered_network

from acv_core.datasets.synthetic import validation_set
from acv_core.evaluation.metrics import epe
from acv_core.inference.session import StereoMatcher
from acv_core.inference.weights import default_weights_path

#: The largest EPE change bf16 may cause (px).
MAX_EPE_DRIFT_PX = 0.05
PAIRS, HEIGHT, WIDTH = 3, 64, 128


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_bf16_epe_drift_on_the_validation_set() -> None:
    torch.set_num_threads(2)
    shipped = default_weights_path('acvnet_fast')
    model = None if shipped is not None else tempered_network()
    pairs = validation_set(PAIRS, height=HEIGHT, width=WIDTH, max_disparity_px=WIDTH / 4)
    scores = {}
    for precision in ('fp32', 'bf16'):
        matcher = StereoMatcher(
            'acvnet_fast', model=model, weights=shipped, device='cpu', precision=precision,
            max_disparity_px=MAX_DISP,
        )
        assert matcher.precision == precision
        errors = []
        for pair in pairs:
            result = matcher.match(pair.left, pair.right)
            assert np.isfinite(result.disparity).all()
            errors.append(epe(result.disparity, pair.disparity))
        scores[precision] = float(np.mean(errors))
    drift = abs(scores['bf16'] - scores['fp32'])
    assert drift <= MAX_EPE_DRIFT_PX, f'EPE fp32 {scores["fp32"]:.4f}, bf16 {scores["bf16"]:.4f}'
