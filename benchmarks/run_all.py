"""``make bench``: run every benchmark and write benchmarks/out/REPORT.md.

Each ``benchmarks/bench_<stage>.py`` exposes ``run(out_dir) -> str`` (a
Markdown section; its pictures go into ``out_dir``). Timings are wall-clock on
this machine and are only meaningful when nothing else runs.
"""

from __future__ import annotations

import argparse
import importlib
import os
import platform
import sys
import time
import traceback
from pathlib import Path

BENCHES = [
    "bench_geometry",
    "bench_refine",
    "bench_intrinsic",
    "bench_sintel",
    "bench_relight",
    "bench_relight_pipeline",
    "bench_local",
    "bench_pipeline",
    "bench_batch",
    "bench_viewer",
    "bench_points",
    "bench_speed",
]


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()} cores, {cpu}, Python {platform.python_version()}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="benchmarks/out")
    ap.add_argument("--only", nargs="*", help="bench module names to run (default: all)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sections = [
        "# geo_relight benchmark report",
        "",
        f"Generated {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} on {machine()}.",
        "Produced by `make bench`; every number below comes from this run.",
        "",
    ]
    failed = []
    for name in args.only or BENCHES:
        t0 = time.perf_counter()
        print(f"== {name}", file=sys.stderr, flush=True)
        try:
            mod = importlib.import_module(f"benchmarks.{name}")
            sections.append(mod.run(out))
        except Exception:  # noqa: BLE001 - report the failure and go on with the other benches
            failed.append(name)
            sections.append(f"## {name}\n\nFAILED:\n\n```\n{traceback.format_exc()}```\n")
        print(f"   {name}: {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    (out / "REPORT.md").write_text("\n".join(sections) + "\n")
    print(f"wrote {out / 'REPORT.md'}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
