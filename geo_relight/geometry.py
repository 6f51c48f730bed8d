"""Geometry of an RGB-D frame through Open3D: back-projection, normals, mesh, holes.

All functions take depth in metres (0 = missing) with a boolean mask and
:class:`geo_relight.camera.Intrinsics`, and work in the OpenCV camera frame
(x right, y down, z forward). Normals face the camera (``n . p < 0``).

Open3D pitfalls handled here: ``create_from_color_and_depth`` truncates at
3 m and turns color to gray, so the cloud is built from our own
back-projection; ``estimate_normals`` leaves orientation arbitrary, so normals
are oriented toward the camera centre.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .camera import Intrinsics

__all__ = [
    "NormalConfig",
    "check_rgbd",
    "valid_depth",
    "backproject",
    "depth_to_cloud",
    "estimate_normals",
    "side_window_planes",
    "side_window_normals",
    "MAX_BLEND",
    "scale_window",
    "depth_to_mesh",
    "depth_raycaster",
    "depth_mesh_arrays",
    "grid_triangles",
    "raycasting_scene",
    "ambient_obscurance",
    "fill_depth_holes",
    "fill_nearest",
    "kinect_sigma",
    "Geometry",
    "run",
]


@dataclass(frozen=True)
class NormalConfig:
    """Open3D hybrid KNN/radius normal estimation.

    Attributes
    ----------
    radius : float
        Search radius in metres (``KDTreeSearchParamHybrid.radius``).
    max_nn : int
        At most this many neighbours (``KDTreeSearchParamHybrid.max_nn``).
    """

    radius: float = 0.05
    max_nn: int = 30

    def __post_init__(self):
        if not self.radius > 0:
            raise ValueError(f"NormalConfig.radius must be > 0 metres, got {self.radius}")
        if int(self.max_nn) < 3:
            raise ValueError(f"NormalConfig.max_nn must be >= 3, got {self.max_nn}")


def check_rgbd(rgb, depth, mask, intrinsics: Intrinsics | None = None) -> None:
    """Validate shapes and agreement of color, depth, mask and intrinsics; raise ValueError."""
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {d.shape}")
    if rgb is not None:
        r = np.asarray(rgb)
        if r.ndim != 3 or r.shape[2] != 3:
            raise ValueError(f"rgb must be (H, W, 3), got shape {r.shape}")
        if r.shape[:2] != d.shape:
            raise ValueError(f"color is {r.shape[1]}x{r.shape[0]} but depth is {d.shape[1]}x{d.shape[0]}")
    if mask is not None and np.shape(mask) != d.shape:
        raise ValueError(f"mask shape {np.shape(mask)} differs from depth shape {d.shape}")
    if intrinsics is not None and intrinsics.size != (d.shape[1], d.shape[0]):
        raise ValueError(
            f"intrinsics are for {intrinsics.width}x{intrinsics.height} but depth is {d.shape[1]}x{d.shape[0]}"
        )


def valid_depth(depth) -> np.ndarray:
    """(H, W) bool: depth that is a surface: finite, > 0 and below :data:`geo_relight.io.NO_SURFACE_M`.

    0, NaN, inf and the 1e10+ that renderers store for sky all mean "no surface".
    """
    from .io import NO_SURFACE_M

    d = np.asarray(depth)
    with np.errstate(invalid="ignore"):
        return np.isfinite(d) & (d > 0) & (d < NO_SURFACE_M)


def _valid(depth, mask):
    d = np.asarray(depth, dtype=np.float32)
    m = valid_depth(d)
    if mask is not None:
        m &= np.asarray(mask, dtype=bool)
    return d, m


def backproject(depth: np.ndarray, intrinsics: Intrinsics, mask: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame points of every pixel.

    Parameters
    ----------
    depth : (H, W) float
        Metres along z.
    intrinsics : Intrinsics

    Returns
    -------
    points : (H, W, 3) float32
        ``(x, y, z) = ((u - cx) z / fx, (v - cy) z / fy, z)``; zero where invalid.
    """
    check_rgbd(None, depth, mask, intrinsics)
    d, m = _valid(depth, mask)
    h, w = d.shape
    u = np.arange(w, dtype=np.float32)[None, :]
    v = np.arange(h, dtype=np.float32)[:, None]
    z = np.where(m, d, 0.0).astype(np.float32)
    pts = np.stack([(u - intrinsics.cx) * z / intrinsics.fx, (v - intrinsics.cy) * z / intrinsics.fy, z], -1)
    return pts.astype(np.float32)


def depth_to_cloud(depth, mask, intrinsics: Intrinsics, rgb=None, normals=None):
    """Open3D point cloud of the valid pixels, in row-major pixel order.

    Parameters
    ----------
    rgb : (H, W, 3) float, optional
        Linear RGB; stored in the cloud sRGB-encoded (what PLY viewers show).
    normals : (H, W, 3) float, optional
        Stored as the cloud's normals.

    Returns
    -------
    cloud : open3d.geometry.PointCloud
        Point ``i`` is pixel ``np.argwhere(mask)[i]``.
    """
    import open3d as o3d

    from .io import linear_to_srgb

    check_rgbd(rgb, depth, mask, intrinsics)
    _, m = _valid(depth, mask)
    pts = backproject(depth, intrinsics, m)[m]
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
    if rgb is not None:
        cloud.colors = o3d.utility.Vector3dVector(linear_to_srgb(np.asarray(rgb)[m]).astype(np.float64))
    if normals is not None:
        cloud.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64)[m])
    return cloud


def estimate_normals(
    depth: np.ndarray, mask: np.ndarray | None, intrinsics: Intrinsics, config: NormalConfig = NormalConfig()
) -> np.ndarray:
    """Camera-facing unit normals per pixel with Open3D's ``estimate_normals``.

    Parameters
    ----------
    depth : (H, W) float
        Metres; 0 or NaN where missing.
    mask : (H, W) bool or None
    intrinsics : Intrinsics
    config : NormalConfig
        Hybrid KNN/radius search parameters (metres).

    Returns
    -------
    normals : (H, W, 3) float32
        Unit normals (PCA of the neighbourhood), oriented toward the camera
        centre, zero where the depth is invalid.
    """
    import open3d as o3d

    _, m = _valid(depth, mask)
    out = np.zeros(m.shape + (3,), dtype=np.float32)
    if m.sum() < 3:
        return out
    cloud = depth_to_cloud(depth, m, intrinsics)
    cloud.estimate_normals(
        o3d.geometry.KDTreeSearchParamHybrid(radius=config.radius, max_nn=int(config.max_nn))
    )
    n = np.asarray(cloud.normals, dtype=np.float32)
    p = np.asarray(cloud.points, dtype=np.float32)
    # Orientation toward the camera at the origin: flip where n . p > 0 (same rule as
    # orient_normals_towards_camera_location, done vectorised on the arrays we already hold).
    flip = np.sum(n * p, axis=1) > 0
    n[flip] *= -1.0
    out[m] = n
    return out


def scale_window(size_at_640: float, width: int) -> int:
    """A window half-size given for a 640-wide image, scaled to ``width`` pixels (at least 1).

    The stages' window parameters (refinement prefilter and normals, the
    room-light fit's normals) are stated for 640-wide frames, the width the
    defaults were tuned at, so one setting means the same scene extent at
    any resolution.
    """
    return max(1, int(round(float(size_at_640) * width / 640.0)))


#: Default ``centre_preference`` of :func:`side_window_planes`.
CENTRE_PREFERENCE = 2.0
# The centred window, then the 8 side windows of Yin et al. 2019 as (x0, x1, y0, y1) offsets from the
# pixel in units of r: left, right, up, down halves and the four quadrants (the pixel on their border).
_SIDE_WINDOWS = ((-1, 1, -1, 1),
                 (-1, 0, -1, 1), (0, 1, -1, 1), (-1, 1, -1, 0), (-1, 1, 0, 1),
                 (-1, 0, -1, 0), (0, 1, -1, 0), (-1, 0, 0, 1), (0, 1, 0, 1))


def side_window_planes(depth: np.ndarray, valid: np.ndarray, radius: int, *, min_count: int = 6,
                       centre_preference: float = CENTRE_PREFERENCE):
    """Per pixel, the best of a centred and 8 one-sided least-squares planes in disparity.

    A plane in the camera frame is linear in ``(u, v, 1/z)``, so a
    least-squares plane of the disparity ``1/z`` over a window is unbiased on
    any planar surface, including one that slopes away from the camera. Each
    pixel is fitted over the centred ``(2 r + 1)^2`` square and over the 8
    side windows of Yin et al. (2019), its halves and quadrants that have the
    pixel on their border, using only ``valid`` pixels; the window with the
    smallest mean squared residual wins, the centred one's residual divided
    by ``centre_preference``. At a crease or a depth edge one side window
    lies on one surface only, so the fit neither rounds creases nor drags
    silhouettes (what a centred filter, bilateral or Gaussian, does); where
    the centred window fits nearly as well (planes, gently curved surfaces)
    it wins, with twice the points and no offset: a side window's plane has
    the normal of its centroid, ``r / 2`` pixels away from the pixel.

    Parameters
    ----------
    depth : (H, W) float
        Metres; only ``valid`` pixels are read.
    valid : (H, W) bool
    radius : int
        Window half-size ``r`` in pixels, >= 1.
    min_count : int
        A window needs this many valid pixels to count.
    centre_preference : float
        The centred window wins unless a side window's residual is this many
        times smaller; 0 leaves it out (side windows only). Default 2, tuned
        on ``make_room_scene`` seed 0 (320x240, mean normal error of the
        refinement 6.69 -> 4.73 degrees; 4: 4.77).

    Returns
    -------
    disparity : (H, W) float64
        ``1/z`` of the winning plane at each pixel (1/m); the input's where no
        window qualified (NaN where that pixel is invalid too).
    grad : (H, W, 2) float64
        The winning plane's ``d(1/z)/du``, ``d(1/z)/dv`` (1/m per pixel).
    residual : (H, W) float64
        Its mean squared disparity residual; ``inf`` where no window qualified.

    Notes
    -----
    Written by hand because no library fits side-window planes: each window's
    moments (sums of 1, d, u, v, u^2, uv, v^2, ud, vd, d^2 over valid pixels)
    are box sums (``cv2.boxFilter``, O(1) per pixel for any ``r``), so the
    cost is 90 box filters and a closed-form 3x3 solve per window.

    References
    ----------
    Yin, H., Gong, Y., Qiu, G., 2019. Side window filtering. CVPR.
    """
    z = np.asarray(depth, dtype=np.float64)
    m = np.asarray(valid, dtype=bool) & np.isfinite(z) & (z > 0)
    h, w = z.shape
    disp = np.where(m, 1.0 / np.where(m, z, 1.0), 0.0)
    best = np.full((h, w), np.inf)
    out = np.where(m, disp, np.nan)
    gu_best = np.zeros((h, w))
    gv_best = np.zeros((h, w))
    for ok, res, val, gu, gv in _side_window_fits(z, m, radius, min_count, centre_preference):
        take = ok & (res < best)
        best = np.where(take, res, best)
        out = np.where(take, val, out)
        gu_best = np.where(take, gu, gu_best)
        gv_best = np.where(take, gv, gv_best)
    return out, np.stack([gu_best, gv_best], -1), best


def _side_window_fits(z: np.ndarray, m: np.ndarray, radius, min_count: int, centre_preference: float, post=None):
    """Yield ``(ok, residual, disparity at the pixel, d/du, d/dv)`` of each window's plane (see side_window_planes).

    ``residual`` is the mean squared disparity residual, the centred
    window's divided by ``centre_preference``; ``ok`` marks pixels where the
    window has ``min_count`` valid pixels, a well-conditioned fit and a
    positive disparity at the pixel. ``post``, if given, maps that tuple to
    what is yielded instead. The windows are fitted (and ``post`` run) on the
    library's thread pool, a few at a time (:func:`geo_relight.threads.imap`),
    and yielded in order, so the results equal one thread's.
    """
    import cv2

    from .threads import imap

    r = int(radius)
    if r < 1:
        raise ValueError(f"radius must be an integer >= 1, got {radius!r}")
    h, w = z.shape
    disp = np.where(m, 1.0 / np.where(m, z, 1.0), 0.0)
    wgt = m.astype(np.float64)
    u = np.broadcast_to(np.arange(w, dtype=np.float64), (h, w))
    v = np.broadcast_to(np.arange(h, dtype=np.float64)[:, None], (h, w))
    chans = [wgt, disp, u * wgt, v * wgt, u * u * wgt, u * v * wgt, v * v * wgt, u * disp, v * disp, disp * disp]

    def fit(i):
        x0, x1, y0, y1 = _SIDE_WINDOWS[i]
        ksize, anchor = ((x1 - x0) * r + 1, (y1 - y0) * r + 1), (-x0 * r, -y0 * r)
        s0, sd, su, sv, suu, suv, svv, sud, svd, sdd = (
            cv2.boxFilter(c, cv2.CV_64F, ksize, anchor=anchor, normalize=False, borderType=cv2.BORDER_CONSTANT)
            for c in chans
        )
        n = np.maximum(s0, 1.0)
        mu, mv, md = su / n, sv / n, sd / n
        cuu = suu / n - mu * mu
        cvv = svv / n - mv * mv
        cuv = suv / n - mu * mv
        cud = sud / n - mu * md
        cvd = svd / n - mv * md
        det = cuu * cvv - cuv * cuv
        ok = (s0 >= min_count) & (det > 1e-9 * np.maximum(cuu + cvv, 1e-12) ** 2)
        det = np.where(ok, det, 1.0)
        gu = (cvv * cud - cuv * cvd) / det
        gv = (cuu * cvd - cuv * cud) / det
        res = sdd / n - md * md - gu * cud - gv * cvd
        if i == 0:
            res = res / centre_preference
        val = md + gu * (u - mu) + gv * (v - mv)
        out = (ok & (val > 0), res, val, gu, gv)
        return out if post is None else post(*out)

    yield from imap(fit, [i for i in range(len(_SIDE_WINDOWS)) if i > 0 or centre_preference > 0])


#: Largest ``blend`` power of :func:`side_window_normals` (beyond it the weights overflow; 10 is an argmin already).
MAX_BLEND = 10.0


def side_window_normals(depth: np.ndarray, mask: np.ndarray | None, intrinsics: Intrinsics, *,
                        radius: int = 8, min_count: int = 6, blend: float | None = None) -> np.ndarray:
    """Camera-facing unit normals from side-window planes (:func:`side_window_planes`).

    The plane of the best window (:func:`side_window_planes`) gives the
    normal, so creases stay sharp and silhouettes keep their slope, where
    Open3D's PCA over a centred neighbourhood rounds both. With ``blend``
    the normals of all windows are averaged with residual weights instead,
    which keeps that and removes the flat facets the argmin leaves on curved
    surfaces. The refinement uses it for its output normals
    (``RefineConfig.normal_blend``); the raw normals of the pipeline stay
    Open3D's (:func:`estimate_normals`).

    Parameters
    ----------
    depth : (H, W) float
        Metres; 0 or NaN where missing.
    mask : (H, W) bool or None
    intrinsics : Intrinsics
    radius, min_count : int
        Side-window half-size in pixels and the valid pixels a window needs
        (the refinement uses ``RefineConfig.normal_window`` of a 640-wide
        image, scaled to the image).
    blend : float, optional
        ``None`` (default): the winning window's normal (a hard argmin). A
        power ``p`` in (0, 10]: the normalised sum of every qualifying
        window's unit normal ``n_i`` with weight ``r_i^-p``, ``r_i`` its mean
        squared disparity residual (the centred window's divided by the
        centre preference, as in :func:`side_window_planes`).

    Returns
    -------
    normals : (H, W, 3) float32
        Zero where the depth is invalid; where no side window qualified
        (isolated pixels) the PCA normal of :func:`estimate_normals`.

    Notes
    -----
    With the plane ``1/z = a u + b v + c`` (disparity gradient ``a``, ``b``
    per pixel) the 3D plane ``n . X = const`` has
    ``n ~ (a f_x, b f_y, 1/z - a (u - c_x) - b (v - c_y))``.

    Why the blend: the argmin switches abruptly between windows whose
    planes differ, and a side window's plane has the normal of its
    centroid, ``r / 2`` pixels off the pixel. On a curved surface that tiles
    it with flat facets (Kinect quantisation adds more). The weighted mean
    is a smooth function of the data; on a smooth surface opposite halves
    weigh alike, so their offsets cancel to first order. At a crease or a
    depth edge the windows that cross it misfit by orders of magnitude more
    than the noise and weigh almost nothing. ``p -> inf`` is the argmin,
    ``p = 0`` the plain mean. Measured on ``make_room_scene`` seed 0 in
    ``docs/notes/normals_facets.md``.
    """
    if blend is not None and not (np.isfinite(blend) and 0 < blend <= MAX_BLEND):
        raise ValueError(f"blend must be None or a power in (0, {MAX_BLEND:g}], got {blend!r}")
    _, m = _valid(depth, mask)
    out = np.zeros(m.shape + (3,), dtype=np.float32)
    if m.sum() < 3:
        return out
    h, w = m.shape
    # Pixel offsets from the principal point; the viewing ray is (cu / fx, cv / fy, 1). The normals are kept
    # as three (H, W) planes, not an (H, W, 3) stack: half the passes over memory, the same rounding.
    cu = np.arange(w, dtype=np.float64)[None, :] - intrinsics.cx
    cv = np.arange(h, dtype=np.float64)[:, None] - intrinsics.cy
    rx, ry = cu / intrinsics.fx, cv / intrinsics.fy

    def unit_facing(nx, ny, nz):
        norm = np.maximum(np.sqrt(nx * nx + ny * ny + nz * nz), 1e-300)
        nx, ny, nz = nx / norm, ny / norm, nz / norm
        flip = (nx * rx + ny * ry + nz) > 0  # face the camera: n . p < 0
        return [np.where(flip, -c, c) for c in (nx, ny, nz)]

    def plane_normal(disp, a, b):
        return unit_facing(a * intrinsics.fx, b * intrinsics.fy, np.nan_to_num(disp) - a * cu - b * cv)

    if blend is None:
        disp, grad, res = side_window_planes(np.where(m, depth, 0.0), m, radius, min_count=min_count)
        n = plane_normal(disp, grad[..., 0], grad[..., 1])
        fitted = m & np.isfinite(res)
    else:
        z = np.where(m, np.asarray(depth, dtype=np.float64), 0.0)
        acc = [np.zeros((h, w)) for _ in range(3)]
        # residuals are (1/m)^2 of disparity; the floor (1e-10 rms against disparities ~0.1-3 /m) keeps r^-p finite

        def weighted(ok, res, val, gu, gv):  # runs on the pool with the window's fit
            wt = np.where(ok, (np.maximum(res, 0.0) + 1e-20) ** -float(blend), 0.0)
            return [wt * np.where(ok, c, 0.0) for c in plane_normal(np.where(ok, val, 1.0), gu, gv)]

        for contrib in _side_window_fits(z, m, radius, min_count, CENTRE_PREFERENCE, post=weighted):
            for a, c in zip(acc, contrib, strict=True):
                a += c
        norm = np.sqrt(acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2])
        fitted = m & (norm > 0)
        n = [a / np.maximum(norm, 1e-300) for a in acc]
    n = np.stack(n, -1)
    out[fitted] = n[fitted]
    if (m & ~fitted).any():
        out[m & ~fitted] = estimate_normals(depth, m, intrinsics)[m & ~fitted]
    return out


def grid_triangles(depth: np.ndarray, valid: np.ndarray, *, max_jump: float = 0.05) -> np.ndarray:
    """(T, 3) int64 pixel-index triangles of :func:`depth_to_mesh` (vertex ``v * W + u`` is pixel (u, v)).

    Each 2x2 quad gives the triangles ``(a, c, b)`` and ``(b, c, e)`` (``a`` top left, ``e`` bottom
    right; facing the camera), kept when their three pixels are valid and their depth range is at
    most ``max_jump`` times their nearest depth.
    """
    d = np.asarray(depth)
    h, w = d.shape
    idx = np.arange(h * w).reshape(h, w)
    a, b, c, e = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    z = np.where(valid, d, np.nan).ravel()
    tris = []
    # Winding (a, c, b) with x right / y down gives normals toward -z, i.e. the camera.
    for t in (np.stack([a, c, b], -1), np.stack([b, c, e], -1)):
        t = t.reshape(-1, 3)
        zt = z[t]
        ok = np.all(np.isfinite(zt), axis=1)
        zt = np.where(np.isfinite(zt), zt, 0)
        ok &= (zt.max(1) - zt.min(1)) <= max_jump * np.where(ok, zt.min(1), 1)
        tris.append(t[ok])
    return np.concatenate(tris)


def depth_to_mesh(depth, mask, intrinsics: Intrinsics, *, max_jump: float = 0.05, rgb=None):
    """Grid triangulation of the depth image, cut at depth discontinuities.

    Each 2x2 pixel quad gives up to two triangles; a triangle is kept when its
    three pixels are valid and its largest depth difference is at most
    ``max_jump`` times its nearest depth (a relative threshold, since Kinect
    noise grows with depth).

    Returns
    -------
    mesh : open3d.geometry.TriangleMesh
        Vertex ``v * W + u`` is pixel (u, v) (all pixels are vertices, invalid
        ones unreferenced at the origin), so per-pixel data maps to vertices
        directly; triangles face the camera. Usable by
        ``open3d.t.geometry.RaycastingScene`` after ``from_legacy``.
    """
    import open3d as o3d

    from .io import linear_to_srgb

    check_rgbd(rgb, depth, mask, intrinsics)
    d, m = _valid(depth, mask)
    pts = backproject(d, intrinsics, m).reshape(-1, 3)
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(pts.astype(np.float64)),
        o3d.utility.Vector3iVector(grid_triangles(d, m, max_jump=max_jump).astype(np.int32)),
    )
    if rgb is not None:
        mesh.vertex_colors = o3d.utility.Vector3dVector(
            linear_to_srgb(np.asarray(rgb).reshape(-1, 3)).astype(np.float64)
        )
    mesh.compute_vertex_normals()
    return mesh


def depth_raycaster(depth: np.ndarray, valid: np.ndarray, intrinsics: Intrinsics, *, max_jump: float = 0.05,
                    keep_triangle=None):
    """Open3D ray-casting scene of the depth mesh, holes filled, and the (H, W, 3) surface points.

    Parameters
    ----------
    depth : (H, W) float
        Metres, 0 where missing (filled by :func:`fill_depth_holes` first so
        that sensor holes do not let rays through).
    valid : (H, W) bool
        Measured pixels.
    intrinsics : Intrinsics
    max_jump : float
        Relative depth step at which the mesh is cut (:func:`depth_to_mesh`).
    keep_triangle : callable, optional
        ``keep_triangle(points, triangles) -> (T,) bool`` selects the
        occluders (e.g. without the room shell).

    Returns
    -------
    scene : open3d.t.geometry.RaycastingScene
    points : (H, W, 3) float32
        Camera-frame points of the filled depth.
    """
    pts, tris = depth_mesh_arrays(depth, valid, intrinsics, max_jump=max_jump, keep_triangle=keep_triangle)
    return raycasting_scene(pts, tris), pts


def depth_mesh_arrays(depth: np.ndarray, valid: np.ndarray, intrinsics: Intrinsics, *, max_jump: float = 0.05,
                      keep_triangle=None) -> tuple[np.ndarray, np.ndarray]:
    """The occluder mesh of :func:`depth_raycaster` as arrays, without Open3D.

    Returns
    -------
    points : (H, W, 3) float32
        Camera-frame points of the filled depth (the vertices).
    triangles : (T, 3) uint32
        :func:`grid_triangles` of the filled depth (its valid pixels are all pixels with a depth),
        those ``keep_triangle`` keeps.
    """
    filled = fill_depth_holes(depth, valid)
    d, m = _valid(filled, None)
    pts = backproject(filled, intrinsics)
    tris = grid_triangles(d, m, max_jump=max_jump)
    if keep_triangle is not None:
        tris = tris[np.asarray(keep_triangle(pts, tris), dtype=bool)]
    return pts, tris.astype(np.uint32)


def raycasting_scene(points: np.ndarray, triangles: np.ndarray):
    """``open3d.t.geometry.RaycastingScene`` of one triangle mesh ((N, 3) or (H, W, 3) vertices, (T, 3) indices)."""
    import open3d as o3d

    rc = o3d.t.geometry.RaycastingScene()
    if len(triangles):
        rc.add_triangles(o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)),
                         o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)))
    return rc


def ambient_obscurance(scene, points: np.ndarray, normals: np.ndarray, *, n_rays: int = 32,
                       max_dist: float = 0.6, t_min: float = 0.0, offset: float = 0.01) -> np.ndarray:
    """Ambient obscurance ``mean_i min(1, t_i / max_dist)`` over cosine-weighted rays (Open3D ray casting).

    Parameters
    ----------
    scene : open3d.t.geometry.RaycastingScene
        The occluders, e.g. from :func:`depth_raycaster`.
    points, normals : (P, 3) float
        Surface points (metres) and unit normals.
    n_rays : int
        Rays per point: one golden-angle spiral of cosine-weighted directions
        in a tangent frame that is constant on planes (no Monte Carlo grain).
    max_dist : float
        Hits at ``t >= max_dist`` count as open sky.
    t_min : float
        Rays start ``t_min`` metres out, so occluders closer than that (the
        noise of a sensor's own surface) are ignored; a hit counts from the
        point.
    offset : float
        Ray origins are lifted along the normal by ``offset * z``.

    Returns
    -------
    ao : (P,) float64 in [0, 1]
    """
    import open3d as o3d

    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    i = np.arange(n_rays) + 0.5
    r, phi = np.sqrt(i / n_rays), i * np.pi * (3.0 - np.sqrt(5.0))
    local = np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(1.0 - r * r)], -1)
    ref = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(n, ref)
    t1 /= np.maximum(np.linalg.norm(t1, axis=1, keepdims=True), 1e-12)
    t2 = np.cross(n, t1)
    o = p + offset * np.abs(p[:, 2:3]) * n
    acc = np.zeros(len(p))
    for lx, ly, lz in local:
        d = lx * t1 + ly * t2 + lz * n
        rays = np.concatenate([o + t_min * d, d], axis=1).astype(np.float32)
        th = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy() + t_min
        acc += np.minimum(1.0, th / max_dist)
    return acc / n_rays


def fill_depth_holes(depth: np.ndarray, mask: np.ndarray | None, *, method: str = "nearest") -> np.ndarray:
    """Fill missing depth so that image-space operators see a complete map.

    Parameters
    ----------
    method : {"nearest", "inpaint"}
        ``nearest``: each hole pixel takes the depth of the nearest valid pixel
        (``scipy.ndimage.distance_transform_edt``), then hole pixels are
        smoothed by a normalised Gaussian so filled regions carry no seams.
        ``inpaint``: OpenCV's Telea inpainting (smoother, slower on big holes).

    Returns
    -------
    filled : (H, W) float32
        Valid pixels unchanged; every pixel finite and > 0 (unless no pixel is valid).
    """
    from scipy import ndimage

    d, m = _valid(depth, mask)
    if m.all():
        return d.copy()
    if not m.any():
        raise ValueError("fill_depth_holes: no valid depth pixel to fill from")
    if method == "inpaint":
        import cv2

        z = np.where(m, d, 0).astype(np.float32)
        out = cv2.inpaint(z, (~m).astype(np.uint8), 5, cv2.INPAINT_TELEA)
        return np.where(m, d, np.maximum(out, 1e-3)).astype(np.float32)
    if method != "nearest":
        raise ValueError(f"method must be 'nearest' or 'inpaint', got {method!r}")
    _, (iy, ix) = ndimage.distance_transform_edt(~m, return_indices=True)
    near = d[iy, ix]
    smooth = ndimage.gaussian_filter(near, 2.0)
    return np.where(m, d, smooth).astype(np.float32)


def fill_nearest(valid: np.ndarray, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    """Give every invalid pixel of each array the value of its nearest valid pixel.

    Parameters
    ----------
    valid : (H, W) bool
        Pixels to copy from; at least one must be True.
    *arrays : (H, W, ...) arrays
        Per-pixel arrays (depth, normals, ...), all filled from the same
        nearest valid pixel (one ``scipy.ndimage.distance_transform_edt``).

    Returns
    -------
    filled : tuple of arrays
        Copies, unchanged where ``valid``. Unlike :func:`fill_depth_holes`
        nothing is smoothed: a hole on a silhouette takes one side's values
        and does not bridge the two surfaces.
    """
    from scipy import ndimage

    v = np.asarray(valid, dtype=bool)
    if not v.any():
        raise ValueError("no valid pixel to fill from (mask is empty)")
    if v.all():
        return tuple(np.array(a, copy=True) for a in arrays)
    iy, ix = ndimage.distance_transform_edt(~v, return_distances=False, return_indices=True)
    return tuple(np.asarray(a)[iy, ix] for a in arrays)


def kinect_sigma(z: np.ndarray) -> np.ndarray:
    """Axial depth noise of a Kinect, ``sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2`` metres.

    Nguyen, Izadi & Lovell (2012), eq. for the axial noise at incidence angles
    below 60 degrees (z in metres). Used by the synthetic sensor and by the
    noise-adaptive fidelity of the depth refinement.
    """
    z = np.asarray(z, dtype=np.float64)
    return 0.0012 + 0.0019 * (z - 0.4) ** 2


class Geometry(NamedTuple):
    """Output of the geometry stage."""

    normals: np.ndarray  # (H, W, 3) float32, camera facing
    points: np.ndarray  # (H, W, 3) float32


def run(depth, mask, intrinsics: Intrinsics, config: NormalConfig = NormalConfig()) -> Geometry:
    """The geometry stage: back-projected points and Open3D normals."""
    return Geometry(estimate_normals(depth, mask, intrinsics, config), backproject(depth, intrinsics, mask))
