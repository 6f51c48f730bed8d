"""Known answers of the SH math (geo_relight.sh)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geo_relight import sh


def sphere_quadrature(n: int = 24):
    """Gauss-Legendre in cos(theta) x uniform phi: exact for polynomials of degree < 2n on the sphere."""
    x, w = np.polynomial.legendre.leggauss(n)
    phi = (np.arange(2 * n) + 0.5) * math.pi / n
    ct, ph = np.meshgrid(x, phi, indexing="ij")
    st = np.sqrt(1.0 - ct**2)
    dirs = np.stack([st * np.cos(ph), st * np.sin(ph), ct], axis=-1).reshape(-1, 3)
    weights = np.repeat(w, 2 * n) * (math.pi / n)
    return dirs, weights


def test_counts():
    assert [sh.n_coeffs(o) for o in range(5)] == [1, 4, 9, 16, 25]
    assert sh.order_of(25) == 4
    with pytest.raises(ValueError, match="not a valid SH coefficient count"):
        sh.order_of(10)
    with pytest.raises(ValueError, match="order must be >= 0"):
        sh.n_coeffs(-1)


def test_y00_and_shapes():
    b = sh.sh_basis(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]), 4)
    assert b.shape == (2, 25) and b.dtype == np.float64
    np.testing.assert_allclose(b[:, 0], 1.0 / (2.0 * math.sqrt(math.pi)))
    assert abs(b[0, 0] - 0.282095) < 1e-6
    assert sh.sh_basis(np.zeros((4, 5, 3)), 2).shape == (4, 5, 9)


def test_first_band_convention():
    # no Condon-Shortley phase: Y_1,-1 = c y, Y_10 = c z, Y_11 = c x, index l*l+l+m
    d = np.array([0.3, -0.5, 0.81])
    d /= np.linalg.norm(d)
    c = math.sqrt(3.0 / (4.0 * math.pi))
    np.testing.assert_allclose(sh.sh_basis(d, 1)[1:], c * np.array([d[1], d[2], d[0]]), rtol=1e-12)


def test_closed_form_band3():
    # band 3 comes from scipy; compare with its closed forms (Sloan 2008 table)
    d = np.array([0.3, 0.5, 0.81])
    x, y, z = d / np.linalg.norm(d)
    b = sh.sh_basis(d, 3)
    np.testing.assert_allclose(b[9], 0.5900435899 * y * (3 * x * x - y * y), rtol=1e-8)
    np.testing.assert_allclose(b[12], 0.3731763326 * z * (5 * z * z - 3), rtol=1e-8)
    np.testing.assert_allclose(b[15], 0.5900435899 * x * (x * x - 3 * y * y), rtol=1e-8)


def test_zero_direction_gives_zero_row():
    b = sh.sh_basis(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 2.0]]), 3)
    assert np.all(b[0] == 0)
    np.testing.assert_allclose(b[1], sh.sh_basis(np.array([0.0, 0.0, 1.0]), 3))
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 3\)"):
        sh.sh_basis(np.zeros((3, 2)))


def test_orthonormal_by_quadrature():
    dirs, w = sphere_quadrature(24)
    b = sh.sh_basis(dirs, 4)
    gram = b.T @ (b * w[:, None])
    np.testing.assert_allclose(gram, np.eye(25), atol=1e-12)


def test_constant_radiance():
    dirs, w = sphere_quadrature(16)
    c = sh.sh_basis(dirs, 2).T @ w  # projection of radiance 1
    np.testing.assert_allclose(c[0], 2.0 * math.sqrt(math.pi), rtol=1e-12)
    np.testing.assert_allclose(c[1:], 0.0, atol=1e-12)
    rng = np.random.default_rng(0)
    normals = rng.standard_normal((50, 3))
    e = sh.eval_sh(sh.radiance_to_irradiance(c), normals)
    np.testing.assert_allclose(e, math.pi, rtol=1e-12)


def test_clamped_cosine_radiance():
    # radiance max(0, cos theta) about +z is the polynomial z on the upper hemisphere and 0 below:
    # Gauss-Legendre on cos(theta) in [0, 1] times uniform phi integrates it exactly
    x, wx = np.polynomial.legendre.leggauss(12)
    mu, wmu = 0.5 * (x + 1.0), 0.5 * wx
    phi = (np.arange(24) + 0.5) * 2 * math.pi / 24
    m, p = np.meshgrid(mu, phi, indexing="ij")
    s = np.sqrt(1 - m**2)
    dirs = np.stack([s * np.cos(p), s * np.sin(p), m], -1).reshape(-1, 3)
    w = np.repeat(wmu, 24) * (2 * math.pi / 24)
    c = sh.sh_basis(dirs, 2).T @ (dirs[:, 2] * w)
    np.testing.assert_allclose(c[0], math.sqrt(math.pi) / 2, rtol=1e-12)
    np.testing.assert_allclose(c[2], math.sqrt(math.pi / 3), rtol=1e-12)
    np.testing.assert_allclose(c[[1, 3, 4, 5, 7, 8]], 0.0, atol=1e-12)


@pytest.mark.parametrize(
    "l, a", [(0, math.pi), (1, 2 * math.pi / 3), (2, math.pi / 4), (3, 0.0), (4, -math.pi / 24), (5, 0.0)]
)
def test_lambert_bands(l, a):
    assert sh.lambert_band(l) == pytest.approx(a, abs=1e-15)


def test_lambert_bands_expanded_and_errors():
    a = sh.lambert_bands(2)
    assert a.shape == (9,)
    np.testing.assert_allclose(a, [math.pi] + [2 * math.pi / 3] * 3 + [math.pi / 4] * 5)
    with pytest.raises(ValueError, match="band l must be >= 0"):
        sh.lambert_band(-1)


def test_irradiance_radiance_round_trip():
    rng = np.random.default_rng(1)
    e = rng.standard_normal((9, 3))
    np.testing.assert_allclose(sh.radiance_to_irradiance(sh.irradiance_to_radiance(e)), e, rtol=1e-12)
    np.testing.assert_allclose(sh.irradiance_to_radiance(e[:, 0])[4], e[4, 0] * 4 / math.pi)
    # bands >= 3 of a fitted shading cannot become radiance (A_3 = 0): refused, not divided by zero
    with pytest.raises(ValueError, match="A_3 = 0"):
        sh.irradiance_to_radiance(np.ones(16))


def hemisphere_normals(h: int = 40, w: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """Normals of a sphere seen from the camera (facing it: n_z < 0), zero outside the disc."""
    v, u = np.mgrid[0:h, 0:w]
    x = (u + 0.5 - w / 2) / (0.45 * min(h, w))
    y = (v + 0.5 - h / 2) / (0.45 * min(h, w))
    r2 = x * x + y * y
    inside = r2 < 1.0
    n = np.stack([x, y, -np.sqrt(np.clip(1 - r2, 0, None))], -1) * inside[..., None]
    return n.astype(np.float32), inside


def test_fit_sh_recovers_coefficients():
    n, inside = hemisphere_normals()
    true = np.array([3.0, 0.2, -0.8, 0.4, 0.1, -0.05, 0.2, 0.05, 0.1])
    s = sh.eval_sh(true, n)
    for robust in (False, True):
        np.testing.assert_allclose(sh.fit_sh(s, n, inside, robust=robust), true, atol=1e-8)
    rgb = np.stack([s, 2 * s, 0.5 * s], -1)
    np.testing.assert_allclose(sh.fit_sh(rgb, n, inside), np.outer(true, [1, 2, 0.5]), atol=1e-8)


def test_fit_sh_is_robust_to_outliers():
    n, inside = hemisphere_normals()
    true = np.array([3.0, 0.2, -0.8, 0.4, 0.1, -0.05, 0.2, 0.05, 0.1])
    s = sh.eval_sh(true, n)
    rng = np.random.default_rng(2)
    bad = inside & (rng.random(inside.shape) < 0.08)
    s_out = s + 5.0 * bad  # 8 % highlights / bad normals
    err_plain = np.abs(sh.fit_sh(s_out, n, inside, robust=False) - true).max()
    err_robust = np.abs(sh.fit_sh(s_out, n, inside, robust=True) - true).max()
    assert err_robust < 0.1 * err_plain


def test_fit_sh_errors():
    n, inside = hemisphere_normals(8, 8)
    with pytest.raises(ValueError, match="normals must have shape"):
        sh.fit_sh(np.ones((8, 8)), np.ones((8, 8)))
    with pytest.raises(ValueError, match="sizes differ"):
        sh.fit_sh(np.ones((7, 8)), n)
    with pytest.raises(ValueError, match="at least 9 valid pixels"):
        sh.fit_sh(np.ones((8, 8)), n, np.zeros((8, 8), bool))


def test_sh_basis_t_equals_sh_basis():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(1000, 3))
    d[3] = 0.0
    b = sh.sh_basis_t(d)
    assert b.shape == (9, 1000) and b.dtype == np.float32
    np.testing.assert_allclose(b, sh.sh_basis(d, 2).T, atol=1e-6)
    assert np.all(b[:, 3] == 0)
    np.testing.assert_allclose(b[0, 0], 0.282095, atol=1e-6)  # Y00 = 1 / (2 sqrt(pi))
    with pytest.raises(ValueError, match=r"\(P, 3\)"):
        sh.sh_basis_t(np.zeros((4, 2)))
