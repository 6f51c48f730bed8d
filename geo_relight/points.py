"""Relighting point clouds and meshes, and the relit scene as 3-D files (PLY, GLB, OBJ).

Two uses (issue 16):

* **A frame's relit scene as 3-D data.** ``geo-relight relight DIR ... --out
  relit.ply`` writes the frame's cloud (its valid pixels, row-major, with
  the refined normals) with the relit colours; ``--out relit.glb`` (or
  ``.obj``, or ``.ply --mesh``) the depth mesh with relit vertex colours
  (:func:`scene_cloud`, :func:`scene_mesh`, :func:`write_relit`). The colours
  are the relit image's own pixels, so the 2-D and 3-D outputs of one
  command agree pixel for point.
* **Several frames**: :func:`frame_cloud` turns a decomposed frame into a
  reflectance-coloured Open3D cloud in a common frame (known poses);
  :func:`fuse_clouds` aligns the frames' reflectance scales and fuses them
  by voxel down-sampling (Open3D); :meth:`PointLighting.fit` fits one
  lighting to the fused shading (``data_scripts/fuse_and_relight.py``).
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
from geo_relight.render import MODELS, LightingState, Samples, add_light_unit, compile_edits, render_shading

__all__ = [
    "PointLighting",
    "PointRelighter",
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
    "frame_cloud",
    "FusedCloud",
    "fuse_clouds",
    "voxel_keys",
]

log = logging.getLogger(__name__)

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
        """``m = L_00 Y_00`` (channel mean), the unit of ``add_light`` intensities; ``E_bar / pi`` where that is <= 0.

        The rule of :func:`geo_relight.render.compile_edits`.
        """
        return add_light_unit(self.radiance, self.mean_irradiance)[0]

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


class PointRelighter:
    """A cloud (or a mesh's vertices) prepared once and relit under any number of edit lists.

    The SH basis at the normals, the checked arrays and the shadow caster
    (with every light's visibility) are kept, so that each :meth:`render`
    is one :func:`geo_relight.render.render_shading` call: the interactive
    or scripted case. :func:`relight_points` and :func:`relight_mesh` are
    one-shot wrappers around it.

    Parameters
    ----------
    points : (P, 3) float
        Metres, in the frame of ``lighting`` and of the edits.
    normals : (P, 3) float
        Unit normals (normalised here).
    albedo : (P, 3) float
        Linear RGB reflectance.
    lighting : PointLighting, Scene or Relighter
    shading, detail : (P,) float, optional
        Base shading ``S0`` and lighting detail (see :func:`relight_points`).
    shadows : bool or callable
        True: the geometry itself occludes the added lights
        (:class:`geo_relight.visibility.GeometryShadows` of the points, with
        ``triangles`` a mesh, else splats; built on the first light);
        False: none; a callable ``light -> (P,)`` visibility.
    triangles : (T, 3) int, optional
        Mesh triangles over the points (the occluder of ``shadows=True``).
    """

    def __init__(self, points, normals, albedo, lighting, *, shading=None, detail=None, shadows=True,
                 triangles=None):
        self.lighting = _as_lighting(lighting)
        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float32))
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
            raise ValueError(f"points must have shape (P, 3) with P >= 1, got {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise ValueError("points must be finite")
        nrm = _unit_normals(normals, "normals")
        if nrm.shape != pts.shape:
            raise ValueError(f"normals must have shape {pts.shape} (one per point), got {nrm.shape}")
        if albedo is None:
            raise ValueError("albedo is required (linear RGB per point), or a cloud/mesh with colours")
        rho = np.asarray(albedo, dtype=np.float32)
        if rho.shape != pts.shape:
            raise ValueError(f"albedo must have shape {pts.shape} (linear RGB per point), got {rho.shape}")
        if not np.all(np.isfinite(rho)):
            raise ValueError("albedo must be finite")
        self.points, self.normals, self.albedo = pts, nrm, rho
        self.samples = Samples.from_arrays(nrm, shading=shading, detail=detail, points=pts)
        if shadows is True or shadows is None or shadows is False or callable(shadows):
            self._shadows = shadows
        else:
            raise TypeError(f"shadows must be True, False or a callable light -> (P,) visibility, got "
                            f"{type(shadows).__name__}")
        self.triangles = triangles

    @property
    def shadows(self):
        """The visibility provider (None without shadows); ``shadows=True`` builds it on first use."""
        if self._shadows is True:
            from geo_relight.visibility import GeometryShadows

            self._shadows = GeometryShadows(self.points, self.normals, triangles=self.triangles)
        return None if self._shadows is None or self._shadows is False else self._shadows

    def shade(self, edits, *, model: str | None = None, base_dir=None, gamma_reference=None,
              exact_lights: bool = True):
        """The edited shading (:class:`geo_relight.render.Shading`, ``(P, C)``, not clipped)."""
        model = self.lighting.default_model if model is None else model
        if model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, got {model!r}")
        state = self.lighting.compile(edits, base_dir=base_dir)
        if state.mode != "global":
            raise ValueError("a local LightingState needs per-point membership weights: render it with "
                             "geo_relight.render.render_shading")
        vis = self.shadows if state.lights else None
        return render_shading(state, self.samples, model=model, visibility=vis, exact_lights=exact_lights,
                              gamma_reference=gamma_reference)

    def render(self, edits, **kwargs) -> np.ndarray:
        """(P, 3) float32 linear relit colours ``albedo * max(S, 0)``; keywords as :meth:`shade`."""
        s = self.shade(edits, **kwargs).shading
        np.maximum(s, 0.0, out=s)
        if s.shape[1] == 3:  # a fresh array of render_shading's
            s *= self.albedo
            return s
        return self.albedo * s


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
        built anew on each call: keep a :class:`PointRelighter`, or a
        ``GeometryShadows(points, normals)`` passed here, to reuse the
        casters and visibilities across edits);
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
    rel = PointRelighter(pts, normals, albedo, lt, shading=shading, detail=detail, shadows=shadows)
    return rel.render(edits, model=model, base_dir=base_dir, gamma_reference=gamma_reference,
                      exact_lights=exact_lights)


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
    rel = PointRelighter(v, n0 if normals is None else normals, c0 if albedo is None else albedo, lt,
                         shading=shading, detail=detail, shadows=shadows, triangles=tris)
    return rel.render(edits, model=model, base_dir=base_dir, gamma_reference=gamma_reference,
                      exact_lights=exact_lights)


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
    """Write a coloured cloud: binary PLY (float32 positions and normals, sRGB uchar colours) or GLB points.

    Parameters
    ----------
    path : path-like
        ``.ply``, or ``.glb`` (a glTF ``POINTS`` primitive through trimesh:
        linear ``COLOR_0``, unlit, the node matrix :data:`GLTF_FROM_CAMERA`;
        glTF points carry no normals). Use
        :func:`geo_relight.outputs.atomic_file` for user paths.
    points, normals : (P, 3) float
    colors : (P, 3) float
        Linear RGB; clipped and sRGB-encoded to 8 bits as PNG outputs are.
    """
    import open3d as o3d

    p, n, c = _check_arrays(points, normals, colors)
    ext = Path(path).suffix.lower()
    if ext == ".glb":
        import trimesh

        c8 = np.round(np.clip(c, 0.0, 1.0) * 255.0).astype(np.uint8)  # glTF COLOR_0 is linear
        rgba = np.concatenate([c8, np.full((len(c8), 1), 255, np.uint8)], axis=1)
        scene = trimesh.Scene()
        scene.add_geometry(trimesh.PointCloud(p, colors=rgba), node_name="relit", geom_name="relit",
                           transform=GLTF_FROM_CAMERA)
        Path(path).write_bytes(trimesh.exchange.gltf.export_glb(scene, tree_postprocessor=_unlit))
        return
    if ext != ".ply":
        raise ValueError(f"cloud output {path}: extension must be .ply or .glb, got {ext or 'none'!r}")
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


# --- several frames -------------------------------------------------------------------------------


def frame_cloud(scene, cam_to_world=None, *, reference=None, extra=None, denoise: bool | None = None):
    """A decomposed frame's reflectance-coloured cloud, in a common frame (an Open3D tensor cloud).

    Parameters
    ----------
    scene : geo_relight.scene.Scene
        A decomposed frame (its valid pixels become the points, :func:`scene_cloud`).
    cam_to_world : (4, 4) float, optional
        The frame's camera pose (camera to world); default identity.
    reference : (4, 4) float, optional
        Pose of the common frame's camera: points end up in its camera frame
        (``inv(reference) @ cam_to_world``), so that edits written for that
        camera apply; default: the world frame.
    extra : dict of str -> (H, W) or (H, W, k) array, optional
        More per-pixel attributes to carry (e.g. a ground truth), sampled at
        the points' pixels.
    denoise : bool, optional
        Albedo from the relighter's denoised reflectance (default, what the
        image path renders with) or the raw one (``False``).

    Returns
    -------
    open3d.t.geometry.PointCloud
        ``positions`` (metres), ``normals``, ``albedo`` (linear ``R H``, the
        reflectance the relighter multiplies), ``shading`` ((P, 1), the gray
        ``S0``), and the ``extra`` attributes, float32.
    """
    import open3d as o3d

    sp = scene_cloud(scene)
    rel = scene.relighter
    albedo = rel.reflectance(denoise).reshape(-1, 3)[sp.pixels]
    shading = np.asarray(scene.shading, dtype=np.float32).reshape(-1)[sp.pixels]
    m = np.eye(4) if cam_to_world is None else np.asarray(cam_to_world, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(f"cam_to_world must be a finite (4, 4) matrix, got shape {m.shape}")
    if reference is not None:
        ref = np.asarray(reference, dtype=np.float64)
        if ref.shape != (4, 4) or not np.all(np.isfinite(ref)):
            raise ValueError(f"reference must be a finite (4, 4) matrix, got shape {ref.shape}")
        m = np.linalg.inv(ref) @ m
    r, t = m[:3, :3], m[:3, 3]
    pts = (sp.points.astype(np.float64) @ r.T + t).astype(np.float32)
    nrm = (sp.normals.astype(np.float64) @ r.T).astype(np.float32)
    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(pts)))
    cloud.point.normals = o3d.core.Tensor(np.ascontiguousarray(nrm))
    cloud.point.albedo = o3d.core.Tensor(np.ascontiguousarray(albedo, dtype=np.float32))
    cloud.point.shading = o3d.core.Tensor(np.ascontiguousarray(np.where(np.isfinite(shading), shading, 0.0)[:, None],
                                                               dtype=np.float32))
    hw = scene.mask.shape
    for name, arr in (extra or {}).items():
        a = np.asarray(arr, dtype=np.float32)
        if a.shape[:2] != hw:
            raise ValueError(f"extra[{name!r}] must be a per-pixel {hw} array, got shape {a.shape}")
        a = a.reshape(hw[0] * hw[1], -1)[sp.pixels]
        setattr(cloud.point, name, o3d.core.Tensor(np.ascontiguousarray(a)))
    return cloud


def voxel_keys(positions, voxel_size: float) -> np.ndarray:
    """(P, 3) int64 voxel of each position on the absolute grid ``floor(p / voxel_size)``.

    The grid of Open3D's tensor ``PointCloud.voxel_down_sample``: a
    down-sampled point (the mean of its voxel's points) lies in its voxel,
    so its key names the voxel.
    """
    return np.floor(np.asarray(positions, dtype=np.float64) / float(voxel_size)).astype(np.int64)


class FusedCloud(NamedTuple):
    """Result of :func:`fuse_clouds`.

    Attributes
    ----------
    cloud : open3d.t.geometry.PointCloud
        The fused cloud: one point per voxel, every attribute the mean over
        the frames' points in it (normals renormalised), plus ``frames``
        ((N, F), the share of the voxel's points from each frame).
    frames : tuple of open3d.t.geometry.PointCloud
        Each frame's cloud down-sampled on the same grid, reflectance-aligned.
    scales : (F,) float64
        Factor each frame's albedo was multiplied by (its shading divided by)
        to match the first frame's.
    overlap : (F,) int
        Voxels each frame shares with the first (normals within 25 degrees)
        that the scale was measured on.
    voxel_size : float
    """

    cloud: object
    frames: tuple
    scales: np.ndarray
    overlap: np.ndarray
    voxel_size: float


def _luma(rgb):
    return np.asarray(rgb, dtype=np.float64) @ np.array([0.2126, 0.7152, 0.0722])


def _downsampled(cloud, voxel_size):
    d = cloud.voxel_down_sample(float(voxel_size))
    n = d.point.normals.numpy()
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    import open3d as o3d

    d.point.normals = o3d.core.Tensor(np.ascontiguousarray(n, dtype=np.float32))
    return d


def _shared(keys_a, keys_b):
    """Indices (ia, ib) of the voxels present in both key arrays."""
    dt = np.dtype([("x", np.int64), ("y", np.int64), ("z", np.int64)])
    a = np.ascontiguousarray(keys_a).view(dt).reshape(-1)
    b = np.ascontiguousarray(keys_b).view(dt).reshape(-1)
    _, ia, ib = np.intersect1d(a, b, return_indices=True)
    return ia, ib


def fuse_clouds(clouds, voxel_size: float, *, align: bool = True, min_overlap: int = 50) -> FusedCloud:
    """Fuse reflectance-coloured clouds in one frame: align their reflectance scales, voxel down-sample.

    Parameters
    ----------
    clouds : sequence of open3d.t.geometry.PointCloud
        :func:`frame_cloud` of each frame, all in the same common frame.
    voxel_size : float
        Metres (Open3D ``voxel_down_sample``, attributes averaged).
    align : bool
        Scale each frame's albedo (and divide its shading) by ``s_f``, the
        median ratio of the first frame's albedo luma to frame ``f``'s over
        the voxels both see with normals within 25 degrees: each frame's
        decomposition fixes ``R`` only up to a factor (``I = R S`` is what
        is measured), and one lighting for the fused cloud needs one scale.
    min_overlap : int
        Fewest shared voxels to measure a scale on (else the frame keeps
        ``s = 1`` and a warning is logged).

    Returns
    -------
    FusedCloud
    """
    import open3d as o3d

    if not (math.isfinite(voxel_size) and voxel_size > 0):
        raise ValueError(f"voxel_size must be > 0 metres, got {voxel_size!r}")
    clouds = list(clouds)
    if not clouds:
        raise ValueError("clouds must hold at least one cloud")
    for i, c in enumerate(clouds):
        if not isinstance(c, o3d.t.geometry.PointCloud) or not all(a in c.point for a in
                                                                    ("normals", "albedo", "shading")):
            raise TypeError(f"clouds[{i}] must be an open3d.t.geometry.PointCloud with normals, albedo and shading "
                            "(geo_relight.points.frame_cloud)")
    f = len(clouds)
    down = [_downsampled(c, voxel_size) for c in clouds]
    scales, overlap = np.ones(f), np.zeros(f, np.int64)
    k0 = voxel_keys(down[0].point.positions.numpy(), voxel_size)
    for i in range(1, f):
        ia, ib = _shared(k0, voxel_keys(down[i].point.positions.numpy(), voxel_size))
        if ia.size:
            same = np.sum(down[0].point.normals.numpy()[ia] * down[i].point.normals.numpy()[ib], axis=1) > 0.9
            ia, ib = ia[same], ib[same]
        overlap[i] = ia.size
        if not align:
            continue
        if ia.size < min_overlap:
            log.warning("fuse_clouds: frame %d shares %d voxels with frame 0 (< %d): its reflectance is not aligned",
                        i, ia.size, min_overlap)
            continue
        a0, ai = _luma(down[0].point.albedo.numpy()[ia]), _luma(down[i].point.albedo.numpy()[ib])
        ok = (a0 > 0) & (ai > 0)
        scales[i] = float(np.exp(np.median(np.log(a0[ok] / ai[ok])))) if ok.sum() >= min_overlap else 1.0
    parts = []
    for i, c in enumerate(clouds):
        c = c.clone()
        c.point.albedo = c.point.albedo * float(scales[i])
        c.point.shading = c.point.shading * float(1.0 / scales[i])
        share = np.zeros((c.point.positions.shape[0], f), np.float32)
        share[:, i] = 1.0
        c.point.frames = o3d.core.Tensor(share)
        parts.append(c)
        down[i] = _downsampled(c, voxel_size)
    merged = parts[0]
    for c in parts[1:]:
        merged = merged.append(c)
    return FusedCloud(_downsampled(merged, voxel_size), tuple(down), scales, overlap, float(voxel_size))
