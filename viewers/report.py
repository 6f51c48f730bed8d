"""``geo-relight report DIR --out report.png``: a labelled contact sheet of one bundle (no VTK).

Rows of four tiles:

1. the input as captured, the input brightened (one display gain, also used
   for the relit views), the raw and the refined depth (one colour scale);
2. the raw and refined normals, the reflectance R, the shading S;
3. the shadow H, the lighting detail, the environment cross (the bundle's
   ``envmap_exposure``), the segments (only when the bundle has them);
4. three relit views (:data:`REPORT_EDITS`), rendered by the bundle's
   relighter as ``geo-relight relight`` would.

A tile whose data the bundle lacks is left out, never faked.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["REPORT_EDITS", "report_tiles", "report_sheet", "write_report"]

#: The relit views of the report (label, edits), in the edits-JSON contract.
REPORT_EDITS = (
    ("relit: light from above", [{"type": "add_light", "direction": [0, -1, 0.3], "radius_deg": 30, "intensity": 6}]),
    ("relit: light from the left",
     [{"type": "add_light", "direction": [-1, -0.3, -0.2], "radius_deg": 30, "intensity": 6}]),
    ("relit: warm light, right",
     [{"type": "add_light", "direction": [0.6, -0.8, 0.0], "radius_deg": 25, "intensity": 8,
       "color": [1.0, 0.8, 0.55]}]),
)


def _depth_tiles(scene) -> list[tuple]:
    import cv2

    both = np.concatenate([scene.depth_raw[scene.mask], scene.depth[scene.mask]])
    lo, hi = (float(v) for v in np.percentile(both, [1, 99]))
    hi = hi if hi > lo else lo + 1e-3
    out = []
    for label, d in (("depth raw", scene.depth_raw), ("depth refined", scene.depth)):
        ok = scene.mask & np.isfinite(d) & (d > 0)
        u8 = np.round(np.clip((np.where(ok, d, lo) - lo) / (hi - lo), 0, 1) * 255).astype(np.uint8)
        rgb = cv2.applyColorMap(u8, cv2.COLORMAP_TURBO)[..., ::-1].astype(np.float32) / 255.0
        rgb[~ok] = 0.0
        out.append((f"{label} ({lo:.2f}-{hi:.2f} m)", rgb, False))
    return out


def _segments_tile(bundle: Path | None, scene) -> tuple | None:
    """The segments tile, from the scene's ``segments`` or the bundle's ``segments.png`` / ``segments.npy``."""
    from geo_relight import io

    seg = getattr(scene, "segments", None)
    if seg is None and bundle is not None:
        if (bundle / "segments.png").is_file():
            return ("segments", io.read_color(bundle / "segments.png"), True)
        if (bundle / "segments.npy").is_file():
            seg = np.load(bundle / "segments.npy")
    if seg is None:
        return None
    lab = np.asarray(seg).astype(np.int64)
    rng = np.random.default_rng(0)
    palette = rng.uniform(0.15, 1.0, size=(int(lab.max(initial=0)) + 2, 3)).astype(np.float32)
    rgb = palette[np.clip(lab, -1, None) + 1]
    rgb[lab < 0] = 0.0
    return (f"segments ({len(np.unique(lab[lab >= 0]))})", rgb, False)


def report_tiles(scene, *, bundle=None) -> list[tuple]:
    """The (label, image, linear) tiles of the report, in order (see the module docstring)."""
    from geo_relight.envmap import cube_to_cross, render_cube
    from geo_relight.viz import display, normals_to_rgb

    missing = [n for n in ("reflectance", "shading", "detail", "irradiance") if getattr(scene, n) is None]
    if missing:
        raise ValueError(f"the bundle has no {', '.join(missing)}: run `geo-relight decompose` in full first")
    hi = float(np.percentile(scene.rgb[scene.mask], 99)) if scene.mask.any() else 0.0
    gain = 1.0 / hi if hi > 0 else 1.0
    tiles = [
        ("input (as captured)", np.clip(scene.rgb, 0, 1), True),
        (f"input x{gain:.1f} (brightened)", np.clip(scene.rgb * gain, 0, 1), True),
        *_depth_tiles(scene),
        ("normals raw", normals_to_rgb(scene.normals_raw), False),
        ("normals refined", normals_to_rgb(scene.normals), False),
        ("reflectance R", display(scene.reflectance), True),
        ("shading S", display(scene.shading), True),
    ]
    if scene.shadow is not None:
        tiles.append(("shadow H", np.clip(scene.shadow, 0, 1), True))
    tiles.append(("lighting detail", display(scene.detail), True))
    env = scene.environment([])  # builds the relighter, which fixes meta["envmap_exposure"]
    cross = cube_to_cross(render_cube(env, 64)) * np.float32(scene.meta["envmap_exposure"])
    tiles.append(("environment (cube cross)", np.clip(cross, 0, 1), True))
    seg = _segments_tile(None if bundle is None else Path(bundle), scene)
    if seg is not None:
        tiles.append(seg)
    while len(tiles) % 4:  # the relit views on a row of their own
        tiles.append(("", np.ones(scene.rgb.shape, np.float32), False))
    relit = [(label, scene.relight(edits)) for label, edits in REPORT_EDITS]
    # the relit views share one display gain of their own (the input's would saturate them)
    hi = float(np.percentile(np.stack([img[scene.mask] for _, img in relit]), 99)) if scene.mask.any() else 0.0
    rgain = 1.0 / hi if hi > 0 else 1.0
    for label, img in relit:
        tiles.append((f"{label} x{rgain:.1f}", np.clip(img * rgain, 0, 1), True))
    return tiles


def report_sheet(scene, *, bundle=None, tile_width: int = 320) -> np.ndarray:
    """The report as an (H, W, 3) uint8 RGB image (:func:`geo_relight.viz.contact_sheet`, four columns)."""
    from geo_relight.viz import contact_sheet

    if int(tile_width) != tile_width or tile_width < 32:
        raise ValueError(f"tile_width must be an integer >= 32 pixels, got {tile_width!r}")
    return contact_sheet(report_tiles(scene, bundle=bundle), cols=4, tile_width=int(tile_width))


def write_report(bundle, out, *, overwrite: bool = False, tile_width: int = 320) -> Path:
    """Write the report of the bundle folder ``bundle`` to the PNG ``out`` (atomically; see outputs.py)."""
    from geo_relight import io
    from geo_relight.outputs import atomic_file, check_output_file
    from geo_relight.scene import Scene

    out = Path(out)
    if out.suffix.lower() != ".png":
        raise ValueError(f"report must be a .png file, got {out.name!r}")
    check_output_file(out, overwrite=overwrite)  # before the work, not after it
    sheet = report_sheet(Scene.load(bundle), bundle=bundle, tile_width=tile_width)
    atomic_file(out, lambda t: io.write_png8(t, sheet.astype(np.float32) / 255.0, srgb=False), overwrite=overwrite)
    return out
