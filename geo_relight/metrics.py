"""Error measures used by the tests and benchmarks.

References
----------
Grosse, R., Johnson, M. K., Adelson, E. H., Freeman, W. T., 2009. Ground truth
dataset and baseline evaluations for intrinsic image algorithms. ICCV.
Chen, Q., Koltun, V., 2013. A simple model for intrinsic image decomposition
with depth cues. ICCV (the MPI Sintel scoring of :func:`ck_mse`, :func:`ck_lmse`).
Butler, D. J., Wulff, J., Stanley, G. B., Black, M. J., 2012. A naturalistic
open source movie for optical flow evaluation. ECCV (MPI Sintel).
"""

from __future__ import annotations

import numpy as np

from .io import linear_to_srgb

__all__ = ["angular_error_deg", "si_mse", "lmse", "si_psnr", "best_gain", "ck_mse", "ck_lmse"]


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


def _ck_pair(est, gt, name):
    a = np.asarray(est, dtype=np.float64)
    b = np.asarray(gt, dtype=np.float64)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if b.ndim == 2:
        b = np.repeat(b[..., None], 3, axis=2)
    if a.shape != b.shape or a.ndim != 3:
        raise ValueError(f"{name}: estimate {np.shape(est)} and truth {np.shape(gt)} must be (H, W[, 3]) alike")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError(f"{name}: estimate and truth must be finite")
    return a, b


def _ck_error(a: np.ndarray, b: np.ndarray) -> float:
    """``mean((min(k a, 1) - b)^2)`` with ``k = argmin ||k a - b||^2`` over all values."""
    den = float(np.sum(a * a))
    k = float(np.sum(a * b)) / den if den > 0 else 0.0
    return float(np.mean((np.minimum(k * a, 1.0) - b) ** 2))


def ck_mse(est: np.ndarray, gt: np.ndarray) -> float:
    """Chen & Koltun's (2013) MPI Sintel MSE: one scale for all pixels and channels, clipped at 1.

    Parameters
    ----------
    est, gt : (H, W, 3) or (H, W) float
        Estimate and truth as the stored 8-bit values scaled to [0, 1] (a
        gray image is replicated to 3 channels, as the evaluation does for
        shading).

    Returns
    -------
    error : float
        ``mean((min(k a, 1) - b)^2)`` over all pixels and channels, with
        ``k = argmin_k ||k a - b||^2 = <a, b> / <a, a>`` (the scale is fitted
        without the clip).
    """
    a, b = _ck_pair(est, gt, "ck_mse")
    return _ck_error(a, b)


def ck_lmse(est: np.ndarray, gt: np.ndarray, *, window: int | None = None) -> float:
    """Chen & Koltun's (2013) MPI Sintel local MSE: :func:`ck_mse` per window, averaged over windows.

    Parameters
    ----------
    est, gt : (H, W, 3) or (H, W) float
        As for :func:`ck_mse`.
    window : int, optional
        Window side in pixels; default ``round(0.1 max(H, W))``. Windows
        start every ``window // 2`` pixels from the top-left corner and lie
        inside the image; each gets its own scale ``k``.

    Returns
    -------
    error : float
        The mean over windows of ``mean((min(k a, 1) - b)^2)``. Unlike
        :func:`lmse` (Grosse et al. 2009) it is not normalised by the truth's
        energy.
    """
    a, b = _ck_pair(est, gt, "ck_lmse")
    h, w = a.shape[:2]
    win = int(round(0.1 * max(h, w))) if window is None else int(window)
    if win < 2 or win > min(h, w):
        raise ValueError(f"ck_lmse: window must be in [2, min(H, W) = {min(h, w)}] pixels, got {win}")
    step = max(1, win // 2)
    errs = [_ck_error(a[i : i + win, j : j + win], b[i : i + win, j : j + win])
            for i in range(0, h - win + 1, step) for j in range(0, w - win + 1, step)]
    return float(np.mean(errs))
