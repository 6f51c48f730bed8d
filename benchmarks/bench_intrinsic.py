"""Intrinsic decomposition (§3.2, issues 4 and 12): accuracy on synthetic rooms, real frames, speed.

Accuracy: synthetic rooms (``geo_relight.synthetic.make_room_scene``, every
lighting family of ``ROOM_FAMILIES``) at 640x480 on the evaluation seeds
(parameters were tuned on seed 0 only), with
the noisy depth and its Open3D normals (refinement not applied), and with
what ``scene.run_pipeline`` feeds the stage (``refine.refine_depth`` depth,
its normals, the RTV structure image). Reflectance
is compared with the true albedo by scale-invariant MSE against two
references: the input image used as albedo and the Retinex baseline. The
shading estimate is ``S * H`` (both gray) against the true shading (si-MSE and
Grosse et al. 2009 LMSE). Cast shadows: on the families with a key light,
the share of its true shadow (``key_shadow``) and of its lit pixels
(``key_lit``) where ``H < 0.7``, with the defaults and with the shadow
configuration ``SHADOW_CONFIG`` (raw inputs).

Run: ``python -m benchmarks.bench_intrinsic [out_dir]``.
"""

from __future__ import annotations

import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from geo_relight.baselines import retinex
from geo_relight.datasets import shared_frames
from geo_relight.geometry import estimate_normals
from geo_relight.intrinsic import IntrinsicConfig, decompose
from geo_relight.metrics import lmse, si_mse
from geo_relight.refine import refine_depth
from geo_relight.synthetic import ROOM_FAMILIES, make_room_scene

from .common import EVAL_SEEDS, table

TARGET_S = 10.0
WIDTH, HEIGHT = 640, 480
#: The opt-in configuration that puts cast shadows into H (shadow prior, a sun through an unseen window,
#: 3 chromaticity segments so that a sunlit patch is not an albedo segment of its own).
SHADOW_CONFIG = IntrinsicConfig(shadow_prior=1.0, aperture_lights=True, room_light_clusters=3)


def _srgb(x):
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def _disp(x):
    """Linear image -> 8-bit sRGB RGB, normalised to its 99th percentile."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 2:
        x = np.repeat(x[..., None], 3, axis=2)
    scale = float(np.percentile(x, 99)) or 1.0
    return (255 * _srgb(x / scale)).astype(np.uint8)


def _montage(path: Path, tiles, ncol: int) -> None:
    import cv2

    h, w = tiles[0].shape[:2]
    while len(tiles) % ncol:
        tiles.append(np.zeros((h, w, 3), np.uint8))
    rows = [np.concatenate(tiles[i : i + ncol], axis=1) for i in range(0, len(tiles), ncol)]
    img = np.concatenate(rows, axis=0)
    small = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(path), small[..., ::-1])


def _timed(fn, *args, **kwargs):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0, time.process_time() - c0


def run(out_dir: Path) -> str:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    import open3d  # noqa: F401 - warm-up: the one-time import is not part of the timed decomposition

    cfg = IntrinsicConfig()
    load0 = os.getloadavg()[0]

    # --- synthetic rooms -------------------------------------------------------------------
    rows, srows, hrows, times, times_ref, pics = [], [], [], [], [], []
    for family in ROOM_FAMILIES:
        for seed in EVAL_SEEDS:
            sc = make_room_scene(seed, WIDTH, HEIGHT, family=family)
            nrm = estimate_normals(sc.depth, sc.mask, sc.intrinsics)
            res, wall, cpu = _timed(decompose, sc.rgb, sc.depth, sc.mask, nrm, sc.intrinsics, cfg)
            if family == "point":
                times.append((seed, wall, cpu, res.timings))
            # what the pipeline feeds it (scene.run_pipeline): refined depth, its normals, the RTV structure
            ref = refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics)
            d_ref = np.where(sc.mask, ref.depth, 0.0).astype(np.float32)
            n_ref = np.where(sc.mask[..., None], ref.normals, 0.0).astype(np.float32)
            res_ref, wall_ref, cpu_ref = _timed(decompose, sc.rgb, d_ref, sc.mask, n_ref, sc.intrinsics, cfg,
                                                structure=np.asarray(ref.structure, np.float32))
            if family == "point":
                times_ref.append((seed, wall_ref, cpu_ref, res_ref.timings))
            r_ret, s_ret = retinex(sc.rgb, None)
            e_in, e_ret = si_mse(sc.rgb, sc.albedo), si_mse(r_ret, sc.albedo)
            const = np.ones_like(sc.shading)
            for inp, rr in (("raw", res), ("refined", res_ref)):
                sh = rr.shading * rr.shadow
                e_ours = si_mse(rr.reflectance, sc.albedo)
                lights = "".join(lt.kind[0] + ("*" if lt.aperture else "") for lt in rr.room_light.lights) \
                    if rr.room_light is not None else "-"
                rows.append([family, seed, inp, e_in, e_ret, e_ours, e_ours / e_in,
                             "yes" if e_ours <= 0.4 * e_in else "NO", "yes" if e_ours < e_ret else "NO",
                             rr.reconstruction_error, lights or "none"])
                srows.append([family, seed, inp, si_mse(const, sc.shading), si_mse(s_ret, sc.shading),
                              si_mse(sh, sc.shading), lmse(const, sc.shading), lmse(s_ret, sc.shading),
                              lmse(sh, sc.shading)])
            if sc.key_shadow.any() and sc.key_lit.any():
                res_sh = decompose(sc.rgb, sc.depth, sc.mask, nrm, sc.intrinsics, SHADOW_CONFIG)
                cover = [float(np.mean(r.shadow[sc.key_shadow] < 0.7)) for r in (res, res_sh)]
                false = [float(np.mean(r.shadow[sc.key_lit] < 0.7)) for r in (res, res_sh)]
                hrows.append([family, seed, float(sc.key_shadow.mean()), cover[0], false[0], cover[1], false[1],
                              "yes" if cover[1] >= 0.8 and false[1] < 0.05 else "NO",
                              si_mse(res_sh.reflectance, sc.albedo) / e_in])
            if family == "point" or seed == EVAL_SEEDS[0]:
                sh = res.shading * res.shadow
                name = f"intrinsic_{family}_seed{seed}.png"
                _montage(out_dir / name, [_disp(sc.rgb), _disp(sc.albedo), _disp(res.reflectance), _disp(r_ret),
                                          _disp(sc.shading_rgb), _disp(sh), _disp(res.shadow),
                                          _disp(res.confidence)], 4)
                pics.append((f"{family} seed {seed}", name))

    # --- real frames -----------------------------------------------------------------------
    real_rows, real_pics = [], []
    for frame in shared_frames():
        if not frame.registered:
            real_rows.append([frame.name, "-", "skipped: color and depth not registered", "-", "-"])
            continue
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                rgbd = frame.load()
            nrm = estimate_normals(rgbd.depth, rgbd.mask, rgbd.intrinsics)
            res, wall, cpu = _timed(decompose, rgbd.rgb, rgbd.depth, rgbd.mask, nrm, rgbd.intrinsics, cfg)
        except Exception as exc:  # noqa: BLE001 - one bad frame must not hide the others
            real_rows.append([frame.name, "-", f"FAILED: {type(exc).__name__}: {exc}", "-", "-"])
            continue
        h, w = rgbd.depth.shape
        real_rows.append([frame.name, f"{w}x{h}", f"{res.reconstruction_error:.3f}", f"{res.lle_fraction:.2f}",
                          f"{wall:.1f}"])
        name = f"intrinsic_real_{frame.name}.png"
        _montage(out_dir / name, [_disp(rgbd.rgb), _disp(res.reflectance), _disp(res.shading),
                                  _disp(res.shadow), _disp(res.shading * res.shadow), _disp(res.confidence)], 3)
        real_pics.append((frame.name, name))

    walls = [t[1] for t in times]
    steps = ", ".join(f"{k} {v:.1f}" for k, v in times[-1][3].items())
    lines = [
        "## Intrinsic decomposition (issue 4, §3.2)",
        "",
        f"Synthetic rooms {WIDTH}x{HEIGHT}, seeds {list(EVAL_SEEDS)}"
        " (defaults tuned on seed 0 only, at 320x240 and 640x480);"
        " input: the dim noisy 8-bit rgb, the noisy Kinect-like depth and Open3D normals of that depth"
        " (`geometry.estimate_normals`; the §3.1 refinement not applied) = input `raw`; input `refined`: what"
        " `scene.run_pipeline` feeds the stage, i.e. `refine.refine_depth` (default config) depth, its normals"
        " (side-window planes) and its RTV structure image. Retinex: `baselines.retinex` (sigma 15 px).",
        "",
        "Reflectance scale-invariant MSE against the true albedo (targets: ours <= 0.4 x input (issue 12;"
        " issue 4 asked for 0.5), ours < Retinex); lights: the kinds the fit kept, key light first"
        " (p point, d directional, * its visibility read from the image):",
        "",
        table(["family", "seed", "depth/normals", "input as albedo", "Retinex", "ours", "ours / input", "<= 0.4x",
               "< Retinex", "rel. reconstruction err", "lights"], rows),
        "",
        "Shading: ours is S*H; constant shading is the trivial reference (LMSE: Grosse et al. 2009, 20-px windows,"
        " shift 10):",
        "",
        table(["family", "seed", "depth/normals", "si-MSE const", "si-MSE Retinex", "si-MSE ours", "LMSE const",
               "LMSE Retinex", "LMSE ours"], srows),
        "",
        "Cast shadows of the key light, raw inputs: share of its true shadow and of its lit pixels with H < 0.7"
        " (target on a family with hard shadows: >= 0.8 of the shadow, < 0.05 of the lit), with the defaults and"
        " with `SHADOW_CONFIG` (shadow prior 1, aperture lights, 3 segments; its reflectance ratio last):",
        "",
        table(["family", "seed", "shadow share of pixels", "default: H<0.7 in shadow", "default: in lit",
               "shadow cfg: in shadow", "shadow cfg: in lit", "target", "shadow cfg: R ratio"], hrows),
        "",
        f"Time at {WIDTH}x{HEIGHT} (wall, target < {TARGET_S:.0f} s on 2 cores): "
        + ", ".join(f"seed {s}: {wl:.1f} s (CPU {c:.1f} s)" for s, wl, c, _ in times)
        + f"; load average at start {load0:.1f} (other jobs share the 2 cores, so wall time is inflated)."
        f" Steps of the last run (s): {steps}. Median wall {float(np.median(walls)):.1f} s;"
        f" under {TARGET_S:.0f} s: {'yes' if float(np.median(walls)) < TARGET_S else 'NO'}"
        f" (every run: {'yes' if max(walls) < TARGET_S else 'NO'})."
        " With the refined inputs (decomposition only, refinement not timed): "
        + ", ".join(f"seed {s}: {wl:.1f} s (CPU {c:.1f} s)" for s, wl, c, _ in times_ref) + ".",
        "",
        "Pictures (rows: input, true albedo, our R, Retinex R / true RGB shading, our S*H, our H, C_B):",
        "",
    ]
    lines += [f"![{s}]({p})" for s, p in pics]
    lines += [
        "",
        "Real frames (`datasets.shared_frames()`, registered ones; Open3D normals of the raw depth):",
        "",
        table(["frame", "size", "rel. reconstruction err", "LLE fraction", "wall s"], real_rows),
        "",
        "Pictures (rows: input, R, S / H, S*H, C_B):",
        "",
    ]
    lines += [f"![{n}]({p})" for n, p in real_pics]
    lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("benchmarks/out")
    print(run(out))
