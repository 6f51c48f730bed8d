"""Error measures used by the tests and benchmarks.

Images are linear RGB (H, W, 3) or linear luma (H, W); normals (H, W, 3)
unit vectors. The relighting measures (:func:`si_psnr`, :func:`ssim_luma`,
:func:`gradient_error`) are scale invariant: the prediction is first
multiplied by its least-squares gain against the truth, because a relit
photo's exposure is the user's choice.

References
----------
Grosse, R., Johnson, M. K., Adelson, E. H., Freeman, W. T., 2009. Ground truth
dataset and baseline evaluations for intrinsic image algorithms. ICCV.
Wang, Z., Bovik, A. C., Sheikh, H. R., Simoncelli, E. P., 2004. Image quality
assessment: from error visibility to structural similarity. IEEE TIP 13(4).
Chen, Q., Koltun, V., 2013. A simple model for intrinsic image decomposition
with depth cues. ICCV (the MPI Sintel scoring of :func:`ck_mse`, :func:`ck_lmse`).
Butler, D. J., Wulff, J., Stanley, G. B., Black, M. J., 2012. A naturalistic
open source movie for optical flow evaluation. ECCV (MPI Sintel).
"""

from __future__ import annotations

import numpy as np

from .io import linear_to_srgb

__all__ = ["angular_error_deg", "normal_gradient_energy", "si_mse", "lmse", "si_psnr", "best_gain", "luma",
           "ssim_luma", "gradient_error", "ck_mse", "ck_lmse"]

LUMA = np.array([0.2126, 0.7152, 0.0722])
#: Offset of the log in :func:`gradient_error` (linear luma units, the truth's scale).
LOG_EPS = 1e-3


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


def si_psnr(pred: np.ndarray, true: np.ndarray, mask: np.ndarray | None = None, *,
            gain_mask: np.ndarray | None = None) -> float:
    """Scale-invariant PSNR in dB: ``pred`` times its best global gain in linear, then PSNR in sRGB.

    Both images are linear RGB; after the gain both are sRGB-encoded (clipped
    to [0, 1]) and compared with a peak of 1, over ``mask``. The gain is
    fitted over ``gain_mask`` (default ``mask``): pass ``gain_mask`` to
    score a part of an image (its holes, say) under the gain of the whole.
    """
    p = np.asarray(pred, dtype=np.float64)
    t = np.asarray(true, dtype=np.float64)
    if p.shape != t.shape:
        raise ValueError(f"pred {p.shape} and true {t.shape} shapes differ")
    m = _mask(p.shape[:2], mask)
    a = best_gain(p, t, m if gain_mask is None else _mask(p.shape[:2], gain_mask))
    ps = linear_to_srgb(a * p).astype(np.float64)
    ts = linear_to_srgb(t).astype(np.float64)
    mse = float(np.mean((ps[m] - ts[m]) ** 2))
    return float("inf") if mse == 0 else float(10.0 * np.log10(1.0 / mse))


def _forward_pairs(mask: np.ndarray):
    """Boolean masks of the forward-difference pairs (rows: (H-1, W); columns: (H, W-1)) with both ends in mask."""
    return mask[1:] & mask[:-1], mask[:, 1:] & mask[:, :-1]


def normal_gradient_energy(normals: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean squared forward difference of a normal field, ``mean |n_q - n_p|^2`` over 4-neighbour pairs.

    Parameters
    ----------
    normals : (H, W, 3) float
        Unit normals; pixels with a zero normal are left out.
    mask : (H, W) bool, optional
        Pairs count only when both pixels are inside.

    Returns
    -------
    energy : float
        Per pair, over both axes. Compared with the truth's on the same
        pixels it measures facets: a smooth field that follows a curved
        surface has the truth's energy; piecewise-planar facets of ``L``
        pixels concentrate the same total turn into ``1/L`` of the pairs and
        raise it about ``L``-fold; over-smoothing lowers it.
    """
    n = np.asarray(normals, dtype=np.float64)
    if n.ndim != 3 or n.shape[-1] != 3:
        raise ValueError(f"normals must be (H, W, 3), got shape {n.shape}")
    m = _mask(n.shape[:2], mask) & (np.linalg.norm(n, axis=-1) > 0.5)
    my, mx = _forward_pairs(m)
    if not (my.any() or mx.any()):
        raise ValueError("no pair of neighbouring pixels with valid normals inside mask")
    dy = np.sum((n[1:] - n[:-1]) ** 2, -1)[my]
    dx = np.sum((n[:, 1:] - n[:, :-1]) ** 2, -1)[mx]
    return float((dy.sum() + dx.sum()) / (dy.size + dx.size))


def luma(rgb: np.ndarray) -> np.ndarray:
    """Linear luma ``0.2126 R + 0.7152 G + 0.0722 B`` (Rec. 709) of (H, W, 3) linear RGB; (H, W) passes through."""
    a = np.asarray(rgb, dtype=np.float64)
    if a.ndim == 3 and a.shape[-1] == 3:
        return a @ LUMA
    if a.ndim == 2:
        return a
    raise ValueError(f"expected (H, W, 3) linear RGB or (H, W) luma, got shape {a.shape}")


def _scaled_luma(pred, true, mask, gain_mask=None):
    p, t = luma(pred), luma(true)
    if p.shape != t.shape:
        raise ValueError(f"pred {np.shape(pred)} and true {np.shape(true)} shapes differ")
    m = _mask(p.shape, mask)
    g = m if gain_mask is None else _mask(p.shape, gain_mask)
    for name, a in (("mask", m), ("gain_mask", g)):
        if a.shape != p.shape:
            raise ValueError(f"{name} shape {a.shape} differs from the image's {p.shape}")
        if not a.any():
            raise ValueError(f"{name} selects no pixel")
    return best_gain(p, t, g) * p, t, m


def ssim_luma(pred: np.ndarray, true: np.ndarray, mask: np.ndarray | None = None, *,
              gain_mask: np.ndarray | None = None) -> float:
    """SSIM of the sRGB-encoded luma after the best scale (Wang et al. 2004), averaged over ``mask``.

    Parameters
    ----------
    pred, true : (H, W, 3) linear RGB or (H, W) linear luma
    mask : (H, W) bool, optional
        Pixels whose SSIM values are averaged (the windows still read their
        neighbours).
    gain_mask : (H, W) bool, optional
        Pixels the best scale is fitted on (default ``mask``).

    Returns
    -------
    ssim : float
        1 for identical images up to a global gain.

    Notes
    -----
    ``Y = luma``, ``a = argmin ||a Y_pred - Y_true||^2`` over ``mask``; both
    ``a Y_pred`` and ``Y_true`` are sRGB-encoded and clipped to [0, 1], then
    ``SSIM = (2 mu_x mu_y + C1)(2 s_xy + C2) / ((mu_x^2 + mu_y^2 + C1)(s_x^2 + s_y^2 + C2))``
    with an 11x11 Gaussian window of sigma 1.5 px, ``C1 = (0.01 L)^2``,
    ``C2 = (0.03 L)^2`` (the paper's constants). OpenCV's contrib module
    ``cv2.quality.QualitySSIM`` computes exactly that map for ``L = 255``,
    so the encoded luma is passed times 255; it is already a dependency,
    which is why scikit-image (``structural_similarity`` with
    ``gaussian_weights=True``, the same definition) is not added.
    """
    import cv2

    from .io import linear_to_srgb

    p, t, m = _scaled_luma(pred, true, mask, gain_mask)
    ps = 255.0 * np.clip(linear_to_srgb(np.clip(p, 0.0, None)).astype(np.float64), 0.0, 1.0)
    ts = 255.0 * np.clip(linear_to_srgb(np.clip(t, 0.0, None)).astype(np.float64), 0.0, 1.0)
    q = cv2.quality.QualitySSIM_create(np.ascontiguousarray(ts))
    q.compute(np.ascontiguousarray(ps))
    smap = np.asarray(q.getQualityMap(), dtype=np.float64)
    return float(smap[m].mean())


def gradient_error(pred: np.ndarray, true: np.ndarray, mask: np.ndarray | None = None, *,
                   eps: float = LOG_EPS, gain_mask: np.ndarray | None = None) -> float:
    """``mean |grad log(Y + eps) - grad log(Y_gt + eps)|`` over both axes, ``Y`` the linear luma after the best scale.

    Parameters
    ----------
    pred, true : (H, W, 3) linear RGB or (H, W) linear luma
    mask : (H, W) bool, optional
        Forward differences count when both pixels are inside.
    eps : float
        Offset of the log (1e-3), in the truth's linear units.
    gain_mask : (H, W) bool, optional
        Pixels the best scale is fitted on (default ``mask``).

    Returns
    -------
    error : float
        Mean absolute difference of the forward differences of the log-luma,
        over the row and the column differences together (natural-log units
        per pixel); 0 for identical images up to a global gain.
    """
    if not eps > 0:
        raise ValueError(f"eps must be > 0, got {eps!r}")
    p, t, m = _scaled_luma(pred, true, mask, gain_mask)
    lp = np.log(np.clip(p, 0.0, None) + eps)
    lt = np.log(np.clip(t, 0.0, None) + eps)
    my, mx = _forward_pairs(m)
    if not (my.any() or mx.any()):
        raise ValueError("no pair of neighbouring pixels inside mask")
    dy = np.abs((lp[1:] - lp[:-1]) - (lt[1:] - lt[:-1]))[my]
    dx = np.abs((lp[:, 1:] - lp[:, :-1]) - (lt[:, 1:] - lt[:, :-1]))[mx]
    return float((dy.sum() + dx.sum()) / (dy.size + dx.size))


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
