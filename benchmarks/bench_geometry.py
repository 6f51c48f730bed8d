"""Geometry stage speed on 640x480: back-projection, Open3D normals, depth mesh (target < 2 s)."""

from __future__ import annotations

import warnings
from pathlib import Path

from geo_relight import geometry
from geo_relight.datasets import shared_frames

from .common import table, timed

TARGET_S = 2.0


def run(out_dir: Path) -> str:
    rows = []
    for frame in shared_frames():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rgbd = frame.load()
        _, t_geo = timed(geometry.run, rgbd.depth, rgbd.mask, rgbd.intrinsics)
        _, t_mesh = timed(geometry.depth_to_mesh, rgbd.depth, rgbd.mask, rgbd.intrinsics, repeat=1)
        h, w = rgbd.depth.shape
        rows.append([frame.name, f"{w}x{h}", int(rgbd.mask.sum()), t_geo, t_mesh, "yes" if t_geo < TARGET_S else "NO"])
    worst = max(r[3] for r in rows) if rows else float("nan")
    return "\n".join(
        [
            "## Geometry stage (issue 2)",
            "",
            "Back-projection + Open3D hybrid KNN/radius normals (radius 0.05 m, 30 neighbours), median of 3 runs;"
            " depth mesh once. Target: geometry stage under 2 s at 640x480.",
            "",
            table(["frame", "size", "valid px", "geometry s", "mesh s", f"< {TARGET_S} s"], rows),
            "",
            f"Slowest geometry stage: {worst:.2f} s.",
            "",
        ]
    )
