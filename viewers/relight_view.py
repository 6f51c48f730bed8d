"""``geo-relight view DIR``: the cloud lit by the current lighting beside the 2-D relit image.

Layout of the window (default 1280 x 720)::

    +-------------------------+-------------------------+
    |                         |  the relit image (2-D)  |
    |  3-D: the point cloud   |                         |
    |  (or the depth mesh)    +-------------------------+
    |  coloured by the image  | environment | sliders   |
    +-------------------------+-------------------------+

Both panes show one :class:`viewers.frames.Frame`: the 3-D point of pixel
``(u, v)`` has the 2-D image's bytes at ``(u, v)``, and the image is what
``geo-relight relight DIR --edits edits.json`` writes for the current edits
list (the state, :class:`viewers.state.EditState`). An edit updates the VTK
arrays in place (point colours, one texture upload per pane) and renders
once; no actor is rebuilt.

Controls (each calls one method of :class:`RelightViewer`, which tests call
directly):

* drag the yellow sphere: the selected cap light's direction (from the
  pivot (on the ray to the cloud's centre, at 0.6 of its depth) toward the sphere; camera frame);
* ``p`` with the mouse on the cloud: a point light ``point_offset_m`` off
  the surface along the picked point's normal (an ``add_point_light`` edit);
* sliders: radius, intensity, exposure, gamma; the colour preset slider;
* checkboxes: depth mesh instead of points, raw instead of refined normals,
  local instead of global mode (disabled when the library or the bundle
  has no local mode);
* keys: ``a`` add a cap light, ``b`` black out a cap (``remove_light``),
  ``x`` delete the selected edit, ``n`` select the next light, ``z`` undo,
  ``s`` save ``edits.json`` and the relit image.

While the direction or radius is dragged the panes are previews without cast
shadows (a new light geometry is ray cast once, about 1 s at 640 x 480); the
full rendering follows when the drag ends.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from ._vtk import fit_image_camera, has_display, image_quad, new_texture, plotter, set_image, write_screenshot
from .frames import Frames
from .state import CAP_TYPES, COLOR_PRESETS, EditState, ViewerConfig

__all__ = ["RelightViewer", "DEFAULT_EDITS", "build_viewer", "view"]

log = logging.getLogger(__name__)

#: The light a screenshot gets when no edits are given (the README's first relight example).
DEFAULT_EDITS = [{"type": "add_light", "direction": [0.0, -1.0, 0.3], "radius_deg": 30.0, "intensity": 6.0}]

_BG_3D = (0.10, 0.10, 0.12)
_KEYS_HELP = "a add light  b black out  x delete  n next  z undo  s save  p pick point light"


def _wrap(text: str, width: int) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(text, width)) if text else ""


class RelightViewer:
    """The relighting viewer over one scene (build it, then :meth:`show` or :meth:`screenshot`).

    Parameters
    ----------
    scene : geo_relight.scene.Scene
        A full bundle (:meth:`geo_relight.scene.Scene.load`).
    edits : list of dict, optional
        Initial edits list (e.g. a loaded edits file).
    base_dir : path-like, optional
        Folder that relative ``envmap`` paths are resolved against.
    config : viewers.state.ViewerConfig, optional
    window_size : (int, int)
        Pixels; the 3-D pane is the left half, the 2-D image the top right.
    off_screen : bool, optional
        Default: off-screen when there is no display or ``PYVISTA_OFF_SCREEN``
        is ``true``.
    stride : int, optional
        Draw every ``stride``-th pixel's point (:class:`viewers.frames.Frames`;
        default: at most 80 k points).
    mesh : bool
        Start with the depth mesh instead of the points.
    save_edits, save_image : path-like
        Where key ``s`` writes the edits list and the relit image
        (``.png`` / ``.npy`` / ``.exr``). Files that existed before are
        replaced only with ``overwrite``; files this viewer wrote, always.
    overwrite : bool
    bundle : path-like, optional
        The bundle's folder (named in the reproduce command shown after a save).

    Attributes
    ----------
    plotter : pyvista.Plotter
    state : viewers.state.EditState
    frames : viewers.frames.Frames
    frame : viewers.frames.Frame
        What the panes show now.
    status : str
        The status line (errors, skipped edits, what was saved).
    last_update_s : float
        Wall time of the last :meth:`update` (render of both panes included).
    """

    def __init__(self, scene, *, edits=(), base_dir=None, config: ViewerConfig | None = None,
                 window_size=(1280, 720), off_screen: bool | None = None, stride: int | None = None, mesh: bool = False,
                 save_edits="edits.json", save_image="relit.png", overwrite: bool = False, bundle=None,
                 mode: str = "global"):
        self.frames = Frames(scene, base_dir=base_dir, stride=stride)
        if mode not in ("global", "local"):
            raise ValueError(f"mode must be 'global' or 'local', got {mode!r}")
        if mode == "local" and not self.frames.local_mode()[0]:
            raise ValueError(f"local mode is unavailable: {self.frames.local_mode()[1]}")
        self.state = EditState(edits, config)
        self.scene = scene
        self.bundle = None if bundle is None else Path(bundle)
        self.raw = False
        self.mode = mode
        self.show_mesh = bool(mesh)
        self.save_edits = Path(save_edits)
        self.save_image = Path(save_image)
        self.overwrite = bool(overwrite)
        self._written: set[Path] = set()
        self.status = ""
        self.frame = None
        self.last_update_s = float("nan")
        self._dragging = False
        self._shown = False
        self._kdtree: dict = {}
        self.window_size = tuple(int(v) for v in window_size)
        self._building = True  # pyvista calls slider callbacks once when it creates them: ignored
        self._build(off_screen)
        self._building = False
        self.update()

    # ---- construction -------------------------------------------------------------------------------

    def _build(self, off_screen) -> None:
        import pyvista as pv

        p = plotter(off_screen=off_screen, window_size=self.window_size, shape=(2, 2),
                    groups=[(np.s_[:], 0)], row_weights=[2, 1], border=False)
        self.plotter = p
        h, w = self.frames.shape
        blank = np.zeros((h, w, 3), np.uint8)

        # --- left: the 3-D pane
        p.subplot(0, 0)
        p.set_background(_BG_3D)
        self._clouds: dict[bool, tuple] = {}  # refined -> (PolyData, actor)
        self._meshes: dict[bool, tuple] = {}
        self._ensure_geometry()
        g = self.frames.geometry(True)
        centre = np.median(g.points, axis=0)
        extent = float(np.linalg.norm(np.percentile(g.points, 95, axis=0) - np.percentile(g.points, 5, axis=0)))
        self._pivot = 0.6 * centre.astype(np.float64)  # in front of the scene, where the handle stays visible
        self._handle_r = 0.22 * max(extent, 1e-3)
        self._line = pv.Line(self._pivot, self._handle_pos())
        p.add_mesh(self._line, color="yellow", line_width=2, pickable=False, name="direction_line")
        self._markers = pv.PolyData(np.zeros((0, 3), np.float32))
        self._marker_actor = None
        self._sphere = p.add_sphere_widget(self.on_direction_widget, center=self._handle_pos(),
                                           radius=0.03 * max(extent, 1e-3), color="yellow", selected_color="orange",
                                           theta_resolution=12, phi_resolution=12,
                                           interaction_event="always", test_callback=False)
        self._sphere.AddObserver("EndInteractionEvent", lambda *_: self.end_drag())
        self._camera_3d(centre)
        H = self.window_size[1]  # noqa: N806 - the pane height in pixels
        p.add_text(_KEYS_HELP, position=(8, H - 18), font_size=8, color="lightgray", name="keys")
        self._text_edits = p.add_text("", position=(8, H - 34), font_size=8, color="white", name="edits")
        self._text_edits.prop.SetVerticalJustificationToTop()
        self._text_status = p.add_text("", position=(8, 8), font_size=8, color="khaki", name="status")
        self._add_checkboxes()
        try:
            p.enable_point_picking(callback=self.on_pick, show_message=False, left_clicking=False,
                                   show_point=False, use_picker=False, picker="point")
        except Exception as exc:  # noqa: BLE001 - picking is a convenience; the viewer works without it
            log.warning("point picking unavailable: %s", exc)

        # --- top right: the relit image
        p.subplot(0, 1)
        p.set_background("black")
        self._img_tex = new_texture(blank)
        p.add_mesh(image_quad(w, h), texture=self._img_tex, lighting=False, pickable=False, name="image")
        fit_image_camera(p.renderer, w, h)
        p.renderer.camera_set = True

        # --- bottom right: the environment and the sliders
        p.subplot(1, 1)
        p.set_background((0.05, 0.05, 0.06))
        s = self.frames.env_size
        self._env_tex = new_texture(np.zeros((3 * s, 4 * s, 3), np.uint8))
        p.add_mesh(image_quad(4 * s, 3 * s), texture=self._env_tex, lighting=False, pickable=False, name="env")
        fit_image_camera(p.renderer, 4 * s, 3 * s, pad=1.12, align="left")
        p.renderer.camera_set = True
        p.add_text("environment: caps yellow add, cyan remove, magenta selected", position=(6, 6),
                   font_size=7, color="lightgray", name="env_title")
        self._add_sliders()
        p.subplot(0, 0)
        for key, fn in (("a", self.key_add_light), ("b", self.key_remove_light), ("x", self.key_delete),
                        ("n", self.key_next), ("z", self.key_undo), ("s", self.key_save)):
            p.add_key_event(key, fn)

    def _camera_3d(self, centre) -> None:
        """Start at the photo's camera, looking at the cloud's centre, then turned 20 degrees to show depth."""
        cam = self.plotter.renderer.GetActiveCamera()
        intr = self.scene.intrinsics
        vx0, vy0, vx1, vy1 = self.plotter.renderer.GetViewport()
        aspect = (vx1 - vx0) * self.window_size[0] / max((vy1 - vy0) * self.window_size[1], 1)
        half_tan = max(intr.height / 2 / intr.fy, intr.width / 2 / intr.fx / aspect)
        cam.SetViewAngle(float(np.degrees(2 * np.arctan(half_tan))))
        cam.SetPosition(0.0, 0.0, 0.0)
        cam.SetFocalPoint(*map(float, centre))
        cam.SetViewUp(0.0, -1.0, 0.0)
        cam.Azimuth(-20.0)
        cam.Elevation(-10.0)
        cam.OrthogonalizeViewUp()
        self.plotter.renderer.ResetCameraClippingRange()
        self.plotter.renderer.camera_set = True

    def _add_checkboxes(self) -> None:
        p = self.plotter
        size, x, gap = 18, 10, 24
        y0 = 40
        self._checkboxes = {}
        local_ok, local_why = self.frames.local_mode()
        rows = [
            ("mesh", "depth mesh (off: points)", self.on_mesh, self.show_mesh, True, ""),
            ("raw", "raw normals (off: refined)", self.on_raw_normals, self.raw, True, ""),
            ("local", "local mode (off: global)", self.on_local_mode, self.mode == "local", local_ok, local_why),
        ]
        for k, (key, label, cb, value, enabled, why) in enumerate(rows):
            y = y0 + k * gap
            w = p.add_checkbox_button_widget(cb, value=value, position=(x, y), size=size, border_size=2,
                                             color_on="dodgerblue", color_off="dimgray", background_color="white")
            text = label if enabled else f"{label}: unavailable, {why}"
            p.add_text(text, position=(x + size + 6, y + 3), font_size=8,
                       color="white" if enabled else "gray", name=f"cb_{key}")
            if not enabled:
                w.ProcessEventsOff()
            self._checkboxes[key] = w

    def _add_sliders(self) -> None:
        p = self.plotter
        cfg = self.state.config
        common = {"style": "modern", "title_height": 0.06, "slider_width": 0.04, "tube_width": 0.012}
        # coordinates are normalised to the bottom-right pane; the environment cross takes its left 40 %
        x0, x1, x2, x3 = 0.45, 0.70, 0.74, 0.98
        self._sliders = {
            "radius": p.add_slider_widget(self.on_radius, cfg.radius_range, value=self.state.radius_deg,
                                          title="radius (deg)", pointa=(x0, 0.80), pointb=(x1, 0.80),
                                          interaction_event="always", fmt="%.0f", **common),
            "intensity": p.add_slider_widget(self.on_intensity, cfg.intensity_range, value=self.state.intensity,
                                             title="intensity", pointa=(x2, 0.80), pointb=(x3, 0.80),
                                             interaction_event="always", fmt="%.1f", **common),
            "exposure": p.add_slider_widget(self.on_exposure, cfg.exposure_range, value=self.state.exposure,
                                            title="exposure", pointa=(x0, 0.52), pointb=(x1, 0.52),
                                            interaction_event="always", fmt="%.2f", **common),
            "gamma": p.add_slider_widget(self.on_gamma, cfg.gamma_range, value=self.state.gamma, title="gamma",
                                         pointa=(x2, 0.52), pointb=(x3, 0.52), interaction_event="always",
                                         fmt="%.2f", **common),
        }
        for w in self._sliders.values():
            w.GetRepresentation().SetLabelHeight(0.05)
        self._sliders["radius"].AddObserver("EndInteractionEvent", lambda *_: self.end_drag())
        names = list(COLOR_PRESETS)
        self._presets = names
        value = names.index(self.state.color_name) if self.state.color_name in names else 0
        self._sliders["color"] = p.add_text_slider_widget(self.on_color_preset, names, value=value,
                                                          pointa=(x0, 0.22), pointb=(x3, 0.22),
                                                          interaction_event="end", style="modern")
        self._sliders["color"].GetRepresentation().SetTitleHeight(0.05)

    def _ensure_geometry(self) -> None:
        """Create (once) the actor of the geometry now shown and hide the others."""
        import pyvista as pv

        p = self.plotter
        refined = not self.raw
        table = self._meshes if self.show_mesh else self._clouds
        if refined not in table:
            p.subplot(0, 0)
            if self.show_mesh:
                verts, tris, _ = self.frames.mesh(refined)
                faces = np.hstack([np.full((len(tris), 1), 3, np.int64), tris]).ravel()
                data = pv.PolyData(verts, faces=faces)
                data.point_data["rgb"] = np.zeros((len(verts), 3), np.uint8)
            else:
                g = self.frames.geometry(refined)
                data = pv.PolyData(g.points)
                data.point_data["rgb"] = np.zeros((len(g.points), 3), np.uint8)
            actor = p.add_mesh(data, scalars="rgb", rgb=True, point_size=2,
                               lighting=False, show_scalar_bar=False, pickable=True,
                               name=f"{'mesh' if self.show_mesh else 'cloud'}_{'refined' if refined else 'raw'}")
            table[refined] = (data, actor)
        for t, is_mesh in ((self._clouds, False), (self._meshes, True)):
            for r, (_, actor) in t.items():
                actor.SetVisibility(is_mesh == self.show_mesh and r == refined)

    def _handle_pos(self) -> np.ndarray:
        return self._pivot + self._handle_r * np.asarray(self.state.direction, dtype=np.float64)

    # ---- rendering ----------------------------------------------------------------------------------

    @property
    def current_geometry(self):
        """(pyvista.PolyData, actor) of what the 3-D pane shows now."""
        return (self._meshes if self.show_mesh else self._clouds)[not self.raw]

    def update(self, *, preview: bool = False) -> bool:
        """Re-render both panes for the current edits list; False (status set) if it could not be rendered."""
        t0 = time.perf_counter()
        st = self.state
        try:
            frame = self.frames.render(st.edits, preview=preview, raw=self.raw, mode=self.mode, selected=st.selected)
        except ValueError as exc:
            self.status = f"not rendered: {exc}"
            self._refresh_text()
            self._render()
            self.last_update_s = time.perf_counter() - t0
            return False
        self.frame = frame
        data, _ = self.current_geometry
        rgb = data.point_data["rgb"]
        self.frames.point_colors(frame, refined=not self.raw, out=rgb, mesh=self.show_mesh)
        rgb.VTKObject.Modified()
        set_image(self._img_tex, frame.rgb8)
        set_image(self._env_tex, frame.env8)
        self._update_lights()
        notes = []
        if frame.skipped:
            notes += [f"edit {i} kept but not rendered: {msg}" for i, msg in frame.skipped]
        if preview:
            notes.append("preview without cast shadows (release to render them)")
        if self.raw:
            notes.append("relit with the raw normals (the CLI and a save use the refined ones)")
        self.status = "; ".join(notes) if notes else self.status
        self._refresh_text()
        self._render()
        self.last_update_s = time.perf_counter() - t0
        return True

    def _render(self) -> None:
        p = self.plotter
        if p.render_window is None:
            return
        p.render_window.Render()  # Plotter.render() skips until the window was first shown

    def _update_lights(self) -> None:
        """The direction handle and line, and one marker per point light (a small PolyData, rebuilt)."""
        import pyvista as pv

        st = self.state
        sel = st.selected_edit
        if sel is not None and sel["type"] in CAP_TYPES:
            st.adopt({"direction": sel["direction"]})
        pos = self._handle_pos()
        self._sphere.SetCenter(*map(float, pos))
        self._line.points[1] = pos
        self._line.Modified()
        lights = [e for e in st.ops if e["type"] == "add_point_light"]
        p = self.plotter
        if self._marker_actor is not None:
            p.remove_actor(self._marker_actor, render=False)
            self._marker_actor = None
        if lights:
            pts = np.asarray([e["position"] for e in lights], dtype=np.float32)
            cols = np.asarray([np.clip(np.asarray(e.get("color", (1, 1, 1))) * 255, 0, 255) for e in lights],
                              dtype=np.uint8)
            self._markers = pv.PolyData(pts)
            self._markers.point_data["rgb"] = cols
            p.subplot(0, 0)
            self._marker_actor = p.add_mesh(self._markers, scalars="rgb", rgb=True, point_size=14,
                                            render_points_as_spheres=True, lighting=False, pickable=False,
                                            show_scalar_bar=False, name="point_lights", reset_camera=False)

    def _refresh_text(self) -> None:
        self._text_edits.SetInput(self.state.describe())
        self._text_status.SetInput(_wrap(self.status, 110))

    def _sync_widgets(self) -> None:
        """Move the sliders to the selected light's values (after undo, delete, next)."""
        st = self.state
        for key, v in (("radius", st.radius_deg), ("intensity", st.intensity), ("exposure", st.exposure),
                       ("gamma", st.gamma)):
            self._sliders[key].GetRepresentation().SetValue(float(v))
        if st.color_name in self._presets:
            rep = self._sliders["color"].GetRepresentation()
            rep.SetValue(float(self._presets.index(st.color_name)))
            rep.SetTitleText(st.color_name)

    # ---- callbacks (widgets, keys, picking) ------------------------------------------------------------

    def _changed(self, changed: bool, *, preview: bool = False) -> bool:
        if changed and not self._building:
            self.status = ""
            self.update(preview=preview)
        return changed

    def on_direction_widget(self, center) -> bool:
        """Direction widget moved to ``center``: the selected cap points from the pivot toward it."""
        d = np.asarray(center, dtype=np.float64) - self._pivot
        if not np.linalg.norm(d) > 0:
            return False
        self._dragging = True
        changed = self.state.set_direction(d)
        if not changed:  # no cap selected: only the handle's line follows (the next light's direction)
            self._line.points[1] = self._handle_pos()
            self._line.Modified()
            self._render()
        return self._changed(changed, preview=True)

    def on_radius(self, value) -> bool:
        """Radius slider (degrees); a preview while dragged."""
        if self._building:
            return False
        self._dragging = True
        return self._changed(self.state.set_radius(value), preview=True)

    def end_drag(self) -> bool:
        """A drag of the direction widget or the radius slider ended: render with cast shadows."""
        was, self._dragging = self._dragging, False
        if was and self.frame is not None and self.frame.preview:
            return self.update()
        return False

    def on_intensity(self, value) -> bool:
        """Intensity slider (multiples of the environment's mean radiance for cap lights)."""
        if self._building:
            return False
        return self._changed(self.state.set_intensity(value))

    def on_exposure(self, value) -> bool:
        """Exposure slider (the trailing ``exposure`` edit's gain)."""
        if self._building:
            return False
        return self._changed(self.state.set_exposure(value))

    def on_gamma(self, value) -> bool:
        """Gamma slider (the trailing ``gamma`` edit)."""
        if self._building:
            return False
        return self._changed(self.state.set_gamma(value))

    def on_color_preset(self, name) -> bool:
        """Colour preset slider: a name of :data:`viewers.state.COLOR_PRESETS`."""
        if self._building:
            return False
        return self._changed(self.state.set_color(name))

    def on_mesh(self, flag) -> bool:
        """Checkbox: the depth mesh instead of the point cloud."""
        self.show_mesh = bool(flag)
        self._ensure_geometry()
        return self.update()

    def on_raw_normals(self, flag) -> bool:
        """Checkbox: geometry and relighting with the raw instead of the refined depth and normals."""
        ok, why = self.frames.raw_normals()
        if flag and not ok:
            self.status = why
            self._refresh_text()
            return False
        self.raw = bool(flag)
        self._ensure_geometry()
        return self.update()

    def on_local_mode(self, flag) -> bool:
        """Checkbox: local (per-segment) instead of global relighting, when the library and bundle have it."""
        ok, why = self.frames.local_mode()
        if flag and not ok:
            self.status = f"local mode unavailable: {why}"
            self._refresh_text()
            self._render()
            return False
        self.mode = "local" if flag else "global"
        return self.update()

    def on_pick(self, point, *_):
        """Picking: a point light off the nearest drawn point of the cloud, along that point's normal.

        Returns the new ``add_point_light`` edit (or None when nothing usable was picked).
        """
        from scipy.spatial import cKDTree

        if point is None:
            return None
        refined = not self.raw
        g = self.frames.geometry(refined)
        tree = self._kdtree.get(refined)
        if tree is None:
            tree = self._kdtree[refined] = cKDTree(g.points)
        _, i = tree.query(np.asarray(point, dtype=np.float64).reshape(3))
        try:
            edit = self.state.place_point_light(g.points[i], g.normals[i])
        except ValueError as exc:
            self.status = f"no point light placed: {exc}"
            self._refresh_text()
            self._render()
            return None
        self.status = ""
        self.update()
        return edit

    def key_add_light(self) -> bool:
        """Key a."""
        changed = self.state.add_light()
        self._sync_widgets()
        return self._changed(changed)

    def key_remove_light(self) -> bool:
        """Key b: a ``remove_light`` cap at the widget's direction and radius."""
        return self._changed(self.state.add_remove_light())

    def key_delete(self) -> bool:
        """Key x: delete the selected edit."""
        changed = self.state.delete_selected()
        self._sync_widgets()
        return self._changed(changed)

    def key_next(self) -> bool:
        """Key n: select the next light."""
        self.state.select_next()
        self._sync_widgets()
        return self.update()

    def key_undo(self) -> bool:
        """Key z."""
        changed = self.state.undo()
        self._sync_widgets()
        return self._changed(changed)

    def key_save(self) -> tuple[Path, Path] | None:
        """Key s: :meth:`save`, with errors shown in the status line."""
        try:
            return self.save()
        except ValueError as exc:
            self.status = f"not saved: {exc}"
            self._refresh_text()
            self._render()
            return None

    # ---- outputs ----------------------------------------------------------------------------------------

    def save(self, edits_path=None, image_path=None) -> tuple[Path, Path]:
        """Write the edits list and the relit image as ``geo-relight relight DIR --edits`` renders them.

        The image is rendered again if the panes show a preview or the raw
        normals, so that the file is always the CLI's. Both files are written
        atomically; an existing file the viewer did not write needs
        ``overwrite``.

        Returns
        -------
        (edits_path, image_path) : (Path, Path)
        """
        from geo_relight.io import write_image
        from geo_relight.outputs import atomic_file, check_output_file

        ep = Path(edits_path) if edits_path is not None else self.save_edits
        ip = Path(image_path) if image_path is not None else self.save_image
        if ip.suffix.lower() not in (".png", ".npy", ".exr"):
            raise ValueError(f"image {ip}: extension must be .png, .npy or .exr, got {ip.suffix or 'none'!r}")
        if ep.suffix.lower() != ".json":
            raise ValueError(f"edits file {ep}: extension must be .json, got {ep.suffix or 'none'!r}")
        for q in (ep, ip):
            check_output_file(q, overwrite=self.overwrite or q.resolve() in self._written)
        frame = self.frame
        edits = self.state.edits
        if frame is None or frame.preview or frame.raw_normals:
            frame = self.frames.render(edits, mode=self.mode)
        if frame.skipped:
            i, msg = frame.skipped[0]
            raise ValueError(f"edit {i} cannot be rendered by this geo_relight ({msg}); the edits list is kept, "
                             "nothing was written")
        text = self.state.to_json()
        atomic_file(ep, lambda t: t.write_text(text), overwrite=True if ep.resolve() in self._written
                    else self.overwrite)
        atomic_file(ip, lambda t: write_image(t, frame.image), overwrite=True if ip.resolve() in self._written
                    else self.overwrite)
        self._written.update({ep.resolve(), ip.resolve()})
        cmd = f"geo-relight relight {self.bundle or 'DIR'} --edits {ep} --out OUT{ip.suffix}"
        if self.mode == "local":
            cmd += " --mode local"
        self.status = f"saved {ep} and {ip} (reproduce: {cmd})"
        self._refresh_text()
        self._render()
        return ep, ip

    def screenshot(self, path=None, *, overwrite: bool = False) -> np.ndarray:
        """The window as (H, W, 3) uint8; written as PNG to ``path`` if given (atomically)."""
        if path is None:
            return np.asarray(self.plotter.screenshot(return_img=True))[..., :3]
        return write_screenshot(self.plotter, path, overwrite=overwrite)

    def show(self) -> None:
        """Open the interactive window (blocks until it is closed)."""
        self.plotter.show(title="geo-relight view")

    def close(self) -> None:
        self.plotter.close()


def build_viewer(bundle, *, edits=None, screenshot: bool = False, **kwargs) -> RelightViewer:
    """A :class:`RelightViewer` over the bundle folder ``bundle`` (not shown).

    ``edits``: a path of an edits JSON (relative ``envmap`` paths resolved
    against its folder, validated here) or a list; ``None`` starts empty, or
    with :data:`DEFAULT_EDITS` when ``screenshot``.
    """

    from geo_relight.scene import Scene

    scene = Scene.load(bundle)
    base = kwargs.pop("base_dir", None)
    if isinstance(edits, (str, Path)):
        from geo_relight.envmap import read_edits_file

        p = Path(edits)
        edits = read_edits_file(p)
        base = p.resolve().parent if base is None else base
        if not isinstance(edits, list):
            raise ValueError(f"edits file {p} must hold a JSON list of operations, got {type(edits).__name__}")
    if edits is None:
        edits = DEFAULT_EDITS if screenshot else []
    if screenshot:
        kwargs.setdefault("off_screen", True)
    elif kwargs.get("off_screen") is None and not has_display():
        raise ValueError("no display for an interactive window: pass --screenshot OUT.png to render off-screen")
    return RelightViewer(scene, edits=edits, base_dir=base, bundle=bundle, **kwargs)


def view(bundle, *, edits=None, screenshot=None, overwrite: bool = False, **kwargs) -> RelightViewer:
    """``geo-relight view``: show the viewer, or write its screenshot and return without showing."""
    v = build_viewer(bundle, edits=edits, screenshot=screenshot is not None, overwrite=overwrite, **kwargs)
    if screenshot is not None:
        v.screenshot(screenshot, overwrite=overwrite)
        v.close()
    else:
        v.show()
    return v
