"""Comparison baselines: depth filters, Retinex, LIME and gamma (the paper's comparisons).

References
----------
Guo, X., Li, Y., Ling, H., 2016. LIME: Low-light image enhancement via illumination map
estimation. IEEE Transactions on Image Processing.
"""

from __future__ import annotations

import logging

import numpy as np

_log = logging.getLogger(__name__)

# --- depth filters (issue 3) --------------------------------------------------------------------


def _depth_filter_inputs(depth, mask, rgb):
    """Validate; return (filled depth float32 metres, valid mask, guide float32 in [0, 1])."""
    from .geometry import fill_depth_holes
    from .io import linear_to_srgb

    d = np.asarray(depth, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W) metres, got shape {d.shape}")
    c = np.asarray(rgb, dtype=np.float32)
    if c.ndim != 3 or c.shape[2] != 3:
        raise ValueError(f"rgb must be (H, W, 3) linear RGB, got shape {c.shape}")
    if c.shape[:2] != d.shape:
        raise ValueError(f"rgb is {c.shape[1]}x{c.shape[0]} but depth is {d.shape[1]}x{d.shape[0]}")
    m = np.ones(d.shape, bool) if mask is None else np.asarray(mask, dtype=bool)
    if m.shape != d.shape:
        raise ValueError(f"mask shape {m.shape} differs from depth shape {d.shape}")
    valid = m & np.isfinite(d) & (d > 0)
    if not valid.any():
        raise ValueError("depth has no valid pixel inside mask")
    filled = fill_depth_holes(np.where(valid, d, 0), valid)
    luma = c @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    scale = float(np.percentile(luma[valid], 99)) or 1.0
    guide = linear_to_srgb(np.clip(np.nan_to_num(c) / scale, 0.0, 1.0)).astype(np.float32)
    return filled.astype(np.float32), m, guide


def guided_filter_depth(
    depth: np.ndarray, mask: np.ndarray | None, rgb: np.ndarray, *, radius: int = 8, eps: float = 1e-3
) -> np.ndarray:
    """Depth smoothed by the color-guided filter (He et al. 2013), the refinement baseline.

    Parameters
    ----------
    depth : (H, W) float
        Metres, 0/NaN missing.
    mask : (H, W) bool or None
        Pixels to return; holes inside are filled.
    rgb : (H, W, 3) float
        Linear RGB; the guide is it normalised to its 99th percentile and
        sRGB-encoded (so ``eps`` means the same for dim and bright frames).
    radius : int
        Window radius, pixels.
    eps : float
        Regularisation ``epsilon`` (guide units squared).

    Returns
    -------
    depth : (H, W) float32
        Metres, 0 outside ``mask``.

    Notes
    -----
    Holes are filled (:func:`geo_relight.geometry.fill_depth_holes`), the
    filled map is filtered with ``cv2.ximgproc.guidedFilter`` and the result
    is re-masked. Color edges guide the depth, so albedo texture can be
    copied into it: the behaviour §3.1 of Bao et al. (2022) avoids.

    References
    ----------
    He, K., Sun, J., Tang, X., 2013. Guided image filtering. IEEE TPAMI 35(6).
    """
    import cv2

    if int(radius) < 1 or not (np.isfinite(eps) and eps > 0):
        raise ValueError(f"radius must be >= 1 pixel and eps > 0, got radius={radius}, eps={eps}")
    filled, m, guide = _depth_filter_inputs(depth, mask, rgb)
    out = cv2.ximgproc.guidedFilter(guide, filled, int(radius), float(eps))
    return np.where(m, out, 0.0).astype(np.float32)


def joint_bilateral_depth(
    depth: np.ndarray, mask: np.ndarray | None, rgb: np.ndarray, *, diameter: int = 15,
    sigma_color: float = 0.1, sigma_space: float = 5.0,
) -> np.ndarray:
    """Depth smoothed by the color-guided joint bilateral filter (Kopf et al. 2007), a baseline.

    Parameters
    ----------
    depth : (H, W) float
        Metres, 0/NaN missing.
    mask : (H, W) bool or None
    rgb : (H, W, 3) float
        Linear RGB; the guide is normalised and sRGB-encoded as in
        :func:`guided_filter_depth`.
    diameter : int
        Filter window diameter, pixels.
    sigma_color : float
        Range standard deviation in guide units ([0, 1] sRGB).
    sigma_space : float
        Spatial standard deviation, pixels.

    Returns
    -------
    depth : (H, W) float32
        Metres, 0 outside ``mask``.

    Notes
    -----
    Holes filled, ``cv2.ximgproc.jointBilateralFilter`` on the filled map
    (float32 guide and source), re-masked.

    References
    ----------
    Kopf, J., Cohen, M. F., Lischinski, D., Uyttendaele, M., 2007. Joint
    bilateral upsampling. ACM TOG 26(3).
    """
    import cv2

    if int(diameter) < 1 or not (sigma_color > 0 and sigma_space > 0):
        raise ValueError(f"diameter must be >= 1 and sigmas > 0, got diameter={diameter}, "
                         f"sigma_color={sigma_color}, sigma_space={sigma_space}")
    filled, m, guide = _depth_filter_inputs(depth, mask, rgb)
    out = cv2.ximgproc.jointBilateralFilter(guide, filled, int(diameter), float(sigma_color), float(sigma_space))
    return np.where(m, out, 0.0).astype(np.float32)


# --- LIME and gamma (issue 5) ------------------------------------------------------------------


def lime_illumination(
    rgb: np.ndarray, *, alpha: float = 0.15, sigma: float = 2.0, eps: float = 1e-3, solver: str = "two-grid",
    rtol: float = 1e-2,
) -> np.ndarray:
    """LIME illumination map: max-RGB initial estimate refined by a structure-aware smoother.

    Parameters
    ----------
    rgb : (H, W, 3) float
        Image, used as given (the project passes linear RGB).
    alpha : float
        Weight ``alpha`` of the smoothness term (Guo et al. 2016 use 0.15).
    sigma : float
        Standard deviation, in pixels, of the Gaussian in the weights
        (strategy III).
    eps : float
        The small ``epsilon`` of the weights (same units as ``rgb``).
    solver : {'two-grid', 'exact'}
        ``'two-grid'`` (default): two-grid preconditioned CG in float32
        (:func:`lime_two_grid_solve`) to the relative residual ``rtol``;
        ``'exact'``: the sparse direct solve (float64).
    rtol : float
        Relative residual at which ``'two-grid'`` stops (ignored by
        ``'exact'``). At the default 1e-2 the enhanced images of
        :func:`lime` differ from the exact solve's by at most 0.07/255
        (PSNR >= 95 dB; docs/notes/speed.md).

    Returns
    -------
    T : (H, W) float32
        Refined illumination.

    Notes
    -----
    ``T_hat(x) = max_c rgb_c(x)`` (Guo et al. 2016, eq. 2). The refined ``T``
    minimises the approximated objective (eqs. 12-13 of the paper's
    "exact solver" reduced to a quadratic)

    ``||T_hat - T||^2 + alpha sum_x sum_{d in {h, v}} W_d(x) (D_d T)(x)^2 / (|D_d T_hat(x)| + eps)``

    with strategy III weights ``W_d(x) = 1 / (|G_sigma * D_d T_hat|(x) + eps)``
    (Gaussian-weighted gradients; the Gaussian sums to one). Setting the
    gradient to zero gives the sparse SPD system
    ``(I + sum_d D_d^T diag(alpha W_d / (|D_d T_hat| + eps)) D_d) t = t_hat``
    (forward differences, zero at the far border). ``solver='exact'`` solves
    it with scipy's sparse direct solver (SuperLU) in a nested-dissection
    order of the grid (:func:`grid_nested_dissection`); the default
    two-grid CG is the multi-resolution preconditioned CG the paper proposes
    for this system (§III-B), 2-5x faster. Measured in one run at 640x480 on a
    loaded 2-core machine: spsolve (COLAMD) 5.75 s, SuperLU with MMD 5.68 s,
    this order 2.65 s; Jacobi-preconditioned CG (float32, rtol 1e-3) 10.5 s;
    pyamg Ruge-Stuben 40 and pairwise aggregation 37 CG iterations, both
    slower than spsolve (the strategy-III weights span 5 decades, so the
    flat regions are nearly rigid blocks).

    References
    ----------
    Guo, X., Li, Y., Ling, H., 2016. LIME: Low-light image enhancement via
    illumination map estimation. IEEE Transactions on Image Processing 26(2).
    """
    import scipy.sparse as sp

    img = np.asarray(rgb, dtype=np.float64)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"rgb must have shape (H, W, 3), got {img.shape}")
    for name, v in (("alpha", alpha), ("sigma", sigma), ("eps", eps), ("rtol", rtol)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a positive number, got {v!r}")
    if solver not in ("two-grid", "exact"):
        raise ValueError(f"solver must be 'two-grid' or 'exact', got {solver!r}")
    h, w = img.shape[:2]
    t_hat = np.max(np.nan_to_num(img, nan=0.0), axis=2)
    if solver == "two-grid" and min(h, w) >= 8:  # tinier images: the direct solve is instant
        # the couplings of the exact system below, without its far-border zeros
        couplings = [_lime_couplings(t_hat, 1, alpha, sigma, eps)[:, :-1],
                     _lime_couplings(t_hat, 0, alpha, sigma, eps)[:-1]]
        # float32 keeps the identity's share of the diagonal only while the couplings stay well below
        # 1 / float32 epsilon (at most alpha / eps^2 = 1.5e5 with the paper's values); beyond, solve exactly
        if max(float(c.max(initial=0.0)) for c in couplings) <= _TWO_GRID_MAX_COUPLING:
            t, iterations = lime_two_grid_solve(couplings[0], couplings[1], t_hat, rtol=rtol)
            if iterations >= _TWO_GRID_MAXITER:
                _log.warning("LIME: two-grid CG stopped at %d iterations before rtol %g", iterations, rtol)
            return t
    n = h * w
    idx = np.arange(n).reshape(h, w)

    def diff_op(axis):
        # forward difference along axis; rows at the far border are zero
        step = 1 if axis == 1 else w
        inner = np.ones((h, w), dtype=bool)
        if axis == 1:
            inner[:, -1] = False
        else:
            inner[-1, :] = False
        rows = idx[inner]
        data = np.concatenate([-np.ones(rows.size), np.ones(rows.size)])
        return sp.csr_matrix((data, (np.concatenate([rows, rows]), np.concatenate([rows, rows + step]))),
                             shape=(n, n))

    m = sp.identity(n, format="csr")
    for axis in (1, 0):
        d = diff_op(axis)
        m = m + d.T @ sp.diags(_lime_couplings(t_hat, axis, alpha, sigma, eps).ravel()) @ d
    from scipy.sparse.linalg import splu

    # sparse Cholesky-like LU in a nested-dissection order of the pixel grid: the same system and the
    # same answer as spsolve (to 1e-12), 2.2x faster in one run at 640x480 (COLAMD fills in more)
    p = grid_nested_dissection(h, w)
    lu = splu(m.tocsr()[p][:, p].tocsc(), permc_spec="NATURAL", diag_pivot_thresh=0.0,
              options={"SymmetricMode": True})
    t = np.empty(n)
    t[p] = lu.solve(t_hat.ravel()[p])
    return t.reshape(h, w).astype(np.float32)


def _lime_couplings(t_hat: np.ndarray, axis: int, alpha: float, sigma: float, eps: float) -> np.ndarray:
    """(H, W) ``alpha W_d / (|D_d T_hat| + eps)`` of :func:`lime_illumination` along ``axis`` (1: x, 0: y).

    ``D_d`` the forward difference (zero at the far border), ``W_d = 1 / (|G_sigma * D_d T_hat| + eps)``
    (strategy III).
    """
    from scipy.ndimage import gaussian_filter

    grad = np.zeros(t_hat.shape)
    if axis == 1:
        grad[:, :-1] = np.diff(t_hat, axis=1)
    else:
        grad[:-1] = np.diff(t_hat, axis=0)
    weight = 1.0 / (np.abs(gaussian_filter(grad, sigma, mode="nearest")) + eps)
    return alpha * weight / (np.abs(grad) + eps)


#: Largest coupling the float32 two-grid solve of :func:`lime_illumination` accepts (else: direct solve).
_TWO_GRID_MAX_COUPLING = 1e6
_TWO_GRID_MAXITER = 200


def _five_point_matrix(diag: np.ndarray, cx: np.ndarray, cy: np.ndarray):
    """CSR matrix of an (h, w) grid: ``diag`` on the diagonal, ``-cx`` to the right / ``-cy`` to the lower neighbour."""
    import scipy.sparse as sp

    h, w = diag.shape
    right = np.zeros((h, w), np.float64)
    right[:, :-1] = cx
    right = -right.ravel()[:-1]
    down = -np.asarray(cy, np.float64).ravel()
    return sp.diags([diag.ravel().astype(np.float64), right, right, down, down], [0, 1, -1, w, -w],
                    shape=(h * w, h * w), format="csr")


def lime_two_grid_solve(
    cx: np.ndarray, cy: np.ndarray, b: np.ndarray, *, rtol: float = 1e-2, maxiter: int = _TWO_GRID_MAXITER,
    factor: int = 3, strength: float = 0.01,
) -> tuple[np.ndarray, int]:
    """Solve ``(I + L) t = b`` on a pixel grid by two-grid preconditioned CG in float32.

    Parameters
    ----------
    cx : (H, W - 1) float
        Coupling of pixel (i, j) to (i, j + 1), > 0.
    cy : (H - 1, W) float
        Coupling of pixel (i, j) to (i + 1, j), > 0.
    b : (H, W) float
        Right-hand side.
    rtol : float
        CG stops at ``||b - A t|| <= rtol ||b||`` (recursive residual, float32).
    maxiter : int
        Most CG iterations.
    factor : int
        Side, in pixels, of the square blocks the coarse grid's aggregates are cut from.
    strength : float
        A coupling ``c_pq`` is strong when ``c_pq >= strength sqrt(a_pp a_qq)``
        (the classical AMG strength measure); each block is split into the
        connected components of its strong couplings, so that no aggregate
        straddles an edge of the image. 0 keeps whole blocks.

    Returns
    -------
    t : (H, W) float32
    iterations : int

    Notes
    -----
    ``L`` is the weighted graph Laplacian of the 4-neighbour grid, so the
    matrix ``A = I + L`` is the 5-point system of LIME's illumination
    (:func:`lime_illumination`). The preconditioner is one symmetric two-grid
    cycle: block Jacobi with the tridiagonal part of ``A`` along the rows, then
    along the columns (LAPACK ``spttrf``/``spttrs``, exact along the strongly
    coupled rows and columns of flat regions, where point smoothers stall),
    the Galerkin coarse problem ``P^T A P`` of piecewise-constant aggregates
    (``diag(sizes) + L_c`` with the crossing couplings summed) solved exactly
    by SuperLU in the nested-dissection order of the blocks (in float32: it
    only preconditions), then the column and row solves again. CG starts at 0.
    The aggregates are the ``factor x factor`` blocks split along their weak
    couplings (``strength``): whole blocks that straddle an image edge tie
    the two sides together, and the noisy real frames needed 22-26 iterations
    with them against 10-13 with the split (docs/notes/speed.md). Written by
    hand: pyamg's hierarchies (Ruge-Stuben, pairwise, smoothed aggregation)
    needed 17-100 iterations and were slower than the direct solve.
    """
    from scipy.linalg import lapack
    from scipy.sparse.linalg import splu

    from .solvers import aggregation_matrix, split_blocks

    f32 = np.float32
    cx = np.asarray(cx, f32)
    cy = np.asarray(cy, f32)
    b = np.asarray(b, f32)
    h, w = b.shape
    if cx.shape != (h, w - 1) or cy.shape != (h - 1, w):
        raise ValueError(f"cx, cy must be ({h}, {w - 1}) and ({h - 1}, {w}), got {cx.shape} and {cy.shape}")
    if int(factor) != factor or factor < 2 or min(h, w) < 2 * factor:
        raise ValueError(f"factor must be an integer >= 2 with at least 2 aggregates per side, got {factor!r} "
                         f"for {w}x{h}")
    if not (np.isfinite(strength) and strength >= 0):
        raise ValueError(f"strength must be a number >= 0, got {strength!r}")
    if not (np.isfinite(rtol) and rtol > 0) or int(maxiter) != maxiter or maxiter < 1:
        raise ValueError(f"rtol must be > 0 and maxiter an integer >= 1, got {rtol!r}, {maxiter!r}")
    factor = int(factor)
    diag = np.ones((h, w), f32)
    diag[:, :-1] += cx
    diag[:, 1:] += cx
    diag[:-1] += cy
    diag[1:] += cy

    # operators on flattened row-major images (contiguous slices): ex couples k and k + 1 (0 at the
    # end of a row), cyf couples k and k + w
    ex = np.zeros((h, w), f32)
    ex[:, :-1] = cx
    ex = ex.ravel()[:-1]
    cyf = cy.ravel()
    dg = diag.ravel()

    def off_x(v):  # the row couplings of A times v
        out = np.zeros_like(v)
        out[:-1] -= ex * v[1:]
        out[1:] -= ex * v[:-1]
        return out

    def off_y(v):  # the column couplings of A times v
        out = np.zeros_like(v)
        out[:-w] -= cyf * v[w:]
        out[w:] -= cyf * v[:-w]
        return out

    def matvec(v):
        out = dg * v
        out[:-1] -= ex * v[1:]
        out[1:] -= ex * v[:-1]
        out[:-w] -= cyf * v[w:]
        out[w:] -= cyf * v[:-w]
        return out

    # the rows (row-major) and the columns (column-major) as one tridiagonal matrix each: a row's
    # last pixel has no coupling to the next row's first
    lx_d, lx_e, info_x = lapack.spttrf(dg, -ex)
    e = np.zeros((w, h), f32)
    e[:, :-1] = -cy.T
    ly_d, ly_e, info_y = lapack.spttrf(np.ascontiguousarray(diag.T).ravel(), e.ravel()[:-1])
    if info_x or info_y:  # cannot happen: A is diagonally dominant with a positive diagonal
        raise np.linalg.LinAlgError(f"line factorisation failed (info {info_x}, {info_y})")

    def solve_x(r):
        return lapack.spttrs(lx_d, lx_e, r)[0]

    def solve_y(r):
        z = lapack.spttrs(ly_d, ly_e, r.reshape(h, w).T.ravel())[0]
        return z.reshape(w, h).T.ravel()

    # aggregates: the factor x factor blocks, each split into the connected components of its strong
    # couplings; numbered block by block in the blocks' nested-dissection order (fill-in as for a grid)
    hb, wb = -(-h // factor), -(-w // factor)
    block = (np.arange(h)[:, None] // factor) * wb + np.arange(w)[None, :] // factor
    if strength > 0:
        nc, comp = split_blocks(cx >= strength * np.sqrt(diag[:, :-1] * diag[:, 1:]),
                                   cy >= strength * np.sqrt(diag[:-1] * diag[1:]), factor)
    else:
        nc, comp = hb * wb, block.ravel()
    rank = np.empty(hb * wb, np.int64)
    rank[grid_nested_dissection(hb, wb)] = np.arange(hb * wb)
    comp_block = np.empty(nc, np.int64)
    comp_block[comp] = block.ravel()
    number = np.empty(nc, np.int64)
    number[np.lexsort((np.arange(nc), rank[comp_block]))] = np.arange(nc)
    lab = number[comp]
    # Galerkin coarse problem P^T (I + L) P: diag(aggregate sizes) + the Laplacian of the summed couplings
    # that cross aggregates (the ones inside an aggregate cancel)
    prol = aggregation_matrix(lab, nc)
    a_c = (prol.T @ _five_point_matrix(diag, cx, cy) @ prol).tocsc().astype(f32)
    lu = splu(a_c, permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True})

    def coarse(r):
        return lu.solve(np.bincount(lab, weights=r, minlength=nc).astype(f32))[lab]

    def precondition(r):
        # with A = M_x + O_y = M_y + O_x (M the tridiagonal parts, O the rest), the residual after an
        # exact row solve x = M_x^-1 r is -O_y x, after a column solve -O_x of its step
        x = solve_x(r)
        d = solve_y(-off_y(x))
        x += d
        r1 = -off_x(d)
        d = coarse(r1)
        x += d
        r1 -= matvec(d)
        d = solve_y(r1)
        x += d
        x += solve_x(-off_x(d))
        return x

    x = np.zeros(h * w, f32)
    r = b.ravel().copy()
    nb = float(np.linalg.norm(b))
    if nb == 0.0:
        return x.reshape(h, w), 0
    z = precondition(r)
    p = z.copy()
    rz = float(np.vdot(r, z))
    iterations = 0
    while iterations < maxiter:
        iterations += 1
        q = matvec(p)
        step = rz / float(np.vdot(p, q))
        x += f32(step) * p
        r -= f32(step) * q
        if float(np.linalg.norm(r)) <= rtol * nb:
            break
        z = precondition(r)
        rz_new = float(np.vdot(r, z))
        p *= f32(rz_new / rz)
        p += z
        rz = rz_new
    return x.reshape(h, w), iterations


def grid_nested_dissection(h: int, w: int, leaf: int = 16) -> np.ndarray:
    """Nested-dissection order of the pixels of an (h, w) grid with a 5-point stencil.

    The grid is cut in half across its longer side by a one-pixel separator
    line, recursively, until blocks have at most ``leaf`` pixels; each block
    is ordered before its separator. For a 5-point matrix this order keeps
    the fill of a sparse factorisation at ``O(n log n)`` (George 1973).
    Written by hand: scipy's SuperLU offers only minimum-degree and COLAMD
    orderings. On LIME's 640x480 system (one run, loaded machine) the
    factorisation took 2.4 s in this order (2.7e7 nonzeros in L + U)
    against 5.7 s with MMD (2.1e7 nonzeros: fewer, but in smaller, slower
    supernodes) and with COLAMD.

    Returns
    -------
    order : (h * w,) int64
        A permutation of the row-major pixel indices.
    """
    idx = np.arange(h * w).reshape(h, w)
    out: list[np.ndarray] = []
    stack = [(0, h, 0, w, False)]
    while stack:  # iterative: separators are emitted after both halves (pushed first, popped last)
        r0, r1, c0, c1, sep = stack.pop()
        if sep:
            out.append(idx[r0:r1, c0:c1].ravel())
            continue
        if (r1 - r0) * (c1 - c0) <= leaf or (r1 - r0 < 3 and c1 - c0 < 3):
            out.append(idx[r0:r1, c0:c1].ravel())
            continue
        if r1 - r0 >= c1 - c0:
            m = (r0 + r1) // 2
            stack += [(m, m + 1, c0, c1, True), (m + 1, r1, c0, c1, False), (r0, m, c0, c1, False)]
        else:
            m = (c0 + c1) // 2
            stack += [(r0, r1, m, m + 1, True), (r0, r1, m + 1, c1, False), (r0, r1, c0, m, False)]
    return np.concatenate(out)


def lime(
    rgb: np.ndarray,
    *,
    alpha: float = 0.15,
    gamma: float = 0.8,
    sigma: float = 2.0,
    eps: float = 1e-3,
    t_min: float = 1e-3,
    space: str = "srgb",
    denoise: float = 0.0,
    solver: str = "two-grid",
) -> np.ndarray:
    """LIME low-light enhancement (Guo et al. 2016): ``I * T^(gamma - 1)``.

    Parameters
    ----------
    rgb : (H, W, 3) float
        Linear RGB in [0, 1].
    alpha, sigma, eps
        See :func:`lime_illumination` (paper: 0.15, 2, 1e-3).
    gamma : float
        Illumination gamma ``gamma`` (paper 0.8): the illumination ``T``
        becomes ``T^gamma`` while the reflectance ``I / T`` is kept.
    t_min : float
        Floor of ``T`` relative to ``max(T_hat)``, so black pixels are not
        amplified without bound.
    space : {'srgb', 'linear'}
        Where LIME runs. ``'srgb'`` (default): on the sRGB-encoded image, as
        LIME is used on photographs (its ``alpha`` and ``eps`` assume
        display-referred values; on a dim linear image they flatten ``T``),
        the result decoded back to linear. ``'linear'``: on ``rgb`` as given.
    denoise : float
        LIME's denoising step with NL-means in place of BM3D
        (:func:`geo_relight.denoise.denoise` at this strength; 0, the
        default, skips it): the enhanced image ``E`` and its denoised version
        ``E_d`` are recomposed as ``E T + E_d (1 - T)`` (Guo et al. 2016,
        §III-D), ``T`` the refined illumination scaled to [0, 1], so the dark
        regions, whose noise the enhancement amplified most, are denoised most.
    solver : {'two-grid', 'exact'}
        How the illumination's system is solved (:func:`lime_illumination`).

    Returns
    -------
    enhanced : (H, W, 3) float32
        ``I * max(T, t_min max T_hat)^(gamma - 1)`` (``I`` in ``space``),
        returned as linear RGB; values above 1 are kept.

    Notes
    -----
    With ``I = R * T`` (Retinex), ``R * T^gamma = I * T^(gamma - 1)``. The
    LIME paper's displayed result ``I / T^gamma`` is this function with
    ``gamma -> 1 - gamma``.

    References
    ----------
    Guo, X., Li, Y., Ling, H., 2016. LIME: Low-light image enhancement via
    illumination map estimation. IEEE TIP 26(2).
    """
    if not (np.isfinite(denoise) and denoise >= 0):
        raise ValueError(f"denoise must be a strength >= 0, got {denoise!r}")
    if not (np.isfinite(gamma) and gamma > 0):
        raise ValueError(f"gamma must be a positive number, got {gamma!r}")
    if not (np.isfinite(t_min) and t_min > 0):
        raise ValueError(f"t_min must be a positive number, got {t_min!r}")
    if space not in ("srgb", "linear"):
        raise ValueError(f"space must be 'srgb' or 'linear', got {space!r}")
    img = np.asarray(rgb, dtype=np.float32)
    if space == "srgb":
        from geo_relight.io import linear_to_srgb

        img = linear_to_srgb(img)
    t = lime_illumination(img, alpha=alpha, sigma=sigma, eps=eps, solver=solver)
    floor = t_min * max(float(np.max(img)), 1e-12)
    out = img * np.power(np.maximum(t, floor), gamma - 1.0)[..., None]
    if space == "srgb":  # decode with the sRGB curve extended above 1 (no clipping)
        from geo_relight.io import srgb_to_linear

        out = srgb_to_linear(out)
    if denoise > 0:
        from geo_relight.denoise import denoise as _denoise

        tn = np.clip(t / max(float(np.max(t)), 1e-12), 0.0, 1.0)[..., None]
        out = out * tn + _denoise(out, strength=denoise) * (1.0 - tn)
    return out.astype(np.float32)


def gamma_correct(rgb: np.ndarray, gamma: float) -> np.ndarray:
    """Plain gamma ``max(rgb, 0)^gamma`` (the paper's simplest comparison).

    Parameters
    ----------
    rgb : (H, W, 3) or (H, W) float
        Linear values.
    gamma : float
        Exponent, > 0 (< 1 brightens).

    Returns
    -------
    out : same shape, float32
    """
    if not (np.isfinite(gamma) and gamma > 0):
        raise ValueError(f"gamma must be a positive number, got {gamma!r}")
    return np.power(np.maximum(np.asarray(rgb, dtype=np.float32), 0.0), np.float32(gamma))


# --- Retinex (issue 4) -------------------------------------------------------------------------


def retinex(
    rgb: np.ndarray, mask: np.ndarray | None = None, *, sigma: float = 15.0, eps: float = 1e-3
) -> tuple[np.ndarray, np.ndarray]:
    """Retinex-style intrinsic baseline: shading = smoothed luminance, reflectance = image / shading.

    Parameters
    ----------
    rgb : (H, W, 3) float
        Linear RGB.
    mask : (H, W) bool, optional
        Pixels that enter the smoothing (normalised convolution); the others
        get the smoothed value of their surroundings. None = all pixels.
    sigma : float
        Standard deviation, pixels, of the Gaussian applied to the log
        luminance (the surround of single-scale Retinex).
    eps : float
        Offset of the logarithm relative to the 99th-percentile luma.

    Returns
    -------
    reflectance : (H, W, 3) float32
        ``rgb / shading``.
    shading : (H, W) float32
        ``exp(G_sigma * log(Y + eps))`` with the Rec. 601 luma ``Y`` (weights
        0.299, 0.587, 0.114, as eq. 12 of Bao et al. 2022), gray.

    Notes
    -----
    Single-scale Retinex (Land & McCann 1971; Jobson et al. 1997): every
    slow luminance change is called shading, every fast one reflectance, so
    smooth albedo changes leak into shading and sharp shadows and creases
    stay in the reflectance. No depth is used; it is the no-geometry
    comparison for :func:`geo_relight.intrinsic.decompose`.

    References
    ----------
    Land, E. H., McCann, J. J., 1971. Lightness and Retinex theory. JOSA 61(1).
    Jobson, D. J., Rahman, Z., Woodell, G. A., 1997. Properties and performance
    of a center/surround Retinex. IEEE TIP 6(3).
    """
    from scipy.ndimage import gaussian_filter

    img = np.asarray(rgb, dtype=np.float64)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"rgb must be (H, W, 3) linear RGB, got shape {img.shape}")
    if not np.all(np.isfinite(img)):
        raise ValueError("rgb must be finite (no NaN/inf)")
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be > 0 pixels, got {sigma!r}")
    if not (np.isfinite(eps) and eps > 0):
        raise ValueError(f"eps must be > 0, got {eps!r}")
    m = np.ones(img.shape[:2], bool) if mask is None else np.asarray(mask, dtype=bool)
    if m.shape != img.shape[:2]:
        raise ValueError(f"mask shape {m.shape} differs from rgb shape {img.shape[:2]}")
    if not m.any():
        raise ValueError("mask selects no pixel")
    luma = np.maximum(img, 0.0) @ np.array([0.299, 0.587, 0.114])
    off = eps * max(float(np.percentile(luma[m], 99)), 1e-12)
    logy = np.log(luma + off)
    wgt = gaussian_filter(m.astype(np.float64), sigma, mode="nearest")
    smooth = gaussian_filter(np.where(m, logy, 0.0), sigma, mode="nearest") / np.maximum(wgt, 1e-12)
    shading = np.exp(smooth)
    reflectance = img / shading[..., None]
    return reflectance.astype(np.float32), shading.astype(np.float32)
