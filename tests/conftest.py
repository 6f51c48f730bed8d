"""Shared fixtures. Tests stay small (<= 160x120) and seeded; 640x480 lives in benchmarks/."""

import os

os.environ.setdefault("PYVISTA_OFF_SCREEN", "true")
