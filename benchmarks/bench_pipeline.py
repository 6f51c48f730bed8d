"""The whole pipeline through the CLI on every registered real frame and on synthetic scenes.

For each frame: ``geo-relight decompose`` (timings per stage from scene.json),
then the environment map and three relit views (light from above, left,
front) through the Python API, laid out in one picture per frame.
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
    for view, edits in VIEWS.items():
        img = scene.relight(edits)
        tiles.append((f"light from {view} (x{gain:.1f})", np.clip(img * gain, 0, 1), True))
    env = out_dir / f"pipeline_{name}_envmap.png"
    scene.export_envmap(env)
    tiles.append(("envmap", io.read_color(env), True))
    pic = out_dir / f"pipeline_{name}.png"
    io.write_png8(pic, contact_sheet(tiles, cols=3, tile_width=300).astype(np.float32) / 255.0, srgb=False)
    meta = json.loads((bundle / "scene.json").read_text())
    return meta, pic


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
        meta, pic = res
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
    return "\n".join(
        [
            "## Whole pipeline on the registered real frames (CLI `decompose`)",
            "",
            "Each frame decoded with its manifest format, depth scale and intrinsics, run through"
            " `geo-relight decompose` (refinement on), then relit with a 30 deg cap light of intensity 6 from"
            " above, the left and the front. Seconds per stage (from scene.json); reconstruction error is the"
            " relative RMSE of R*S*H against the input.",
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
