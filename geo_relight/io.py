"""Image and depth I/O: sRGB <-> linear, the depth encodings users have, writers.

Everything in memory follows the project's conventions: color is float32
linear RGB (never BGR) in [0, 1]; depth is float32 metres along z with 0 where
missing, plus a boolean validity mask.

Depth encodings (``depth_format``)
----------------------------------
``png16``        16-bit PNG, ``metres = value / depth_scale`` (default 1000).
``pgm16``        16-bit PGM (big-endian, as the format defines), ``/ depth_scale``.
``nyu-raw``      NYU v2 raw Kinect disparity in a little-endian PGM:
                 ``metres = 351.3 / (1092.5 - raw)``, ``raw = 2047`` invalid.
``sun-bitshift`` SUN RGB-D: ``((v >> 3) | (v << 13))`` as uint16, then ``/ depth_scale``.
``npy``, ``exr``, ``tiff``  float32 metres.
``auto``         from the extension; a PGM whose little-endian values all lie in
                 the Kinect disparity range [0, 2047] is read as ``nyu-raw``.

Missing depth: 0, negative, NaN, inf, and values of at least
:data:`NO_SURFACE_M` metres (renderers such as MPI Sintel's store 1e11
for the sky: "no surface") all become 0 with ``mask`` False.
"""

from __future__ import annotations

import logging
import warnings
from pathlib import Path

import numpy as np

__all__ = [
    "DEPTH_FORMATS",
    "srgb_to_linear",
    "linear_to_srgb",
    "read_color",
    "exif_orientation_of",
    "read_depth",
    "read_pgm",
    "read_exr",
    "write_png8",
    "write_png16",
    "write_exr",
    "write_npy",
    "write_ply",
    "read_image_float",
    "write_image",
]

log = logging.getLogger(__name__)

DEPTH_FORMATS = ("auto", "png16", "pgm16", "nyu-raw", "sun-bitshift", "npy", "exr", "tiff")
COLOR_EXTS = (".png", ".jpg", ".jpeg", ".ppm", ".pnm", ".bmp", ".tif", ".tiff")
#: A room's median depth outside this range (metres) means the scale is likely wrong.
PLAUSIBLE_MEDIAN_M = (0.1, 20.0)
#: Depth at or beyond this (metres) means "no surface" (sky, far background: renderers store 1e10 and more).
NO_SURFACE_M = 1e5


def _cv2():
    import cv2

    # OpenCV logs decoder complaints ("IHDR chunk shall be first") to stderr besides returning None; the
    # reader raises its own one-line error instead
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    return cv2


# --- sRGB transfer (IEC 61966-2-1) -------------------------------------------------------------


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """Decode sRGB-encoded values to linear float32 (IEC 61966-2-1); not clipped, so values above 1 extend the curve."""
    x = np.asarray(x, dtype=np.float32)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Encode linear values to sRGB in [0, 1] (clipped first)."""
    x = np.clip(np.asarray(x, dtype=np.float32), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


# --- readers ------------------------------------------------------------------------------------


def _check_file(path, what: str) -> Path:
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{what} file not found: {p}")
    return p


#: EXIF orientation tag values -> (cv2.rotate code or None, flip code or None) that display the image upright.
_EXIF_OPS = {2: (None, 1), 3: ("ROTATE_180", None), 4: (None, 0), 5: ("ROTATE_90_CLOCKWISE", 1),
             6: ("ROTATE_90_CLOCKWISE", None), 7: ("ROTATE_90_COUNTERCLOCKWISE", 1),
             8: ("ROTATE_90_COUNTERCLOCKWISE", None)}
EXIF_ORIENTATION = ("refuse", "apply", "ignore")


def exif_orientation_of(path) -> int:
    """The EXIF orientation tag of an image file (1 = as stored; 1 when there is none)."""
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - Pillow comes with pyvista
        return 1
    try:
        with Image.open(path) as im:
            return int(im.getexif().get(0x0112, 1) or 1)
    except Exception:  # noqa: BLE001 - not an image Pillow reads: no orientation to honour
        return 1


def read_color(path, *, exif_orientation: str = "refuse") -> np.ndarray:
    """Read an 8- or 16-bit color image (PNG/JPG/PPM/...) as linear RGB.

    Parameters
    ----------
    path : path-like
    exif_orientation : {"refuse", "apply", "ignore"}
        What to do with a JPEG/TIFF whose EXIF orientation is not "as
        stored": its pixels are stored rotated and a depth map carries no such
        tag, so the two would not line up. ``refuse`` (default) raises a
        ValueError saying so; ``apply`` rotates/flips the pixels upright
        (when the depth was saved upright too); ``ignore`` keeps them as
        stored (when the depth is in the sensor's orientation, as phones
        store it).

    Returns
    -------
    rgb : (H, W, 3) float32
        Linear RGB in [0, 1], decoded from sRGB. Gray images are replicated to
        three channels; an alpha channel is dropped.
    """
    cv2 = _cv2()
    if exif_orientation not in EXIF_ORIENTATION:
        raise ValueError(f"exif_orientation must be one of {EXIF_ORIENTATION}, got {exif_orientation!r}")
    p = _check_file(path, "color")
    if p.stat().st_size == 0:
        raise ValueError(f"color image {p} is an empty file")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"cannot decode color image {p} (expected PNG, JPG, PPM, BMP or TIFF)")
    if img.dtype == np.uint8:
        scale = 255.0
    elif img.dtype == np.uint16:
        scale = 65535.0
    else:
        raise ValueError(f"color image {p} has dtype {img.dtype}; expected 8- or 16-bit")
    if img.ndim == 2 or img.shape[2] == 1:
        img = np.repeat(img.reshape(img.shape[0], img.shape[1], 1), 3, axis=2)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    tag = exif_orientation_of(p) if exif_orientation != "ignore" else 1
    if tag in _EXIF_OPS:
        if exif_orientation == "refuse":
            raise ValueError(
                f"color image {p.name} has EXIF orientation {tag} (its pixels are stored rotated or mirrored) "
                "and a depth map has none, so they may not line up: pass --exif-orientation apply (the depth "
                "was saved upright) or ignore (the depth is in the sensor's orientation)"
            )
        rot, flip = _EXIF_OPS[tag]
        if rot is not None:
            img = cv2.rotate(img, getattr(cv2, rot))
        if flip is not None:
            img = cv2.flip(img, flip)
        img = np.ascontiguousarray(img)
    return srgb_to_linear(img.astype(np.float32) / scale)


def read_pgm(path, *, byteorder: str = ">") -> np.ndarray:
    """Read a binary (P5) PGM with explicit byte order for 16-bit data.

    Written by hand because OpenCV always reads 16-bit PGM as big-endian
    (the format's rule) and NYU's raw Kinect dumps are little-endian.
    """
    p = _check_file(path, "depth")
    data = p.read_bytes()
    tokens, pos = [], 0
    while len(tokens) < 4:
        while pos < len(data) and data[pos : pos + 1].isspace():
            pos += 1
        if data[pos : pos + 1] == b"#":
            pos = data.index(b"\n", pos) + 1
            continue
        start = pos
        while pos < len(data) and not data[pos : pos + 1].isspace():
            pos += 1
        tokens.append(data[start:pos])
    pos += 1  # the single whitespace after maxval
    if tokens[0] != b"P5":
        raise ValueError(f"{p} is not a binary PGM (magic {tokens[0]!r}, expected b'P5')")
    w, h, maxval = (int(t) for t in tokens[1:])
    dtype = np.dtype(byteorder + "u2") if maxval > 255 else np.dtype("u1")
    n = w * h * dtype.itemsize
    if len(data) - pos < n:
        raise ValueError(f"{p} is truncated: expected {n} bytes of pixels, got {len(data) - pos}")
    return np.frombuffer(data, dtype=dtype, count=w * h, offset=pos).reshape(h, w).astype(np.uint16)


def read_exr(path) -> np.ndarray:
    """Read an OpenEXR image as float32 ((H, W) or (H, W, C), RGB order)."""
    import OpenEXR

    p = _check_file(path, "EXR")
    with OpenEXR.File(str(p)) as f:
        ch = f.channels()
        for key in ("RGB", "RGBA", "Y", "Z", "R"):
            if key in ch:
                arr = np.asarray(ch[key].pixels, dtype=np.float32)
                return arr[..., :3] if key == "RGBA" else arr
        if len(ch) == 1:
            return np.asarray(next(iter(ch.values())).pixels, dtype=np.float32)
    raise ValueError(f"{p}: no RGB, Y or Z channel among {sorted(ch)}")


def read_image_float(path) -> np.ndarray:
    """Read an image as float32: EXR linear as stored; 8/16-bit files as sRGB-decoded linear."""
    p = Path(path)
    if p.suffix.lower() == ".exr":
        return read_exr(p)
    if p.suffix.lower() == ".npy":
        return np.load(p).astype(np.float32)
    return read_color(p)


def read_depth(
    path, *, depth_scale: float | None = None, depth_format: str = "auto"
) -> tuple[np.ndarray, np.ndarray]:
    """Read a depth map in any supported encoding as metres plus a validity mask.

    Parameters
    ----------
    path : path-like
    depth_scale : float, optional
        Integer units per metre for 16-bit encodings (default 1000, i.e.
        millimetres; TUM uses 5000). Ignored for float and disparity formats.
        An 8-bit PNG is read only when it is given: such files are almost
        always visualisations, not measurements.
    depth_format : str
        One of :data:`DEPTH_FORMATS` (see the module docstring).

    Returns
    -------
    depth : (H, W) float32
        Metres along z; 0 where missing.
    mask : (H, W) bool
        True where the depth is valid: finite, > 0 and below
        :data:`NO_SURFACE_M` (NaN, inf, 0 and values of 1e10 and more mean
        "no surface", e.g. sky in a rendered frame).
    """
    cv2 = _cv2()
    p = _check_file(path, "depth")
    if p.stat().st_size == 0:
        raise ValueError(f"depth map {p} is an empty file")
    fmt = depth_format.lower().replace("_", "-")
    if fmt not in DEPTH_FORMATS:
        raise ValueError(f"depth_format must be one of {DEPTH_FORMATS}, got {depth_format!r}")
    if depth_scale is not None and not (np.isfinite(depth_scale) and depth_scale > 0):
        raise ValueError(f"depth_scale must be a positive number of units per metre, got {depth_scale}")
    ext = p.suffix.lower()
    if fmt == "auto":
        fmt = {".npy": "npy", ".exr": "exr", ".tif": "tiff", ".tiff": "tiff", ".pgm": "pgm16"}.get(ext, "png16")
        if fmt == "pgm16":
            le = read_pgm(p, byteorder="<")
            if le.max() <= 2047 and read_pgm(p, byteorder=">").max() > 2047:
                log.info("%s: little-endian values within [0, 2047]: reading as NYU raw disparity", p)
                fmt = "nyu-raw"
    scale = 1000.0 if depth_scale is None else float(depth_scale)
    if fmt == "npy":
        z = np.load(p).astype(np.float32)
    elif fmt == "exr":
        z = read_exr(p)
    elif fmt == "tiff":
        z = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if z is None:
            raise ValueError(f"cannot decode TIFF depth {p}")
        z = z.astype(np.float32)
    elif fmt == "nyu-raw":
        raw = read_pgm(p, byteorder="<").astype(np.float32)
        with np.errstate(divide="ignore"):
            z = 351.3 / (1092.5 - raw)
        z[(raw >= 2047) | (z <= 0)] = 0.0
    elif fmt == "pgm16":
        z = read_pgm(p, byteorder=">").astype(np.float32) / scale
    else:  # png16 and sun-bitshift
        v = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if v is None:
            raise ValueError(f"cannot decode depth image {p}")
        if v.dtype == np.uint8 and depth_scale is None:
            raise ValueError(
                f"{p}: 8-bit depth is almost always a visualisation, not a measurement; "
                "give --depth-scale (units per metre) to read it anyway"
            )
        if v.dtype not in (np.uint16, np.uint8):
            raise ValueError(f"{p}: a {fmt} depth must be 16-bit, got {v.dtype} with shape {v.shape}")
        if v.ndim != 2:
            raise ValueError(f"{p}: depth must have one channel, got shape {v.shape}")
        if v.dtype == np.uint8 and fmt == "sun-bitshift":
            raise ValueError(f"{p}: a sun-bitshift depth must be 16-bit, got 8-bit")
        if fmt == "sun-bitshift":
            v = ((v >> 3) | (v << 13)).astype(np.uint16)
        z = v.astype(np.float32) / scale
    if z.ndim == 3:
        z = z[..., 0]
    if z.ndim != 2:
        raise ValueError(f"{p}: depth must be a 2-D array, got shape {z.shape}")
    with np.errstate(invalid="ignore"):
        mask = np.isfinite(z) & (z > 0) & (z < NO_SURFACE_M)
    z = np.where(mask, z, 0.0).astype(np.float32)
    if mask.any():
        med = float(np.median(z[mask]))
        lo, hi = PLAUSIBLE_MEDIAN_M
        if not lo <= med <= hi:
            warnings.warn(
                f"{p.name}: median depth {med:.3g} m is implausible for a room (format {fmt}, "
                f"depth scale {scale:g} units per metre); check --depth-scale / --depth-format",
                stacklevel=2,
            )
    else:
        warnings.warn(f"{p.name}: no valid depth pixel", stacklevel=2)
    return z, mask


# --- writers ------------------------------------------------------------------------------------


def _parent(path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    return p


def write_png8(path, image: np.ndarray, *, srgb: bool = True) -> None:
    """Write a linear image (H, W) or (H, W, 3) as an 8-bit PNG, sRGB-encoded and clipped."""
    cv2 = _cv2()
    a = np.asarray(image, dtype=np.float32)
    a = linear_to_srgb(a) if srgb else np.clip(a, 0.0, 1.0)
    u8 = np.round(a * 255.0).astype(np.uint8)
    if u8.ndim == 3:
        u8 = cv2.cvtColor(u8, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(_parent(path)), u8):
        raise ValueError(f"could not write {path}")


def write_png16(path, depth: np.ndarray, *, depth_scale: float = 1000.0) -> None:
    """Write depth in metres as a 16-bit PNG of ``round(depth * depth_scale)`` (0 = missing)."""
    cv2 = _cv2()
    z = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    v = np.round(z * depth_scale)
    if v.max(initial=0) > 65535:
        raise ValueError(f"depth up to {z.max():.2f} m overflows 16 bits at depth_scale {depth_scale}")
    if not cv2.imwrite(str(_parent(path)), np.clip(v, 0, 65535).astype(np.uint16)):
        raise ValueError(f"could not write {path}")


def write_exr(path, image: np.ndarray) -> None:
    """Write a float image (H, W) or (H, W, 3) as linear float32 OpenEXR (ZIP compressed)."""
    import OpenEXR

    a = np.ascontiguousarray(np.asarray(image, dtype=np.float32))
    if a.ndim == 3 and a.shape[2] == 3:
        channels = {"RGB": a}
    elif a.ndim == 2:
        channels = {"Y": a}
    else:
        raise ValueError(f"EXR image must be (H, W) or (H, W, 3), got {a.shape}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, channels) as f:
        f.write(str(_parent(path)))


def write_npy(path, array: np.ndarray) -> None:
    """Write an array as ``.npy``."""
    np.save(_parent(path), np.asarray(array))


def write_image(path, image: np.ndarray) -> None:
    """Write a linear float image by extension: ``.png`` 8-bit sRGB (clipped), ``.npy``/``.exr`` linear."""
    ext = Path(path).suffix.lower()
    if ext == ".png":
        write_png8(path, image)
    elif ext == ".npy":
        write_npy(path, np.asarray(image, dtype=np.float32))
    elif ext == ".exr":
        write_exr(path, image)
    else:
        raise ValueError(f"output {path}: extension must be .png, .npy or .exr, got {ext!r}")


def write_ply(path, geometry) -> None:
    """Write an Open3D point cloud or triangle mesh as PLY."""
    import open3d as o3d

    p = str(_parent(path))
    ok = (
        o3d.io.write_triangle_mesh(p, geometry)
        if isinstance(geometry, o3d.geometry.TriangleMesh)
        else o3d.io.write_point_cloud(p, geometry)
    )
    if not ok:
        raise ValueError(f"could not write {path}")
