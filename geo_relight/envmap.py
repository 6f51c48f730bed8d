"""Environment maps of SH lighting: cube maps, edits, export and re-projection (§3.3).

The environment is the **radiance** ``L_lm`` of the lighting fitted to the
shading (``L_lm = E_lm / A_l``, see :mod:`geo_relight.sh`). This module

* renders it to a cube map in the camera frame (Greene 1986; Bao et al. 2022,
  Fig. 4) and exports it for painting (horizontal-cross or six-face PNG,
  linear EXR cross or equirectangular panorama);
* re-imports an edited export and projects it back to SH, with exact texel
  solid angles or with the paper's uniform sphere samples (eq. 29, Green 2003);
* parses and validates the JSON *edits* contract (:func:`parse_edits`) and
  provides the SH of a soft spherical cap (:func:`cap_sh`) and of a radiance
  multiplied by a cap (:func:`cap_product_sh`), the two primitives of the
  ``add_light`` and ``remove_light`` edits.

Cube-map convention
-------------------
Faces are stored in the order ``+X, -X, +Y, -Y, +Z, -Z`` (camera frame: x
right, y down, z forward), each ``(size, size)`` with texel ``(row i, col j)``
at face coordinates ``a = 2 (j + 0.5) / size - 1`` (left to right) and
``b = 2 (i + 0.5) / size - 1`` (top to bottom). Every face is seen from the
centre of the cube, the viewer upright (camera up is ``-y``), so that the
faces join without seams in the horizontal cross::

            [-Y up ]
    [-X left][+Z front][+X right][-Z back]
            [+Y down]

===== ===================== =====================================
face  direction (unnorm.)   what it shows
===== ===================== =====================================
+X    ``( 1,  b, -a)``      right of the camera
-X    ``(-1,  b,  a)``      left
+Y    ``( a,  1, -b)``      floor side (front edge at the top)
-Y    ``( a, -1,  b)``      ceiling side (front edge at the bottom)
+Z    ``( a,  b,  1)``      what the camera sees, same orientation as the photo
-Z    ``(-a,  b, -1)``      behind the camera
===== ===================== =====================================

The equirectangular panorama (``2 size x size`` pixels) has the camera's
forward direction (+z) at its centre, longitude ``phi = atan2(x, z)``
increasing to the right (toward +x) and latitude ``asin(-y)`` (camera up at the
top). In Blender/Cycles' convention (image centre = world +X, right = world
-Y, top = world +Z) that maps camera forward, right and up to world +X, -Y, +Z.

Tone mapping of PNG exports
---------------------------
A PNG stores ``srgb(clip(exposure * L, 0, 1))`` in 8 bits. The default
exposure maps the current maximum radiance to ``1 / PNG_HEADROOM`` (0.25
linear, sRGB code 137), leaving a factor of 4 above it for painted lights;
re-importing an unedited export divides by the same exposure and is lossless up
to 8-bit rounding. Negative radiance (an order-2 fit can ring below zero in
directions the normals do not see) cannot be stored in a PNG: pass
``reference=`` to :func:`import_envmap` to keep the clipped part of the
reference environment (what :class:`geo_relight.relight.Relighter` does). EXR
files store ``exposure * L`` as float32, linear and unclipped, with the same
default exposure, so one exposure per scene (kept in ``scene.json``) serves
every format; HDRI tools only see a global scale.

References
----------
Bao, Z., Fu, G., Duan, L., Xiao, C., 2022. Interactive lighting editing system
for single indoor low-light scene images with corresponding depth maps.
Visual Informatics.
Greene, N., 1986. Environment mapping and other applications of world
projections. IEEE CG&A.
Green, R., 2003. Spherical harmonic lighting: the gritty details. GDC.
Ramamoorthi, R., Hanrahan, P., 2001. An efficient representation for
irradiance environment maps. SIGGRAPH.
"""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import ClassVar, Union

import numpy as np

from geo_relight import sh as _sh

__all__ = [
    "FACE_NAMES",
    "PNG_HEADROOM",
    "SOFT_EDGE_DEG",
    "AddLight",
    "RemoveLight",
    "Exposure",
    "Gamma",
    "EnvMap",
    "AddPointLight",
    "Edit",
    "parse_edits",
    "read_edits_file",
    "cube_directions",
    "texel_solid_angles",
    "cube_lookup",
    "render_cube",
    "project_cube",
    "project_sphere_samples",
    "cube_to_cross",
    "cross_to_cube",
    "equirect_directions",
    "equirect_solid_angles",
    "default_exposure",
    "export_envmap",
    "import_envmap",
    "cap_weight",
    "cap_sh",
    "cap_product_sh",
]

log = logging.getLogger(__name__)

#: Face order of every cube map in the project, and the suffixes of face files.
FACE_NAMES = ("px", "nx", "py", "ny", "pz", "nz")
#: (row, column) of each face in the 3 x 4 horizontal cross.
_CROSS_CELLS = ((1, 2), (1, 0), (2, 1), (0, 1), (1, 1), (1, 3))
#: Default PNG exposure maps the environment's maximum to 1 / PNG_HEADROOM.
PNG_HEADROOM = 4.0
#: Width in degrees of the linear soft edge of add/remove_light caps, centred on the radius.
SOFT_EDGE_DEG = 2.0
_EXPOSURE_PROBE_SIZE = 32


# --- the edits contract ------------------------------------------------------------------------


@dataclass(frozen=True)
class AddLight:
    """Add an area light: radiance grows by ``intensity * m * color`` inside the cap.

    ``direction`` (unit, camera frame) points from the scene toward the light;
    ``m = L_00 Y_00`` is the mean radiance of the environment at the time the
    edit is applied; the cap of angular radius ``radius_deg`` has a linear
    soft edge of :data:`SOFT_EDGE_DEG` centred on the radius.
    """

    direction: tuple[float, float, float]
    radius_deg: float
    intensity: float
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    type: ClassVar[str] = "add_light"


@dataclass(frozen=True)
class RemoveLight:
    """Set the radiance inside a soft cap to zero (the paper's "fill with black")."""

    direction: tuple[float, float, float]
    radius_deg: float
    type: ClassVar[str] = "remove_light"


@dataclass(frozen=True)
class Exposure:
    """Multiply the environment (and the shading) by ``gain > 0``."""

    gain: float
    type: ClassVar[str] = "exposure"


@dataclass(frozen=True)
class Gamma:
    """Shading ``S -> S_ref (S / S_ref)^gamma``, ``S_ref`` the 99th percentile of S."""

    gamma: float
    type: ClassVar[str] = "gamma"


@dataclass(frozen=True)
class EnvMap:
    """Replace the environment by a re-imported edited export (Bao et al. 2022, Fig. 5)."""

    path: str
    type: ClassVar[str] = "envmap"


@dataclass(frozen=True)
class AddPointLight:
    """Add a positional spherical light: inverse-square falloff, the cosine term, cast shadows.

    ``position`` is the centre in metres, camera frame; a surface 1 m away,
    facing the light and unoccluded, receives irradiance ``intensity * E_bar
    * color``, ``E_bar`` the mean fitted irradiance over the valid pixels;
    ``radius_m`` (metres, >= 0) softens its shadows. The distant environment
    (and its export) is unchanged.
    """

    position: tuple[float, float, float]
    intensity: float
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    radius_m: float = 0.05
    type: ClassVar[str] = "add_point_light"


Edit = Union[AddLight, RemoveLight, Exposure, Gamma, EnvMap, AddPointLight]  # noqa: UP007 - a runtime alias

_SCHEMA: dict[str, tuple[type, tuple[str, ...], tuple[str, ...]]] = {
    # type: (class, required fields, optional fields)
    "add_light": (AddLight, ("direction", "radius_deg", "intensity"), ("color",)),
    "remove_light": (RemoveLight, ("direction", "radius_deg"), ()),
    "exposure": (Exposure, ("gain",), ()),
    "gamma": (Gamma, ("gamma",), ()),
    "envmap": (EnvMap, ("path",), ()),
    "add_point_light": (AddPointLight, ("position", "intensity"), ("color", "radius_m")),
}
_EDIT_CLASSES = tuple(v[0] for v in _SCHEMA.values())


def _number(value, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{what} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{what} must be finite, got {value!r}")
    return v


def _vec3(value, what: str) -> tuple[float, float, float]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 3:
        raise ValueError(f"{what} must be a list of 3 numbers, got {value!r}")
    return tuple(_number(v, what) for v in value)  # type: ignore[return-value]


def _validate(raw: dict, base_dir: Path | None) -> Edit:
    """Validate one edit object (raises ValueError without the index; the caller adds it)."""
    kind = raw["type"]
    cls, required, optional = _SCHEMA[kind]
    unknown = sorted(set(raw) - {"type", *required, *optional})
    if unknown:
        import difflib

        close = difflib.get_close_matches(str(unknown[0]), required + optional, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"unknown field {unknown[0]!r}{hint}; allowed fields: {', '.join(required + optional)}")
    missing = [f for f in required if f not in raw]
    if missing:
        raise ValueError(f"missing field {missing[0]!r} (required: {', '.join(required)})")
    if kind in ("add_light", "remove_light"):
        d = np.array(_vec3(raw["direction"], "direction"))
        norm = float(np.linalg.norm(d))
        if norm == 0.0:
            raise ValueError("direction must be a nonzero vector [x, y, z] (camera frame, toward the light)")
        r = _number(raw["radius_deg"], "radius_deg")
        if not 0.0 < r <= 180.0:
            raise ValueError(f"radius_deg must be in (0, 180] degrees, got {r:g}")
        direction = tuple(float(v) for v in d / norm)
        if kind == "remove_light":
            return RemoveLight(direction, r)
        k, color = _intensity_and_color(raw, "the mean radiance")
        return AddLight(direction, r, k, color)
    if kind == "add_point_light":
        pos = _vec3(raw["position"], "position")
        k, color = _intensity_and_color(raw, "the mean irradiance at 1 m")
        radius = _number(raw.get("radius_m", 0.05), "radius_m")
        if radius < 0.0:
            raise ValueError(f"radius_m must be >= 0 metres, got {radius:g}")
        return AddPointLight(pos, k, color, radius)
    if kind == "exposure":
        g = _number(raw["gain"], "gain")
        if g <= 0.0:
            raise ValueError(f"gain must be > 0, got {g:g}")
        return Exposure(g)
    if kind == "gamma":
        g = _number(raw["gamma"], "gamma")
        if g <= 0.0:
            raise ValueError(f"gamma must be > 0, got {g:g}")
        return Gamma(g)
    p = raw["path"]
    if not isinstance(p, (str, os.PathLike)) or not str(p):
        raise ValueError(f"path must be a non-empty string, got {p!r}")
    p = Path(p)
    if not p.is_absolute() and base_dir is not None:
        p = Path(base_dir) / p
    return EnvMap(str(p))


def _intensity_and_color(raw: dict, unit: str) -> tuple[float, tuple]:
    """A light's checked ``intensity`` (>= 0, in multiples of ``unit``) and ``color`` (>= 0, default white)."""
    k = _number(raw["intensity"], "intensity")
    if k < 0.0:
        raise ValueError(f"intensity must be >= 0 (multiples of {unit}), got {k:g}")
    color = _vec3(raw.get("color", (1.0, 1.0, 1.0)), "color")
    if min(color) < 0.0:
        raise ValueError(f"color components must be >= 0, got {list(color)}")
    return k, color


def read_edits_file(path) -> object:
    """The JSON of an edits file, unchecked (:func:`parse_edits` checks it); a clear error if unreadable.

    Raises
    ------
    ValueError
        The file does not exist or is not valid JSON (the message names the file).
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"edits file not found: {path}")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"edits file {path} is not valid JSON: {e}") from None


def parse_edits(obj_or_path, *, base_dir=None) -> list[Edit]:
    """Read and validate an edits list (the JSON contract of issue 5).

    Parameters
    ----------
    obj_or_path : path-like, or list of dict / Edit
        A JSON file holding a list of operations, or the list itself. Entries
        that already are :data:`Edit` instances are re-validated.
    base_dir : path-like, optional
        Folder against which relative ``envmap`` paths are resolved. Default:
        the edits file's folder when a path is given, else the paths are kept
        as written (relative to the working directory).

    Returns
    -------
    edits : list of Edit
        Frozen dataclasses, in order; directions normalised.

    Raises
    ------
    ValueError
        ``"edit 2 (add_light): missing field 'radius_deg' ..."``: the index is
        the position in the list counting from 0, then the operation's type.
        Raised for unknown types or fields, missing fields, a zero direction,
        ``radius_deg`` outside (0, 180], a negative intensity, color or
        ``radius_m``,
        ``gain``/``gamma`` <= 0, non-numeric or non-finite values.

    Notes
    -----
    The operations (applied in order by :class:`geo_relight.relight.Relighter`):

    * ``{"type": "add_light", "direction": [x, y, z], "radius_deg": r,
      "intensity": k, "color": [r, g, b]}`` -- radiance ``+= k m color w``
      with ``m = L_00 Y_00`` and ``w`` the soft cap (:func:`cap_weight`);
    * ``{"type": "remove_light", "direction": [...], "radius_deg": r}`` --
      radiance ``*= 1 - w``;
    * ``{"type": "exposure", "gain": g}`` -- environment and shading ``*= g``;
    * ``{"type": "gamma", "gamma": g}`` -- ``S -> S_ref (S/S_ref)^g``;
    * ``{"type": "envmap", "path": "edited.png"}`` -- the environment becomes
      the re-imported edited export (:func:`import_envmap`);
    * ``{"type": "add_point_light", "position": [x, y, z], "intensity": k,
      "color": [r, g, b], "radius_m": 0.05}`` -- a spherical light at
      ``position`` (metres, camera frame): irradiance ``k E_bar color cos / d^2``
      (``E_bar`` the mean fitted irradiance over the valid pixels), shadowed
      by the depth mesh, soft through ``radius_m`` (default 0.05 m); the
      distant environment is unchanged.
    """
    if isinstance(obj_or_path, (str, os.PathLike)):
        obj = read_edits_file(obj_or_path)
        if base_dir is None:
            base_dir = Path(obj_or_path).parent
    else:
        obj = obj_or_path
    if isinstance(obj, dict) or not isinstance(obj, (list, tuple)):
        raise ValueError(
            f"edits must be a JSON list of operations, got {type(obj).__name__}; "
            'e.g. [{"type": "exposure", "gain": 2}]'
        )
    base = None if base_dir is None else Path(base_dir)
    out: list[Edit] = []
    for i, raw in enumerate(obj):
        if isinstance(raw, _EDIT_CLASSES):
            raw = {"type": raw.type, **{k: getattr(raw, k) for k in raw.__dataclass_fields__}}
        if not isinstance(raw, dict):
            raise ValueError(f"edit {i}: expected a JSON object with a 'type' field, got {raw!r}")
        kind = raw.get("type")
        if kind is None:
            raise ValueError(f"edit {i}: missing field 'type' (one of {', '.join(_SCHEMA)})")
        if kind not in _SCHEMA:
            raise ValueError(f"edit {i} ({kind}): unknown type; expected one of {', '.join(_SCHEMA)}")
        try:
            out.append(_validate(raw, base))
        except ValueError as e:
            raise ValueError(f"edit {i} ({kind}): {e}") from None
    return out


# --- cube-map geometry -------------------------------------------------------------------------


def _face_coords(size: int) -> np.ndarray:
    if int(size) != size or size < 1:
        raise ValueError(f"size must be a positive integer number of texels, got {size!r}")
    return (2.0 * (np.arange(int(size)) + 0.5) / size - 1.0).astype(np.float64)


@lru_cache(maxsize=8)
def _cube_directions_cached(size: int) -> np.ndarray:
    t = _face_coords(size)
    a, b = np.meshgrid(t, t)  # a along columns, b along rows
    one = np.ones_like(a)
    faces = [
        (one, b, -a),  # +X
        (-one, b, a),  # -X
        (a, one, -b),  # +Y
        (a, -one, b),  # -Y
        (a, b, one),  # +Z
        (-a, b, -one),  # -Z
    ]
    d = np.stack([np.stack(f, axis=-1) for f in faces])
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    d.setflags(write=False)
    return d


def cube_directions(size: int) -> np.ndarray:
    """Unit direction of every cube-map texel centre.

    Parameters
    ----------
    size : int
        Face side in texels.

    Returns
    -------
    directions : (6, size, size, 3) float64
        Camera frame, faces ``+X -X +Y -Y +Z -Z`` oriented as in the module
        docstring.
    """
    return _cube_directions_cached(int(size)).copy()


@lru_cache(maxsize=8)
def _texel_solid_angles_cached(size: int) -> np.ndarray:
    edges = np.linspace(-1.0, 1.0, int(size) + 1)
    a, b = np.meshgrid(edges, edges)
    f = np.arctan2(a * b, np.sqrt(a * a + b * b + 1.0))
    w = f[1:, 1:] - f[:-1, 1:] - f[1:, :-1] + f[:-1, :-1]
    w.setflags(write=False)
    return w


def texel_solid_angles(size: int) -> np.ndarray:
    """Exact solid angle of each texel of a cube face (the same for all six faces).

    Returns
    -------
    omega : (size, size) float64
        Steradians; ``6 * omega.sum() == 4 pi``.

    Notes
    -----
    The solid angle subtended by the rectangle ``[a0, a1] x [b0, b1]`` of the
    plane at distance 1 is ``F(a1,b1) - F(a0,b1) - F(a1,b0) + F(a0,b0)`` with
    ``F(a, b) = atan2(a b, sqrt(a^2 + b^2 + 1))``.
    """
    _face_coords(size)
    return _texel_solid_angles_cached(int(size)).copy()


def cube_lookup(directions: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Face and texel (nearest) hit by each direction; the inverse of :func:`cube_directions`.

    Returns
    -------
    face, row, col : (...) int arrays
    """
    d = np.asarray(directions, dtype=np.float64)
    if d.shape[-1] != 3:
        raise ValueError(f"directions must have shape (..., 3), got {d.shape}")
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
    major = np.argmax(np.stack([ax, ay, az], axis=-1), axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        face = np.where(
            major == 0, np.where(x > 0, 0, 1), np.where(major == 1, np.where(y > 0, 2, 3), np.where(z > 0, 4, 5))
        )
        m = np.choose(major, [ax, ay, az])
        m = np.where(m > 0, m, 1.0)
        a = np.choose(face, [-z, z, x, x, x, -x]) / m
        b = np.choose(face, [y, y, -z, z, y, y]) / m
    col = np.clip(np.floor((a + 1.0) * 0.5 * size), 0, size - 1).astype(np.intp)
    row = np.clip(np.floor((b + 1.0) * 0.5 * size), 0, size - 1).astype(np.intp)
    return face, row, col


@lru_cache(maxsize=8)
def _cube_basis_weighted(size: int, order: int) -> np.ndarray:
    """(6*size*size, n) SH basis at texel centres times texel solid angles."""
    basis = _sh.sh_basis(_cube_directions_cached(size), order).reshape(-1, _sh.n_coeffs(order))
    w = np.broadcast_to(_texel_solid_angles_cached(size), (6, size, size)).reshape(-1)
    out = basis * w[:, None]
    out.setflags(write=False)
    return out


def _as_rgb_sh(radiance_sh) -> np.ndarray:
    c = np.asarray(radiance_sh, dtype=np.float64)
    if c.ndim == 1:
        c = np.repeat(c[:, None], 3, axis=1)
    if c.ndim != 2 or c.shape[1] != 3:
        raise ValueError(f"radiance_sh must have shape (n,) or (n, 3), got {c.shape}")
    _sh.order_of(c.shape[0])
    if not np.all(np.isfinite(c)):
        raise ValueError("radiance_sh contains non-finite values")
    return c


def render_cube(radiance_sh: np.ndarray, size: int) -> np.ndarray:
    """Render SH radiance to a cube map (Bao et al. 2022, Fig. 4; eq. 24).

    Parameters
    ----------
    radiance_sh : (n,) or (n, 3) float
        Radiance coefficients ``L_lm``; a gray (n,) expansion is replicated to
        RGB.
    size : int
        Face side in texels.

    Returns
    -------
    faces : (6, size, size, 3) float32
        Linear radiance ``sum_lm L_lm Y_lm(d)`` at each texel centre, not
        clipped (a low-order fit may ring below zero).
    """
    c = _as_rgb_sh(radiance_sh)
    _face_coords(size)
    basis = _sh.sh_basis(_cube_directions_cached(int(size)), _sh.order_of(c.shape[0]))
    return (basis @ c).astype(np.float32)


def _check_faces(faces) -> np.ndarray:
    f = np.asarray(faces, dtype=np.float64)
    if f.ndim == 3:
        f = f[..., None]
    if f.ndim != 4 or f.shape[0] != 6 or f.shape[1] != f.shape[2]:
        raise ValueError(f"faces must have shape (6, size, size[, C]), got {np.shape(faces)}")
    return f


def project_cube(faces: np.ndarray, order: int = 2) -> np.ndarray:
    """Project a cube map to SH with exact texel solid angles.

    Parameters
    ----------
    faces : (6, size, size, C) or (6, size, size) float
        Linear radiance, faces ``+X -X +Y -Y +Z -Z``.
    order : int
        Band limit of the result.

    Returns
    -------
    sh : ((order+1)**2, C) float64
        ``c_i = sum_texels M(t) Y_i(d_t) omega_t``, the Riemann sum of
        ``int M Y_i d omega`` with the exact texel solid angles
        ``omega_t`` (:func:`texel_solid_angles`). Band-limited input
        rendered with :func:`render_cube` at size 64 comes back to ~1e-4.
    """
    f = _check_faces(faces)
    size = f.shape[1]
    wb = _cube_basis_weighted(size, int(order))
    return wb.T @ f.reshape(-1, f.shape[-1])


def project_sphere_samples(
    faces: np.ndarray, n: int = 100_000, seed: int = 0, order: int = 2
) -> np.ndarray:
    """Project a cube map to SH with the paper's uniform sphere samples (eq. 29).

    ``c_i = 4 pi / N sum_j M(s_j) Y_i(s_j)`` with ``s_j`` normalised
    standard-normal 3-vectors (uniform on the sphere) and ``M`` the nearest
    texel (Bao et al. 2022, eq. 29; Green 2003, Monte Carlo projection).

    Parameters
    ----------
    faces : (6, size, size, C) or (6, size, size) float
    n : int
        Number of samples ``N``; the Monte Carlo error falls as ``1/sqrt(N)``
        (about 0.3 % of ``c_00`` at the default for a smooth environment).
    seed : int
        Seed of :func:`numpy.random.default_rng`.

    Returns
    -------
    sh : ((order+1)**2, C) float64
    """
    f = _check_faces(faces)
    if int(n) < 1:
        raise ValueError(f"n must be a positive number of samples, got {n}")
    s = _gaussian_sphere_samples(int(n), int(seed))
    face, row, col = cube_lookup(s, f.shape[1])
    m = f[face, row, col]
    return (4.0 * math.pi / len(s)) * (_sh.sh_basis(s, int(order)).T @ m)


def _gaussian_sphere_samples(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    s = rng.standard_normal((n, 3))
    norm = np.linalg.norm(s, axis=1, keepdims=True)
    s = s[norm[:, 0] > 1e-12]
    return s / np.linalg.norm(s, axis=1, keepdims=True)


# --- layouts ---------------------------------------------------------------------------------


def cube_to_cross(faces: np.ndarray, fill: float = 0.0) -> np.ndarray:
    """Arrange six faces in a horizontal cross, shape (3 size, 4 size, C)."""
    f = _check_faces(faces)
    s = f.shape[1]
    out = np.full((3 * s, 4 * s, f.shape[-1]), fill, dtype=np.float32)
    for k, (r, c) in enumerate(_CROSS_CELLS):
        out[r * s : (r + 1) * s, c * s : (c + 1) * s] = f[k]
    return out


def cross_to_cube(cross: np.ndarray) -> np.ndarray:
    """Inverse of :func:`cube_to_cross`: (3 s, 4 s, C) -> (6, s, s, C)."""
    x = np.asarray(cross)
    if x.ndim == 2:
        x = x[..., None]
    h, w = x.shape[:2]
    if h % 3 or w % 4 or h // 3 != w // 4:
        raise ValueError(f"a horizontal cross must be (3 s, 4 s) pixels, got {h} x {w}")
    s = h // 3
    return np.stack([x[r * s : (r + 1) * s, c * s : (c + 1) * s] for r, c in _CROSS_CELLS])


def equirect_directions(height: int) -> np.ndarray:
    """Unit directions of a (height, 2 height) equirectangular panorama, (H, 2H, 3) float64."""
    h = int(height)
    if h < 1:
        raise ValueError(f"height must be a positive integer, got {height!r}")
    phi = (np.arange(2 * h) + 0.5) / (2 * h) * 2.0 * math.pi - math.pi
    lat = math.pi / 2 - (np.arange(h) + 0.5) / h * math.pi
    phi, lat = np.meshgrid(phi, lat)
    return np.stack([np.cos(lat) * np.sin(phi), -np.sin(lat), np.cos(lat) * np.cos(phi)], axis=-1)


def equirect_solid_angles(height: int) -> np.ndarray:
    """Exact pixel solid angles of the panorama, (H, 2H) float64, summing to 4 pi.

    ``omega = dphi (sin lat_top - sin lat_bottom)``.
    """
    h = int(height)
    lat_edges = math.pi / 2 - np.arange(h + 1) / h * math.pi
    band = (np.sin(lat_edges[:-1]) - np.sin(lat_edges[1:])) * (math.pi / h)
    return np.repeat(band[:, None], 2 * h, axis=1)


def _equirect_lookup(directions: np.ndarray, height: int) -> tuple[np.ndarray, np.ndarray]:
    d = directions
    phi = np.arctan2(d[..., 0], d[..., 2])
    lat = np.arcsin(np.clip(-d[..., 1], -1.0, 1.0))
    col = np.clip(np.floor((phi + math.pi) / (2 * math.pi) * 2 * height), 0, 2 * height - 1).astype(np.intp)
    row = np.clip(np.floor((math.pi / 2 - lat) / math.pi * height), 0, height - 1).astype(np.intp)
    return row, col


# --- export / import -------------------------------------------------------------------------


def default_exposure(radiance_sh: np.ndarray) -> float:
    """PNG exposure mapping the environment's maximum radiance to ``1 / PNG_HEADROOM``.

    The maximum is taken over the texels of a fixed 32-texel cube (independent
    of the export size, so the value can be recomputed from the coefficients
    alone); an environment without positive radiance gets 1.
    """
    c = _as_rgb_sh(radiance_sh)
    peak = float(render_cube(c, _EXPOSURE_PROBE_SIZE).max())
    return 1.0 / (PNG_HEADROOM * peak) if peak > 0 else 1.0


def _io():
    from geo_relight import io as gio

    return gio


def _quantise_png(linear: np.ndarray) -> np.ndarray:
    """What :func:`geo_relight.io.write_png8` then ``read_color`` return, computed in memory."""
    gio = _io()
    u8 = np.round(gio.linear_to_srgb(linear) * 255.0).astype(np.uint8)
    return gio.srgb_to_linear(u8.astype(np.float32) / 255.0)


def _face_paths(path: Path) -> list[Path]:
    return [path.with_name(f"{path.stem}_{n}{path.suffix}") for n in FACE_NAMES]


def _layout_image(radiance_sh: np.ndarray, layout: str, size: int) -> np.ndarray:
    """(6,s,s,3) faces for 'faces', (3s,4s,3) for 'cross', (s,2s,3) for 'equirect'; float32 linear."""
    if layout == "equirect":
        basis = _sh.sh_basis(equirect_directions(size), _sh.order_of(radiance_sh.shape[0]))
        return (basis @ radiance_sh).astype(np.float32)
    faces = render_cube(radiance_sh, size)
    return faces if layout == "faces" else cube_to_cross(faces)


def export_envmap(
    radiance_sh: np.ndarray,
    path,
    *,
    layout: str = "cross",
    size: int = 64,
    exposure: float | None = None,
) -> float:
    """Write the environment for viewing and painting.

    Parameters
    ----------
    radiance_sh : (n,) or (n, 3) float
        Radiance coefficients ``L_lm`` (the environment, not the irradiance).
    path : path-like
        ``.png``: 8-bit sRGB of ``clip(exposure * L, 0, 1)``; ``.exr``:
        float32 ``exposure * L`` (linear, unclipped). With
        ``layout='faces'`` six files ``<stem>_px<ext>`` ... ``<stem>_nz<ext>``
        are written instead of ``path`` (face order ``px nx py ny pz nz``).
    layout : {'cross', 'faces', 'equirect'}
        Horizontal cross (3 size x 4 size, unused cells black), six faces, or
        an equirectangular panorama (size x 2 size) for HDRI tools.
    size : int
        Cube face side, or panorama height, in pixels.
    exposure : float, optional
        Scale applied before writing. Default: :func:`default_exposure`
        (maximum at 1/4, headroom for painted lights), for PNG and EXR alike.
        Store the returned value (the caller keeps it in ``scene.json``) and
        pass it to :func:`import_envmap`.

    Returns
    -------
    exposure : float
        The exposure used.
    """
    c = _as_rgb_sh(radiance_sh)
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in (".png", ".exr"):
        raise ValueError(f"envmap path must end in .png or .exr, got {p.name!r}")
    if layout not in ("cross", "faces", "equirect"):
        raise ValueError(f"layout must be 'cross', 'faces' or 'equirect', got {layout!r}")
    _face_coords(size)
    if exposure is None:
        exposure = default_exposure(c)
    exposure = _number(exposure, "exposure")
    if exposure <= 0:
        raise ValueError(f"exposure must be > 0, got {exposure:g}")
    img = _layout_image(c, layout, int(size)) * np.float32(exposure)
    gio = _io()
    write = gio.write_png8 if ext == ".png" else gio.write_exr
    if ext == ".png" and float(img.max()) > 1.0:
        log.warning("envmap %s: radiance above the exposure's range is clipped", p)
    if layout == "faces":
        for fp, face in zip(_face_paths(p), img, strict=True):
            write(fp, face)
    else:
        write(p, img)
    return float(exposure)


def _read_float_rgb(path: Path) -> np.ndarray:
    img = np.asarray(_io().read_image_float(path), dtype=np.float64)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    return img[..., :3]


def _read_envmap_file(path) -> tuple[str, np.ndarray, Path]:
    """Find the layout of an export and read it: ('faces'|'cross'|'equirect', linear image, path)."""
    p = Path(path)
    stem = p.stem
    for name in FACE_NAMES:
        if stem.endswith("_" + name):
            p = p.with_name(stem[: -len(name) - 1] + p.suffix)
            break
    face_files = _face_paths(p)
    if not p.is_file() and all(f.is_file() for f in face_files):
        faces = np.stack([_read_float_rgb(f) for f in face_files])
        return "faces", _check_faces(faces), p
    if not p.is_file():
        raise ValueError(
            f"envmap file not found: {path} (nor the six faces {face_files[0].name} ... {face_files[-1].name})"
        )
    img = _read_float_rgb(p)
    h, w = img.shape[:2]
    if w == 2 * h:
        return "equirect", img, p
    if h % 3 == 0 and w % 4 == 0 and h // 3 == w // 4:
        return "cross", img, p
    raise ValueError(
        f"{p.name}: {h} x {w} pixels is neither a horizontal cross (3 s x 4 s) nor a panorama (s x 2 s)"
    )


def _project_layout(img: np.ndarray, layout: str, method: str, order: int, n_samples: int, seed: int):
    if layout == "equirect":
        h = img.shape[0]
        if method == "texel":
            basis = _sh.sh_basis(equirect_directions(h), order)
            w = equirect_solid_angles(h)
            return np.einsum("hwi,hw,hwc->ic", basis, w, img)
        s = _gaussian_sphere_samples(n_samples, seed)
        row, col = _equirect_lookup(s, h)
        return (4.0 * math.pi / len(s)) * (_sh.sh_basis(s, order).T @ img[row, col])
    faces = img if layout == "faces" else cross_to_cube(img)
    if method == "texel":
        return project_cube(faces, order)
    return project_sphere_samples(faces, n=n_samples, seed=seed, order=order)


def import_envmap(
    path,
    *,
    exposure: float,
    method: str = "texel",
    order: int = 2,
    n_samples: int = 100_000,
    seed: int = 0,
    reference: np.ndarray | None = None,
) -> np.ndarray:
    """Re-import an (edited) export and project it back to SH radiance (eq. 29).

    Parameters
    ----------
    path : path-like
        A ``.png``/``.exr`` cross (3 s x 4 s) or panorama (s x 2 s), or the
        faces of a ``layout='faces'`` export (give ``<stem>.png`` or any one
        ``<stem>_px.png``).
    exposure : float
        The exposure returned by :func:`export_envmap` (PNG and EXR). Pixel
        values are divided by it.
    method : {'texel', 'samples'}
        ``'texel'``: quadrature with exact texel (pixel) solid angles,
        deterministic; ``'samples'``: the paper's eq. 29, ``n_samples``
        normalised Gaussian points with nearest-texel lookup.
    order : int
        Band limit (2 for the environment of the relighting).
    reference : (m, 3) float, optional
        The environment the export was made from. When given, the result is
        ``P(file) + (reference - P(export(reference)))``: what 8-bit rounding
        and the clipping of negative radiance removed from the reference is
        added back, so an unedited PNG comes back exactly and edits act as
        differences. The reference's export is simulated in memory at the
        file's layout, size and exposure.

    Returns
    -------
    radiance_sh : ((order+1)**2, 3) float64
    """
    if method not in ("texel", "samples"):
        raise ValueError(f"method must be 'texel' or 'samples', got {method!r}")
    layout, img, p = _read_envmap_file(path)
    is_png = p.suffix.lower() != ".exr" if layout != "faces" else _face_paths(p)[0].suffix.lower() != ".exr"
    if exposure is None:
        raise ValueError(
            f"import_envmap({Path(path).name}): exposure is required "
            "(the value export_envmap returned, kept in scene.json)"
        )
    exposure = _number(exposure, "exposure")
    if exposure <= 0:
        raise ValueError(f"exposure must be > 0, got {exposure:g}")
    args = (layout, method, int(order), int(n_samples), int(seed))
    out = _project_layout(img / exposure, *args)
    if reference is not None:
        ref = _as_rgb_sh(reference)
        size = img.shape[1] if layout == "faces" else (img.shape[0] if layout == "equirect" else img.shape[0] // 3)
        sim = _layout_image(ref, layout, size) * np.float32(exposure)
        sim = _quantise_png(sim) if is_png else sim
        sim_sh = _project_layout(sim.astype(np.float64) / exposure, *args)
        k = min(ref.shape[0], out.shape[0])
        corr = -sim_sh
        corr[:k] += ref[:k]
        out = out + corr
    return out


# --- soft spherical caps -----------------------------------------------------------------------


def cap_weight(cos_angle: np.ndarray, radius_deg: float) -> np.ndarray:
    """Soft cap ``w`` in [0, 1] as a function of the cosine to the cap's axis.

    ``w(theta) = clip((radius + 1 deg - theta) / 2 deg, 0, 1)``: one inside,
    zero outside, linear over :data:`SOFT_EDGE_DEG` centred on the radius.
    """
    theta = np.degrees(np.arccos(np.clip(cos_angle, -1.0, 1.0)))
    half = SOFT_EDGE_DEG / 2
    return np.clip((radius_deg + half - theta) / SOFT_EDGE_DEG, 0.0, 1.0)


@lru_cache(maxsize=16)
def _leggauss(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.polynomial.legendre.leggauss(n)


def _legendre(order: int, x: np.ndarray) -> np.ndarray:
    """Legendre polynomials ``P_0 .. P_order`` at ``x`` by Bonnet's recurrence, shape (order+1, n)."""
    p = np.empty((order + 1, x.size))
    p[0] = 1.0
    if order >= 1:
        p[1] = x
    for lv in range(1, order):
        p[lv + 1] = ((2 * lv + 1) * x * p[lv] - lv * p[lv - 1]) / (lv + 1)
    return p


def _cap_theta_nodes(radius_deg: float, n: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes/weights in theta on the pieces where the cap weight is smooth and nonzero."""
    half = SOFT_EDGE_DEG / 2
    knots = [0.0, max(radius_deg - half, 0.0), min(radius_deg + half, 180.0)]
    x, w = _leggauss(n)
    th, wt = [], []
    for lo, hi in zip(knots[:-1], knots[1:], strict=True):
        if hi <= lo:
            continue
        lo_r, hi_r = math.radians(lo), math.radians(hi)
        th.append(0.5 * (hi_r - lo_r) * x + 0.5 * (hi_r + lo_r))
        wt.append(0.5 * (hi_r - lo_r) * w)
    return np.concatenate(th), np.concatenate(wt)


def _unit(direction) -> np.ndarray:
    d = np.asarray(direction, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(d))
    if n == 0 or not math.isfinite(n):
        raise ValueError(f"direction must be a finite nonzero 3-vector, got {direction!r}")
    return d / n


def _check_radius(radius_deg: float) -> float:
    r = float(radius_deg)
    if not 0.0 < r <= 180.0:
        raise ValueError(f"radius_deg must be in (0, 180] degrees, got {radius_deg!r}")
    return r


def cap_sh(direction, radius_deg: float, order: int = 2) -> np.ndarray:
    """SH coefficients of the soft cap ``w`` (:func:`cap_weight`) around ``direction``.

    Parameters
    ----------
    direction : (3,) float
        Cap axis, camera frame (normalised here).
    radius_deg : float
        Angular radius in degrees, (0, 180].

    Returns
    -------
    sh : ((order+1)**2,) float64

    Notes
    -----
    ``w`` is zonal about ``d``, so (Ramamoorthi & Hanrahan 2001, eq. 7; Green
    2003) ``w_lm = 2 pi g_l Y_lm(d)`` with
    ``g_l = int_0^pi w(theta) P_l(cos theta) sin theta d theta``, computed by
    Gauss-Legendre quadrature on the pieces where ``w`` is smooth (exact to
    rounding). A full-sphere cap gives ``w_00 = 2 sqrt(pi)``.
    """
    d = _unit(direction)
    r = _check_radius(radius_deg)
    th, wt = _cap_theta_nodes(r)
    mu = np.cos(th)
    f = cap_weight(mu, r) * np.sin(th) * wt
    g = _legendre(order, mu) @ f
    g_per = np.repeat(g, [2 * lv + 1 for lv in range(order + 1)])
    return 2.0 * math.pi * g_per * _sh.sh_basis(d, order)


def cap_product_sh(radiance_sh: np.ndarray, direction, radius_deg: float) -> np.ndarray:
    """SH projection of ``w * L``: the radiance restricted to a soft cap.

    ``remove_light`` sets ``L' = L - P(w L)`` (radiance times ``1 - w``).

    Parameters
    ----------
    radiance_sh : (n,) or (n, C) float
    direction : (3,) float
    radius_deg : float

    Returns
    -------
    sh : same shape as ``radiance_sh``, float64

    Notes
    -----
    ``P(w L)_i = int w(omega) L(omega) Y_i(omega) d omega`` is integrated in
    the cap's own frame: Gauss-Legendre in ``theta`` on the smooth pieces of
    ``w`` times 16 uniform azimuths, exact for band-limited ``L Y_i`` up to
    band 15 in azimuth. This replaces the render-multiply-project cube
    round trip with the same result and no texel error.
    """
    c = np.asarray(radiance_sh, dtype=np.float64)
    order = _sh.order_of(c.shape[0])
    d = _unit(direction)
    r = _check_radius(radius_deg)
    th, wt = _cap_theta_nodes(r)
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(d, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    k = 16
    phi = np.arange(k) * (2 * math.pi / k)
    st, ct = np.sin(th)[:, None, None], np.cos(th)[:, None, None]
    dirs = ct * d + st * (np.cos(phi)[None, :, None] * e1 + np.sin(phi)[None, :, None] * e2)
    weights = (cap_weight(np.cos(th), r) * np.sin(th) * wt)[:, None] * np.full(k, 2 * math.pi / k)
    basis = _sh.sh_basis(dirs.reshape(-1, 3), max(order, 2)).reshape(-1, _sh.n_coeffs(max(order, 2)))
    basis = basis[:, : c.shape[0]]
    values = basis @ c
    wts = weights.reshape(-1)
    return basis.T @ (values * (wts if values.ndim == 1 else wts[:, None]))


def cap_irradiance(cos_angle: np.ndarray, radius_deg: float, order: int = 32) -> np.ndarray:
    """Irradiance of a unit-radiance soft cap at normals with cosine ``cos_angle`` to its axis.

    ``E(n) = int w(omega) max(0, n . omega) d omega`` (no occlusion), without
    truncating the cap to band 2.

    Parameters
    ----------
    cos_angle : array
        ``n . d`` of each normal with the cap's axis.
    radius_deg : float
    order : int
        Legendre terms kept (the clamped-cosine weights ``A_l`` fall as
        ``l^-5/2``; 32 bands give < 0.1 % of the peak).

    Returns
    -------
    E : array like ``cos_angle``, float64
        Clipped at 0 (the true irradiance is non-negative).

    Notes
    -----
    By the addition theorem and the Funk-Hecke formula (Ramamoorthi &
    Hanrahan 2001), ``E(n) = sum_l A_l g_l (2 l + 1) / 2 P_l(n . d)``, with
    ``g_l`` of :func:`cap_sh`. Band 2 truncation of this sum is what an order-2
    environment gives.
    """
    r = _check_radius(radius_deg)
    th, wt = _cap_theta_nodes(r, n=max(48, 2 * order))
    mu_nodes = np.cos(th)
    f = cap_weight(mu_nodes, r) * np.sin(th) * wt
    ls = np.arange(order + 1)
    g = _legendre(order, mu_nodes) @ f
    coef = np.array([_sh.lambert_band(int(lv)) for lv in ls]) * g * (2 * ls + 1) / 2.0
    mu = np.clip(np.asarray(cos_angle, dtype=np.float64), -1.0, 1.0)
    e = coef @ _legendre(order, mu.reshape(-1))
    return np.maximum(e, 0.0).reshape(mu.shape)  # the truncated series rings by ~1e-4 below zero
