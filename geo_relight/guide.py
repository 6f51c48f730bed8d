"""The light fit's guide for the intrinsic split (§3.2): levels of its residual, and evidence about the albedo.

:func:`geo_relight.intrinsic.decompose` anchors the low frequencies of the
shading on a geometric light fit (:mod:`geo_relight.lightfit`); what the fit
does not explain is split by chromaticity into albedo levels
(:func:`chroma_levels`, or per segment :func:`segment_levels`). The opt-in
evidence priors of ``IntrinsicConfig`` (``evidence_prior``,
``evidence_regions``) use how much of the image's low-frequency luma the fit
explains (:func:`fit_explained`) and regions bounded by paint edges
(:func:`paint_regions`). Pure array functions; what was tried with them and the
numbers are in ``docs/notes/intrinsic_others_data.md``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy import ndimage

from .lightfit import LUMA_WEIGHTS


def segment_levels(values: np.ndarray, weights: np.ndarray, labels: np.ndarray | None) -> np.ndarray:
    """(n,) the weighted mean of ``values`` over each pixel's segment (label < 0 or no labels: over all)."""
    glob = float(np.sum(weights * values) / max(float(np.sum(weights)), 1e-300))
    out = np.full(values.shape, glob)
    if labels is not None and np.any(labels >= 0):
        ok = labels >= 0
        k = int(labels.max()) + 1
        lv = np.bincount(labels[ok], weights[ok] * values[ok], k) / np.maximum(np.bincount(labels[ok], weights[ok], k),
                                                                              1e-12)
        out[ok] = lv[labels[ok]]
    return out


def chroma_levels(values: np.ndarray, weights: np.ndarray, chroma: np.ndarray, sigma: float,
                   bins: int = 64) -> np.ndarray:
    """(n,) the weighted mean of ``values`` over pixels of similar chromaticity (a Gaussian of ``sigma``).

    A soft, global version of :func:`segment_levels`: a 2-D histogram over the rg chromaticity
    (``bins`` per axis), blurred by ``sigma`` (chromaticity units) and read back bilinearly, like a
    bilateral grid without the spatial axes. Same chromaticity is taken for the same albedo level,
    with no hard cluster boundary to move with the data.
    """
    c = np.clip(np.asarray(chroma, np.float64).reshape(-1, 2), 0.0, 1.0 - 1e-9)
    ij = (c * bins).astype(np.int64)
    flat = ij[:, 0] * bins + ij[:, 1]
    num = np.bincount(flat, weights * values, bins * bins).reshape(bins, bins)
    den = np.bincount(flat, weights, bins * bins).reshape(bins, bins)
    s = max(float(sigma) * bins, 0.5)
    num = ndimage.gaussian_filter(num, s, mode="constant")
    den = ndimage.gaussian_filter(den, s, mode="constant")
    glob = float(np.sum(weights * values) / max(float(np.sum(weights)), 1e-300))
    floor = 1e-6 * max(float(den.max()), 1e-300)
    lv = np.where(den > floor, num / np.maximum(den, floor), glob)
    coords = [c[:, 0] * bins - 0.5, c[:, 1] * bins - 0.5]
    return ndimage.map_coordinates(lv, coords, order=1, mode="nearest")


def fit_explained(i_log: np.ndarray, g_log: np.ndarray, weights: np.ndarray, chroma: np.ndarray,
                   chroma_sigma: float, sigma_px: float, shape: tuple[int, int]) -> float:
    """R^2 of the low-frequency log luma at constant chromaticity explained by the fitted shading.

    ``r = i - T_c(i)`` and ``q = g - T_c(g)``, with ``T_c`` the chromaticity levels of
    :func:`chroma_levels` (sigma ``chroma_sigma``), both low-passed by a weighted Gaussian
    ``G`` of ``sigma_px`` pixels; ``R^2 = 1 - sum w (G r - G q)^2 / sum w (G r)^2``, clipped to
    [0, 1]. Near 1 where the geometric light fit accounts for the luminance variation that
    chromaticity does not (a point light's fall-off); near 0 where it does not.
    """
    h, w = shape
    wgt = weights.reshape(h, w)
    den = np.maximum(ndimage.gaussian_filter(wgt, sigma_px, mode="nearest"), 1e-12)

    def low(v):
        v = v - chroma_levels(v, weights, chroma, chroma_sigma)
        return (ndimage.gaussian_filter((v * weights).reshape(h, w), sigma_px, mode="nearest") / den).ravel()

    lr, lq = low(np.asarray(i_log, np.float64)), low(np.asarray(g_log, np.float64))
    tot = float(np.sum(weights * lr**2))
    if tot <= 0:
        return 1.0
    return float(np.clip(1.0 - np.sum(weights * (lr - lq) ** 2) / tot, 0.0, 1.0))


def paint_regions(rgb: np.ndarray, depth: np.ndarray, normals: np.ndarray, geo: np.ndarray,
                   shadow: np.ndarray | None, *, edge: float, chroma_edge: float, radius: float,
                   min_region: float = 0.0, close: int = 0, warm: float | None = None,
                   depth_jump: float = 0.05, crease_cos: float = 0.85) -> tuple[np.ndarray, dict]:
    """(H, W) int32 regions bounded by *paint* edges, and edge statistics (``evidence_regions``).

    Paint is told from shading by where its edges lie: cast shadows and shading steps come from
    the geometry (creases, occlusion edges, the fitted lights' predicted shadows), paint does not.
    A luminance edge (OpenCV Canny on the gradient of the smoothed log luma, hysteresis ``edge / 2``
    to ``edge`` in log units per pixel at 320 px wide) is a paint edge unless it lies within
    ``radius`` (px at 320 wide) of a geometric edge: a relative depth jump above ``depth_jump``
    between pixels a step apart, a hole border, a crease (normals blurred 2 px, cosine below
    ``crease_cos`` two steps apart) or the border of a predicted shadow (``shadow < 0.7``); a
    chromaticity edge (rg gradient above ``chroma_edge``) is a paint edge wherever it lies. The
    regions are the 4-connected components of the rest (scipy.ndimage.label); edge pixels join
    the nearest region (a Euclidean distance transform).
    """
    import cv2

    h, w = depth.shape
    k = w / 320.0
    luma = (rgb @ LUMA_WEIGHTS).astype(np.float32)
    y99 = max(float(np.percentile(luma, 99)), 1e-12)
    lg = np.log(cv2.GaussianBlur(luma, (0, 0), max(1.0, k)) + 1e-3 * y99)
    sc = 1000.0 * k / 8.0  # Sobel's 8 -> per pixel, per pixel at 320 wide, x1000 for the int16 Canny input
    gx = np.round(cv2.Sobel(lg, cv2.CV_32F, 1, 0, ksize=3) * sc).astype(np.int16)
    gy = np.round(cv2.Sobel(lg, cv2.CV_32F, 0, 1, ksize=3) * sc).astype(np.int16)
    lum = cv2.Canny(gx, gy, 500.0 * edge, 1000.0 * edge, L2gradient=True) > 0
    g = cv2.GaussianBlur(np.maximum(rgb, 0).astype(np.float32), (0, 0), max(1.5, 1.5 * k))
    ch = g[..., :2] / np.maximum(g.sum(axis=2, keepdims=True), 1e-6 * y99)
    cg = np.zeros((h, w), np.float32)
    for c in range(2):
        cg = np.maximum(cg, np.hypot(cv2.Sobel(ch[..., c], cv2.CV_32F, 1, 0, ksize=3),
                                     cv2.Sobel(ch[..., c], cv2.CV_32F, 0, 1, ksize=3)) * (k / 8.0))
    chroma = cg > chroma_edge
    z = np.where(geo, depth, 0.0).astype(np.float64)
    nb = cv2.GaussianBlur(np.where(geo[..., None], normals, 0.0).astype(np.float32), (0, 0), 2.0 * k)
    nb /= np.maximum(np.linalg.norm(nb, axis=2, keepdims=True), 1e-9)
    step = max(1, int(round(k)))
    gedge = np.zeros((h, w), bool)
    for ax, d in ((0, step), (1, step), (0, 2 * step), (1, 2 * step)):
        sl_a = (slice(None, -d), slice(None)) if ax == 0 else (slice(None), slice(None, -d))
        sl_b = (slice(d, None), slice(None)) if ax == 0 else (slice(None), slice(d, None))
        za, zb = z[sl_a], z[sl_b]
        if d == step:  # depth jumps and hole borders at one step
            e = (np.abs(za - zb) > depth_jump * np.maximum(np.minimum(za, zb), 1e-3)) | ((za > 0) != (zb > 0))
        else:  # creases at two steps
            e = (np.sum(nb[sl_a] * nb[sl_b], axis=2) < crease_cos) & (za > 0) & (zb > 0)
        gedge[sl_a] |= e
        gedge[sl_b] |= e
    if shadow is not None:
        sh = np.asarray(shadow) < 0.7
        gedge |= sh & ~ndimage.binary_erosion(sh)
    near = ndimage.distance_transform_edt(~gedge) <= radius * k
    paint = (lum & ~near) | chroma
    if close > 0:
        paint = ndimage.binary_dilation(paint, iterations=int(close))
    labels, count = ndimage.label(~paint)
    if count == 0:
        return np.zeros((h, w), np.int32), {}
    if min_region > 0:  # regions below min_region of the pixels join their nearest large region
        size = np.bincount(labels.ravel(), minlength=count + 1)
        big_ = size >= min_region * h * w
        big_[0] = False
        if not big_.any():
            return np.zeros((h, w), np.int32), {"regions": 0}
        remap = np.zeros(count + 1, np.int64)
        remap[big_] = np.arange(1, int(big_.sum()) + 1)
        labels, count = remap[labels], int(big_.sum())
    _, (iy, ix) = ndimage.distance_transform_edt(labels == 0, return_indices=True)
    labels = labels[iy, ix] - 1
    merged = 0
    if warm is not None and count > 1:
        # illumination edges (a sunlit patch, a lamp's pool of light against a bluer ambient): across them
        # the log chromaticity moves along the blue-yellow axis, the brighter side warmer (Finlayson et al.
        # 2006: an illuminant change moves log chromaticity along one direction); same-chroma paint steps
        # (a darker shade of one paint) and other hue changes do not. Decided per boundary, by the majority
        # of its edge pixels (pixel decisions would leave gaps that join every region): two regions whose
        # shared edge is mostly warm-toward-bright are one region.
        from scipy.sparse.csgraph import connected_components

        lc = np.log(cv2.GaussianBlur(np.maximum(rgb, 0).astype(np.float32), (0, 0), 2.0 * k) + 1e-3 * y99)
        by = lc[..., 0] - lc[..., 2]  # log(R / B): the blue-yellow axis
        gxf, gyf = gx.astype(np.float32), gy.astype(np.float32)
        gmag = np.hypot(gxf, gyf) + 1e-6
        yy, xx = np.nonzero(paint)
        ux, uy = gxf[yy, xx] / gmag[yy, xx], gyf[yy, xx] / gmag[yy, xx]  # toward the brighter side
        d = 3.0 * k
        hi_c, lo_c = [yy + d * uy, xx + d * ux], [yy - d * uy, xx - d * ux]
        dby = (ndimage.map_coordinates(by, hi_c, order=1, mode="nearest")
               - ndimage.map_coordinates(by, lo_c, order=1, mode="nearest"))
        la = labels[np.clip(np.round(hi_c[0]).astype(int), 0, h - 1), np.clip(np.round(hi_c[1]).astype(int), 0, w - 1)]
        lb = labels[np.clip(np.round(lo_c[0]).astype(int), 0, h - 1), np.clip(np.round(lo_c[1]).astype(int), 0, w - 1)]
        sel = la != lb
        if sel.any():
            pa, pb = np.minimum(la[sel], lb[sel]), np.maximum(la[sel], lb[sel])
            key = pa.astype(np.int64) * count + pb
            uk, inv = np.unique(key, return_inverse=True)
            tot = np.bincount(inv, minlength=uk.size)
            hot = np.bincount(inv, weights=(dby[sel] > warm).astype(np.float64), minlength=uk.size)
            keep = (hot > 0.5 * tot) & (tot >= 10 * k)  # a boundary of at least 10 px at 320 wide
            merged = int(keep.sum())
            if merged:
                g_ = sp.coo_matrix((np.ones(merged), (uk[keep] // count, uk[keep] % count)), shape=(count, count))
                count, comp = connected_components(g_, directed=False)
                labels = comp[labels]
    lum_cc = lum & ~chroma
    stats = {"regions": int(count), "merged": merged, "paint_density": float((lum & ~near).mean()),
             "f_geo": float((lum_cc & near).sum() / max(int(lum_cc.sum()), 1))}
    return labels.astype(np.int32), stats
