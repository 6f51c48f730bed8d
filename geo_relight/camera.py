"""Pinhole camera intrinsics: presets, parsing, Open3D JSON.

Camera frame is OpenCV's: x right, y down, z forward; a pixel (u, v) =
(column, row) at depth z back-projects to ``x = (u - cx) z / fx``,
``y = (v - cy) z / fy``.
"""

from __future__ import annotations

import json
import logging
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["Intrinsics", "PRESETS", "parse_intrinsics"]

log = logging.getLogger(__name__)

#: Published intrinsics (fx, fy, cx, cy) at 640x480. ICL-NUIM publishes a
#: negative fy because its renderer's y axis points up; see
#: :meth:`Intrinsics.from_values` for how it is brought into the OpenCV frame.
PRESETS: dict[str, tuple[float, float, float, float]] = {
    "primesense": (525.0, 525.0, 319.5, 239.5),
    "nyu": (518.8579, 519.4696, 325.5824, 253.7362),
    "tum-fr1": (517.3, 516.5, 318.6, 255.3),
    "tum-fr2": (520.9, 521.0, 325.1, 249.7),
    "tum-fr3": (535.4, 539.2, 320.1, 247.6),
    "icl-nuim": (481.20, -480.00, 319.5, 239.5),
    "sun-xtion": (570.3422, 570.3422, 319.5, 239.5),
}
PRESET_SIZE = (640, 480)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels, OpenCV frame (x right, y down, z forward).

    Parameters
    ----------
    fx, fy : float
        Focal lengths in pixels, both > 0.
    cx, cy : float
        Principal point in pixels (column, row).
    width, height : int
        Image size in pixels.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self):
        for name in ("fx", "fy", "cx", "cy"):
            v = getattr(self, name)
            if not np.isfinite(v):
                raise ValueError(f"intrinsics {name} must be finite, got {v}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(
                f"focal lengths must be > 0 in the OpenCV frame, got fx={self.fx}, fy={self.fy}; "
                "use Intrinsics.from_values() to convert a y-up convention (negative fy)"
            )
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    @classmethod
    def from_values(cls, fx, fy, cx, cy, width, height) -> Intrinsics:
        """Build from published values, accepting a negative focal length.

        A negative ``fy`` (ICL-NUIM) or ``fx`` means the publisher's camera
        axis points the other way (y up). Image rows still run downward, so in
        the OpenCV frame the same pixels back-project with ``|fy|``: the cloud
        comes out upright and not mirrored, and normals still face the camera.
        """
        if fx < 0 or fy < 0:
            log.info("negative focal length (fx=%s, fy=%s) taken as a flipped axis: using |f|", fx, fy)
        return cls(abs(float(fx)), abs(float(fy)), float(cx), float(cy), int(width), int(height))

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the conventional name
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return int(self.width), int(self.height)

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera for an image resized to ``width`` x ``height``."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, width, height
        )

    def to_open3d(self):
        """``open3d.camera.PinholeCameraIntrinsic``."""
        import open3d as o3d

        return o3d.camera.PinholeCameraIntrinsic(int(self.width), int(self.height), self.fx, self.fy, self.cx, self.cy)

    def to_dict(self) -> dict:
        """Open3D's PinholeCameraIntrinsic JSON (column-major ``intrinsic_matrix``)."""
        return {
            "width": int(self.width),
            "height": int(self.height),
            "intrinsic_matrix": [float(v) for v in self.K.T.ravel()],
        }

    @classmethod
    def from_dict(cls, d: dict) -> Intrinsics:
        """Read Open3D's PinholeCameraIntrinsic JSON layout."""
        try:
            m = np.asarray(d["intrinsic_matrix"], dtype=np.float64)
            w, h = int(d["width"]), int(d["height"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(
                "intrinsics JSON must have 'width', 'height' and a 9-element column-major "
                f"'intrinsic_matrix' (Open3D PinholeCameraIntrinsic); got keys {sorted(d)}"
            ) from exc
        if m.size != 9:
            raise ValueError(f"intrinsic_matrix must have 9 values, got {m.size}")
        k = m.reshape(3, 3).T
        return cls.from_values(k[0, 0], k[1, 1], k[0, 2], k[1, 2], w, h)

    def save(self, path) -> None:
        """Write Open3D PinholeCameraIntrinsic JSON."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path) -> Intrinsics:
        """Read Open3D PinholeCameraIntrinsic JSON."""
        return cls.from_dict(json.loads(Path(path).read_text()))


def parse_intrinsics(spec, width: int, height: int) -> Intrinsics:
    """Intrinsics from a preset name, ``"fx,fy,cx,cy"``, a JSON file, or nothing.

    Parameters
    ----------
    spec : str, (fx, fy, cx, cy), Intrinsics or None
        A name in :data:`PRESETS` (scaled from 640x480 to the image size), four
        numbers in pixels (a sequence or ``"fx,fy,cx,cy"``), or the path of an Open3D
        PinholeCameraIntrinsic JSON. ``None`` warns and uses ``primesense``
        scaled to the image size.
    width, height : int
        Size of the color/depth images; a JSON whose size differs is an error.
    """
    if isinstance(spec, Intrinsics):
        intr = spec
    elif isinstance(spec, (tuple, list, np.ndarray)):
        if len(spec) != 4:
            raise ValueError(f"intrinsics as numbers must be (fx, fy, cx, cy), got {len(spec)} values")
        intr = Intrinsics.from_values(*(float(v) for v in spec), width, height)
    elif spec is None:
        warnings.warn(
            "no intrinsics given: assuming the 'primesense' preset (525, 525, 319.5, 239.5 at 640x480) "
            f"scaled to {width}x{height}; pass --intrinsics for correct geometry",
            stacklevel=2,
        )
        intr = _preset("primesense", width, height)
    elif spec.lower() in PRESETS:
        intr = _preset(spec.lower(), width, height)
    elif Path(spec).suffix.lower() == ".json" or Path(spec).is_file():
        if not Path(spec).is_file():
            raise ValueError(f"intrinsics file not found: {spec}")
        intr = Intrinsics.load(spec)
    else:
        parts = spec.split(",")
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            vals = []
        if len(vals) != 4:
            raise ValueError(
                f"intrinsics {spec!r} is not a preset ({', '.join(PRESETS)}), "
                "a JSON file, or four numbers 'fx,fy,cx,cy'"
            )
        intr = Intrinsics.from_values(*vals, width, height)
    if intr.size != (width, height):
        raise ValueError(
            f"intrinsics are for {intr.width}x{intr.height} but the images are {width}x{height}"
        )
    return intr


def _preset(name: str, width: int, height: int) -> Intrinsics:
    intr = Intrinsics.from_values(*PRESETS[name], *PRESET_SIZE)
    return intr if (width, height) == PRESET_SIZE else intr.scaled(width, height)
