"""Relighting accuracy with the real pipeline (refinement + intrinsic decomposition), not the oracle."""

from __future__ import annotations

from pathlib import Path

from . import bench_relight


def run(out_dir: Path) -> str:
    return bench_relight.run(out_dir, decomposition="pipeline").replace(
        "## Relighting (issue 5)", "## Relighting with the real pipeline (issue 5)", 1
    )
