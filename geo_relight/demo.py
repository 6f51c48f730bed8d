"""``geo-relight demo``: the whole pipeline on the embedded synthetic scene.

The "embedded default scene" is generated, not shipped: a seeded synthetic
room from :mod:`geo_relight.synthetic`, captured dim with Kinect-like depth.
The demo writes it as ordinary files, runs the same code path a user's files
take (``Scene.from_files``), relights it, and lays everything out in one
contact sheet.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

__all__ = ["DEMO_EDITS", "run_demo"]

#: Edits shown by the demo, each in the edits-JSON contract.
DEMO_EDITS = {
    "light_from_above": [{"type": "add_light", "direction": [0, -1, 0.3], "radius_deg": 30, "intensity": 6}],
    "light_from_left": [
        {"type": "add_light", "direction": [-1, -0.3, -0.2], "radius_deg": 30, "intensity": 6}
    ],
    "light_from_front": [{"type": "add_light", "direction": [0, -0.2, -1], "radius_deg": 30, "intensity": 6}],
    "warm_light_plus_exposure": [
        {
            "type": "add_light",
            "direction": [0.6, -0.8, 0.0],
            "radius_deg": 25,
            "intensity": 8,
            "color": [1.0, 0.8, 0.55],
        },
        {"type": "exposure", "gain": 2.0},
    ],
    "gamma_0.7": [{"type": "gamma", "gamma": 0.7}],
}


def run_demo(
    out_dir,
    *,
    width: int = 640,
    height: int = 480,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> Path:
    """Generate the default scene, decompose it, relight it, write ``contact_sheet.png``.

    The folder is built under a temporary name and swapped in
    (:func:`geo_relight.outputs.atomic_dir`): ``out_dir`` may exist only as an
    earlier demo output (it has ``contact_sheet.png`` and ``bundle/scene.json``)
    or as an empty folder.

    Returns
    -------
    out : Path
        The output folder: ``input/`` (color, depth, intrinsics as files),
        ``bundle/`` (the scene bundle), ``edits/*.json``, ``relit_*.png``,
        ``envmap_*.png`` and ``contact_sheet.png``.
    """
    from .outputs import atomic_dir

    final = Path(out_dir).absolute()
    return atomic_dir(
        out_dir, lambda tmp: _build_demo(tmp, final, width, height, seed, progress or (lambda msg: None)),
        is_ours=is_demo_output, what="geo_relight demo folder (no contact_sheet.png and bundle/)",
    )


def is_demo_output(path) -> bool:
    """Whether ``path`` is a folder written by :func:`run_demo`."""
    p = Path(path)
    return (p / "contact_sheet.png").is_file() and (p / "bundle" / "scene.json").is_file()


def _build_demo(out: Path, final: Path, width: int, height: int, seed: int, say) -> None:
    from . import io, synthetic
    from .scene import Scene
    from .viz import contact_sheet, display, normals_to_rgb

    say(f"generating the synthetic scene (seed {seed}, {width}x{height})")
    syn = synthetic.make_room_scene(seed=seed, width=width, height=height)
    paths = synthetic.save_scene(syn, out / "input")
    scene = Scene.from_files(
        paths["color"], paths["depth"], intrinsics=str(paths["intrinsics"]), progress=say
    )
    # the bundle records where its inputs will be once the folder is in place, not the temporary name
    scene.meta["inputs"] = {k: v.replace(str(out), str(final)) if isinstance(v, str) else v
                            for k, v in scene.meta["inputs"].items()}
    scene.save(out / "bundle")
    scene = Scene.load(out / "bundle")

    gain = 0.5 / max(float(np.percentile(scene.rgb, 99)), 1e-6)  # one display gain for every tile
    tiles = [
        ("input (dim capture)", syn.rgb, True),
        (f"input x{gain:.1f} (display)", np.clip(syn.rgb * gain, 0, 1), True),
        ("normals raw", normals_to_rgb(scene.normals_raw), False),
        ("normals refined", normals_to_rgb(scene.normals), False),
        ("reflectance", display(scene.reflectance), True),
        ("shading", display(scene.shading), True),
        ("detail", display(scene.detail), True),
    ]
    (out / "edits").mkdir(exist_ok=True)
    for name, edits in DEMO_EDITS.items():
        edit_path = out / "edits" / f"{name}.json"
        edit_path.write_text(json.dumps(edits, indent=2))
        img = scene.relight(edit_path)
        io.write_png8(out / f"relit_{name}.png", img)
        tiles.append((f"{name} x{gain:.1f}", np.clip(img * gain, 0, 1), True))
        say(f"relit: {name}")
    scene.export_envmap(out / "envmap_original.png")
    scene.export_envmap(out / "envmap_light_from_above.png", edits=DEMO_EDITS["light_from_above"])
    tiles.append(("envmap", io.read_color(out / "envmap_original.png"), True))
    tiles.append(("envmap + light above", io.read_color(out / "envmap_light_from_above.png"), True))
    io.write_png8(
        out / "contact_sheet.png", contact_sheet(tiles, cols=4).astype(np.float32) / 255.0, srgb=False
    )
