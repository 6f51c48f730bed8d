"""`geo-relight batch` throughput: frames per minute on this machine for 1 and 2 local workers.

Two datasets, each run through :func:`geo_relight.batch.run_batch` (the CLI's
code path) with one edits file, into a fresh output folder per configuration:

* 8 synthetic rooms at 320x240 (seeds 1-8), written as ordinary files;
* the registered real frames of ``../shared/data/rgbd`` at their own size
  (mostly 640x480), through a CSV manifest with quoted ``fx,fy,cx,cy``.

Configurations: 1 worker whose frame gets both cores' solver threads, 1
worker with 1 solver thread (what the solver's threads alone give), and 2
workers with 1 solver thread each (the default on 2 cores). Frames per minute
count the frames' wall time from the first submit to the last result; the
cluster's start-up is reported apart. The load average before and after each
run is printed, because other processes on the machine change the numbers.
"""

from __future__ import annotations

import csv
import json
import os
import tempfile
import time
import warnings
from pathlib import Path

from geo_relight import synthetic
from geo_relight.batch import run_batch
from geo_relight.datasets import shared_frames

from .common import table

EDITS = [{"type": "add_light", "direction": [0, -1, 0.3], "radius_deg": 30, "intensity": 6}]
#: (label, workers, GEO_RELIGHT_THREADS forced or None for the plan's choice)
CONFIGS = [("1 worker, 2 solver threads", 1, None), ("1 worker, 1 solver thread", 1, 1),
           ("2 workers, 1 solver thread", 2, None)]
N_SYNTHETIC, SIZE = 8, (320, 240)


def _synthetic_manifest(d: Path) -> Path:
    rows = []
    for seed in range(1, N_SYNTHETIC + 1):
        paths = synthetic.save_scene(synthetic.make_room_scene(seed=seed, width=SIZE[0], height=SIZE[1]),
                                     d / f"seed{seed}")
        rows.append({"id": f"seed{seed}", "rgb": paths["color"].relative_to(d), "depth": paths["depth"].relative_to(d),
                     "intrinsics": paths["intrinsics"].relative_to(d), "depth_scale": 1000})
    return _write_csv(d / "manifest.csv", rows)


def _real_manifest(d: Path) -> Path | None:
    frames = [f for f in shared_frames() if f.registered]
    if not frames:
        return None
    rows = [{"id": f.name, "rgb": f.rgb_path.resolve(), "depth": f.depth_path.resolve(),
             "intrinsics": ",".join(f"{v:g}" for v in f.intrinsics), "depth_scale": f.depth_scale or "",
             "depth_format": f.depth_format} for f in frames]
    return _write_csv(d / "real.csv", rows)


def _write_csv(path: Path, rows: list[dict]) -> Path:
    cols = list(dict.fromkeys(k for r in rows for k in r))
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, cols)
        w.writeheader()
        w.writerows(rows)
    return path


def _run(manifest: Path, edits: Path, out: Path, workers: int, threads: int | None) -> dict:
    old = os.environ.get("GEO_RELIGHT_THREADS")
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    marks = []

    def progress(event, info):
        marks.append((event, time.perf_counter()))

    try:
        if threads is not None:  # the LocalCluster's plan keeps a value the user set
            os.environ["GEO_RELIGHT_THREADS"] = str(threads)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = run_batch(manifest, [edits], out, workers=workers, progress=progress, dashboard_address=None)
    finally:
        if old is None:
            os.environ.pop("GEO_RELIGHT_THREADS", None)
        else:
            os.environ["GEO_RELIGHT_THREADS"] = old
    wall = time.perf_counter() - t0
    start = next(t for e, t in marks if e == "start")
    end = max(t for e, t in marks)
    rep = res.report
    ok = rep["counts"]["done"]
    frames_s = end - start
    return {
        "wall": wall, "startup": rep["scheduler"]["start_s"], "frames_s": frames_s, "done": ok,
        "failed": rep["counts"]["failed"], "fpm": 60.0 * ok / frames_s if frames_s > 0 else float("nan"),
        "mean_frame": rep["stages_s"]["total"]["mean"] if ok else float("nan"),
        "cpu_frame": rep["stages_s"]["cpu"]["mean"] if ok else float("nan"),
        "solver": {e.get("solver_threads") for e in rep["succeeded"]},
        "load": (load0, os.getloadavg()[0]), "errors": [f"{e['id']}: {e['error']}" for e in rep["failed"]],
    }


def _section(title: str, manifest: Path, edits: Path, root: Path) -> list[str]:
    rows, results = [], {}
    for i, (label, workers, threads) in enumerate(CONFIGS):
        r = _run(manifest, edits, root / f"{manifest.stem}_{i}", workers, threads)
        results[label] = r
        rows.append([label, f"{r['done']} (+{r['failed']} failed)", round(r["startup"], 1), round(r["frames_s"], 1),
                     round(r["fpm"], 2), round(r["mean_frame"], 2), round(r["cpu_frame"], 2),
                     ",".join(map(str, sorted(r["solver"]))),
                     f"{r['load'][0]:.1f} -> {r['load'][1]:.1f}"])
    base = results[CONFIGS[0][0]]["fpm"]
    two = results[CONFIGS[2][0]]["fpm"]
    out = [f"### {title}", "",
           table(["configuration", "frames", "cluster start s", "frames wall s", "frames/min",
                  "mean s per frame", "CPU s per frame", "solver threads", "load avg (1 min) before -> after"],
                 rows), "",
           f"Speed-up of 2 workers over 1 worker with both solver threads: **{two / base:.2f}x**; over 1 worker "
           f"with 1 solver thread: {two / results[CONFIGS[1][0]]['fpm']:.2f}x.", ""]
    errors = sorted({e for r in results.values() for e in r["errors"]})
    if errors:
        out += ["Failed frames (the same in every configuration):", ""] + [f"- {e}" for e in errors] + [""]
    return out


def run(out_dir: Path) -> str:
    lines = ["## Batch: frames per minute on a LocalCluster (`geo-relight batch`)", "",
             f"Machine: {os.cpu_count()} cores; load average at the start {os.getloadavg()[0]:.1f}. Other "
             "processes share the cores, so compare the configurations of one run, not runs of different days.",
             "One edits file (a light from above) per frame; frames/min = frames done / (last result - first "
             "submit), so the cluster's start-up is excluded (its column). CPU s per frame is the worker "
             "process's CPU time during the frame: the work, whatever else runs on the machine.", ""]
    with tempfile.TemporaryDirectory(prefix="bench_batch_") as tmp:
        root = Path(tmp)
        edits = root / "above.json"
        edits.write_text(json.dumps(EDITS))
        data = root / "data"
        data.mkdir()
        lines += _section(f"{N_SYNTHETIC} synthetic rooms, {SIZE[0]}x{SIZE[1]}", _synthetic_manifest(data), edits, root)
        real = _real_manifest(data)
        if real is not None:
            n = sum(1 for _ in real.open()) - 1
            lines += _section(f"{n} registered real frames (../shared/data/rgbd), own size", real, edits, root)
    return "\n".join(lines)
