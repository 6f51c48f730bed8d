"""Loading an RGB-D frame from files, and the registered real frames in ``../shared``.

:func:`load_rgbd` is the one entry point for "a color image and a depth map in
any common format": it decodes both, resolves the intrinsics, brings depth and
color to one working resolution, and checks that they agree.
:func:`shared_frames` walks ``../shared/data/rgbd/manifest.json`` (relative to
the repository root, or ``$GEO_RELIGHT_SHARED_RGBD``); :func:`sintel_frames`
the MPI Sintel frames with ground-truth albedo and shading in
``../shared/data/intrinsic/sintel`` (or ``$GEO_RELIGHT_SINTEL``).

Depth at another resolution than color
--------------------------------------
Phones and many sensors give a low-resolution depth beside a high-resolution
color image (a 256x192 LiDAR depth beside 1920x1440 color; 640x576 beside
1280x720). :func:`resample_depth` maps every color pixel to the depth image
through the two cameras' intrinsics (same optical centre and orientation
assumed: the depth is already registered to the color camera, only sampled
differently) and samples it:

``nearest``  the nearest depth sample (no new depth values; blocky edges);
``guided``   bilinear within a surface; where a pixel's four depth samples
             span a discontinuity (a relative step above 5 %, as the depth
             mesh cuts), only the side (near or far samples) whose colour,
             seen at the samples' centres, matches the pixel's colour is
             interpolated. Edges thus follow the color image, and no "flying
             pixel" lies between two surfaces (joint upsampling in the spirit
             of Kopf et al. 2007; a joint bilateral filter of the samples was
             tried first and copied the floor's checker texture into the depth:
             median error 1.2 % against 0.2 % for nearest at 4x).

``none`` instead brings the color down to the depth's resolution. Without
depth intrinsics the aspect ratios must agree (within 1 %); with them
(``depth_intrinsics``) any field of view inside the color's works.

References
----------
Kopf, J., Cohen, M. F., Lischinski, D., Uyttendaele, M., 2007. Joint bilateral
upsampling. ACM TOG (SIGGRAPH).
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

__all__ = [
    "RGBD",
    "DEPTH_UPSAMPLE",
    "load_rgbd",
    "resample_depth",
    "working_size",
    "SharedFrame",
    "shared_root",
    "shared_frames",
    "SINTEL_INTRINSICS",
    "SintelFrame",
    "sintel_root",
    "sintel_frames",
]

#: Ways to bring depth to the color's resolution (:func:`resample_depth`); ``none`` does the reverse.
DEPTH_UPSAMPLE = ("guided", "nearest", "none")
#: Largest relative difference of the two aspect ratios accepted without depth intrinsics.
_ASPECT_TOL = 0.01
#: A depth neighbourhood spanning more than this relative step is a discontinuity (as in the depth mesh).
_JUMP = 0.05
#: Guided upsampling: cost, in summed sRGB colour difference, of a side whose samples carry no bilinear weight.
_SIDE_DISTANCE = 0.3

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
    depth_upsample: str = "guided",
    depth_intrinsics=None,
    max_width: int | None = None,
    exif_orientation: str = "refuse",
) -> RGBD:
    """Read a color image and a depth map and pair them with intrinsics, at one working resolution.

    Parameters
    ----------
    color, depth : path-like
        Color: 8/16-bit PNG, JPG, PPM... (sRGB). Depth: see
        :func:`geo_relight.io.read_depth`.
    intrinsics : str, (fx, fy, cx, cy), Intrinsics or None
        Of the color camera: a preset name, four numbers, or an Open3D
        intrinsics JSON path; see :func:`geo_relight.camera.parse_intrinsics`.
        A JSON may also be for the depth's size when the sizes differ (it is
        scaled to the color's). A TUM preset implies a depth scale of 5000
        when ``depth_scale`` is not given.
    depth_scale : float, optional
        Units per metre of 16-bit depth (default 1000).
    depth_format : str
        See :func:`geo_relight.io.read_depth`.
    depth_upsample : {"guided", "nearest", "none"}
        When the depth's size differs from the color's (module docstring).
    depth_intrinsics : same forms as ``intrinsics``, optional
        Of the depth image, when its field of view differs from the color's.
    max_width : int, optional
        Work at most this wide: color area-averaged, depth resampled to the
        same size, intrinsics scaled (a 1920x1440 frame costs 9x a 640x480 one).
    exif_orientation : {"refuse", "apply", "ignore"}
        See :func:`geo_relight.io.read_color`.

    Returns
    -------
    RGBD
        At the working resolution: the color's (or the depth's with
        ``depth_upsample="none"``), reduced to ``max_width``.
    """
    from .geometry import valid_depth
    from .scene import MIN_VALID_FRACTION

    if depth_upsample not in DEPTH_UPSAMPLE:
        raise ValueError(f"depth_upsample must be one of {DEPTH_UPSAMPLE}, got {depth_upsample!r}")
    if max_width is not None and not (int(max_width) == max_width and max_width >= 16):
        raise ValueError(f"max_width must be an integer >= 16 pixels, got {max_width!r}")
    if depth_scale is None and isinstance(intrinsics, str):
        depth_scale = PRESET_DEPTH_SCALE.get(intrinsics.lower())
    rgb = read_color(color, exif_orientation=exif_orientation)
    z, mask = read_depth(depth, depth_scale=depth_scale, depth_format=depth_format)
    frac = float(mask.mean())
    if frac < MIN_VALID_FRACTION:
        raise ValueError(
            f"depth {Path(depth).name}: only {100 * frac:.2g} % of its pixels are valid (need >= "
            f"{100 * MIN_VALID_FRACTION:g} %); check --depth-scale and --depth-format"
        )
    (hc, wc), (hd, wd) = rgb.shape[:2], z.shape
    if (hc, wc) == (hd, wd) and depth_intrinsics is None:
        intr = parse_intrinsics(intrinsics, wc, hc)
    else:
        intr = _color_intrinsics(intrinsics, (wc, hc), (wd, hd))
        if depth_intrinsics is not None:
            intr_d = parse_intrinsics(depth_intrinsics, wd, hd)
        else:
            ac, ad = wc / hc, wd / hd
            if abs(ac - ad) > _ASPECT_TOL * ac:
                raise ValueError(
                    f"color {Path(color).name} is {wc}x{hc} (aspect {ac:.3f}) but depth {Path(depth).name} is "
                    f"{wd}x{hd} (aspect {ad:.3f}): crop one to the other's field of view, or give the depth "
                    "camera's intrinsics (--depth-intrinsics)"
                )
            intr_d = intr.scaled(wd, hd)
        if depth_upsample == "none":  # work at the depth's resolution: the color comes down to it
            rgb = _resample_color(rgb, intr, intr_d)
            intr = intr_d
        else:
            z = resample_depth(z, mask, intr_d, intr, method=depth_upsample, guide=rgb)
            mask = valid_depth(z)
    w_work, h_work = working_size(intr.width, intr.height, max_width)
    if (w_work, h_work) != (intr.width, intr.height):
        import cv2

        small = intr.scaled(w_work, h_work)
        z = resample_depth(z, mask, intr, small, method="nearest")
        rgb = cv2.resize(rgb, (w_work, h_work), interpolation=cv2.INTER_AREA)
        intr, mask = small, valid_depth(z)
    return RGBD(rgb, np.where(mask, z, 0).astype(np.float32), mask, intr)


def working_size(width: int, height: int, max_width: int | None) -> tuple[int, int]:
    """(w, h) at most ``max_width`` wide with the aspect ratio kept (rounded), or unchanged."""
    if max_width is None or width <= max_width:
        return int(width), int(height)
    return int(max_width), max(1, int(round(height * max_width / width)))


def _color_intrinsics(spec, color_size, depth_size) -> Intrinsics:
    """The color camera's intrinsics; a JSON written for the depth's size is scaled to the color's."""
    try:
        return parse_intrinsics(spec, *color_size)
    except ValueError:
        if not (isinstance(spec, (str, os.PathLike)) and Path(spec).is_file()):
            raise
    return parse_intrinsics(spec, *depth_size).scaled(*color_size)  # raises again if it fits neither


def _pixel_map(src: Intrinsics, dst: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """For every pixel of ``dst``, the (x, y) position in ``src`` that sees the same ray (float32 maps)."""
    u = (np.arange(dst.width, dtype=np.float64) - dst.cx) / dst.fx * src.fx + src.cx
    v = (np.arange(dst.height, dtype=np.float64) - dst.cy) / dst.fy * src.fy + src.cy
    mx = np.broadcast_to(u[None, :], (dst.height, dst.width)).astype(np.float32)
    my = np.broadcast_to(v[:, None], (dst.height, dst.width)).astype(np.float32)
    return mx, my


def _resample_color(rgb: np.ndarray, src: Intrinsics, dst: Intrinsics) -> np.ndarray:
    """Color seen through ``dst`` (area-averaged first when ``dst`` is coarser)."""
    import cv2

    f = src.fx / dst.fx
    img = rgb
    if f > 1.5:  # pre-filter so that sampling does not alias
        k = int(round(f)) | 1
        img = cv2.blur(rgb, (k, k))
    mx, my = _pixel_map(src, dst)
    return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float32)


def resample_depth(depth: np.ndarray, mask: np.ndarray, src: Intrinsics, dst: Intrinsics, *,
                   method: str = "guided", guide: np.ndarray | None = None) -> np.ndarray:
    """Depth of camera ``src`` sampled at the pixels of camera ``dst`` (same centre and orientation).

    Parameters
    ----------
    depth : (h, w) float32
        Metres, 0 where missing.
    mask : (h, w) bool
    src, dst : Intrinsics
        Of ``depth``, and of the output (e.g. the color camera).
    method : {"guided", "nearest"}
        See the module docstring.
    guide : (H, W, 3) float, optional
        Linear color at ``dst``'s resolution; required for ``guided``.

    Returns
    -------
    depth : (H, W) float32
        Metres, 0 where no depth sample is near (outside the depth's field
        of view, or in its holes).
    """
    import cv2

    if method not in ("guided", "nearest"):
        raise ValueError(f"method must be 'guided' or 'nearest', got {method!r}")
    z = np.where(mask, depth, 0).astype(np.float32)
    mx, my = _pixel_map(src, dst)
    if method == "nearest":
        return cv2.remap(z, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if guide is None or np.shape(guide)[:2] != mx.shape:
        raise ValueError(f"guided depth upsampling needs the color at {mx.shape[::-1]} as guide")
    from .io import linear_to_srgb

    h, w = z.shape
    g = linear_to_srgb(np.asarray(guide, np.float32))
    # each output pixel's four surrounding depth samples (corners of its bilinear cell) and their weights
    x0, y0 = np.floor(mx).astype(np.int64), np.floor(my).astype(np.int64)
    fx, fy = (mx - x0).astype(np.float32), (my - y0).astype(np.float32)
    inside = (mx >= -0.5) & (mx <= w - 0.5) & (my >= -0.5) & (my <= h - 0.5)
    zs, ws, cs = [], [], []
    # the color seen at each depth sample's centre: the guide resampled at the depth grid, then looked up
    gx, gy = _pixel_map(dst, src)
    g_at = cv2.remap(g, gx, gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    for dy, dx, wgt in ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)), (1, 0, (1 - fx) * fy), (1, 1, fx * fy)):
        yi, xi = np.clip(y0 + dy, 0, h - 1), np.clip(x0 + dx, 0, w - 1)
        zi = z[yi, xi]
        zs.append(zi)
        ws.append(np.where(zi > 0, wgt, 0).astype(np.float32))
        cs.append(np.abs(g_at[yi, xi] - g).sum(axis=-1))
    zs, ws, cs = np.stack(zs), np.stack(ws), np.stack(cs)  # (4, H, W)
    big = np.where(ws > 0, zs, np.inf)
    lo, hi = big.min(axis=0), np.where(ws > 0, zs, 0).max(axis=0)
    # a cell spanning a discontinuity: keep only the side (near or far samples) whose colour matches the pixel
    edge = np.isfinite(lo) & (hi - lo > _JUMP * lo)
    near_side = zs <= 0.5 * (lo + hi)
    def side_cost(sel):  # noqa: E306 - colour distance of one side's samples, plus how far they are
        on = sel & (ws > 0)
        wsum = np.sum(np.where(on, ws, 0), axis=0)
        col = np.sum(np.where(on, ws * cs, 0), axis=0) / np.maximum(wsum, 1e-12)
        return np.where(wsum > 0, col + _SIDE_DISTANCE * (1.0 - wsum), np.inf)
    pick_near = side_cost(near_side) <= side_cost(~near_side)
    keep = np.where(edge[None], np.where(pick_near[None], near_side, ~near_side), True)
    ws = np.where(keep, ws, 0)
    tot = ws.sum(axis=0)
    out = np.where(tot > 0, (ws * zs).sum(axis=0) / np.maximum(tot, 1e-12), 0)
    # no sample near (a hole of the depth, or outside its field of view): missing, never invented
    nearest = cv2.remap(z, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return np.where(inside & (nearest > 0), out, 0).astype(np.float32)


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
