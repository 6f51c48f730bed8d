"""The whole pipeline through the CLI on every registered real frame and on synthetic scenes.

For each frame: ``geo-relight decompose`` (timings per stage from scene.json),
then the environment map and three relit views (light from above, left,
front) through the Python API, laid out in one picture per frame. The three
relit views are also written at full size, and a second picture shows two
crops at native resolution (issue 13): the window with the most hole border
(pixels without depth next to pixels with it) and the window with the most
smoothly curved surface (refined normals turning by 3-25 degrees over 3 pixels
where the photo is untextured), both chosen by these rules, never by hand.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np

from geo_relight import io, synthetic
from geo_relight.cli import main as cli
from geo_relight.datasets import shared_frames
from geo_relight.scene import Scene
from geo_relight.viz import contact_sheet, display, normals_to_rgb

from .common import EVAL_SEEDS, table

VIEWS = {
    "above": [{"type": "add_light", "direction": [0, -1, 0.3], "radius_deg": 30, "intensity": 6}],
    "left": [{"type": "add_light", "direction": [-1, -0.3, -0.2], "radius_deg": 30, "intensity": 6}],
    "front": [{"type": "add_light", "direction": [0, -0.2, -1], "radius_deg": 30, "intensity": 6}],
}


#: Pixels over which :func:`pick_crops` measures how far the normal turns.
CURVE_BASELINE = 3


def pick_crops(mask: np.ndarray, normals: np.ndarray, size: int, rgb: np.ndarray | None = None) -> dict:
    """Top-left corners of two ``size`` x ``size`` windows: ``hole border`` and ``curved surface``.

    ``hole border``: the most valid/invalid neighbour pairs among windows that are 30-85 % valid (a border
    seen from both sides, not a window inside a hole). ``curved surface``: the most pixels of smooth,
    untextured curvature among windows at least 95 % valid: the refined normal turns by 3-25 degrees over
    ``CURVE_BASELINE`` pixels to the right or below (curved, below a crease), and the photo's log luma
    changes by less than 0.05 per pixel there (a smooth surface, not clutter, whose noisy normals also
    turn). Windows step by ``size / 4``. A window with no such pixel is not returned.
    """
    import cv2

    h, w = mask.shape
    size = int(min(size, h, w))
    m = mask.astype(np.float32)
    border = np.zeros_like(m)
    border[:, 1:] += m[:, 1:] != m[:, :-1]
    border[1:, :] += m[1:, :] != m[:-1, :]
    n = np.asarray(normals, dtype=np.float32)
    k = CURVE_BASELINE
    cos_x = np.clip(np.sum(n[:, k:] * n[:, :-k], axis=2), -1, 1)
    cos_y = np.clip(np.sum(n[k:, :] * n[:-k, :], axis=2), -1, 1)
    turn = np.zeros_like(m)
    turn[:, k:] = np.maximum(turn[:, k:], np.degrees(np.arccos(cos_x)) * (mask[:, k:] & mask[:, :-k]))
    turn[k:, :] = np.maximum(turn[k:, :], np.degrees(np.arccos(cos_y)) * (mask[k:, :] & mask[:-k, :]))
    curved = (turn >= 3.0) & (turn <= 25.0) & mask
    if rgb is not None:
        y = np.log(np.maximum(np.asarray(rgb, dtype=np.float32).mean(axis=2), 1e-4))
        gy, gx = np.gradient(cv2.GaussianBlur(y, (0, 0), 1.0))
        curved &= np.hypot(gx, gy) < 0.05
    curved = curved.astype(np.float32)
    box = {k: cv2.boxFilter(v, -1, (size, size), normalize=True, anchor=(0, 0), borderType=cv2.BORDER_CONSTANT)
           for k, v in (("valid", m), ("border", border), ("curved", curved))}
    step = max(1, size // 4)
    ys, xs = np.arange(0, h - size + 1, step), np.arange(0, w - size + 1, step)
    out = {}
    for label, score, lo, hi in (("hole border", box["border"], 0.30, 0.85),
                                  ("curved surface", box["curved"], 0.95, 1.01)):
        sub = score[np.ix_(ys, xs)]
        ok = (box["valid"][np.ix_(ys, xs)] >= lo) & (box["valid"][np.ix_(ys, xs)] <= hi) & (sub > 0)
        if ok.any():
            i, j = np.unravel_index(np.argmax(np.where(ok, sub, -1.0)), sub.shape)
            out[label] = (int(ys[i]), int(xs[j]))
    return out


def _crops(name, scene, relit: dict, gain: float, out_dir: Path):
    """Native-resolution crops (shown at 2x) of the input and the three relit views; None if none is found."""
    h, w = scene.mask.shape
    size = max(64, w // 4)
    picks = pick_crops(scene.mask, scene.normals, size, scene.rgb)
    if not picks:
        return None
    tiles = []
    for label, (y, x) in picks.items():
        sl = (slice(y, y + size), slice(x, x + size))

        def up(a, sl=sl):
            return np.repeat(np.repeat(a[sl], 2, axis=0), 2, axis=1)

        tiles.append((f"{label} x{x} y{y}: input (x{gain:.1f})", up(np.clip(scene.rgb * gain, 0, 1)), True))
        tiles.append(("valid depth", up(scene.mask.astype(np.float32)), False))
        for view, img in relit.items():
            tiles.append((f"light from {view}", up(np.clip(img * gain, 0, 1)), True))
    pic = out_dir / f"pipeline_{name}_crops.png"
    io.write_png8(pic, contact_sheet(tiles, cols=5, tile_width=2 * size).astype(np.float32) / 255.0, srgb=False)
    return pic


def _frame(name, color, depth, extra, out_dir: Path):
    bundle = out_dir / "bundles" / name
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = cli(["decompose", str(color), str(depth), *extra, "--out", str(bundle), "--quiet"])
    if rc != 0:
        return None
    scene = Scene.load(bundle)
    gain = 0.6 / max(float(np.percentile(scene.rgb, 99)), 1e-6)
    tiles = [
        ("input", scene.rgb, True),
        (
            "normals raw | refined",
            np.concatenate([normals_to_rgb(scene.normals_raw), normals_to_rgb(scene.normals)], 1),
            False,
        ),
        ("reflectance", display(scene.reflectance), True),
        ("shading x shadow", display(scene.shading * scene.shadow), True),
    ]
    relit = {}
    for view, edits in VIEWS.items():
        img = relit[view] = scene.relight(edits)
        tiles.append((f"light from {view} (x{gain:.1f})", np.clip(img * gain, 0, 1), True))
        io.write_png8(out_dir / f"pipeline_{name}_{view}.png", np.clip(img * gain, 0, 1))  # full size, sRGB
    crops = _crops(name, scene, relit, gain, out_dir)
    env = out_dir / f"pipeline_{name}_envmap.png"
    scene.export_envmap(env)
    tiles.append(("envmap", io.read_color(env), True))
    pic = out_dir / f"pipeline_{name}.png"
    io.write_png8(pic, contact_sheet(tiles, cols=3, tile_width=300).astype(np.float32) / 255.0, srgb=False)
    meta = json.loads((bundle / "scene.json").read_text())
    return meta, pic, crops


def run(out_dir: Path) -> str:
    out_dir = Path(out_dir)
    rows, pics = [], []
    jobs = []
    for f in shared_frames():
        fx, fy, cx, cy = f.intrinsics
        extra = ["--intrinsics", f"{fx},{fy},{cx},{cy}", "--depth-format", f.depth_format]
        if f.depth_scale is not None:
            extra += ["--depth-scale", str(f.depth_scale)]
        jobs.append((f.name, f.rgb_path, f.depth_path, extra))
    for seed in EVAL_SEEDS[:1]:
        paths = synthetic.save_scene(
            synthetic.make_room_scene(seed=seed, width=640, height=480), out_dir / f"synthetic_{seed}"
        )
        jobs.append(
            (
                f"synthetic_seed{seed}",
                paths["color"],
                paths["depth"],
                ["--intrinsics", str(paths["intrinsics"])],
            )
        )
    for name, color, depth, extra in jobs:
        res = _frame(name, color, depth, extra, out_dir)
        if res is None:
            rows.append([name, "FAILED", "", "", "", "", "", ""])
            continue
        meta, pic, crops = res
        t = meta["timings_s"]
        rows.append(
            [
                name,
                "ok",
                t["geometry"],
                t.get("refine", 0.0),
                t["intrinsic"],
                t["lighting"],
                sum(t.values()),
                meta["reconstruction_error"],
            ]
        )
        pics.append(f"![{name}]({pic.name})")
        if crops is not None:
            pics.append(f"![{name} crops]({crops.name})")
        pics.append("Full size: " + ", ".join(f"[{v}](pipeline_{name}_{v}.png)" for v in VIEWS))
    return "\n".join(
        [
            "## Whole pipeline on the registered real frames (CLI `decompose`)",
            "",
            "Each frame decoded with its manifest format, depth scale and intrinsics, run through"
            " `geo-relight decompose` (refinement on), then relit with a 30 deg cap light of intensity 6 from"
            " above, the left and the front. Seconds per stage (from scene.json); reconstruction error is the"
            " relative RMSE of R*S*H against the input. Below each frame's sheet: crops at native resolution"
            " (shown at 2x) of its most hole-bordered and its most smoothly curved window (`pick_crops`: chosen"
            " by rule, not by hand), input, valid depth and the three relit views, where facets and blocks"
            " would show; then links to the full-size relit views.",
            "",
            table(
                [
                    "frame",
                    "status",
                    "geometry s",
                    "refine s",
                    "intrinsic s",
                    "lighting s",
                    "total s",
                    "recon err",
                ],
                rows,
            ),
            "",
            *pics,
            "",
        ]
    )
