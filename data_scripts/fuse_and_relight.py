"""Fuse several decomposed RGB-D frames of one room into one cloud, relight it with one edits file, write a GLB.

Example::

    python data_scripts/fuse_and_relight.py --seed 0 --size 320x240 --out fused_seed0
    python data_scripts/fuse_and_relight.py --seed 1 --edits above.json --voxel 0.02 --out fused_seed1

Steps (issue 16):

1. three synthetic frames of one room with known poses
   (:func:`geo_relight.synthetic.make_room_views`: the room's own camera and
   two cameras ``--baseline`` metres to its left and right, locked exposure);
2. each frame decomposed (:func:`geo_relight.scene.run_pipeline`);
3. the reflectance-coloured clouds put in the first camera's frame
   (:func:`geo_relight.points.frame_cloud`), their reflectance scales
   aligned and the clouds fused by Open3D voxel down-sampling
   (:func:`geo_relight.points.fuse_clouds`);
4. one lighting fitted to the fused shading at the fused normals
   (:meth:`geo_relight.points.PointLighting.fit`);
5. the fused cloud relit with the edits (directions and positions in the
   first camera's frame), the cloud itself casting the added lights'
   shadows (:func:`geo_relight.points.relight_points`), written as
   ``fused_relit.glb`` (glTF points) and ``fused_relit.ply``.

It also scores the result (``report.json``): the relit colours of each pair
of frames on the voxels both see, and the fused colours against the
ground-truth relighting of the fused scene: :func:`geo_relight.synthetic.render_relit`
of every frame under the same physical light (the edits rotated into each
camera, intensities rescaled so that every frame gets the same added
radiance ``k m_fused``, ``m_fused`` the mean radiance of the SH fitted to
the true shading of all frames at once), averaged over each voxel's pixels.
Gamma edits have no fused ground truth (their ``S_ref`` is per frame) and are
refused.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

DEFAULT_EDITS = [{"type": "add_light", "direction": [-0.4, -1.0, 0.2], "radius_deg": 25.0, "intensity": 5.0}]
_Y00 = 0.5 / math.sqrt(math.pi)


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT in pixels, e.g. 320x240, got {text!r}") from None
    return w, h


def frame_edits(edits, rel_pose, k_cap: float, k_point: float) -> list[dict]:
    """Edits of the first camera's frame expressed in another's: ``x_i = R x_0 + t``, intensities rescaled."""
    r, t = rel_pose[:3, :3], rel_pose[:3, 3]
    out = []
    for op in edits:
        op = dict(op)
        if op["type"] == "add_light":
            op["direction"] = (r @ np.asarray(op["direction"], float)).tolist()
            op["intensity"] = float(op["intensity"]) * k_cap
        elif op["type"] == "add_point_light":
            op["position"] = (r @ np.asarray(op["position"], float) + t).tolist()
            op["intensity"] = float(op["intensity"]) * k_point
        elif op["type"] != "exposure":
            raise ValueError(f"edit type {op['type']!r} has no ground truth for a fused cloud (add_light, "
                             "add_point_light and exposure have)")
        out.append(op)
    return out


def _rel(a, b) -> np.ndarray:
    """Per-point |a - b| relative to the mean luma of the two (colours of the same voxel)."""
    from geo_relight.metrics import luma

    den = np.maximum(0.5 * (luma(a) + luma(b)), 1e-4)
    return luma(np.abs(a - b)) / den


def _si_psnr(pred, true) -> float:
    from geo_relight.metrics import si_psnr

    return si_psnr(np.asarray(pred)[None], np.asarray(true)[None])


def run(seed: int = 0, size=(320, 240), *, n_views: int = 3, baseline: float = 0.4, voxel: float = 0.02,
        edits=None, progress=None, family: str = "point") -> dict:
    """Steps 1-5 and the scores; returns ``{"report", "fused", "colors", "lighting", "views", "scenes"}``."""
    from geo_relight import sh, synthetic
    from geo_relight.envmap import parse_edits
    from geo_relight.points import FusedCloud, PointLighting, frame_cloud, fuse_clouds, relight_points, voxel_keys
    from geo_relight.scene import PipelineConfig, run_pipeline
    from geo_relight.visibility import GeometryShadows

    say = progress or (lambda msg: None)
    edits = list(DEFAULT_EDITS if edits is None else edits)
    parse_edits(edits)  # the contract's errors, before minutes of work
    t0 = time.perf_counter()
    views = synthetic.make_room_views(seed, *size, n_views=n_views, baseline=baseline, family=family)
    say(f"{len(views)} views rendered")
    scenes = []
    for i, v in enumerate(views):
        scenes.append(run_pipeline(v.rgb, v.depth, v.mask, v.intrinsics, config=PipelineConfig(segments=None)))
        say(f"frame {i} decomposed")
    t_dec = time.perf_counter() - t0
    pose0 = views[0].cam_to_world
    rels = [np.linalg.inv(v.cam_to_world) @ pose0 for v in views]  # camera 0 -> camera i

    # ground truth of one physical light for every frame: m and E_bar of the true shading of all frames at once
    nrm_all = np.concatenate([(v.normals[v.mask].astype(np.float64) @ r[:3, :3]) for v, r in zip(views, rels,
                                                                                                    strict=True)])
    s_all = np.concatenate([v.shading[v.mask] for v in views]).astype(np.float64)
    e_true = sh.fit_sh(s_all[None], nrm_all[None], order=2, robust=True)
    m_fused = float(sh.irradiance_to_radiance(e_true)[0] * _Y00)
    e_bar = float(np.mean(s_all))
    gts, own = [], []
    for v, r, sc in zip(views, rels, scenes, strict=True):
        e_i = float(np.mean(v.shading[v.mask]))
        gts.append(synthetic.render_relit(v, frame_edits(edits, r, m_fused / v.mean_radiance, e_bar / e_i)))
        own.append(sc.relight(frame_edits(edits, r, 1.0, 1.0)))  # each frame on its own, the image path
    t1 = time.perf_counter()
    clouds = [frame_cloud(sc, v.cam_to_world, reference=pose0, extra={"gt": g, "own": o})
              for sc, v, g, o in zip(scenes, views, gts, own, strict=True)]
    fused: FusedCloud = fuse_clouds(clouds, voxel)
    fc = fused.cloud
    pos, nrm = fc.point.positions.numpy(), fc.point.normals.numpy()
    alb, s0 = fc.point.albedo.numpy(), fc.point.shading.numpy()[:, 0]
    lighting = PointLighting.fit(s0, nrm)
    t_fuse = time.perf_counter() - t1
    say(f"fused: {len(pos)} points from {sum(len(c.point.positions) for c in clouds)}; scales {fused.scales}")
    shadows = GeometryShadows(pos, nrm)
    t2 = time.perf_counter()
    colors = relight_points(pos, nrm, alb, lighting, edits, shading=s0, shadows=shadows)
    t_relight = time.perf_counter() - t2
    say(f"fused cloud relit in {t_relight:.2f} s (shadow rays included)")

    # per-frame voxels relit with the same lighting and occluder, compared pairwise on shared voxels
    per = []
    for d in fused.frames:
        p_i, n_i = d.point.positions.numpy(), d.point.normals.numpy()
        c_i = relight_points(p_i, n_i, d.point.albedo.numpy(), lighting, edits, shading=d.point.shading.numpy()[:, 0],
                             shadows=shadows.for_points(p_i, n_i))
        per.append((voxel_keys(p_i, voxel), c_i, d))
    pairs = []
    from geo_relight.points import _shared

    for i in range(len(per)):
        for j in range(i + 1, len(per)):
            ki, ci, di = per[i]
            kj, cj, dj = per[j]
            a, b = _shared(ki, kj)
            same = np.sum(di.point.normals.numpy()[a] * dj.point.normals.numpy()[b], axis=1) > 0.9
            a, b = a[same], b[same]
            inp_i = di.point.albedo.numpy()[a] * np.maximum(di.point.shading.numpy()[a], 0)
            inp_j = dj.point.albedo.numpy()[b] * np.maximum(dj.point.shading.numpy()[b], 0)
            pairs.append({
                "frames": [i, j], "voxels": int(a.size),
                "relit_median": float(np.median(_rel(ci[a], cj[b]))),
                "relit_p90": float(np.percentile(_rel(ci[a], cj[b]), 90)),
                "input_median": float(np.median(_rel(inp_i, inp_j))),
                "input_p90": float(np.percentile(_rel(inp_i, inp_j), 90)),
                "gt_median": float(np.median(_rel(di.point.gt.numpy()[a], dj.point.gt.numpy()[b]))),
                "own_median": float(np.median(_rel(di.point.own.numpy()[a], dj.point.own.numpy()[b]))),
            })
    gt = fc.point.gt.numpy()
    own_f = fc.point.own.numpy()
    inp = alb * np.maximum(s0, 0)[:, None]
    report = {
        "seed": seed, "size": list(size), "views": len(views), "baseline_m": baseline, "voxel_m": voxel,
        "edits": edits, "points_in": int(sum(len(c.point.positions) for c in clouds)), "points_fused": int(len(pos)),
        "scales": fused.scales.tolist(), "overlap_voxels": fused.overlap.tolist(),
        "m_fit": lighting.mean_radiance, "m_true": m_fused, "e_bar_fit": lighting.mean_irradiance, "e_bar_true": e_bar,
        "pairs": pairs,
        "vs_gt": {
            "fused_si_psnr_db": _si_psnr(colors, gt),
            "fused_median_rel": float(np.median(_rel(colors, gt))),
            "fused_gain": float(np.sum(colors * gt) / np.sum(colors * colors)),
            "own_frames_si_psnr_db": _si_psnr(own_f, gt),
            "input_si_psnr_db": _si_psnr(inp, gt),
            "own_frames_image_si_psnr_db": [
                float(__import__("geo_relight.metrics", fromlist=["si_psnr"]).si_psnr(o, g, v.mask))
                for o, g, v in zip(own, gts, views, strict=True)],
        },
        "time_s": {"views_and_decompose": round(t_dec, 2), "fuse_and_fit": round(t_fuse, 2),
                   "relight_cold": round(t_relight, 2)},
    }
    return {"report": report, "fused": fused, "colors": colors, "lighting": lighting, "views": views,
            "scenes": scenes}


def picture(folder: Path, out: Path, *, window=(1600, 600), gain: float = 2.0) -> None:
    """The fused input and relit PLYs of ``folder`` read back and rendered off-screen with pyvista (EGL).

    Both clouds get one display gain (in linear light) so the dim capture is visible.
    """
    import pyvista as pv

    from geo_relight.io import linear_to_srgb, srgb_to_linear
    from viewers._vtk import plotter

    p = plotter(off_screen=True, window_size=window, shape=(1, 2), border=False)
    for i, (name, title) in enumerate((("fused_input.ply", "fused input cloud (3 frames)"),
                                       ("fused_relit.ply", "fused_relit.ply (relit by the edits)"))):
        p.subplot(0, i)
        m = pv.read(folder / name)
        shown = linear_to_srgb(gain * srgb_to_linear(np.asarray(m["RGB"], np.float32) / 255.0))
        m["shown"] = np.round(shown * 255.0).astype(np.uint8)
        p.add_mesh(m, scalars="shown", rgb=True, point_size=4)
        p.camera.position = (1.3, -1.3, -1.2)  # up and to the right of the first camera (camera frame, y down)
        p.camera.focal_point = tuple(np.asarray(m.points).mean(axis=0))
        p.camera.up = (0.0, -1.0, 0.0)
        p.add_text(title, font_size=11)
    p.screenshot(str(out))
    p.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0, help="random seed of the room (default 0)")
    ap.add_argument("--size", type=_size, default=(320, 240), help="frame size WxH in pixels (default 320x240)")
    ap.add_argument("--views", type=int, default=3, help="frames (default 3)")
    ap.add_argument("--baseline", type=float, default=0.4, help="sideways step between cameras, metres (default 0.4)")
    ap.add_argument("--voxel", type=float, default=0.02, help="voxel size of the fusion, metres (default 0.02)")
    ap.add_argument("--edits", type=Path, help="edits JSON in the first camera's frame (default: a light from above)")
    ap.add_argument("--out", type=Path, required=True,
                    help="output folder (an earlier output of this script, with report.json, is replaced)")
    ap.add_argument("--picture", type=Path, metavar="OUT.png",
                    help="also render the fused input and relit PLYs off-screen (pyvista) into this PNG")
    ap.add_argument("--picture-gain", type=float, default=2.0, help="display gain of both clouds in --picture")
    ap.add_argument("--overwrite", action="store_true", help="replace the --picture file if it exists")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)

    from geo_relight.outputs import atomic_dir, check_output_dir, check_output_file
    from geo_relight.points import write_cloud

    def ours(p: Path) -> bool:
        return (p / "report.json").is_file() and (p / "fused_relit.glb").is_file()

    t0 = time.perf_counter()
    say = None if args.quiet else (lambda m: print(f"[{time.perf_counter() - t0:6.1f} s] {m}", file=sys.stderr))
    try:
        check_output_dir(args.out, ours, "fuse_and_relight output folder")
        if args.picture:
            check_output_file(args.picture, overwrite=args.overwrite)
        edits = json.loads(args.edits.read_text()) if args.edits else None
        res = run(args.seed, args.size, n_views=args.views, baseline=args.baseline, voxel=args.voxel, edits=edits,
                  progress=say)
        fc = res["fused"].cloud
        pos, nrm = fc.point.positions.numpy(), fc.point.normals.numpy()

        def build(tmp: Path) -> None:
            t = time.perf_counter()
            write_cloud(tmp / "fused_relit.glb", pos, nrm, res["colors"])
            res["report"]["time_s"]["write_glb"] = round(time.perf_counter() - t, 3)
            write_cloud(tmp / "fused_relit.ply", pos, nrm, res["colors"])
            write_cloud(tmp / "fused_input.ply", pos, nrm, fc.point.albedo.numpy() * fc.point.shading.numpy())
            (tmp / "report.json").write_text(json.dumps(res["report"], indent=2))

        atomic_dir(args.out, build, is_ours=ours, what="fuse_and_relight output folder")
        if args.picture:
            from geo_relight.outputs import atomic_file

            atomic_file(args.picture, lambda t: picture(args.out, t, gain=args.picture_gain), overwrite=args.overwrite)
    except (ValueError, OSError) as exc:
        print(f"fuse_and_relight: error: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(res["report"], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
