"""Synthetic indoor RGB-D scenes with ground truth, rendered by Open3D ray casting.

The test bed of every quantitative claim of the pipeline: a dim 8-bit capture
and Kinect-like depth as a user would load them, plus the true depth, normals,
albedo, shading, lighting and ground-truth relit images.

Image model (the convention of Bao et al. 2022, shading = irradiance)::

    S(p)   = E_env(n(p)) * AO(p) + P * max(0, n.l) / d^2 * V_light(p)
    E_env  = sum_lm A_l L_lm Y_lm(n)                     (sh.radiance_to_irradiance)
    I(p)   = exposure * rho(p) * S(p)                    (linear, before the sensor)

``rho`` is the albedo (it absorbs the 1/pi of the Lambertian BRDF), ``AO`` an
ambient obscurance from 32 cosine-weighted rays, the second term a point light
with cast shadows. The capture adds shot and read noise, encodes sRGB and
quantises to 8 bits; the depth follows the Kinect axial noise model of Nguyen
et al. (2012) with correlated noise, millimetre steps and holes.

References
----------
Bao, Z. et al., 2022. Geometry-aware relighting of low-light indoor RGB-D
images. Visual Informatics.
Nguyen, C. V., Izadi, S., Lovell, D., 2012. Modeling Kinect sensor noise for
improved 3D reconstruction and tracking. 3DIMPVT, pp. 524-530.
Ramamoorthi, R., Hanrahan, P., 2001. An efficient representation for
irradiance environment maps. SIGGRAPH.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from geo_relight import sh
from geo_relight.camera import PRESET_SIZE, PRESETS, Intrinsics
from geo_relight.geometry import kinect_sigma
from geo_relight.io import linear_to_srgb, srgb_to_linear

__all__ = [
    "Primitive",
    "Light",
    "SyntheticScene",
    "ROOM_FAMILIES",
    "EDIT_TYPES",
    "kinect_sigma",
    "make_room_scene",
    "make_room_views",
    "room_view_poses",
    "look_at",
    "make_plane",
    "make_sphere",
    "make_step",
    "build_raycasting_scene",
    "mean_radiance",
    "render_relit",
    "save_scene",
]

log = logging.getLogger(__name__)

EDIT_TYPES = ("add_light", "exposure", "gamma", "add_point_light")
LUMA = np.array([0.2126, 0.7152, 0.0722])
Y00 = 0.5 / math.sqrt(math.pi)
_EPS = 4e-3  # ray origin offset along the normal, metres (sphere facets are < 1 mm off the true surface)


@dataclass(frozen=True, eq=False)
class Primitive:
    """One triangle mesh of a scene, in the camera frame.

    ``kind`` is ``"quad"``, ``"box"``, ``"sphere"`` or ``"cylinder"``; spheres
    and cylinders get analytic normals from ``center``, ``axis``, ``radius``.
    ``furniture`` is False for the room shell (which never occludes an added
    light in :func:`render_relit`).
    """

    name: str
    kind: str
    vertices: np.ndarray  # (V, 3) float32, metres, camera frame
    triangles: np.ndarray  # (T, 3) uint32
    furniture: bool
    center: np.ndarray  # (3,) metres, camera frame
    axis: np.ndarray  # (3,) unit, camera frame (cylinder axis)
    radius: float = 0.0


@dataclass(frozen=True, eq=False)
class Light:
    """One light of a synthetic scene, in the camera frame.

    ``kind`` is ``"point"`` (irradiance ``intensity max(0, n.(l - p)) /
    |l - p|^3``, with ``position`` in metres) or ``"directional"`` (a sun:
    ``intensity max(0, n.d)``, ``direction`` the unit vector from the scene
    toward the light). ``color`` is linear RGB with Rec. 709 luma 1, so
    ``intensity`` is the gray (luma) irradiance scale. Both cast hard shadows
    against every mesh of the scene.
    """

    kind: str
    intensity: float
    color: np.ndarray  # (3,) linear RGB, luma 1
    position: np.ndarray | None = None  # (3,) metres, camera frame (point)
    direction: np.ndarray | None = None  # (3,) unit, camera frame, toward the light (directional)


@dataclass(frozen=True, eq=False)
class SyntheticScene:
    """A rendered scene: the capture a user loads and its ground truth.

    Attributes
    ----------
    rgb : (H, W, 3) float32
        Linear RGB decoded from ``rgb8``.
    rgb8 : (H, W, 3) uint8
        The dim sRGB capture.
    depth : (H, W) float32
        Noisy Kinect-like depth, metres along z, 0 = hole.
    mask : (H, W) bool
        ``depth > 0``.
    intrinsics : Intrinsics
    depth_clean : (H, W) float32
        True z in metres; every pixel hits geometry.
    normals : (H, W, 3) float32
        True unit normals facing the camera (OpenCV frame).
    albedo : (H, W, 3) float32
        Linear reflectance ``rho``.
    shading : (H, W) float32
        True gray irradiance ``E_env(n) AO + lights`` (with coloured lights:
        the Rec. 709 luma of ``shading_rgb``).
    sh_radiance : (9,) float64
        Environment radiance ``L_lm`` (order 2, camera frame).
    exposure : float
        ``rgb_clean = exposure * albedo * shading``.
    seed : int
    ao : (H, W) float32
        Ambient obscurance in [0, 1] multiplying ``E_env``.
    light_visibility : (H, W) float32
        1 where the key light (``lights[0]``) is visible, 0 in its cast
        shadow (1 everywhere without lights).
    light_position : (3,) float64
        Position of the first point light, metres, camera frame (zeros if
        the scene has none, e.g. the ``"sun"`` family).
    light_intensity : float
        Its intensity ``P`` (shading units times m^2; 0 = none).
    geometry_ids : (H, W) int32
        Index into ``primitives`` of the surface seen at each pixel.
    primitives : tuple of Primitive
        The meshes; :func:`build_raycasting_scene` rebuilds the ray caster.
    cam_to_world : (4, 4) float64
        Camera pose in the scene's world frame (y down, floor at y = 0).
    shot_noise, read_noise : float
        Sensor noise ``var = shot_noise * x + read_noise**2`` (linear units).
    shading_rgb : (H, W, 3) float32
        True irradiance per channel, ``E_env(n) AO + sum_i c_i T_i(p) V_i(p)``
        (``c_i`` the light colours). ``rgb_clean = exposure * albedo *
        shading_rgb``; equal to ``shading`` in every channel when all lights are
        white. None is accepted at construction and means exactly that.
    lights : tuple of Light
        The scene's lights, the key light (the one that contributes most
        irradiance over the image) first.
    key_shadow : (H, W) bool
        True cast shadow of the key light: pixels facing it (``n . l > 0``)
        from which it is blocked. The lit pixels facing it are
        ``key_lit``.
    family : str
        The ``make_room_scene`` family (``"point"`` for the other builders).
    """

    rgb: np.ndarray
    rgb8: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    intrinsics: Intrinsics
    depth_clean: np.ndarray
    normals: np.ndarray
    albedo: np.ndarray
    shading: np.ndarray
    sh_radiance: np.ndarray
    exposure: float
    seed: int
    ao: np.ndarray
    light_visibility: np.ndarray
    light_position: np.ndarray
    light_intensity: float
    geometry_ids: np.ndarray
    primitives: tuple
    cam_to_world: np.ndarray
    shot_noise: float
    read_noise: float
    shading_rgb: np.ndarray | None = None
    lights: tuple = ()
    key_shadow: np.ndarray | None = None
    key_lit: np.ndarray | None = None
    family: str = "point"

    def __post_init__(self):
        if self.shading_rgb is None:  # white light: the gray shading in every channel
            object.__setattr__(self, "shading_rgb", _readonly(np.repeat(self.shading[..., None], 3, axis=2)))
        for name in ("key_shadow", "key_lit"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, _readonly(np.zeros(self.shading.shape, bool)))

    @property
    def rgb_clean(self) -> np.ndarray:
        """(H, W, 3) float32 ``exposure * albedo * shading_rgb``, before noise and quantisation."""
        return (self.exposure * self.albedo * self.shading_rgb).astype(np.float32)

    @property
    def points(self) -> np.ndarray:
        """(H, W, 3) float32 true surface points in the camera frame, metres."""
        return (_pixel_rays(self.intrinsics) * self.depth_clean[..., None]).astype(np.float32)

    @cached_property
    def mean_radiance(self) -> float:
        """``m = L_00 Y_00`` of the SH fitted to the true shading (see :func:`mean_radiance`)."""
        return mean_radiance(self)

    @property
    def furniture_mask(self) -> np.ndarray:
        """(H, W) bool: pixels that see furniture (not the room shell)."""
        is_furn = np.array([p.furniture for p in self.primitives])
        return is_furn[self.geometry_ids]


# --- geometry -----------------------------------------------------------------------------------


def _primesense(width: int, height: int) -> Intrinsics:
    for name, v in (("width", width), ("height", height)):
        if int(v) != v or v < 8:
            raise ValueError(f"{name} must be an integer >= 8, got {v!r}")
    intr = Intrinsics.from_values(*PRESETS["primesense"], *PRESET_SIZE)
    return intr.scaled(int(width), int(height))


def _pixel_rays(intr: Intrinsics) -> np.ndarray:
    """(H, W, 3) ray directions with z = 1 through the pixel centres."""
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    return np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones(u.shape)], -1)


def _rot_x(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def _primitive(name, kind, mesh, pose, *, furniture, center=(0, 0, 0), axis=(0, 1, 0), radius=0.0):
    """Primitive from a legacy Open3D mesh (or (V, T) arrays) in world coordinates.

    ``pose`` is the 4x4 camera-to-world matrix; geometry is stored in the camera frame.
    """
    if isinstance(mesh, tuple):
        v, t = mesh
    else:
        v, t = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    r, c = pose[:3, :3], pose[:3, 3]
    to_cam = lambda p: (np.asarray(p, float) - c) @ r  # noqa: E731 - p_c = R^T (p_w - C)
    return Primitive(
        name, kind, to_cam(v).astype(np.float32), np.asarray(t, dtype=np.uint32), furniture,
        to_cam(center), np.asarray(axis, float) @ r, float(radius),
    )


def _quad(corner, e1, e2):
    """Vertices and triangles of the parallelogram ``corner + [0,1] e1 + [0,1] e2``."""
    c, e1, e2 = (np.asarray(a, float) for a in (corner, e1, e2))
    return np.array([c, c + e1, c + e1 + e2, c + e2]), np.array([[0, 1, 2], [0, 2, 3]])


def build_raycasting_scene(scene_or_primitives, *, furniture_only: bool = False):
    """An ``open3d.t.geometry.RaycastingScene`` of a scene's meshes.

    Geometry ids equal the index in ``primitives`` only when ``furniture_only`` is False.
    """
    import open3d as o3d

    prims = getattr(scene_or_primitives, "primitives", scene_or_primitives)
    rc = o3d.t.geometry.RaycastingScene()
    for p in prims:
        if p.furniture or not furniture_only:
            rc.add_triangles(o3d.core.Tensor(p.vertices), o3d.core.Tensor(p.triangles))
    return rc


def _cast(rc, origins, dirs):
    rays = np.concatenate([origins, dirs], -1).astype(np.float32).reshape(-1, 6)
    return rc.cast_rays(rays)


def _surface(prims, intr):
    """Primary rays: depth (z), geometry ids and camera-facing analytic normals."""
    rc = build_raycasting_scene(prims)
    d = _pixel_rays(intr)
    hit = _cast(rc, np.zeros_like(d), d)
    shape = d.shape[:2]
    t = hit["t_hit"].numpy().reshape(shape)
    if not np.all(np.isfinite(t)):
        raise RuntimeError(f"{int((~np.isfinite(t)).sum())} pixels miss the scene geometry")
    gid = hit["geometry_ids"].numpy().reshape(shape).astype(np.int32)
    n = hit["primitive_normals"].numpy().reshape(shape + (3,)).astype(np.float64)
    p = d * t[..., None]
    for i, pr in enumerate(prims):
        sel = gid == i
        if pr.kind == "sphere":
            n[sel] = p[sel] - pr.center
        elif pr.kind == "cylinder":
            side = sel & (np.abs(n @ pr.axis) < 0.5)
            q = p[side] - pr.center
            n[side] = q - (q @ pr.axis)[:, None] * pr.axis
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    n *= -np.sign(np.sum(n * p, -1, keepdims=True) + 1e-12)  # face the camera: n . p < 0
    return rc, t.astype(np.float32), gid, n, p


def _tangent_frame(n):
    ref = np.where(np.abs(n[..., :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    t1 = np.cross(n, ref)
    t1 /= np.linalg.norm(t1, axis=-1, keepdims=True)
    return t1, np.cross(n, t1)


def _ambient_occlusion(rc, p, n, *, n_rays=32, max_dist=0.6, chunk=8):
    """Ambient obscurance ``mean_i min(1, t_i / max_dist)`` over cosine-weighted rays.

    The same spiral of directions is used at every pixel, in a tangent frame
    that is constant on planes, so AO is smooth (no Monte Carlo grain).
    """
    i = np.arange(n_rays) + 0.5
    r, phi = np.sqrt(i / n_rays), i * math.pi * (3.0 - math.sqrt(5.0))
    local = np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(1.0 - r * r)], -1)
    t1, t2 = _tangent_frame(n)
    o = p + _EPS * n
    acc = np.zeros(n.shape[:-1])
    for k in range(0, n_rays, chunk):
        ls = local[k : k + chunk]
        dirs = ls[:, 0, None, None, None] * t1 + ls[:, 1, None, None, None] * t2 + ls[:, 2, None, None, None] * n
        th = _cast(rc, np.broadcast_to(o, dirs.shape), dirs)["t_hit"].numpy().reshape(dirs.shape[:-1])
        acc += np.minimum(1.0, th / max_dist).sum(0)
    return (acc / n_rays).astype(np.float32)


def _point_light(rc, p, n, pos, power):
    """``P max(0, n.l) / d^2`` and the shadow-ray visibility of a point light."""
    to_l = pos - p
    d2 = np.sum(to_l * to_l, -1)
    cos = np.maximum(0.0, np.sum(n * to_l, -1) / np.sqrt(d2))
    o = p + _EPS * n
    rays = np.concatenate([o, pos - o], -1).astype(np.float32).reshape(-1, 6)
    vis = ~rc.test_occlusions(rays, tnear=0.0, tfar=1.0 - 1e-4).numpy().reshape(d2.shape)
    return (power * cos / d2 * vis).astype(np.float32), vis.astype(np.float32)


# --- lighting, materials, sensor ----------------------------------------------------------------


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r, phi = np.sqrt(1.0 - z * z), i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)


def _environment_sh(rng, cam_to_world_rot) -> np.ndarray:
    """Order-2 radiance SH (camera frame) of sky light from above plus a window lobe.

    ``L(w) = a + b max(0, w.up)^2 + c max(0, w.win)^2`` in the world frame
    (y down), projected by quadrature; ``a`` is raised until the band-limited
    radiance is positive everywhere.
    """
    up = np.array([0.0, -1.0, 0.0])
    az = rng.uniform(0, 2 * math.pi)
    win = np.array([math.cos(az), -rng.uniform(0.2, 0.6), math.sin(az)])
    win /= np.linalg.norm(win)
    a, b, c = rng.uniform(0.06, 0.1), rng.uniform(0.25, 0.4), rng.uniform(0.15, 0.35)
    w_cam = _fibonacci_sphere(4096)
    w_world = w_cam @ cam_to_world_rot.T  # rows: R_cw w_c
    f = b * np.maximum(0, w_world @ up) ** 2 + c * np.maximum(0, w_world @ win) ** 2
    basis = sh.sh_basis(w_cam, 2)
    coeffs = basis.T @ f * (4 * math.pi / len(w_cam))
    low = (basis @ coeffs).min()
    coeffs[0] += (a + max(0.0, -low)) / Y00
    return coeffs


def _texture(mat, uvw, n_world):
    """Albedo of points with world positions ``uvw`` for a material dict."""
    base = np.broadcast_to(np.asarray(mat["color"], float), uvw.shape).copy()
    kind = mat.get("texture")
    if kind is None:
        return base
    ax = np.argmax(np.abs(n_world), -1)  # triplanar: drop the dominant normal axis
    keep = np.array([[1, 2], [0, 2], [0, 1]])[ax]
    uv = np.take_along_axis(uvw, keep, 1) / mat["scale"]
    if kind == "checker":
        odd = (np.floor(uv[:, 0] + 1e-6) + np.floor(uv[:, 1] + 1e-6)) % 2 == 1
        base[odd] = mat["color2"]
    elif kind == "stripes":
        odd = np.floor(uvw[:, mat.get("axis", 0)] / mat["scale"] + 1e-6) % 2 == 1
        base[odd] = mat["color2"]
    elif kind == "noise":
        from scipy.ndimage import map_coordinates

        g = mat["grid"]
        val = map_coordinates(g, [uv[:, 0] % g.shape[0], uv[:, 1] % g.shape[1]], order=3, mode="grid-wrap")
        base *= np.clip(0.65 + 0.7 * val, 0.3, 1.5)[:, None]
    else:
        raise ValueError(f"unknown texture {kind!r}")
    return base


def _albedo(materials, gid, p_cam, n_cam, pose):
    r, c = pose[:3, :3], pose[:3, 3]
    pw, nw = p_cam @ r.T + c, n_cam @ r.T
    out = np.zeros(p_cam.shape)
    for i, mat in enumerate(materials):
        sel = gid == i
        if sel.any():
            out[sel] = _texture(mat, pw[sel], nw[sel])
    return np.clip(out, 0.02, 0.95).astype(np.float32)


def _capture(clean, rng, noise, shot, read):
    """Sensor: Gaussian approximation of Poisson shot noise plus read noise, sRGB, 8 bits."""
    x = clean.astype(np.float64)
    if noise:
        x = x + np.sqrt(shot * np.maximum(x, 0.0) + read**2) * rng.standard_normal(x.shape)
    rgb8 = np.round(linear_to_srgb(x) * 255.0).astype(np.uint8)
    return rgb8, srgb_to_linear(rgb8.astype(np.float32) / 255.0)


def _kinect_depth(z, n, rays, rng, *, noise, holes, jump=0.05, grazing=0.12, max_range=8.0):
    """Kinect-like depth: correlated axial noise, millimetre steps, holes.

    Noise: unit-variance Gaussian-blurred white noise times :func:`kinect_sigma`
    (Nguyen et al. 2012). Holes: pixels next to a relative depth jump above
    ``jump`` (dilated), grazing views (``|n.v| < grazing``), out of range,
    and a few random dropout blobs.
    """
    import cv2

    h, w = z.shape
    out = z.astype(np.float64)
    if noise:
        s = max(0.7, 1.5 * w / 640)
        e = cv2.GaussianBlur(rng.standard_normal((h, w)), (0, 0), s, borderType=cv2.BORDER_REFLECT)
        out = np.round((out + kinect_sigma(z) * e / e.std()) * 1000.0) / 1000.0
    if holes:
        zp = np.pad(z, 1, mode="edge")
        rel = np.max([np.abs(zp[1 + dy : h + 1 + dy, 1 + dx : w + 1 + dx] - z)
                      for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0))], 0) / z
        k = 2 * max(1, round(w / 320)) + 1
        bad = cv2.dilate((rel > jump).astype(np.uint8), np.ones((k, k), np.uint8)) > 0
        view = -np.sum(n * rays / np.linalg.norm(rays, axis=-1, keepdims=True), -1)
        bad |= (view < grazing) | (z < 0.4) | (z > max_range)
        drop = np.zeros((h, w), np.uint8)
        for _ in range(max(3, h * w // 4000)):
            cx, cy, r = int(rng.integers(w)), int(rng.integers(h)), int(rng.integers(1, 4)) * max(1, w // 320)
            cv2.circle(drop, (cx, cy), r, 1, -1)
        out[bad | (drop > 0)] = 0.0
    return out.astype(np.float32)


def _readonly(a):
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


# --- scenes -------------------------------------------------------------------------------------

SHOT_NOISE = 1e-3  # variance per unit linear signal (~1000 photo-electrons at full scale)
READ_NOISE = 2e-3  # standard deviation, linear units


def _directional_light(rc, p, n, direction, power):
    """``P max(0, n.d)`` and the shadow-ray visibility of a distant light along ``direction``."""
    d = np.asarray(direction, float)
    cos = np.maximum(0.0, n @ d)
    o = p + _EPS * n
    rays = np.concatenate([o, np.broadcast_to(d, o.shape)], -1).astype(np.float32).reshape(-1, 6)
    vis = ~rc.test_occlusions(rays, tnear=0.0, tfar=np.inf).numpy().reshape(cos.shape)
    return (power * cos * vis).astype(np.float32), vis.astype(np.float32), cos > 0


def _render(prims, materials, intr, pose, rng, *, seed, dim, noise, holes, light_position=None,
            light_intensity=0.0, lights=None, family="point", exposure=None, noise_rng=None):
    """Shade, expose and capture a list of primitives (shared by all scene builders).

    Without ``lights``: one white point light (``light_position``,
    ``light_intensity``; none if the intensity is 0), the scenes as they were
    before the families (bit-identical). With ``lights`` (a list of
    :class:`Light`): every light adds ``color T V`` to the RGB shading; the key
    light is put first. ``exposure`` fixes the exposure (the target draw is
    still made, so the generator advances alike); ``noise_rng`` draws the
    sensor and depth noise instead of ``rng`` (other views of one room).
    """
    holes = noise if holes is None else bool(holes)
    rc, depth, gid, n, p = _surface(prims, intr)
    env = _environment_sh(rng, pose[:3, :3])
    e_env = np.maximum(sh.eval_sh(sh.radiance_to_irradiance(env), n), 0.0)
    ao = _ambient_occlusion(rc, p, n)
    shading_rgb = None
    if lights is None:
        pos = np.asarray(light_position if light_position is not None else (0.0, 0.0, 0.0), float)
        if light_intensity > 0:
            point, vis = _point_light(rc, p, n, pos, float(light_intensity))
            facing = np.sum(n * (pos - p), -1) > 0
            lights = (Light("point", float(light_intensity), np.ones(3), position=pos),)
        else:
            point, vis = np.zeros(depth.shape, np.float32), np.ones(depth.shape, np.float32)
            facing = np.zeros(depth.shape, bool)
            lights = ()
        shading = (e_env * ao + point).astype(np.float32)
        intensity = float(light_intensity)
    else:
        terms = []
        for lt in lights:
            if lt.kind == "point":
                t, v = _point_light(rc, p, n, np.asarray(lt.position, float), float(lt.intensity))
                f = np.sum(n * (np.asarray(lt.position, float) - p), -1) > 0
            elif lt.kind == "directional":
                t, v, f = _directional_light(rc, p, n, lt.direction, float(lt.intensity))
            else:
                raise ValueError(f"unknown light kind {lt.kind!r}")
            terms.append((t, v, f))
        order = sorted(range(len(lights)), key=lambda i: -float(terms[i][0].mean()))  # key light first
        lights, terms = tuple(lights[i] for i in order), [terms[i] for i in order]
        rgb = np.repeat((e_env * ao)[..., None], 3, axis=2).astype(np.float64)
        for lt, (t, _, _) in zip(lights, terms, strict=True):
            rgb += t[..., None].astype(np.float64) * np.asarray(lt.color, float)
        shading_rgb = rgb.astype(np.float32)
        shading = (rgb @ LUMA).astype(np.float32)
        _, vis, facing = terms[0] if terms else (None, np.ones(depth.shape, np.float32), np.zeros(depth.shape, bool))
        first_point = next((lt for lt in lights if lt.kind == "point"), None)
        pos = np.asarray(first_point.position if first_point is not None else (0.0, 0.0, 0.0), float)
        intensity = float(first_point.intensity) if first_point is not None else 0.0
    albedo = _albedo(materials, gid, p, n, pose)
    target = rng.uniform(0.05, 0.1) if dim else rng.uniform(0.18, 0.25)  # mean linear luma
    s3 = shading[..., None] if shading_rgb is None else shading_rgb
    exposure = float(target / np.mean((albedo * s3) @ LUMA)) if exposure is None else float(exposure)
    nrng = rng if noise_rng is None else noise_rng
    rgb8, rgb = _capture(exposure * albedo * s3, nrng, noise, SHOT_NOISE, READ_NOISE)
    z = _kinect_depth(depth, n, _pixel_rays(intr), nrng, noise=noise, holes=holes)
    ro = _readonly
    return SyntheticScene(
        rgb=ro(rgb), rgb8=ro(rgb8), depth=ro(z), mask=ro(z > 0), intrinsics=intr, depth_clean=ro(depth),
        normals=ro(n.astype(np.float32)), albedo=ro(albedo), shading=ro(shading), sh_radiance=ro(env),
        exposure=exposure, seed=int(seed), ao=ro(ao), light_visibility=ro(vis), light_position=ro(pos),
        light_intensity=intensity, geometry_ids=ro(gid), primitives=tuple(prims),
        cam_to_world=ro(pose), shot_noise=SHOT_NOISE, read_noise=READ_NOISE,
        shading_rgb=None if shading_rgb is None else ro(shading_rgb), lights=tuple(lights),
        key_shadow=ro(facing & (vis < 0.5)), key_lit=ro(facing & (vis >= 0.5)), family=family,
    )


def _color(rng, sat=(0.3, 0.8), val=(0.3, 0.85)):
    import colorsys

    return np.array(colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(*sat), rng.uniform(*val)))


def _material(rng, color, textured, kinds=("checker", "stripes", "noise", None, None)):
    """A material dict; the draws do not depend on ``textured`` (same scene either way)."""
    kind, u = kinds[rng.integers(len(kinds))], rng.uniform()
    mat = {"color": color, "texture": kind if textured else None, "color2": color * rng.uniform(0.35, 0.6),
           "grid": rng.random((24, 24)), "axis": int(rng.integers(3))}
    mat["scale"] = 0.04 + 0.06 * u if kind == "noise" else 0.08 + 0.17 * u  # metres per cell / stripe
    return mat


#: Lighting families of :func:`make_room_scene`.
ROOM_FAMILIES = ("point", "sun", "two_lights", "lamp_wall")


def _unit_luma(color) -> np.ndarray:
    c = np.asarray(color, float)
    return c / float(c @ LUMA)


def _window_wall(x0, x1, hy, wa, wb, yb, yt):
    """The near wall (z = 0) as four quads around a window ``x in [wa, wb]``, height ``[yb, yt]`` metres."""
    parts = [
        _quad((x0, -hy, 0), (wa - x0, 0, 0), (0, hy, 0)),  # left of the window
        _quad((wb, -hy, 0), (x1 - wb, 0, 0), (0, hy, 0)),  # right of it
        _quad((wa, -yb, 0), (wb - wa, 0, 0), (0, yb, 0)),  # below (sill to floor)
        _quad((wa, -hy, 0), (wb - wa, 0, 0), (0, hy - yt, 0)),  # above (lintel to ceiling)
    ]
    verts = np.concatenate([v for v, _ in parts])
    tris = np.concatenate([t + 4 * i for i, (_, t) in enumerate(parts)])
    return verts, tris


def make_room_scene(
    seed: int = 0, width: int = 320, height: int = 240, *, family: str = "point", dim: bool = True,
    textured: bool = True, noise: bool = True, holes: bool | None = None,
) -> SyntheticScene:
    """A random room with furniture, seen from inside, slightly tilted down.

    Parameters
    ----------
    seed : int
        Everything (room size, pose, furniture, materials, lights, noise) is
        drawn from ``np.random.default_rng(seed)``; the family's own draws
        (window, extra lights) from ``np.random.default_rng([seed, i])``
        with ``i`` the family's index in :data:`ROOM_FAMILIES`, so every
        family of a seed has the same room, furniture and camera.
    width, height : int
        Image size in pixels; intrinsics are primesense scaled to it.
    family : {"point", "sun", "two_lights", "lamp_wall"}
        How the room is lit, beside the SH sky ambient (times AO):

        * ``"point"``: one white point light below the ceiling (the rooms
          every benchmark was tuned on; bit-identical to before the families).
        * ``"sun"``: no lamp; the near wall (behind the camera) has a window,
          and a sun (directional light, warm white, hard shadows) shines
          through it onto the floor, the furniture and the far wall.
        * ``"two_lights"``: the point light, warm, plus a second point light
          of a cool colour elsewhere below the ceiling (RGB shading).
        * ``"lamp_wall"``: one warm point light 0.2-0.4 m in front of the
          far wall, 0.8-1.6 m above the floor (strong falloff on that wall).
    dim : bool
        Expose for a mean linear luma in [0.05, 0.1] (else [0.18, 0.25]).
    textured : bool
        Checker / stripe / noise albedo on some surfaces (else piecewise constant).
    noise : bool
        Sensor noise in ``rgb`` and Kinect noise in ``depth`` (else only the
        8-bit quantisation, and ``depth == depth_clean``).
    holes : bool, optional
        Depth holes at discontinuities, grazing angles and random dropouts;
        defaults to ``noise``.

    Notes
    -----
    The room is a box shell 4-6 m wide, 5-7 m deep, 2.5-3 m high (world
    frame y down, floor y = 0); 4-7 boxes, spheres and cylinders stand on the
    floor (a sphere may rest on a box) at 1.3-4.5 m, each placed on a floor
    point seen by the camera. A point light hangs below the ceiling.
    Every light casts hard shadows; ``lights``, ``key_shadow`` and
    ``shading_rgb`` of the scene record them.
    """
    prims, mats, intr, pose, rng, light_kw = _room(seed, width, height, family, textured)
    return _render(prims, mats, intr, pose, rng, seed=seed, dim=dim, noise=noise, holes=holes, **light_kw)


def _room(seed: int, width: int, height: int, family: str, textured: bool):
    """The room of :func:`make_room_scene` before rendering.

    Returns ``(primitives, materials, intrinsics, pose, rng, light_kw)``: the
    meshes in the camera frame of ``pose`` (camera to world), the materials
    (world-anchored textures), the generator in the state ``_render`` starts
    from, and ``_render``'s light arguments (camera frame).
    """
    import open3d as o3d

    if family not in ROOM_FAMILIES:
        raise ValueError(f"family must be one of {ROOM_FAMILIES}, got {family!r}")
    intr = _primesense(width, height)
    rng = np.random.default_rng(seed)
    rng_f = np.random.default_rng([int(seed), ROOM_FAMILIES.index(family)])
    wx, dz, hy = rng.uniform(4.0, 6.0), rng.uniform(5.0, 7.0), rng.uniform(2.5, 3.0)
    cam = np.array([rng.uniform(-0.25, 0.25) * wx, -rng.uniform(1.2, 1.6), rng.uniform(0.3, 0.6)])
    rot = _rot_y(-np.sign(cam[0]) * rng.uniform(0, 12)) @ _rot_x(-rng.uniform(12, 25))
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rot, cam
    x0, x1 = -wx / 2, wx / 2
    shell = {
        "floor": _quad((x0, 0, 0), (wx, 0, 0), (0, 0, dz)),
        "ceiling": _quad((x0, -hy, 0), (wx, 0, 0), (0, 0, dz)),
        "wall_far": _quad((x0, -hy, dz), (wx, 0, 0), (0, hy, 0)),
        "wall_near": _quad((x0, -hy, 0), (wx, 0, 0), (0, hy, 0)),
        "wall_left": _quad((x0, -hy, 0), (0, 0, dz), (0, hy, 0)),
        "wall_right": _quad((x1, -hy, 0), (0, 0, dz), (0, hy, 0)),
    }
    if family == "sun":  # a window in the near wall, behind the camera (the camera never sees through it)
        wa = rng_f.uniform(x0 + 0.3, x0 + 0.35 * wx)
        wb = rng_f.uniform(x1 - 0.35 * wx, x1 - 0.3)
        yb, yt = rng_f.uniform(0.5, 0.8), hy - rng_f.uniform(0.2, 0.4)
        shell["wall_near"] = _window_wall(x0, x1, hy, wa, wb, yb, yt)
    prims = [_primitive(k, "quad", v, pose, furniture=False) for k, v in shell.items()]
    wall = rng.uniform(0.55, 0.8) * rng.uniform(0.92, 1.08, 3)
    floor = _color(rng, (0.3, 0.6), (0.3, 0.6))
    mats = [
        _material(rng, floor, textured, ("checker",)),
        {"color": np.full(3, 0.85), "texture": None},
        _material(rng, wall, textured, ("stripes",)) | {"axis": 0, "color2": wall * 0.7},
        {"color": wall, "texture": None},
        _material(rng, wall * rng.uniform(0.85, 1.0, 3), textured, ("noise",)),
        {"color": wall, "texture": None},
    ]
    k_inv = np.linalg.inv(intr.K)
    placed, boxes, top, v_near = [], [], 0.0, 0.95
    n_obj = int(rng.integers(4, 8))
    for _ in range(300):
        if len(placed) == n_obj:
            break
        kind = ("box", "box", "sphere", "cylinder")[rng.integers(4)] if placed else "sphere"
        if kind == "sphere" and boxes and rng.random() < 0.4:  # a ball resting on a box
            bx, bz, bs, bh = boxes[rng.integers(len(boxes))]
            r = rng.uniform(0.1, min(0.25, bs / 2))
            c = np.array([bx, -bh - r, bz])
            if any(abs(c[1] - q[3]) < 1e-9 for q in placed):
                continue
            prims.append(_primitive(f"sphere{len(placed)}", "sphere",
                                    o3d.geometry.TriangleMesh.create_sphere(r, 40).translate(c), pose,
                                    furniture=True, center=c, radius=r))
            mats.append(_material(rng, _color(rng), textured, ("stripes", None)) | {"axis": 1})
            placed.append((bx, bz, 0.0, c[1]))
            top = max(top, bh + 2 * r)
            continue
        # the first object, a sphere, stands nearest (lowest in the image) so nothing hides it and
        # the SH fit of the shading sees a full hemisphere of normals (well conditioned)
        v = rng.uniform(0.7, 0.95) if not placed else rng.uniform(0.45, v_near)
        ray = rot @ k_inv @ np.array([rng.uniform(0.15 if placed else 0.3, 0.85 if placed else 0.7) * width,
                                      v * height, 1.0])
        if ray[1] <= 1e-3:
            continue
        q = cam + (-cam[1] / ray[1]) * ray
        if not 1.3 <= math.hypot(q[0] - cam[0], q[2] - cam[2]) <= 4.5:
            continue
        if kind == "box":
            sx, sy, sz = rng.uniform(0.3, 1.2), rng.uniform(0.3, 1.1), rng.uniform(0.3, 0.9)
            fr = 0.5 * math.hypot(sx, sz)
        elif kind == "sphere":
            sy = 2 * (fr := rng.uniform(0.15, 0.4))
        else:
            fr, sy = rng.uniform(0.12, 0.3), rng.uniform(0.4, 1.2)
        if q[0] - fr < x0 + 0.05 or q[0] + fr > x1 - 0.05 or q[2] - fr < 0.05 or q[2] + fr > dz - 0.05:
            continue
        if any(math.hypot(q[0] - a, q[2] - b) < fr + f + 0.1 for a, b, f, _ in placed if f > 0):
            continue
        c = np.array([q[0], -sy / 2, q[2]])
        name = f"{kind}{len(placed)}"
        if kind == "box":
            m = o3d.geometry.TriangleMesh.create_box(sx, sy, sz)
            v = (np.asarray(m.vertices) - (sx / 2, sy, sz / 2)) @ _rot_y(rng.uniform(-40, 40)).T + (q[0], 0, q[2])
            prims.append(_primitive(name, "box", (v, np.asarray(m.triangles)), pose, furniture=True, center=c))
            boxes.append((q[0], q[2], min(sx, sz), sy))
        elif kind == "sphere":
            m = o3d.geometry.TriangleMesh.create_sphere(fr, 40).translate(c)
            prims.append(_primitive(name, "sphere", m, pose, furniture=True, center=c, radius=fr))
        else:
            m = o3d.geometry.TriangleMesh.create_cylinder(fr, sy, 48)
            v = np.asarray(m.vertices) @ _rot_x(90).T + c  # axis z -> y
            prims.append(_primitive(name, "cylinder", (v, np.asarray(m.triangles)), pose, furniture=True,
                                    center=c, axis=(0, 1, 0), radius=fr))
        mats.append(_material(rng, _color(rng), textured) | ({} if kind == "box" else {"axis": 1}))
        v_near = v if not placed else v_near
        placed.append((q[0], q[2], fr, -sy))
        top = max(top, sy)
    # keep only furniture the camera sees (>= 0.2 % of the pixels)
    _, _, gid, _, _ = _surface(prims, intr)
    counts = np.bincount(gid.ravel(), minlength=len(prims))
    keep = [i for i, p in enumerate(prims) if not p.furniture or counts[i] >= 0.002 * gid.size]
    prims, mats = [prims[i] for i in keep], [mats[i] for i in keep]
    light_w = np.array([rng.uniform(x0 + 0.5, x1 - 0.5),
                        -min(hy - 0.25, max(top + 0.4, hy - rng.uniform(0.3, 0.8))),
                        rng.uniform(cam[2] + 1.0, dz - 0.5)])
    log.debug("room %.1fx%.1fx%.1f m, %d objects, family %s", wx, dz, hy, len(prims) - 6, family)
    light_c, power = (light_w - cam) @ rot, rng.uniform(1.0, 2.5)
    if family == "point":
        return prims, mats, intr, pose, rng, {"light_position": light_c, "light_intensity": power}
    if family == "sun":
        # aim through the window at a floor point 1.6-3.2 m in front of the camera
        target = np.array([cam[0] + rng_f.uniform(-0.6, 0.6), 0.0, cam[2] + rng_f.uniform(1.6, 3.2)])
        through = np.array([rng_f.uniform(wa + 0.3, wb - 0.3), -rng_f.uniform(yb + 0.3, yt - 0.3), 0.0])
        d_w = (through - target) / np.linalg.norm(through - target)
        lights = [Light("directional", float(rng_f.uniform(2.0, 3.5)), _unit_luma((1.0, 0.93, 0.82)),
                        direction=d_w @ rot)]
    elif family == "two_lights":
        side = -1.0 if light_w[0] > 0 else 1.0  # the second light on the other half of the room
        second = np.array([side * rng_f.uniform(0.3, wx / 2 - 0.5), light_w[1], rng_f.uniform(cam[2] + 1.0, dz - 0.5)])
        lights = [Light("point", float(power), _unit_luma((1.0, 0.78, 0.55)), position=light_c),
                  Light("point", float(rng_f.uniform(0.8, 2.0)), _unit_luma((0.55, 0.75, 1.0)),
                        position=(second - cam) @ rot)]
    else:  # lamp_wall
        lamp = np.array([rng_f.uniform(x0 + 0.6, x1 - 0.6), -rng_f.uniform(0.8, 1.6), dz - rng_f.uniform(0.2, 0.4)])
        lights = [Light("point", float(rng_f.uniform(0.6, 1.2)), _unit_luma((1.0, 0.75, 0.5)),
                        position=(lamp - cam) @ rot)]
    return prims, mats, intr, pose, rng, {"lights": lights, "family": family}


def _moved_primitive(p: Primitive, r: np.ndarray, t: np.ndarray) -> Primitive:
    """A primitive in another camera frame, ``x' = r x + t``."""
    return Primitive(p.name, p.kind, (p.vertices.astype(np.float64) @ r.T + t).astype(np.float32), p.triangles,
                     p.furniture, np.asarray(p.center, float) @ r.T + t, np.asarray(p.axis, float) @ r.T, p.radius)


def _moved_lights(light_kw: dict, r: np.ndarray, t: np.ndarray) -> dict:
    kw = dict(light_kw)
    if "light_position" in kw:
        kw["light_position"] = np.asarray(kw["light_position"], float) @ r.T + t
    if "lights" in kw:
        kw["lights"] = [Light(lt.kind, lt.intensity, lt.color,
                              position=None if lt.position is None else np.asarray(lt.position, float) @ r.T + t,
                              direction=None if lt.direction is None else np.asarray(lt.direction, float) @ r.T)
                        for lt in kw["lights"]]
    return kw


def look_at(position, target) -> np.ndarray:
    """(4, 4) camera-to-world pose of a camera at ``position`` looking at ``target`` (world y down, no roll).

    The camera's x axis is horizontal (perpendicular to the world's y), its y
    axis points down as far as the view direction allows: the OpenCV frame
    (x right, y down, z forward) of a level, upright camera.
    """
    c, g = np.asarray(position, float).reshape(3), np.asarray(target, float).reshape(3)
    z = g - c
    if not np.linalg.norm(z) > 1e-9:
        raise ValueError(f"target must differ from position, got {g.tolist()} and {c.tolist()}")
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    if not np.linalg.norm(x) > 1e-9:
        raise ValueError("the view direction must not be vertical (world y)")
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    pose[:3, 3] = c
    return pose


def room_view_poses(pose0, n_views: int = 3, *, baseline: float = 0.4, distance: float = 2.5) -> list[np.ndarray]:
    """Camera poses around ``pose0``: itself, then cameras moved sideways that look at the same point.

    Parameters
    ----------
    pose0 : (4, 4) float
        The first camera (camera to world).
    n_views : int
        1, 2 or 3 (or more): ``pose0``, then ``-baseline``, ``+baseline``,
        ``-2 baseline``, ... metres along its x axis (level, same height).
    baseline : float
        Metres between neighbouring cameras.
    distance : float
        Every camera looks at the point ``distance`` metres along ``pose0``'s
        optical axis (:func:`look_at`).
    """
    if int(n_views) != n_views or n_views < 1:
        raise ValueError(f"n_views must be an integer >= 1, got {n_views!r}")
    p0 = np.asarray(pose0, dtype=np.float64)
    c0, x0, z0 = p0[:3, 3], p0[:3, 0], p0[:3, 2]
    side = np.array([x0[0], 0.0, x0[2]]) / max(np.hypot(x0[0], x0[2]), 1e-12)
    target = c0 + float(distance) * z0
    poses = [p0.copy()]
    for i in range(1, int(n_views)):
        k = (i + 1) // 2 * (-1 if i % 2 else 1)
        poses.append(look_at(c0 + k * float(baseline) * side, target))
    return poses


def make_room_views(
    seed: int = 0, width: int = 320, height: int = 240, *, poses=None, n_views: int = 3, baseline: float = 0.4,
    family: str = "point", dim: bool = True, textured: bool = True, noise: bool = True, holes: bool | None = None,
) -> tuple[SyntheticScene, ...]:
    """The room of :func:`make_room_scene` seen by several cameras with known poses.

    Parameters
    ----------
    seed, width, height, family, dim, textured, noise, holes
        As :func:`make_room_scene`; the first view *is* ``make_room_scene``
        of the same arguments (bit-identical).
    poses : sequence of (4, 4) float, optional
        Camera-to-world poses of the other views (world y down, floor at y
        = 0; the first is always the room's own camera and is not in this
        list). Default :func:`room_view_poses` of ``n_views`` and ``baseline``.
    n_views, baseline
        Views and the sideways step between cameras, metres (when ``poses``
        is not given).

    Returns
    -------
    views : tuple of SyntheticScene
        One room: the same meshes, materials, lights and world environment
        (each view's ``sh_radiance``, lights and primitives in its own camera
        frame; ``cam_to_world`` its pose). The exposure is the first view's
        (locked, as in a scan); each view has its own sensor and depth noise
        (``default_rng([seed, 1000 + i])``). A world point has the same
        ``rgb_clean`` in every view that sees it (Lambertian).
    """
    prims0, mats, intr, pose0, rng, light_kw = _room(seed, width, height, family, textured)
    state = rng.bit_generator.state  # every view draws the same environment from here
    first = _render(prims0, mats, intr, pose0, rng, seed=seed, dim=dim, noise=noise, holes=holes, **light_kw)
    others = room_view_poses(pose0, n_views, baseline=baseline)[1:] if poses is None else list(poses)
    views = [first]
    for i, pose in enumerate(others, start=1):
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise ValueError(f"poses[{i - 1}] must be a finite (4, 4) camera-to-world matrix, got {pose.shape}")
        rel = np.linalg.inv(pose) @ pose0  # camera 0 -> camera i
        r, t = rel[:3, :3], rel[:3, 3]
        rng_i = np.random.default_rng()
        rng_i.bit_generator.state = state
        views.append(_render([_moved_primitive(p, r, t) for p in prims0], mats, intr, pose, rng_i, seed=seed,
                             dim=dim, noise=noise, holes=holes, exposure=first.exposure,
                             noise_rng=np.random.default_rng([int(seed), 1000 + i]), **_moved_lights(light_kw, r, t)))
    return tuple(views)


def _tiny(prims, mats, width, height, seed, **kw) -> SyntheticScene:
    intr = _primesense(width, height)
    rng = np.random.default_rng(seed)
    return _render(prims, mats, intr, np.eye(4), rng, seed=seed, **kw)


def _plane_material(checker, checker_size):
    base = np.array([0.6, 0.5, 0.4])
    if not checker:
        return {"color": base, "texture": None}
    return {"color": base, "texture": "checker", "color2": np.array([0.2, 0.25, 0.3]), "scale": checker_size}


def _wall(z, name="wall"):
    return _primitive(name, "quad", _quad((-50, -50, z), (100, 0, 0), (0, 100, 0)), np.eye(4), furniture=False)


def make_plane(
    distance: float = 1.5, *, width: int = 128, height: int = 96, checker: bool = False,
    checker_size: float = 0.1, seed: int = 0, dim: bool = True, noise: bool = True, holes: bool | None = None,
    light_position=None, light_intensity: float = 0.0,
) -> SyntheticScene:
    """A fronto-parallel plane ``z = distance`` (normal (0, 0, -1)) filling the image.

    ``checker`` gives a checkerboard albedo of cells ``checker_size`` metres
    wide, aligned with x = 0 and y = 0. Lighting is the seed's SH environment
    (AO = 1: nothing occludes), plus an optional point light.
    """
    if not distance > 0:
        raise ValueError(f"distance must be > 0 metres, got {distance}")
    return _tiny([_wall(distance, "plane")], [_plane_material(checker, checker_size)], width, height, seed,
                 dim=dim, noise=noise, holes=holes, light_position=light_position,
                 light_intensity=light_intensity)


def make_sphere(
    radius: float = 0.3, distance: float = 1.2, *, background: float = 0.6, width: int = 128, height: int = 96,
    checker: bool = False, checker_size: float = 0.1, seed: int = 0, dim: bool = True, noise: bool = True,
    holes: bool | None = None, light_position=None, light_intensity: float = 0.0,
) -> SyntheticScene:
    """A sphere centred at (0, 0, ``distance``) before a wall ``background`` metres behind it.

    The sphere is furniture (it occludes added lights), the wall is the shell;
    sphere normals are ``(p - c) / radius``.
    """
    import open3d as o3d

    if not 0 < radius < distance - 0.4:
        raise ValueError(f"radius must be in (0, distance - 0.4) metres, got {radius} (distance {distance})")
    c = np.array([0.0, 0.0, distance])
    ball = _primitive("sphere", "sphere", o3d.geometry.TriangleMesh.create_sphere(radius, 96).translate(c),
                      np.eye(4), furniture=True, center=c, radius=radius)
    mats = [_plane_material(checker, checker_size), {"color": np.array([0.5, 0.55, 0.6]), "texture": None}]
    return _tiny([_wall(distance + radius + background), ball], mats, width, height, seed,
                 dim=dim, noise=noise, holes=holes, light_position=light_position,
                 light_intensity=light_intensity)


def make_step(
    near: float = 1.2, far: float = 1.8, *, width: int = 128, height: int = 96, checker: bool = False,
    checker_size: float = 0.1, seed: int = 0, dim: bool = True, noise: bool = True, holes: bool | None = None,
    light_position=None, light_intensity: float = 0.0,
) -> SyntheticScene:
    """A depth step: a box face at ``z = near`` on the left half (x < 0), a wall at ``far`` right.

    Both faces are fronto-parallel (normal (0, 0, -1)); the box is furniture.
    """
    import open3d as o3d

    if not 0.4 <= near < far:
        raise ValueError(f"need 0.4 <= near < far metres, got near={near}, far={far}")
    m = o3d.geometry.TriangleMesh.create_box(50.0, 100.0, far - near).translate((-50.0, -50.0, near))
    box = _primitive("box", "box", m, np.eye(4), furniture=True, center=(-25.0, 0.0, (near + far) / 2))
    mats = [_plane_material(checker, checker_size), {"color": np.array([0.45, 0.6, 0.5]), "texture": None}]
    return _tiny([_wall(far), box], mats, width, height, seed, dim=dim, noise=noise, holes=holes,
                 light_position=light_position, light_intensity=light_intensity)


# --- ground-truth relighting --------------------------------------------------------------------


def mean_radiance(scene: SyntheticScene) -> float:
    """``m = L_00 Y_00``: mean radiance of the order-2 SH fitted to the true shading.

    ``E = sh.fit_sh(shading, normals, mask, robust=True)``, ``L = E / A_l``.
    Where that constant is not positive (the fit over one view's hemisphere
    of normals can move all the light into the ``z`` band), ``E_bar / pi``
    with ``E_bar`` the mean of ``E`` over the mask: the rule of
    :func:`geo_relight.render.compile_edits`, so the ground truth gives an
    edit the meaning the pipeline gives it.
    """
    from geo_relight.render import add_light_unit

    e = sh.fit_sh(scene.shading, scene.normals, scene.mask, order=2, robust=True)
    e_bar = float(np.mean(sh.eval_sh(e, scene.normals)[scene.mask]))
    return add_light_unit(sh.irradiance_to_radiance(e), e_bar)[0]


def _cap_samples(direction, radius_deg, n_samples):
    """Stratified directions over the cap of half-angle ``r + 1`` deg and their weights.

    Rings are uniform in cos(theta) separately inside ``r - 1`` and across the
    soft edge ``w(theta) = clip((r + 1 - theta) / 2, 0, 1)`` (theta in degrees),
    so the 2-degree edge is resolved for any radius. A ring's weight is
    ``2 pi int w(theta) sin(theta) dtheta`` over the ring (exact, w is linear
    there) divided by its azimuth count.
    """
    n_p = 16 if n_samples >= 64 else 8
    n_t = max(2, n_samples // n_p)
    n_edge = max(1, n_t // 3) if radius_deg > 1 else n_t
    inner = np.linspace(0.0, radius_deg - 1.0, n_t - n_edge + 1) if radius_deg > 1 else np.zeros(1)
    edge = np.linspace(inner[-1], min(radius_deg + 1.0, 180.0), n_edge + 1)[1:]
    th = np.radians(np.concatenate([inner, edge]))  # ring boundaries, increasing
    te, width = math.radians(radius_deg + 1.0), math.radians(2.0)
    f_edge = ((th - te) * np.cos(th) - np.sin(th)) / width  # antiderivative of w(theta) sin(theta)
    w_ring = np.where(np.arange(len(th) - 1) < len(inner) - 1, np.cos(th[:-1]) - np.cos(th[1:]), np.diff(f_edge))
    w_ring = 2 * math.pi * w_ring / n_p
    ct = 0.5 * (np.cos(th[:-1]) + np.cos(th[1:]))
    st = np.sqrt(1.0 - ct * ct)
    phi = 2 * math.pi * (np.arange(n_p)[None] + 0.5 + 0.5 * (np.arange(len(ct))[:, None] % 2)) / n_p
    d = direction / np.linalg.norm(direction)
    t1, t2 = (a[0] for a in _tangent_frame(d[None]))
    dirs = (st[:, None, None] * (np.cos(phi)[..., None] * t1 + np.sin(phi)[..., None] * t2)
            + ct[:, None, None] * d)
    return dirs.reshape(-1, 3), np.repeat(w_ring, n_p)


def _vector(op, key, default=None):
    if key not in op and default is None:
        raise ValueError(f"missing key {key!r}")
    v = np.asarray(op.get(key, default), dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{key!r} must be 3 finite numbers, got {op.get(key)!r}")
    return v


def _number(op, key, *, lo=None, positive=False):
    if key not in op:
        raise ValueError(f"missing key {key!r}")
    try:
        v = float(op[key])
    except (TypeError, ValueError):
        raise ValueError(f"{key!r} must be a number, got {op[key]!r}") from None
    if not math.isfinite(v) or (positive and v <= 0) or (lo is not None and v < lo):
        bound = "> 0" if positive else f">= {lo}"
        raise ValueError(f"{key!r} must be finite and {bound}, got {v}")
    return v


def _added_irradiance(scene, op, cache, n_samples):
    """``dE(p) = k m color sum_i w_i max(0, n.w_i) V(p, w_i)``, V against the furniture only."""
    d = _vector(op, "direction")
    if np.linalg.norm(d) < 1e-12:
        raise ValueError("'direction' must be a non-zero vector (camera frame, toward the light)")
    r = _number(op, "radius_deg", lo=0.0)
    if r > 179.0:
        raise ValueError(f"'radius_deg' must be <= 179, got {r}")
    k = _number(op, "intensity", lo=0.0)
    color = _vector(op, "color", (1.0, 1.0, 1.0))
    if np.any(color < 0):
        raise ValueError(f"'color' must be non-negative, got {color.tolist()}")
    if k == 0 or not color.any():
        return np.zeros(scene.shading.shape + (3,))
    if "rc" not in cache:
        cache["rc"] = build_raycasting_scene(scene, furniture_only=True)
    n = scene.normals.reshape(-1, 3)
    o = scene.points.reshape(-1, 3) + np.float32(_EPS) * n
    dirs, weights = _cap_samples(d, r, n_samples)
    dirs, weights = dirs[weights > 0].astype(np.float32), weights[weights > 0]
    acc = np.zeros(n.shape[0])
    cos = np.maximum(n.astype(np.float64) @ dirs.T.astype(np.float64), 0.0)  # (P, n_dirs)
    rays = np.empty((n.shape[0], 8, 6), np.float32)
    rays[..., :3] = o[:, None]
    for j in range(0, len(dirs), 8):
        om = dirs[j : j + 8]
        rays[:, : len(om), 3:] = om
        vis = ~cache["rc"].test_occlusions(rays[:, : len(om)]).numpy()
        acc += (cos[:, j : j + 8] * vis) @ weights[j : j + 8]
    return (k * scene.mean_radiance) * acc.reshape(scene.shading.shape)[..., None] * color


def _added_point_irradiance(scene, op, cache, n_disk):
    """``dE(p) = k E_bar color max(0, n.(c - p)) / |c - p|^3 V(p)``, V soft over the light's disk, all meshes."""
    from geo_relight.visibility import disk_samples

    c = _vector(op, "position")
    k = _number(op, "intensity", lo=0.0)
    color = _vector(op, "color", (1.0, 1.0, 1.0))
    if np.any(color < 0):
        raise ValueError(f"'color' must be non-negative, got {color.tolist()}")
    radius = _number(op, "radius_m", lo=0.0) if "radius_m" in op else 0.05
    if k == 0 or not color.any():
        return np.zeros(scene.shading.shape + (3,))
    if "rc_all" not in cache:
        cache["rc_all"] = build_raycasting_scene(scene)  # the light is inside the room: every mesh occludes it
    e_bar = float(np.mean(scene.shading[scene.mask])) if scene.mask.any() else float(np.mean(scene.shading))
    p = scene.points.reshape(-1, 3).astype(np.float64)
    n = scene.normals.reshape(-1, 3).astype(np.float64)
    to = c[None] - p
    d2 = np.maximum(np.sum(to * to, axis=1), 1e-12)
    g = np.maximum(np.sum(n * to, axis=1), 0.0) / (d2 * np.sqrt(d2))
    lit = np.flatnonzero(g > 0)
    vis = np.zeros(p.shape[0])
    if lit.size:
        o = (p[lit] + _EPS * n[lit]).astype(np.float32)
        axis = (c[None] - o) / np.linalg.norm(c[None] - o, axis=1, keepdims=True)
        t1, t2 = _tangent_frame(axis)
        disk = disk_samples(int(n_disk)) * radius if radius > 0 else np.zeros((1, 2))
        acc = np.zeros(lit.size)
        for j in range(0, len(disk), 8):
            dk = disk[j : j + 8]
            targets = c[None, None] + dk[None, :, :1] * t1[:, None] + dk[None, :, 1:] * t2[:, None]
            rays = np.empty((lit.size, len(dk), 6), np.float32)
            rays[..., :3] = o[:, None]
            rays[..., 3:] = targets - o[:, None]
            acc += (~cache["rc_all"].test_occlusions(rays, tnear=0.0, tfar=1.0 - 1e-4).numpy()).sum(axis=1)
        vis[lit] = acc / len(disk)
    return (k * e_bar) * (g * vis).reshape(scene.shading.shape)[..., None] * color


def render_relit(scene: SyntheticScene, edits: list[dict], *, n_samples: int = 128) -> np.ndarray:
    """Ground-truth relit image of a synthetic scene after lighting edits.

    Parameters
    ----------
    scene : SyntheticScene
    edits : list of dict
        Applied in order to the current RGB shading ``S`` (initially ``scene.shading_rgb``):

        * ``{"type": "add_light", "direction": [x, y, z], "radius_deg": r, "intensity": k,
          "color": [r, g, b]}`` adds ``dE(p) = int_cap k m color w(w) max(0, n.w) V(p, w) dw``,
          a distant cap light of angular radius ``r`` around ``direction`` (camera frame,
          scene to light) with its edge softened linearly over 2 degrees; ``m`` is
          :func:`mean_radiance`; ``V`` is ray-traced against the furniture only.
        * ``{"type": "add_point_light", "position": [x, y, z], "intensity": k, "color": [r, g, b],
          "radius_m": r_m}`` adds ``dE(p) = k E_bar color max(0, n.(c - p)) / |c - p|^3 V(p)``, a
          spherical light of centre ``c`` (metres, camera frame): ``E_bar`` is the mean true
          (gray) irradiance over ``scene.mask``, so a surface 1 m away facing the light receives
          ``k E_bar``; ``V`` is the fraction of ``n_samples // 2`` points of the light's disk
          (radius ``r_m``, default 0.05 m, facing ``p``) that ``p`` sees, ray-traced against every
          mesh of the scene (the light is inside the room).
        * ``{"type": "exposure", "gain": g}``: ``S <- g S``.
        * ``{"type": "gamma", "gamma": g}``: ``S <- S_ref (S / S_ref)^g``, ``S_ref`` the
          99th percentile of the true shading over ``scene.mask``.
    n_samples : int
        Cap directions of the stratified quadrature (rings in cos(theta) times azimuths).

    Returns
    -------
    relit : (H, W, 3) float32
        ``exposure * albedo * S``, linear, noise-free, in the units of ``scene.rgb``.

    Raises
    ------
    ValueError
        Naming the edit index, for an unknown type or a bad parameter.

    Examples
    --------
    >>> scene = make_plane(1.5, noise=False)
    >>> relit = render_relit(scene, [{"type": "exposure", "gain": 2.0}])
    >>> bool(np.allclose(relit, 2.0 * scene.rgb_clean))
    True
    >>> lit = render_relit(scene, [{"type": "add_light", "direction": [0, 0, -1], "radius_deg": 10, "intensity": 1}])
    >>> bool(np.all(lit > scene.rgb_clean))
    True
    """
    if not isinstance(scene, SyntheticScene):
        raise TypeError(f"scene must be a SyntheticScene, got {type(scene).__name__}")
    if isinstance(edits, dict) or not isinstance(edits, (list, tuple)):
        raise ValueError(f"edits must be a list of dicts, got {type(edits).__name__}")
    if int(n_samples) < 8:
        raise ValueError(f"n_samples must be >= 8, got {n_samples}")
    s = np.asarray(scene.shading_rgb, dtype=np.float64).copy()
    cache: dict = {}
    for i, op in enumerate(edits):
        kind = op.get("type") if isinstance(op, dict) else None
        try:
            if not isinstance(op, dict):
                raise ValueError(f"expected a dict, got {type(op).__name__}")
            if kind == "add_light":
                s = s + _added_irradiance(scene, op, cache, int(n_samples))
            elif kind == "add_point_light":
                s = s + _added_point_irradiance(scene, op, cache, max(1, int(n_samples) // 2))
            elif kind == "exposure":
                s = s * _number(op, "gain", lo=0.0)
            elif kind == "gamma":
                g = _number(op, "gamma", positive=True)
                valid = scene.shading[scene.mask] if scene.mask.any() else scene.shading
                s_ref = float(np.percentile(valid, 99))
                s = s_ref * (np.maximum(s, 0.0) / s_ref) ** g
            else:
                raise ValueError(f"unsupported edit type {kind!r}; ground truth exists for {', '.join(EDIT_TYPES)}")
        except ValueError as exc:
            raise ValueError(f"edits[{i}] (type {kind!r}): {exc}") from None
    return (scene.exposure * scene.albedo * s).astype(np.float32)


def save_scene(scene: SyntheticScene, directory) -> dict[str, Path]:
    """Write a scene as a user would get it, plus its ground truth.

    Files: ``color.png`` (8-bit sRGB capture), ``depth.png`` (16-bit millimetres,
    0 = hole), ``intrinsics.json`` (Open3D PinholeCameraIntrinsic), ``gt.npz``
    (every ground-truth array; the lights as ``light_kinds``, ``light_intensities``, ``light_colors`` and
    ``light_vectors``: positions of point lights, directions of directional ones). Returns
    ``{"color", "depth", "intrinsics", "gt"}`` paths.
    """
    from geo_relight.io import write_png8, write_png16

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    paths = {k: d / f for k, f in (("color", "color.png"), ("depth", "depth.png"),
                                    ("intrinsics", "intrinsics.json"), ("gt", "gt.npz"))}
    write_png8(paths["color"], scene.rgb8.astype(np.float32) / 255.0, srgb=False)
    write_png16(paths["depth"], scene.depth, depth_scale=1000.0)
    scene.intrinsics.save(paths["intrinsics"])
    np.savez_compressed(
        paths["gt"], rgb=scene.rgb, rgb_clean=scene.rgb_clean, depth=scene.depth, mask=scene.mask,
        depth_clean=scene.depth_clean, normals=scene.normals, albedo=scene.albedo, shading=scene.shading,
        sh_radiance=scene.sh_radiance, exposure=scene.exposure, seed=scene.seed, ao=scene.ao,
        light_visibility=scene.light_visibility, light_position=scene.light_position,
        light_intensity=scene.light_intensity, geometry_ids=scene.geometry_ids, K=scene.intrinsics.K,
        cam_to_world=scene.cam_to_world, furniture=np.array([p.furniture for p in scene.primitives]),
        primitive_names=np.array([p.name for p in scene.primitives]),
        shading_rgb=scene.shading_rgb, key_shadow=scene.key_shadow, key_lit=scene.key_lit, family=scene.family,
        light_kinds=np.array([lt.kind for lt in scene.lights]),
        light_intensities=np.array([lt.intensity for lt in scene.lights], dtype=np.float64),
        light_colors=np.array([lt.color for lt in scene.lights], dtype=np.float64).reshape(-1, 3),
        light_vectors=np.array([lt.position if lt.kind == "point" else lt.direction for lt in scene.lights],
                               dtype=np.float64).reshape(-1, 3),
    )
    return paths
