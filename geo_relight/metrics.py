"""Error measures used by the tests and benchmarks.

References
----------
Grosse, R., Johnson, M. K., Adelson, E. H., Freeman, W. T., 2009. Ground truth
dataset and baseline evaluations for intrinsic image algorithms. ICCV.
"""

from __future__ import annotations

import numpy as np

from .io import linear_to_srgb

__all__ = ["angular_error_deg", "si_mse", "lmse", "si_psnr", "best_gain"]


def _mask(shape, mask):
    return np.ones(shape, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)


def angular_error_deg(n_pred: np.ndarray, n_true: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean angle in degrees between two normal fields over ``mask``.

    Pixels where either normal is zero are excluded.
    """
    a = np.asarray(n_pred, dtype=np.float64)
    b = np.asarray(n_true, dtype=np.float64)
    if a.shape != b.shape or a.shape[-1] != 3:
        raise ValueError(f"normal fields must both be (H, W, 3), got {a.shape} and {b.shape}")
    na, nb = np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1)
    m = _mask(a.shape[:-1], mask) & (na > 0.5) & (nb > 0.5)
    if not m.any():
        raise ValueError("no pixel with both normals valid")
    cos = np.sum(a[m] * b[m], axis=-1) / (na[m] * nb[m])
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).mean())


def best_gain(pred: np.ndarray, true: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Least-squares scalar ``a`` minimising ``||a * pred - true||`` over ``mask``."""
    p = np.asarray(pred, dtype=np.float64)
    t = np.asarray(true, dtype=np.float64)
    m = _mask(p.shape[:2], mask)
    pp, tt = p[m], t[m]
    den = float(np.sum(pp * pp))
    return float(np.sum(pp * tt) / den) if den > 0 else 0.0


def si_mse(pred: np.ndarray, true: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Scale-invariant MSE: ``min_a mean ||a * pred - true||^2`` over ``mask`` (Grosse et al. 2009).

    For RGB images one gain is shared by the channels.
    """
    p = np.asarray(pred, dtype=np.float64)
    t = np.asarray(true, dtype=np.float64)
    if p.shape != t.shape:
        raise ValueError(f"pred {p.shape} and true {t.shape} shapes differ")
    m = _mask(p.shape[:2], mask)
    a = best_gain(p, t, m)
    return float(np.mean((a * p[m] - t[m]) ** 2))


def lmse(pred: np.ndarray, true: np.ndarray, mask: np.ndarray | None = None, *, window: int = 20) -> float:
    """Local scale-invariant MSE (Grosse et al. 2009): 20-px windows, shift 10.

    Each window gets its own best gain; the summed error is normalised by the
    error of predicting zero (so 0 is perfect, 1 is as bad as all-black).
    """
    p = np.asarray(pred, dtype=np.float64)
    t = np.asarray(true, dtype=np.float64)
    if p.shape != t.shape:
        raise ValueError(f"pred {p.shape} and true {t.shape} shapes differ")
    m = _mask(p.shape[:2], mask)
    shift = window // 2
    h, w = p.shape[:2]
    num = den = 0.0
    for i in range(0, max(h - window, 0) + 1, shift):
        for j in range(0, max(w - window, 0) + 1, shift):
            mm = m[i : i + window, j : j + window]
            if not mm.any():
                continue
            pp = p[i : i + window, j : j + window][mm]
            tt = t[i : i + window, j : j + window][mm]
            d = float(np.sum(pp * pp))
            a = float(np.sum(pp * tt)) / d if d > 0 else 0.0
            num += float(np.sum((a * pp - tt) ** 2))
            den += float(np.sum(tt * tt))
    return num / den if den > 0 else 0.0


def si_psnr(pred: np.ndarray, true: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Scale-invariant PSNR in dB: ``pred`` times its best global gain in linear, then PSNR in sRGB.

    Both images are linear RGB; after the gain both are sRGB-encoded (clipped
    to [0, 1]) and compared with a peak of 1.
    """
    p = np.asarray(pred, dtype=np.float64)
    t = np.asarray(true, dtype=np.float64)
    if p.shape != t.shape:
        raise ValueError(f"pred {p.shape} and true {t.shape} shapes differ")
    m = _mask(p.shape[:2], mask)
    a = best_gain(p, t, m)
    ps = linear_to_srgb(a * p).astype(np.float64)
    ts = linear_to_srgb(t).astype(np.float64)
    mse = float(np.mean((ps[m] - ts[m]) ** 2))
    return float("inf") if mse == 0 else float(10.0 * np.log10(1.0 / mse))
