"""``geo-relight compare-normals DIR``: raw vs refined normals in 3-D, and where they differ.

Three panes with linked cameras::

    | raw: cloud of the raw depth,  | refined: cloud of the refined | angle between the two normals |
    | coloured (n + 1) / 2          | depth, coloured (n + 1) / 2   | per point, with a colour bar  |

Optional normal glyphs (arrows) on a regular subsample of each cloud. The
histogram of the per-point angles is returned (:meth:`NormalComparison.histogram_text`)
and printed by the CLI.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from ._vtk import plotter, write_screenshot

__all__ = ["HISTOGRAM_BINS_DEG", "angular_difference", "NormalComparison", "build_comparison", "compare_normals"]

#: Bin edges (degrees) of the printed histogram.
HISTOGRAM_BINS_DEG = (0.0, 1.0, 2.0, 5.0, 10.0, 20.0, 30.0, 45.0, 90.0, 180.0)
#: Upper end of the angle colour bar, degrees (larger angles saturate).
ANGLE_CLIM_DEG = 45.0


def angular_difference(normals_a: np.ndarray, normals_b: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Angle between two normal fields at every pixel, in degrees.

    Parameters
    ----------
    normals_a, normals_b : (H, W, 3) float
        Normals (need not be unit); zero where invalid.
    mask : (H, W) bool, optional

    Returns
    -------
    angle : (H, W) float32
        ``arccos(a . b / (|a| |b|))`` in [0, 180]; NaN where either normal is
        zero or outside ``mask``.
    """
    a = np.asarray(normals_a, dtype=np.float64)
    b = np.asarray(normals_b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"normal fields must both be (H, W, 3), got {a.shape} and {b.shape}")
    na, nb = np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1)
    ok = (na > 0.5) & (nb > 0.5) & np.all(np.isfinite(a), -1) & np.all(np.isfinite(b), -1)
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != a.shape[:2]:
            raise ValueError(f"mask must have shape {a.shape[:2]}, got {m.shape}")
        ok &= m
    cos = np.sum(a * b, -1) / np.where(ok, na * nb, 1.0)
    ang = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return np.where(ok, ang, np.nan).astype(np.float32)


class NormalComparison(NamedTuple):
    """Result of :func:`build_comparison`.

    Attributes
    ----------
    plotter : pyvista.Plotter
        Three panes (raw, refined, angle), cameras linked; not shown.
    angles_deg : (N,) float32
        Angle between raw and refined normal at each compared point (valid
        pixels where both normals exist, row-major).
    pixels : (N,) int64
        Flat pixel index of each compared point.
    counts : (len(HISTOGRAM_BINS_DEG) - 1,) int64
        Histogram of ``angles_deg`` over :data:`HISTOGRAM_BINS_DEG`.
    """

    plotter: object
    angles_deg: np.ndarray
    pixels: np.ndarray
    counts: np.ndarray

    def histogram_text(self, width: int = 40) -> str:
        """The histogram as text, with the median, mean and 95th percentile."""
        a = self.angles_deg
        n = max(len(a), 1)
        lines = [f"angle between raw and refined normals, {len(a)} points: median {np.median(a):.2f} deg, "
                 f"mean {np.mean(a):.2f} deg, 95th percentile {np.percentile(a, 95):.2f} deg"]
        top = max(int(self.counts.max()), 1)
        for lo, hi, c in zip(HISTOGRAM_BINS_DEG[:-1], HISTOGRAM_BINS_DEG[1:], self.counts, strict=True):
            bar = "#" * round(width * int(c) / top)
            lines.append(f"  {lo:5.0f}-{hi:<4.0f} deg {int(c):8d}  {100 * int(c) / n:5.1f} %  {bar}")
        return "\n".join(lines)


def build_comparison(scene, *, glyphs: int = 0, window_size=(1800, 600), off_screen: bool | None = None,
                     point_size: float = 2.0) -> NormalComparison:
    """Build (not show) the three-pane comparison of ``scene``'s raw and refined normals.

    Parameters
    ----------
    scene : geo_relight.scene.Scene
    glyphs : int
        About this many normal arrows per cloud, on a regular pixel grid
        (0: none). Arrow length is 1.5 % of the cloud's extent.
    window_size : (int, int)
    off_screen : bool, optional
    point_size : float

    Returns
    -------
    NormalComparison
    """
    import pyvista as pv

    from geo_relight.viz import normals_to_rgb

    if int(glyphs) != glyphs or glyphs < 0:
        raise ValueError(f"glyphs must be an integer >= 0, got {glyphs!r}")
    ang = angular_difference(scene.normals_raw, scene.normals, scene.mask)
    h, w = scene.mask.shape
    p = plotter(off_screen=off_screen, window_size=window_size, shape=(1, 3), border=True, border_color="gray")
    clouds = {}
    for col, (name, refined) in enumerate((("raw", False), ("refined", True))):
        cloud = scene.cloud(refined=refined)
        depth = scene.depth if refined else scene.depth_raw
        pix = np.flatnonzero(scene.mask & np.isfinite(depth) & (depth > 0))
        pts = np.asarray(cloud.points, dtype=np.float32)
        nrm = np.asarray(cloud.normals, dtype=np.float32)
        data = pv.PolyData(pts)
        data.point_data["rgb"] = np.round(normals_to_rgb(nrm[:, None, :])[:, 0] * 255).astype(np.uint8)
        data.point_data["Normals"] = nrm
        clouds[name] = (data, pix)
        p.subplot(0, col)
        p.add_mesh(data, scalars="rgb", rgb=True, point_size=point_size, lighting=False, show_scalar_bar=False)
        p.add_text(f"{name} normals ({len(pts)} points)", font_size=10, color="white")
        if glyphs:
            step = max(1, int(np.sqrt(len(pts) / glyphs)))
            grid = np.zeros((h, w), bool)
            grid[::step, ::step] = True
            sub = data.extract_points(grid.reshape(-1)[pix], adjacent_cells=False)
            ext = float(np.linalg.norm(np.ptp(pts, axis=0)))
            arrows = sub.glyph(orient="Normals", scale=False, factor=0.015 * ext)
            p.add_mesh(arrows, color="white", lighting=False)
    data, pix = clouds["refined"]
    valid = np.isfinite(ang.reshape(-1)[pix])
    diff = data.extract_points(valid, adjacent_cells=False) if not valid.all() else data.copy()
    angles = ang.reshape(-1)[pix][valid]
    diff.point_data["angle (deg)"] = angles
    p.subplot(0, 2)
    p.add_mesh(diff, scalars="angle (deg)", cmap="magma", clim=(0.0, ANGLE_CLIM_DEG), point_size=point_size,
               lighting=False, scalar_bar_args={"title": "angle raw vs refined (deg)", "color": "white",
                                                "vertical": False, "position_x": 0.2, "position_y": 0.04,
                                                "width": 0.6, "height": 0.06})
    p.add_text("angle between the normals", font_size=10, color="white")
    p.link_views()
    centre = np.median(np.asarray(data.points), axis=0)
    p.camera_position = [(0.0, 0.0, 0.0), tuple(map(float, centre)), (0.0, -1.0, 0.0)]
    p.reset_camera()
    p.camera.azimuth = -25.0
    p.camera.elevation = -10.0
    for r in p.renderers:
        r.camera_set = True  # shared camera: no renderer resets it on the first render
        r.ResetCameraClippingRange()
    counts, _ = np.histogram(angles, bins=HISTOGRAM_BINS_DEG)
    return NormalComparison(p, angles.astype(np.float32), pix[valid].astype(np.int64), counts.astype(np.int64))


def compare_normals(bundle, *, screenshot=None, glyphs: int = 0, window_size=(1800, 600),
                    overwrite: bool = False) -> NormalComparison:
    """``geo-relight compare-normals``: show the comparison, or write its screenshot (off-screen) and return."""
    from geo_relight.scene import Scene

    from ._vtk import has_display

    if screenshot is None and not has_display():
        raise ValueError("no display for an interactive window: pass --screenshot OUT.png to render off-screen")
    res = build_comparison(Scene.load(bundle), glyphs=glyphs, window_size=window_size,
                           off_screen=True if screenshot is not None else None)
    if screenshot is not None:
        write_screenshot(res.plotter, Path(screenshot), overwrite=overwrite)
        res.plotter.close()
    else:
        res.plotter.show(title="geo-relight compare-normals")
    return res
