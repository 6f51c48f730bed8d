"""Real spherical harmonics: basis, Lambertian bands, irradiance fitting.

Conventions (fixed for the whole project)
-----------------------------------------
* Real, orthonormal SH on the unit sphere, flat index ``i = l*l + l + m``.
* No Condon-Shortley phase, so the first band is ``Y_1,-1 = c*y``,
  ``Y_1,0 = c*z``, ``Y_1,1 = c*x`` with ``c = sqrt(3 / (4*pi))``
  (Ramamoorthi & Hanrahan 2001; Sloan 2008).
* Directions are in the camera frame (x right, y down, z forward).
* Coefficients fitted to a shading image are **irradiance** ``E_lm``; an
  environment map shows **radiance** ``L_lm``, with ``E_lm = A_l * L_lm``
  (eqs. 24-27 of Bao et al. 2022 fit ``E``; the conversion is
  Ramamoorthi & Hanrahan's convolution theorem).

References
----------
Ramamoorthi, R., Hanrahan, P., 2001. An efficient representation for
irradiance environment maps. SIGGRAPH.
Green, R., 2003. Spherical harmonic lighting: the gritty details. GDC.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "n_coeffs",
    "order_of",
    "sh_basis",
    "sh_basis_t",
    "lambert_band",
    "lambert_bands",
    "irradiance_to_radiance",
    "radiance_to_irradiance",
    "eval_sh",
    "fit_sh",
]


def n_coeffs(order: int) -> int:
    """Number of coefficients of an SH expansion up to band ``order``."""
    if order < 0:
        raise ValueError(f"order must be >= 0, got {order}")
    return (order + 1) ** 2


def order_of(n: int) -> int:
    """Band limit of an expansion with ``n`` coefficients (n must be a square)."""
    order = math.isqrt(int(n)) - 1
    if (order + 1) ** 2 != n:
        raise ValueError(f"{n} is not a valid SH coefficient count (expected (order+1)**2)")
    return order


def sh_basis(directions: np.ndarray, order: int = 2) -> np.ndarray:
    """Evaluate the real orthonormal SH basis at unit directions.

    Parameters
    ----------
    directions : (..., 3) float
        Unit vectors in the camera frame. They are normalised here; zero
        vectors give a zero row.
    order : int
        Highest band ``l`` (inclusive).

    Returns
    -------
    basis : (..., (order+1)**2) float64
        ``basis[..., l*l+l+m] = Y_lm(direction)``.

    Notes
    -----
    Built from :func:`scipy.special.sph_harm_y` (complex, with the
    Condon-Shortley phase) as ``Y_lm = sqrt(2) (-1)^m Re Y_l^m`` for m > 0 and
    ``sqrt(2) (-1)^m Im Y_l^|m|`` for m < 0; the ``(-1)^m`` removes the phase.
    Bands 0-2 use their closed-form polynomials (the hot path of relighting).
    """
    d = np.asarray(directions, dtype=np.float64)
    if d.shape[-1] != 3:
        raise ValueError(f"directions must have shape (..., 3), got {d.shape}")
    if order < 0:
        raise ValueError(f"order must be >= 0, got {order}")
    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    valid = norm[..., 0] > 0
    d = np.divide(d, norm, out=np.zeros_like(d), where=norm > 0)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    out = np.empty(d.shape[:-1] + (n_coeffs(order),), dtype=np.float64)
    out[..., 0] = 0.5 / math.sqrt(math.pi)
    if order >= 1:
        c1 = math.sqrt(3.0 / (4.0 * math.pi))
        out[..., 1] = c1 * y
        out[..., 2] = c1 * z
        out[..., 3] = c1 * x
    if order >= 2:
        c2 = 0.5 * math.sqrt(15.0 / math.pi)
        out[..., 4] = c2 * x * y
        out[..., 5] = c2 * y * z
        out[..., 6] = 0.25 * math.sqrt(5.0 / math.pi) * (3.0 * z * z - 1.0)
        out[..., 7] = c2 * x * z
        out[..., 8] = 0.5 * c2 * (x * x - y * y)
    if order >= 3:
        from scipy.special import sph_harm_y

        theta = np.arccos(np.clip(z, -1.0, 1.0))
        phi = np.arctan2(y, x)
        for lv in range(3, order + 1):
            for mv in range(0, lv + 1):
                ylm = sph_harm_y(lv, mv, theta, phi)
                if mv == 0:
                    out[..., lv * lv + lv] = ylm.real
                else:
                    s = math.sqrt(2.0) * (-1.0) ** mv
                    out[..., lv * lv + lv + mv] = s * ylm.real
                    out[..., lv * lv + lv - mv] = s * ylm.imag
    out[~valid] = 0.0
    return out


def sh_basis_t(directions: np.ndarray) -> np.ndarray:
    """The order-2 basis of :func:`sh_basis`, coefficient-major in float32: ``(9, P)``.

    Parameters
    ----------
    directions : (P, 3) float
        Unit vectors (normalised here; zero vectors give a zero column).

    Returns
    -------
    basis_t : (9, P) float32
        ``basis_t[l*l+l+m, p] = Y_lm(direction_p)``; equal to
        ``sh_basis(directions, 2).T`` to float32 precision. Written by hand
        for speed: one contiguous row per coefficient (5x the strided float64
        path at 300k points), the layout one SH edit's ``(C, 9) @ (9, P)``
        product reads.
    """
    d = np.asarray(directions, dtype=np.float32)
    if d.ndim != 2 or d.shape[1] != 3:
        raise ValueError(f"directions must have shape (P, 3), got {d.shape}")
    x, y, z = (np.ascontiguousarray(d[:, i]) for i in range(3))
    norm = np.sqrt(x * x + y * y + z * z)
    inv = np.divide(np.float32(1.0), norm, out=np.zeros_like(norm), where=norm > 0)
    x *= inv
    y *= inv
    z *= inv
    out = np.empty((9, d.shape[0]), np.float32)
    c1 = np.float32(math.sqrt(3.0 / (4.0 * math.pi)))
    c2 = np.float32(0.5 * math.sqrt(15.0 / math.pi))
    c20 = np.float32(0.25 * math.sqrt(5.0 / math.pi))
    out[0] = np.where(norm > 0, np.float32(0.5 / math.sqrt(math.pi)), np.float32(0.0))
    np.multiply(y, c1, out=out[1])
    np.multiply(z, c1, out=out[2])
    np.multiply(x, c1, out=out[3])
    np.multiply(x, y, out=out[4])
    out[4] *= c2
    np.multiply(y, z, out=out[5])
    out[5] *= c2
    np.multiply(z, z, out=out[6])
    out[6] *= np.float32(3.0)
    out[6] -= np.where(norm > 0, np.float32(1.0), np.float32(0.0))
    out[6] *= c20
    np.multiply(x, z, out=out[7])
    out[7] *= c2
    np.multiply(x, x, out=out[8])
    out[8] -= y * y
    out[8] *= np.float32(0.5) * c2
    return out


def lambert_band(l: int) -> float:  # noqa: E741 - l is the band index in the literature
    """Clamped-cosine convolution weight ``A_l`` (Ramamoorthi & Hanrahan 2001, eq. 8).

    ``A_0 = pi``, ``A_1 = 2 pi / 3``, ``A_2 = pi / 4``, ``A_3 = 0``,
    ``A_4 = -pi / 24``; zero for every odd ``l > 1``.
    """
    if l < 0:
        raise ValueError(f"band l must be >= 0, got {l}")
    if l == 1:
        return 2.0 * math.pi / 3.0
    if l % 2 == 1:
        return 0.0
    num = 2.0 * math.pi * (-1.0) ** (l // 2 - 1)
    den = (l + 2) * (l - 1)
    return num / den * math.factorial(l) / (2**l * math.factorial(l // 2) ** 2)


def lambert_bands(order: int) -> np.ndarray:
    """``A_l`` expanded to one weight per coefficient, shape ((order+1)**2,)."""
    return np.array([lambert_band(lv) for lv in range(order + 1) for _ in range(2 * lv + 1)])


def _per_coeff(coeffs: np.ndarray, weights: np.ndarray) -> np.ndarray:
    c = np.asarray(coeffs, dtype=np.float64)
    return c * (weights if c.ndim == 1 else weights[:, None])


def irradiance_to_radiance(irradiance: np.ndarray) -> np.ndarray:
    """Radiance coefficients ``L_lm = E_lm / A_l`` of irradiance coefficients.

    Parameters
    ----------
    irradiance : (n,) or (n, C) float
        Irradiance coefficients up to band 2 at most (n <= 9): higher bands of
        a fitted shading are not invertible (``A_3 = 0``) and belong to the
        lighting-detail term, so they are refused here.
    """
    e = np.asarray(irradiance, dtype=np.float64)
    order = order_of(e.shape[0])
    if order > 2:
        raise ValueError(
            f"irradiance has order {order}; only bands <= 2 convert to radiance "
            "(A_3 = 0). Truncate to the first 9 coefficients first."
        )
    return _per_coeff(e, 1.0 / lambert_bands(order))


def radiance_to_irradiance(radiance: np.ndarray) -> np.ndarray:
    """Irradiance coefficients ``E_lm = A_l * L_lm`` of radiance coefficients."""
    r = np.asarray(radiance, dtype=np.float64)
    return _per_coeff(r, lambert_bands(order_of(r.shape[0])))


def eval_sh(coeffs: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Evaluate an SH expansion at directions (eq. 24: ``sum_i c_i Y_i``).

    Parameters
    ----------
    coeffs : (n,) or (n, C) float
    directions : (..., 3) float

    Returns
    -------
    values : (...) or (..., C) float64
    """
    c = np.asarray(coeffs, dtype=np.float64)
    basis = sh_basis(directions, order_of(c.shape[0]))
    return basis @ c


def fit_sh(
    shading: np.ndarray,
    normals: np.ndarray,
    mask: np.ndarray | None = None,
    *,
    order: int = 2,
    robust: bool = True,
    n_iter: int = 8,
    huber_k: float = 1.345,
    ridge: float = 0.0,
) -> np.ndarray:
    """Least-squares SH irradiance fit of a shading image (eqs. 25-27).

    Solves ``argmin_h || S(p) - A h ||`` over valid pixels, with ``A`` the
    SH basis evaluated at the normals (eq. 25). With ``robust=True`` the fit
    is iteratively reweighted with Huber weights on the residual (scale from
    the median absolute deviation), so shadows, highlights and bad normals
    do not drag the lighting.

    Parameters
    ----------
    shading : (H, W) or (H, W, C) float
        Shading (irradiance) image.
    normals : (H, W, 3) float
        Unit normals, camera frame; zero where invalid.
    mask : (H, W) bool, optional
        Pixels to use; pixels with zero normals or non-finite shading are
        always excluded.
    order : int
        SH band limit (default 2: nine coefficients).
    ridge : float
        Tikhonov weight on the bands ``l >= 1``, relative to the mean diagonal
        of ``A^T A`` (0 = the plain least squares of eq. 27). Normals seen from
        one camera cover about a hemisphere, where the constant and the
        ``z``/``z^2`` terms nearly trade off; a small ridge (1e-2) makes the
        constant term, i.e. the mean radiance ``m``, stable (measured on 12
        synthetic rooms: the spread of log m fell from 0.25 to 0.10).

    Returns
    -------
    coeffs : ((order+1)**2,) or ((order+1)**2, C) float64
        Irradiance coefficients ``E_lm``.
    """
    s = np.asarray(shading, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    if n.ndim != 3 or n.shape[-1] != 3:
        raise ValueError(f"normals must have shape (H, W, 3), got {n.shape}")
    if s.shape[:2] != n.shape[:2]:
        raise ValueError(f"shading {s.shape[:2]} and normals {n.shape[:2]} sizes differ")
    valid = np.linalg.norm(n, axis=-1) > 0.5
    valid &= np.all(np.isfinite(s.reshape(s.shape[0], s.shape[1], -1)), axis=-1)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    k = n_coeffs(order)
    if valid.sum() < k:
        raise ValueError(
            f"fit_sh needs at least {k} valid pixels for order {order}, got {int(valid.sum())}"
        )
    a = sh_basis(n[valid], order)
    b = s[valid]
    if ridge < 0:
        raise ValueError(f"ridge must be >= 0, got {ridge}")
    w = np.ones(a.shape[0])
    coeffs = None
    for _ in range(n_iter if robust else 1):
        # normal equations (k x k): ~10x cheaper than an SVD of the (P, k) system; the SVD only
        # where the Gram matrix is too ill-conditioned for them (normals spanning a narrow cone)
        aw = a * w[:, None]
        gram = aw.T @ a
        rhs = aw.T @ b
        if ridge > 0:
            reg = np.full(k, ridge * np.trace(gram) / k)
            reg[0] = 0.0  # the constant band stays free
            coeffs = np.linalg.solve(gram + np.diag(reg), rhs)
        elif np.linalg.cond(gram) < 1e8:
            coeffs = np.linalg.solve(gram, rhs)
        else:
            sw = np.sqrt(w)
            coeffs, *_ = np.linalg.lstsq(a * sw[:, None], b * (sw if b.ndim == 1 else sw[:, None]), rcond=None)
        if not robust:
            break
        r = b - a @ coeffs
        r = np.abs(r) if r.ndim == 1 else np.linalg.norm(r, axis=-1)
        scale = 1.4826 * np.median(r) + 1e-12
        w = np.minimum(1.0, huber_k * scale / np.maximum(r, 1e-12))
    return coeffs
