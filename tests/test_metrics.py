"""Known answers of geo_relight.metrics (Chen & Koltun's MPI Sintel scoring)."""

from __future__ import annotations

import numpy as np
import pytest

from geo_relight.metrics import ck_lmse, ck_mse


@pytest.fixture()
def truth():
    return np.random.default_rng(0).uniform(0.1, 0.9, (40, 60, 3))


def test_ck_mse_is_scale_invariant_and_clipped(truth):
    assert ck_mse(0.5 * truth, truth) == pytest.approx(0.0, abs=1e-20)
    # a constant estimate: k c = mean(b), error = variance of b over all values
    assert ck_mse(np.full_like(truth, 0.3), truth) == pytest.approx(float(np.var(truth)), rel=1e-12)
    # k a > 1 is clipped at 1 before the error: a = b except one value far too bright
    a = truth.copy()
    a[0, 0, 0] = 100.0
    k = float(np.sum(a * truth) / np.sum(a * a))
    expect = np.minimum(k * a, 1.0) - truth
    assert ck_mse(a, truth) == pytest.approx(float(np.mean(expect**2)), rel=1e-12)
    assert k * 100.0 > 1.0  # the clip acted


def test_ck_mse_gray_is_replicated(truth):
    g = truth.mean(axis=2)
    assert ck_mse(g, g) == pytest.approx(0.0, abs=1e-20)
    assert ck_mse(g, np.repeat(g[..., None], 3, axis=2)) == pytest.approx(0.0, abs=1e-20)


def test_ck_lmse_windows(truth):
    # one window covering the image is ck_mse itself
    assert ck_lmse(np.full_like(truth, 0.5), truth, window=40) == pytest.approx(
        np.mean([ck_mse(np.full((40, 40, 3), 0.5), truth[:, j : j + 40]) for j in (0, 20)]), rel=1e-12)
    # default window round(0.1 max(H, W)) = 6, step 3: a per-window gain is free, a global one is not
    ramp = np.linspace(0.5, 2.0, truth.shape[1])[None, :, None]
    assert ck_lmse(truth * ramp, truth) < 0.1 * ck_mse(truth * ramp, truth)
    assert ck_lmse(3.0 * truth, truth) == pytest.approx(0.0, abs=1e-20)


def test_ck_errors(truth):
    with pytest.raises(ValueError, match="ck_mse"):
        ck_mse(truth[:, :-1], truth)
    with pytest.raises(ValueError, match="window"):
        ck_lmse(truth, truth, window=50)
