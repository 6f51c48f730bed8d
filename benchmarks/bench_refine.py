"""§3.1 depth refinement (issue 3): normal accuracy against the depth-filter baselines, speed, real frames.

Synthetic noisy rooms (640x480, ``geo_relight.synthetic.make_room_scene``):
the parameters of the refinement and of both baselines were tuned on seed 0
only; the table's mean is over :data:`benchmarks.common.EVAL_SEEDS`. The raw
and baseline normals come from the Open3D estimator
(:func:`geo_relight.geometry.estimate_normals`, default NormalConfig), the
refined ones from the refinement's own (side-window planes by default; the
ablation also shows the Open3D estimator on the refined depth).

Run alone with ``python -m benchmarks.bench_refine`` (writes benchmarks/out/).
"""

from __future__ import annotations

import logging
import time
import warnings
from pathlib import Path

import numpy as np

from geo_relight import refine as R
from geo_relight.baselines import guided_filter_depth, joint_bilateral_depth
from geo_relight.geometry import estimate_normals
from geo_relight.metrics import angular_error_deg, normal_gradient_energy

from .common import EVAL_SEEDS, table

log = logging.getLogger(__name__)

TUNE_SEED = 0
SIZE = (640, 480)
#: Baseline parameters tuned on seed 0 (grid: radius 4-24 x eps 1e-4..1e-1; diameter 15-41 x sigma_color
#: 0.05-1 x sigma_space 4-10); see the report of issue 3.
GUIDED = {"radius": 6, "eps": 1e-3}
BILATERAL = {"diameter": 31, "sigma_color": 1.0, "sigma_space": 5.0}
TARGET_RATIO = 0.75
TARGET_FULL_S = 10.0
TARGET_RTV_S = 1.5
#: ``RefineConfig.normal_shading`` of the option column (the local-ratio shading correction of the output
#: normals, off by default; 30 was the best on seed 0, ``docs/notes/normals_facets.md``).
NORMAL_SHADING = 30.0
#: The confidence-weighted shading term of the depth update (``RefineConfig.data_confidence``, off by default)
#: with the weight it allows, plus the normal-shading option: the best on seed 0 (2026-12-15,
#: ``docs/notes/normals_facets.md``).
CONFIDENCE = {"data_confidence": 0.05, "data_scale": 80.0, "normal_shading": NORMAL_SHADING}
#: The depth update's shading term linearised with the per-surface local lighting of the log-shading fit
#: (``RefineConfig.data_lighting``, off by default; 2026-12-15, ``docs/notes/normals_facets.md``).
LOCAL_LIGHTING = {"data_lighting": "local"}


def _normals_png(path: Path, normals_list) -> None:
    import cv2

    tiles = [np.where(np.any(n != 0, -1, keepdims=True), (n + 1.0) / 2.0, 0.0) for n in normals_list]
    img = np.concatenate(tiles, axis=1)
    if not cv2.imwrite(str(path), np.round(np.clip(img, 0, 1) * 255).astype(np.uint8)[..., ::-1]):
        raise OSError(f"could not write {path}")


def _err(n, scene):
    return angular_error_deg(n, scene.normals, scene.mask)


def curved_mask(scene, erode: int = 2) -> np.ndarray:
    """Pixels with depth on the scene's curved surfaces: spheres and cylinder sides, eroded by ``erode`` px.

    From the ground truth (``geometry_ids``, ``primitives[i].kind``); the erosion keeps the 4-neighbour
    pairs of :func:`geo_relight.metrics.normal_gradient_energy` off the silhouettes and the cylinder caps,
    where the true normal jumps.
    """
    from scipy import ndimage

    out = np.zeros(scene.mask.shape, bool)
    for i, prim in enumerate(scene.primitives):
        sel = scene.geometry_ids == i
        if prim.kind == "cylinder":
            sel &= np.abs(scene.normals @ np.asarray(prim.axis, float)) < 0.5
        elif prim.kind != "sphere":
            continue
        out |= ndimage.binary_erosion(sel, iterations=erode) if erode else sel
    return out & scene.mask


def _curved(n, scene, cm):
    """(mean angular error, normal-gradient energy / the truth's) on the curved-surface mask ``cm``."""
    return (angular_error_deg(n, scene.normals, cm),
            normal_gradient_energy(n, cm) / normal_gradient_energy(scene.normals, cm))


def _rooms(out_dir: Path):
    from geo_relight.synthetic import make_room_scene

    rows, ablation, curved, timings = [], [], [], []
    seeds = (TUNE_SEED, *EVAL_SEEDS)
    for seed in seeds:
        sc = make_room_scene(seed, *SIZE)
        rgb, depth, mask, intr = sc.rgb, sc.depth, sc.mask, sc.intrinsics
        res = R.refine_depth(rgb, depth, mask, intr)
        timings.append(res.timings)
        e_raw, e_ref = _err(res.normals_raw, sc), _err(res.normals, sc)
        cm = curved_mask(sc)
        n_gf = estimate_normals(guided_filter_depth(depth, mask, rgb, **GUIDED), mask, intr)
        n_jb = estimate_normals(joint_bilateral_depth(depth, mask, rgb, **BILATERAL), mask, intr)
        e_gf, e_jb = _err(n_gf, sc), _err(n_jb, sc)
        label = f"{seed} (tuning)" if seed == TUNE_SEED else str(seed)
        rows.append([label, e_raw, e_gf, e_jb, e_ref, e_ref / e_raw])
        # ablation on the same structure image: which part of the method does the work
        kw = {"structure": res.structure}
        e_pre = _err(R.refine_depth(rgb, depth, mask, intr, R.RefineConfig(n_outer=0), **kw).normals, sc)
        n_noshade = R.refine_depth(rgb, depth, mask, intr, R.RefineConfig(data_scale=0.0), **kw).normals
        e_noshade = _err(n_noshade, sc)
        n_nsh = R.refine_depth(rgb, depth, mask, intr, R.RefineConfig(normal_shading=NORMAL_SHADING), **kw).normals
        e_nsh = _err(n_nsh, sc)
        n_conf = R.refine_depth(rgb, depth, mask, intr, R.RefineConfig(**CONFIDENCE), **kw).normals
        n_loc = R.refine_depth(rgb, depth, mask, intr, R.RefineConfig(**LOCAL_LIGHTING), **kw).normals
        # facets: the normals before 2026-12-14 (argmin of the side windows, 16 px; shading term as printed)
        n_argmin = R.refine_depth(rgb, depth, mask, intr, R.RefineConfig(normal_blend=None, normal_window=16.0,
                                                                          data_scale=1.0, albedo_normals="depth"),
                                  **kw).normals
        c_raw, c_ref, c_noshade, c_argmin, c_nsh, c_conf, c_loc = (
            _curved(n, sc, cm) for n in (res.normals_raw, res.normals, n_noshade, n_argmin, n_nsh, n_conf, n_loc))
        curved.append([f"{seed} (tuning)" if seed == TUNE_SEED else str(seed), int(cm.sum()), c_raw[0], c_argmin[0],
                       c_noshade[0], c_ref[0], c_noshade[0] - c_ref[0], c_nsh[0], c_noshade[0] - c_nsh[0], c_conf[0],
                       c_noshade[0] - c_conf[0], c_loc[0], c_noshade[0] - c_loc[0], c_raw[1], c_argmin[1],
                       c_noshade[1], c_ref[1], c_nsh[1], c_conf[1], c_loc[1], _err(n_argmin, sc), _err(n_conf, sc),
                       _err(n_loc, sc)])
        e_uniform = _err(R.refine_depth(rgb, depth, mask, intr, R.RefineConfig(noise_adaptive=False), **kw).normals,
                         sc)
        e_gauss = _err(R.refine_depth(rgb, depth, mask, intr, R.RefineConfig(prefilter="gaussian"), **kw).normals, sc)
        e_nopre = _err(R.refine_depth(rgb, depth, mask, intr, R.RefineConfig(prefilter="none"), **kw).normals, sc)
        e_bil = _err(R.refine_depth(rgb, depth, mask, intr, R.RefineConfig(prefilter="bilateral"), **kw).normals, sc)
        e_pca = _err(R.refine_depth(rgb, depth, mask, intr, R.RefineConfig(output_normals="pca"), **kw).normals, sc)
        e_old = _err(R.refine_depth(rgb, depth, mask, intr, R.RefineConfig(prefilter="bilateral", output_normals="pca"),
                                    **kw).normals, sc)
        ablation.append([label, e_nopre, e_gauss, e_bil, e_pca, e_old, e_pre, e_uniform, e_noshade, e_ref, e_nsh,
                         _err(n_conf, sc)])
        if seed == EVAL_SEEDS[0]:
            _normals_png(out_dir / f"refine_room{seed}_normals.png", [sc.normals, res.normals_raw, n_gf, res.normals])
        log.info("room %d: raw %.2f gf %.2f jb %.2f refined %.2f", seed, e_raw, e_gf, e_jb, e_ref)
    ev = [r for r in rows if not str(r[0]).endswith("(tuning)")]
    mean = ["mean of " + ",".join(map(str, EVAL_SEEDS))] + [float(np.mean([r[i] for r in ev])) for i in range(1, 6)]
    ab_ev = [r for r in ablation if not str(r[0]).endswith("(tuning)")]
    ab_mean = ["mean of eval seeds"] + [float(np.mean([r[i] for r in ab_ev])) for i in range(1, 12)]
    cu_ev = [r for r in curved if not str(r[0]).endswith("(tuning)")]
    cu_mean = ["mean of eval seeds", int(np.sum([r[1] for r in cu_ev]))] + [
        float(np.mean([r[i] for r in cu_ev])) for i in range(2, len(curved[0]))]
    return rows + [mean], ablation + [ab_mean], curved + [cu_mean], timings


def _texture_copy():
    """Checkerboard plane: correlation of the depth error with the albedo, RTV vs a naive refinement."""
    from geo_relight.synthetic import make_plane

    sc = make_plane(1.5, width=320, height=240, checker=True, checker_size=0.03, seed=11, dim=True)
    m = sc.mask.copy()
    b = 12
    m[:b], m[-b:], m[:, :b], m[:, -b:] = False, False, False, False
    alb = sc.albedo @ R.LUMA

    def corr(a):
        x, y = a[m] - a[m].mean(), alb[m] - alb[m].mean()
        return float((x * y).sum() / np.sqrt((x * x).sum() * (y * y).sum()))

    rows = []
    strong = R.RefineConfig(data_scale=1e2, lambda_rho=1e4, tau=10.0)
    for name, cfg in (("default", R.RefineConfig()), ("shading-dominant, constant rho", strong),
                      (f"default + normal_shading {NORMAL_SHADING:g}", R.RefineConfig(normal_shading=NORMAL_SHADING)),
                      ("confidence option " + ", ".join(f"{k} {v:g}" for k, v in CONFIDENCE.items()),
                       R.RefineConfig(**CONFIDENCE)),
                      ("local lighting option", R.RefineConfig(**LOCAL_LIGHTING))):
        res = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics, cfg)
        luma = R.luminance(sc.rgb) / res.intensity_scale
        naive = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics, cfg, structure=luma)
        rows.append([name, angular_error_deg(res.normals_raw, sc.normals, m),
                     angular_error_deg(res.normals, sc.normals, m), angular_error_deg(naive.normals, sc.normals, m),
                     corr(res.depth - sc.depth_clean), corr(naive.depth - sc.depth_clean)])
    return rows


def _speed():
    from geo_relight.synthetic import make_room_scene

    sc = make_room_scene(EVAL_SEEDS[0], *SIZE)
    luma = R.luminance(sc.rgb)
    img = luma / np.percentile(luma[sc.mask], 99)
    rows = []
    for solver in ("cg", "amg"):
        ts = []
        for _ in range(2):
            t0 = time.perf_counter()
            R.rtv_smooth(img, R.RTVConfig(solver=solver))
            ts.append(time.perf_counter() - t0)
        rows.append([f"RTV alone ({solver})", min(ts), TARGET_RTV_S])
    ts, tim = [], None
    for _ in range(2):
        t0 = time.perf_counter()
        tim = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics).timings
        ts.append(time.perf_counter() - t0)
    rows.append(["refine_depth, whole", min(ts), TARGET_FULL_S])
    return rows, tim


def _real(out_dir: Path):
    from geo_relight.datasets import shared_frames

    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for frame in shared_frames():
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                rgbd = frame.load()
                t0 = time.perf_counter()
                res = R.refine_depth(rgbd.rgb, rgbd.depth, rgbd.mask, rgbd.intrinsics)
                dt = time.perf_counter() - t0
            png = out_dir / f"refine_{frame.name}_normals.png"
            _normals_png(png, [res.normals_raw, res.normals])
            d = np.abs(res.depth - rgbd.depth)[rgbd.mask & (rgbd.depth > 0)]
            h, w = rgbd.depth.shape
            rows.append([frame.name, f"{w}x{h}", "ok", dt, float(np.median(d) * 1000), png.name])
        except Exception as exc:  # the benchmark reports failures instead of stopping
            log.exception("refine failed on %s", frame.name)
            rows.append([frame.name, "-", f"FAILED: {type(exc).__name__}: {exc}", float("nan"), float("nan"), "-"])
    return rows


def run(out_dir: Path) -> str:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows, ablation, curved, _ = _rooms(out_dir)
    tex = _texture_copy()
    speed, tim = _speed()
    real = _real(out_dir)
    mean = rows[-1]
    ok_ratio = mean[5] <= TARGET_RATIO
    ok_base = mean[4] < min(mean[2], mean[3])
    lines = [
        "## Depth refinement (issue 3, §3.1)",
        "",
        f"Synthetic noisy rooms {SIZE[0]}x{SIZE[1]} (`make_room_scene`), mean angular error of the normals in"
        " degrees over the valid depth pixels. Raw, guided and joint bilateral use the Open3D PCA estimator"
        " (radius 0.05 m, 30 neighbours), refined its default side-window planes (the PCA estimator on the"
        f" refined depth is in the ablation). Guided filter {GUIDED}, joint bilateral {BILATERAL} (both"
        f" color-guided, tuned on seed {TUNE_SEED}); refinement with the default `RefineConfig` (tuned on seed"
        f" {TUNE_SEED}).",
        "",
        table(["seed", "raw", "guided", "joint bilateral", "refined", "refined / raw"], rows),
        "",
        f"Targets on the evaluation seeds: refined / raw <= {TARGET_RATIO}: "
        f"{'met' if ok_ratio else 'NOT met'} ({mean[5]:.3f}); refined below both baselines: "
        f"{'met' if ok_base else 'NOT met'}.",
        "",
        "Ablation (same structure image; degrees): no prefilter; Gaussian or disparity-bilateral prefilter"
        " instead of the side-window planes; Open3D PCA output normals instead of side-window ones; both"
        " (bilateral + PCA, the defaults before 2026-12-13); prefilter only (no depth update, `n_outer=0`);"
        " uniform fidelity (`noise_adaptive=False`); depth update without the shading term (`data_scale=0`);"
        f" full method; full method plus the shading correction of the output normals (`normal_shading="
        f"{NORMAL_SHADING:g}`, an option, off by default); the confidence option (`{CONFIDENCE}`: the depth"
        " update's shading term weighted per pixel by the fit of the local shading model, a heavier weight, and"
        " the normal shading; off by default).",
        "",
        table(["seed", "no prefilter", "gaussian prefilter", "bilateral prefilter", "PCA normals",
               "bilateral + PCA", "prefilter only", "uniform fidelity", "no shading", "full",
               "full + normal shading", "confidence option"], ablation),
        "",
        "Curved surfaces (facets): the pixels with depth on spheres and cylinder sides, from the ground truth"
        " (`geometry_ids`, `primitives[i].kind`), eroded by 2 px (`curved_mask`). Mean angular error (degrees)"
        " and the normal-gradient energy `mean |n_q - n_p|^2` over 4-neighbour pairs divided by the truth's"
        " on the same pairs (`metrics.normal_gradient_energy`; 1 = as smooth as the truth, flat facets raise"
        " it, over-smoothing lowers it). `argmin`: the output normals before 2026-12-14 (the winning side"
        " window alone, 16 px, shading term on forward-difference normals at weight 1; its image-wide error"
        " in the last column); `no shading`: the defaults with `data_scale=0`; `shading gain`: `no shading`"
        " minus `full`, the §3.1 shading term's margin on curved surfaces; `+ normal shading`: the defaults with"
        f" the option `normal_shading={NORMAL_SHADING:g}` (`refine.shading_normals`, a local-ratio shading"
        " correction of the output normals), its margin over `no shading` (no shading term of either kind);"
        f" `+ confidence`: the option `{CONFIDENCE}` (`RefineConfig.data_confidence`: the depth update's shading"
        " term weighted per pixel by how well the local model `log S = a0 + a1 . N` explains `S`, where albedo"
        " texture leaks into `S` it fades), its margin over `no shading`, its image-wide error in the next-to-last"
        f" column; `+ local lighting`: the option `{LOCAL_LIGHTING}` (`RefineConfig.data_lighting`: the depth"
        " update's shading term linearised with the light vector of that local fit inside each surface instead"
        " of the global SH-1's), its margin over `no shading`, its image-wide error in the last column.",
        "",
        table(["seed", "curved px", "err raw", "err argmin", "err no shading", "err full", "shading gain",
               "err + normal shading", "its gain", "err + confidence", "its gain", "err + local lighting",
               "its gain", "energy raw", "energy argmin", "energy no shading", "energy full",
               "energy + normal shading", "energy + confidence", "energy + local lighting", "argmin, whole image",
               "+ confidence, whole image", "+ local lighting, whole image"], curved),
        "",
        "Texture copy on a checkerboard plane (320x240, 3 cm cells, dim, noisy depth; 12 px border excluded):"
        " normal errors (degrees) and the correlation of the depth error with the albedo, for the RTV"
        " structure image vs a naive refinement fed the raw luma. The normal-shading option changes the"
        " normals only, so its texture copy shows in the normal errors, not in the depth correlation.",
        "",
        table(["config", "raw err", "RTV err", "naive err", "corr RTV", "corr naive"], tex),
        "",
        "Speed (wall clock, best of 2, 640x480; only meaningful on an idle machine):",
        "",
        table(["what", "seconds", "target s"], speed),
        "",
        "Step times of the last full run (s): " + ", ".join(f"{k} {v:.2f}" for k, v in tim.items()) + ".",
        "",
        "Real frames (`shared_frames()`), default config. Pictures: raw | refined normals as RGB ="
        " (n + 1) / 2; `median |dz|` is the median depth change in mm.",
        "",
        table(["frame", "size", "status", "seconds", "median |dz| mm", "picture"], real),
        "",
        f"Synthetic picture: `refine_room{EVAL_SEEDS[0]}_normals.png` (true | raw | guided | refined).",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    out = Path(__file__).resolve().parent / "out"
    text = run(out)
    (out / "bench_refine.md").write_text(text)
    print(text)
