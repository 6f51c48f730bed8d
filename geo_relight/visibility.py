"""Shadow casting on the depth mesh: distant cap lights, point lights, caching.

One module for every stage that asks "does this surface point see that
light?": the relighter's cap lights (``add_light``) and point lights
(``add_point_light``), the intrinsic stage's light fit (point lights and
directional suns, :func:`point_light_terms`, :func:`directional_light_terms`),
and local mode. The
occluder is the grid mesh of the depth image (:func:`geo_relight.geometry.depth_raycaster`):
sensor holes filled, cut at relative depth jumps, and, for *distant* lights,
without the room shell (:func:`shell_mask`): a distant light is outside the
room, so floor, walls and ceiling must not occlude it. A point light is inside
the room, so the whole mesh occludes it.

Visibility model
----------------
Distant soft cap of axis ``d`` and radius ``r`` (:func:`cap_visibility`)::

    v(p) = sum_i q_i max(0, n.w_i) V(p, w_i) / sum_i q_i max(0, n.w_i)

with ``w_i, q_i`` the Fibonacci directions and soft-edge weights of
:func:`cap_samples`; the shadowed irradiance is ``v E_cap(n.d)``.

Spherical point light of centre ``c`` and radius ``r_m`` (:func:`point_visibility`)::

    v(p) = (1 / K) sum_k V(p, c + r_m (a_k e1 + b_k e2))

over ``K`` points of a Fibonacci disk facing ``p`` (``e1, e2`` orthogonal to
``c - p``): the fraction of the light's disk seen from ``p``, which gives soft
penumbrae whose width grows with ``r_m`` and with the occluder's distance.
The unshadowed irradiance (inverse square and cosine) is :func:`point_irradiance`.

The occluder of a point cloud or a mesh that did not come from one depth
image (:class:`GeometryShadows`) is the geometry itself: a mesh's triangles,
or for a cloud one small square splat per point (:func:`splat_caster`), its
half-size three times the distance to the point's 4th nearest neighbour.

Why by hand: Open3D ray casts rays (``RaycastingScene.test_occlusions``) but
has no notion of area lights or soft cap quadrature; the sampling and the
weights are ours, every ray goes to Open3D.

References
----------
Bao, Z. et al., 2022. Interactive lighting editing system for single indoor
low-light scene images with corresponding depth maps. Visual Informatics.
Pharr, M., Jakob, W., Humphreys, G., 2016. Physically Based Rendering, 3rd ed.,
§12.5 (area lights), §14.2 (direct lighting).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "SHADOW_OFFSET",
    "MAX_JUMP",
    "cap_samples",
    "disk_samples",
    "shell_mask",
    "shadow_caster",
    "caster_arrays",
    "cap_visibility",
    "point_visibility",
    "point_irradiance",
    "point_light_terms",
    "directional_light_terms",
    "ShadowCache",
    "light_key",
    "light_key_of",
    "PointsVisibility",
    "splat_radii",
    "splat_caster",
    "GeometryShadows",
]

#: Ray origins are lifted off the surface along the normal by this fraction of the depth (metres per metre).
SHADOW_OFFSET = 0.004
#: Shadow-caster mesh: triangles whose relative depth jump exceeds this are cut (``math.inf`` = a rubber
#: sheet across silhouettes; it cost 1.1 dB on the oracle benchmark by making objects reach back to the wall).
MAX_JUMP = 0.05
_CHUNK = 8  # light directions (or light samples) per test_occlusions call


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    n = float(np.linalg.norm(v)) if v.shape == (3,) else 0.0
    if not (v.shape == (3,) and np.all(np.isfinite(v)) and n > 1e-12):
        raise ValueError(f"direction must be 3 finite numbers, not all zero, got {np.asarray(v).tolist()!r}")
    return v / n


def light_key(kind: str, vector, size: float) -> tuple:
    """Cache key of a light's geometry: ``(kind, rounded vector, size)``.

    ``kind`` is ``"cap"`` (``vector`` a direction, made unit; ``size`` the radius in degrees) or ``"point"``
    (``vector`` a position in metres; ``size`` the radius in metres). Colour and intensity are not part of
    it: a light's visibility depends only on its geometry, which every shadow cache here keys on.
    """
    if kind == "point":
        return ("point", tuple(np.round(np.asarray(vector, dtype=np.float64).reshape(3), 9)), float(size))
    return ("cap", tuple(np.round(_unit(vector), 12)), float(size))


def light_key_of(light) -> tuple:
    """:func:`light_key` of a :class:`geo_relight.render.CapLight` or ``PointLight``."""
    if getattr(light, "kind", None) == "point":
        return light_key("point", light.position, light.radius_m)
    return light_key("cap", light.direction, light.radius_deg)


def cap_samples(direction, radius_deg: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Fibonacci directions inside a soft cap and their quadrature weights.

    Parameters
    ----------
    direction : (3,) float
        Cap axis (normalised here), camera frame, toward the light.
    radius_deg : float
        Cap radius in degrees; samples cover ``radius + SOFT_EDGE_DEG / 2``.
    n : int
        Number of directions, >= 1.

    Returns
    -------
    directions : (n, 3) float32
        Unit vectors, uniform in solid angle (a Fibonacci spiral in
        ``cos theta`` about the axis).
    weights : (n,) float64
        ``w(theta_i) * Omega / n`` with ``w`` the soft cap weight
        (:func:`geo_relight.envmap.cap_weight`) and ``Omega`` the solid angle
        covered, so ``sum_i weights_i f(omega_i) ~ int w f d omega``.
    """
    from . import envmap as _env

    d = _unit(direction)
    t_max = math.radians(min(float(radius_deg) + _env.SOFT_EDGE_DEG / 2, 180.0))
    c_min = math.cos(t_max)
    i = np.arange(int(n)) + 0.5
    ct = 1.0 - (1.0 - c_min) * i / n
    st = np.sqrt(np.maximum(0.0, 1.0 - ct * ct))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(d, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    dirs = (st * np.cos(phi))[:, None] * e1 + (st * np.sin(phi))[:, None] * e2 + ct[:, None] * d
    weights = _env.cap_weight(ct, float(radius_deg)) * (2.0 * math.pi * (1.0 - c_min) / n)
    return dirs.astype(np.float32), weights


def disk_samples(n: int) -> np.ndarray:
    """(n, 2) points of the unit disk, uniform in area (a Fibonacci sunflower; deterministic)."""
    if int(n) != n or n < 1:
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    i = np.arange(int(n)) + 0.5
    r = np.sqrt(i / n)
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)


def shell_mask(points: np.ndarray, valid: np.ndarray, *, max_planes: int = 8, min_share: float = 0.03,
               threshold: float = 0.03, behind_tol: float = 0.1, max_behind: float = 0.01) -> np.ndarray:
    """Pixels on the room shell: large planes that bound the scene (nothing seen behind them).

    RANSAC planes (``open3d`` ``segment_plane``, ``threshold`` metres) with at
    least ``min_share`` of the valid points are peeled off one by one; a plane
    is a shell plane (floor, wall, ceiling) when at most ``max_behind`` of all
    valid points lie more than ``behind_tol`` metres behind it (on the side
    away from the camera). Furniture faces have the floor or a wall behind
    them and are kept.

    Parameters
    ----------
    points : (H, W, 3) float
        Camera-frame points (holes filled).
    valid : (H, W) bool
        Measured pixels (the planes are fitted to these).

    Returns
    -------
    shell : (H, W) bool
        Pixels within ``threshold`` of a shell plane (hole pixels too).
    """
    import open3d as o3d

    pts = points[valid].astype(np.float64)
    shell = np.zeros(valid.shape, bool)
    if len(pts) < 100:
        return shell
    rng = np.random.default_rng(0)
    o3d.utility.random.seed(0)  # RANSAC: the same planes on every run
    sub = pts[rng.choice(len(pts), min(len(pts), 20000), replace=False)]
    remaining = sub
    for _ in range(max_planes):
        if len(remaining) < min_share * len(sub):
            break
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(remaining))
        # probability=1.0 runs all 200 iterations: with the default early stop the
        # parallel RANSAC's result depended on thread timing, despite the seed
        # (measured: 3 of 12 runs under CPU contention gave another shell).
        coef, inl = cloud.segment_plane(threshold, 3, 200, probability=1.0)
        a, b, c, d = np.asarray(coef, dtype=np.float64).reshape(4)
        if len(inl) < min_share * len(sub):
            break
        nrm = np.array([a, b, c])
        if d < 0:  # orient the plane so that the camera (origin) is on its positive side
            nrm, d = -nrm, -d
        behind = np.mean(sub @ nrm + d < -behind_tol)
        if behind <= max_behind:
            dist = points @ nrm + d
            shell |= np.abs(dist) < threshold  # hole pixels too (their filled depth)
        keep = np.ones(len(remaining), bool)
        keep[inl] = False
        remaining = remaining[keep]
    return shell


def shadow_caster(depth: np.ndarray, valid: np.ndarray, intrinsics, *, max_jump: float = MAX_JUMP,
                  drop_shell: bool = True):
    """Ray-casting scene of the depth mesh (holes filled, optionally without the room shell).

    Parameters
    ----------
    depth : (H, W) float
        Metres, 0 where missing.
    valid : (H, W) bool
    intrinsics : geo_relight.camera.Intrinsics
    max_jump : float
        Relative depth step at which the mesh is cut.
    drop_shell : bool
        Remove triangles whose three vertices lie on the room shell
        (:func:`shell_mask`): the caster of distant lights.

    Returns
    -------
    scene : open3d.t.geometry.RaycastingScene
    points : (H, W, 3) float32
        Camera-frame points of the filled depth.
    """
    from .geometry import raycasting_scene

    pts, tris = caster_arrays(depth, valid, intrinsics, max_jump=max_jump, drop_shell=drop_shell)
    return raycasting_scene(pts, tris), pts


def caster_arrays(depth: np.ndarray, valid: np.ndarray, intrinsics, *, max_jump: float = MAX_JUMP,
                  drop_shell: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The mesh of :func:`shadow_caster` as arrays: (H, W, 3) float32 points, (T, 3) uint32 triangles.

    What the caster costs besides Open3D's BVH (hole filling, triangulation, the shell's RANSAC); it
    depends on the frame only, so :class:`ShadowCache` keeps it in a bundle's cache.
    """
    from .geometry import depth_mesh_arrays

    return depth_mesh_arrays(depth, valid, intrinsics, max_jump=max_jump,
                             keep_triangle=(lambda pts, tris: _off_shell(pts, tris, valid)) if drop_shell else None)


def _off_shell(points: np.ndarray, triangles: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(T,) bool: the triangles of a depth mesh not on the room shell (not all three vertices in :func:`shell_mask`)."""
    shell = shell_mask(points, valid).reshape(-1)
    return ~np.all(shell[triangles], axis=1)


def _origins(points, normals, offset):
    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
    return p, n, p + (np.float32(offset) * np.abs(p[:, 2:3])) * n


def cap_visibility(
    scene, points: np.ndarray, normals: np.ndarray, direction, radius_deg: float, *,
    n_samples: int = 32, max_distance: float = 2.0, offset: float = SHADOW_OFFSET, known=None, blocked=None,
) -> np.ndarray:
    """Cosine-weighted fraction of a distant soft cap light that each point sees.

    Parameters
    ----------
    scene : open3d.t.geometry.RaycastingScene
        The occluders (e.g. :func:`shadow_caster` with ``drop_shell=True``).
    points : (P, 3) float
        Surface points, metres, camera frame.
    normals : (P, 3) float
        Their unit normals.
    direction : (3,) float
        Cap axis toward the light.
    radius_deg : float
    n_samples : int
        Directions of :func:`cap_samples`.
    max_distance : float
        Occluders farther than this along a ray (metres) are ignored: the light
        is distant and outside the room, only nearby geometry casts shadows.
    offset : float
        Ray origins are ``p + offset z n`` (``z`` the point's depth) so the
        surface does not shadow itself.
    known, blocked : (P, K) bool, optional
        Pairs (point, direction) whose ray need not be cast, and whether it
        is blocked (``K`` the directions of :func:`cap_samples` with a
        positive weight); :meth:`ShadowCache.cap` infers them from a coarse
        grid. Default: every pair is traced.

    Returns
    -------
    visibility : (P,) float32
        ``v = sum_i q_i max(0, n . w_i) V(p, w_i) / sum_i q_i max(0, n . w_i)``
        in [0, 1]; 0 where no sample is above the horizon (the light is
        behind the surface, which also removes the band-2 ringing there). The
        shadowed irradiance is ``v E_cap(n . d)``.
    """
    if int(n_samples) != n_samples or n_samples < 1:
        raise ValueError(f"n_samples must be an integer >= 1, got {n_samples!r}")
    if not max_distance > 0:
        raise ValueError(f"max_distance must be > 0 metres, got {max_distance!r}")
    dirs, q = cap_samples(direction, radius_deg, int(n_samples))
    keep = q > 0
    dirs, q = np.ascontiguousarray(dirs[keep], np.float32), q[keep].astype(np.float32)
    p, n, origins = _origins(points, normals, offset)
    if known is not None:
        full = np.asarray(known, dtype=bool).all(axis=1)
        if full.any():  # points with every direction known are weighed here, without the ray machinery
            vis = np.zeros(p.shape[0], np.float32)
            vis[full] = _known_cap_visibility(n[full], dirs, q, blocked[full])
            rest = np.flatnonzero(~full)
            if rest.size:
                vis[rest] = cap_visibility(scene, p[rest], n[rest], direction, radius_deg, n_samples=n_samples,
                                           max_distance=max_distance, offset=offset, known=known[rest],
                                           blocked=blocked[rest])
            return vis
    num = np.zeros(p.shape[0], np.float32)
    den = np.zeros(p.shape[0], np.float32)
    # the cosine weights of every direction in one product, before any ray is cast (BLAS threads
    # started next to Open3D's busy workers measured 3x slower); a chunk is a column slice of it
    weights = np.maximum(n @ dirs.T, 0.0)
    weights *= q
    # one buffer for the rays of every chunk, gathered as 12-byte rows (fewer, larger copies than
    # float by float; fresh 10-60 MB temporaries per chunk cost as much as the gathers in page faults)
    width = min(_CHUNK, len(dirs))
    rays = np.empty((p.shape[0] * width, 6), np.float32)
    row3 = np.dtype((np.void, 12))
    src = np.ascontiguousarray(origins).view(row3).ravel()
    rays3 = rays.view(row3).reshape(-1, 2)
    for j in range(0, len(dirs), _CHUNK):
        om = dirs[j : j + _CHUNK]
        wc = np.ascontiguousarray(weights[:, j : j + _CHUNK])  # (P, k)
        den += wc.sum(axis=1)
        trace = wc > 0
        if known is not None:
            wc[known[:, j : j + _CHUNK] & blocked[:, j : j + _CHUNK]] = 0.0
            trace &= ~known[:, j : j + _CHUNK]
        # only the (point, direction) pairs above the horizon are traced: the others weigh 0
        pair = np.flatnonzero(trace)
        m = pair.size
        if m:
            pix, k = np.divmod(pair, len(om))
            np.take(src, pix, out=rays3[:m, 0])
            np.take(om.view(row3).ravel(), k, out=rays3[:m, 1])
            occ = scene.test_occlusions(rays[:m], tnear=0.0, tfar=float(max_distance)).numpy()
            wc.ravel()[pair[occ]] = 0.0  # now the weights of the unoccluded pairs; row sums as before
        num += wc.sum(axis=1)
    vis = np.zeros(p.shape[0], np.float32)
    pos = den > 0
    vis[pos] = np.minimum(num[pos] / den[pos], 1.0)
    return vis


def _known_cap_visibility(n: np.ndarray, dirs: np.ndarray, q: np.ndarray, blocked: np.ndarray) -> np.ndarray:
    """:func:`cap_visibility` of points whose every direction is known to be ``blocked`` or not (no ray)."""
    vis = np.zeros(n.shape[0], np.float32)
    for j in range(0, n.shape[0], 65536):  # (chunk, K) weights: bounded temporaries
        sl = slice(j, j + 65536)
        wt = np.maximum(n[sl] @ dirs.T, 0.0)
        wt *= q
        den = wt.sum(axis=1)
        wt[blocked[sl]] = 0.0
        num = wt.sum(axis=1)
        vis[sl] = np.where(den > 0, np.minimum(num / np.maximum(den, 1e-30), 1.0), 0.0)
    return vis


def cap_occlusion(
    scene, points: np.ndarray, normals: np.ndarray, direction, radius_deg: float, *,
    n_samples: int = 32, max_distance: float = 2.0, offset: float = SHADOW_OFFSET,
) -> np.ndarray:
    """Which of a cap's sample directions are blocked at each point, every direction traced.

    The per-direction form of :func:`cap_visibility` (same directions, same
    ray origins and range), used on a coarse grid by
    :meth:`ShadowCache.cap`: directions below a point's horizon are traced
    too, so that two points whose patterns agree agree on every direction a
    neighbour with another normal could weigh.

    Returns
    -------
    occluded : (P, K) bool
        ``K`` the directions of :func:`cap_samples` with a positive weight.
    """
    dirs, q = cap_samples(direction, radius_deg, int(n_samples))
    dirs = np.ascontiguousarray(dirs[q > 0], np.float32)
    _, _, origins = _origins(points, normals, offset)
    occ = np.zeros((origins.shape[0], len(dirs)), bool)
    for j in range(0, len(dirs), _CHUNK):
        om = dirs[j : j + _CHUNK]
        rays = np.empty((origins.shape[0], len(om), 6), np.float32)
        rays[..., :3] = origins[:, None]
        rays[..., 3:] = om[None]
        occ[:, j : j + len(om)] = scene.test_occlusions(rays, tnear=0.0, tfar=float(max_distance)).numpy()
    return occ


def point_irradiance(points: np.ndarray, normals: np.ndarray, position) -> np.ndarray:
    """Unshadowed irradiance of a unit point light: ``max(0, n . (c - p)) / |c - p|^3``.

    That is ``cos(theta) / d^2`` (inverse square with the cosine term), so a
    surface 1 m away facing the light receives 1.

    Parameters
    ----------
    points, normals : (P, 3) float
        Metres, camera frame; unit normals.
    position : (3,) float
        The light's centre, metres, camera frame.

    Returns
    -------
    irradiance : (P,) float32
    """
    c = np.asarray(position, dtype=np.float64).reshape(3)
    to = c[None] - np.asarray(points, dtype=np.float64).reshape(-1, 3)
    d2 = np.maximum(np.sum(to * to, axis=1), 1e-12)
    cos_d = np.maximum(np.sum(np.asarray(normals, dtype=np.float64).reshape(-1, 3) * to, axis=1), 0.0)
    return (cos_d / (d2 * np.sqrt(d2))).astype(np.float32)


def point_visibility(
    scene, points: np.ndarray, normals: np.ndarray, position, radius_m: float = 0.0, *,
    n_samples: int = 16, offset: float = SHADOW_OFFSET, only=None, t_min: float = 0.0,
) -> np.ndarray:
    """Fraction of a spherical light's disk that each point sees (soft shadows through ``radius_m``).

    Parameters
    ----------
    scene : open3d.t.geometry.RaycastingScene
        The occluders: for a light inside the room, the whole depth mesh
        (:func:`shadow_caster` with ``drop_shell=False``).
    points, normals : (P, 3) float
        Surface points (metres, camera frame) and unit normals.
    position : (3,) float
        Centre of the light, metres, camera frame.
    radius_m : float
        Radius of the light in metres; 0 is a hard point light (one ray).
    n_samples : int
        Points of the light's disk (:func:`disk_samples`) when ``radius_m > 0``.
    offset : float
        Ray origins are lifted by ``offset z`` along the normal.
    only : (P,) bool, optional
        Trace only these points (the others get 0), e.g. those the light
        faces; default: every point with ``n . (c - p) > 0``.
    t_min : float
        Occluders nearer than this to the (lifted) origin, metres, are
        ignored: a noisy depth mesh otherwise shadows itself at grazing
        angles (the rays start ``t_min`` along their direction).

    Returns
    -------
    visibility : (P,) float32 in [0, 1]
        ``(1/K) sum_k V(p, s_k)``, ``s_k`` on the disk of radius ``radius_m``
        around the centre, perpendicular to ``c - p``; a ray is blocked by a
        hit before it reaches ``s_k``.
    """
    if not (math.isfinite(radius_m) and radius_m >= 0):
        raise ValueError(f"radius_m must be >= 0 metres, got {radius_m!r}")
    c = np.asarray(position, dtype=np.float64).reshape(3)
    p, n, origins = _origins(points, normals, offset)
    to = c[None].astype(np.float32) - p
    if only is None:
        only = np.sum(n * to, axis=1) > 0
    idx = np.flatnonzero(only)
    vis = np.zeros(p.shape[0], np.float32)
    if idx.size == 0:
        return vis
    o = origins[idx]
    if radius_m > 0:
        disk = disk_samples(int(n_samples)).astype(np.float32) * np.float32(radius_m)
        axis = c[None].astype(np.float32) - o
        axis /= np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-12)
        helper = np.where(np.abs(axis[:, :1]) < 0.9, np.float32([[1, 0, 0]]), np.float32([[0, 1, 0]]))
        e1 = np.cross(axis, helper)
        e1 /= np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-12)
        e2 = np.cross(axis, e1)
    else:
        disk = np.zeros((1, 2), np.float32)
        e1 = e2 = np.zeros_like(o)
    acc = np.zeros(idx.size, np.float32)
    for j in range(0, len(disk), _CHUNK):
        dk = disk[j : j + _CHUNK]
        targets = c[None, None].astype(np.float32) + dk[None, :, :1] * e1[:, None] + dk[None, :, 1:] * e2[:, None]
        rays = np.empty((idx.size, len(dk), 6), np.float32)
        rays[..., :3] = o[:, None]
        rays[..., 3:] = targets - o[:, None]  # t = 1 at the light sample
        if t_min > 0:  # start t_min along the ray, never past 90 % of the way to the light
            seg = np.linalg.norm(rays[..., 3:], axis=-1, keepdims=True)
            f = np.minimum(np.float32(t_min) / np.maximum(seg, 1e-12), 0.9)
            rays[..., :3] += f * rays[..., 3:]
            rays[..., 3:] *= 1.0 - f
        occ = scene.test_occlusions(rays, tnear=0.0, tfar=1.0 - 1e-3).numpy()
        acc += (~occ).sum(axis=1)
    vis[idx] = acc / np.float32(len(disk))
    return vis


def point_light_terms(scene, pts: np.ndarray, nrm: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """``max(0, n.(l - p)) / |l - p|^3`` times the hard visibility of ``l``, for many candidate lights.

    Parameters
    ----------
    scene : open3d.t.geometry.RaycastingScene
    pts, nrm : (P, 3) float
    positions : (C, 3) float
        Light candidates, metres, camera frame.

    Returns
    -------
    terms : (C, P) float64
        All shadow rays go to Open3D in one call (its per-call overhead
        dominates small batches); origins are lifted by 1 % of the depth
        (Kinect noise grows with z).
    """
    import open3d as o3d

    # per coordinate, (C, P) each: the same sums in the same order as over a (C, P, 3) stack, without it
    tx, ty, tz = (positions[:, j, None] - pts[None, :, j] for j in range(3))
    d2 = np.maximum(tx * tx + ty * ty + tz * tz, 1e-6)
    g = np.maximum(0.0, nrm[None, :, 0] * tx + nrm[None, :, 1] * ty + nrm[None, :, 2] * tz) / (d2 * np.sqrt(d2))
    del tx, ty, tz
    ci, pi = np.nonzero(g > 0)
    if ci.size:
        o = pts[pi] + 0.01 * np.abs(pts[pi, 2:3]) * nrm[pi]
        rays = np.empty((ci.size, 6), np.float32)  # origin, then the way to the light (float64, then cast)
        rays[:, :3] = o
        rays[:, 3:] = positions[ci] - o
        hit = scene.test_occlusions(o3d.core.Tensor(rays), tnear=0.0, tfar=1.0 - 1e-3).numpy()
        g[ci[hit], pi[hit]] = 0.0
    return g


def directional_light_terms(scene, pts: np.ndarray, nrm: np.ndarray, directions: np.ndarray, *,
                            max_distance: float = math.inf, offset: float = 0.01) -> np.ndarray:
    """``max(0, n.d)`` times the hard visibility along ``d``, for many candidate distant lights (suns).

    Parameters
    ----------
    scene : open3d.t.geometry.RaycastingScene
        The occluders: for a sun that may shine through a window or between
        trees, the whole depth mesh (:func:`shadow_caster` with
        ``drop_shell=False``); a 2.5-D mesh blocks rays that pass behind it,
        which is where the unseen rest of the scene would be.
    pts, nrm : (P, 3) float
        Surface points (metres, camera frame) and unit normals.
    directions : (C, 3) float
        Unit vectors from the scene toward each light, camera frame.
    max_distance : float
        Occluders farther than this along a ray (metres) are ignored.
    offset : float
        Ray origins are lifted by ``offset z`` along the normal (as
        :func:`point_light_terms`).

    Returns
    -------
    terms : (C, P) float64
        0 where the surface faces away or the ray hits the mesh. All rays go
        to Open3D in one call.
    """
    import open3d as o3d

    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    nrm = np.asarray(nrm, dtype=np.float64).reshape(-1, 3)
    g = np.maximum(0.0, d @ nrm.T)  # (C, P)
    ci, pi = np.nonzero(g > 0)
    if ci.size:
        o = pts[pi] + offset * np.abs(pts[pi, 2:3]) * nrm[pi]
        rays = np.empty((ci.size, 6), np.float32)
        rays[:, :3] = o
        rays[:, 3:] = d[ci]
        hit = scene.test_occlusions(o3d.core.Tensor(rays), tnear=0.0, tfar=float(max_distance)).numpy()
        g[ci[hit], pi[hit]] = 0.0
    return g


class ShadowCache:
    """The depth mesh of one frame as the occluder of every light, with one visibility per light.

    Built lazily: nothing is ray cast until a light asks for its visibility.
    The distant-light caster (room shell removed) and the point-light caster
    (whole mesh) are built on first use, once each; every visibility is
    cached by its light's geometry only (direction and radius, or position and
    radius), so another intensity or colour of the same light costs no ray.

    Parameters
    ----------
    depth : (H, W) float
        Metres, 0 where missing.
    valid : (H, W) bool
        Measured pixels.
    intrinsics : geo_relight.camera.Intrinsics
    normals : (H, W, 3) float
        Unit normals (holes filled) that the cosine weights use.
    cap_samples_n : int
        Directions per cap light (:func:`cap_visibility`).
    max_distance : float
        Occluder range of cap lights, metres.
    point_samples_n : int
        Disk samples per soft point light (:func:`point_visibility`).
    drop_shell : bool
        Remove the room shell from the distant-light caster.
    point_t_min : float
        Occluders of point lights nearer than this (metres) along a shadow
        ray are ignored (:func:`point_visibility`).
    point_step : int
        Soft point lights are traced on every ``point_step``-th pixel first
        and refined with all disk samples only where that coarse visibility
        is not uniform or a depth edge is near (:meth:`point`); 1 traces
        every pixel.
    cap_step : int
        Cap lights likewise: every direction is traced on every
        ``cap_step``-th pixel; elsewhere a direction on which the coarse
        neighbours agree (blocked at all or at none, and no depth edge near)
        is taken from them, the others are traced, and each pixel weighs
        them with its own normal (:meth:`cap`); 1 traces every pixel.
    store : geo_relight.cache.ArrayCache, optional
        Keeps each light's visibility between processes (a bundle's
        ``cache/``), keyed by the light's geometry, every setting above and a
        digest of ``depth``, ``valid``, ``normals`` and the intrinsics.
    """

    def __init__(self, depth, valid, intrinsics, normals, *, cap_samples_n: int = 32, max_distance: float = 2.0,
                 point_samples_n: int = 16, drop_shell: bool = True, max_jump: float = MAX_JUMP, point_step: int = 4,
                 point_t_min: float = 0.0, cap_step: int = 4, store=None):
        self.depth = np.asarray(depth, dtype=np.float32)
        self.valid = np.asarray(valid, dtype=bool)
        self.shape = self.depth.shape
        self.intrinsics = intrinsics
        self.normals = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
        self.cap_samples_n = int(cap_samples_n)
        self.max_distance = float(max_distance)
        self.point_samples_n = int(point_samples_n)
        self.drop_shell = bool(drop_shell)
        self.max_jump = float(max_jump)
        if int(point_step) != point_step or point_step < 1:
            raise ValueError(f"point_step must be an integer >= 1 (pixels), got {point_step!r}")
        self.point_step = int(point_step)
        if int(cap_step) != cap_step or cap_step < 1:
            raise ValueError(f"cap_step must be an integer >= 1 (pixels), got {cap_step!r}")
        self.cap_step = int(cap_step)
        if not (math.isfinite(point_t_min) and point_t_min >= 0):
            raise ValueError(f"point_t_min must be >= 0 metres, got {point_t_min!r}")
        self.point_t_min = float(point_t_min)
        self._casters: dict = {}
        self._arrays: dict = {}  # caster points and triangles read or built before their scene
        self._cache: dict = {}
        self.store = store
        self._geometry_digest = None

    def _geometry(self) -> str:
        """Digest of ``depth``, ``valid``, ``normals`` and the intrinsics (computed once)."""
        if self._geometry_digest is None:
            from .cache import digest

            k = self.intrinsics
            self._geometry_digest = digest(self.depth, self.valid, self.normals,
                                           np.array([k.fx, k.fy, k.cx, k.cy, k.width, k.height], np.float64))
        return self._geometry_digest

    def _stored_key(self, key: tuple) -> tuple[str, dict]:
        """Name and key of a light's visibility in :attr:`store`: the light, every setting, the geometry's digest."""
        import hashlib
        import json

        full = {"what": "visibility", "format": 1, "light": [key[0], list(key[1]), key[2]],
                "cap_samples_n": self.cap_samples_n, "max_distance": self.max_distance,
                "point_samples_n": self.point_samples_n, "drop_shell": self.drop_shell, "max_jump": self.max_jump,
                "point_step": self.point_step, "point_t_min": self.point_t_min, "geometry": self._geometry()}
        if self.cap_step != 1:  # absent when 1: the keys of every-pixel caps stay those of earlier versions
            full["cap_step"] = self.cap_step
        name = hashlib.blake2b(json.dumps(full, sort_keys=True).encode(), digest_size=10).hexdigest()
        return f"visibility-{name}", full

    def _cached(self, key: tuple, compute) -> np.ndarray:
        vis = self._cache.get(key)
        if vis is None:
            stored = self._stored_key(key) if self.store is not None else None
            if stored is not None:
                vis = self.store.load(*stored)
                if vis is not None and (vis.shape != (self.depth.size,) or vis.dtype != np.float32):
                    vis = None
            if vis is None:
                vis = compute()
                if stored is not None:
                    self.store.store(*stored, vis)
            vis.setflags(write=False)
            self._cache[key] = vis
        return vis

    def caster(self, distant: bool):
        """(RaycastingScene, (H W, 3) points) of the distant-light or the point-light caster."""
        key = bool(distant) and self.drop_shell
        got = self._casters.get(key)
        if got is None:
            from .geometry import raycasting_scene

            pts, tris = self._arrays.pop(key, None) or self._caster_arrays(key)
            got = self._casters[key] = (raycasting_scene(pts, tris), pts.reshape(-1, 3))
        return got

    def _caster_arrays(self, drop_shell: bool) -> tuple[np.ndarray, np.ndarray]:
        """:func:`caster_arrays` of this frame, kept in :attr:`store` (points and triangles) if there is one."""
        got = self._arrays.get(drop_shell)
        if got is None:
            got = self._arrays[drop_shell] = self._load_caster_arrays(drop_shell)
        return got

    def _load_caster_arrays(self, drop_shell: bool) -> tuple[np.ndarray, np.ndarray]:
        if self.store is None:
            return caster_arrays(self.depth, self.valid, self.intrinsics, max_jump=self.max_jump,
                                 drop_shell=drop_shell)
        import hashlib
        import json

        from . import __version__

        def entry(what, **extra):
            key = {"what": what, "format": 1, "geo_relight": __version__, "geometry": self._geometry(), **extra}
            text = json.dumps(key, sort_keys=True).encode()
            return "caster-" + hashlib.blake2b(text, digest_size=10).hexdigest(), key

        # the points (the filled depth) are the same for both casters; the triangles are not
        points_entry = entry("caster points (filled depth)")
        tris_entry = entry("caster triangles", max_jump=self.max_jump, drop_shell=bool(drop_shell))
        h, w = self.shape
        pts = self.store.load(*points_entry)
        tris = self.store.load(*tris_entry)
        if (pts is not None and tris is not None and pts.shape == (h, w, 3) and pts.dtype == np.float32
                and tris.dtype == np.uint32 and tris.ndim == 2 and tris.shape[1] == 3
                and (tris.size == 0 or int(tris.max()) < h * w)):
            return pts, tris
        # the whole mesh first: the distant-light caster is a subset of its triangles, and both are kept
        # (a later process with a point light then reads its caster instead of triangulating again)
        pts_new, tris = caster_arrays(self.depth, self.valid, self.intrinsics, max_jump=self.max_jump,
                                      drop_shell=False)
        if pts is None or pts.shape != pts_new.shape or pts.dtype != np.float32:
            self.store.store(*points_entry, pts_new)
        if drop_shell:
            full_entry = entry("caster triangles", max_jump=self.max_jump, drop_shell=False)
            if not self.store.path(full_entry[0]).is_file():
                self.store.store(*full_entry, tris)
            self._arrays.setdefault(False, (pts_new, tris))  # this process's point lights use it too
            tris = tris[_off_shell(pts_new, tris, self.valid)]
        self.store.store(*tris_entry, tris)
        return pts_new, tris

    @property
    def points(self) -> np.ndarray:
        """(H W, 3) float32 camera-frame points of the filled depth."""
        if self._casters:
            return next(iter(self._casters.values()))[1]
        if self.store is not None:  # the caster's points: read from the store, kept for the caster
            return self._caster_arrays(self.drop_shell)[0].reshape(-1, 3)
        from .geometry import backproject, fill_depth_holes

        return backproject(fill_depth_holes(self.depth, self.valid), self.intrinsics).reshape(-1, 3)

    def __len__(self) -> int:
        return len(self._cache)

    def cap(self, direction, radius_deg: float) -> np.ndarray:
        """(H W,) float32 :func:`cap_visibility` of a distant cap (read-only, cached)."""
        key = light_key("cap", direction, radius_deg)
        d = np.asarray(key[1], dtype=np.float64)

        def compute():
            rc, pts = self.caster(distant=True)
            if self.cap_step > 1:
                return self._adaptive_cap(rc, pts, d, float(radius_deg))
            return cap_visibility(rc, pts, self.normals, d, float(radius_deg), n_samples=self.cap_samples_n,
                                  max_distance=self.max_distance)

        return self._cached(key, compute)

    def point(self, position, radius_m: float = 0.0) -> np.ndarray:
        """(H W,) float32 :func:`point_visibility` of a spherical light (read-only, cached)."""
        c = np.asarray(position, dtype=np.float64).reshape(3)
        key = light_key("point", c, radius_m)

        def compute():
            rc, pts = self.caster(distant=False)
            if self.point_step > 1 and radius_m > 0:
                return self._adaptive_point(rc, pts, c, float(radius_m))
            return point_visibility(rc, pts, self.normals, c, float(radius_m), n_samples=self.point_samples_n,
                                    t_min=self.point_t_min)

        return self._cached(key, compute)

    def _blocks(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """Row and column of each pixel's block on the grid of every ``step``-th pixel from ``step // 2``.

        Pixel (y, x) belongs to the coarse pixel (step // 2 + step i, step // 2 + step j), i = y // step
        (the last row and column of blocks take the remainder).
        """
        h, w = self.shape
        hc, wc = len(range(step // 2, h, step)), len(range(step // 2, w, step))
        return np.minimum(np.arange(h) // step, hc - 1), np.minimum(np.arange(w) // step, wc - 1)

    def _surface_breaks(self, pts: np.ndarray, step: int) -> np.ndarray:
        """(H W,) bool: a coarse pixel of the 3 x 3 neighbourhood of the pixel's block is on another surface.

        Another surface: a relative depth step over ``max_jump`` between the
        pixel and that coarse pixel (the grid of :meth:`_adaptive_cap` and
        :meth:`_adaptive_point`, every ``step``-th pixel from ``step // 2``).
        Where all of them lie on the pixel's own surface, what they agree on
        holds between them; at a silhouette they do not, and the pixel is
        traced.
        """
        h, w = self.shape
        z = pts[:, 2].reshape(h, w).astype(np.float32)
        zc = z[step // 2 :: step, step // 2 :: step]
        hc, wc = zc.shape
        pad = np.pad(zc, 1, mode="edge")
        iy, ix = self._blocks(step)
        jump = np.float32(self.max_jump)
        out = np.zeros((h, w), bool)
        for dy in (0, 1, 2):
            for dx in (0, 1, 2):
                other = pad[dy : dy + hc, dx : dx + wc][np.ix_(iy, ix)]
                out |= np.abs(other - z) > jump * np.minimum(other, z)
        return out.reshape(-1)

    def _adaptive_cap(self, rc, pts, d, radius_deg) -> np.ndarray:
        """Cap visibility traced on every ``cap_step``-th pixel, refined per direction where it changes.

        Every direction of the cap is traced at the coarse pixels
        (:func:`cap_occlusion`). At any other pixel, a direction whose ray is
        blocked at all 3 x 3 coarse neighbours of its block (or at none) is
        taken as such, unless one of those neighbours is on another surface
        (:meth:`_surface_breaks`); only the other
        (pixel, direction) pairs are cast, and every pixel weighs the result
        with its own normal as :func:`cap_visibility` does. So the result
        equals :func:`cap_visibility` wherever an occluder's silhouette, seen
        along a direction, does not pass between coarse pixels that agree.
        """
        h, w = self.shape
        st = int(self.cap_step)
        n = self.normals
        grid = np.zeros((h, w), bool)
        grid[st // 2 :: st, st // 2 :: st] = True
        g = np.flatnonzero(grid)
        hc, wc = grid[st // 2 :: st, st // 2 :: st].shape
        occ = cap_occlusion(rc, pts[g], n[g], d, radius_deg, n_samples=self.cap_samples_n,
                            max_distance=self.max_distance).reshape(hc, wc, -1)
        count = np.zeros(occ.shape, np.uint8)
        pad = np.pad(occ, ((1, 1), (1, 1), (0, 0)), mode="edge")
        for dy in (0, 1, 2):
            for dx in (0, 1, 2):
                count += pad[dy : dy + hc, dx : dx + wc]
        agree = (count == 0) | (count == 9)
        iy, ix = self._blocks(st)
        block = (iy[:, None] * wc + ix[None, :]).reshape(-1)
        known = agree.reshape(hc * wc, -1)[block]
        known &= ~self._surface_breaks(pts, st)[:, None]
        known[g] = True  # the coarse pixels' own rays (grid order = block order)
        return cap_visibility(rc, pts, n, d, radius_deg, n_samples=self.cap_samples_n,
                              max_distance=self.max_distance, known=known, blocked=occ.reshape(hc * wc, -1)[block])

    def _adaptive_point(self, rc, pts, c, radius_m) -> np.ndarray:
        """Soft point visibility traced on every ``point_step``-th pixel, refined where it is not uniform.

        A pixel takes the coarse value when the coarse samples of its 3 x 3
        block neighbourhood all agree (fully lit or in umbra) and all lie on
        its surface (:meth:`_surface_breaks`); every other pixel (penumbrae, silhouettes, surfaces
        smaller than the grid) is traced with all ``point_samples_n`` disk
        samples, so the result equals :func:`point_visibility` wherever the
        light's visibility changes within a few pixels.
        """
        import cv2

        h, w = self.shape
        st = int(self.point_step)
        n = self.normals
        facing = (np.sum(n * (c[None].astype(np.float32) - pts), axis=1) > 0).reshape(h, w)
        grid = np.zeros((h, w), bool)
        grid[st // 2 :: st, st // 2 :: st] = True
        vis = np.zeros(h * w, np.float32)
        g = (grid & facing).reshape(-1)
        vis[g] = point_visibility(rc, pts[g], n[g], c, radius_m, n_samples=self.point_samples_n, t_min=self.point_t_min)
        coarse = vis.reshape(h, w)[st // 2 :: st, st // 2 :: st]
        cfac = facing[st // 2 :: st, st // 2 :: st]
        big = np.float32(2.0)
        lo = cv2.erode(np.where(cfac, coarse, big).astype(np.float32), np.ones((3, 3), np.uint8))
        hi = cv2.dilate(np.where(cfac, coarse, -big).astype(np.float32), np.ones((3, 3), np.uint8))
        uniform = (hi - lo < 1e-6) & (hi >= lo)  # the facing coarse neighbours agree (and there is one)
        iy, ix = self._blocks(st)
        ok = uniform[np.ix_(iy, ix)] & ~self._surface_breaks(pts, st).reshape(h, w) & facing
        vis_full = vis.reshape(h, w)  # a view: writes go to vis
        vis_full[ok & ~grid] = np.clip(lo, 0.0, 1.0)[np.ix_(iy, ix)][ok & ~grid]
        refine = facing & ~ok
        r = refine.reshape(-1) & ~g
        if r.any():
            vis[r] = point_visibility(rc, pts[r], n[r], c, radius_m, n_samples=self.point_samples_n,
                                      t_min=self.point_t_min)
        return vis

    def __call__(self, light) -> np.ndarray:
        """(H W,) float32 visibility of a light at every pixel (a provider for ``render_shading``).

        ``light`` is a :class:`geo_relight.render.CapLight` (``direction``,
        ``radius_deg``: :meth:`cap`) or :class:`geo_relight.render.PointLight`
        (``position``, ``radius_m``: :meth:`point`); its colour and intensity
        play no part, so they never cost a ray.
        """
        if getattr(light, "kind", None) == "point":
            return self.point(light.position, light.radius_m)
        return self.cap(light.direction, light.radius_deg)

    def for_points(self, points: np.ndarray, normals: np.ndarray) -> PointsVisibility:
        """A visibility provider for arbitrary surface points (a cloud, mesh vertices) of this frame.

        Parameters
        ----------
        points : (P, 3) float
            Metres, camera frame.
        normals : (P, 3) float
            Unit normals (their cosine weights the cap samples; rays start
            ``SHADOW_OFFSET z`` along them).

        Returns
        -------
        PointsVisibility
            ``provider(light) -> (P,) float32``, traced against this cache's
            casters (built once, shared with the pixels) and cached per
            light geometry, like the pixels' visibilities.
        """
        return PointsVisibility(self, points, normals)


class PointsVisibility:
    """Visibility of lights at arbitrary points through a :class:`ShadowCache`'s casters.

    See :meth:`ShadowCache.for_points`.
    """

    def __init__(self, cache: ShadowCache, points, normals):
        p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        n = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
        if p.shape != n.shape:
            raise ValueError(f"points and normals must both be (P, 3), got {p.shape} and {n.shape}")
        self.cache, self.points, self.normals = cache, p, n
        self._cache: dict = {}

    def __len__(self) -> int:
        return len(self._cache)

    def __call__(self, light) -> np.ndarray:
        c = self.cache
        key = light_key_of(light)
        pos = np.asarray(light.position if key[0] == "point" else _unit(light.direction), dtype=np.float64)
        vis = self._cache.get(key)
        if vis is None:
            if key[0] == "point":
                rc, _ = c.caster(distant=False)
                vis = point_visibility(rc, self.points, self.normals, pos, key[2], n_samples=c.point_samples_n,
                                       t_min=c.point_t_min)
            else:
                rc, _ = c.caster(distant=True)
                vis = cap_visibility(rc, self.points, self.normals, pos, key[2], n_samples=c.cap_samples_n,
                                     max_distance=c.max_distance)
            vis.setflags(write=False)
            self._cache[key] = vis
        return vis


# --- clouds and meshes as their own occluders -------------------------------------------------------

#: Neighbour whose distance sets a splat's half-size (:func:`splat_radii`): the 4th nearest, so that a
#: cloud sampled more coarsely in one direction (a depth image's points on a slanted surface) has no gaps.
SPLAT_K = 4
#: Splat half-size in units of that distance. Larger splats close the sensor's holes at silhouettes (where
#: shadows are cast); tuned on synthetic seed 0 (cap-light visibility error against the true furniture,
#: 320x240: 1 / 1.5 / 2 / 3 / 4 gave 0.033 / 0.031 / 0.030 / 0.028 / 0.029; docs/notes/points.md).
SPLAT_SCALE = 3.0


def splat_radii(points: np.ndarray, *, k: int = SPLAT_K, scale: float = SPLAT_SCALE,
                max_factor: float = 3.0) -> np.ndarray:
    """Half-size of each point's square splat: ``scale`` times the distance to its ``k``-th nearest neighbour.

    Parameters
    ----------
    points : (P, 3) float
        Metres.
    k : int
        Neighbour rank (Open3D ``NearestNeighborSearch.knn_search``), >= 1.
    scale : float
        Half-size per neighbour distance, > 0 (:data:`SPLAT_SCALE`).
    max_factor : float
        Radii are clipped to this many times their median, so isolated
        outliers do not become large occluders.

    Returns
    -------
    radii : (P,) float32
        Metres.
    """
    import open3d as o3d

    p = np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 3))
    if int(k) != k or k < 1:
        raise ValueError(f"k must be an integer >= 1, got {k!r}")
    if p.shape[0] <= k:
        raise ValueError(f"points must hold more than k = {k} points, got {p.shape[0]}")
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(p))
    nns.knn_index()
    _, d2 = nns.knn_search(o3d.core.Tensor(p), int(k) + 1)  # the first neighbour is the point itself
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be > 0, got {scale!r}")
    r = np.float32(scale) * np.sqrt(np.maximum(d2.numpy()[:, -1], 0.0)).astype(np.float32)
    return np.minimum(r, np.float32(max_factor) * np.float32(np.median(r)))


def splat_caster(points: np.ndarray, normals: np.ndarray, radii: np.ndarray, *, keep: np.ndarray | None = None):
    """Ray-casting scene of a point cloud: one square of half-size ``radii`` per point, in its tangent plane.

    Parameters
    ----------
    points, normals : (P, 3) float
        Metres; unit normals.
    radii : (P,) float
        Half-sizes, metres (:func:`splat_radii`).
    keep : (P,) bool, optional
        Points that occlude (e.g. not on the room shell); default all.

    Returns
    -------
    scene : open3d.t.geometry.RaycastingScene
        Two triangles per kept point.

    Notes
    -----
    Why squares: a cloud has no triangles, and a surface reconstruction
    (Poisson, ball pivoting) either closes open scenes into blobs or leaves
    holes, and costs seconds. Splats (surfels) are the occluder of
    point-based rendering; a square covers its disc and tiles a regular
    sampling without gaps at half-size >= 0.71 of the spacing. Measured
    against the true geometry in ``docs/notes/points.md``.
    """
    import open3d as o3d

    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
    r = np.asarray(radii, dtype=np.float32).reshape(-1)
    if n.shape != p.shape or r.shape != (p.shape[0],):
        raise ValueError(f"points (P, 3), normals (P, 3) and radii (P,) must agree, got {p.shape}, {n.shape}, "
                         f"{r.shape}")
    if keep is not None:
        k = np.asarray(keep, dtype=bool).reshape(-1)
        p, n, r = p[k], n[k], r[k]
    rc = o3d.t.geometry.RaycastingScene()
    if p.shape[0] == 0:
        return rc
    helper = np.where(np.abs(n[:, :1]) < 0.9, np.float32([[1, 0, 0]]), np.float32([[0, 1, 0]]))
    e1 = np.cross(n, helper)
    e1 /= np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-12)
    e2 = np.cross(n, e1)
    e1 *= r[:, None]
    e2 *= r[:, None]
    verts = np.stack([p - e1 - e2, p + e1 - e2, p + e1 + e2, p - e1 + e2], axis=1).reshape(-1, 3)
    base = 4 * np.arange(p.shape[0], dtype=np.uint32)[:, None]
    tris = np.concatenate([base + np.uint32([0, 1, 2]), base + np.uint32([0, 2, 3])], axis=1).reshape(-1, 3)
    rc.add_triangles(o3d.core.Tensor(np.ascontiguousarray(verts)), o3d.core.Tensor(np.ascontiguousarray(tris)))
    return rc


class GeometryShadows:
    """A cloud or a mesh as the occluder of every light, at its own points (cached per light geometry).

    The visibility provider of :func:`geo_relight.points.relight_points`
    and :func:`geo_relight.points.relight_mesh` (pass it as
    ``render_shading(visibility=)``): the same quadratures as the depth
    mesh's (:func:`cap_visibility`, :func:`point_visibility`), the same
    room-shell rule for distant lights (:func:`shell_mask`), but the caster
    is the geometry given: a mesh's triangles, or a cloud's splats
    (:func:`splat_caster`).

    Parameters
    ----------
    points : (P, 3) float
        Metres; the samples (and, for a cloud, the occluders).
    normals : (P, 3) float
        Unit normals (cosine weights; ray origins are lifted along them).
    triangles : (T, 3) int, optional
        A mesh's triangles over ``points`` (its vertices); default: a cloud.
    splat_radius : float or (P,) float, optional
        Splat half-sizes, metres; default :func:`splat_radii`.
    splat_lift : float
        A cloud's ray origins are lifted by this many splat half-sizes more
        than the depth mesh's ``SHADOW_OFFSET z``, so that the splats of a
        noisy surface do not shadow their neighbours.
    cap_samples_n, max_distance, point_samples_n, point_t_min
        As :class:`ShadowCache`.
    drop_shell : bool
        Distant lights ignore the room shell (:func:`shell_mask`).
    viewpoint : (3,) float, optional
        A point inside the room (a camera centre), metres, for the shell test
        (planes with nothing behind them as seen from there); default the
        origin (the camera of a frame, or of the frame a fused cloud is in).
    """

    def __init__(self, points, normals, *, triangles=None, splat_radius=None, splat_lift: float = 1.0,
                 cap_samples_n: int = 32, max_distance: float = 2.0, point_samples_n: int = 16,
                 point_t_min: float = 0.0, drop_shell: bool = True, viewpoint=None):
        p = np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 3))
        n = np.ascontiguousarray(np.asarray(normals, dtype=np.float32).reshape(-1, 3))
        if p.shape != n.shape:
            raise ValueError(f"points and normals must both be (P, 3), got {p.shape} and {n.shape}")
        if not np.all(np.isfinite(p)) or not np.all(np.isfinite(n)):
            raise ValueError("points and normals must be finite")
        self.points, self.normals = p, n
        self.triangles = None if triangles is None else np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        if self.triangles is not None and self.triangles.size and (
                self.triangles.min() < 0 or self.triangles.max() >= p.shape[0]):
            raise ValueError(f"triangles must index the {p.shape[0]} points, got indices in "
                             f"[{self.triangles.min()}, {self.triangles.max()}]")
        self._radius = splat_radius
        if not (math.isfinite(splat_lift) and splat_lift >= 0):
            raise ValueError(f"splat_lift must be >= 0 (splat half-sizes), got {splat_lift!r}")
        self.splat_lift = float(splat_lift)
        self.cap_samples_n, self.point_samples_n = int(cap_samples_n), int(point_samples_n)
        if not max_distance > 0:
            raise ValueError(f"max_distance must be > 0 metres, got {max_distance!r}")
        self.max_distance = float(max_distance)
        if not (math.isfinite(point_t_min) and point_t_min >= 0):
            raise ValueError(f"point_t_min must be >= 0 metres, got {point_t_min!r}")
        self.point_t_min = float(point_t_min)
        self.drop_shell = bool(drop_shell)
        self.viewpoint = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=np.float64).reshape(3)
        self._casters: dict = {}
        self._arrays: dict = {}  # caster points and triangles read or built before their scene
        self._cache: dict = {}
        self._shell = None
        self._origins = None
        self._parent = None

    def __len__(self) -> int:
        return len(self._cache)

    @property
    def radii(self) -> np.ndarray:
        """(P,) float32 splat half-sizes (a cloud's; computed on first use)."""
        if not isinstance(self._radius, np.ndarray) or self._radius.shape != (self.points.shape[0],):
            if self._radius is None:
                self._radius = splat_radii(self.points)
            else:
                r = np.asarray(self._radius, dtype=np.float32)
                if r.ndim == 0 or r.shape == (1,):
                    r = np.full(self.points.shape[0], float(r.reshape(-1)[0]), np.float32)
                if r.shape != (self.points.shape[0],) or not np.all(np.isfinite(r)) or np.any(r < 0):
                    raise ValueError(f"splat_radius must be a number or ({self.points.shape[0]},) of metres >= 0, "
                                     f"got shape {r.shape}")
                self._radius = r
        return self._radius

    @property
    def shell(self) -> np.ndarray:
        """(P,) bool: points on the room shell (:func:`shell_mask` seen from ``viewpoint``)."""
        if self._shell is None:
            q = (self.points - self.viewpoint.astype(np.float32))
            self._shell = shell_mask(q, np.ones(q.shape[0], bool))
        return self._shell

    def caster(self, distant: bool):
        """The RaycastingScene of distant lights (shell removed if ``drop_shell``) or of point lights (all)."""
        import open3d as o3d

        if self._parent is not None:
            return self._parent.caster(distant)
        key = bool(distant) and self.drop_shell
        rc = self._casters.get(key)
        if rc is None:
            if self.triangles is not None:
                tris = self.triangles
                if key:
                    tris = tris[~np.all(self.shell[tris], axis=1)]
                rc = o3d.t.geometry.RaycastingScene()
                if len(tris):
                    rc.add_triangles(o3d.core.Tensor(self.points), o3d.core.Tensor(tris.astype(np.uint32)))
            else:
                rc = splat_caster(self.points, self.normals, self.radii, keep=~self.shell if key else None)
            self._casters[key] = rc
        return rc

    def _lifted(self) -> np.ndarray:
        if self._origins is None:
            if self.triangles is None and self.splat_lift > 0:
                self._origins = self.points + (self.splat_lift * self.radii)[:, None] * self.normals
            else:
                self._origins = self.points
        return self._origins

    def for_points(self, points, normals, *, lift: float | None = None) -> GeometryShadows:
        """A provider at other points (e.g. the frames a fused cloud came from) with this geometry as occluder.

        The casters (and the shell) are shared, built once. ``lift`` (metres)
        raises the ray origins along the normals so that points a little
        below the occluder's surface (its noise) do not shadow themselves;
        default ``splat_lift`` times the median splat half-size (0 for a
        mesh).
        """
        other = GeometryShadows(points, normals, triangles=None, splat_radius=0.0, splat_lift=0.0,
                                cap_samples_n=self.cap_samples_n, max_distance=self.max_distance,
                                point_samples_n=self.point_samples_n, point_t_min=self.point_t_min,
                                drop_shell=self.drop_shell, viewpoint=self.viewpoint)
        if lift is None:
            lift = 0.0 if self.triangles is not None else self.splat_lift * float(np.median(self.radii))
        if not (math.isfinite(lift) and lift >= 0):
            raise ValueError(f"lift must be >= 0 metres, got {lift!r}")
        other._origins = other.points + np.float32(lift) * other.normals
        other._parent = self  # its casters are this geometry's (built on first use, once)
        return other

    def __call__(self, light) -> np.ndarray:
        """(P,) float32 visibility of a :class:`geo_relight.render.CapLight` or ``PointLight`` (read-only, cached)."""
        key = light_key_of(light)
        pos = np.asarray(light.position if key[0] == "point" else _unit(light.direction), dtype=np.float64)
        vis = self._cache.get(key)
        if vis is None:
            if key[0] == "point":
                vis = point_visibility(self.caster(distant=False), self._lifted(), self.normals, pos, key[2],
                                       n_samples=self.point_samples_n, t_min=self.point_t_min)
            else:
                vis = cap_visibility(self.caster(distant=True), self._lifted(), self.normals, pos, key[2],
                                     n_samples=self.cap_samples_n, max_distance=self.max_distance)
            vis.setflags(write=False)
            self._cache[key] = vis
        return vis
