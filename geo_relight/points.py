"""Relighting point clouds and meshes, and the relit scene as 3-D files (PLY, GLB, OBJ).

Two uses (issue 16):

* **A frame's relit scene as 3-D data.** ``geo-relight relight DIR ... --out
  relit.ply`` writes the frame's cloud (its valid pixels, row-major, with
  the refined normals) with the relit colours; ``--out relit.glb`` (or
  ``.obj``, or ``.ply --mesh``) the depth mesh with relit vertex colours
  (:func:`scene_cloud`, :func:`scene_mesh`, :func:`write_relit`). The colours
  are the relit image's own pixels, so the 2-D and 3-D outputs of one
  command agree pixel for point.
* **Any cloud or mesh** (e.g. several frames fused with Open3D):
  :func:`relight_points` and :func:`relight_mesh` render a
  :class:`PointLighting` under an edit list at the points, through the same
  :func:`geo_relight.render.compile_edits` and
  :func:`geo_relight.render.render_shading` as the image (no second
  implementation of any edit). Cast shadows of added lights use the cloud
  or mesh itself as the occluder (:class:`geo_relight.visibility.GeometryShadows`:
  a mesh's triangles, a cloud's square splats).

Model
-----
At a point of albedo ``rho`` (linear; an Open3D cloud's colours sRGB-decoded),
unit normal ``n`` and base shading ``S0`` the relit colour is
``rho * max(S, 0)``, ``S`` the edited shading of
:func:`geo_relight.render.render_shading`: ``S0`` plus the added
irradiance (``add_light``: ``k m color V E_cap(n . d)`` with ``m = L_00 Y_00``
of the lighting's radiance; ``add_point_light``: ``k E_bar color V max(0, n .
(c - p)) / |c - p|^3``), the SH change of ``remove_light`` / ``envmap``
(``B(n) A_l dL``), exposure and gamma. Without ``shading`` the base is the
lighting's own irradiance ``B(n) A_l L`` (a point that has no pixel); with
the decomposition's shading at the point (e.g. carried through a fusion)
an empty edit list gives ``rho S0`` back.

File formats
------------
* PLY cloud (:func:`write_cloud`): float32 x y z, nx ny nz, uchar red green
  blue, sRGB-encoded (what PLY viewers show), camera frame (x right, y down,
  z forward), like the bundle's ``cloud.ply``.
* PLY / OBJ mesh (:func:`write_mesh`, trimesh): camera frame, vertex
  normals, sRGB vertex colours (OBJ: ``v x y z r g b``).
* GLB (:func:`write_mesh`, trimesh): vertex colours ``COLOR_0`` **linear**
  (glTF 2.0 defines vertex colours as linear; a viewer encodes them for
  display), an unlit material (``KHR_materials_unlit``: the colours are
  radiance, a viewer must not shade them again), and the node matrix
  ``diag(1, -1, -1)`` that turns the camera frame into glTF's (y up, the
  camera at the origin looking down -z), so web viewers show it upright.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from geo_relight import sh as _sh
from geo_relight.io import linear_to_srgb, srgb_to_linear
from geo_relight.render import MODELS, LightingState, Samples, compile_edits, render_shading

__all__ = [
    "PointLighting",
    "relight_points",
    "relight_mesh",
    "ScenePoints",
    "scene_cloud",
    "scene_mesh",
    "CLOUD_EXTENSIONS",
    "MESH_EXTENSIONS",
    "write_cloud",
    "write_mesh",
    "write_relit",
    "GLTF_FROM_CAMERA",
]

log = logging.getLogger(__name__)

_Y00 = 0.5 / math.sqrt(math.pi)
#: Extensions of the 3-D outputs: a cloud (``.ply``) or a mesh (``.ply`` with ``mesh=True``, ``.obj``, ``.glb``).
CLOUD_EXTENSIONS = (".ply",)
MESH_EXTENSIONS = (".ply", ".obj", ".glb")
#: Node matrix of GLB outputs: the OpenCV camera frame (y down, z forward) to glTF's (y up, -z forward).
GLTF_FROM_CAMERA = np.diag([1.0, -1.0, -1.0, 1.0])


# --- the lighting ---------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PointLighting:
    """The lighting that edits start from when relighting points: radiance SH and ``E_bar``.

    Build it from a decomposed frame (:meth:`from_scene`), from irradiance
    coefficients (:meth:`from_irradiance`), or fit it to the shading of a
    cloud (:meth:`fit`, e.g. a cloud fused from several frames).

    Attributes
    ----------
    radiance : (9, 3) float64
        Environment radiance ``L_lm`` (order 2, real orthonormal SH) in the
        frame of the points (a frame's camera frame; for a fused cloud the
        frame it was fused into), the map the edits change. ``m = L_00
        Y_00`` (channel mean) scales ``add_light``.
    mean_irradiance : float
        ``E_bar``, the unit of ``add_point_light`` intensities: for a frame,
        the mean fitted irradiance over its valid pixels.
    envmap_exposure : float, optional
        Exposure of the envmap PNG exports that ``envmap`` edits re-import
        (a bundle's ``scene.json`` value); default
        :func:`geo_relight.envmap.default_exposure` of ``radiance``.
    default_model : {'additive', 'paper'}
        Relighting model used when :func:`relight_points` gets none.
    """

    radiance: np.ndarray
    mean_irradiance: float
    envmap_exposure: float | None = None
    default_model: str = "additive"

    def __post_init__(self):
        r = np.asarray(self.radiance, dtype=np.float64)
        if r.shape == (9,):
            r = np.repeat(r[:, None], 3, axis=1)
        if r.shape != (9, 3) or not np.all(np.isfinite(r)):
            raise ValueError(f"radiance must be finite order-2 SH of shape (9, 3) or (9,), got {r.shape}")
        object.__setattr__(self, "radiance", r)
        e = float(self.mean_irradiance)
        if not (math.isfinite(e) and e >= 0):
            raise ValueError(f"mean_irradiance must be a finite irradiance >= 0, got {self.mean_irradiance!r}")
        object.__setattr__(self, "mean_irradiance", e)
        if self.envmap_exposure is not None and not float(self.envmap_exposure) > 0:
            raise ValueError(f"envmap_exposure must be > 0, got {self.envmap_exposure!r}")
        if self.default_model not in MODELS:
            raise ValueError(f"default_model must be one of {MODELS}, got {self.default_model!r}")

    @property
    def mean_radiance(self) -> float:
        """``m = L_00 Y_00`` (channel mean), the unit of ``add_light`` intensities."""
        return float(np.mean(self.radiance[0])) * _Y00

    @classmethod
    def from_irradiance(cls, irradiance, normals=None, *, mean_irradiance: float | None = None,
                        **kwargs) -> PointLighting:
        """From irradiance SH ``E_lm`` (gray (n,) with n >= 9, or (9, 3)); ``E_bar`` from ``normals`` if not given.

        Parameters
        ----------
        irradiance : (n,) or (9, 3) float
            Bands above 2 are ignored (they have no radiance, ``A_3 = 0``).
        normals : (P, 3) float, optional
            ``E_bar`` = the mean of ``B(n) E`` over these normals (gray).
        mean_irradiance : float, optional
            ``E_bar`` directly (one of the two is required).
        """
        e = np.asarray(irradiance, dtype=np.float64)
        if e.ndim == 1:
            if e.shape[0] < 9:
                raise ValueError(f"irradiance must have at least 9 coefficients (order 2), got {e.shape[0]}")
            e = e[:9]
        elif e.shape != (9, 3):
            raise ValueError(f"irradiance must be (n,) with n >= 9 or (9, 3), got {e.shape}")
        if mean_irradiance is None:
            if normals is None:
                raise ValueError("from_irradiance needs normals= (to average the irradiance over) or "
                                 "mean_irradiance=")
            n = _unit_normals(normals, "normals")
            gray = e if e.ndim == 1 else e.mean(axis=1)
            mean_irradiance = float(np.mean(_sh.sh_basis(n, 2) @ gray))
        return cls(_sh.irradiance_to_radiance(e), float(mean_irradiance), **kwargs)

    @classmethod
    def fit(cls, shading, normals, *, valid=None, config=None, **kwargs) -> PointLighting:
        """Fit the lighting of a cloud to its shading at its normals (eqs. 25-27 on points).

        Parameters
        ----------
        shading : (P,) float
            Gray shading (irradiance) at each point, e.g. the decompositions'
            shading carried through a fusion.
        normals : (P, 3) float
            Unit normals in the cloud's frame.
        valid : (P,) bool, optional
            Points that enter the fit (and ``E_bar``); default all with a
            finite shading.
        config : geo_relight.lighting.LightingConfig, optional
            The image path's fit settings (robust Huber IRLS by default).

        Returns
        -------
        PointLighting
            ``radiance = E / A_l`` of the fitted irradiance ``E``; ``E_bar``
            the mean fitted irradiance over the valid points, as a frame's
            :attr:`geo_relight.relight.Relighter.mean_irradiance`.
        """
        from geo_relight.lighting import LightingConfig

        cfg = LightingConfig() if config is None else config
        n = _unit_normals(normals, "normals")
        s = np.asarray(shading, dtype=np.float64).reshape(-1)
        if s.shape[0] != n.shape[0]:
            raise ValueError(f"shading must have one value per normal ({n.shape[0]}), got {s.shape[0]}")
        v = np.isfinite(s) if valid is None else (np.asarray(valid, dtype=bool).reshape(-1) & np.isfinite(s))
        if v.shape != s.shape:
            raise ValueError(f"valid must have one entry per point ({s.shape[0]}), got {v.shape[0]}")
        # fit_sh works on images: the points are a 1 x P image
        e = _sh.fit_sh(s[None], n[None], v[None], order=cfg.order, robust=cfg.robust, n_iter=cfg.n_iter,
                       huber_k=cfg.huber_k)
        e_bar = float(np.mean(_sh.sh_basis(n[v], 2) @ e[:9]))
        return cls(_sh.irradiance_to_radiance(e[:9]), e_bar, **kwargs)

    @classmethod
    def from_scene(cls, scene_or_relighter) -> PointLighting:
        """The global lighting of a decomposed frame (a :class:`geo_relight.scene.Scene` or ``Relighter``)."""
        rel = getattr(scene_or_relighter, "relighter", scene_or_relighter)
        for name in ("environment0", "mean_irradiance", "envmap_exposure", "default_model"):
            if not hasattr(rel, name):
                raise TypeError(f"lighting must be a PointLighting, a Scene or a Relighter, got "
                                f"{type(scene_or_relighter).__name__}")
        return cls(rel.environment0, rel.mean_irradiance, rel.envmap_exposure, rel.default_model)

    def compile(self, edits, *, base_dir=None) -> LightingState:
        """The :class:`geo_relight.render.LightingState` of ``edits`` on this lighting (compile once, render many)."""
        if isinstance(edits, LightingState):
            return edits
        return compile_edits(edits, self.radiance, base_dir=base_dir, envmap_exposure=self.envmap_exposure,
                             mean_irradiance=self.mean_irradiance)


def _as_lighting(lighting) -> PointLighting:
    if isinstance(lighting, PointLighting):
        return lighting
    if lighting is None:
        raise ValueError("lighting is required: a PointLighting (from_scene / from_irradiance / fit), a Scene or "
                         "a Relighter")
    return PointLighting.from_scene(lighting)


# --- relighting -----------------------------------------------------------------------------------


def _unit_normals(normals, what: str) -> np.ndarray:
    n = np.asarray(normals, dtype=np.float32)
    if n.ndim != 2 or n.shape[1] != 3:
        raise ValueError(f"{what} must have shape (P, 3), got {n.shape}")
    if not np.all(np.isfinite(n)):
        raise ValueError(f"{what} must be finite")
    length = np.linalg.norm(n, axis=1)
    if np.any(length < 1e-6):
        raise ValueError(f"{what}: {int(np.sum(length < 1e-6))} normals are zero (every point needs a normal: "
                         "e.g. Open3D estimate_normals, then orient them)")
    return n / length[:, None]


def _points_of(cloud_or_points, normals, albedo, what: str):
    """(points, normals or None, albedo or None) from an Open3D cloud (legacy or tensor) or arrays."""
    try:
        import open3d as o3d
    except ImportError:  # pragma: no cover - open3d is a dependency
        o3d = None
    if o3d is not None and isinstance(cloud_or_points, o3d.geometry.PointCloud):
        c = cloud_or_points
        pts = np.asarray(c.points, dtype=np.float32)
        if normals is None and c.has_normals():
            normals = np.asarray(c.normals)
        if albedo is None and c.has_colors():
            albedo = srgb_to_linear(np.asarray(c.colors, dtype=np.float32))
    elif o3d is not None and isinstance(cloud_or_points, o3d.t.geometry.PointCloud):
        c = cloud_or_points
        pts = c.point.positions.numpy().astype(np.float32)
        if normals is None and "normals" in c.point:
            normals = c.point.normals.numpy()
        if albedo is None and "colors" in c.point:
            col = c.point.colors.numpy()
            col = col.astype(np.float32) / 255.0 if col.dtype == np.uint8 else col.astype(np.float32)
            albedo = srgb_to_linear(col)
    else:
        pts = np.asarray(cloud_or_points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise TypeError(f"{what} must be an open3d.geometry.PointCloud or (P, 3) points, got "
                            f"{type(cloud_or_points).__name__} of shape {np.shape(cloud_or_points)}")
    if not np.all(np.isfinite(pts)):
        raise ValueError(f"{what}: points must be finite")
    return pts, normals, albedo


def _render(lighting: PointLighting, pts, nrm, albedo, edits, *, shading, detail, model, shadows, base_dir,
            gamma_reference, exact_lights, make_shadows):
    p = pts.shape[0]
    if p == 0:
        raise ValueError("no points to relight")
    if albedo is None:
        raise ValueError("albedo is required (linear RGB per point), or a cloud/mesh with colours")
    rho = np.asarray(albedo, dtype=np.float32)
    if rho.shape != (p, 3):
        raise ValueError(f"albedo must have shape ({p}, 3) (linear RGB per point), got {rho.shape}")
    if not np.all(np.isfinite(rho)):
        raise ValueError("albedo must be finite")
    model = lighting.default_model if model is None else model
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    state = lighting.compile(edits, base_dir=base_dir)
    if state.mode != "global":
        raise ValueError("a local LightingState needs per-point membership weights: render it with "
                         "geo_relight.render.render_shading")
    samples = Samples.from_arrays(nrm, shading=shading, detail=detail, points=pts)
    if shadows is True:
        vis = make_shadows() if state.lights else None
    elif shadows is None or shadows is False:
        vis = None
    elif callable(shadows):
        vis = shadows
    else:
        raise TypeError(f"shadows must be True, False or a callable light -> (P,) visibility, got "
                        f"{type(shadows).__name__}")
    s = render_shading(state, samples, model=model, visibility=vis, exact_lights=exact_lights,
                       gamma_reference=gamma_reference).shading
    np.maximum(s, 0.0, out=s)
    return rho * s


def relight_points(
    cloud_or_points,
    normals=None,
    albedo=None,
    lighting=None,
    edits=(),
    *,
    shading=None,
    detail=None,
    model: str | None = None,
    shadows=True,
    base_dir=None,
    gamma_reference=None,
    exact_lights: bool = True,
) -> np.ndarray:
    """Relit colours of a point cloud under an edit list (the image path's renderer at 3-D points).

    Parameters
    ----------
    cloud_or_points : open3d.geometry.PointCloud, open3d.t.geometry.PointCloud or (P, 3) float
        Points in metres, in the frame of ``lighting`` and of the edits'
        directions and positions (a frame's camera frame: x right, y down,
        z forward).
    normals : (P, 3) float, optional
        Unit normals (facing the viewer, as the image path's); default the
        cloud's (an error if it has none).
    albedo : (P, 3) float, optional
        Linear RGB reflectance; default the cloud's colours, sRGB-decoded
        (:func:`geo_relight.io.srgb_to_linear`).
    lighting : PointLighting, Scene or Relighter
        The lighting the edits start from (:class:`PointLighting`; a Scene
        or Relighter gives its global lighting, :meth:`PointLighting.from_scene`).
    edits : list of dict, path of an edits JSON, or LightingState
        The edits contract (:func:`geo_relight.envmap.parse_edits`); a
        :class:`geo_relight.render.LightingState` of
        :meth:`PointLighting.compile` is rendered as it is.
    shading : (P,) float, optional
        Base shading ``S0`` at each point (e.g. the decomposition's); default
        the lighting's own irradiance at the normal.
    detail : (P,) float, optional
        Lighting detail ``L`` for ``model='paper'`` (default 1).
    model : {'additive', 'paper'}, optional
        Default ``lighting.default_model``.
    shadows : bool or callable
        True (default): added lights are shadowed by the cloud itself
        (:class:`geo_relight.visibility.GeometryShadows`, square splats,
        built anew on each call: keep a ``GeometryShadows(points, normals)``
        and pass it to reuse its casters and visibilities across edits);
        False: no cast shadows; a callable ``light -> (P,)`` visibility (e.g.
        ``scene.relighter.shadows.for_points(points, normals)``, the depth
        mesh of a frame).
    base_dir : path-like, optional
        Folder of relative ``envmap`` paths.
    gamma_reference : sequence of float, optional
        ``S_ref`` of each gamma edit (e.g. the image's,
        ``Relighter.shade(...).gamma_reference``); default the points' own
        99th percentile.
    exact_lights : bool
        Exact cap irradiance (as the image path's default).

    Returns
    -------
    colors : (P, 3) float32
        Linear relit RGB, ``albedo * max(S, 0)``; not clipped (encode with
        :func:`geo_relight.io.linear_to_srgb` for an 8-bit cloud).

    Examples
    --------
    >>> import numpy as np
    >>> lt = PointLighting.from_irradiance(np.r_[np.pi / (0.5 / np.sqrt(np.pi)), np.zeros(8)], mean_irradiance=np.pi)
    >>> pts = np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0]])
    >>> nrm = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])
    >>> rho = np.full((2, 3), 0.5)
    >>> np.round(relight_points(pts, nrm, rho, lt, []), 4).tolist()  # constant irradiance pi: 0.5 pi
    [[1.5708, 1.5708, 1.5708], [1.5708, 1.5708, 1.5708]]
    >>> relight_points(pts, nrm, rho, lt, [{"type": "exposure", "gain": 2.0}])[0, 0] / (0.5 * np.pi)
    2.0
    """
    lt = _as_lighting(lighting)
    pts, normals, albedo = _points_of(cloud_or_points, normals, albedo, "cloud_or_points")
    if normals is None:
        raise ValueError("normals are required: pass normals= or a cloud with normals (Open3D estimate_normals, "
                         "oriented toward the viewer)")
    nrm = _unit_normals(normals, "normals")
    if nrm.shape != pts.shape:
        raise ValueError(f"normals must have shape {pts.shape} (one per point), got {nrm.shape}")

    def make():
        from geo_relight.visibility import GeometryShadows

        return GeometryShadows(pts, nrm)

    return _render(lt, pts, nrm, albedo, edits, shading=shading, detail=detail, model=model, shadows=shadows,
                   base_dir=base_dir, gamma_reference=gamma_reference, exact_lights=exact_lights, make_shadows=make)


def _mesh_arrays(mesh):
    """(vertices, triangles, vertex normals or None, linear vertex colours or None) of an Open3D or trimesh mesh."""
    try:
        import open3d as o3d
    except ImportError:  # pragma: no cover
        o3d = None
    if o3d is not None and isinstance(mesh, o3d.geometry.TriangleMesh):
        v = np.asarray(mesh.vertices, dtype=np.float32)
        t = np.asarray(mesh.triangles, dtype=np.int64)
        if not mesh.has_vertex_normals():
            mesh = o3d.geometry.TriangleMesh(mesh)  # the caller's mesh is not changed
            mesh.compute_vertex_normals()
        n = np.asarray(mesh.vertex_normals)
        c = srgb_to_linear(np.asarray(mesh.vertex_colors, dtype=np.float32)) if mesh.has_vertex_colors() else None
        return v, t, n, c
    try:
        import trimesh
    except ImportError:  # pragma: no cover - trimesh is a dependency
        trimesh = None
    if trimesh is not None and isinstance(mesh, trimesh.Trimesh):
        v = np.asarray(mesh.vertices, dtype=np.float32)
        t = np.asarray(mesh.faces, dtype=np.int64)
        n = np.asarray(mesh.vertex_normals)
        c = None
        if mesh.visual.kind == "vertex":
            c = srgb_to_linear(np.asarray(mesh.visual.vertex_colors)[:, :3].astype(np.float32) / 255.0)
        return v, t, n, c
    raise TypeError(f"mesh must be an open3d.geometry.TriangleMesh or a trimesh.Trimesh, got {type(mesh).__name__}")


def relight_mesh(
    mesh,
    lighting,
    edits=(),
    *,
    albedo=None,
    normals=None,
    shading=None,
    detail=None,
    model: str | None = None,
    shadows=True,
    base_dir=None,
    gamma_reference=None,
    exact_lights: bool = True,
) -> np.ndarray:
    """Relit vertex colours of a mesh (Open3D ``TriangleMesh`` or ``trimesh.Trimesh``) under an edit list.

    As :func:`relight_points` at the mesh's vertices. ``albedo`` defaults to
    the vertex colours, sRGB-decoded (trimesh: its ``visual.vertex_colors``);
    ``normals`` to the vertex normals (Open3D computes them if missing; they
    must face the viewer, as the image path's do). ``shadows=True`` casts
    the added lights' shadows with the mesh's own triangles (the room shell
    removed for distant lights, :class:`geo_relight.visibility.GeometryShadows`).

    Returns
    -------
    colors : (V, 3) float32
        Linear relit RGB per vertex; set them with
        ``mesh.vertex_colors = Vector3dVector(linear_to_srgb(colors))`` (Open3D).
    """
    lt = _as_lighting(lighting)
    v, tris, n0, c0 = _mesh_arrays(mesh)
    if not np.all(np.isfinite(v)):
        raise ValueError("mesh: vertices must be finite")
    albedo = c0 if albedo is None else albedo
    nrm = _unit_normals(n0 if normals is None else normals, "normals")
    if nrm.shape != v.shape:
        raise ValueError(f"normals must have shape {v.shape} (one per vertex), got {nrm.shape}")

    def make():
        from geo_relight.visibility import GeometryShadows

        return GeometryShadows(v, nrm, triangles=tris)

    return _render(lt, v, nrm, albedo, edits, shading=shading, detail=detail, model=model, shadows=shadows,
                   base_dir=base_dir, gamma_reference=gamma_reference, exact_lights=exact_lights, make_shadows=make)


# --- a frame's cloud and mesh ---------------------------------------------------------------------


class ScenePoints(NamedTuple):
    """Points (or mesh vertices) of a frame, each one pixel.

    Attributes
    ----------
    points : (P, 3) float32
        Metres, camera frame.
    normals : (P, 3) float32
        Unit, facing the camera (the bundle's refined normals).
    pixels : (P,) int64
        Flat pixel index ``v W + u`` of each point.
    triangles : (T, 3) int64 or None
        Mesh triangles over the points (None for a cloud).
    """

    points: np.ndarray
    normals: np.ndarray
    pixels: np.ndarray
    triangles: np.ndarray | None = None


def _filled_normals(scene) -> np.ndarray:
    """(H W, 3) the normals the relighter shades with (invalid pixels filled from the nearest valid one)."""
    from geo_relight.lighting import _check_normals_mask, fill_normals

    n, valid = _check_normals_mask(scene.normals, scene.mask, scene.mask.shape)
    return fill_normals(n, valid).reshape(-1, 3)


def scene_cloud(scene) -> ScenePoints:
    """The frame's cloud: its valid pixels in row-major order, as :meth:`geo_relight.scene.Scene.cloud`.

    Points are the back-projected refined depth; normals the refined normals
    that the relighter shades with.
    """
    from geo_relight.geometry import backproject, valid_depth

    valid = np.asarray(scene.mask, dtype=bool) & valid_depth(scene.depth)
    pixels = np.flatnonzero(valid)
    pts = backproject(scene.depth, scene.intrinsics, valid).reshape(-1, 3)[pixels]
    return ScenePoints(pts, _filled_normals(scene)[pixels], pixels.astype(np.int64))


def scene_mesh(scene, *, max_jump: float = 0.05) -> ScenePoints:
    """The frame's depth mesh (:func:`geo_relight.geometry.depth_to_mesh`, cut at relative jumps > ``max_jump``).

    Only pixels that some triangle uses are vertices (the others are
    dropped and the triangles renumbered); vertex ``i`` is pixel
    ``pixels[i]``.
    """
    from geo_relight.geometry import depth_to_mesh

    m = depth_to_mesh(scene.depth, scene.mask, scene.intrinsics, max_jump=max_jump)
    tris = np.asarray(m.triangles, dtype=np.int64)
    used = np.unique(tris)
    remap = np.full(scene.mask.size, -1, np.int64)
    remap[used] = np.arange(used.size)
    pts = np.asarray(m.vertices, dtype=np.float32)[used]
    return ScenePoints(pts, _filled_normals(scene)[used], used.astype(np.int64), remap[tris])


# --- writers --------------------------------------------------------------------------------------


def _srgb8(colors_linear) -> np.ndarray:
    """(P, 3) uint8 sRGB, the encoding of :func:`geo_relight.io.write_png8` (clip, encode, round)."""
    return np.round(linear_to_srgb(np.asarray(colors_linear, dtype=np.float32)) * 255.0).astype(np.uint8)


def _check_arrays(points, normals, colors):
    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float32)
    c = np.asarray(colors, dtype=np.float32)
    if n.shape != p.shape or c.shape != p.shape:
        raise ValueError(f"points, normals and colors must all be (P, 3), got {p.shape}, {n.shape}, {c.shape}")
    return p, n, c


def write_cloud(path, points, normals, colors) -> None:
    """Write a coloured cloud as binary PLY: float32 positions and normals, sRGB uchar colours.

    Parameters
    ----------
    path : path-like
        ``.ply`` (use :func:`geo_relight.outputs.atomic_file` for user paths).
    points, normals : (P, 3) float
    colors : (P, 3) float
        Linear RGB; clipped and sRGB-encoded to 8 bits as PNG outputs are.
    """
    import open3d as o3d

    p, n, c = _check_arrays(points, normals, colors)
    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(p)))
    cloud.point.normals = o3d.core.Tensor(np.ascontiguousarray(n))
    cloud.point.colors = o3d.core.Tensor(np.ascontiguousarray(_srgb8(c)))
    if not o3d.t.io.write_point_cloud(str(path), cloud, write_ascii=False):
        raise ValueError(f"could not write {path}")


def _unlit(tree: dict) -> None:
    """glTF tree post-processor: one unlit, white material for every primitive (KHR_materials_unlit)."""
    tree["materials"] = [{"name": "relit_radiance", "doubleSided": True,
                          "pbrMetallicRoughness": {"baseColorFactor": [1.0, 1.0, 1.0, 1.0], "metallicFactor": 0.0,
                                                   "roughnessFactor": 1.0},
                          "extensions": {"KHR_materials_unlit": {}}}]
    for m in tree.get("meshes", []):
        for prim in m.get("primitives", []):
            prim["material"] = 0
    used = tree.setdefault("extensionsUsed", [])
    if "KHR_materials_unlit" not in used:
        used.append("KHR_materials_unlit")


def write_mesh(path, vertices, triangles, normals, colors) -> None:
    """Write a mesh with vertex normals and colours through trimesh: ``.glb``, ``.obj`` or ``.ply``.

    See the module's "File formats": PLY/OBJ in the camera frame with sRGB
    colours; GLB with linear ``COLOR_0``, an unlit material and the node
    matrix :data:`GLTF_FROM_CAMERA`.

    Parameters
    ----------
    path : path-like
    vertices, normals : (V, 3) float
    triangles : (T, 3) int
    colors : (V, 3) float
        Linear RGB (clipped to [0, 1]).
    """
    import trimesh

    v, n, c = _check_arrays(vertices, normals, colors)
    f = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    ext = Path(path).suffix.lower()
    if ext not in MESH_EXTENSIONS:
        raise ValueError(f"mesh output {path}: extension must be one of {', '.join(MESH_EXTENSIONS)}, got {ext!r}")
    if ext == ".glb":
        c8 = np.round(np.clip(c, 0.0, 1.0) * 255.0).astype(np.uint8)  # glTF COLOR_0 is linear
    else:
        c8 = _srgb8(c)
    rgba = np.concatenate([c8, np.full((len(c8), 1), 255, np.uint8)], axis=1)
    mesh = trimesh.Trimesh(v, f, vertex_normals=n, vertex_colors=rgba, process=False, validate=False)
    if ext == ".glb":
        scene = trimesh.Scene()
        scene.add_geometry(mesh, node_name="relit", geom_name="relit", transform=GLTF_FROM_CAMERA)
        data = trimesh.exchange.gltf.export_glb(scene, include_normals=True, tree_postprocessor=_unlit)
    elif ext == ".obj":
        data = trimesh.exchange.obj.export_obj(mesh, include_normals=True, include_color=True, include_texture=False,
                                               write_texture=False)
    else:
        data = trimesh.exchange.ply.export_ply(mesh, encoding="binary", vertex_normal=True)
    Path(path).write_bytes(data.encode() if isinstance(data, str) else data)


def write_relit(path, scene, image, *, mesh: bool = False) -> ScenePoints:
    """Write a frame's relit image as 3-D data: its cloud (``.ply``) or its depth mesh (``.glb``, ``.obj``, ``.ply``).

    Parameters
    ----------
    path : path-like
        The file (write user paths through :func:`geo_relight.outputs.atomic_file`).
    scene : geo_relight.scene.Scene
    image : (H, W, 3) float
        The relit image (linear) of the same command; every point or vertex
        takes its pixel's value, so the outputs agree pixel for point.
    mesh : bool
        ``.ply``: the depth mesh instead of the cloud (``.glb`` and ``.obj``
        are always the mesh).

    Returns
    -------
    ScenePoints
        What was written (pixel of each point or vertex).
    """
    ext = Path(path).suffix.lower()
    img = np.asarray(image, dtype=np.float32)
    if img.shape != scene.mask.shape + (3,):
        raise ValueError(f"image must have shape {scene.mask.shape + (3,)}, got {img.shape}")
    flat = img.reshape(-1, 3)
    if ext in (".glb", ".obj") or (mesh and ext == ".ply"):
        sp = scene_mesh(scene)
        write_mesh(path, sp.points, sp.triangles, sp.normals, flat[sp.pixels])
    elif ext == ".ply":
        sp = scene_cloud(scene)
        write_cloud(path, sp.points, sp.normals, flat[sp.pixels])
    else:
        raise ValueError(f"3-D output {path}: extension must be .ply, .glb or .obj, got {ext or 'none'!r}")
    return sp
