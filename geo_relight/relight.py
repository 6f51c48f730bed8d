"""Lighting estimation and global relighting with SH lighting (Bao et al. 2022, §3.3).

Lighting estimation (eqs. 23-28): the gray shading ``S`` is fitted with SH
irradiance on the (refined) normals, ``S(p) ~ A h`` (eqs. 25-27, robust), and
the rest is the lighting-detail map ``L = S / SH`` (eq. 28), so that
``S = L * SH`` (eq. 23).

Global relighting (eq. 30): the environment radiance (``L_lm = E_lm / A_l``,
the map the user edits) is changed by a list of edits
(:func:`geo_relight.envmap.parse_edits`), and the image re-rendered at every
pixel. Two models of how an edit changes the shading:

``'paper'``     ``I' = R * L * SH'`` (eq. 30): the lighting detail (local
                shadows, interreflections, fitting residual) multiplies the
                new SH lighting, so added light is shadowed where the old
                light was.
``'additive'``  ``I' = R * (S + dE) * H``: the irradiance ``dE`` the edit adds
                is added to the shading (what physically happens for a
                distant light that the scene does not occlude).

Both reproduce the input exactly without edits (with ``denoise=False``). The
default is the model the benchmark (``benchmarks/bench_relight.py``, 10
add_light edits, seeds 1-3, 320x240, si-PSNR) finds closer to ground truth
once cast shadows are on (the default): ``'additive'``; in the ``make bench``
run of 2026-12-14 00:38, 33.8 vs 32.1 dB with an oracle decomposition (true
shading) and 30.5 vs 29.6 dB with the real pipeline (both denoised). Without
shadows the real pipeline once slightly preferred ``'paper'`` (23.9 vs 23.9
dB in an early version; 29.6 vs 29.1 dB for additive now): the paper
model's increment ``R L dSH H = I dSH / SH``
depends only on the input, the normals and the smooth SH fit, while the
additive increment ``R dE H = I dE / S`` inherits every error of ``S``; with
visibility applied to ``dE`` the additive form is the physically right one.

Cast shadows (``Relighter(depth=..., intrinsics=..., cast_shadows=True)``,
the default when the depth is given): both models multiply the added
irradiance ``dE`` of an ``add_light`` by the cap's visibility through the
depth mesh, so surfaces behind furniture stay dark. The caster is the grid
mesh cut at depth jumps, without the room shell (the light is distant and
outside the room: floor, walls and ceiling must not occlude it), rays up to
``shadow_max_distance`` = 2 m. On the benchmark (10 add_light edits, seeds 1-3,
320x240) shadows raised si-PSNR with the oracle decomposition from 29.5 to
30.5 dB (additive) and 29.1 to 29.4 dB (paper), with the real pipeline from
23.7 to 24.3 dB (additive) and 23.7 to 24.2 dB (paper). Measured and rejected:
a rubber sheet across silhouettes (objects reach back to the wall: -1.0 to
-1.2 dB against the cut mesh on the oracle) and keeping the shell (worse than
no shadows: floor next to a wall, ceiling above everything).

Denoising (``Relighter(denoise=...)``, on by default; an extension): a dim
photo's sensor noise sits in ``R``, and relighting multiplies it by the new
shading. The relighter renders with ``R * D(I) / I``, ``D`` the NL-means of
:func:`geo_relight.denoise.denoise` (computed once, on the first render),
so the unedited render is the denoised photo; ``render(..., denoise=False)``
keeps the photo's own noise (and gives the input back exactly without edits).

References
----------
Bao, Z., Fu, G., Duan, L., Xiao, C., 2022. Interactive lighting editing system
for single indoor low-light scene images with corresponding depth maps.
Visual Informatics.
Ramamoorthi, R., Hanrahan, P., 2001. An efficient representation for
irradiance environment maps. SIGGRAPH.
Green, R., 2003. Spherical harmonic lighting: the gritty details. GDC.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from geo_relight import denoise as _dn
from geo_relight import envmap as _env
from geo_relight import sh as _sh
from geo_relight.geometry import fill_nearest
from geo_relight.visibility import ShadowCache, cap_samples
from geo_relight.visibility import cap_visibility as light_visibility

__all__ = [
    "DEFAULT_MODEL",
    "DEFAULT_CAST_SHADOWS",
    "MODELS",
    "LightingConfig",
    "Lighting",
    "estimate_lighting",
    "fill_normals",
    "cap_samples",
    "light_visibility",
    "Relighter",
]

log = logging.getLogger(__name__)

MODELS = ("additive", "paper")
#: Default relighting model, chosen by the ground-truth benchmark (see the module docstring).
DEFAULT_MODEL = "additive"
_Y00 = 0.5 / math.sqrt(math.pi)
_MU_TABLE = np.linspace(-1.0, 1.0, 8193)  # cos(normal, light) samples of the exact cap irradiance


def _lookup_table(table: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """Nearest sample of a table on :data:`_MU_TABLE` (step 2.4e-4 in cos), float32; 20x np.interp's speed."""
    half = np.float32((len(_MU_TABLE) - 1) / 2)
    i = (mu * half + (half + np.float32(0.5))).astype(np.int32)
    np.clip(i, 0, len(_MU_TABLE) - 1, out=i)
    return table.astype(np.float32)[i]


#: Default of ``Relighter(cast_shadows=...)`` when depth and intrinsics are given: on, because it
#: raised si-PSNR for both models and both decompositions on the benchmark (module docstring).
DEFAULT_CAST_SHADOWS = True


@dataclass(frozen=True)
class LightingConfig:
    """Parameters of the lighting estimation (Bao et al. 2022, eqs. 23-28).

    Attributes
    ----------
    order : int
        SH band limit of the fit (eq. 24: ``N = (order+1)^2`` basis functions).
        Default 2 (nine coefficients, the environment's order). Bands above 2
        are fitted but cannot become radiance (``A_3 = 0``): their part of the
        shading stays in the lighting detail ``L``.
    robust : bool
        Huber-reweighted least squares for eq. 26 (instead of the plain
        normal equations, eq. 27) so shadows, highlights and bad normals do not
        drag the lighting.
    n_iter : int
        IRLS iterations when ``robust``.
    huber_k : float
        Huber threshold in units of the robust residual scale (1.4826 MAD).
    detail_eps : float
        The ``epsilon`` of eq. 28 relative to the mean SH shading over valid
        pixels: ``L = S / max(A h, eps)``, ``eps = detail_eps * mean(A h)``.
        A floor (rather than the paper's offset) leaves well-fitted pixels
        unbiased (``L = S / SH``) while dim or badly fitted pixels
        (``SH <= eps``, including negative extrapolated SH) get
        ``L <= S / eps``.
    detail_max : float
        Upper clip of ``L`` (dimensionless), a second guard against pixels
        whose shading the SH does not explain at all.
    """

    order: int = 2
    robust: bool = True
    n_iter: int = 8
    huber_k: float = 1.345
    detail_eps: float = 0.05
    detail_max: float = 10.0

    def __post_init__(self):
        if int(self.order) != self.order or self.order < 0:
            raise ValueError(f"order must be an integer >= 0, got {self.order!r}")
        if int(self.n_iter) != self.n_iter or self.n_iter < 1:
            raise ValueError(f"n_iter must be an integer >= 1, got {self.n_iter!r}")
        for name in ("huber_k", "detail_eps", "detail_max"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")


class Lighting(NamedTuple):
    """Result of :func:`estimate_lighting`.

    Attributes
    ----------
    irradiance : ((order+1)**2,) float64
        Gray irradiance coefficients ``h = E_lm`` (eqs. 26-27).
    detail : (H, W) float32
        Lighting-detail map ``L = S / max(SH, eps)`` (eq. 28), clipped to
        ``[0, detail_max]``.
    sh_image : (H, W) float32
        SH lighting map ``SH = A h`` (eq. 24) of bands <= 2, not clipped.
    """

    irradiance: np.ndarray
    detail: np.ndarray
    sh_image: np.ndarray


def _check_normals_mask(normals, mask, shape):
    n = np.asarray(normals, dtype=np.float32)
    if n.shape != tuple(shape) + (3,):
        raise ValueError(f"normals must have shape {tuple(shape) + (3,)}, got {n.shape}")
    m = np.asarray(mask)
    if m.shape != tuple(shape):
        raise ValueError(f"mask must have shape {tuple(shape)}, got {m.shape}")
    valid = m.astype(bool) & (np.linalg.norm(n, axis=-1) > 0.5) & np.all(np.isfinite(n), axis=-1)
    return n, valid


def fill_normals(normals: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Give every invalid pixel the normal of its nearest valid pixel.

    Parameters
    ----------
    normals : (H, W, 3) float
    valid : (H, W) bool

    Returns
    -------
    filled : (H, W, 3) float32
        Equal to ``normals`` where valid. This is how pixels without depth are
        relit: with the edit's irradiance at the nearest valid surface, so
        edits stay continuous across depth holes.
    """
    v = np.asarray(valid, dtype=bool)
    if not v.any():
        raise ValueError("no valid normal to fill from (mask is empty)")
    return fill_nearest(v, np.asarray(normals, dtype=np.float32))[0]


def estimate_lighting(
    shading: np.ndarray,
    normals: np.ndarray,
    mask: np.ndarray,
    config: LightingConfig = LightingConfig(),  # noqa: B008 - frozen, immutable default
) -> Lighting:
    """Fit SH lighting to a shading image and split off the lighting detail (eqs. 23-28).

    Parameters
    ----------
    shading : (H, W) float
        Gray shading (irradiance) ``S`` from the intrinsic decomposition.
    normals : (H, W, 3) float
        Unit normals of the (refined) depth, camera frame, zero where invalid.
    mask : (H, W) bool
        Valid pixels (depth present). Only valid pixels with a normal enter the
        fit.
    config : LightingConfig

    Returns
    -------
    Lighting
        ``irradiance`` h, ``detail`` L and ``sh_image`` SH.

    Notes
    -----
    With ``A`` the SH basis at the valid pixels' normals (eq. 25),
    ``h = argmin_h ||S - A h||`` (eq. 26; eq. 27 is the unweighted solution,
    here Huber-IRLS when ``config.robust``), ``SH = A h`` (eq. 24, bands <= 2)
    and ``L = S / max(SH, eps)`` (eq. 28 with ``eps`` as a floor, see
    :class:`LightingConfig`). Pixels outside the mask use the nearest valid
    normal (:func:`fill_normals`), so ``L`` and ``SH`` are defined everywhere
    and ``S = L * SH`` wherever ``SH >= eps`` and ``L`` is not clipped.

    References
    ----------
    Bao et al. 2022, §3.3; Ramamoorthi & Hanrahan 2001.
    """
    s = np.asarray(shading, dtype=np.float32)
    if s.ndim != 2:
        raise ValueError(f"shading must be a gray (H, W) image, got shape {s.shape}")
    n, valid = _check_normals_mask(normals, mask, s.shape)
    valid &= np.isfinite(s)
    h = _sh.fit_sh(s, n, valid, order=config.order, robust=config.robust, n_iter=config.n_iter,
                   huber_k=config.huber_k)
    k = min(9, h.shape[0])
    filled = fill_normals(n, valid)
    sh_img = (_sh.sh_basis(filled, _sh.order_of(k)) @ h[:k]).astype(np.float32)
    mean_sh = float(np.mean(sh_img[valid]))
    if mean_sh <= 0:
        raise ValueError(
            f"the fitted SH shading has mean {mean_sh:.3g} <= 0 over the valid pixels: "
            "is the shading all zero or the normals flipped (they must face the camera)?"
        )
    eps = config.detail_eps * mean_sh
    s_f = np.where(np.isfinite(s), s, 0.0)
    detail = np.clip(s_f / np.maximum(sh_img, eps), 0.0, config.detail_max).astype(np.float32)
    log.debug("lighting: order %d, eps %.3g, detail range [%.3g, %.3g]", config.order, eps,
              float(detail.min()), float(detail.max()))
    return Lighting(np.asarray(h, dtype=np.float64), detail, sh_img)


class Relighter:
    """Global relighting of one image under edited SH lighting (Bao et al. 2022, eq. 30).

    Parameters
    ----------
    reflectance : (H, W, 3) float
        Linear reflectance ``R`` (absorbs 1/pi).
    shading : (H, W) float
        Gray shading ``S`` (irradiance) with ``I = R * S * shadow``.
    detail : (H, W) float
        Lighting detail ``L`` of :func:`estimate_lighting` (used by
        ``model='paper'``).
    normals : (H, W, 3) float
        Unit normals (camera frame), zero where invalid.
    mask : (H, W) bool
        Valid pixels; the others are relit with the nearest valid normal
        (:func:`fill_normals`).
    irradiance : (n,) float
        Fitted gray irradiance ``E_lm`` (n >= 9; bands above 2 are ignored).
    shadow : (H, W) float, optional
        Multiplies the output (default ones).
    envmap_exposure : float, optional
        Exposure of the PNG exports that ``envmap`` edits re-import (the value
        kept in ``scene.json``). Default: :func:`geo_relight.envmap.default_exposure`
        of the unedited environment, which is what an export of it used.
    envmap_method : {'texel', 'samples'}
        Projection of re-imported maps (:func:`geo_relight.envmap.import_envmap`).
    default_model : {'additive', 'paper'}, optional
        Model used when :meth:`render` gets none (default :data:`DEFAULT_MODEL`).
    exact_lights : bool
        Shade ``add_light`` caps with their exact (unoccluded) irradiance
        :func:`geo_relight.envmap.cap_irradiance` (32 Legendre bands, a
        1-D table per light) instead of its band-2 truncation (eq. 24), which
        is off by 5-8 % of the peak for caps of 5-20 degrees and rings below
        zero on the far side (an added light darkened back-facing pixels by
        3.5 % in the tests). On by default for that reason; on the synthetic
        benchmark it changed si-PSNR by only -0.3 to +0.3 dB (cast shadows
        dominate the error) and costs ~3 ms per light at 640 x 480. The
        environment (:meth:`environment`, ``m`` of later edits) stays order 2
        either way.
    depth : (H, W) float, optional
        The (refined) depth in metres, 0 where missing, that casts the
        shadows of added lights. Needs ``intrinsics``; without both, shadows
        are off.
    intrinsics : geo_relight.camera.Intrinsics, optional
        Pinhole intrinsics of ``depth`` (its size must be the image's).
    cast_shadows : bool, optional
        Default of :meth:`render`'s ``cast_shadows``: shade each ``add_light``
        with its visibility through the depth mesh (:meth:`visibility`).
        Default :data:`DEFAULT_CAST_SHADOWS` when ``depth`` is given, else
        False; ``True`` without ``depth`` is a ValueError.
    shadow_samples : int
        Directions per light of :func:`cap_samples` (rays per pixel), >= 1.
    shadow_max_distance : float
        Occluders farther than this along a shadow ray (metres) are ignored.
        The room shell is removed from the caster already; this also keeps
        undetected walls from shadowing their neighbourhood.
    denoise : float
        NL-means strength (:func:`geo_relight.denoise.denoise`, ``h`` in units
        of the image's estimated noise) of the reflectance that
        :meth:`render` uses by default; 0 renders with ``R`` as given.
        Default :data:`geo_relight.denoise.DEFAULT_STRENGTH`.

    Notes
    -----
    The state while applying edits in order is the environment radiance
    ``Lenv`` (9, 3) and the shading ``S`` (H, W, 3). An environment change
    ``dL`` adds ``dS = D * (B @ (A_l dL))`` with ``B`` the (H W, 9) SH basis at
    the normals, precomputed here, and ``D = L`` (paper) or 1 (additive):

    * ``add_light``: ``dL = k m color w_lm``, ``w_lm`` the soft cap's SH
      (:func:`geo_relight.envmap.cap_sh`), ``m = Lenv_00 Y_00`` (mean of the
      three channels) the current mean radiance; with ``exact_lights`` the
      shading gains ``k m color E_cap(n . d)`` instead of the band-2
      ``B @ (A_l dL)`` (the environment still gets ``dL``);
    * ``remove_light``: ``dL = -P(w Lenv)`` (:func:`geo_relight.envmap.cap_product_sh`);
    * ``exposure``: ``Lenv *= g`` and ``S *= g``;
    * ``gamma``: ``S = S_ref (S / S_ref)^g`` per channel, ``S_ref`` the 99th
      percentile of the gray (channel mean) ``S`` over valid pixels;
      ``Lenv`` unchanged;
    * ``envmap``: ``dL = import(path) - Lenv``; the import keeps what the PNG
      export clipped from the unedited environment (``reference=``), so an
      unedited export changes nothing.

    The output is ``R * max(S, 0) * shadow``, ``R`` denoised by default
    (:meth:`reflectance`). For the paper model
    ``S' = S + L dSH = L SH'`` wherever ``SH >= eps`` (eq. 30).

    Cast shadows (an extension of the paper, which shadows added light only
    through ``L``): with ``cast_shadows`` each ``add_light`` adds
    ``D k m color V(p) E_cap(n . d)`` (``E_cap`` exact or band 2 per
    ``exact_lights``), ``V`` the cosine-weighted visible fraction of the cap
    (:func:`light_visibility`) through a mesh of the depth: holes filled
    (:func:`geo_relight.geometry.fill_depth_holes`), cut at relative depth
    jumps above 5 % (:func:`geo_relight.geometry.depth_to_mesh`), without the
    room shell (large planes with nothing behind them: floor, walls, ceiling;
    the light is distant and outside the room, so only furniture occludes
    it). ``V`` is traced once per ``(direction, radius)`` and cached.
    """

    def __init__(
        self,
        reflectance: np.ndarray,
        shading: np.ndarray,
        detail: np.ndarray,
        normals: np.ndarray,
        mask: np.ndarray,
        irradiance: np.ndarray,
        *,
        shadow: np.ndarray | None = None,
        envmap_exposure: float | None = None,
        envmap_method: str = "texel",
        default_model: str | None = None,
        exact_lights: bool = True,
        depth: np.ndarray | None = None,
        intrinsics=None,
        cast_shadows: bool | None = None,
        shadow_samples: int = 32,
        shadow_max_distance: float = 2.0,
        denoise: float = _dn.DEFAULT_STRENGTH,
    ):
        s = np.asarray(shading, dtype=np.float32)
        if s.ndim != 2:
            raise ValueError(f"shading must be a gray (H, W) image, got shape {s.shape}")
        shape = s.shape
        r = np.asarray(reflectance, dtype=np.float32)
        if r.shape != shape + (3,):
            raise ValueError(f"reflectance must have shape {shape + (3,)}, got {r.shape}")
        d = np.asarray(detail, dtype=np.float32)
        if d.shape != shape:
            raise ValueError(f"detail must have shape {shape}, got {d.shape}")
        h = np.ones(shape, np.float32) if shadow is None else np.asarray(shadow, dtype=np.float32)
        if h.shape != shape:
            raise ValueError(f"shadow must have shape {shape}, got {h.shape}")
        e = np.asarray(irradiance, dtype=np.float64).reshape(-1)
        if e.shape[0] < 9:
            raise ValueError(f"irradiance must have at least 9 coefficients (order 2), got {e.shape[0]}")
        if envmap_method not in ("texel", "samples"):
            raise ValueError(f"envmap_method must be 'texel' or 'samples', got {envmap_method!r}")
        model = DEFAULT_MODEL if default_model is None else default_model
        if model not in MODELS:
            raise ValueError(f"default_model must be one of {MODELS}, got {model!r}")
        n, valid = _check_normals_mask(normals, mask, shape)
        self.shape = shape
        self.valid = valid
        self.default_model = model
        self.envmap_method = envmap_method
        self._rh = r * h[..., None]
        if not (math.isfinite(denoise) and denoise >= 0):
            raise ValueError(f"denoise must be a strength >= 0 (0: off), got {denoise!r}")
        self.denoise = float(denoise)
        self._rh_dn = None  # denoised R * shadow, built on the first render that uses it
        self._s0 = np.where(np.isfinite(s), s, 0.0).astype(np.float32)
        self._s0_flat = self._s0.reshape(-1)
        self._detail = d
        self._detail_flat = d.reshape(-1)
        self._bands = _sh.lambert_bands(2)
        filled = fill_normals(n, valid)
        # (9, H W): coefficient-major, so one edit is a (C, 9) @ (9, H W) product (8 ms at 640 x 480)
        self._basis_t = np.ascontiguousarray(_sh.sh_basis(filled.reshape(-1, 3), 2).T, dtype=np.float32)
        self._normals_t = np.ascontiguousarray(filled.reshape(-1, 3).T, dtype=np.float32)  # (3, H W)
        self.exact_lights = bool(exact_lights)
        self.environment0 = np.repeat(_sh.irradiance_to_radiance(e[:9])[:, None], 3, axis=1)
        self.envmap_exposure = (
            _env.default_exposure(self.environment0) if envmap_exposure is None else float(envmap_exposure)
        )
        if not self.envmap_exposure > 0:
            raise ValueError(f"envmap_exposure must be > 0, got {envmap_exposure!r}")
        self._init_shadows(depth, intrinsics, cast_shadows, shadow_samples, shadow_max_distance)

    def _init_shadows(self, depth, intrinsics, cast_shadows, shadow_samples, shadow_max_distance):
        if (depth is None) != (intrinsics is None):
            raise ValueError("depth and intrinsics must be given together (both or neither), got "
                             f"depth={'None' if depth is None else 'array'}, intrinsics={intrinsics!r}")
        if depth is not None:
            z = np.asarray(depth, dtype=np.float32)
            if z.shape != self.shape:
                raise ValueError(f"depth must have shape {self.shape}, got {z.shape}")
            size = (int(intrinsics.width), int(intrinsics.height))
            if size != (self.shape[1], self.shape[0]):
                raise ValueError(f"intrinsics are for {size[0]}x{size[1]} but the image is "
                                 f"{self.shape[1]}x{self.shape[0]}")
            zvalid = self.valid & np.isfinite(z) & (z > 0)
            if not zvalid.any():
                raise ValueError("depth has no valid pixel inside the mask: cannot cast shadows")
            self._depth = np.where(zvalid, z, 0.0).astype(np.float32)
            self._depth_valid = zvalid
        else:
            self._depth = self._depth_valid = None
        self._intrinsics = intrinsics
        if cast_shadows is None:
            cast_shadows = DEFAULT_CAST_SHADOWS and depth is not None
        elif cast_shadows and depth is None:
            raise ValueError("cast_shadows=True needs depth= and intrinsics= (the geometry that casts them)")
        self.cast_shadows = bool(cast_shadows)
        if int(shadow_samples) != shadow_samples or shadow_samples < 1:
            raise ValueError(f"shadow_samples must be an integer >= 1, got {shadow_samples!r}")
        if not (math.isfinite(shadow_max_distance) and shadow_max_distance > 0):
            raise ValueError(f"shadow_max_distance must be a positive number of metres, got {shadow_max_distance!r}")
        self.shadow_samples = int(shadow_samples)
        self.shadow_max_distance = float(shadow_max_distance)
        # the depth mesh as occluder, one cached visibility per light (built on the first shadowed render)
        self.shadows = None if self._depth is None else ShadowCache(
            self._depth, self._depth_valid, intrinsics, self._normals_t.T, cap_samples_n=self.shadow_samples,
            max_distance=self.shadow_max_distance)

    def visibility(self, direction, radius_deg: float) -> np.ndarray:
        """Cast-shadow visibility of a distant soft cap light at every pixel (cached).

        Parameters
        ----------
        direction : (3,) float
            Toward the light, camera frame (normalised here).
        radius_deg : float

        Returns
        -------
        visibility : (H, W) float32
            :func:`geo_relight.visibility.cap_visibility` of the depth mesh
            (holes filled, cut at depth jumps, room shell removed; see the
            class Notes), ``shadow_samples`` directions, occluders within
            ``shadow_max_distance`` metres. Read-only; cached by
            ``(direction, radius_deg)`` in :attr:`shadows`. The first call
            also builds the mesh (about 1 s at 640 x 480); each new light
            traces ``shadow_samples`` rays per lit pixel (3-4 s at 640 x 480
            with 32 on a loaded 2-core machine).
        """
        if self.shadows is None:
            raise ValueError("this Relighter has no depth: pass depth= and intrinsics= to cast shadows")
        return self.shadows.cap(direction, float(radius_deg)).reshape(self.shape)

    # ---- the edit machine -----------------------------------------------------------------------

    def _delta_env(self, op, env: np.ndarray, index: int) -> np.ndarray | None:
        """Radiance change (9, 3) of an environment edit, or None for a non-environment edit."""
        if isinstance(op, _env.AddLight):
            m = max(float(np.mean(env[0])) * _Y00, 0.0)
            w = _env.cap_sh(op.direction, op.radius_deg, order=2)
            return (op.intensity * m) * w[:, None] * np.asarray(op.color)[None, :]
        if isinstance(op, _env.RemoveLight):
            return -_env.cap_product_sh(env, op.direction, op.radius_deg)
        if isinstance(op, _env.EnvMap):
            try:
                new = _env.import_envmap(op.path, exposure=self.envmap_exposure, method=self.envmap_method,
                                         order=2, reference=self.environment0)
            except ValueError as exc:
                raise ValueError(f"edit {index} (envmap): {exc}") from None
            return new - env
        return None

    def reflectance(self, denoise: bool | None = None) -> np.ndarray:
        """The ``R * shadow`` that :meth:`render` multiplies the shading with (read-only).

        ``denoise`` (default: ``self.denoise > 0``) gives ``R H D(I) / I``
        with ``I = R H S`` the input and ``D`` :func:`geo_relight.denoise.denoise`
        at strength ``self.denoise`` (:data:`geo_relight.denoise.DEFAULT_STRENGTH`
        when that is 0 and ``denoise=True`` is asked for); the ratio is
        clipped to [0.1, 10] and its denominator and numerator get ``1e-4``
        of the 99th percentile of ``I``, so black pixels stay finite.
        Computed once (0.3-0.6 s at 640 x 480 on 2 cores).
        """
        use = self.denoise > 0 if denoise is None else bool(denoise)
        if not use:
            return self._rh
        if self._rh_dn is None:
            img = self._rh * np.maximum(self._s0, 0.0)[..., None]
            eps = np.float32(1e-4 * max(float(np.percentile(img, 99)), 1e-12))
            strength = self.denoise if self.denoise > 0 else _dn.DEFAULT_STRENGTH
            ratio = (_dn.denoise(img, strength=strength) + eps) / (img + eps)
            self._rh_dn = (self._rh * np.clip(ratio, 0.1, 10.0)).astype(np.float32)
            self._rh_dn.setflags(write=False)
        return self._rh_dn

    def _run(self, edits, base_dir, model: str | None, image: bool, shadows: bool | None = None,
             denoise: bool | None = None):
        model = self.default_model if model is None else model
        if model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, got {model!r}")
        shadows = self.cast_shadows if shadows is None else bool(shadows)
        if shadows and self._depth is None:
            raise ValueError("cast_shadows=True needs a Relighter built with depth= and intrinsics=")
        shadows = shadows and image
        ops = _env.parse_edits(edits, base_dir=base_dir)
        env = self.environment0.copy()
        s = None  # (H, W, C) shading, C = 1 while gray; materialised on the first edit that needs it
        pending = np.zeros((9, 3))  # radiance change not yet shaded
        lights: list[list] = []  # add_light caps shaded one by one: [direction, radius, (3,) radiance scale]
        dirty = False

        def flush(s):
            nonlocal pending, dirty, lights
            if not dirty:
                return s
            gray = col = None  # irradiance change, (H W,) gray and (H W, 3) colored parts
            if np.any(pending):
                de = self._bands[:, None] * pending
                if np.allclose(de, de[:, :1], rtol=0, atol=1e-12 * np.abs(de).max()):
                    gray = de[:, 0].astype(np.float32) @ self._basis_t  # gray edit: one channel
                else:
                    col = (de.T.astype(np.float32) @ self._basis_t).T  # fresh, writable (H W, 3) view
                if model == "paper":
                    gray = None if gray is None else gray * self._detail_flat
                    col = None if col is None else col * self._detail_flat[:, None]
            nx, ny, nz = self._normals_t
            for d, radius, scale in lights:
                if self.exact_lights:
                    mu = nx * np.float32(d[0])
                    mu += ny * np.float32(d[1])
                    mu += nz * np.float32(d[2])
                    e = _lookup_table(_env.cap_irradiance(_MU_TABLE, radius), mu)
                else:  # band-2 irradiance of the unit cap (only reached with shadows)
                    e = (self._bands * _env.cap_sh(d, radius, order=2)).astype(np.float32) @ self._basis_t
                if shadows:
                    e *= self.visibility(d, radius).reshape(-1)
                if model == "paper":
                    e *= self._detail_flat  # before the colour broadcast: one channel of work
                if np.all(scale == scale[0]):
                    e *= np.float32(scale[0])
                    gray = e if gray is None else gray + e
                else:
                    c = e[:, None] * scale.astype(np.float32)[None, :]
                    col = c if col is None else col + c
            if gray is None and col is None:  # nothing changed the shading
                pending, lights, dirty = np.zeros((9, 3)), [], False
                return s
            base = self._s0_flat[:, None] if s is None else s.reshape(-1, s.shape[-1])
            if gray is not None:
                base = base + gray[:, None]
            if col is not None:  # col is a fresh (H W, 3) array: accumulate into it
                base = np.add(col, base, out=col) if base.shape[-1] in (1, 3) else base + col
            s = base.reshape(self.shape + (base.shape[-1],))
            pending = np.zeros((9, 3))
            lights = []
            dirty = False
            return s

        for i, op in enumerate(ops):
            dl = self._delta_env(op, env, i)
            if dl is not None:
                env = env + dl
                if (self.exact_lights or shadows) and isinstance(op, _env.AddLight):
                    scale = dl[0] / (_env.cap_sh(op.direction, op.radius_deg, order=0)[0] or 1.0)
                    lights.append([op.direction, op.radius_deg, scale])
                else:
                    pending += dl
                dirty = True
                continue
            if isinstance(op, _env.Exposure):
                env = env * op.gain
                pending *= op.gain
                for light in lights:
                    light[2] = light[2] * op.gain
                if image:
                    s = (self._s0[..., None] if s is None else s) * np.float32(op.gain)
            elif isinstance(op, _env.Gamma) and image:
                s = flush(s)
                if s is None:
                    s = self._s0[..., None].copy()
                gray = s.mean(axis=-1)
                s_ref = float(np.percentile(gray[self.valid], 99)) if self.valid.any() else 0.0
                if s_ref > 0:
                    s = (s_ref * np.power(np.maximum(s, 0.0) / s_ref, op.gamma)).astype(np.float32)
                else:
                    log.warning("edit %d (gamma): shading has no positive value; gamma skipped", i)
        if not image:
            return env
        s = flush(s)
        rh = self.reflectance(denoise)
        if s is None:
            return (rh * np.maximum(self._s0, 0.0)[..., None]).astype(np.float32, copy=False)
        np.maximum(s, 0.0, out=s)  # s is a fresh array here
        return (rh * s).astype(np.float32, copy=False)

    # ---- public API -------------------------------------------------------------------------------

    def render(self, edits, *, model: str | None = None, base_dir=None, cast_shadows: bool | None = None,
               denoise: bool | None = None) -> np.ndarray:
        """Relight the image after ``edits`` (global mode, eq. 30).

        Parameters
        ----------
        edits : list of dict / Edit, or path of an edits JSON
            See :func:`geo_relight.envmap.parse_edits`; ``[]`` gives the input
            back (``R * S * shadow``; denoised unless ``denoise=False``).
        model : {'additive', 'paper'}, optional
            Default ``self.default_model``.
        base_dir : path-like, optional
            Folder for relative ``envmap`` paths (default: the edits file's
            folder when a path is given).
        cast_shadows : bool, optional
            Shadow ``add_light`` edits by the depth mesh (see
            :meth:`visibility`); default ``self.cast_shadows``. ``True``
            needs a Relighter built with ``depth`` and ``intrinsics``.
        denoise : bool, optional
            Render with the denoised reflectance (:meth:`reflectance`);
            default ``self.denoise > 0``.

        Returns
        -------
        image : (H, W, 3) float32
            Linear RGB.
        """
        return self._run(edits, base_dir, model, image=True, shadows=cast_shadows, denoise=denoise)

    def environment(self, edits, base_dir=None) -> np.ndarray:
        """Radiance SH (9, 3) of the environment after ``edits`` (camera frame).

        ``gamma`` edits act on the shading only and leave it unchanged.
        """
        return self._run(edits, base_dir, None, image=False)
