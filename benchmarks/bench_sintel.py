"""Intrinsic decomposition on MPI Sintel (issue 12): albedo and shading MSE / LMSE as Chen & Koltun score them.

Data: the frames in ``../shared/data/intrinsic/sintel`` (``geo_relight.datasets.sintel_frames``; read its
MANIFEST.md). Each frame is decoded as the tool always does (sRGB to linear), its depth ``.npy`` read with
``io.read_depth`` (the sky, 1e11, is missing), and the camera is ``datasets.SINTEL_INTRINSICS``. Ours runs
``scene.run_pipeline`` with its default configuration (refinement on), so this is what a user gets; the
reflectance is divided by its 99.5th percentile, clipped to 1 and encoded back to sRGB before scoring against
``gt_albedo`` (the manifest: the product ``image = k albedo shading`` holds best on the stored 8-bit values);
the shading estimate ``S H`` likewise against ``gt_shading``. Scores: ``metrics.ck_mse`` and
``metrics.ck_lmse`` (one scale over all channels, clipped at 1; windows of 10 % of the larger side, every
half window), averaged over frames. Baselines: the image itself ("shading constant"), a constant albedo,
Retinex (``baselines.retinex``, sigma 15 px as in ``bench_intrinsic``, and 5 px); for shading, a constant and
the Retinex shading.

Run: ``python -m benchmarks.run_all --only bench_sintel --out /tmp/bench_sintel``.
"""

from __future__ import annotations

import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from geo_relight.baselines import retinex
from geo_relight.datasets import sintel_frames, sintel_root
from geo_relight.io import linear_to_srgb
from geo_relight.metrics import ck_lmse, ck_mse

from .common import table

#: Albedo MSE of a constant estimate on the 6 shared frames (the manifest's figure; recomputed here).
CONSTANT_ALBEDO_MSE = 0.0269


def encode(x: np.ndarray) -> np.ndarray:
    """A linear estimate as the 8-bit-like values that are scored: / 99.5th percentile, clip, sRGB."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 2:
        x = np.repeat(x[..., None], 3, axis=2)
    top = float(np.percentile(x, 99.5))
    return linear_to_srgb(np.clip(x / (top if top > 0 else 1.0), 0.0, 1.0)).astype(np.float64)


def scores(est_albedo, est_shading, albedo, shading) -> list[float]:
    """[albedo MSE, albedo LMSE, shading MSE, shading LMSE] of encoded estimates."""
    return [ck_mse(est_albedo, albedo), ck_lmse(est_albedo, albedo), ck_mse(est_shading, shading),
            ck_lmse(est_shading, shading)]


def ours(frame, config=None):
    """``scene.run_pipeline`` on one frame: (Scene, seconds of the intrinsic stage, seconds in all)."""
    from geo_relight.scene import run_pipeline

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # e.g. an implausible-median warning on a far outdoor frame
        d = frame.load()
    t0 = time.perf_counter()
    sc = run_pipeline(d.rgb, d.depth, d.mask, d.intrinsics, config=config)
    return sc, float(sc.meta.get("timings_s", {}).get("intrinsic", float("nan"))), time.perf_counter() - t0


def _tile(x, gray=False):
    import cv2

    x = np.asarray(x, dtype=np.float64)
    if gray:
        x = np.repeat(np.clip(x, 0, 1)[..., None], 3, axis=2)
    return cv2.resize((255 * np.clip(x, 0, 1)).astype(np.uint8), (x.shape[1] // 2, x.shape[0] // 2),
                      interpolation=cv2.INTER_AREA)


def run(out_dir: Path) -> str:
    import cv2

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    frames = sintel_frames()
    if not frames:
        return f"## Intrinsic decomposition on MPI Sintel\n\nskipped: no frames at {sintel_root()}\n"
    import open3d  # noqa: F401 - warm-up, not timed

    load0 = os.getloadavg()[0]
    from dataclasses import replace

    from geo_relight.scene import PipelineConfig

    from .bench_intrinsic import SHADOW_CONFIG

    shadow_cfg = replace(PipelineConfig(), intrinsic=SHADOW_CONFIG)
    per = {k: [] for k in ("image", "constant", "retinex15", "retinex5", "ours", "ours_shadow")}
    rows, pics, times = [], [], []
    for fr in frames:
        albedo, shading = fr.truth()
        img8 = fr.image8()
        gray = np.ones_like(albedo)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rgb = fr.load().rgb
        per["image"].append(scores(img8, gray, albedo, shading))
        per["constant"].append(scores(gray, encode(rgb @ np.array([0.299, 0.587, 0.114])), albedo, shading))
        for sig in (15, 5):
            r_ret, s_ret = retinex(rgb, None, sigma=float(sig))
            per[f"retinex{sig}"].append(scores(encode(r_ret), encode(s_ret), albedo, shading))
        sc, t_intr, t_all = ours(fr)
        times.append((fr.name, t_intr, t_all))
        est_r, est_s = encode(sc.reflectance), encode(sc.shading * sc.shadow)
        per["ours"].append(scores(est_r, est_s, albedo, shading))
        sc2, _, _ = ours(fr, shadow_cfg)
        per["ours_shadow"].append(scores(encode(sc2.reflectance), encode(sc2.shading * sc2.shadow), albedo, shading))
        rows.append([fr.name] + [f"{per[k][-1][0]:.4f}" for k in ("image", "constant", "retinex15", "ours",
                                                                   "ours_shadow")]
                    + [f"{float(np.mean(sc.shadow < 0.7)):.3f}", f"{float(np.mean(sc2.shadow < 0.7)):.3f}"])
        name = f"sintel_{fr.name}.png"
        tiles = [_tile(img8), _tile(est_r), _tile(encode(sc.shading)), _tile(sc.shadow, gray=True),
                 _tile(albedo), _tile(shading), _tile(encode(sc2.reflectance)), _tile(sc2.shadow, gray=True),
                 _tile(encode(sc2.shading))]
        grid = [np.concatenate(tiles[i : i + 3], axis=1) for i in (0, 3, 6)]
        cv2.imwrite(str(out_dir / name), np.concatenate(grid, axis=0)[..., ::-1])
        pics.append((fr.name, name))
    means = {k: np.mean(v, axis=0) for k, v in per.items()}
    labels = {"image": "the image itself (shading constant)", "constant": "constant albedo (shading = luma)",
              "retinex15": "Retinex, sigma 15 px", "retinex5": "Retinex, sigma 5 px",
              "ours": "ours (`scene.run_pipeline`, defaults)",
              "ours_shadow": "ours, `bench_intrinsic.SHADOW_CONFIG` (cast shadows into H)"}
    mrows = [[labels[k]] + [f"{float(v):.4f}" for v in means[k]] for k in per]
    ok = means["ours"][0] <= CONSTANT_ALBEDO_MSE
    lines = [
        "## Intrinsic decomposition on MPI Sintel (issue 12)",
        "",
        f"{len(frames)} frames of `{sintel_root()}` (1024x436; camera fx = fy = 1120, cx = 511.5, cy = 217.5)."
        " Scored as Chen & Koltun (2013) do, on the stored 8-bit values (`metrics.ck_mse`, `metrics.ck_lmse`),"
        " estimates encoded back to sRGB after dividing by their 99.5th percentile. Ours: `scene.run_pipeline`"
        " with its default configuration (refinement on), one configuration for every frame.",
        "",
        "Mean over frames (albedo: estimate vs `gt_albedo`; shading: vs `gt_shading`):",
        "",
        table(["estimate", "albedo MSE", "albedo LMSE", "shading MSE", "shading LMSE"], mrows),
        "",
        f"Target: albedo MSE <= {CONSTANT_ALBEDO_MSE} (the constant albedo): {'met' if ok else 'NOT met'}"
        f" ({means['ours'][0]:.4f}).",
        "",
        "Albedo MSE per frame, and the share of pixels with H < 0.7 (cast shadows in `shadow.npy`):",
        "",
        table(["frame", "image", "constant", "Retinex 15", "ours", "ours, shadow cfg", "ours H < 0.7",
               "shadow cfg H < 0.7"], rows),
        "",
        "Time (s; the intrinsic stage, then the whole pipeline with refinement): "
        + ", ".join(f"{n}: {a:.1f} / {b:.1f}" for n, a, b in times)
        + f"; load average at start {load0:.1f} (the 2 cores are shared, so wall time is inflated).",
        "",
        "Pictures (rows: input, our R, our S / our H, true albedo, true shading / with the shadow"
        " configuration: R, H, S):",
        "",
    ]
    lines += [f"![{n}]({p})" for n, p in pics]
    lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("benchmarks/out")
    print(run(out))
