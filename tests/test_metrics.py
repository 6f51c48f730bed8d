"""Tests of geo_relight.metrics: known answers from analytic images and normal fields."""

from __future__ import annotations

import numpy as np
import pytest

from geo_relight import metrics as M
from geo_relight.io import linear_to_srgb
from geo_relight.metrics import ck_lmse, ck_mse


def _rng_image(seed=0, h=40, w=48):
    rng = np.random.default_rng(seed)
    return (0.05 + 0.5 * rng.random((h, w, 3))).astype(np.float32)


# --- normal-gradient energy -------------------------------------------------------------------------


def test_normal_gradient_energy_known_answers():
    h, w = 12, 20
    const = np.zeros((h, w, 3))
    const[..., 2] = -1.0
    assert M.normal_gradient_energy(const) == 0.0
    # normals turning by delta per column about the y axis: |n_q - n_p|^2 = 2 - 2 cos(delta) on the
    # (W - 1) H column pairs, 0 on the (H - 1) W row pairs
    delta = np.radians(3.0)
    a = delta * np.arange(w)[None, :].repeat(h, 0)
    n = np.stack([np.sin(a), np.zeros_like(a), -np.cos(a)], -1)
    nx, ny = (w - 1) * h, (h - 1) * w
    expect = (2 - 2 * np.cos(delta)) * nx / (nx + ny)
    assert M.normal_gradient_energy(n) == pytest.approx(expect, rel=1e-12)
    # facets: the same total turn in steps of 4 columns has about 4x the energy
    af = delta * (4 * (np.arange(w) // 4))[None, :].repeat(h, 0)
    facet = np.stack([np.sin(af), np.zeros_like(af), -np.cos(af)], -1)
    assert 3.0 < M.normal_gradient_energy(facet) / M.normal_gradient_energy(n) < 4.5
    # zero normals and the mask leave pairs out
    n2 = n.copy()
    n2[:, 10:] = 0.0
    m = np.zeros((h, w), bool)
    m[:, :10] = True
    assert M.normal_gradient_energy(n2) == pytest.approx(M.normal_gradient_energy(n, m))
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        M.normal_gradient_energy(n[..., :2])
    with pytest.raises(ValueError, match="no pair"):
        M.normal_gradient_energy(np.zeros((h, w, 3)))


# --- SSIM -------------------------------------------------------------------------------------------


def _ssim_by_hand(x, y):
    """Wang et al. 2004 with a Gaussian 11x11, sigma 1.5 window on [0, 1] images (OpenCV's reflect-101 border)."""
    import cv2

    def g(a):
        return cv2.GaussianBlur(a, (11, 11), 1.5)

    c1, c2 = 0.01**2, 0.03**2
    mx, my = g(x), g(y)
    sxx, syy, sxy = g(x * x) - mx * mx, g(y * y) - my * my, g(x * y) - mx * my
    return ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))


def test_ssim_luma_is_one_up_to_a_gain_and_matches_the_formula():
    t = _rng_image(0)
    assert M.ssim_luma(t, t) == pytest.approx(1.0, abs=1e-9)
    assert M.ssim_luma(0.25 * t, t) == pytest.approx(1.0, abs=1e-6)  # the best scale undoes the gain
    rng = np.random.default_rng(1)
    p = np.clip(t + 0.05 * rng.standard_normal(t.shape), 0.0, None).astype(np.float32)
    yp, yt = M.luma(p), M.luma(t)
    a = float((yp * yt).sum() / (yp * yp).sum())
    ref = _ssim_by_hand(np.clip(linear_to_srgb(a * yp).astype(np.float64), 0, 1),
                        np.clip(linear_to_srgb(yt).astype(np.float64), 0, 1))
    assert M.ssim_luma(p, t) == pytest.approx(float(ref.mean()), abs=1e-9)
    assert M.ssim_luma(p, t) < 0.99


def test_ssim_luma_known_answer_on_flat_regions():
    # truth flat 0.2; prediction 0.2 on the left half and 0 on the right: the best gain is exactly 1, so far
    # from the step the windows are flat and SSIM = 1 (left) and C1 / (y^2 + C1) (right), y = sRGB(0.2)
    h, w = 30, 60
    t = np.full((h, w), 0.2)
    p = t.copy()
    p[:, w // 2 :] = 0.0
    left = np.zeros((h, w), bool)
    left[:, :20] = True
    right = np.zeros((h, w), bool)
    right[:, 40:] = True
    y = float(linear_to_srgb(np.float64(0.2)))
    c1 = 0.01**2
    assert M.ssim_luma(p, t, left) == pytest.approx(1.0, abs=1e-9)
    assert M.ssim_luma(p, t, right) == pytest.approx(c1 / (y * y + c1), rel=1e-6)


# --- gradient error ---------------------------------------------------------------------------------


def test_gradient_error_known_answers():
    h, w = 16, 24
    k = 0.05
    u = np.arange(w)[None, :].repeat(h, 0)
    t = np.exp(k * u) - M.LOG_EPS  # log(Y_gt + eps) = k u exactly
    assert M.gradient_error(3.0 * t, t) == pytest.approx(0.0, abs=1e-9)  # the best scale undoes the gain
    flat = np.full((h, w), 0.7)  # its log gradient is 0 whatever the gain: error k on column pairs only
    nx, ny = (w - 1) * h, (h - 1) * w
    assert M.gradient_error(flat, t) == pytest.approx(k * nx / (nx + ny), rel=1e-9)
    # RGB and luma give the same answer; the mask restricts the pairs
    rgb = np.repeat(t[..., None], 3, -1)
    assert M.gradient_error(np.repeat(flat[..., None], 3, -1), rgb) == pytest.approx(M.gradient_error(flat, t))
    m = np.zeros((h, w), bool)
    m[:, :1] = True  # a single column: row pairs only, where both are flat
    assert M.gradient_error(flat, t, m) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("fn", [M.ssim_luma, M.gradient_error])
def test_relight_metrics_reject_bad_inputs(fn):
    t = _rng_image(2)
    with pytest.raises(ValueError, match="shapes differ"):
        fn(t[:-1], t)
    with pytest.raises(ValueError, match="linear RGB or"):
        fn(t[..., :2], t[..., :2])
    with pytest.raises(ValueError, match="no pixel"):
        fn(t, t, np.zeros(t.shape[:2], bool))
    with pytest.raises(ValueError, match="mask shape"):
        fn(t, t, np.ones((3, 3), bool))


def test_gain_mask_scores_a_part_under_the_gain_of_the_whole():
    t = _rng_image(3)
    part = np.zeros(t.shape[:2], bool)
    part[:, : t.shape[1] // 2] = True
    p = t.copy()
    p[part] *= 2.0  # the left half twice too bright: its own best gain (1/2) would hide that
    whole = np.ones(t.shape[:2], bool)
    assert M.si_psnr(p, t, part) == float("inf")
    assert M.si_psnr(p, t, part, gain_mask=whole) < 30.0
    own = M.ssim_luma(p, t, part)  # < 1 only where the windows reach into the other half
    assert own > 0.97 and M.ssim_luma(p, t, part, gain_mask=whole) < own - 0.005
    assert M.gradient_error(p, t, part) == pytest.approx(0.0, abs=1e-9)
    assert M.gradient_error(p, t, part, gain_mask=whole) >= 0.0
    with pytest.raises(ValueError, match="gain_mask selects no pixel"):
        M.ssim_luma(p, t, part, gain_mask=np.zeros(t.shape[:2], bool))


# --- Chen & Koltun's MPI Sintel scoring -------------------------------------------------------------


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
