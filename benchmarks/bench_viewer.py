"""The relighting viewer (issue 15): time of one edit re-rendering both panes at 640x480.

``python -m benchmarks.bench_viewer [--size 640x480] [--repeat 7]`` prints the
Markdown section; ``run(out_dir)`` is what ``benchmarks/run_all.py`` calls.

A synthetic room (seed 1) goes through the whole pipeline; the viewer is
built off-screen (EGL; Mesa's llvmpipe, a software renderer, on a machine
without GPU) with the default 1280x720 window (3-D pane 640x720, 2-D image
640x480). Each timed edit is one callback as a widget calls it, from the
widget value to the rendered window: relighting with the scene's
Relighter, encoding, the in-place updates of the point colours and the two
textures, and one render of the window. The parts are timed separately
too: ``Frames.render`` (relight, sRGB encoding, environment cross) and a
bare window render (drawing only, nothing changed).

Target (issue 15): < 100 ms per edit at 640x480.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

try:  # run_all imports us as a package module
    from .common import load_average, table
except ImportError:  # pragma: no cover
    from benchmarks.common import load_average, table

TARGET_MS = 100.0
LIGHT = {"type": "add_light", "direction": [0.0, -1.0, 0.3], "radius_deg": 30.0, "intensity": 6.0}


def _median_ms(values) -> float:
    return float(np.median(values) * 1000.0)


def _timed(fn, *args) -> tuple[float, float]:
    """(wall, CPU of this process's threads) seconds of one call."""
    c0, t0 = time.process_time(), time.perf_counter()
    fn(*args)
    return time.perf_counter() - t0, time.process_time() - c0


def _row(name, samples) -> tuple[str, float, float]:
    wall, cpu = zip(*samples, strict=True)
    return name, _median_ms(wall), _median_ms(cpu)


def _edits_timings(v, repeat: int, offset_deg: float = 0.0) -> list[tuple[str, float, float]]:
    """Median wall and CPU time (ms) of each kind of edit, as its widget triggers it."""
    rows = [
        # intensity slider: the same light geometry, its shadows cached
        _row("intensity slider (cast shadows, cached)",
             [_timed(v.on_intensity, 4.0 + 0.5 * k) for k in range(repeat)]),
        _row("exposure slider", [_timed(v.on_exposure, 1.0 + 0.1 * (k + 1)) for k in range(repeat)]),
        _row("colour preset", [_timed(v.on_color_preset, ["warm", "cool"][k % 2]) for k in range(repeat)]),
    ]
    drag = []
    for k in range(repeat):  # direction widget dragged: previews without cast shadows
        a = np.radians(10.0 * (k + 1) + offset_deg)  # directions no earlier run has ray cast
        drag.append(_timed(v.on_direction_widget, v._pivot + np.array([np.sin(a), -np.cos(a), 0.3])))
    rows.append(_row("direction widget drag (preview, no cast shadows)", drag))
    rows.append(_row("end of the drag: a new light geometry, ray cast once", [_timed(v.end_drag)]))
    return rows


def _parts(v, repeat: int) -> list[tuple[str, float, float]]:
    edits = v.state.edits
    return [_row("Frames.render: relight + sRGB + environment",
                 [_timed(v.frames.render, edits) for _ in range(repeat)]),
            _row("window render only (drawing, nothing changed)",
                 [_timed(v.plotter.render_window.Render) for _ in range(repeat)])]


def bench(size=(640, 480), repeat: int = 7, seed: int = 1, out_dir: Path | None = None) -> dict:
    from geo_relight import synthetic
    from geo_relight.scene import run_pipeline
    from viewers.relight_view import RelightViewer

    w, h = size
    syn = synthetic.make_room_scene(seed, w, h)
    t0 = time.perf_counter()
    scene = run_pipeline(syn.rgb, syn.depth, syn.mask, syn.intrinsics)
    t_pipe = time.perf_counter() - t0
    result = {"size": size, "pipeline_s": t_pipe, "n_valid": int(np.count_nonzero(scene.mask)), "runs": []}
    for run_index, stride in enumerate((None, 1)):
        load0 = load_average()
        t0 = time.perf_counter()
        v = RelightViewer(scene, edits=[LIGHT], off_screen=True, stride=stride)
        t_build = time.perf_counter() - t0
        v.update()  # warm: every cache of this light filled
        rows = _edits_timings(v, repeat, offset_deg=3.0 * run_index) + _parts(v, repeat)
        if out_dir is not None and stride is None:
            v.screenshot(out_dir / "viewer_screenshot.png", overwrite=True)
        result["runs"].append({"stride": v.frames.stride, "points": len(v.frames.geometry().points),
                               "build_s": t_build, "rows": rows, "load_before": load0, "load_after": load_average()})
        v.close()
    return result


def report(res: dict) -> str:
    w, h = res["size"]
    lines = [
        "## Viewer (issue 15)",
        "",
        f"Synthetic room seed 1 at {w}x{h} ({res['n_valid']} valid pixels; pipeline {res['pipeline_s']:.1f} s), "
        "`viewers.relight_view.RelightViewer` off-screen, 1280x720 window, EGL with Mesa llvmpipe "
        "(software rendering on 2 CPU cores). Each figure is the median wall time of one callback, "
        f"from the widget's value to the rendered window; target < {TARGET_MS:.0f} ms per edit.",
        "",
    ]
    for run in res["runs"]:
        lines += [
            f"**stride {run['stride']}** ({run['points']} points drawn; viewer built in {run['build_s']:.1f} s, "
            "including the first render (the first viewer also computes the denoised reflectance and the "
            "light's shadows, which the second reuses); "
            f"load average before {run['load_before']}, after {run['load_after']}):",
            "",
            table(["edit", "wall ms", "CPU ms (all threads)", f"wall < {TARGET_MS:.0f} ms"],
                  [(name, ms, cpu, ("✔" if ms < TARGET_MS else "✘") if "ray cast" not in name and "only" not in name
                    and "Frames" not in name else "") for name, ms, cpu in run["rows"]]),
            "",
        ]
    lines.append("The machine is shared: the load averages above are those of the whole host "
                 "(2 cores), and the wall times scale with them. The CPU column is the work of this "
                 "process per edit (its llvmpipe threads included): on an idle machine the wall time would "
                 "be about that or less (less where llvmpipe's threads run in parallel).")
    return "\n".join(lines) + "\n"


def run(out_dir) -> str:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return report(bench(out_dir=out))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--out", default=None, help="folder for the screenshot")
    args = ap.parse_args(argv)
    w, h = (int(v) for v in args.size.split("x"))
    out = None if args.out is None else Path(args.out)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    print(report(bench((w, h), args.repeat, out_dir=out)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
