"""What the relighting viewer's panes show, computed with the 2-D pipeline itself (no VTK here).

One :class:`Frames` per scene turns an edits list into a :class:`Frame`:

* the relit image, rendered by the scene's own
  :class:`geo_relight.relight.Relighter` (:meth:`geo_relight.scene.Scene.relight`),
  so it is the image ``geo-relight relight DIR --edits`` writes;
* its 8-bit sRGB encoding, byte for byte what :func:`geo_relight.io.write_png8`
  stores, which colours both panes: pixel ``(u, v)`` of the 2-D image and
  the 3-D point of that pixel get the same bytes (the cloud is the valid
  pixels in row-major order, :meth:`geo_relight.scene.Scene.cloud`);
* the environment after the edits as a horizontal cube cross, tone mapped
  with the bundle's ``envmap_exposure`` (the ``envmap.png`` export's), with
  the boundary and centre of every cap drawn on it.

Edits this library cannot render (an edit type of a newer version, a missing
envmap file) are skipped, not dropped: the frame lists them with the
library's message and the edits list keeps them.
"""

from __future__ import annotations

import inspect
import logging
import math
import re
from pathlib import Path
from typing import NamedTuple

import numpy as np

__all__ = ["Frame", "CloudGeometry", "Frames", "encode_srgb8", "environment_cross", "auto_stride", "CAP_COLORS",
           "MAX_POINTS"]

log = logging.getLogger(__name__)

#: Colours (RGB uint8) of cap outlines drawn on the environment cross.
CAP_COLORS = {"add_light": (255, 220, 40), "remove_light": (40, 220, 255), "selected": (255, 60, 200)}
_EDIT_INDEX = re.compile(r"^edit (\d+)\b")
#: Default budget of drawn points (:func:`auto_stride`).
MAX_POINTS = 80_000


def auto_stride(n_points: int, max_points: int = MAX_POINTS) -> int:
    """Smallest pixel stride that draws at most ``max_points`` of ``n_points`` (1 at 320 x 240, 2 at 640 x 480)."""
    return max(1, math.ceil(math.sqrt(max(int(n_points), 1) / max_points)))


def encode_srgb8(image: np.ndarray) -> np.ndarray:
    """Linear RGB -> (H, W, 3) uint8 sRGB, clipped: exactly the bytes :func:`geo_relight.io.write_png8` writes."""
    from geo_relight.io import linear_to_srgb

    return np.round(linear_to_srgb(image) * 255.0).astype(np.uint8)


class CloudGeometry(NamedTuple):
    """The points the 3-D pane draws.

    Attributes
    ----------
    points : (N, 3) float32
        Camera-frame positions, metres.
    normals : (N, 3) float32
        Unit normals (raw or refined, as the geometry).
    pixels : (N,) int64
        Flat pixel index ``v * W + u`` of each point (row-major, increasing).
    """

    points: np.ndarray
    normals: np.ndarray
    pixels: np.ndarray


class Frame(NamedTuple):
    """One rendering of an edits list.

    Attributes
    ----------
    image : (H, W, 3) float32
        Linear relit image.
    rgb8 : (H, W, 3) uint8
        :func:`encode_srgb8` of ``image``.
    env8 : (3 s, 4 s, 3) uint8
        The environment cross with the caps drawn (:func:`environment_cross`).
    skipped : list of (int, str)
        Index in the edits list and the library's message, of each edit left out.
    preview : bool
        Rendered without cast shadows (while a light is dragged).
    mode : str
        ``'global'`` or ``'local'``.
    raw_normals : bool
        Relit with the raw normals (not what the CLI renders).
    """

    image: np.ndarray
    rgb8: np.ndarray
    env8: np.ndarray
    skipped: list
    preview: bool
    mode: str
    raw_normals: bool


def _cap_outline_masks(size: int):
    from geo_relight.envmap import cube_directions, cube_to_cross

    dirs = cube_to_cross(cube_directions(size).astype(np.float32))
    inside = cube_to_cross(np.ones((6, size, size, 1), np.float32))[..., 0] > 0
    return dirs, inside


def environment_cross(radiance_sh: np.ndarray, caps=(), *, exposure: float, size: int = 32,
                      selected: int | None = None) -> np.ndarray:
    """The environment as an 8-bit horizontal cross with cap outlines (the viewer's environment pane).

    Parameters
    ----------
    radiance_sh : (9, 3) float
        Radiance SH of the environment (camera frame).
    caps : iterable of (index, dict)
        ``add_light`` / ``remove_light`` edits to outline (others are ignored);
        the ``index`` equal to ``selected`` gets its own colour.
    exposure : float
        Tone-mapping scale, the bundle's ``envmap_exposure`` (so the pane looks
        like ``envmap.png``).
    size : int
        Cube face side, texels.
    selected : int, optional

    Returns
    -------
    cross : (3 size, 4 size, 3) uint8
        sRGB of ``clip(exposure * L)``, unused cells black; each cap's
        boundary (angle ``radius_deg`` from its direction, a band of about one
        texel) and centre (within 1.5 texels) drawn in :data:`CAP_COLORS`.
    """
    from geo_relight.envmap import cube_to_cross, render_cube

    faces = render_cube(np.asarray(radiance_sh, dtype=np.float64), size) * np.float32(exposure)
    img = encode_srgb8(cube_to_cross(faces))
    dirs, inside = _cap_outline_masks(size)
    img[~inside] = 0
    texel_deg = 90.0 / size
    for i, e in caps:
        if e.get("type") not in ("add_light", "remove_light"):
            continue
        d = np.asarray(e["direction"], dtype=np.float32)
        d = d / max(float(np.linalg.norm(d)), 1e-12)
        ang = np.degrees(np.arccos(np.clip(dirs @ d, -1.0, 1.0)))
        ring = (np.abs(ang - float(e["radius_deg"])) <= 0.75 * texel_deg) | (ang <= 1.5 * texel_deg)
        color = CAP_COLORS["selected"] if i == selected else CAP_COLORS[e["type"]]
        img[ring & inside] = color
    return img


class Frames:
    """Render edits lists of one scene for the viewer's panes.

    Parameters
    ----------
    scene : geo_relight.scene.Scene
        A full bundle (reflectance, shading, detail, SH).
    base_dir : path-like, optional
        Folder that relative ``envmap`` paths of the edits are resolved
        against (the edits file's folder).
    env_size : int
        Cube face side of the environment pane, texels.
    stride : int, optional
        Draw every ``stride``-th pixel's point (and mesh vertex) in both
        directions; 1 draws every valid pixel. A display subsample only: the
        drawn points keep the colour of their own pixel in the
        full-resolution image. Default :func:`auto_stride` (at most
        :data:`MAX_POINTS` points: a software renderer draws 300 k points in
        60-200 ms, see ``benchmarks/bench_viewer.py``).
    """

    def __init__(self, scene, *, base_dir=None, env_size: int = 32, stride: int | None = None):
        if stride is None:
            stride = auto_stride(int(np.count_nonzero(scene.mask)))
        if int(stride) != stride or stride < 1:
            raise ValueError(f"stride must be an integer >= 1, got {stride!r}")
        if int(env_size) != env_size or env_size < 4:
            raise ValueError(f"env_size must be an integer >= 4 texels, got {env_size!r}")
        self.scene = scene
        self.relighter = scene.relighter  # raises if the bundle lacks the decomposition; fixes envmap_exposure
        self.base_dir = None if base_dir is None else Path(base_dir)
        self.env_size = int(env_size)
        self.stride = int(stride)
        self.shape = tuple(scene.mask.shape)
        self._geometry: dict[bool, CloudGeometry] = {}
        self._mesh: dict[bool, tuple] = {}
        self._raw_relighter = None
        self._raw_error: str | None = None

    # ---- geometry ---------------------------------------------------------------------------------

    def geometry(self, refined: bool = True) -> CloudGeometry:
        """The drawn points of the refined (default) or raw depth and normals (cached)."""
        got = self._geometry.get(bool(refined))
        if got is None:
            s = self.scene
            cloud = s.cloud(refined=refined)
            depth = s.depth if refined else s.depth_raw
            valid = s.mask & np.isfinite(depth) & (depth > 0)  # depth_to_cloud's rule: point i = argwhere(...)[i]
            pixels = np.flatnonzero(valid)
            pts = np.asarray(cloud.points, dtype=np.float32)
            nrm = np.asarray(cloud.normals, dtype=np.float32)
            if len(pts) != len(pixels):
                raise ValueError(f"cloud has {len(pts)} points but the mask {len(pixels)} valid pixels")
            if self.stride > 1:
                h, w = self.shape
                grid = np.zeros((h, w), bool)
                grid[:: self.stride, :: self.stride] = True
                keep = grid.reshape(-1)[pixels]
                pts, nrm, pixels = pts[keep], nrm[keep], pixels[keep]
            got = self._geometry[bool(refined)] = CloudGeometry(pts, nrm, pixels.astype(np.int64))
        return got

    def mesh(self, refined: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The depth mesh drawn: (V, 3) float32 vertices, (M, 3) int64 triangles, (V,) int64 pixel of each vertex.

        :meth:`geometry.depth_to_mesh <geo_relight.scene.Scene.mesh>` of the
        depth sampled every ``stride`` pixels (vertex ``(i, j)`` is pixel
        ``(j stride, i stride)``, at its exact position); cached.
        """
        got = self._mesh.get(bool(refined))
        if got is None:
            s, st = self.scene, self.stride
            if st == 1:
                m = s.mesh(refined=refined)
            else:
                from dataclasses import replace

                from geo_relight.geometry import depth_to_mesh

                depth = (s.depth if refined else s.depth_raw)[::st, ::st]
                it = s.intrinsics
                it = replace(it, width=depth.shape[1], height=depth.shape[0], fx=it.fx / st, fy=it.fy / st,
                             cx=it.cx / st, cy=it.cy / st)  # pixel j*st keeps its ray: (j st - cx) / fx
                m = depth_to_mesh(depth, s.mask[::st, ::st], it)
            h, w = self.shape
            rows, cols = np.arange(0, h, st), np.arange(0, w, st)
            pixels = (rows[:, None] * w + cols[None, :]).reshape(-1).astype(np.int64)
            got = self._mesh[bool(refined)] = (np.asarray(m.vertices, dtype=np.float32),
                                               np.asarray(m.triangles, dtype=np.int64), pixels)
        return got

    # ---- what can be rendered -----------------------------------------------------------------------

    def local_mode(self) -> tuple[bool, str]:
        """(available, reason): whether this library and bundle relight in local (per-segment) mode."""
        if "mode" not in inspect.signature(self.scene.relight).parameters:
            return False, "this geo_relight has no local mode"
        if getattr(self.scene, "segments", None) is None:
            return False, "the bundle has no segments (segments.npy)"
        return True, ""

    def raw_normals(self) -> tuple[bool, str]:
        """(available, reason) of relighting with the raw normals (a second Relighter, built on first use)."""
        if self._raw_error is not None:
            return False, self._raw_error
        return True, ""

    def _raw(self):
        if self._raw_relighter is None:
            from geo_relight.relight import Relighter

            s = self.scene
            try:
                self._raw_relighter = Relighter(
                    s.reflectance, s.shading, s.detail, s.normals_raw, s.mask, s.irradiance, shadow=s.shadow,
                    depth=s.depth_raw, intrinsics=s.intrinsics, envmap_exposure=s.meta["envmap_exposure"])
            except (TypeError, ValueError) as exc:
                self._raw_error = f"cannot relight with the raw normals: {exc}"
                raise ValueError(self._raw_error) from None
        return self._raw_relighter

    # ---- rendering ------------------------------------------------------------------------------------

    def _render_fn(self, preview: bool, raw: bool, mode: str):
        if mode not in ("global", "local"):
            raise ValueError(f"mode must be 'global' or 'local', got {mode!r}")
        kw = {}
        if mode == "local":
            ok, why = self.local_mode()
            if not ok:
                raise ValueError(why)
            kw["mode"] = "local"
        if raw:
            r = self._raw()
            return lambda e: r.render(e, base_dir=self.base_dir, cast_shadows=False if preview else None, **kw)
        if preview and not kw:
            return lambda e: self.relighter.render(e, base_dir=self.base_dir, cast_shadows=False)
        # exactly what `geo-relight relight DIR --edits` calls
        return lambda e: self.scene.relight(e, base_dir=self.base_dir, **kw)

    def render(self, edits, *, preview: bool = False, raw: bool = False, mode: str = "global",
               selected: int | None = None) -> Frame:
        """Render ``edits`` for both panes, skipping the edits the library cannot render.

        Parameters
        ----------
        edits : list of dict
        preview : bool
            Without cast shadows (no ray casting: fast while a light is
            dragged); ``False`` renders what the CLI renders.
        raw : bool
            Relight with the raw normals (a separate Relighter; the CLI always
            uses the refined ones).
        mode : {'global', 'local'}
        selected : int, optional
            Index of the selected edit (outlined in its own colour).

        Returns
        -------
        Frame
        """
        edits = list(edits)
        fn = self._render_fn(preview, raw, mode)
        active = list(range(len(edits)))
        skipped: list[tuple[int, str]] = []
        while True:
            try:
                image = fn([edits[i] for i in active])
                break
            except ValueError as exc:  # "edit 3 (add_point_light): unknown type ..." names the edit
                m = _EDIT_INDEX.match(str(exc))
                if m is None or int(m.group(1)) >= len(active):
                    raise
                j = active.pop(int(m.group(1)))
                skipped.append((j, str(exc)))
                log.info("edit %d not rendered: %s", j, exc)
        rendered = [edits[i] for i in active]
        env = self.relighter.environment(rendered, base_dir=self.base_dir)
        env8 = environment_cross(env, [(i, edits[i]) for i in active], exposure=self.scene.meta["envmap_exposure"],
                                 size=self.env_size, selected=selected)
        return Frame(image, encode_srgb8(image), env8, sorted(skipped), bool(preview), mode, bool(raw))

    def point_colors(self, frame: Frame, refined: bool = True, out: np.ndarray | None = None, *,
                     mesh: bool = False) -> np.ndarray:
        """(N, 3) uint8 colours of :meth:`geometry`'s points (or :meth:`mesh`'s vertices): their pixels' bytes."""
        flat = frame.rgb8.reshape(-1, 3)
        pixels = self.mesh(refined)[2] if mesh else self.geometry(refined).pixels
        return np.take(flat, pixels, axis=0, out=out)
