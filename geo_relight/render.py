"""Edits as data: the lighting state an edit list compiles to, and the one function that renders it.

An edit list (:func:`geo_relight.envmap.parse_edits`) compiles
(:func:`compile_edits`) into a :class:`LightingState`: the environment change
in SH, the added lights (distant caps and positional point lights, each with
its colour; their visibility is asked of a provider at render time), and the
tone operations (exposure, gamma) in their order. :func:`render_shading`
renders that state for any array of :class:`Samples`: the pixels of an image,
the pixels of one segment, or arbitrary 3-D points with their normals and
positions (a point cloud, mesh vertices). The relighter
(:class:`geo_relight.relight.Relighter`), its local mode, the viewer and the
point-cloud outputs all render through it.

Model
-----
The state is a sequence of steps applied to the shading ``S`` of each sample
(initially its base shading ``S0``):

* :class:`ShadeStep` ``(g, dL, lights)``::

      S <- g S + D * ( B(n) (A_l dL_w) + sum_j c_j V_j(p) T_j(p) )

  with ``B`` the order-2 SH basis at the sample's normal, ``A_l`` the
  Lambertian bands, ``dL_w = sum_k w_k(p) dL_k`` the radiance change of the
  ``K`` lightings blended by the sample's membership weights (``K = 1`` in
  global mode), ``c_j`` a light's RGB irradiance scale, ``T_j`` its
  unshadowed transfer (a cap's exact irradiance ``E_cap(n . d)``,
  :func:`geo_relight.envmap.cap_irradiance`; a point light's
  ``max(0, n . (c - p)) / |c - p|^3``, :func:`geo_relight.visibility.point_irradiance`),
  ``V_j`` its visibility (1 without a provider) and ``D`` the lighting
  detail ``L`` (``model='paper'``, eq. 30) or 1 (``'additive'``).
* :class:`GammaStep` ``g``: ``S <- S_ref (max(S, 0) / S_ref)^g``, ``S_ref``
  the 99th percentile of the gray (channel mean) ``S`` over the valid
  samples, or a reference given by the caller (so that points of a cloud use
  the image's).

Exposure edits are folded into the step they fall in: ``exposure g`` scales
the step's gain, its ``dL`` and its lights so far (everything rendered up to
that edit), and the environment that later edits see.

Holes: when the samples are an image's pixels and carry a
:class:`geo_relight.inpaint.HoleFill` (``Samples.holes``), the pixels
without depth are not rendered from their (copied) normals. Each
:class:`ShadeStep` gives them ``S_in * (g + F(Delta / S_in))``, ``Delta`` the
step's change at the other pixels and ``F`` the guided interpolation into
the holes; a :class:`GammaStep` applies to them as to every sample. The first
step's fields (the nine SH basis functions times the detail, each light's
transfer) are interpolated once and cached in the ``HoleFill``.

References
----------
Bao, Z., Fu, G., Duan, L., Xiao, C., 2022. Interactive lighting editing system
for single indoor low-light scene images with corresponding depth maps.
Visual Informatics.
Ramamoorthi, R., Hanrahan, P., 2001. An efficient representation for
irradiance environment maps. SIGGRAPH.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple, Union

import numpy as np

from geo_relight import envmap as _env
from geo_relight import sh as _sh
from geo_relight.visibility import light_key_of

__all__ = [
    "MODELS",
    "add_light_unit",
    "CapLight",
    "PointLight",
    "Light",
    "ShadeStep",
    "GammaStep",
    "LightingState",
    "compile_edits",
    "Samples",
    "Shading",
    "render_shading",
]

log = logging.getLogger(__name__)

#: Relighting models: how an edit's irradiance change enters the shading (see :mod:`geo_relight.relight`).
MODELS = ("additive", "paper")
_Y00 = 0.5 / math.sqrt(math.pi)
_MU_TABLE = np.linspace(-1.0, 1.0, 8193)  # cos(normal, light) samples of the exact cap irradiance
_BANDS = _sh.lambert_bands(2)


def _lookup_table(table: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """Nearest sample of a table on :data:`_MU_TABLE` (step 2.4e-4 in cos), float32; 20x np.interp's speed."""
    half = np.float32((len(_MU_TABLE) - 1) / 2)
    i = (mu * half + (half + np.float32(0.5))).astype(np.int32)
    np.clip(i, 0, len(_MU_TABLE) - 1, out=i)
    return table.astype(np.float32)[i]


# --- the state ------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CapLight:
    """A distant soft cap light (an ``add_light`` edit).

    Attributes
    ----------
    direction : (3,) float64
        Unit axis toward the light, camera frame.
    radius_deg : float
        Cap radius, degrees (soft edge :data:`geo_relight.envmap.SOFT_EDGE_DEG`).
    rgb : (3,) float64
        Radiance scale inside the cap per channel, ``k m color`` times the
        gains of later exposures (``m`` the mean radiance when it was added):
        the light adds ``rgb E_cap(n . d)`` of irradiance.
    """

    direction: np.ndarray
    radius_deg: float
    rgb: np.ndarray
    kind = "cap"

    @property
    def sh(self) -> np.ndarray:
        """(9,) radiance SH of the unit cap (:func:`geo_relight.envmap.cap_sh`); the light is ``outer(sh, rgb)``."""
        return _env.cap_sh(self.direction, self.radius_deg, order=2)

    def scaled(self, gain: float) -> CapLight:
        return CapLight(self.direction, self.radius_deg, self.rgb * gain)


@dataclass(frozen=True, eq=False)
class PointLight:
    """A positional spherical light (an ``add_point_light`` edit).

    Attributes
    ----------
    position : (3,) float64
        Centre, metres, camera frame.
    radius_m : float
        Radius, metres (0: a hard point light); it softens the shadows only.
    rgb : (3,) float64
        Irradiance per channel on a surface 1 m away facing the light,
        unoccluded: ``k E_bar color`` times the gains of later exposures.
    """

    position: np.ndarray
    radius_m: float
    rgb: np.ndarray
    kind = "point"

    def scaled(self, gain: float) -> PointLight:
        return PointLight(self.position, self.radius_m, self.rgb * gain)


Light = Union[CapLight, PointLight]  # noqa: UP007 - a runtime alias


@dataclass(frozen=True, eq=False)
class ShadeStep:
    """``S <- gain S + D (B (A_l sum_k w_k sh_delta_k) + sum_j rgb_j V_j T_j)`` (see the module Notes).

    Attributes
    ----------
    gain : float
        Multiplies the incoming shading (the product of the step's exposures).
    sh_delta : (K, 9, 3) float64
        Radiance change of each of the ``K`` lightings (1 in global mode) by
        the step's ``remove_light`` and ``envmap`` edits. ``add_light`` caps
        are in ``lights`` only.
    lights : tuple of CapLight / PointLight
    """

    gain: float
    sh_delta: np.ndarray
    lights: tuple = ()

    @property
    def is_identity(self) -> bool:
        return self.gain == 1.0 and not self.lights and not np.any(self.sh_delta)


@dataclass(frozen=True)
class GammaStep:
    """``S <- S_ref (max(S, 0) / S_ref)^gamma``."""

    gamma: float


@dataclass(frozen=True, eq=False)
class LightingState:
    """What an edit list compiles to (:func:`compile_edits`); render it with :func:`render_shading`.

    Attributes
    ----------
    environment0 : (9, 3) float64
        Global radiance SH before the edits.
    environment : (9, 3) float64
        Global radiance SH after them (what an envmap export shows; point
        lights and gamma leave it unchanged).
    environments0, environments : (K, 9, 3) float64
        The same for each of the ``K`` lightings the samples blend (local
        mode: one per segment; global mode: ``K = 1``, equal to the above).
    steps : tuple of ShadeStep / GammaStep
        In order.
    mode : {'global', 'local'}
        ``'local'`` when compiled with ``local_environments`` (render it with
        samples that carry the matching membership weights).
    """

    environment0: np.ndarray
    environment: np.ndarray
    environments0: np.ndarray
    environments: np.ndarray
    steps: tuple = field(default_factory=tuple)
    mode: str = "global"

    @property
    def n_lightings(self) -> int:
        return int(self.environments0.shape[0])

    @property
    def lights(self) -> tuple:
        """Every added light, in edit order (with the gains of later exposures)."""
        return tuple(lt for s in self.steps if isinstance(s, ShadeStep) for lt in s.lights)

    @property
    def is_identity(self) -> bool:
        """True when rendering gives the base shading back unchanged."""
        return all(isinstance(s, ShadeStep) and s.is_identity for s in self.steps)


def _radiance_sh(x, what: str, k: int | None = None) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == (2 if k is None else 3) and a.shape[-1] == 1:
        a = np.repeat(a, 3, axis=-1)
    want = (9, 3) if k is None else (k, 9, 3)
    if a.shape != want and not (k is None and a.shape == (9,)):
        raise ValueError(f"{what} must be radiance SH of shape {want}, got {a.shape}")
    if a.shape == (9,):
        a = np.repeat(a[:, None], 3, axis=1)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be finite")
    return a


def add_light_unit(radiance, mean_irradiance: float | None = None) -> tuple[float, bool]:
    """``m``, the unit of ``add_light`` intensities, and whether it fell back: ``(m, fell_back)``.

    ``m = L_00 Y_00`` (channel mean) of the radiance SH ``radiance`` ((9,) or
    (9, 3)). A one-view SH fit can put all of its light in the ``z`` band and
    a constant <= 0 (the two nearly trade off over a hemisphere of normals);
    there the uniform environment of the same mean irradiance, ``E_bar / pi``,
    keeps the added light a light instead of nothing. Without a positive
    ``E_bar``: 0. The one rule of :func:`compile_edits`,
    :attr:`geo_relight.points.PointLighting.mean_radiance` and the ground
    truth's :func:`geo_relight.synthetic.mean_radiance`.
    """
    m = float(np.mean(np.asarray(radiance, dtype=np.float64)[0])) * _Y00
    if m > 0:
        return m, False
    if mean_irradiance is not None and mean_irradiance > 0:
        return float(mean_irradiance) / math.pi, True
    return 0.0, False


def compile_edits(
    edits,
    environment0,
    *,
    base_dir=None,
    envmap_exposure: float | None = None,
    envmap_method: str = "texel",
    mean_irradiance: float | None = None,
    local_environments=None,
) -> LightingState:
    """Compile an edit list into a :class:`LightingState` (no pixel is touched).

    Parameters
    ----------
    edits : list of dict / Edit, or path of an edits JSON
        :func:`geo_relight.envmap.parse_edits`.
    environment0 : (9, 3) or (9,) float
        The fitted (global) radiance SH the edits start from.
    base_dir : path-like, optional
        Folder of relative ``envmap`` paths.
    envmap_exposure : float, optional
        Exposure of the PNG exports that ``envmap`` edits re-import; default
        :func:`geo_relight.envmap.default_exposure` of ``environment0``.
    envmap_method : {'texel', 'samples'}
        Projection of re-imported maps.
    mean_irradiance : float, optional
        ``E_bar``, the mean fitted irradiance over the valid pixels: the unit
        of ``add_point_light`` intensities. Required when the edits hold one.
        Also the fallback unit of ``add_light``, ``E_bar / pi``, when the
        environment's ``L_00 Y_00`` is not positive.
    local_environments : (K, 9, 3) float, optional
        Radiance SH of ``K`` local lightings (local mode): every environment
        edit applies on top of each of them. ``add_light`` adds the same
        light to all (``m`` is the global mean radiance: it is one light);
        ``remove_light`` removes the cap from each local environment;
        ``envmap`` adds the global change ``import - environment``; exposure
        scales all.

    Returns
    -------
    LightingState

    Notes
    -----
    ``add_light``: ``dL = k m color w_lm`` with ``m = L_00 Y_00`` (channel
    mean) of the current global environment, ``w_lm``
    :func:`geo_relight.envmap.cap_sh`; kept as a :class:`CapLight` of
    ``rgb = k m color`` (its shading is the exact cap irradiance, shadowed
    by the provider). ``remove_light``: ``dL = -P(w L)``
    (:func:`geo_relight.envmap.cap_product_sh`). ``envmap``: ``dL =
    import(path) - L``, the import keeping what the export clipped from
    ``environment0``. ``add_point_light``: a :class:`PointLight` of ``rgb =
    k E_bar color``. ``exposure g``: everything so far ``*= g``.
    ``gamma``: a :class:`GammaStep`.
    """
    ops = _env.parse_edits(edits, base_dir=base_dir)
    env0 = _radiance_sh(environment0, "environment0")
    local = local_environments is not None
    envs0 = _radiance_sh(local_environments, "local_environments", np.asarray(local_environments).shape[0]) \
        if local else env0[None]
    if envmap_method not in ("texel", "samples"):
        raise ValueError(f"envmap_method must be 'texel' or 'samples', got {envmap_method!r}")
    exposure = _env.default_exposure(env0) if envmap_exposure is None else float(envmap_exposure)
    env, envs = env0.copy(), envs0.copy()
    steps: list = []
    gain, delta, lights = 1.0, np.zeros_like(envs0), []  # the step being built
    for i, op in enumerate(ops):
        if isinstance(op, _env.AddLight):
            m, fell_back = add_light_unit(env, mean_irradiance)
            if fell_back:
                log.warning("add_light: the environment's mean radiance is not positive; using E_bar / pi = %.4g",
                            m)
            light = CapLight(np.asarray(op.direction, np.float64), float(op.radius_deg),
                             (op.intensity * m) * np.asarray(op.color, np.float64))
            dl = np.outer(light.sh, light.rgb)
            env = env + dl
            envs = envs + dl[None]
            lights.append(light)
        elif isinstance(op, _env.RemoveLight):
            dl = -_env.cap_product_sh(env, op.direction, op.radius_deg)
            dls = np.stack([-_env.cap_product_sh(e, op.direction, op.radius_deg) for e in envs]) if local else dl[None]
            env, envs, delta = env + dl, envs + dls, delta + dls
        elif isinstance(op, _env.EnvMap):
            try:
                new = _env.import_envmap(op.path, exposure=exposure, method=envmap_method, order=2, reference=env0)
            except ValueError as exc:
                raise ValueError(f"edit {i} (envmap): {exc}") from None
            dl = new - env
            env, envs, delta = new, envs + dl[None], delta + dl[None]
        elif isinstance(op, _env.AddPointLight):
            if mean_irradiance is None or not (math.isfinite(mean_irradiance) and mean_irradiance >= 0):
                raise ValueError(f"edit {i} (add_point_light): needs the mean fitted irradiance (mean_irradiance=), "
                                 f"got {mean_irradiance!r}")
            lights.append(PointLight(np.asarray(op.position, np.float64), float(op.radius_m),
                                     (op.intensity * float(mean_irradiance)) * np.asarray(op.color, np.float64)))
        elif isinstance(op, _env.Exposure):
            g = float(op.gain)
            env, envs, delta = env * g, envs * g, delta * g
            gain *= g
            lights = [lt.scaled(g) for lt in lights]
        elif isinstance(op, _env.Gamma):  # closes the step: gamma is not linear
            steps += [ShadeStep(gain, delta, tuple(lights)), GammaStep(float(op.gamma))]
            gain, delta, lights = 1.0, np.zeros_like(envs0), []
        else:  # pragma: no cover - parse_edits knows every type
            raise ValueError(f"edit {i}: unsupported type {type(op).__name__}")
    steps.append(ShadeStep(gain, delta, tuple(lights)))
    return LightingState(env0, env, envs0, envs, tuple(steps), "local" if local else "global")


# --- the samples ----------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Samples:
    """What :func:`render_shading` needs to know about each of ``P`` surface samples.

    Build it with :meth:`from_arrays` (which checks shapes and precomputes the
    SH basis).

    Attributes
    ----------
    normals_t : (3, P) float32
        Unit normals, camera frame, coordinate-major.
    basis_t : (9, P) float32
        Order-2 SH basis at the normals, coefficient-major (one SH edit is a
        ``(C, 9) @ (9, P)`` product).
    shading : (P,) float32 or None
        Base shading ``S0`` (irradiance, finite) the edits start from, e.g. the
        decomposition's shading at the sample's pixel. None: the
        environment's own irradiance at the normal, ``B(n) A_l L0_w``
        (blended over the lightings), for points that have no pixel.
    detail : (P,) float32 or None
        Lighting detail ``L`` (``model='paper'``); None means 1.
    points : (P, 3) float32 or None
        Positions, metres, camera frame (needed by point lights).
    weights : (P, K) scipy.sparse CSR or ndarray, or None
        Membership weights of the ``K`` lightings (rows sum to 1); None:
        ``K = 1``. For points that are pixels of the frame (a cloud of its
        valid pixels, mesh vertices), the rows of
        :attr:`geo_relight.lighting.LocalLighting.weights` at their flat
        pixel indices.
    valid : (P,) bool
        Samples whose shading defines a gamma edit's reference.
    holes : geo_relight.inpaint.HoleFill, optional
        For the pixels of an image: the samples without depth (its
        :attr:`~geo_relight.inpaint.HoleFill.holes`), whose shading change
        is inpainted from the others instead of rendered from their
        normals (see :func:`render_shading`). Its ``shading`` must be this
        ``shading``. None: every sample is rendered from its normal.
    """

    normals_t: np.ndarray
    basis_t: np.ndarray
    shading: np.ndarray | None = None
    detail: np.ndarray | None = None
    points: np.ndarray | None = None
    weights: object | None = None
    valid: np.ndarray | None = None
    holes: object | None = None

    @property
    def size(self) -> int:
        return int(self.normals_t.shape[1])

    @property
    def normals(self) -> np.ndarray:
        """(P, 3) float32 view."""
        return self.normals_t.T

    @classmethod
    def from_arrays(cls, normals, *, shading=None, detail=None, points=None, weights=None, valid=None,
                    basis_t=None, holes=None) -> Samples:
        """Check and pack per-sample arrays (any leading shape is flattened to ``P``).

        Parameters
        ----------
        normals : (..., 3) float
            Unit normals facing the camera (invalid ones should be filled
            beforehand, e.g. :func:`geo_relight.lighting.fill_normals`).
        shading, detail : (...) float, optional
        points : (..., 3) float, optional
            Metres, camera frame.
        weights : (P, K), optional
        valid : (...) bool, optional
            Default: every sample.
        basis_t : (9, P) float32, optional
            A precomputed ``sh_basis(normals, 2).T``.
        holes : geo_relight.inpaint.HoleFill, optional
            The samples are the pixels of an image (row-major) and these are
            its holes; needs ``shading``.
        """
        n = np.asarray(normals, dtype=np.float32)
        if n.shape[-1:] != (3,):
            raise ValueError(f"normals must have shape (..., 3), got {n.shape}")
        n = n.reshape(-1, 3)
        p = n.shape[0]

        def flat(a, what, last=()):
            if a is None:
                return None
            a = np.asarray(a, dtype=np.float32).reshape((-1,) + last)
            if a.shape[0] != p:
                raise ValueError(f"{what} must have one entry per normal ({p}), got {a.shape[0]}")
            return a

        if weights is not None:
            if weights.shape[0] != p or weights.ndim != 2:
                raise ValueError(f"weights must have shape ({p}, K), got {weights.shape}")
        v = np.ones(p, bool) if valid is None else np.asarray(valid, dtype=bool).reshape(-1)
        if v.shape != (p,):
            raise ValueError(f"valid must have one entry per normal ({p}), got {v.shape[0]}")
        if basis_t is None:
            basis_t = _sh.sh_basis_t(n)
        elif basis_t.shape != (9, p):
            raise ValueError(f"basis_t must have shape (9, {p}), got {basis_t.shape}")
        s0 = flat(shading, "shading")
        if s0 is not None:
            s0 = np.where(np.isfinite(s0), s0, np.float32(0.0))
        if holes is not None and (s0 is None or holes.known.size != p):
            raise ValueError(f"holes is for {holes.known.size} pixels with a base shading; got {p} samples"
                             f"{' and no shading' if s0 is None else ''}")
        return cls(np.ascontiguousarray(n.T), basis_t, s0, flat(detail, "detail"), flat(points, "points", (3,)),
                   weights, v, holes)


class Shading(NamedTuple):
    """Result of :func:`render_shading`.

    Attributes
    ----------
    shading : (P, C) float32
        The edited shading, ``C = 1`` (gray) or 3; may be negative (clip it
        when multiplying by the reflectance). A fresh array.
    gamma_reference : tuple of float
        The ``S_ref`` each gamma step used, in order (pass them to a render
        of other samples of the same scene to reproduce the same curve).
    """

    shading: np.ndarray
    gamma_reference: tuple


def _blend(coef: np.ndarray, weights) -> np.ndarray:
    """(P, ...) per-sample coefficients from (K, ...) per-lighting ones."""
    k = coef.shape[0]
    flat = coef.reshape(k, -1).astype(np.float32)
    out = weights @ flat
    return np.asarray(out, dtype=np.float32).reshape((-1,) + coef.shape[1:])


def _uniform(de: np.ndarray) -> bool:
    """True when the K lightings' changes are equal (one change for every sample)."""
    return de.shape[0] == 1 or bool(np.allclose(de, de[:1], rtol=0, atol=1e-12 * max(np.abs(de).max(), 1e-300)))


def _sh_irradiance(de: np.ndarray, samples: Samples):
    """Irradiance of a (K, 9, 3) irradiance-SH change at the samples: ((P,) gray, None) or (None, (P, 3))."""
    if not np.any(de):
        return None, None
    same = de.shape[0] == 1 or np.allclose(de, de[:1], rtol=0, atol=1e-12 * np.abs(de).max())
    gray = np.allclose(de, de[..., :1], rtol=0, atol=1e-12 * np.abs(de).max())
    if same or samples.weights is None:
        d0 = de[0]
        if gray:
            return d0[:, 0].astype(np.float32) @ samples.basis_t, None
        return None, (d0.T.astype(np.float32) @ samples.basis_t).T  # fresh, writable (P, 3) view
    if gray:
        c = _blend(de[..., 0], samples.weights)  # (P, 9)
        return np.einsum("pk,kp->p", c, samples.basis_t), None
    c = _blend(de, samples.weights)  # (P, 9, 3)
    return None, np.einsum("pkc,kp->pc", c, samples.basis_t)


def _light_transfer(light, samples: Samples, exact: bool) -> np.ndarray:
    """(P,) float32 unshadowed irradiance of a light of unit ``rgb``."""
    if light.kind == "point":
        if samples.points is None:
            raise ValueError("a point light needs the samples' positions (Samples.points)")
        # visibility.point_irradiance in float32, on the samples' coordinate rows (5x its speed at 640 x 480)
        c = np.asarray(light.position, np.float32)
        p = samples.points
        tx, ty, tz = c[0] - p[:, 0], c[1] - p[:, 1], c[2] - p[:, 2]
        nx, ny, nz = samples.normals_t
        d2 = tx * tx
        d2 += ty * ty
        d2 += tz * tz
        np.maximum(d2, np.float32(1e-12), out=d2)
        dot = nx * tx
        dot += ny * ty
        dot += nz * tz
        np.maximum(dot, 0.0, out=dot)
        d2 *= np.sqrt(d2)
        dot /= d2
        return dot
    if exact:
        nx, ny, nz = samples.normals_t
        d = light.direction
        mu = nx * np.float32(d[0])
        mu += ny * np.float32(d[1])
        mu += nz * np.float32(d[2])
        return _lookup_table(_env.cap_irradiance(_MU_TABLE, light.radius_deg), mu)
    return (_BANDS * light.sh).astype(np.float32) @ samples.basis_t  # band-2 irradiance of the unit cap


def _base_shading(state: LightingState, samples: Samples) -> np.ndarray:
    """(P, C) base shading; a view of ``samples.shading`` (never written to: every step makes a new array)."""
    if samples.shading is not None:
        return samples.shading[:, None]
    g, c = _sh_irradiance(_BANDS[None, :, None] * state.environments0, samples)
    return g[:, None] if g is not None else c


# --- holes: the shading change inpainted from the surrounding samples ------------------------------


def _same_object_cached(fill, key, obj, make):
    """``fill.cached`` for a value derived from ``obj`` (an array, keyed by its id): rebuilt if the id was reused."""
    got = fill.cached(key, lambda: (obj, make()))
    if got[0] is not obj:
        fill._cache.pop(key, None)
        got = fill.cached(key, lambda: (obj, make()))
    return got[1]


class _HoleStep:
    """One :class:`ShadeStep`'s ratio ``gain + Delta / S_in`` at the hole samples (:mod:`geo_relight.inpaint`).

    The first step starts from the base shading, which never changes: its
    fields (the nine SH basis functions times the detail, each light's
    transfer) are inpainted once and cached in the :class:`HoleFill`; a
    later step (after a gamma) inpaints its whole ``Delta`` in one solve.
    """

    def __init__(self, fill, samples: Samples, s_in: np.ndarray, first: bool, detail):
        self.fill, self.samples, self.first, self.detail = fill, samples, first, detail
        known = fill.known.reshape(-1)
        self.known = known

        def den_of(s):
            eps = fill.config.eps * np.maximum(s[known].mean(axis=0), 1e-12)
            den = np.maximum(s, eps.astype(np.float32))
            return den, den[known].sum(axis=0, dtype=np.float64)

        if first:
            self.den, self.wsum = _same_object_cached(fill, ("base",), samples.shading, lambda: den_of(s_in))
        else:
            self.den, self.wsum = den_of(s_in)
        self.ratio = None  # (N, C) inpainted Delta / S_in so far
        self.delta = None  # (P, C) Delta still to inpaint (later steps)

    def _add(self, r):
        self.ratio = r if self.ratio is None else self.ratio + r

    def _fill(self, field_num, field_den):
        """Inpaint ``field_num / field_den``, its far value ``sum_K field_num / sum_K S_in``."""
        num = np.asarray(field_num, np.float32)
        avg = num[self.known].sum(axis=0, dtype=np.float64) / self.wsum
        return self.fill.fill(num / field_den, avg)

    def sh(self, de: np.ndarray, gray, col, uniform: bool):
        """The SH change ``de`` (K, 9, 3) irradiance, rendered as ``gray`` (P,) or ``col`` (P, 3) (detail applied)."""
        if self.first and uniform:
            d = self.detail

            def fields():
                b = self.samples.basis_t.T  # (P, 9)
                num = b if d is None else b * d[:, None]
                return np.ascontiguousarray(self._fill(num, self.den).T)  # (9, N)

            mt = _same_object_cached(self.fill, ("sh", id(d)), d, fields)
            coef = (de[0][:, :1] if gray is not None else de[0]).astype(np.float32)  # (9, C)
            # nine scaled rows rather than an (N, 9) @ (9, C) product: BLAS is slow on that shape on a busy host
            r = mt[0][:, None] * coef[0]
            for k in range(1, 9):
                r += mt[k][:, None] * coef[k]
            self._add(r)
        else:
            self._later(gray[:, None] if gray is not None else col)

    def light(self, light, e: np.ndarray, scale: np.ndarray, visibility, exact: bool):
        """A light's gray irradiance ``e`` (P,) (visibility and detail applied) times its ``scale`` (3,)."""
        c = scale[:1] if np.all(scale == scale[0]) else scale  # gray lights keep a gray shading
        c = c.astype(np.float32)[None, :]
        if self.first:
            key = ("light",) + light_key_of(light) + (bool(exact), visibility, id(self.detail))
            r = _same_object_cached(self.fill, key, self.detail, lambda: self._fill(e, self.den[:, 0]))
            mr = self.fill.margin_rows
            if light.kind == "point" and len(mr):
                # a point light's inverse-square fall-off changes too fast to interpolate across the margin
                # (its hot spot next to a hole was lost): the margin's pixels, which have depth, keep their own
                r = r.copy()
                hm = self.fill.holes[mr]
                r[mr] = e[hm] / self.den[hm, 0]
            self._add(r[:, None] * c)
        else:
            self._later(e[:, None] * c)

    def _later(self, delta):
        self.delta = delta.astype(np.float32) if self.delta is None else self.delta + delta

    def apply(self, s: np.ndarray, s_in: np.ndarray, gain: float) -> np.ndarray:
        """``s`` with its hole rows replaced by ``S_in * (gain + ratio)``; ``s`` is a fresh array."""
        if self.delta is not None:
            self._add(self._fill(self.delta, self.den))
        h = self.fill.holes
        r = np.float32(gain) if self.ratio is None else np.float32(gain) + self.ratio
        vals = s_in[h] * r
        if vals.shape[1] != s.shape[1]:
            vals = np.broadcast_to(vals, (len(h), s.shape[1]))
        s[h] = vals
        return s


def render_shading(
    state: LightingState,
    samples: Samples,
    *,
    model: str = "additive",
    visibility: Callable[[Light], np.ndarray] | None = None,
    exact_lights: bool = True,
    gamma_reference: Sequence[float] | None = None,
) -> Shading:
    """Render a lighting state at every sample: the edited shading (see the module Notes).

    Parameters
    ----------
    state : LightingState
        From :func:`compile_edits`; its ``K`` must match ``samples.weights``
        (or be 1).
    samples : Samples
    model : {'additive', 'paper'}
        ``D = 1`` or ``D = samples.detail`` (eq. 30).
    visibility : callable, optional
        ``visibility(light) -> (P,) float`` in [0, 1] for a
        :class:`CapLight` or :class:`PointLight` at these samples, e.g. a
        :class:`geo_relight.visibility.ShadowCache` (image pixels) or
        ``ShadowCache.for_points(points, normals)`` (arbitrary points).
        None: no cast shadows.
    exact_lights : bool
        Shade caps with their exact irradiance ``E_cap(n . d)`` (a 1-D
        table per light); False: their band-2 truncation ``B A_l w``, which
        without ``visibility`` is folded into the SH change (the paper's
        eq. 30 for a painted light).
    gamma_reference : sequence of float, optional
        ``S_ref`` of each gamma step; default: the 99th percentile over the
        valid samples, computed here.

    Returns
    -------
    Shading
        ``shading (P, C)`` float32 and the gamma references used.
    """
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    k = state.n_lightings
    if k > 1 and (samples.weights is None or samples.weights.shape[1] != k):
        got = None if samples.weights is None else samples.weights.shape
        raise ValueError(f"the state has {k} local lightings: samples.weights must have shape (P, {k}), got {got}")
    n_gamma = sum(isinstance(s, GammaStep) for s in state.steps)
    if gamma_reference is not None and len(gamma_reference) != n_gamma:
        raise ValueError(f"gamma_reference must hold {n_gamma} values (one per gamma edit), got {len(gamma_reference)}")
    detail = samples.detail if model == "paper" else None
    fill = samples.holes if samples.holes is not None and samples.holes.size else None
    if fill is not None and (samples.shading is None or fill.known.size != samples.size):
        raise ValueError(f"samples.holes is for {fill.known.size} pixels with a base shading; the samples have "
                         f"{samples.size}{' and no shading' if samples.shading is None else ''}")
    s = base = _base_shading(state, samples)
    refs: list[float] = []
    for step in state.steps:
        if isinstance(step, GammaStep):
            if gamma_reference is not None:
                s_ref = float(gamma_reference[len(refs)])
            else:
                gray = s.mean(axis=-1)
                v = samples.valid
                s_ref = float(np.percentile(gray[v], 99)) if v is not None and v.any() else 0.0
            refs.append(s_ref)
            if s_ref > 0:
                s = (s_ref * np.power(np.maximum(s, 0.0) / s_ref, step.gamma)).astype(np.float32)
            else:
                log.warning("gamma: shading has no positive value; gamma skipped")
            continue
        if step.is_identity:
            continue
        s_in = s
        holes = None if fill is None else _HoleStep(fill, samples, s_in, s_in is base, detail)
        if step.gain != 1.0:
            s = s * np.float32(step.gain)
        de = _BANDS[None, :, None] * step.sh_delta
        lights = list(step.lights)
        if not exact_lights and visibility is None:  # band-2 caps are part of the SH change
            caps = [lt for lt in lights if lt.kind == "cap"]
            lights = [lt for lt in lights if lt.kind != "cap"]
            for lt in caps:
                de = de + (_BANDS[:, None] * np.outer(lt.sh, lt.rgb))[None]
        gray, col = _sh_irradiance(de, samples)
        if detail is not None:
            gray = None if gray is None else gray * detail
            col = None if col is None else col * detail[:, None]
        if holes is not None and (gray is not None or col is not None):
            holes.sh(de, gray, col, uniform=_uniform(de))
        for lt in lights:
            e = _light_transfer(lt, samples, exact_lights)
            if visibility is not None:
                e *= np.asarray(visibility(lt), dtype=np.float32).reshape(-1)
            if detail is not None:
                e *= detail  # before the colour broadcast: one channel of work
            scale = np.asarray(lt.rgb)
            if holes is not None:
                holes.light(lt, e, scale, visibility, exact_lights)
            if np.all(scale == scale[0]):
                e *= np.float32(scale[0])
                gray = e if gray is None else gray + e
            else:
                c = e[:, None] * scale.astype(np.float32)[None, :]
                col = c if col is None else col + c
        if gray is not None:
            s = s + gray[:, None]
        if col is not None:  # col is a fresh (P, 3) array: accumulate into it
            s = np.add(col, s, out=col)
        if holes is not None:
            if s is s_in:
                s = s.copy()
            s = holes.apply(s, s_in, step.gain)
    if s is base:
        s = s.copy()  # the caller owns the result (the relighter clips it in place)
    return Shading(np.ascontiguousarray(s, dtype=np.float32), tuple(refs))
