"""Segmentation of the point cloud into local scene blocks (for spatially varying lighting, §3.3).

The paper segments the image with Mask R-CNN (He et al. 2017) and fits one
set of order-2 SH coefficients per segment (Bao et al. 2022, §3.3,
"Spatially-varying relighting", after Maier et al. 2017). We segment the
*geometry* instead: it needs no model weights and follows the 3-D structure
that lighting varies over (a wall, the floor, a table, each object).

1. Dominant planes are peeled off the cloud by repeated Open3D RANSAC
   (``PointCloud.segment_plane``); a pixel joins a plane when it lies within
   ``plane_threshold`` of it and its normal is within ``plane_normal_deg``;
   each plane's pixels are split into connected image components.
2. The rest is grown into regions over the pixel grid, cut where normals
   turn by more than ``region_normal_deg`` (creases) or the depth jumps
   (``rest='region'``, the default); or clustered with Open3D DBSCAN
   (``cluster_dbscan``) on a voxel grid of the remaining points
   (``rest='dbscan'``; touching objects merge).
3. Segments smaller than ``min_segment_share`` of the valid pixels are
   dropped; every pixel without a segment (dropped, DBSCAN noise, no depth)
   takes the label of its nearest labelled pixel, so the label image covers
   the frame. A frame where nothing is found is one segment.

:func:`membership_weights` turns the hard labels into smooth weights in 3-D
(compact, ``(1 - (d / r)^2)^2`` of the distance to each segment), the blend
that keeps segment borders seamless.

References
----------
Bao, Z., Fu, G., Duan, L., Xiao, C., 2022. Interactive lighting editing system
for single indoor low-light scene images with corresponding depth maps.
Visual Informatics.
Maier, R., Kim, K., Cremers, D., Kautz, J., Niessner, M., 2017. Intrinsic3D.
ICCV.
Ester, M., Kriegel, H.-P., Sander, J., Xu, X., 1996. A density-based algorithm
for discovering clusters (DBSCAN). KDD.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .camera import Intrinsics

__all__ = [
    "SegmentConfig",
    "Segmentation",
    "segment_scene",
    "relabel",
    "load_labels",
    "membership_weights",
    "labels_to_rgb",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SegmentConfig:
    """Parameters of :func:`segment_scene` (geometry in place of the paper's Mask R-CNN, §3.3).

    Attributes
    ----------
    plane_threshold : float
        RANSAC inlier distance, metres (Kinect noise at 3 m is about 2 cm).
    plane_normal_deg : float
        A pixel joins a plane only if its normal is within this angle of the
        plane's (so a box edge touching the floor plane stays with the box).
    plane_flat_deg : float
        A plane's connected component is kept only if the median angle
        between its pixels' normals and the plane's is below this: a patch
        of a curved surface that touches the plane (a sphere's cap) fans out
        to ``plane_normal_deg`` and is left to the region growing.
    max_planes : int
        Planes peeled off at most.
    min_plane_share : float
        A RANSAC plane needs this share of the (sampled) points to count.
    ransac_iterations : int
        Iterations per plane (all run: ``probability=1``, which makes the
        seeded result independent of thread timing).
    rest : {'region', 'dbscan'}
        How the points off the planes are grouped: ``'region'`` grows
        regions over the pixel grid, cut at creases (normals more than
        ``region_normal_deg`` apart) and depth jumps (``region_max_jump``
        relative); ``'dbscan'`` clusters their positions with Open3D
        ``cluster_dbscan`` (objects that touch merge).
    region_normal_deg, region_max_jump : float
        The cuts of ``'region'``.
    max_extent_m : float or None
        Segments wider than this (metres, from their two principal spreads)
        are split into 3-D blocks of about this size by k-means of their
        points (OpenCV ``kmeans``), so a wall lit by a lamp at one end gets
        several local lightings; None keeps whole surfaces (the paper's
        object segments).
    cluster_eps : float
        DBSCAN neighbourhood, metres.
    cluster_min_points : int
        DBSCAN core-point count.
    voxel : float
        Voxel size of the clustering grid, metres.
    min_segment_share : float
        Segments below this share of the valid pixels are dropped (their
        pixels join the nearest segment).
    max_points : int
        Points sampled for RANSAC.
    """

    plane_threshold: float = 0.03
    plane_normal_deg: float = 30.0
    plane_flat_deg: float = 8.0
    max_planes: int = 10
    min_plane_share: float = 0.03
    ransac_iterations: int = 200
    cluster_eps: float = 0.06
    cluster_min_points: int = 8
    voxel: float = 0.03
    min_segment_share: float = 0.004
    max_points: int = 20000
    rest: str = "region"
    max_extent_m: float | None = 0.7
    region_normal_deg: float = 12.0
    region_max_jump: float = 0.03

    def __post_init__(self):
        for name in ("plane_threshold", "cluster_eps", "voxel"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number of metres, got {v!r}")
        if not 0 < self.plane_flat_deg <= self.plane_normal_deg:
            raise ValueError(f"plane_flat_deg must be in (0, plane_normal_deg], got {self.plane_flat_deg!r}")
        if not 0 < self.plane_normal_deg <= 90:
            raise ValueError(f"plane_normal_deg must be in (0, 90] degrees, got {self.plane_normal_deg!r}")
        for name in ("min_plane_share", "min_segment_share"):
            v = getattr(self, name)
            if not 0 <= v < 1:
                raise ValueError(f"{name} must be a share in [0, 1), got {v!r}")
        for name in ("max_planes", "ransac_iterations", "cluster_min_points", "max_points"):
            v = getattr(self, name)
            if int(v) != v or v < (0 if name == "max_planes" else 1):
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if self.max_extent_m is not None and not (math.isfinite(self.max_extent_m) and self.max_extent_m > 0):
            raise ValueError(f"max_extent_m must be a positive number of metres or None, got {self.max_extent_m!r}")
        if self.rest not in ("region", "dbscan"):
            raise ValueError(f"rest must be 'region' or 'dbscan', got {self.rest!r}")


class Segmentation(NamedTuple):
    """Result of :func:`segment_scene`.

    Attributes
    ----------
    labels : (H, W) int32
        Segment of every pixel, ``0 .. K-1``, largest first.
    kinds : tuple of str
        ``"plane"`` or ``"cluster"`` per segment.
    planes : (K, 4) float64
        ``(a, b, c, d)`` with ``a x + b y + c z + d = 0`` of plane segments
        (unit normal facing the camera), NaN for clusters.
    """

    labels: np.ndarray
    kinds: tuple
    planes: np.ndarray


def relabel(labels: np.ndarray, keep: np.ndarray | None = None) -> np.ndarray:
    """Consecutive labels ``0 .. K-1`` by decreasing size; pixels outside ``keep`` or < 0 take the nearest label.

    Parameters
    ----------
    labels : (H, W) int
        Negative values mean "no segment".
    keep : (H, W) bool, optional
        Pixels whose label counts (default: all); the others are filled.

    Returns
    -------
    labels : (H, W) int32
        Every pixel labelled (all 0 when no pixel has a label).
    """
    from .geometry import fill_nearest

    lab = np.asarray(labels).astype(np.int64)
    ok = lab >= 0 if keep is None else (lab >= 0) & np.asarray(keep, bool)
    if not ok.any():
        return np.zeros(lab.shape, np.int32)
    ids, inv, counts = np.unique(lab[ok], return_inverse=True, return_counts=True)
    rank = np.empty(ids.size, np.int64)
    rank[np.argsort(-counts, kind="stable")] = np.arange(ids.size)
    out = np.full(lab.shape, -1, np.int64)
    out[ok] = rank[inv.reshape(-1)]
    if not ok.all():
        out = fill_nearest(ok, out)[0]
    return out.astype(np.int32)


def load_labels(path, shape: tuple[int, int]) -> np.ndarray:
    """Read a user label map (an integer PNG such as NYU's labels) as consecutive labels.

    Value 0 means "unlabelled" (NYU's convention) when other values exist;
    those pixels take the nearest label. Returns (H, W) int32, ``0 .. K-1``.
    """
    import cv2

    p = Path(path)
    if not p.is_file():
        raise ValueError(f"label map not found: {p}")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"label map {p} could not be read (expected an integer PNG)")
    if img.ndim == 3:
        if not (np.array_equal(img[..., 0], img[..., 1]) and np.array_equal(img[..., 0], img[..., 2])):
            raise ValueError(f"label map {p} must be a single-channel integer image, got {img.shape[2]} channels")
        img = img[..., 0]
    if img.dtype.kind not in "ui":
        raise ValueError(f"label map {p} must hold integers, got {img.dtype}")
    if img.shape != tuple(shape):
        raise ValueError(f"label map {p} is {img.shape[1]}x{img.shape[0]}, the image {shape[1]}x{shape[0]}")
    lab = img.astype(np.int64)
    if (lab > 0).any():
        lab[lab == 0] = -1
    return relabel(lab)


def _points(depth, mask, intrinsics):
    from .geometry import backproject, fill_depth_holes

    return backproject(fill_depth_holes(depth, mask), intrinsics)


def _region_grow(region: np.ndarray, depth: np.ndarray, normals: np.ndarray, config: SegmentConfig) -> np.ndarray:
    """Connected components of ``region`` whose 4-neighbour links are cut at creases and depth jumps.

    Region growing on the pixel grid of the cloud: a link joins two pixels
    whose normals are within ``region_normal_deg`` and whose depths differ by
    less than ``region_max_jump`` relative; OpenCV labels the components.
    By hand because Open3D has no region growing on normals; the link test
    is two comparisons per pixel.
    """
    import cv2

    cos_t = np.float32(math.cos(math.radians(config.region_normal_deg)))
    keep = region.copy()
    # a pixel whose right or lower neighbour is across a crease or a jump becomes a border pixel
    for dy, dx in ((0, 1), (1, 0)):
        a = (slice(0, depth.shape[0] - dy), slice(0, depth.shape[1] - dx))
        b = (slice(dy, None), slice(dx, None))
        cut = (np.sum(normals[a] * normals[b], axis=-1) < cos_t) | (
            np.abs(depth[a] - depth[b]) > config.region_max_jump * np.maximum(depth[a], depth[b]))
        keep[a] &= ~cut
    _, comp = cv2.connectedComponents(keep.astype(np.uint8), connectivity=4)
    return comp


def _split_large(labels, kinds, planes, pts, max_extent, min_px):
    """Split segments wider than ``max_extent`` metres into 3-D blocks (k-means of their points, OpenCV)."""
    import cv2

    out = labels.copy()
    kinds, planes = list(kinds), list(planes)
    rng = np.random.default_rng(0)
    for seg in range(len(kinds)):
        sel = labels == seg
        p = pts[sel].astype(np.float32)
        if p.shape[0] < 2 * min_px:
            continue
        # side lengths of the segment's extent from its two largest principal spreads (a uniform rectangle
        # of side a has variance a^2 / 12)
        ev = np.sort(np.linalg.eigvalsh(np.cov(p.T)))[::-1]
        sides = np.sqrt(12.0 * np.maximum(ev[:2], 0.0))
        k = int(np.prod(np.maximum(1, np.ceil(sides / max_extent))))
        k = min(k, 16, p.shape[0] // min_px)
        if k < 2:
            continue
        sub = p[rng.choice(p.shape[0], min(p.shape[0], 5000), replace=False)]
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-4)
        cv2.setRNGSeed(0)
        _, _, centres = cv2.kmeans(sub, k, None, crit, 2, cv2.KMEANS_PP_CENTERS)
        part = np.argmin(((p[:, None, :] - centres[None]) ** 2).sum(-1), axis=1)
        idx = np.flatnonzero(sel.reshape(-1))
        flat = out.reshape(-1)
        for j in range(1, k):
            flat[idx[part == j]] = len(kinds)
            kinds.append(kinds[seg])
            planes.append(planes[seg])
    return out, kinds, planes


def segment_scene(
    depth: np.ndarray,
    mask: np.ndarray,
    normals: np.ndarray,
    intrinsics: Intrinsics,
    config: SegmentConfig = SegmentConfig(),  # noqa: B008 - frozen, immutable default
) -> Segmentation:
    """Segment an RGB-D frame into planes and clusters of its point cloud (Open3D RANSAC + DBSCAN).

    Parameters
    ----------
    depth : (H, W) float
        Metres, 0 where missing (the refined depth).
    mask : (H, W) bool
    normals : (H, W, 3) float
        Unit normals facing the camera, zero where invalid.
    intrinsics : Intrinsics
    config : SegmentConfig

    Returns
    -------
    Segmentation
        Labels cover every pixel (see the module docstring).
    """
    import cv2
    import open3d as o3d
    from scipy.spatial import cKDTree

    z = np.asarray(depth, dtype=np.float32)
    if z.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {z.shape}")
    m = np.asarray(mask, dtype=bool)
    n = np.asarray(normals, dtype=np.float32)
    if m.shape != z.shape or n.shape != z.shape + (3,):
        raise ValueError(f"mask must be {z.shape} and normals {z.shape + (3,)}, got {m.shape} and {n.shape}")
    valid = m & np.isfinite(z) & (z > 0) & (np.linalg.norm(n, axis=-1) > 0.5)
    h, w = z.shape
    if not valid.any():
        raise ValueError("depth has no valid pixel with a normal: nothing to segment")
    pts = _points(np.where(valid, z, 0), valid, intrinsics)
    n_valid = int(valid.sum())
    min_px = max(1, int(round(config.min_segment_share * n_valid)))
    labels = np.full((h, w), -1, np.int64)
    kinds: list[str] = []
    planes: list[np.ndarray] = []
    rng = np.random.default_rng(0)
    o3d.utility.random.seed(0)
    flat_valid = np.flatnonzero(valid)
    sub = rng.choice(flat_valid, min(flat_valid.size, config.max_points), replace=False)
    remaining = sub
    cos_max = math.cos(math.radians(config.plane_normal_deg))
    cos_flat = math.cos(math.radians(config.plane_flat_deg))
    pts_f = pts.reshape(-1, 3)
    for _ in range(int(config.max_planes)):
        if remaining.size < max(3, config.min_plane_share * sub.size):
            break
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts_f[remaining].astype(np.float64)))
        coef, inl = cloud.segment_plane(config.plane_threshold, 3, int(config.ransac_iterations), probability=1.0)
        if len(inl) < config.min_plane_share * sub.size:
            break
        a = np.asarray(coef, dtype=np.float64).reshape(4)
        nrm = a[:3] / max(np.linalg.norm(a[:3]), 1e-12)
        d = a[3] / max(np.linalg.norm(a[:3]), 1e-12)
        if d < 0:  # the camera (origin) on the positive side: the normal faces it
            nrm, d = -nrm, -d
        on = valid & (labels < 0) & (np.abs(pts @ nrm + d) < config.plane_threshold) & (n @ nrm > cos_max)
        n_cc, cc, stats, _ = cv2.connectedComponentsWithStats(on.astype(np.uint8), connectivity=8)
        # only components of min_px pixels or more are looked at (noisy depth gives thousands of specks)
        for c in np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] >= min_px) + 1:
            comp = cc == c
            # a flat patch of a curved surface (the cap of a sphere within the inlier distance of a tangent
            # plane) has normals fanning out to the acceptance angle; a real plane's agree up to noise
            if np.median(n[comp] @ nrm) > cos_flat:
                labels[comp] = len(kinds)
                kinds.append("plane")
                planes.append(np.r_[nrm, d])
        drop = np.zeros(remaining.size, bool)
        drop[np.asarray(inl, dtype=np.int64)] = True
        drop |= labels.reshape(-1)[remaining] >= 0
        remaining = remaining[~drop]
    rest = valid & (labels < 0)
    if rest.sum() >= min_px and config.rest == "region":
        comp = _region_grow(rest, z, n, config)
        sizes = np.bincount(comp.ravel())
        for c in np.flatnonzero(sizes[1:] >= min_px) + 1:
            sel = comp == c
            labels[sel] = len(kinds)
            kinds.append("region")
            planes.append(np.full(4, np.nan))
    elif rest.sum() >= min_px:
        rp = pts[rest].astype(np.float64)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rp))
        vox = cloud.voxel_down_sample(config.voxel)
        vp = np.asarray(vox.points)
        if len(vp) >= config.cluster_min_points:
            cl = np.asarray(vox.cluster_dbscan(config.cluster_eps, int(config.cluster_min_points)))
            dist, j = cKDTree(vp).query(rp, k=1, distance_upper_bound=2 * config.cluster_eps, workers=-1)
            lab = np.full(rp.shape[0], -1, np.int64)
            near = np.isfinite(dist)
            lab[near] = cl[j[near]]
            full = np.full((h, w), -1, np.int64)
            full[rest] = lab
            sizes = np.bincount(full[full >= 0].ravel(), minlength=int(cl.max()) + 1 if cl.size else 0)
            for c in np.flatnonzero(sizes >= min_px):
                comp = full == c
                labels[comp] = len(kinds)
                kinds.append("cluster")
                planes.append(np.full(4, np.nan))
    if config.max_extent_m is not None:
        labels, kinds, planes = _split_large(labels, kinds, planes, pts, config.max_extent_m, min_px)
    # drop what is still too small (a plane component cannot be, a cluster was checked) and renumber
    out = relabel(labels, keep=valid)
    if not kinds:
        return Segmentation(out, ("cluster",), np.full((1, 4), np.nan))
    # relabel orders by size over the valid pixels: carry kinds and planes along
    old = labels.reshape(-1)
    new = out.reshape(-1)
    sel = old >= 0
    pairs = np.unique(np.stack([new[sel], old[sel]], 1), axis=0)
    k_out = int(out.max()) + 1
    kinds_o = ["cluster"] * k_out
    planes_o = np.full((k_out, 4), np.nan)
    for nw, od in pairs:
        kinds_o[nw] = kinds[od]
        planes_o[nw] = planes[od]
    log.debug("segments: %d (%d planes)", k_out, sum(k == "plane" for k in kinds_o))
    return Segmentation(out, tuple(kinds_o), planes_o)


def membership_weights(labels: np.ndarray, points: np.ndarray, radius_m: float, *, fx: float | None = None):
    """Smooth membership of every pixel in every segment, in 3-D (the seamless blend of local lighting).

    Parameters
    ----------
    labels : (H, W) int
        ``0 .. K-1`` at every pixel (:func:`segment_scene`, :func:`relabel`).
    points : (H, W, 3) float
        Camera-frame points of the (hole-filled) depth, metres.
    radius_m : float
        Blend radius, metres: a pixel feels a segment within this 3-D
        distance of it.
    fx : float, optional
        Focal length in pixels; bounds the image-space search (default: the
        whole image).

    Returns
    -------
    weights : scipy.sparse.csr_matrix, (H W, K) float32
        Rows sum to 1. ``w_k(p) ~ (1 - (d_k(p) / r)^2)^2`` for ``d_k < r``,
        ``d_k(p)`` the 3-D distance from ``p`` to the pixel of segment ``k``
        nearest to it in the image (0 inside the segment, large across a
        depth jump), so a pixel's own segment has weight 1 before the
        normalisation, and the weights are continuous across borders.
    """
    from scipy import ndimage, sparse

    lab = np.asarray(labels)
    p = np.asarray(points, dtype=np.float32)
    if lab.ndim != 2 or p.shape != lab.shape + (3,):
        raise ValueError(f"labels must be (H, W) and points (H, W, 3), got {lab.shape} and {p.shape}")
    if not (math.isfinite(radius_m) and radius_m > 0):
        raise ValueError(f"radius_m must be a positive number of metres, got {radius_m!r}")
    if lab.min() < 0:
        raise ValueError("labels must be >= 0 at every pixel (use relabel)")
    h, w = lab.shape
    k = int(lab.max()) + 1
    z = p[..., 2]
    zmin = float(np.min(z[z > 0])) if np.any(z > 0) else 1.0
    rows, cols, vals = [], [], []
    flat_idx = np.arange(h * w).reshape(h, w)
    r2 = np.float32(radius_m * radius_m)
    for s in range(k):
        seg = lab == s
        ys, xs = np.nonzero(seg)
        if ys.size == 0:
            continue
        # image-space reach of the radius: a pixel within r of the segment is at depth > (its nearest depth) - r,
        # so r fx / that bounds its pixel distance (a bound per segment: one near segment no longer makes
        # every segment's search span the image, as one bound from the frame's nearest depth did)
        zs = z[seg]
        zs = float(zs[zs > 0].min()) if np.any(zs > 0) else zmin
        pad = max(h, w) if fx is None else int(math.ceil(radius_m * fx / max(zs - radius_m, zmin, 0.2))) + 1
        y0, y1 = max(0, ys.min() - pad), min(h, ys.max() + pad + 1)
        x0, x1 = max(0, xs.min() - pad), min(w, xs.max() + pad + 1)
        crop = seg[y0:y1, x0:x1]
        iy, ix = ndimage.distance_transform_edt(~crop, return_distances=False, return_indices=True)
        pc = p[y0:y1, x0:x1]
        near = pc[iy, ix]
        d2 = np.sum((pc - near) ** 2, axis=-1)
        sel = d2 < r2
        wv = (1.0 - d2[sel] / r2) ** 2
        rows.append(flat_idx[y0:y1, x0:x1][sel])
        cols.append(np.full(wv.size, s, np.int32))
        vals.append(wv.astype(np.float32))
    mat = sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(h * w, k),
                            dtype=np.float32)
    tot = np.asarray(mat.sum(axis=1)).reshape(-1)
    return sparse.diags((1.0 / np.maximum(tot, 1e-12)).astype(np.float32)) @ mat


def labels_to_rgb(labels: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 display colours of a label image (a fixed golden-ratio palette)."""
    lab = np.asarray(labels).astype(np.int64)
    k = int(lab.max()) + 1 if lab.size else 1
    hue = (np.arange(max(k, 1)) * 0.618034) % 1.0
    sat = 0.55 + 0.35 * ((np.arange(max(k, 1)) * 7) % 3) / 2
    val = 0.95 - 0.3 * ((np.arange(max(k, 1)) * 5) % 4) / 3
    i = np.floor(hue * 6).astype(int) % 6
    f = hue * 6 - np.floor(hue * 6)
    pp, q, t = val * (1 - sat), val * (1 - f * sat), val * (1 - (1 - f) * sat)
    rgb = np.select([i[:, None] == j for j in range(6)],
                    [np.stack(c, 1) for c in ((val, t, pp), (q, val, pp), (pp, val, t), (pp, q, val), (t, pp, val),
                                              (val, pp, q))])
    return rgb[np.clip(lab, 0, k - 1)].astype(np.float32)
