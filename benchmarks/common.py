"""Helpers shared by the benchmarks: timing, Markdown tables, the evaluation data."""

from __future__ import annotations

import os
import time

import numpy as np

#: Synthetic seeds the benchmarks evaluate on. Stage parameters were tuned on seed 0 only.
EVAL_SEEDS = (1, 2, 3)


def timed(fn, *args, repeat: int = 3, **kwargs):
    """(result of the last call, median seconds over ``repeat`` calls)."""
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        times.append(time.perf_counter() - t0)
    return out, float(np.median(times))


def table(header, rows) -> str:
    """A Markdown table; floats get 3 significant decimals."""

    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3f}" if abs(v) < 1000 else f"{v:.0f}"
        return str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def load_average() -> str:
    """The host's 1 / 5 / 15-minute load averages, e.g. ``"2.1/3.0/4.5"`` (``"n/a"`` where unknown).

    Printed with every timing: the machines are shared, so a figure means something only next to it.
    """
    try:
        return "/".join(f"{v:.1f}" for v in os.getloadavg())
    except OSError:  # pragma: no cover
        return "n/a"
