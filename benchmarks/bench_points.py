"""Point-cloud relighting (issue 16): one cap edit on a 300k-point cloud, and the GLB of a 640x480 mesh.

``python -m benchmarks.bench_points [--repeat 9]`` prints the Markdown
section; ``run(out_dir)`` is what ``benchmarks/run_all.py`` calls.

The cloud is the true geometry of a synthetic room at 640x480 (seed 1):
its first 300 000 pixels' points, normals and albedo, and the lighting fitted
to its true shading (:meth:`geo_relight.points.PointLighting.fit`). The
speed of :func:`geo_relight.points.relight_points` does not depend on where
the cloud came from. Each timed call is one API call from arrays to relit
colours with one ``add_light`` edit of a new intensity (compiled in the
call):

* :meth:`geo_relight.points.PointRelighter.render` of a prepared cloud
  (SH basis computed once), without cast shadows;
* the same with the cloud's own splats as occluder, warm (a new intensity
  or colour of the same light costs no ray: the interactive case);
* cold: the first render of a new light's geometry, which builds the
  casters and traces 32 rays per point (reported, no target);
* the one-shot :func:`geo_relight.points.relight_points`, which prepares
  the cloud on every call.

The GLB is :func:`geo_relight.points.write_mesh` of the frame's depth mesh
(:func:`geo_relight.points.scene_mesh`, every pixel a vertex) to a file, and
the end-to-end :func:`geo_relight.points.write_relit` (the mesh built too).

Targets (issue 16): < 50 ms per relight of 300k points; < 1 s per GLB.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

try:  # run_all imports us as a package module
    from .common import load_average, table
except ImportError:  # pragma: no cover
    from benchmarks.common import load_average, table

TARGET_RELIGHT_MS = 50.0
TARGET_GLB_S = 1.0
N_POINTS = 300_000
LIGHT = {"type": "add_light", "direction": [0.0, -1.0, 0.3], "radius_deg": 30.0, "intensity": 6.0}


def _times(fn, repeat: int) -> tuple[float, float]:
    """(median wall ms, median CPU ms of this process) over ``repeat`` calls."""
    wall, cpu = [], []
    for i in range(repeat):
        c0, t0 = time.process_time(), time.perf_counter()
        fn(i)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall) * 1e3), float(np.median(cpu) * 1e3)


def bench(repeat: int = 9, seed: int = 1) -> dict:
    from geo_relight import synthetic
    from geo_relight.points import PointLighting, PointRelighter, relight_points, scene_mesh, write_mesh, write_relit
    from geo_relight.scene import Scene
    from geo_relight.visibility import GeometryShadows

    syn = synthetic.make_room_scene(seed, 640, 480)
    pts = syn.points.reshape(-1, 3)[:N_POINTS].copy()
    nrm = syn.normals.reshape(-1, 3)[:N_POINTS].copy()
    alb = syn.albedo.reshape(-1, 3)[:N_POINTS].copy()
    lighting = PointLighting.fit(syn.shading.reshape(-1)[:N_POINTS], nrm)
    load0 = load_average()
    edits = lambda i: [dict(LIGHT, intensity=4.0 + 0.25 * i)]  # noqa: E731 - a new intensity every call
    rows = []
    t0 = time.perf_counter()
    rel_ns = PointRelighter(pts, nrm, alb, lighting, shadows=False)
    prep = time.perf_counter() - t0
    ms, cpu = _times(lambda i: rel_ns.render(edits(i)), repeat)
    rows.append(("PointRelighter.render, 1 cap, no cast shadows", ms, cpu))
    rel = PointRelighter(pts, nrm, alb, lighting)  # shadows: the cloud's own splats
    t0 = time.perf_counter()
    rel.render(edits(0))
    cold = time.perf_counter() - t0
    ms_w, cpu_w = _times(lambda i: rel.render(edits(i)), repeat)
    rows.append(("PointRelighter.render, 1 cap, own-splat shadows (visibility cached)", ms_w, cpu_w))
    rows.append(("the same, first render of a new light (casters + 32 rays/point)", cold * 1e3, float("nan")))
    rows.append(("PointRelighter(...) (checks, SH basis)", prep * 1e3, float("nan")))
    ms_1, cpu_1 = _times(lambda i: relight_points(pts, nrm, alb, lighting, edits(i), shadows=False), repeat)
    rows.append(("relight_points (one shot: prepare + render), no cast shadows", ms_1, cpu_1))
    shadows = GeometryShadows(pts, nrm)
    relight_points(pts, nrm, alb, lighting, edits(0), shadows=shadows)
    ms_1s, cpu_1s = _times(lambda i: relight_points(pts, nrm, alb, lighting, edits(i), shadows=shadows), repeat)
    rows.append(("relight_points (one shot), a kept GeometryShadows", ms_1s, cpu_1s))

    scene = Scene(rgb=syn.rgb, depth_raw=syn.depth_clean, depth=syn.depth_clean, mask=np.ones(syn.mask.shape, bool),
                  normals_raw=syn.normals, normals=syn.normals, intrinsics=syn.intrinsics)
    img = syn.rgb_clean
    sp = scene_mesh(scene)
    flat = img.reshape(-1, 3)
    with tempfile.TemporaryDirectory() as d:
        glb = Path(d) / "mesh.glb"
        ms_g, cpu_g = _times(lambda i: write_mesh(glb, sp.points, sp.triangles, sp.normals, flat[sp.pixels]),
                             max(3, repeat // 3))
        size_mb = glb.stat().st_size / 1e6
        ms_e, cpu_e = _times(lambda i: write_relit(Path(d) / f"relit{i}.glb", scene, img), max(3, repeat // 3))
    rows.append((f"write_mesh GLB, {len(sp.points)} vertices, {len(sp.triangles)} triangles ({size_mb:.1f} MB)",
                 ms_g, cpu_g))
    rows.append(("write_relit GLB (depth mesh built too)", ms_e, cpu_e))
    return {"rows": rows, "relight_ms": ms, "relight_warm_ms": ms_w, "cold_s": cold, "glb_ms": ms_g,
            "oneshot_ms": ms_1,
            "glb_e2e_ms": ms_e, "load_before": load0, "load_after": load_average(), "repeat": repeat, "seed": seed,
            "n_points": len(pts)}


def report(res: dict) -> str:
    ok = lambda v, t: "met" if v < t else "NOT met"  # noqa: E731
    lines = [
        "## Point-cloud relighting and GLB output (issue 16)",
        "",
        f"Synthetic room seed {res['seed']} at 640x480, its first {res['n_points']} true points; median of "
        f"{res['repeat']} calls (GLB: at least 3). Load average (1/5/15 min) before {res['load_before']}, after "
        f"{res['load_after']}.",
        "",
        table(["what", "wall ms", "CPU ms"], res["rows"]),
        "",
        f"- relight a 300k-point cloud with one cap edit (target < {TARGET_RELIGHT_MS:.0f} ms): "
        f"a prepared `PointRelighter` renders in {res['relight_ms']:.1f} ms without shadows and "
        f"{res['relight_warm_ms']:.1f} ms with cached shadows: {ok(res['relight_ms'], TARGET_RELIGHT_MS)} / "
        f"{ok(res['relight_warm_ms'], TARGET_RELIGHT_MS)}. The one-shot `relight_points` (which prepares the "
        f"cloud on every call) takes {res['oneshot_ms']:.1f} ms: {ok(res['oneshot_ms'], TARGET_RELIGHT_MS)}. "
        f"A new light's geometry costs {res['cold_s']:.1f} s of ray casting first (no target).",
        f"- GLB of a 640x480 mesh (target < {TARGET_GLB_S:.0f} s): {res['glb_ms']:.0f} ms "
        f"({res['glb_e2e_ms']:.0f} ms with the mesh built): {ok(res['glb_ms'] / 1e3, TARGET_GLB_S)}.",
        "",
        "The machine is shared: the load averages are those of the whole host (other jobs included); CPU ms "
        "above wall ms means several threads.",
    ]
    return "\n".join(lines) + "\n"


def run(out_dir) -> str:
    return report(bench())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=9)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    print(report(bench(args.repeat, args.seed)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
