"""Relighting (issue 5): edit speed, envmap round trips, and accuracy against ground truth.

``python -m benchmarks.bench_relight [--pipeline] [--size 320x240]`` prints the
Markdown section; ``run(out_dir)`` is what ``benchmarks/run_all.py`` calls.

Ground truth comes from :func:`geo_relight.synthetic.render_relit` (distant cap
lights ray-traced with furniture occlusion, gamma and exposure on the true
shading). The score is the scale-invariant PSNR of
:func:`geo_relight.metrics.si_psnr` (best global gain in linear, PSNR in
sRGB) over all pixels.

Decompositions (the ``decompose(scene, refine) -> object`` argument):

``oracle``    the true shading ``S`` and ``R = I / S`` from the noisy input
              (so ``R S`` is exactly the input), lighting fitted by
              :func:`geo_relight.relight.estimate_lighting` on the true
              normals (``refine=True``, a perfect refinement) or on the
              normals of the raw Kinect-like depth (``refine=False``).
              Validates the relighting itself; an upper bound for the real
              pipeline. Cast shadows use the true depth (``refine=True``) or
              the raw depth (``refine=False``), holes kept.
``pipeline``  :func:`geo_relight.scene.run_pipeline` (refinement §3.1,
              intrinsic decomposition §3.2, lighting §3.3); minutes per scene.

Beside si-PSNR (issue 13): the SSIM of the sRGB luma and the log-luma
gradient error (:func:`geo_relight.metrics.ssim_luma`,
:func:`geo_relight.metrics.gradient_error`, both after the best gain), the
visible noise (:func:`geo_relight.denoise.relative_noise`, relit over
input), and the same scores on depth holes: the scene is decomposed again
with its depth removed in blobs covering 10 % of the image
(:func:`hole_blobs`) and those pixels are scored under the gain of the whole
image, against the pixels that kept their depth.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from geo_relight import envmap, relight, sh

try:  # run_all imports us as a package module; ``python benchmarks/bench_relight.py`` as a script
    from .common import EVAL_SEEDS, table
except ImportError:  # pragma: no cover
    from benchmarks.common import EVAL_SEEDS, table

TARGET_MS = 30.0
TARGET_GAIN_DB = 6.0

#: The benchmark's edits: add_light from several directions (camera frame, toward the light), gamma, exposure.
ADD_LIGHTS = {
    "ceiling": {"type": "add_light", "direction": [0.0, -1.0, 0.2], "radius_deg": 25, "intensity": 8},
    "left": {"type": "add_light", "direction": [-1.0, -0.4, -0.3], "radius_deg": 20, "intensity": 10},
    "right": {"type": "add_light", "direction": [1.0, -0.4, -0.3], "radius_deg": 20, "intensity": 10},
    "camera": {"type": "add_light", "direction": [0.1, -0.2, -1.0], "radius_deg": 15, "intensity": 15},
    "right warm": {"type": "add_light", "direction": [0.7, -0.7, 0.1], "radius_deg": 30, "intensity": 5,
                   "color": [1.0, 0.8, 0.6]},
}
#: The same lights four times as intense: relighting a dark room rather than touching it up.
STRONG = 4.0
ADD_LIGHTS.update(
    {f"{k} x{STRONG:g}": {**v, "intensity": v["intensity"] * STRONG} for k, v in list(ADD_LIGHTS.items())}
)
OTHER_EDITS = {
    "gamma 0.7": {"type": "gamma", "gamma": 0.7},
    "exposure 2": {"type": "exposure", "gain": 2.0},
}


#: Share of a scene's pixels whose depth :func:`hole_blobs` removes.
HOLE_FRACTION = 0.10
#: Issue 13: hole pixels within this many dB si-PSNR of the valid pixels.
TARGET_HOLE_GAP_DB = 3.0
TARGET_SSIM = 0.90
TARGET_GRADIENT_ERROR = 0.05
#: Room families scored beside the default ``point`` rooms (:func:`geo_relight.synthetic.make_room_scene`).
FAMILIES = ("sun", "two_lights", "lamp_wall")


def hole_blobs(scene, fraction: float = HOLE_FRACTION) -> np.ndarray:
    """(H, W) bool: smooth random blobs over ``fraction`` of the image, inside the pixels that have depth.

    Gaussian-blurred white noise (sigma ``W / 40`` px, so blobs of roughly
    10-40 px at 320 wide) thresholded at the quantile that covers
    ``fraction`` of all pixels; seeded by the scene's seed (``seed + 1000``).
    """
    import cv2

    h, w = scene.mask.shape
    rng = np.random.default_rng(int(scene.seed) + 1000)
    f = cv2.GaussianBlur(rng.standard_normal((h, w)), (0, 0), w / 40)
    m = scene.mask
    thr = np.quantile(f[m], 1.0 - fraction * m.size / m.sum())
    return (f > thr) & m


def without_depth(scene, holes: np.ndarray):
    """The scene with its depth removed at ``holes`` (what a sensor that missed them would give)."""
    from dataclasses import replace

    mask = scene.mask & ~holes
    return replace(scene, depth=np.where(mask, scene.depth, 0.0).astype(np.float32), mask=mask)


# --- decompositions --------------------------------------------------------------------------


def oracle_decomposition(scene, refine: bool = True):
    """True shading with ``R = I / S``; lighting on true (refine) or raw-depth normals."""
    from geo_relight.geometry import estimate_normals

    s = scene.shading.astype(np.float32)
    r = (scene.rgb / np.maximum(s, 1e-6)[..., None]).astype(np.float32)
    if refine:
        normals = scene.normals
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            normals = estimate_normals(scene.depth, scene.mask, scene.intrinsics)
    li = relight.estimate_lighting(s, normals, scene.mask)
    depth = np.where(scene.mask, scene.depth_clean, 0.0).astype(np.float32) if refine else scene.depth
    return SimpleNamespace(reflectance=r, shading=s, shadow=np.ones_like(s), normals=normals,
                           mask=scene.mask, detail=li.detail, irradiance=li.irradiance, depth=depth,
                           intrinsics=scene.intrinsics)


def pipeline_decomposition(scene, refine: bool = True):
    """The real pipeline (:func:`geo_relight.scene.run_pipeline`)."""
    from geo_relight.scene import PipelineConfig, run_pipeline

    cfg = PipelineConfig() if refine else PipelineConfig(refine=None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return run_pipeline(scene.rgb, scene.depth, scene.mask, scene.intrinsics, config=cfg)


DECOMPOSITIONS = {"oracle": oracle_decomposition, "pipeline": pipeline_decomposition}


def _relighter(d, **kw) -> relight.Relighter:
    return relight.Relighter(d.reflectance, d.shading, d.detail, d.normals, d.mask, d.irradiance,
                             shadow=d.shadow, depth=d.depth, intrinsics=d.intrinsics, **kw)


#: Columns of the accuracy table; the last two (LIME) only on gamma edits.
COLUMNS = ["additive", "paper", "additive+shadows", "paper+shadows", "no-denoise", "no-inpaint", "no-refine",
           "input", "input denoised", "LIME", "LIME+denoise"]
#: Columns that also get SSIM and the gradient error.
STRUCTURE_COLUMNS = ["default", "no-denoise", "no-inpaint", "input"]

_GT: dict = {}


def _ground_truth(scene, name: str, edit: dict) -> np.ndarray:
    """``render_relit`` of one edit, cached for the run (the holes section re-scores the same scenes)."""
    from geo_relight import synthetic

    key = (scene.family, int(scene.seed), scene.mask.shape, name)
    got = _GT.get(key)
    if got is None:
        got = _GT[key] = synthetic.render_relit(scene, [edit])
    return got


def _structure(img, gt, mask=None, full=None) -> tuple[float, float, float]:
    """(si-PSNR, SSIM, gradient error) over ``mask``, the gain fitted over ``full`` (default: ``mask``)."""
    from geo_relight.metrics import gradient_error, si_psnr, ssim_luma

    pairs = mask
    if mask is not None and full is not None:  # hole pixels: the seams with their border count too
        import cv2

        pairs = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    return (si_psnr(img, gt, mask, gain_mask=full), ssim_luma(img, gt, mask, gain_mask=full),
            gradient_error(img, gt, pairs, gain_mask=full))

#: Column of the accuracy table that the library's defaults produce.
DEFAULT_COLUMN = relight.DEFAULT_MODEL + ("+shadows" if relight.DEFAULT_CAST_SHADOWS else "")


# --- sections --------------------------------------------------------------------------------


def bench_speed(size=(640, 480), repeat: int = 20) -> tuple[str, dict]:
    """Median time of one global edit on a synthetic 640x480 scene, after precompute."""
    from geo_relight import synthetic

    w, h = size
    scene = synthetic.make_room_scene(0, w, h)
    d = oracle_decomposition(scene)
    t0 = time.perf_counter()
    rel = _relighter(d)
    t_init = time.perf_counter() - t0
    t0 = time.perf_counter()
    rel.reflectance()  # the denoised reflectance, built once on the first render
    t_denoise = time.perf_counter() - t0
    res = {("denoise", "first"): 1e3 * t_denoise}
    cases = {
        "add_light (white)": [ADD_LIGHTS["ceiling"]],
        "add_light (colored)": [ADD_LIGHTS["right warm"]],
        "remove_light": [{"type": "remove_light", "direction": [0.0, -1.0, 0.0], "radius_deg": 40}],
        "exposure": [OTHER_EDITS["exposure 2"]],
        "gamma": [OTHER_EDITS["gamma 0.7"]],
    }
    rows = []
    # a frame with a NYU-like invalid border and blobs: a fifth of the pixels without depth
    holed = without_depth(scene, _border(scene.mask, 40) | hole_blobs(scene, 0.10))
    rel_holes = _relighter(oracle_decomposition(holed))
    rel_holes._rh_dn = rel.reflectance()  # the same photo: skip a second denoising
    t0 = time.perf_counter()
    rel_holes.hole_fill()
    t_fill = time.perf_counter() - t0
    res[("inpaint", "first")] = 1e3 * t_fill
    n_holes = int(rel_holes.inpainted.sum())
    for name, edits in list(cases.items())[:3]:
        cases[f"{name}, {100 * n_holes / scene.mask.size:.0f} % holes"] = (edits, rel_holes)
    for name, edits in cases.items():
        r = rel
        if isinstance(edits, tuple):
            edits, r = edits
        for model in relight.MODELS:
            r.render(edits, model=model, cast_shadows=False)  # warm-up
            ts = []
            for _ in range(repeat):
                t0 = time.perf_counter()
                r.render(edits, model=model, cast_shadows=False)
                ts.append(time.perf_counter() - t0)
            ms = 1e3 * float(np.median(ts))
            res[(name, model)] = ms
            rows.append([name, model, ms, 1e3 * float(np.min(ts)), "yes" if ms < TARGET_MS else "NO"])
    # cast shadows: the first render of a light traces its visibility (the first of all also builds
    # the mesh), later renders of the same (direction, radius) reuse it
    shadowed = {}
    for name in ("ceiling", "left"):
        edits = [ADD_LIGHTS[name]]
        t0 = time.perf_counter()
        rel.render(edits, cast_shadows=True)
        first = 1e3 * (time.perf_counter() - t0)
        ts = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            rel.render(edits, cast_shadows=True)
            ts.append(time.perf_counter() - t0)
        ms = 1e3 * float(np.median(ts))
        shadowed[name] = first
        res[(f"add_light {name} shadowed", "cached")] = ms
        res[(f"add_light {name} shadowed", "first")] = first
        rows.append([f"add_light {name} + shadows (first: {first:.0f} ms, tracing {rel.shadow_samples} rays/px)",
                     relight.DEFAULT_MODEL, ms, 1e3 * float(np.min(ts)), "yes" if ms < TARGET_MS else "NO"])
    text = "\n".join([
        f"### Speed: one global edit at {w}x{h}",
        "",
        f"Relighter construction (SH basis at every pixel, nearest-valid normal fill): {t_init * 1e3:.0f} ms;"
        f" the denoised reflectance, built on the first render: {t_denoise * 1e3:.0f} ms. The `% holes` rows"
        f" relight the same scene with its depth also removed in a 40-px border and blobs ({n_holes} inpainted"
        f" pixels); their hole operator (`geo_relight.inpaint.HoleFill`) took {t_fill * 1e3:.0f} ms to build,"
        " on the first render, and each new light's field one solve (in the warm-up render)."
        f" {repeat} renders after a warm-up, including parsing the edit (the minimum is the cost on an"
        " idle machine; the median includes whatever else runs):",
        "",
        table(["edit", "model", "median ms", "min ms", f"median < {TARGET_MS:.0f} ms"], rows),
        "",
    ])
    return text, res


def _border(mask: np.ndarray, width_640: int) -> np.ndarray:
    """(H, W) bool: a band along the left and top edges, ``width_640`` px at 640 wide (NYU's invalid border)."""
    b = np.zeros(mask.shape, bool)
    k = max(1, round(width_640 * mask.shape[1] / 640))
    b[:, :k] = True
    b[: k // 2] = True
    return b


def bench_roundtrip(out_dir: Path) -> tuple[str, dict]:
    """Export the environment of seed 0 and re-import it in every layout and method."""
    from geo_relight import synthetic

    scene = synthetic.make_room_scene(0, 160, 120)
    e = sh.fit_sh(scene.shading, scene.normals, scene.mask)
    env = np.repeat(sh.irradiance_to_radiance(e)[:, None], 3, axis=1)
    neg = float(envmap.render_cube(env, 64).min())
    scale = float(np.abs(env[0]).max())
    rows, res = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for layout, ext in (("cross", "png"), ("faces", "png"), ("equirect", "png"), ("cross", "exr"),
                            ("equirect", "exr")):
            p = Path(tmp) / f"env_{layout}.{ext}"
            exp = envmap.export_envmap(env, p, layout=layout, size=64)
            for method in ("texel", "samples"):
                t0 = time.perf_counter()
                back = envmap.import_envmap(p, exposure=exp, method=method)
                t_ms = 1e3 * (time.perf_counter() - t0)
                ref = envmap.import_envmap(p, exposure=exp, method=method, reference=env)
                err = float(np.abs(back - env).max()) / scale
                err_ref = float(np.abs(ref - env).max()) / scale
                res[(layout, ext, method)] = err
                rows.append([f"{layout} .{ext}", method, 100 * err, 100 * err_ref, t_ms])
        envmap.export_envmap(env, out_dir / "relight_env_cross.png", layout="cross", size=64)
    text = "\n".join([
        "### Environment export / re-import (seed 0, order-2 radiance of the true shading)",
        "",
        "Max coefficient error relative to |L_00| after export (size 64, default exposure: maximum at 1/4)"
        " and re-import; `with reference` adds back what the export lost from the known unedited"
        " environment (what `Relighter` does for `envmap` edits).",
        f" Minimum radiance of this environment: {neg:.3g} (negative values are clipped in PNG).",
        "",
        table(["file", "projection", "error %", "error % with reference", "import ms"], rows),
        "",
    ])
    return text, res


def _si_psnr(pred, true):
    from geo_relight.metrics import si_psnr

    return si_psnr(pred, true)


def bench_accuracy(decomposition: str = "oracle", seeds=EVAL_SEEDS, size=(320, 240), out_dir: Path | None = None):
    """si-PSNR (dB) of relit images against ground truth, per edit, averaged over seeds."""
    from geo_relight import baselines, synthetic
    from geo_relight.denoise import DEFAULT_STRENGTH, denoise, relative_noise

    decompose = DECOMPOSITIONS[decomposition]
    w, h = size
    names = list(ADD_LIGHTS) + list(OTHER_EDITS)
    cols = COLUMNS
    n_main = len(COLUMNS) - 2  # columns averaged over add_light edits (all but the two LIMEs)
    scores = {(n, c): [] for n in names for c in cols}
    struct = {(n, c): [] for n in names for c in STRUCTURE_COLUMNS}
    noise = {n: [] for n in names}  # relit / input relative noise of the default
    t_decomp = []
    for seed in seeds:
        scene = synthetic.make_room_scene(seed, w, h)
        t0 = time.perf_counter()
        dec = decompose(scene, refine=True)
        rel = _relighter(dec)
        rel_near = _relighter(dec, inpaint=None)
        rel_raw = _relighter(decompose(scene, refine=False))
        t_decomp.append(time.perf_counter() - t0)
        rgb_dn = denoise(scene.rgb)
        noise_in = relative_noise(scene.rgb)
        for name in names:
            edit = {**ADD_LIGHTS, **OTHER_EDITS}[name]
            gt = _ground_truth(scene, name, edit)
            for model in relight.MODELS:
                for shadows in (False, True):
                    col = model + ("+shadows" if shadows else "")
                    scores[(name, col)].append(_si_psnr(rel.render([edit], model=model, cast_shadows=shadows), gt))
            imgs = {"default": rel.render([edit]), "no-denoise": rel.render([edit], denoise=False),
                    "no-inpaint": rel_near.render([edit]), "input": scene.rgb}
            for c, img in imgs.items():
                struct[(name, c)].append(_structure(img, gt))
            noise[name].append(relative_noise(imgs["default"]) / noise_in)
            scores[(name, "no-denoise")].append(struct[(name, "no-denoise")][-1][0])
            scores[(name, "no-inpaint")].append(struct[(name, "no-inpaint")][-1][0])
            scores[(name, "no-refine")].append(_si_psnr(rel_raw.render([edit]), gt))
            scores[(name, "input")].append(_si_psnr(scene.rgb, gt))
            scores[(name, "input denoised")].append(_si_psnr(rgb_dn, gt))
            if edit["type"] == "gamma":
                scores[(name, "LIME")].append(_si_psnr(baselines.lime(scene.rgb, gamma=edit["gamma"]), gt))
                scores[(name, "LIME+denoise")].append(
                    _si_psnr(baselines.lime(scene.rgb, gamma=edit["gamma"], denoise=DEFAULT_STRENGTH), gt))
            if out_dir is not None and seed == seeds[0] and name == "left":
                from geo_relight.io import write_png8

                g = 1.0 / max(float(np.percentile(gt, 99)), 1e-6)
                pics = [scene.rgb, rel.render([edit], model="paper", cast_shadows=False, denoise=False),
                        rel.render([edit], denoise=False), rel.render([edit]), gt]
                write_png8(out_dir / f"relight_{decomposition}_left.png", np.concatenate(pics, axis=1) * g)
    mean = {k: (float(np.mean(v)) if v else float("nan")) for k, v in scores.items()}
    rows = [[n] + [mean[(n, c)] if scores[(n, c)] else "-" for c in cols] for n in names]
    add = {c: float(np.mean([mean[(n, c)] for n in ADD_LIGHTS])) for c in cols[:n_main]}
    groups = {"moderate": [n for n in ADD_LIGHTS if " x" not in n],
              f"x{STRONG:g}": [n for n in ADD_LIGHTS if " x" in n]}
    for g, members in groups.items():
        add[g] = {c: float(np.mean([mean[(n, c)] for n in members])) for c in cols[:n_main]}
        rows.append([f"**mean add_light {g}**"] + [add[g][c] for c in cols[:n_main]] + ["-", "-"])
    rows.append(["**mean add_light all**"] + [add[c] for c in cols[:n_main]] + ["-", "-"])
    smean = {k: np.mean(v, axis=0) for k, v in struct.items()}
    srows = [[n] + [f"{smean[(n, c)][1]:.3f} / {smean[(n, c)][2]:.4f}" for c in STRUCTURE_COLUMNS]
             + [float(np.max(noise[n]))] for n in names]
    sadd = {c: np.mean([smean[(n, c)] for n in ADD_LIGHTS], axis=0) for c in STRUCTURE_COLUMNS}
    srows.append(["**mean add_light**"] + [f"{sadd[c][1]:.3f} / {sadd[c][2]:.4f}" for c in STRUCTURE_COLUMNS]
                 + [float(np.max([noise[n] for n in ADD_LIGHTS]))])
    structure = {"rows": srows, "add_light": {c: sadd[c].tolist() for c in STRUCTURE_COLUMNS},
                 "per_edit": {f"{k[0]} | {k[1]}": v.tolist() for k, v in smean.items()},
                 "noise_ratio_max": {n: float(np.max(v)) for n, v in noise.items()}}
    return rows, mean, add, float(np.mean(t_decomp)), structure


def bench_holes(decomposition: str = "oracle", seeds=EVAL_SEEDS, size=(320, 240), families=FAMILIES,
                out_dir: Path | None = None):
    """Depth removed in blobs over 10 % of each scene: hole pixels against valid ones, per add_light edit.

    Returns the per-edit rows (point rooms), the per-family rows and a
    summary. Hole scores use the gain of the whole image.
    """
    from geo_relight import synthetic

    decompose = DECOMPOSITIONS[decomposition]
    w, h = size
    per_edit = {n: {k: [] for k in ("blob", "blob near", "valid", "all", "natural")} for n in ADD_LIGHTS}
    fam_rows, fam = [], {}
    for family in ("point",) + tuple(families):
        acc = {k: [] for k in ("all", "input", "blob", "valid", "blob near", "noise")}
        for seed in seeds:
            from geo_relight.denoise import relative_noise

            scene = synthetic.make_room_scene(seed, w, h, family=family)
            blobs = hole_blobs(scene)
            holed = without_depth(scene, blobs)
            dec = decompose(holed, refine=True)
            rel, rel_near = _relighter(dec), _relighter(dec, inpaint=None)
            valid = holed.mask
            natural = ~scene.mask
            full = np.ones_like(valid)
            noise_in = relative_noise(scene.rgb)
            if family != "point":  # the point rooms' whole-image scores are in the accuracy section
                dec_plain = decompose(scene, refine=True)
                rel_plain = _relighter(dec_plain)
            for name, edit in ADD_LIGHTS.items():
                gt = _ground_truth(scene, name, edit)
                img, near = rel.render([edit]), rel_near.render([edit])
                sb, sn = _structure(img, gt, blobs, full), _structure(near, gt, blobs, full)
                sv = _structure(img, gt, valid, full)
                acc["blob"].append(sb)
                acc["blob near"].append(sn)
                acc["valid"].append(sv)
                if family == "point":
                    d = per_edit[name]
                    d["blob"].append(sb)
                    d["blob near"].append(sn)
                    d["valid"].append(sv)
                    d["natural"].append(_structure(img, gt, natural, full))
                else:
                    plain = rel_plain.render([edit])
                    acc["all"].append(_structure(plain, gt))
                    acc["input"].append(_structure(scene.rgb, gt))
                    acc["noise"].append(relative_noise(plain) / noise_in)
                if out_dir is not None and family == "point" and seed == seeds[0] and name == "left x4":
                    _hole_picture(out_dir / f"relight_{decomposition}_holes.png", scene, blobs, near, img, gt)
        m = {k: np.mean(v, axis=0) for k, v in acc.items() if v}
        fam[family] = {k: np.asarray(v).tolist() for k, v in m.items()}
        if family != "point":
            fam_rows.append([family, m["all"][0], m["all"][0] - m["input"][0], m["all"][1], m["all"][2],
                             m["blob"][0], m["valid"][0], m["blob"][0] - m["valid"][0], m["blob near"][0],
                             float(np.max(acc["noise"]))])
        else:
            fam_rows.append(["point", "(above)", "", "", "", m["blob"][0], m["valid"][0], m["blob"][0] - m["valid"][0],
                             m["blob near"][0], "(above)"])
    rows = []
    for name, d in per_edit.items():
        b, bn, v = (np.mean(d[k], axis=0) for k in ("blob", "blob near", "valid"))
        nat = np.mean(d["natural"], axis=0)
        rows.append([name, b[0], b[1], b[2], bn[0], bn[1], bn[2], v[0], v[1], v[2], b[0] - v[0], nat[0]])
    mean = np.mean([r[1:] for r in rows], axis=0).tolist()
    rows.append(["**mean**"] + mean)
    summary = {"blob_si_psnr": mean[0], "blob_ssim": mean[1], "blob_gradient_error": mean[2],
               "blob_si_psnr_nearest_normal": mean[3], "valid_si_psnr": mean[6], "gap_db": mean[9],
               "families": fam}
    return rows, fam_rows, summary


def _hole_picture(path: Path, scene, blobs, near, img, gt) -> None:
    """Input with the removed depth outlined, the nearest-normal relight, the inpainted one, ground truth."""
    import cv2

    from geo_relight.io import write_png8

    g = 1.0 / max(float(np.percentile(gt, 99)), 1e-6)
    edge = (cv2.dilate(blobs.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0) & ~blobs
    inp = scene.rgb * (g * float(np.percentile(gt, 50)) / max(float(np.percentile(scene.rgb, 50)), 1e-6))
    inp = inp.copy()
    inp[edge] = (1.0, 0.0, 1.0)
    a_near = float(np.sum(near * gt) / max(np.sum(near * near), 1e-12))
    a_img = float(np.sum(img * gt) / max(np.sum(img * img), 1e-12))
    sheet = np.concatenate([inp, a_near * near * g, a_img * img * g, gt * g], axis=1)
    write_png8(path, np.repeat(np.repeat(sheet, 2, axis=0), 2, axis=1))  # twice the size: the holes are small


def run(out_dir: Path, *, decomposition: str = "oracle", size=(320, 240), seeds=EVAL_SEEDS) -> str:
    """The Markdown section of ``benchmarks/out/REPORT.md``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    speed_text, speed = bench_speed()
    rt_text, rt = bench_roundtrip(out_dir)
    rows, mean, add, t_dec, structure = bench_accuracy(decomposition, seeds, size, out_dir)
    hole_rows, fam_rows, holes = bench_holes(decomposition, seeds, size, out_dir=out_dir)
    label = "ORACLE decomposition (true shading, R = I / S)" if decomposition == "oracle" else "real pipeline"
    best = max(("additive", "paper", "additive+shadows", "paper+shadows"), key=lambda m: add[m])
    gains = {g: add[g][DEFAULT_COLUMN] - add[g]["input"] for g in ("moderate", f"x{STRONG:g}")}
    gain = add[DEFAULT_COLUMN] - add["input"]
    gain_dn = add[DEFAULT_COLUMN] - add["input denoised"]
    gain_nodn = add["no-denoise"] - add["input"]
    gamma_rows = [n for n in OTHER_EDITS if OTHER_EDITS[n]["type"] == "gamma"]
    beat_lime = all(mean[(n, DEFAULT_COLUMN)] > max(mean[(n, "LIME")], mean[(n, "LIME+denoise")]) for n in gamma_rows)
    worst_ms = max(v for (name, model), v in speed.items() if name.startswith("add_light") and model in relight.MODELS)
    shadow_ms = max(v for (name, kind), v in speed.items() if name.endswith("shadowed") and kind == "first")
    summary = {
        "decomposition": decomposition,
        "add_light_gain_db": gain,
        "add_light_gain_db_by_strength": gains,
        "add_light_gain_db_over_denoised_input": gain_dn,
        "add_light_gain_db_without_denoising": gain_nodn,
        "beats_lime_on_gamma": beat_lime,
        "best_model": best,
        "worst_add_light_ms": worst_ms,
        "first_shadowed_add_light_ms": shadow_ms,
        "denoise_first_ms": speed[("denoise", "first")],
        "default_column": DEFAULT_COLUMN,
        "add_light_ssim": structure["add_light"]["default"][1],
        "add_light_gradient_error": structure["add_light"]["default"][2],
        "add_light_noise_ratio_max": max(structure["noise_ratio_max"][n] for n in ADD_LIGHTS),
        "noise_ratio_max": structure["noise_ratio_max"],
        "holes": holes,
        "worst_add_light_ms_holes": max(v for (name, model), v in speed.items()
                                        if name.startswith("add_light") and name.endswith("holes")),
    }
    (out_dir / f"bench_relight_{decomposition}.json").write_text(
        json.dumps({"summary": summary, "si_psnr": {f"{k[0]} | {k[1]}": v for k, v in mean.items()},
                    "structure": structure["per_edit"],
                    "roundtrip": {" ".join(k): v for k, v in rt.items()}}, indent=1, default=float))
    sa = structure["add_light"]
    s_def, s_in = sa["default"], sa["input"]
    ok_struct = s_def[1] >= TARGET_SSIM and s_def[2] <= TARGET_GRADIENT_ERROR
    noise_max = summary["add_light_noise_ratio_max"]
    noise_all = max(structure["noise_ratio_max"].values())
    gap = holes["gap_db"]
    gain_holes = holes["blob_si_psnr"] - holes["blob_si_psnr_nearest_normal"]
    w, h = size
    return "\n".join([
        "## Relighting (issue 5)",
        "",
        speed_text,
        rt_text,
        f"### Accuracy against ground truth: {label}",
        "",
        f"si-PSNR in dB, mean over seeds {list(seeds)} at {w}x{h} (decomposition {t_dec:.1f} s per scene)."
        " `additive`/`paper`: the method with each model (true normals), unoccluded added light;"
        " `+shadows`: the same with cast shadows from the depth mesh (`Relighter(cast_shadows=True)`);"
        " all four with the denoised reflectance (the default); `no-denoise`: the defaults with"
        " `denoise=False` (the photo's own noise);"
        " `no-inpaint`: the defaults with `inpaint=None` (pixels without depth relit from the nearest"
        " valid normal, as before issue 13);"
        " `no-refine`: the defaults with normals and depth of the raw capture;"
        " `input`: the input with its best global gain; `input denoised`: the same after"
        " `geo_relight.denoise.denoise`;"
        " `LIME`: Guo et al. 2016 with gamma = the edit's (sRGB domain); `LIME+denoise`: with its"
        " denoising step (NL-means for BM3D, recomposed by the illumination).",
        "",
        table(["edit"] + COLUMNS, rows),
        "",
        f"Defaults `{DEFAULT_COLUMN}`; closest to ground truth on add_light here: `{best}` ("
        + ", ".join(f"{c} {add[c]:.2f}" for c in ("additive", "paper", "additive+shadows", "paper+shadows"))
        + " dB)."
        f" Gain over the input on add_light, all {len(ADD_LIGHTS)}: {gain:+.2f} dB (target >= {TARGET_GAIN_DB:.0f}:"
        f" {'met' if gain >= TARGET_GAIN_DB else 'NOT met'}; "
        + ", ".join(f"{g} {v:+.2f} dB" for g, v in gains.items())
        + f"); over the denoised input {gain_dn:+.2f} dB; without denoising {gain_nodn:+.2f} dB over the input."
        + (" With the oracle R = I / S the `exposure 2` row equals the input's: the input's noise caps"
           " every method (moderate edits cannot gain more than that row minus the input's score)."
           if decomposition == "oracle" else "")
        + " Beats LIME (with and without its denoising) on gamma edits: "
        f"{'yes' if beat_lime else 'NO'}; slowest unshadowed add_light edit {worst_ms:.1f} ms (target <"
        f" {TARGET_MS:.0f}); first shadowed add_light at 640x480 {shadow_ms:.0f} ms (then cached).",
        "",
        "### Structure and noise (issue 13)",
        "",
        "Per edit, mean over the seeds: SSIM of the sRGB luma / log-luma gradient error, both after the best"
        " gain (`geo_relight.metrics.ssim_luma`, `gradient_error`), for the defaults, the defaults without"
        " denoising, without inpainting, and the input. `noise ratio`: the default's relit visible noise"
        " (`geo_relight.denoise.relative_noise`: Immerkaer sigma over the mean, in the 8-bit sRGB encoding)"
        " over the input's, the largest over the seeds (an edit must not raise it: <= 1).",
        "",
        table(["edit"] + [f"{c}: SSIM / grad" for c in STRUCTURE_COLUMNS] + ["noise ratio (max)"],
              structure["rows"]),
        "",
        f"Mean over the {len(ADD_LIGHTS)} add_light edits: si-PSNR {add[DEFAULT_COLUMN]:.2f} dB, SSIM"
        f" {s_def[1]:.3f}, gradient error {s_def[2]:.4f} (input {s_in[1]:.3f} / {s_in[2]:.4f}); target SSIM >="
        f" {TARGET_SSIM:.2f} and gradient error <= {TARGET_GRADIENT_ERROR:.2f}: {'met' if ok_struct else 'NOT met'}."
        f" Noise ratio at most {noise_max:.3f} on add_light, {noise_all:.3f} over every edit here"
        f" ({'met' if noise_all <= 1.0 else 'NOT met'}).",
        "",
        f"### Depth holes: {100 * HOLE_FRACTION:.0f} % of each scene's depth removed in blobs",
        "",
        "Each scene decomposed again after removing its depth in smooth blobs over"
        f" {100 * HOLE_FRACTION:.0f} % of the image (`hole_blobs`), then relit by the same edits. Scores of"
        " the blob pixels (si-PSNR, SSIM over them; gradient error over the pairs that touch them, seams"
        " included) under the gain of the whole image: `inpainted` (the default: the shading-change ratio"
        " interpolated from the surrounding surface, `geo_relight.inpaint`), `nearest normal`"
        " (`inpaint=None`), and the pixels that kept their depth (`valid`). `natural holes`: the"
        " scene's own missing depth (silhouettes, grazing walls, dropouts), inpainted.",
        "",
        table(["edit", "inpainted dB", "SSIM", "grad", "nearest normal dB", "SSIM", "grad", "valid dB", "SSIM",
               "grad", "inpainted - valid dB", "natural holes dB"], hole_rows),
        "",
        f"Hole pixels {gap:+.2f} dB from the valid ones (target: within {TARGET_HOLE_GAP_DB:.0f} dB:"
        f" {'met' if gap >= -TARGET_HOLE_GAP_DB else 'NOT met'}); {gain_holes:+.2f} dB"
        " over the nearest-normal fill. Pictures: `relight_" + decomposition + "_holes.png` (seed"
        f" {seeds[0]}, `left x4`: the input with the removed depth outlined, nearest normal, inpainted,"
        " ground truth; one display gain).",
        "",
        "Room families (`make_room_scene(..., family=...)`), the same seeds and edits, mean over the add_light"
        " edits: whole image with the scene's own holes, and the blob holes as above.",
        "",
        table(["family", "si-PSNR dB", "gain over input dB", "SSIM", "grad", "blob holes dB", "valid dB",
               "holes - valid dB", "blob holes, nearest normal dB", "noise ratio (max)"], fam_rows),
        "",
    ])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/out")
    ap.add_argument("--pipeline", action="store_true", help="use the real pipeline instead of the oracle (slow)")
    ap.add_argument("--size", default="320x240", help="WxH of the accuracy scenes, pixels")
    ap.add_argument("--seeds", default=",".join(map(str, EVAL_SEEDS)), help="comma-separated synthetic seeds")
    args = ap.parse_args(argv)
    w, h = (int(v) for v in args.size.lower().split("x"))
    seeds = tuple(int(s) for s in args.seeds.split(","))
    text = run(Path(args.out), decomposition="pipeline" if args.pipeline else "oracle", size=(w, h), seeds=seeds)
    sys.stdout.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

