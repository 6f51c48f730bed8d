"""Spatially varying lighting and point lights (issue 14): local vs global SH, point lights vs ground truth.

``python -m benchmarks.bench_local [--size 320x240] [--seeds 1,2,3] [--quick]`` prints the Markdown
section; ``run(out_dir)`` is what ``benchmarks/run_all.py`` calls.

Sections
--------
1. Rooms whose lighting varies in space (``synthetic.make_room_scene`` families ``point``, ``lamp_wall``,
   ``two_lights``; seeds 1-3, 320x240; segmentation and local parameters chosen on seed 0): the shading
   reconstruction error of the blended local SH against the global SH, and si-PSNR of local vs global
   mode over the 10 add_light edits of ``bench_relight``, for both relighting models, with the oracle
   decomposition (true shading) and the real pipeline.
2. Point lights (``add_point_light``) against ``synthetic.render_relit``: four lights per room placed by
   a fixed rule from the true geometry, shadows on and off, against the best-gain input.
3. Real frames (``../shared/data/rgbd``): segment pictures, global vs local relit pairs, and a point light
   placed 0.25 m above the table (the highest horizontal plane below the camera that is not the lowest).
4. Speed through the API at 640x480: segmentation, the local fit, one local relight, a new point light
   (first render) and the same light with another intensity or colour.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from geo_relight import lighting, metrics, relight, segments, synthetic
from geo_relight.geometry import backproject, fill_depth_holes

try:  # run_all imports us as a package module
    from .bench_relight import ADD_LIGHTS, oracle_decomposition, pipeline_decomposition
    from .common import EVAL_SEEDS, table
except ImportError:  # pragma: no cover
    from benchmarks.bench_relight import ADD_LIGHTS, oracle_decomposition, pipeline_decomposition
    from benchmarks.common import EVAL_SEEDS, table

FAMILIES = ("point", "lamp_wall", "two_lights")
TARGET_LOCAL_DB = 0.5
TARGET_POINT_DB = 6.0
TARGET_SEG_S, TARGET_LOCAL_S, TARGET_POINT_FIRST_S, TARGET_POINT_MS = 3.0, 1.0, 1.5, 30.0
REAL_FRAMES = ("nyu_slambook2_diningroom", "tum_open3d_fr3_office", "nyu_metric3d_rgb00050")
#: Left light of the real-frame pictures.
LEFT = {"type": "add_light", "direction": [-1.0, -0.4, -0.3], "radius_deg": 25, "intensity": 8}


def _load():
    return f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"


def point_lights(scene) -> dict[str, dict]:
    """Four point lights of a synthetic room, placed by a fixed rule from the true geometry.

    ``floor``: 0.5 m above the floor pixel nearest to (W/2, 0.8 H); ``wall``: 0.4 m in front of the far-wall
    pixel nearest to (W/2, 0.3 H), along its normal. A candidate is kept only if the camera sees the light
    (nothing between them on the true meshes): a light inside a closed box lights nothing a depth mesh can
    know about (the first version of the rule put one there, see docs/notes/local_lighting.md). Each light
    is white at k = 3 and warm at k = 8, radius 5 cm.
    """
    import open3d as o3d

    h, w = scene.shading.shape
    rot = scene.cam_to_world[:3, :3]
    up_cam = rot.T @ np.array([0.0, -1.0, 0.0])  # world up (y down in the world) in the camera frame
    rc = synthetic.build_raycasting_scene(scene)
    names = np.array([p.name for p in scene.primitives])
    vv, uu = np.mgrid[0:h, 0:w]

    def place(prim, target, offset):
        sel = names[scene.geometry_ids] == prim
        order = np.argsort(((vv - target[0]) ** 2 + (uu - target[1]) ** 2)[sel], kind="stable")
        pts, nrm = scene.points[sel][order].astype(np.float64), scene.normals[sel][order].astype(np.float64)
        for j in range(0, len(order), 97):  # every 97th candidate, nearest first
            c = pts[j] + offset * (up_cam if prim == "floor" else nrm[j])
            ray = np.r_[np.zeros(3), c].astype(np.float32)[None]
            if rc.cast_rays(o3d.core.Tensor(ray))["t_hit"].numpy()[0] > 1.0 - 1e-4:
                return c
        return None

    pos = {"floor": place("floor", (0.8 * h, w / 2), 0.5), "wall": place("wall_far", (0.3 * h, w / 2), 0.4)}
    out = {}
    for name, c in pos.items():
        if c is None:
            continue
        out[f"{name} k3"] = {"type": "add_point_light", "position": c.tolist(), "intensity": 3.0, "radius_m": 0.05}
        out[f"{name} k8 warm"] = {"type": "add_point_light", "position": c.tolist(), "intensity": 8.0,
                                  "color": [1.0, 0.8, 0.6], "radius_m": 0.05}
    return out


def _local(d, config=None, seg_config=None):
    seg = segments.segment_scene(d.depth, d.mask, d.normals, d.intrinsics, seg_config or segments.SegmentConfig())
    pts = backproject(fill_depth_holes(d.depth, d.mask), d.intrinsics)
    return lighting.estimate_local_lighting(d.shading, d.normals, d.mask, seg.labels, pts, d.irradiance,
                                            config or lighting.LocalLightingConfig(), fx=d.intrinsics.fx)


def _rel_err(x, ref, m):
    return float(np.sqrt(np.mean((x[m] - ref[m]) ** 2)) / np.mean(ref[m]))


def bench_rooms(decomposition: str, seeds, size, families=FAMILIES, out_dir: Path | None = None):
    """Per family: SH errors and si-PSNR (dB) of global / local mode over the add_light edits, and point lights."""
    decompose = {"oracle": oracle_decomposition, "pipeline": pipeline_decomposition}[decomposition]
    w, h = size
    res: dict = {}
    for fam in families:
        for seed in seeds:
            scene = synthetic.make_room_scene(seed, w, h, family=fam)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                d = decompose(scene)
            g = lighting.estimate_lighting(d.shading, d.normals, d.mask)
            loc = _local(d)
            whole = _local(d, seg_config=segments.SegmentConfig(max_extent_m=None))  # ablation: whole surfaces
            m = d.mask
            r = res.setdefault(fam, {})
            for key, v in (("K", loc.n_segments), ("fallback", int(loc.fallback.sum())),
                           ("err global", _rel_err(g.sh_image, d.shading, m)),
                           ("err local", _rel_err(loc.sh_image, d.shading, m)),
                           ("err local whole", _rel_err(whole.sh_image, d.shading, m)),
                           ("true err global", _rel_err(g.sh_image, scene.shading, m)),
                           ("true err local", _rel_err(loc.sh_image, scene.shading, m))):
                r.setdefault(key, []).append(v)
            rel = relight.Relighter(d.reflectance, d.shading, d.detail, d.normals, d.mask, d.irradiance,
                                    shadow=d.shadow, depth=d.depth, intrinsics=d.intrinsics, local=loc)
            rel_whole = relight.Relighter(d.reflectance, d.shading, d.detail, d.normals, d.mask, d.irradiance,
                                          shadow=d.shadow, local=whole)
            scores: dict = {}
            for e in ADD_LIGHTS.values():
                gt = synthetic.render_relit(scene, [e])
                for model in relight.MODELS:
                    for mode in relight.MODES:
                        scores.setdefault(f"{model}/{mode}", []).append(
                            metrics.si_psnr(rel.render([e], model=model, mode=mode), gt))
                scores.setdefault("paper/local whole (no shadows)", []).append(
                    metrics.si_psnr(rel_whole.render([e], model="paper", mode="local"), gt))
                scores.setdefault("paper/global (no shadows)", []).append(
                    metrics.si_psnr(rel.render([e], model="paper", cast_shadows=False), gt))
                scores.setdefault("input", []).append(metrics.si_psnr(scene.rgb, gt))
            for k, v in scores.items():
                r.setdefault(k, []).append(float(np.mean(v)))
            pscores: dict = {}
            for name, e in point_lights(scene).items():
                gt = synthetic.render_relit(scene, [e])
                pscores.setdefault("shadows", []).append(metrics.si_psnr(rel.render([e], cast_shadows=True), gt))
                pscores.setdefault("no shadows", []).append(metrics.si_psnr(rel.render([e], cast_shadows=False), gt))
                pscores.setdefault("input", []).append(metrics.si_psnr(scene.rgb, gt))
                if out_dir is not None and seed == seeds[0] and name == "floor k8 warm":
                    from geo_relight.io import write_png8

                    gain = 1.0 / max(float(np.percentile(gt, 99)), 1e-6)
                    pics = [scene.rgb, rel.render([e], cast_shadows=False), rel.render([e]), gt]
                    write_png8(out_dir / f"local_point_{decomposition}_{fam}.png", np.concatenate(pics, 1) * gain)
            for k, v in pscores.items():
                r.setdefault(f"point {k}", []).append(float(np.mean(v)))
            if out_dir is not None and seed == seeds[0]:
                from geo_relight.io import write_png8

                e = ADD_LIGHTS["left"]
                gt = synthetic.render_relit(scene, [e])
                gain = 1.0 / max(float(np.percentile(gt, 99)), 1e-6)
                sg = 1.0 / max(float(np.percentile(d.shading[m], 99)), 1e-6)

                def gray(a, sg=sg, gain=gain):
                    return np.repeat(np.clip(a * sg, 0, 1)[..., None], 3, 2) / gain

                pics = [scene.rgb, segments.labels_to_rgb(loc.labels) / gain, gray(d.shading), gray(g.sh_image),
                        gray(loc.sh_image), rel.render([e], model="paper"),
                        rel.render([e], model="paper", mode="local"), rel.render([e]), gt]
                rows = [np.concatenate(pics[:5], 1), np.concatenate(pics[5:] + [np.zeros_like(gt)], 1)]
                write_png8(out_dir / f"local_{decomposition}_{fam}.png", np.concatenate(rows, 0) * gain)
    return {fam: {k: float(np.mean(v)) for k, v in r.items()} for fam, r in res.items()}


def _table_plane(seg: segments.Segmentation, labels, pts):
    """Centre and normal of the table: the highest horizontal plane segment below the camera, not the lowest."""
    cands = []
    for k, (kind, pl) in enumerate(zip(seg.kinds, seg.planes, strict=True)):
        if kind != "plane" or -pl[1] < 0.85:  # horizontal and facing up (camera y down, upright camera)
            continue
        sel = labels == k
        if sel.mean() < 0.01:
            continue
        cands.append((float(pl[3]), k, sel))  # d = height of the camera above the plane
    cands = [c for c in cands if c[0] > 0.2]
    if not cands:
        return None
    lowest = max(c[0] for c in cands)
    above_floor = [c for c in cands if c[0] < lowest - 0.3]
    d, k, _ = min(above_floor or cands, key=lambda c: c[0])
    sel = np.zeros(labels.shape, bool)
    for c in cands:  # every block of the same plane
        if abs(c[0] - d) < 0.03:
            sel |= c[2]
    return np.median(pts[sel], axis=0), seg.planes[k][:3], "table" if above_floor else "floor"


def bench_real(out_dir: Path, names=REAL_FRAMES) -> tuple[list, dict]:
    from geo_relight.datasets import load_rgbd, shared_frames
    from geo_relight.io import write_png8
    from geo_relight.scene import run_pipeline

    rows, res = [], {}
    frames = {f.name: f for f in shared_frames()}
    for name in names:
        f = frames.get(name)
        if f is None:
            continue
        rgb, depth, mask, intr = load_rgbd(f.rgb_path, f.depth_path, intrinsics=",".join(map(str, f.intrinsics)),
                                           depth_scale=f.depth_scale, depth_format=f.depth_format)
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            scene = run_pipeline(rgb, depth, mask, intr)
        t_pipe = time.perf_counter() - t0
        seg_meta = scene.meta["segments"]
        pts = backproject(fill_depth_holes(scene.depth, scene.mask), intr)
        seg = segments.segment_scene(scene.depth, scene.mask, scene.normals, intr)
        table_pt = _table_plane(seg, seg.labels, pts)
        gain = 0.6 / max(float(np.percentile(scene.rgb, 99)), 1e-6)
        pics = [scene.rgb * gain, segments.labels_to_rgb(scene.segments)]
        g_img = scene.relight([LEFT], model="paper")
        l_img = scene.relight([LEFT], model="paper", mode="local")
        a_img = scene.relight([LEFT])
        pics += [g_img * gain, l_img * gain, a_img * gain]
        where = "none"
        if table_pt is not None:
            c, nrm, where = table_pt
            light = {"type": "add_point_light", "position": (c + 0.25 * nrm).tolist(), "intensity": 4.0,
                     "color": [1.0, 0.85, 0.6], "radius_m": 0.05}
            pics.append(scene.relight([light]) * gain)
        else:
            pics.append(np.zeros_like(scene.rgb))
        h = 240
        import cv2

        small = [cv2.resize(np.clip(p, 0, 1).astype(np.float32), (int(p.shape[1] * h / p.shape[0]), h),
                            interpolation=cv2.INTER_AREA) for p in pics]
        pic = np.concatenate([np.concatenate(small[:3], 1), np.concatenate(small[3:], 1)], 0)
        path = out_dir / f"local_real_{name}.png"
        write_png8(path, pic)
        l2 = float(np.mean(np.abs(l_img - g_img)) / max(float(np.mean(g_img)), 1e-12))
        res[name] = {"segments": seg_meta["count"], "planes": seg_meta.get("planes"), "seg_s": seg_meta["time_s"],
                     "local_s": seg_meta["local_time_s"], "pipeline_s": t_pipe, "point light on": where,
                     "local vs global mean rel. diff": l2}
        rows.append([name, seg_meta["count"], seg_meta.get("planes"), seg_meta["time_s"], seg_meta["local_time_s"],
                     where, l2, f"`{path.name}`"])
    return rows, res


def bench_speed(size=(640, 480), repeat: int = 10) -> dict:
    w, h = size
    scene = synthetic.make_room_scene(1, w, h, family="lamp_wall")
    d = oracle_decomposition(scene)
    load0 = _load()
    t0 = time.perf_counter()
    seg = segments.segment_scene(d.depth, d.mask, d.normals, d.intrinsics)
    t_seg = time.perf_counter() - t0
    pts = backproject(fill_depth_holes(d.depth, d.mask), d.intrinsics)
    t0 = time.perf_counter()
    loc = lighting.estimate_local_lighting(d.shading, d.normals, d.mask, seg.labels, pts, d.irradiance,
                                           fx=d.intrinsics.fx)
    t_loc = time.perf_counter() - t0
    rel = relight.Relighter(d.reflectance, d.shading, d.detail, d.normals, d.mask, d.irradiance, depth=d.depth,
                            intrinsics=d.intrinsics, local=loc)
    rel.reflectance()
    out = {"segmentation_s": t_seg, "local_fit_s": t_loc, "segments": loc.n_segments, "load_before": load0}
    rel.render([ADD_LIGHTS["left"]])  # the cap's visibility, built once, is not what is timed here
    for name, e in (("add_light", [ADD_LIGHTS["left"]]),
                    ("remove_light", [{"type": "remove_light", "direction": [0, -1, 0], "radius_deg": 40}])):
        for model in relight.MODELS:
            ts = []
            for _ in range(repeat):
                t0 = time.perf_counter()
                rel.render(e, model=model, mode="local")
                ts.append(time.perf_counter() - t0)
            out[f"local {name} {model} ms"] = 1e3 * float(np.median(ts))
            out[f"local {name} {model} min ms"] = 1e3 * float(np.min(ts))
    lights = list(point_lights(scene).values())
    t0 = time.perf_counter()
    rel.render([lights[0]])
    out["point first ever s"] = time.perf_counter() - t0  # includes the point-light caster (whole mesh)
    t0 = time.perf_counter()
    rel.render([lights[2]])
    out["point new light s"] = time.perf_counter() - t0
    ts = []
    for k in range(repeat):
        t0 = time.perf_counter()
        rel.render([{**lights[2], "intensity": 2.0 + k, "color": [1.0, 0.9 - 0.02 * k, 0.7]}])
        ts.append(time.perf_counter() - t0)
    out["point same light ms"] = 1e3 * float(np.median(ts))
    out["point same light min ms"] = 1e3 * float(np.min(ts))
    out["load_after"] = _load()
    return out


def run(out_dir: Path, *, size=(320, 240), seeds=EVAL_SEEDS, decompositions=("oracle", "pipeline"),
        real: bool = True) -> str:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    speed = bench_speed()
    rooms = {dec: bench_rooms(dec, seeds, size, out_dir=out_dir) for dec in decompositions}
    real_rows, real_res = bench_real(out_dir) if real else ([], {})
    w, h = size
    lines = ["## Spatially varying lighting and point lights (issue 14)", ""]
    lines += [f"### Local vs global lighting, rooms at {w}x{h}, mean over seeds {list(seeds)}", "",
              "SH error: RMS of `SH - S` over the valid pixels relative to the mean of `S`, `S` the decomposition's"
              " shading (`true`: against the true shading). si-PSNR in dB, mean over the 10 add_light edits of"
              " `bench_relight` (cast shadows on, denoised); `local whole`: segments without the 0.7 m blocks"
              " (whole surfaces, the paper's object segments), no shadows, against `paper/global (no shadows)`.", ""]
    cols = ["K", "err global", "err local", "err local whole", "true err global", "true err local",
            "additive/global", "additive/local", "paper/global", "paper/local", "paper/global (no shadows)",
            "paper/local whole (no shadows)", "input"]
    summary: dict = {"speed": speed, "real": real_res}
    for dec, r in rooms.items():
        rows = [[fam] + [r[fam][c] for c in cols] for fam in r]
        lines += [f"**{dec}** decomposition", "", table(["family"] + cols, rows), ""]
        gains = {model: float(np.mean([r[f][f"{model}/local"] - r[f][f"{model}/global"] for f in r]))
                 for model in relight.MODELS}
        vs_default = float(np.mean([r[f]["paper/local"] - r[f][f"{relight.DEFAULT_MODEL}/global"] for f in r]))
        summary[dec] = {"rooms": r, "local_minus_global_db": gains, "paper_local_minus_default_db": vs_default}
        lines += [f"Local minus global mode, mean over families: additive {gains['additive']:+.2f} dB, paper"
                  f" {gains['paper']:+.2f} dB (target >= {TARGET_LOCAL_DB:+.1f}:"
                  f" {'met' if max(gains.values()) >= TARGET_LOCAL_DB else 'NOT met'} for"
                  f" {', '.join(k for k, v in gains.items() if v >= TARGET_LOCAL_DB) or 'no model'}); paper/local"
                  f" against the default (`{relight.DEFAULT_MODEL}/global`): {vs_default:+.2f} dB.", ""]
    lines += ["### Point lights against ground truth (`synthetic.render_relit`)", "",
              "Four lights per room (0.5 m above the floor, 0.4 m in front of the far surface; white k = 3,"
              " warm k = 8; radius 5 cm); si-PSNR in dB, mean over lights and seeds.", ""]
    prow = []
    for dec, r in rooms.items():
        for fam in r:
            gain_on = r[fam]["point shadows"] - r[fam]["point input"]
            prow.append([dec, fam, r[fam]["point shadows"], r[fam]["point no shadows"], r[fam]["point input"],
                         gain_on, r[fam]["point no shadows"] - r[fam]["point input"]])
    lines += [table(["decomposition", "family", "shadows", "no shadows", "input", "gain (shadows)",
                     "gain (no shadows)"], prow), ""]
    worst = min(p[5] for p in prow)
    lines += [f"Smallest gain with shadows: {worst:+.2f} dB (target >= {TARGET_POINT_DB:+.0f}:"
              f" {'met' if worst >= TARGET_POINT_DB else 'NOT met'}).", ""]
    summary["point_min_gain_db"] = worst
    if real_rows:
        lines += ["### Real frames", "",
                  "Pictures: input, segments, a light from the left with the paper model in global mode;"
                  " the same in local mode, the default (additive, global), a warm point light 0.25 m above the"
                  " table (`point light on`: the plane it stands on).", "",
                  table(["frame", "segments", "planes", "segmentation s", "local fit s", "point light on",
                         "local vs global (mean rel. diff)", "picture"], real_rows), ""]
    s = speed
    lines += [f"### Speed via the API at 640x480 ({s['load_before']} at the start, {s['load_after']} at the end)",
              "", table(["what", "measured", "target"], [
                  ["segmentation", f"{s['segmentation_s']:.2f} s ({s['segments']} segments)", f"< {TARGET_SEG_S} s"],
                  ["local fit (weights, blend, detail)", f"{s['local_fit_s']:.2f} s", "-"],
                  ["one local relight, add_light (paper)", f"{s['local add_light paper ms']:.0f} ms (min"
                   f" {s['local add_light paper min ms']:.0f})", f"< {TARGET_LOCAL_S} s"],
                  ["one local relight, remove_light (paper)", f"{s['local remove_light paper ms']:.0f} ms (min"
                   f" {s['local remove_light paper min ms']:.0f})", f"< {TARGET_LOCAL_S} s"],
                  ["first point light (builds the caster)", f"{s['point first ever s']:.2f} s", "-"],
                  ["a new point light, first render", f"{s['point new light s']:.2f} s",
                   f"< {TARGET_POINT_FIRST_S} s"],
                  ["the same light, another intensity/colour", f"{s['point same light ms']:.0f} ms (min"
                   f" {s['point same light min ms']:.0f})", f"< {TARGET_POINT_MS:.0f} ms"],
              ]), ""]
    (out_dir / "bench_local.json").write_text(json.dumps(summary, indent=1, default=float))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/out")
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--seeds", default=",".join(map(str, EVAL_SEEDS)))
    ap.add_argument("--oracle-only", action="store_true", help="skip the real pipeline (fast)")
    ap.add_argument("--no-real", action="store_true", help="skip the real frames")
    args = ap.parse_args(argv)
    w, h = (int(v) for v in args.size.lower().split("x"))
    seeds = tuple(int(s) for s in args.seeds.split(","))
    decs = ("oracle",) if args.oracle_only else ("oracle", "pipeline")
    sys.stdout.write(run(Path(args.out), size=(w, h), seeds=seeds, decompositions=decs, real=not args.no_real) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
