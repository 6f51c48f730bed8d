"""The light fit's guide for the intrinsic split (§3.2): levels of its residual, and evidence about the albedo.

:func:`geo_relight.intrinsic.decompose` anchors the low frequencies of the
shading on a geometric light fit (:mod:`geo_relight.lightfit`); what the fit
does not explain is split by chromaticity into albedo levels
(:func:`chroma_levels`, or per segment :func:`segment_levels`). The opt-in
evidence priors of ``IntrinsicConfig`` (``evidence_prior``,
``evidence_regions``) use how much of the image's low-frequency luma the fit
explains (:func:`fit_explained`) and regions bounded by paint edges
(:func:`paint_regions`; optionally at a capped width, :func:`block_mean` /
:func:`block_expand`, and closed by a partition, :func:`watershed_cells` or
:func:`superpixels` merged by :func:`merge_partition`). Pure array functions; what was tried with them and the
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


def block_mean(a: np.ndarray, f: int, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The (weighted) mean of ``a`` over ``f`` x ``f`` blocks, and each block's total weight.

    Parameters
    ----------
    a : (H, W) or (H, W, C) array
        The image; rows and columns past the last whole block are dropped.
    f : int
        Block side in pixels (>= 1).
    weights : (H, W) array, optional
        Per-pixel weights (e.g. a validity mask); None: all 1.

    Returns
    -------
    mean : (H // f, W // f) or (H // f, W // f, C) float64
        The weighted block means (0 where a block's weight is 0).
    weight : (H // f, W // f) float64
        The blocks' summed weights.
    """
    f = int(f)
    if f < 1:
        raise ValueError(f"block_mean: f must be an integer >= 1, got {f!r}")
    a = np.asarray(a, np.float64)
    h, w = a.shape[0] // f, a.shape[1] // f
    if h == 0 or w == 0:
        raise ValueError(f"block_mean: the image {a.shape[:2]} is smaller than one block of {f} px")
    px = np.ones(a.shape[:2]) if weights is None else np.asarray(weights, np.float64)
    px = px.reshape(a.shape[:2] + (1,) * (a.ndim - 2))[: h * f, : w * f]
    tot = (a[: h * f, : w * f] * px).reshape((h, f, w, f) + a.shape[2:]).sum(axis=(1, 3))
    den = px.reshape((h, f, w, f) + px.shape[2:]).sum(axis=(1, 3))
    wt = den.reshape(h, w)
    return np.where(den > 0, tot / np.where(den > 0, den, 1.0), 0.0), wt


def block_expand(labels: np.ndarray, f: int, shape: tuple[int, int]) -> np.ndarray:
    """Labels of ``f`` x ``f`` blocks back to ``shape`` by nearest: each block's pixels take its label.

    Rows and columns past the last whole block (``shape`` need not be a multiple of ``f``) take
    the label of the last block row / column.
    """
    f = int(f)
    up = np.repeat(np.repeat(np.asarray(labels), f, axis=0), f, axis=1)
    h, w = shape
    if up.shape[0] < h:
        up = np.concatenate([up, np.repeat(up[-1:], h - up.shape[0], axis=0)], axis=0)
    if up.shape[1] < w:
        up = np.concatenate([up, np.repeat(up[:, -1:], w - up.shape[1], axis=1)], axis=1)
    return up[:h, :w]


def merge_partition(parts: np.ndarray, edges: np.ndarray, share: float) -> np.ndarray:
    """(H, W) int64 regions: the cells of a partition merged across boundaries that are not edges.

    Two 4-adjacent cells of ``parts`` stay apart when at least ``share`` of the neighbouring
    pixel pairs on their common boundary touch an ``edges`` pixel (either pixel of the pair);
    across every other boundary they merge (connected components of the merge graph). The
    result is numbered 0 .. n-1 in the order of each region's first pixel (row-major).

    Parameters
    ----------
    parts : (H, W) int array
        A partition (e.g. superpixels), any non-negative labels.
    edges : (H, W) bool
        The pixels of the edges that separate (paint edges).
    share : float
        In (0, 1]: the share of a boundary's pixel pairs that must be edges for it to separate.
    """
    from scipy.sparse.csgraph import connected_components

    parts = np.asarray(parts, np.int64)
    edges = np.asarray(edges, bool)
    if parts.shape != edges.shape:
        raise ValueError(f"merge_partition: parts {parts.shape} and edges {edges.shape} must have one shape")
    _, cells = np.unique(parts.ravel(), return_inverse=True)
    cells = cells.reshape(parts.shape)
    n = int(cells.max()) + 1
    a_l, b_l, e_l = [], [], []
    for sa, sb in (((slice(None), slice(None, -1)), (slice(None), slice(1, None))),
                   ((slice(None, -1), slice(None)), (slice(1, None), slice(None)))):
        ca, cb = cells[sa], cells[sb]
        d = ca != cb
        a_l.append(np.minimum(ca[d], cb[d]))
        b_l.append(np.maximum(ca[d], cb[d]))
        e_l.append(edges[sa][d] | edges[sb][d])
    a_, b_, e_ = np.concatenate(a_l), np.concatenate(b_l), np.concatenate(e_l)
    if a_.size == 0:
        return np.zeros(parts.shape, np.int64)
    uk, inv = np.unique(a_ * n + b_, return_inverse=True)
    tot = np.bincount(inv, minlength=uk.size)
    hit = np.bincount(inv, weights=e_.astype(np.float64), minlength=uk.size)
    join = hit < share * tot
    g = sp.coo_matrix((np.ones(int(join.sum())), (uk[join] // n, uk[join] % n)), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    lab = comp[cells]
    _, first = np.unique(lab.ravel(), return_index=True)  # renumber by first pixel
    order = np.empty(first.size, np.int64)
    order[np.argsort(first)] = np.arange(first.size)
    return order[lab]


def superpixels(rgb: np.ndarray, size: float, *, iterations: int = 10) -> np.ndarray:
    """(H, W) int32 SLICO superpixels (OpenCV contrib ``ximgproc``) of a linear RGB image, about ``size`` px wide.

    The image is scaled by its 99th-percentile luma, sRGB-encoded, blurred 3x3 and turned to
    CIELAB before the segmentation, as OpenCV recommends; connectivity is enforced (cells below
    a quarter of ``size``^2 join a neighbour).
    """
    import cv2

    from .io import linear_to_srgb

    y99 = max(float(np.percentile(np.asarray(rgb) @ LUMA_WEIGHTS, 99)), 1e-12)
    s = linear_to_srgb(np.clip(np.asarray(rgb, np.float64) / y99, 0.0, 1.0)).astype(np.float32)
    lab = cv2.cvtColor(cv2.GaussianBlur(s, (3, 3), 0), cv2.COLOR_RGB2Lab)
    sz = max(2, int(round(size)))
    slic = cv2.ximgproc.createSuperpixelSLIC(lab, cv2.ximgproc.SLICO, sz)
    slic.iterate(int(iterations))
    slic.enforceLabelConnectivity(25)
    return slic.getLabels().astype(np.int32)


def watershed_cells(image: np.ndarray, grad: np.ndarray, size: float) -> np.ndarray:
    """(H, W) int32 cells of a marker watershed (``cv2.watershed``) from one seed per ``size`` x ``size`` block.

    Each block's seed is its pixel of lowest ``grad`` (not on the image's frame; ties go to the
    pixel nearest the block's centre); the basins grow over the 8-bit
    3-channel ``image`` by OpenCV's colour-difference priority, so that they meet where it
    changes fastest, i.e. on its edges. The watershed lines (OpenCV's -1) join the nearest cell.

    Parameters
    ----------
    image : (H, W, 3) uint8
        What the basins flood (e.g. scaled log luma and chromaticity).
    grad : (H, W) float
        Where seeds must not lie (high on the edges).
    size : float
        Cell width in pixels (>= 2).
    """
    import cv2

    h, w = grad.shape
    s = max(2, int(round(size)))
    hb, wb = -(-h // s), -(-w // s)
    pad = np.full((hb * s, wb * s), np.inf)
    yy, xx = np.mgrid[:h, :w]
    off = ((yy % s) - 0.5 * (s - 1)) ** 2 + ((xx % s) - 0.5 * (s - 1)) ** 2
    pad[:h, :w] = np.asarray(grad, np.float64) + 1e-9 * off  # ties: the pixel nearest the block's centre
    pad[[0, h - 1], :w] = np.inf  # not on the image's frame, which cv2.watershed overwrites
    pad[:h, [0, w - 1]] = np.inf
    blocks = pad.reshape(hb, s, wb, s).transpose(0, 2, 1, 3).reshape(hb, wb, s * s)
    arg = np.argmin(blocks, axis=2)
    yy = (np.arange(hb)[:, None] * s + arg // s).ravel()
    xx = (np.arange(wb)[None, :] * s + arg % s).ravel()
    ok = (yy < h) & (xx < w) & np.isfinite(blocks.min(axis=2).ravel())
    markers = np.zeros((h, w), np.int32)
    markers[yy[ok], xx[ok]] = np.arange(1, int(ok.sum()) + 1)
    cv2.watershed(np.ascontiguousarray(image), markers)
    line = markers <= 0
    if line.any():
        _, (iy, ix) = ndimage.distance_transform_edt(line, return_indices=True)
        markers = markers[iy, ix]
    return (markers - 1).astype(np.int32)


def paint_regions(rgb: np.ndarray, depth: np.ndarray, normals: np.ndarray, geo: np.ndarray,
                   shadow: np.ndarray | None, *, edge: float, chroma_edge: float, radius: float,
                   min_region: float = 0.0, close: int = 0, warm: float | None = None,
                   depth_jump: float = 0.05, crease_cos: float = 0.85, max_width: int = 0,
                   partition: str = "none", superpixel: float = 8.0,
                   boundary_share: float = 0.5, warm_floor: float = 0.0,
                   warm_planck: float = 0.0) -> tuple[np.ndarray, dict]:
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

    With ``max_width`` > 0 and an image wider than it, the rule runs on the inputs block-averaged
    by ``f = ceil(W / max_width)`` (:func:`block_mean`; depth and normals over the valid pixels,
    a block valid when at least half its pixels are, the normals renormalised) and the labels
    come back by nearest (:func:`block_expand`), so that the rule sees the same scale at any
    input size (at or below ``max_width`` wide nothing changes). With ``partition="slic"`` the
    regions are SLICO superpixels (:func:`superpixels`, ``superpixel`` px wide at 320) merged
    across every boundary of which less than ``boundary_share`` of the pixel pairs touch a paint
    edge pixel (the paint edges dilated by one pixel, as the superpixels' boundaries need not lie
    on them; :func:`merge_partition`), instead of the components between thin edge lines, which
    leak through the lines' gaps; cells mostly on those edges join the nearest region, as edge
    pixels do. ``partition="watershed"``: the same with marker-watershed cells
    (:func:`watershed_cells`, one seed per ``superpixel`` block at 320) flooding the log luma and
    the chromaticity (8 grey levels per ``edge`` and per ``chroma_edge``), whose boundaries lie on
    the edges, so the paint edges are not dilated. With ``warm`` and ``warm_floor`` > 0, only edge
    pixels whose dark side (sampled where the log(R/B) step is read) has a luma of at least
    ``warm_floor`` times the 99th percentile vote in the illuminant-change test; with
    ``warm_planck`` > 0 an edge pixel is an illuminant change only when, toward the bright side,
    log(R/G) and log(G/B) both rise by at least ``warm_planck`` of the log(R/B) rise (the
    direction of a Planckian illuminant change; a warmer paint moves mostly one of them).
    """
    import cv2

    if partition not in ("none", "slic", "watershed"):
        raise ValueError(f"paint_regions: partition must be 'none', 'slic' or 'watershed', got {partition!r}")
    h, w = depth.shape
    if max_width and w > max_width:
        f = int(np.ceil(w / float(max_width)))
        valid = np.asarray(geo, bool)
        rgb_s, _ = block_mean(rgb, f)
        z_s, wz = block_mean(np.where(valid, depth, 0.0), f, valid)
        n_s, _ = block_mean(np.where(valid[..., None], normals, 0.0), f, valid)
        geo_s = wz >= 0.5 * f * f
        n_s /= np.maximum(np.linalg.norm(n_s, axis=2, keepdims=True), 1e-12)
        n_s = np.where(geo_s[..., None], n_s, 0.0)
        sh_s = None if shadow is None else block_mean(shadow, f)[0]
        lab_s, stats = paint_regions(rgb_s.astype(np.float32), np.where(geo_s, z_s, 0.0).astype(np.float32),
                                     n_s.astype(np.float32), geo_s, sh_s, edge=edge, chroma_edge=chroma_edge,
                                     radius=radius, min_region=min_region, close=close, warm=warm,
                                     depth_jump=depth_jump, crease_cos=crease_cos, max_width=0,
                                     partition=partition, superpixel=superpixel, boundary_share=boundary_share,
                                     warm_floor=warm_floor, warm_planck=warm_planck)
        stats["block"] = f
        return block_expand(lab_s, f, (h, w)).astype(np.int32), stats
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
    if partition != "none":  # closed cells whose boundaries follow the edges, merged where no paint edge runs
        band = ndimage.binary_dilation(paint) if partition == "slic" else paint
        if partition == "slic":
            cells = superpixels(rgb, superpixel * k)
        else:  # flood log luma and chromaticity, scaled so that the luma and chroma edge thresholds are 8 levels
            gm = np.hypot(gx.astype(np.float32), gy.astype(np.float32)) / (1000.0 * edge)
            lo = float(np.percentile(lg, 0.5))
            img = np.stack([(lg - lo) * (8.0 * k / edge), (ch[..., 0] - ch[..., 0].mean()) * (8.0 * k / chroma_edge),
                            (ch[..., 1] - ch[..., 1].mean()) * (8.0 * k / chroma_edge)], axis=2)
            img[..., 1:] += 128.0
            cells = watershed_cells(np.clip(img, 0, 255).astype(np.uint8), np.maximum(gm, cg / chroma_edge),
                                    superpixel * k)
        labels = merge_partition(cells, band, boundary_share) + 1
        # cells lying mostly on the edges (slivers between the lines) are edge pixels: they join the nearest
        # region below, as the edge pixels of the components do
        size = np.bincount(labels.ravel())
        keep = np.bincount(labels.ravel(), weights=band.ravel().astype(np.float64)) <= 0.5 * size
        keep[0] = False
        remap = np.zeros(keep.size, np.int64)
        remap[keep] = np.arange(1, int(keep.sum()) + 1)
        labels, count = remap[labels], int(keep.sum())
    else:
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
        hot_px = dby > warm
        if warm_planck > 0:  # along the illuminant (Planckian) direction: log(R/G) and log(G/B) both rise, neither
            # carrying less than warm_planck of the step (a red paint beside a grey one moves log(R/G) alone)
            rg = lc[..., 0] - lc[..., 1]
            d1 = (ndimage.map_coordinates(rg, hi_c, order=1, mode="nearest")
                  - ndimage.map_coordinates(rg, lo_c, order=1, mode="nearest"))
            d2 = dby - d1
            hot_px &= np.minimum(d1, d2) >= warm_planck * dby
        la = labels[np.clip(np.round(hi_c[0]).astype(int), 0, h - 1), np.clip(np.round(hi_c[1]).astype(int), 0, w - 1)]
        lb = labels[np.clip(np.round(lo_c[0]).astype(int), 0, h - 1), np.clip(np.round(lo_c[1]).astype(int), 0, w - 1)]
        sel = la != lb
        if warm_floor > 0:  # only edges whose dark side is exposed: near black, log(R / B) is noise and offset
            sel &= ndimage.map_coordinates(luma, lo_c, order=1, mode="nearest") >= warm_floor * y99
        if sel.any():
            pa, pb = np.minimum(la[sel], lb[sel]), np.maximum(la[sel], lb[sel])
            key = pa.astype(np.int64) * count + pb
            uk, inv = np.unique(key, return_inverse=True)
            tot = np.bincount(inv, minlength=uk.size)
            hot = np.bincount(inv, weights=hot_px[sel].astype(np.float64), minlength=uk.size)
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
