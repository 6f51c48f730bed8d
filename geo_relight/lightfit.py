"""Inverse-rendering light fit through the depth mesh: the guide of the §3.2 decomposition.

:func:`estimate_room_light` fits the lighting of a frame to its image on its
geometry, with one free albedo per chromaticity segment, and returns the
fitted shading that :func:`geo_relight.intrinsic.decompose` uses as the guide
of eq. 17. Every shadow ray goes through :mod:`geo_relight.visibility`.

References
----------
Bao, Z. et al., 2022. Interactive lighting editing system for single indoor
low-light scene images with corresponding depth maps. Visual Informatics.
Ramamoorthi, R., Hanrahan, P., 2001. An efficient representation for
irradiance environment maps. SIGGRAPH.
"""

from __future__ import annotations

import logging
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy import ndimage

from .geometry import backproject, fill_nearest
from .visibility import point_light_terms as _point_light_terms

__all__ = ["LUMA_WEIGHTS", "RoomLight", "estimate_room_light"]

log = logging.getLogger(__name__)

#: Channel weights ``omega_R, omega_G, omega_B`` of eq. 12 of Bao et al. 2022 (Rec. 601 luma).
LUMA_WEIGHTS = np.array([0.299, 0.587, 0.114], dtype=np.float64)


def _check_inputs(rgb, depth, mask, normals, intrinsics, structure):
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must be (H, W, 3) linear RGB, got shape {rgb.shape}")
    h, w = rgb.shape[:2]
    if h < 3 or w < 3:
        raise ValueError(f"rgb must be at least 3x3 pixels, got {w}x{h}")
    depth = np.asarray(depth)
    if depth.shape != (h, w):
        raise ValueError(f"depth must be (H, W) = {(h, w)} like rgb, got {depth.shape}")
    mask = np.asarray(mask)
    if mask.shape != (h, w):
        raise ValueError(f"mask must be (H, W) = {(h, w)} like rgb, got {mask.shape}")
    if mask.dtype != bool:
        raise TypeError(f"mask must be a bool array, got dtype {mask.dtype}")
    normals = np.asarray(normals)
    if normals.shape != (h, w, 3):
        raise ValueError(f"normals must be (H, W, 3) = {(h, w, 3)}, got {normals.shape}")
    for name in ("fx", "fy", "cx", "cy", "width", "height"):
        if not hasattr(intrinsics, name):
            raise TypeError(f"intrinsics must be a geo_relight.camera.Intrinsics, got {type(intrinsics).__name__}")
    if (int(intrinsics.width), int(intrinsics.height)) != (w, h):
        raise ValueError(f"intrinsics are for {intrinsics.width}x{intrinsics.height} but rgb is {w}x{h}")
    rgb = rgb.astype(np.float64)
    if not np.all(np.isfinite(rgb)):
        raise ValueError("rgb must be finite (no NaN/inf)")
    if rgb.min() < 0:
        raise ValueError(f"rgb must be linear and >= 0, got minimum {rgb.min():.3g}")
    if structure is not None:
        structure = np.asarray(structure, dtype=np.float64)
        if structure.shape not in ((h, w), (h, w, 3)):
            raise ValueError(f"structure must be (H, W) or (H, W, 3) = {(h, w)}, got {structure.shape}")
        if not np.all(np.isfinite(structure)):
            raise ValueError("structure must be finite")
    return rgb, np.asarray(depth, dtype=np.float64), mask, normals.astype(np.float64), structure



class RoomLight(NamedTuple):
    """Room lighting fitted by :func:`estimate_room_light` (gray, up to the albedo scale).

    Attributes
    ----------
    irradiance : (9,) float64
        SH irradiance ``E_lm`` (order 2, index ``l*l+l+m``) of the ambient,
        so that ``E(n) = sum E_lm Y_lm(n)``; bands above the fitted order are
        0. (Before 2026-12-14 this held the radiance ``L_lm = E_lm / A_l``.)
    light_position : (3,) float64
        Point light, metres, camera frame.
    light_intensity : float
        ``P`` of ``S = E(n) + P max(0, n.(l - p)) / |l - p|^3 V(p)``.
    shading : (H, W) float32
        That model on the given geometry, floored at 1 % of its 99th percentile.
    segments : int
        Number of chromaticity segments that entered the fit.
    """

    irradiance: np.ndarray
    light_position: np.ndarray
    light_intensity: float
    shading: np.ndarray
    segments: int



#: Most rounds of the alternating least squares of :func:`estimate_room_light` (it stops on convergence).
_ALS_ROUNDS = 2000

#: Fewest pixels with depth and normal that :func:`estimate_room_light` fits to.
_ROOM_LIGHT_MIN_PIXELS = 500


def _with_geometry(mask: np.ndarray, depth: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Pixels of ``mask`` with a finite positive depth and a (unit) normal."""
    return np.asarray(mask, bool) & np.isfinite(depth) & (depth > 0) & (np.linalg.norm(normals, axis=2) > 0.5)


def _segment_als(y: np.ndarray, basis: np.ndarray, seg: np.ndarray, k: int, w: np.ndarray, iters: int,
                 penalty: np.ndarray | None = None, tol: float = 1e-9):
    """Alternating least squares of ``y = rho[seg] * (basis @ theta)``; returns theta, rho, weighted SSE.

    Written by hand: the bilinear model (one free albedo per segment times a
    shared linear lighting model) has no library solver; each half-step is a
    closed-form weighted least-squares solve (``q x q`` normal equations, then
    a per-segment ratio). ``penalty`` (q,) adds the ridge
    ``sum_j penalty_j tr(G) / q theta_j^2`` (``G`` the normal matrix), so its
    strength is relative to the data's. Runs until the weighted SSE changes by
    less than ``tol`` relative (at most ``iters`` rounds): ALS creeps along
    the valley of the bilinear gauge, and on a noise-free synthetic room with
    the true geometry 30 rounds still had the ambient's band 1 wrong
    (y, z: -0.31, 0.36 of the constant term against the true -0.47, 0.08),
    300 rounds had it right (-0.51, 0.05).
    """
    rho = np.ones(k)
    q = basis.shape[1]
    pen = np.zeros(q) if penalty is None else np.asarray(penalty, dtype=np.float64)
    prev = np.inf
    for _ in range(iters):
        a = rho[seg, None] * basis
        aw = a * w[:, None]
        gram = aw.T @ a
        theta = np.linalg.solve(gram + np.diag(pen * np.trace(gram) / q) + 1e-9 * np.eye(q), aw.T @ y)
        sfit = basis @ theta
        rho = np.bincount(seg, w * y * sfit, k) / (np.bincount(seg, w * sfit * sfit, k) + 1e-12)
        r = y - rho[seg] * sfit
        sse = float(np.sum(w * r * r))
        pos = rho[rho > 0]
        scale = float(np.median(pos)) if pos.size else 1.0
        rho, theta = rho / scale, theta * scale  # the product is unchanged: only the gauge is fixed
        if prev - sse <= tol * max(sse, 1e-300):
            break
        prev = sse
    r = y - rho[seg] * (basis @ theta)
    return theta, rho, float(np.sum(w * r * r))


def estimate_room_light(
    rgb: np.ndarray,
    depth: np.ndarray,
    mask: np.ndarray,
    normals: np.ndarray,
    intrinsics,
    *,
    clusters: int = 8,
    samples: int = 3000,
    candidates: int = 100,
    refine_rounds: int = 5,
    seed: int = 0,
    max_jump: float = 0.05,
    max_width: int = 640,
    ao: bool = True,
    ao_t_min: float = 0.1,
    ridge: float = 0.01,
    normal_window: float | None = 16.0,
) -> RoomLight:
    """Fit an SH ambient plus one point light with cast shadows to the image (inverse rendering).

    The model is the synthetic rooms' image formation:
    ``Y(p) = rho_k(p) [E(n_p) AO(p) + P g(p; l)]`` with ``E`` an order-2
    SH irradiance, ``AO`` an ambient obscurance ray cast through the depth
    mesh (``ao``), ``g = max(0, n.(l - p)) / |l - p|^3 V(p, l)``, ``V`` ray cast
    through the depth mesh (Open3D), and one free albedo ``rho_k`` per
    *chromaticity segment*: k-means (scipy) of the Gaussian-smoothed rg
    chromaticity into ``clusters`` groups, not necessarily connected. Same
    chromaticity is taken for the same albedo up to texture, which then acts as
    noise of the fit; grouping surfaces of several orientations (the walls of
    a room) in one segment is what makes ``E`` and ``l`` identifiable.

    Parameters
    ----------
    rgb : (H, W, 3) float
        Linear RGB.
    depth, mask, normals, intrinsics
        As for :func:`decompose` (raw or refined geometry); ``normals`` only
        select the valid pixels unless ``normal_window`` is None.
    clusters : int
        Number of chromaticity segments.
    samples : int
        About this many pixels (a regular stride) enter the fit.
    candidates : int
        Random light positions tried in the box of the points (2nd-98th
        percentiles, 10 % margin).
    refine_rounds : int
        Then this many rounds of ``candidates / 2`` Gaussian samples around the
        best position so far, the radius shrinking from 10 % of the box
        diagonal by 0.6 per round.
    seed : int
        Seed of the k-means and of the candidates (the result is deterministic).
    max_jump : float
        Relative depth step at which the occluder mesh is cut.
    max_width : int
        The fit runs on the image reduced by an integer factor to at most
        this width (colour block-averaged, geometry sampled), and its shading
        is resized back bilinearly in the log.
    ao : bool
        Multiply the ambient by an ambient obscurance ray cast through the
        depth mesh (:func:`geo_relight.geometry.ambient_obscurance`, 32 rays,
        0.6 m; on every 4th pixel for the output, resized).
    ao_t_min : float
        Occluders nearer than this along an AO ray are ignored (metres): on a
        raw Kinect-like depth the surface's own noise otherwise darkens it
        everywhere.
    normal_window : float or None
        The fit's own normals: side-window planes of ``depth``
        (:func:`geo_relight.geometry.side_window_normals`) with this radius
        in pixels at 640 wide (scaled with the width), the refinement's
        normal estimator and window. ``None`` fits on ``normals`` as given.
        On refined inputs the two are the same; on raw Kinect-like depth
        the per-pixel PCA normals scatter ``n . (l - p)`` and the fitted
        light came out 3-5x too weak. Reflectance si-MSE / input-as-albedo
        of :func:`decompose` with raw inputs, seed 0 (tuning, 640x480):
        given normals 0.561, radius 8: 0.495, 16: 0.426, 24: 0.463,
        32: 0.476; refined inputs: given normals 0.404, radius 16: 0.404,
        24: 0.438, 32: 0.520.
    ridge : float
        Ridge weight on the ambient's radiance coefficients of bands 1-2 in
        the final fit, relative to the trace of its normal matrix over the
        number of unknowns (:func:`_segment_als`); the constant ambient and
        the point light are free. It guards against explaining albedo
        differences inside a chromaticity segment by band-2 terms: on seed 0
        with refined inputs the fit without it has ``|L_2m / L_00|`` up to
        0.9 and band 1 pointing the wrong way (the synthetic rooms' band 2 is
        at most 0.15-0.23). Seed 0 (tuning, 640x480), reflectance si-MSE /
        input-as-albedo of :func:`decompose`, raw | refined inputs: 0:
        0.555 | 0.408; 0.01: 0.561 | 0.404; 0.1: 0.576 | 0.442.

    Returns
    -------
    RoomLight

    Notes
    -----
    The light search scores each candidate position with a constant ambient
    (order 0): then the per-segment albedos have a closed form for every
    ratio of point light to ambient, and the score is one pass over the
    samples (variable projection). The final fit at the found position uses
    order 2 by alternating least squares and drops outliers beyond 2.5
    robust standard deviations of the log residual, twice; if that ambient
    has a negative mean or is negative on more than 2 % of the samples,
    orders 1 and then 0 are fitted instead (never on the synthetic rooms;
    on 2 of the 9 real frames with their raw depth and normals). Measured at
    640x480 on the synthetic rooms (2026-12-14, converged fit on side-window
    normals), distance of the found light to the true one, raw | refined
    depth: seed 0 (tuning) 0.30 | 0.25 m, seeds 1-3 0.18-0.49 | 0.14-0.37 m.
    With
    ``ao`` (``ao_t_min`` 0.1 m) seed 0's reflectance si-MSE / input-as-albedo
    in :func:`decompose` went from 0.639 | 0.575 to 0.555 | 0.531
    (``ao_t_min`` 0.2: 0.580 | 0.555; 0.05 at 320x240: worse than none on raw
    inputs).
    """
    import cv2
    from scipy.cluster.vq import kmeans2

    from .geometry import ambient_obscurance, depth_raycaster
    from .sh import lambert_bands, sh_basis

    if not (np.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"estimate_room_light: ridge must be a number >= 0, got {ridge!r}")
    if normal_window is not None and not (np.isfinite(normal_window) and normal_window > 0):
        raise ValueError(f"estimate_room_light: normal_window must be > 0 pixels or None, got {normal_window!r}")
    rgb, depth, mask, normals, _ = _check_inputs(rgb, depth, mask, normals, intrinsics, None)
    h_full, w_full = rgb.shape[:2]
    f = max(1, int(np.ceil(w_full / float(max_width))))
    if f > 1:  # work at <= max_width: colour block-averaged, geometry sampled at the block centres
        h, w = h_full // f, w_full // f
        rgb = cv2.resize(rgb[: h * f, : w * f], (w, h), interpolation=cv2.INTER_AREA)
        sl = (slice(f // 2, h * f, f), slice(f // 2, w * f, f))
        depth, mask, normals = np.asarray(depth)[sl], np.asarray(mask)[sl], np.asarray(normals)[sl]
        intrinsics = intrinsics.scaled(w, h)
    h, w = rgb.shape[:2]
    geo = _with_geometry(mask, depth, normals)
    if geo.sum() < _ROOM_LIGHT_MIN_PIXELS:
        raise ValueError(
            f"estimate_room_light needs >= {_ROOM_LIGHT_MIN_PIXELS} pixels with depth and normal, got {int(geo.sum())}"
        )
    if normal_window is not None:
        from .geometry import scale_window, side_window_normals

        radius = scale_window(normal_window, w)
        sw = side_window_normals(np.where(geo, depth, 0.0).astype(np.float32), geo, intrinsics, radius=radius)
        normals = np.where(geo[..., None], sw, 0.0).astype(np.float32)
    dfill, nfill = fill_nearest(geo, np.asarray(depth, np.float32), np.asarray(normals, np.float32))
    scene, _ = depth_raycaster(np.where(geo, depth, 0).astype(np.float32), geo, intrinsics, max_jump=max_jump)
    pts = backproject(dfill, intrinsics).reshape(-1, 3).astype(np.float64)
    nrm = nfill.reshape(-1, 3).astype(np.float64)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)

    # chromaticity segments
    sig = max(1.0, 3.0 * w / 320.0)
    blur = ndimage.gaussian_filter(np.maximum(rgb, 0.0), (sig, sig, 0.0), mode="nearest")
    eps = 1e-3 * max(float(np.percentile(blur @ LUMA_WEIGHTS, 99)), 1e-12)
    chrom = ((blur[..., :2] + eps) / (blur.sum(axis=2) + 3 * eps)[..., None]).reshape(-1, 2)
    flat_geo = geo.ravel()
    _, lab = kmeans2(chrom[flat_geo], int(clusters), minit="++", seed=np.random.default_rng(seed))
    seg_full = np.full(h * w, -1)
    seg_full[flat_geo] = lab

    stride = max(1, int(round(np.sqrt(flat_geo.sum() / float(samples)))))
    sub = np.zeros((h, w), bool)
    sub[::stride, ::stride] = True
    idx = np.flatnonzero(sub.ravel() & flat_geo)
    _, seg = np.unique(seg_full[idx], return_inverse=True)
    k = int(seg.max()) + 1
    y = (rgb @ LUMA_WEIGHTS).ravel()[idx]
    p_s, n_s = pts[idx], nrm[idx]
    bands = lambert_bands(2)
    b_env = sh_basis(n_s, 2) * bands[None, :]
    ao_s = np.ones(idx.size)
    if ao:
        # occluders nearer than ao_t_min are the sensor's own noisy surface: ignored
        ao_s = ambient_obscurance(scene, p_s, n_s, t_min=ao_t_min)
        b_env = b_env * ao_s[:, None]

    ts = np.concatenate([[0.0], np.logspace(-3, 3, 61)])
    onehot = sp.csr_matrix((np.ones(idx.size), (np.arange(idx.size), seg)), shape=(idx.size, k))
    b_ = np.bincount(seg, y * ao_s, k)
    d_ = np.bincount(seg, ao_s * ao_s, k)
    yy = float(np.sum(y * y))

    def energies(positions):
        # constant ambient (times AO a) + point light, y = c_k (a + t g): for a fixed ratio t the
        # per-segment scales c_k are closed-form, so SSE(t) follows from per-segment sums
        # (variable projection)
        g = _point_light_terms(scene, p_s, n_s, positions)  # (C, P)
        c_ = np.asarray(onehot.T @ (g * y).T).T  # (C, K)
        e_ = np.asarray(onehot.T @ (g * ao_s).T).T
        f_ = np.asarray(onehot.T @ (g * g).T).T
        gs = np.array([np.median(r[r > 0]) if np.any(r > 0) else 1.0 for r in g])
        t = ts[None, :, None] / gs[:, None, None]  # (C, T, 1)
        num = (b_[None, None] + t * c_[:, None]) ** 2
        den = np.maximum(d_[None, None] + 2 * t * e_[:, None] + t * t * f_[:, None], 1e-12)
        return yy - (num / den).sum(axis=2).max(axis=1)

    # search: random candidates in the box of the points, then shrinking random balls around the best
    lo, hi = np.percentile(pts[flat_geo], 2, axis=0), np.percentile(pts[flat_geo], 98, axis=0)
    lo, hi = lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo)
    rng = np.random.default_rng(seed)
    cand = lo + rng.random((int(candidates), 3)) * (hi - lo)
    e = energies(cand)
    pos, best = cand[int(np.argmin(e))], float(np.min(e))
    radius = 0.1 * float(np.linalg.norm(hi - lo))
    for _ in range(int(refine_rounds)):
        cand = pos[None] + rng.normal(0.0, radius, (int(candidates) // 2, 3))
        e = energies(cand)
        if float(np.min(e)) < best:
            pos, best = cand[int(np.argmin(e))], float(np.min(e))
        radius *= 0.6
    pos = np.asarray(pos, dtype=np.float64)

    g_s = _point_light_terms(scene, p_s, n_s, pos[None])[0]
    for order in (2, 1, 0):
        nb = (order + 1) ** 2
        basis = np.concatenate([b_env[:, :nb], g_s[:, None]], axis=1)
        wts = np.ones(idx.size)
        pen = np.zeros(nb + 1)
        pen[1:nb] = float(ridge)  # bands 1-2 of the ambient; its constant and the point light stay free
        theta, rho, _ = _segment_als(y, basis, seg, k, wts, _ALS_ROUNDS, pen)
        for _ in range(2):  # robust refit: texture and shadow-edge outliers of the log residual
            r = np.log(np.maximum(y, 1e-12)) - np.log(np.maximum(rho[seg] * (basis @ theta), 1e-12))
            med = np.median(r)
            mad = 1.4826 * np.median(np.abs(r - med)) + 1e-12
            wts = (np.abs(r - med) < 2.5 * mad).astype(np.float64)
            theta, rho, _ = _segment_als(y, basis, seg, k, wts, _ALS_ROUNDS, pen)
        if np.median(basis @ theta) < 0:  # the bilinear model is only defined up to a common sign
            theta = -theta
        # an ambient that is negative for many normals is an over-fit: drop to a lower order
        if theta[0] > 0 and np.mean(b_env[:, :nb] @ theta[:nb] <= 0) <= 0.02:
            break
    irr = np.zeros(9)
    irr[:nb] = bands[:nb] * theta[:nb]  # the fit's unknowns are radiance (basis Y_lm A_l): E_lm = A_l L_lm
    p_int = max(float(theta[-1]), 0.0)
    g_all = _point_light_terms(scene, pts, nrm, pos[None])[0]
    ao_all = np.ones(h * w)
    if ao:  # on every 4th pixel, resized bilinearly: AO is smooth and the guide is blurred
        q = np.zeros((h, w), bool)
        q[::4, ::4] = True
        hq, wq = (h + 3) // 4, (w + 3) // 4
        ao_q = ambient_obscurance(scene, pts[q.ravel()], nrm[q.ravel()], t_min=ao_t_min).reshape(hq, wq)
        ao_all = cv2.resize(ao_q, (wq * 4, hq * 4), interpolation=cv2.INTER_LINEAR)[:h, :w].ravel()
    s_all = sh_basis(nrm, 2) @ irr * ao_all + p_int * g_all
    top = float(np.percentile(s_all, 99))
    if not np.isfinite(top) or top <= 0:
        raise ValueError("estimate_room_light: the fitted shading is not positive")
    s_all = np.maximum(s_all, 0.01 * top).reshape(h, w)
    if f > 1:  # back to the input size, bilinear in the log (the guide is blurred further anyway)
        s_all = np.exp(cv2.resize(np.log(s_all), (w_full, h_full), interpolation=cv2.INTER_LINEAR))
    return RoomLight(
        irradiance=irr,
        light_position=pos,
        light_intensity=p_int,
        shading=s_all.astype(np.float32),
        segments=k,
    )
