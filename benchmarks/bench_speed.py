"""Speed and memory (issue 19): the whole ``decompose`` CLI per stage, by size and by content; relight; LIME.

Every figure is a wall-clock time of a separate ``python -m geo_relight`` process on this machine, which other
jobs share (the host load is printed with each table; compare figures within one run only):

* ``decompose`` on synthetic rooms (``synthetic.make_room_scene``) at 320x240, 640x480 (median of the
  evaluation seeds) and 1280x960, on the MPI Sintel frames and on the registered real frames. Per stage:
  seconds (``scene.json`` ``timings_s``; segmentation is part of ``lighting``), seconds per megapixel relative
  to the 640x480 room, and the peak resident memory (RSS sampled every 10 ms from ``/proc`` while the stage
  runs; ``start`` is imports and decoding, ``save`` writing the bundle).
* the 640x480 room on one thread (``GEO_RELIGHT_THREADS=1``) against all cores;
* ``relight`` processes on a saved 640x480 bundle (its ``cache/`` emptied, then filled: a new cap or point
  light, the same light again, gamma and exposure, three ``--edits`` files in one process against three
  processes; the rows of the targets are the median of three processes started from the same ``cache/``)
  and ``enhance --method lime`` at 640x480. A fixed pure-Python loop (:func:`_host_speed`) is timed beside
  the host load: this virtual host's speed varies by tens of percent at a steady load.

Targets (issue 19): decompose <= 10 s median at 640x480; every stage of every frame <= 1.3x the per-pixel
time of the 640x480 room, <= 1.2x at 1280x960; peak RSS <= 1 GB at 640x480, <= 3 GB at 1280x960; one relight
process <= 1.5 s for a new light, <= 1 s with its visibility cached; LIME <= 0.5 s.

Run: ``python -m benchmarks.run_all --only bench_speed --out /tmp/bench_speed`` (about 10 minutes on 2 cores);
``BENCH_SPEED_QUICK=1`` runs the synthetic sizes, one Sintel and one real frame only.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from .common import EVAL_SEEDS, table
from .common import load_average as _load

STAGES = ("start", "geometry", "refine", "intrinsic", "lighting", "save")
_STAGE_LINE = re.compile(r"\]\s+(\w+) (\.\.\.|done)")


def _host_speed() -> float:
    """Seconds of a fixed pure-Python loop (median of 3): the shared host's speed now, next to its load.

    The host is a shared virtual machine whose speed can vary by tens of percent while its load average
    stays steady (docs/notes/speed.md): a table's times compare only where the probes are alike.
    """
    def loop() -> float:
        t = time.perf_counter()
        sum(range(3_000_000))
        return time.perf_counter() - t

    return round(float(np.median([loop() for _ in range(3)])), 3)


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError):
        pass
    return 0.0


def run_cli(args: list[str], env: dict | None = None) -> dict:
    """Run ``python -m geo_relight ARGS``; wall seconds, exit code, peak RSS (MB) overall and per stage.

    Stages are read from the progress lines on stderr (``decompose`` without ``--quiet``); RSS is sampled
    from ``/proc/<pid>/status`` every 10 ms.
    """
    full_env = dict(os.environ)
    full_env.update(env or {})
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "geo_relight", *args], stderr=subprocess.PIPE, text=True,
                            env=full_env)
    stage = ["start"]
    peaks = {s: 0.0 for s in STAGES}
    lines: list[str] = []

    def read():
        for line in proc.stderr:
            lines.append(line)
            m = _STAGE_LINE.search(line)
            if m:
                stage[0] = m.group(1) if m.group(2) == "..." else "save"

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    while proc.poll() is None:
        r = _rss_mb(proc.pid)
        s = stage[0] if stage[0] in peaks else "save"
        peaks[s] = max(peaks[s], r)
        time.sleep(0.01)
    wall = time.perf_counter() - t0
    reader.join(timeout=5)
    return {"wall": wall, "rc": proc.returncode, "peak_mb": max(peaks.values()), "stage_peak_mb": peaks,
            "stderr": "".join(lines)}


def decompose(name: str, color, depth, extra: list[str], out: Path, env=None) -> dict:
    bundle = out / "bundles" / name
    res = run_cli(["decompose", str(color), str(depth), *extra, "--out", str(bundle)], env=env)
    res["name"] = name
    if res["rc"] == 0:
        meta = json.loads((bundle / "scene.json").read_text())
        res["timings"] = meta["timings_s"]
        res["steps"] = meta.get("step_timings_s") or {}
        res["segments_meta"] = meta.get("segments") or {}
        res["size"] = tuple(meta["size"])
        res["bundle"] = bundle
    return res


def _jobs(out: Path, quick: bool):
    from geo_relight import synthetic
    from geo_relight.datasets import SINTEL_INTRINSICS, shared_frames, sintel_frames

    synth = []
    for w, h, seeds in ((320, 240, EVAL_SEEDS[:1]), (640, 480, EVAL_SEEDS), (1280, 960, EVAL_SEEDS[:1])):
        for seed in seeds:
            p = synthetic.save_scene(synthetic.make_room_scene(seed=seed, width=w, height=h),
                                     out / "inputs" / f"room{seed}_{w}x{h}")
            synth.append((f"room seed {seed} {w}x{h}", p["color"], p["depth"], ["--intrinsics", str(p["intrinsics"])]))
    content = []
    fx, fy, cx, cy = SINTEL_INTRINSICS
    for f in sintel_frames()[: 1 if quick else None]:
        content.append((f"sintel {f.name}", f.image_path, f.depth_path,
                        ["--intrinsics", f"{fx},{fy},{cx},{cy}", "--depth-format", "npy"]))
    for f in shared_frames()[: 1 if quick else None]:
        fx, fy, cx, cy = f.intrinsics
        extra = ["--intrinsics", f"{fx},{fy},{cx},{cy}", "--depth-format", f.depth_format]
        if f.depth_scale is not None:
            extra += ["--depth-scale", str(f.depth_scale)]
        content.append((f.name, f.rgb_path, f.depth_path, extra))
    return synth, content


def _per_mpix(res: dict) -> dict:
    w, h = res["size"]
    mp = w * h / 1e6
    return {s: res["timings"].get(s, 0.0) / mp for s in ("geometry", "refine", "intrinsic", "lighting")}


def _relight_rows(bundle: Path, out: Path) -> list[list]:
    """``relight`` processes on a saved bundle: a cold cache, cached denoising / visibility, several --edits."""
    import shutil

    from geo_relight.cache import CACHE_DIR

    edits = {
        "cap": [{"type": "add_light", "direction": [0, -1, 0.3], "radius_deg": 30, "intensity": 6}],
        "cap2": [{"type": "add_light", "direction": [0.5, -1, 0.2], "radius_deg": 25, "intensity": 4}],
        "point": [{"type": "add_point_light", "position": [0.3, -0.8, 2.0], "intensity": 3}],
        "gamma": [{"type": "gamma", "gamma": 0.6}],
        "exposure": [{"type": "exposure", "gain": 1.5}],
    }
    files = {}
    for name, ops in edits.items():
        files[name] = out / "edits" / f"{name}.json"
        files[name].parent.mkdir(parents=True, exist_ok=True)
        files[name].write_text(json.dumps(ops))

    def clear():
        shutil.rmtree(bundle / CACHE_DIR, ignore_errors=True)

    def one(label, names, cache_state, repeat: int = 1):
        """One row: the median of ``repeat`` processes, each started from the same ``cache/`` (restored)."""
        args = ["relight", str(bundle)]
        for n in names:
            args += ["--edits", str(files[n])]
        target = out / "relit" / (f"{names[0]}.png" if len(names) == 1 else "_".join(names) + "/")
        snap = out / "cache_snapshot"
        shutil.rmtree(snap, ignore_errors=True)
        if repeat > 1 and (bundle / CACHE_DIR).is_dir():
            shutil.copytree(bundle / CACHE_DIR, snap)
        walls, peaks, rcs = [], [], []
        for i in range(repeat):
            if i:  # the next process starts from what the first one found
                clear()
                if snap.is_dir():
                    shutil.copytree(snap, bundle / CACHE_DIR)
            res = run_cli([*args, "--out", str(target), "--overwrite"])
            walls.append(res["wall"])
            peaks.append(res["peak_mb"])
            rcs.append(res["rc"])
        shutil.rmtree(snap, ignore_errors=True)
        spread = f"{min(walls):.2f}-{max(walls):.2f}" if repeat > 1 else ""
        return [label, cache_state, round(float(np.median(walls)), 2), spread, round(max(peaks)), max(rcs)]

    rows = []
    clear()
    rows.append(one("new cap light", ["cap"], "empty"))
    rows.append(one("same cap light again", ["cap"], "denoising + visibility", repeat=3))
    rows.append(one("new cap light", ["cap2"], "denoising", repeat=3))
    rows.append(one("new point light", ["point"], "denoising", repeat=3))
    rows.append(one("same point light again", ["point"], "denoising + visibility", repeat=3))
    rows.append(one("gamma", ["gamma"], "denoising"))
    rows.append(one("exposure", ["exposure"], "denoising"))
    clear()
    rows.append(one("gamma", ["gamma"], "empty"))
    three = ["cap2", "gamma", "exposure"]
    clear()
    sep = [one(f"3 processes: {n}", [n], "empty" if i == 0 else "filled by the previous") for i, n in
           enumerate(three)]
    rows += sep
    rows.append(["3 processes, total", "", round(sum(r[2] for r in sep), 2), "", max(r[4] for r in sep),
                 max(r[5] for r in sep)])
    clear()
    rows.append(one("one process, 3 --edits (" + ", ".join(three) + ")", three, "empty"))
    rows.append(one("one process, 3 --edits again", three, "denoising + visibility"))
    clear()
    return rows


def _lime_rows(color: Path, out: Path) -> list[list]:
    rows = []
    for run in range(3):
        res = run_cli(["enhance", str(color), "--method", "lime", "--out", str(out / f"lime_{run}.png"),
                       "--overwrite"])
        rows.append(["enhance --method lime (whole process)", run, round(res["wall"], 2), res["rc"]])
    from geo_relight import baselines, io

    rgb = io.read_color(color)
    times: dict = {"two-grid": [], "exact": []}
    for _ in range(3):  # alternating, so both see the same host load
        for solver in times:
            t0 = time.perf_counter()
            baselines.lime(rgb, solver=solver)
            times[solver].append(time.perf_counter() - t0)
    for solver, label in (("two-grid", "default: two-grid CG"), ("exact", "solver='exact'")):
        rows.append([f"baselines.lime, {label} (in process, median of 3)", "-",
                     round(float(np.median(times[solver])), 3), 0])
    return rows


def _step_row(r: dict) -> list:
    def top(steps):
        items = sorted(((k, v) for k, v in (steps or {}).items() if k != "total"), key=lambda kv: -kv[1])[:3]
        return ", ".join(f"{k} {v:.2f}" for k, v in items)

    seg = r.get("segments_meta", {})
    return [r["name"], top(r["steps"].get("refine")), top(r["steps"].get("intrinsic")), seg.get("time_s", ""),
            seg.get("local_time_s", "")]


def run(out_dir: Path) -> str:
    out = Path(out_dir) / "speed"
    out.mkdir(parents=True, exist_ok=True)
    quick = bool(os.environ.get("BENCH_SPEED_QUICK"))
    load0, speed0 = _load(), _host_speed()
    synth, content = _jobs(out, quick)
    results = [decompose(n, c, d, e, out) for n, c, d, e in synth]
    one = next(r for r in synth if "640x480" in r[0])
    single = decompose(one[0] + ", 1 thread", one[1], one[2], one[3], out, env={"GEO_RELIGHT_THREADS": "1"})
    results += [decompose(n, c, d, e, out) for n, c, d, e in content]
    load1, speed1 = _load(), _host_speed()

    ok = [r for r in results if r["rc"] == 0]
    ref = [r for r in ok if r["size"] == (640, 480) and r["name"].startswith("room")]
    ref_pp = {s: float(np.median([_per_mpix(r)[s] for r in ref])) for s in ("geometry", "refine", "intrinsic",
                                                                              "lighting")} if ref else {}
    rows = []
    for r in results + [single]:
        if r["rc"] != 0:
            rows.append([r["name"], "FAILED", *[""] * 11])
            continue
        pp = _per_mpix(r)
        t = r["timings"]
        ratio = max(pp[s] / ref_pp[s] for s in pp if ref_pp.get(s)) if ref_pp else float("nan")
        worst = max(pp, key=lambda s: pp[s] / ref_pp[s] if ref_pp.get(s) else 0) if ref_pp else ""
        sp = r["stage_peak_mb"]
        rows.append([r["name"], f"{r['size'][0]}x{r['size'][1]}", round(r["wall"], 2),
                     *[round(t.get(s, 0.0), 2) for s in ("geometry", "refine", "intrinsic", "lighting")],
                     f"{ratio:.2f} ({worst})", round(r["peak_mb"]),
                     *[round(sp[s]) for s in ("geometry", "refine", "intrinsic", "lighting")]])
    med640 = float(np.median([r["wall"] for r in ref])) if ref else float("nan")
    lines = [
        "## Speed and memory (issue 19)",
        "",
        f"Host load (1/5/15 min) {load0} before the decompose runs, {load1} after; "
        f"{os.cpu_count()} cores; host speed probe (`_host_speed`: a fixed pure-Python loop) {speed0} s "
        f"before, {speed1} s after. Times are wall-clock seconds of separate processes.",
        "",
        f"**Whole `decompose` CLI at 640x480, median of {len(ref)} rooms: {med640:.2f} s** (target <= 10 s). "
        "Per-pixel ratio: the worst stage's seconds per pixel over the 640x480 rooms' median "
        "(targets: <= 1.3 for any frame, <= 1.2 at 1280x960).",
        "",
        table(["frame", "size", "CLI s", "geometry s", "refine s", "intrinsic s", "lighting s",
               "worst per-pixel ratio", "peak RSS MB", "RSS geometry", "RSS refine", "RSS intrinsic",
               "RSS lighting"], rows),
        "",
    ]
    lines += ["### Where each stage's time goes", "",
              "The three costliest steps of `refine_depth` and of `intrinsic.decompose` (their own timings, "
              "`scene.json` `step_timings_s`; refine's `rtv` is what the stage waited for its structure image, "
              "which runs beside the depth fill; intrinsic's `solve_gray` includes the wait for its set-up, "
              "which runs beside the light fit and the guide), and the lighting stage's segmentation and local "
              "fit (the segmentation runs beside the intrinsic solve).", "",
              table(["frame", "refine: top steps (s)", "intrinsic: top steps (s)", "segmentation s", "local fit s"],
                    [_step_row(r) for r in ok]), ""]
    bundle = ref[0]["bundle"] if ref else None
    if bundle is not None:
        lines += ["### `relight` processes on a saved 640x480 bundle", "",
                  f"Host load {_load()}, speed probe {_host_speed()} s. Whole processes (`geo-relight relight "
                  "BUNDLE --edits ...`), the median of 3 where a range is given, each from the same `cache/`; "
                  "`cache`: what "
                  "the bundle's `cache/` held when the process started (targets: <= 1.5 s for a new light, "
                  "<= 1 s with its visibility cached).", "",
                  table(["edits", "cache", "process s (median)", "runs: min-max s", "peak RSS MB", "exit"],
                        _relight_rows(bundle, out)), ""]
        lines += ["### LIME at 640x480", "", f"Host load {_load()}.", "",
                  table(["what", "run", "s", "exit"], _lime_rows(Path(one[1]), out)), ""]
    (out / "speed.json").write_text(json.dumps([{k: v for k, v in r.items() if k not in ("stderr", "bundle")}
                                                for r in results + [single]], indent=1, default=str))
    return "\n".join(lines)
