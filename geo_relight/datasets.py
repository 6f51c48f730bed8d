"""Loading an RGB-D frame from files, and the registered real frames in ``../shared``.

:func:`load_rgbd` is the one entry point for "a color image and a depth map in
any common format": it decodes both, resolves the intrinsics, and checks that
the sizes agree. :func:`shared_frames` walks ``../shared/data/rgbd/manifest.json``
(relative to the repository root, or ``$GEO_RELIGHT_SHARED_RGBD``);
:func:`sintel_frames` the MPI Sintel frames with ground-truth albedo and
shading in ``../shared/data/intrinsic/sintel`` (or ``$GEO_RELIGHT_SINTEL``).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .camera import Intrinsics, parse_intrinsics
from .io import read_color, read_depth

__all__ = ["RGBD", "load_rgbd", "SharedFrame", "shared_root", "shared_frames", "SINTEL_INTRINSICS", "SintelFrame",
           "sintel_root", "sintel_frames"]

#: Intrinsics presets whose sensors store depth with another scale than millimetres.
PRESET_DEPTH_SCALE = {"tum-fr1": 5000.0, "tum-fr2": 5000.0, "tum-fr3": 5000.0}
#: manifest.json depth_format names -> :func:`geo_relight.io.read_depth` names.
MANIFEST_FORMATS = {
    "png16": "png16",
    "pgm16_big_endian": "pgm16",
    "nyu_raw_disparity": "nyu-raw",
    "sun_bitshift": "sun-bitshift",
}


class RGBD(NamedTuple):
    """A decoded frame: linear RGB, depth in metres, validity mask, intrinsics."""

    rgb: np.ndarray  # (H, W, 3) float32 linear
    depth: np.ndarray  # (H, W) float32 metres, 0 missing
    mask: np.ndarray  # (H, W) bool
    intrinsics: Intrinsics


def load_rgbd(
    color,
    depth,
    *,
    intrinsics=None,
    depth_scale: float | None = None,
    depth_format: str = "auto",
) -> RGBD:
    """Read a color image and a depth map and pair them with intrinsics.

    Parameters
    ----------
    color, depth : path-like
        Color: 8/16-bit PNG, JPG, PPM... (sRGB). Depth: see
        :func:`geo_relight.io.read_depth`.
    intrinsics : str, (fx, fy, cx, cy), Intrinsics or None
        Preset name, four numbers, or an Open3D intrinsics JSON path; see
        :func:`geo_relight.camera.parse_intrinsics`. A TUM preset implies a
        depth scale of 5000 when ``depth_scale`` is not given.
    depth_scale : float, optional
        Units per metre of 16-bit depth (default 1000).
    """
    if depth_scale is None and isinstance(intrinsics, str):
        depth_scale = PRESET_DEPTH_SCALE.get(intrinsics.lower())
    rgb = read_color(color)
    z, mask = read_depth(depth, depth_scale=depth_scale, depth_format=depth_format)
    if rgb.shape[:2] != z.shape:
        raise ValueError(
            f"color {Path(color).name} is {rgb.shape[1]}x{rgb.shape[0]} but depth {Path(depth).name} is "
            f"{z.shape[1]}x{z.shape[0]}; register/resize them to the same size first"
        )
    intr = parse_intrinsics(intrinsics, z.shape[1], z.shape[0])
    return RGBD(rgb, z, mask, intr)


def shared_root() -> Path:
    """Folder of the shared real frames: ``$GEO_RELIGHT_SHARED_RGBD`` or ``<repo>/../shared/data/rgbd``."""
    env = os.environ.get("GEO_RELIGHT_SHARED_RGBD")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1].parent / "shared" / "data" / "rgbd"


@dataclass(frozen=True)
class SharedFrame:
    """One entry of ``manifest.json``."""

    name: str
    rgb_path: Path
    depth_path: Path
    depth_format: str
    depth_scale: float | None
    intrinsics: tuple[float, float, float, float]
    registered: bool
    synthetic: bool
    dim: str

    def load(self) -> RGBD:
        """Decode the frame with its manifest scale, format and intrinsics."""
        return load_rgbd(
            self.rgb_path,
            self.depth_path,
            intrinsics=self.intrinsics,
            depth_scale=self.depth_scale,
            depth_format=self.depth_format,
        )


def shared_frames(root=None) -> list[SharedFrame]:
    """The registered real RGB-D frames listed in ``manifest.json`` (empty if the folder is absent)."""
    root = Path(root) if root is not None else shared_root()
    manifest = root / "manifest.json"
    if not manifest.is_file():
        return []
    frames = []
    for e in json.loads(manifest.read_text()):
        folder = root / e["name"]
        frames.append(
            SharedFrame(
                name=e["name"],
                rgb_path=folder / e["rgb"],
                depth_path=folder / e["depth"],
                depth_format=MANIFEST_FORMATS[e["depth_format"]],
                depth_scale=None if e.get("depth_scale") is None else float(e["depth_scale"]),
                intrinsics=tuple(float(v) for v in e["intrinsics"]),
                registered=bool(e.get("registered", True)),
                synthetic=bool(e.get("synthetic", False)),
                dim=str(e.get("dim", "")),
            )
        )
    return frames


#: ``fx, fy, cx, cy`` in pixels of the MPI Sintel frames (1024x436; the manifest's close approximation).
SINTEL_INTRINSICS = (1120.0, 1120.0, 511.5, 217.5)


def sintel_root() -> Path:
    """Folder of the MPI Sintel frames: ``$GEO_RELIGHT_SINTEL`` or ``<repo>/../shared/data/intrinsic/sintel``."""
    env = os.environ.get("GEO_RELIGHT_SINTEL")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1].parent / "shared" / "data" / "intrinsic" / "sintel"


@dataclass(frozen=True)
class SintelFrame:
    """One MPI Sintel frame with ground truth (``imageXXXX.png``, ``gt_albedoXXXX.png``, ...)."""

    name: str
    image_path: Path
    albedo_path: Path
    shading_path: Path
    depth_path: Path

    def load(self) -> RGBD:
        """The frame as the tool reads it: sRGB decoded to linear; depth 1e11 (sky) is missing."""
        return load_rgbd(self.image_path, self.depth_path, intrinsics=SINTEL_INTRINSICS, depth_format="npy")

    def truth(self) -> tuple[np.ndarray, np.ndarray]:
        """(albedo (H, W, 3), shading (H, W, 3)) float64: the stored 8-bit values / 255 (what is scored)."""
        import cv2

        out = []
        for p in (self.albedo_path, self.shading_path):
            v = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if v is None:
                raise ValueError(f"cannot decode {p}")
            v = v[..., ::-1] if v.ndim == 3 else np.repeat(v[..., None], 3, axis=2)
            out.append(v.astype(np.float64) / float(np.iinfo(v.dtype).max))
        return out[0], out[1]

    def image8(self) -> np.ndarray:
        """(H, W, 3) float64: the stored 8-bit image / 255 (the "shading constant" estimate)."""
        import cv2

        return cv2.imread(str(self.image_path), cv2.IMREAD_COLOR)[..., ::-1].astype(np.float64) / 255.0


def sintel_frames(root=None) -> list[SintelFrame]:
    """The MPI Sintel frames with ground truth in ``root`` (default :func:`sintel_root`), sorted; [] if absent."""
    root = Path(root) if root is not None else sintel_root()
    frames = []
    for img in sorted(root.glob("image*.png")):
        name = img.stem[len("image"):]
        paths = [root / f"{k}{name}{e}" for k, e in (("gt_albedo", ".png"), ("gt_shading", ".png"), ("depth", ".npy"))]
        if all(p.is_file() for p in paths):
            frames.append(SintelFrame(name, img, *paths))
    return frames
