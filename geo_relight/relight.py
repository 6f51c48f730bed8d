"""Relighting an image with SH lighting: global and local mode (Bao et al. 2022, §3.3).

Lighting estimation (eqs. 23-28) lives in :mod:`geo_relight.lighting` (its
names are re-exported here): the gray shading ``S`` is fitted with SH
irradiance on the (refined) normals, ``S(p) ~ A h`` (eqs. 25-27, robust), and
the rest is the lighting-detail map ``L = S / SH`` (eq. 28), so that
``S = L * SH`` (eq. 23); per segment, blended, for local mode.

Relighting (eq. 30): the environment radiance (``L_lm = E_lm / A_l``, the map
the user edits) is changed by a list of edits
(:func:`geo_relight.envmap.parse_edits`), compiled into a lighting state
(:func:`geo_relight.render.compile_edits`) and rendered at every pixel
(:func:`geo_relight.render.render_shading`, the one renderer, which also
renders arbitrary 3-D points). ``mode='global'`` edits the one fitted SH;
``mode='local'`` applies the edits on top of every segment's SH
(:class:`geo_relight.lighting.LocalLighting`), and the paper model then uses
the detail against the blended local lighting. ``add_point_light`` edits add
positional lights (inverse square, cosine, shadows through the depth mesh).
Two models of how an edit changes the shading:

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

Holes (``Relighter(inpaint=...)``, on by default; an extension): pixels
without depth have no normal, so copying the nearest valid one relit them as
blocks and smears. They are relit instead by the shading change of the
surrounding surface, the ratio ``S_out / S_in`` of every shading step
interpolated into the hole (:mod:`geo_relight.inpaint`, inside
:func:`geo_relight.render.render_shading`); the input's colour times that
ratio. On the synthetic benchmark (real pipeline, depth removed in blobs
over 10 % of each scene) the blob pixels score within 1.5 dB of the valid
ones (docs/notes/relight_holes_noise.md).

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

import numpy as np

from geo_relight import denoise as _dn
from geo_relight import envmap as _env
from geo_relight import sh as _sh
from geo_relight.inpaint import HoleFill, InpaintConfig
from geo_relight.lighting import (
    Lighting,
    LightingConfig,
    LocalLighting,
    _check_normals_mask,
    estimate_lighting,
    estimate_local_lighting,
    fill_normals,
)
from geo_relight.render import MODELS, LightingState, Samples, Shading, compile_edits, render_shading
from geo_relight.visibility import ShadowCache, cap_samples
from geo_relight.visibility import cap_visibility as light_visibility

__all__ = [
    "DEFAULT_MODEL",
    "DEFAULT_CAST_SHADOWS",
    "DEFAULT_MODE",
    "MODELS",
    "MODES",
    "LightingConfig",
    "Lighting",
    "LocalLighting",
    "estimate_lighting",
    "estimate_local_lighting",
    "fill_normals",
    "cap_samples",
    "light_visibility",
    "LightingState",
    "Samples",
    "Shading",
    "compile_edits",
    "render_shading",
    "Relighter",
]

log = logging.getLogger(__name__)

#: Default relighting model, chosen by the ground-truth benchmark (see the module docstring).
DEFAULT_MODEL = "additive"
#: Lighting the edits apply to: the one global SH, or the per-segment SH blended per pixel.
MODES = ("global", "local")
#: Default of ``Relighter(default_mode=...)`` and ``relight --mode``: global until local measures better
#: (docs/notes/local_lighting.md).
DEFAULT_MODE = "global"

#: Default of ``Relighter(inpaint=...)``: the shading change of pixels without depth is inpainted from the
#: surrounding surface (:mod:`geo_relight.inpaint`); None relights them with the nearest valid normal.
DEFAULT_INPAINT = InpaintConfig()

#: Default of ``Relighter(cast_shadows=...)`` when depth and intrinsics are given: on, because it
#: raised si-PSNR for both models and both decompositions on the benchmark (module docstring).
DEFAULT_CAST_SHADOWS = True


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
        Pixels with depth (and a normal). The others are relit by the
        inpainted shading change of the surrounding surface (``inpaint``;
        :mod:`geo_relight.inpaint`), or with the nearest valid normal
        (:func:`fill_normals`) when ``inpaint=None``.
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
    local : geo_relight.lighting.LocalLighting, optional
        Per-segment SH for ``mode='local'`` (:func:`geo_relight.lighting.estimate_local_lighting`);
        may be set later as :attr:`local`.
    default_mode : {'global', 'local'}, optional
        Mode of :meth:`render` when it gets none (default :data:`DEFAULT_MODE`).
    inpaint : geo_relight.inpaint.InpaintConfig or None
        How pixels without depth are relit (default :data:`DEFAULT_INPAINT`):
        each shading step's ratio ``S_out / S_in`` interpolated from the
        surrounding valid surface, guided by the photo's colours, so they
        keep the input's colour times their neighbourhood's change (no
        blocks of copied normals). :attr:`inpainted` says which pixels.
        None: the nearest valid normal (the behaviour before issue 13).
    cache : geo_relight.cache.ArrayCache, optional
        Where the edit-independent arrays persist between processes (a
        bundle's ``cache/`` folder; :attr:`geo_relight.scene.Scene.relighter`
        passes one for a loaded bundle): the denoised reflectance
        (:meth:`reflectance`) and each light's cast-shadow visibility
        (:class:`geo_relight.visibility.ShadowCache` ``store``). Entries are
        keyed by their settings and a digest of their inputs, so a stale one
        is recomputed. None (default): computed once per Relighter.

    Notes
    -----
    The edits compile into a :class:`geo_relight.render.LightingState`
    (:meth:`lighting_state`) that :func:`geo_relight.render.render_shading`
    renders at the pixels (:meth:`samples`); see :mod:`geo_relight.render`
    for the model. In short, with ``B`` the (H W, 9) SH basis at the normals
    and ``D = L`` (paper) or 1 (additive):

    * ``add_light``: ``dL = k m color w_lm``, ``w_lm`` the soft cap's SH
      (:func:`geo_relight.envmap.cap_sh`), ``m = Lenv_00 Y_00`` (mean of the
      three channels) the current mean radiance; with ``exact_lights`` the
      shading gains ``D k m color E_cap(n . d)`` instead of the band-2
      ``D B (A_l dL)`` (the environment still gets ``dL``);
    * ``remove_light``: ``dL = -P(w Lenv)`` (:func:`geo_relight.envmap.cap_product_sh`);
    * ``exposure``: ``Lenv *= g`` and ``S *= g``;
    * ``gamma``: ``S = S_ref (S / S_ref)^g`` per channel, ``S_ref`` the 99th
      percentile of the gray (channel mean) ``S`` over valid pixels;
      ``Lenv`` unchanged;
    * ``envmap``: ``dL = import(path) - Lenv``; the import keeps what the PNG
      export clipped from the unedited environment (``reference=``), so an
      unedited export changes nothing;
    * ``add_point_light``: ``D k E_bar color V(p) max(0, n.(c - p)) / |c - p|^3``,
      ``E_bar`` = :attr:`mean_irradiance` (the mean fitted irradiance over
      the valid pixels), ``V`` the soft visibility of the light's disk
      (:meth:`geo_relight.visibility.ShadowCache.point`; the whole depth mesh
      occludes: the light is inside the room); ``Lenv`` unchanged.

    In local mode (``mode='local'``, needs ``local``) every segment's
    environment takes the edits (:func:`geo_relight.render.compile_edits`)
    and a pixel blends the changes with its membership weights; ``D`` is the
    local detail ``S / SH_loc``.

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
        local: LocalLighting | None = None,
        default_mode: str | None = None,
        inpaint: InpaintConfig | None = DEFAULT_INPAINT,
        cache=None,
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
        if cache is not None and not all(callable(getattr(cache, m, None)) for m in ("load", "store")):
            raise TypeError(f"cache must have load(name, key) and store(name, key, array) (a "
                            f"geo_relight.cache.ArrayCache), got {type(cache).__name__}")
        self.cache = cache
        self._s0 = np.where(np.isfinite(s), s, 0.0).astype(np.float32)
        self._s0_flat = self._s0.reshape(-1)
        self._detail = d
        self._detail_flat = d.reshape(-1)
        self._bands = _sh.lambert_bands(2)
        # (9, H W): coefficient-major, so one edit is a (C, 9) @ (9, H W) product (8 ms at 640 x 480);
        # (3, H W) the filled normals
        self._basis_t, self._normals_t = self._normal_basis(n, valid)
        self.exact_lights = bool(exact_lights)
        self.environment0 = np.repeat(_sh.irradiance_to_radiance(e[:9])[:, None], 3, axis=1)
        self.envmap_exposure = (
            _env.default_exposure(self.environment0) if envmap_exposure is None else float(envmap_exposure)
        )
        if not self.envmap_exposure > 0:
            raise ValueError(f"envmap_exposure must be > 0, got {envmap_exposure!r}")
        self._valid_flat = valid.reshape(-1)
        # E_bar, the unit of add_point_light intensities: the mean fitted irradiance over the valid pixels
        e_img = e[:9].astype(np.float32) @ self._basis_t
        self.mean_irradiance = float(np.mean(e_img[self._valid_flat])) if valid.any() else 0.0
        if local is not None and not isinstance(local, LocalLighting):
            raise TypeError(f"local must be a geo_relight.lighting.LocalLighting, got {type(local).__name__}")
        if local is not None and local.detail.shape != shape:
            raise ValueError(f"local lighting is for {local.detail.shape}, the image is {shape}")
        self.local = local
        self.default_mode = DEFAULT_MODE if default_mode is None else default_mode
        if self.default_mode not in MODES:
            raise ValueError(f"default_mode must be one of {MODES}, got {default_mode!r}")
        if inpaint is not None and not isinstance(inpaint, InpaintConfig):
            raise TypeError("inpaint must be a geo_relight.inpaint.InpaintConfig or None, "
                            f"got {type(inpaint).__name__}")
        self.inpaint = inpaint
        self._holes = None  # the HoleFill, built with the first samples
        self._samples: dict = {}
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
            max_distance=self.shadow_max_distance, store=self.cache)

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

    def reflectance(self, denoise: bool | None = None) -> np.ndarray:
        """The ``R * shadow`` that :meth:`render` multiplies the shading with (read-only).

        ``denoise`` (default: ``self.denoise > 0``) gives ``R H D(I) / I``
        with ``I = R H S`` the input and ``D`` :func:`geo_relight.denoise.denoise`
        at strength ``self.denoise`` (:data:`geo_relight.denoise.DEFAULT_STRENGTH`
        when that is 0 and ``denoise=True`` is asked for); the ratio is
        clipped to [0.1, 10] and its denominator and numerator get ``1e-4``
        of the 99th percentile of ``I``, so black pixels stay finite.
        Computed once (two NL-means passes, 0.6-1.2 s at 640 x 480 on 2 cores),
        or read from :attr:`cache` when it holds it for the same settings
        and input (and written there when it did not).
        """
        use = self.denoise > 0 if denoise is None else bool(denoise)
        if not use:
            return self._rh
        if self._rh_dn is None:
            img = self._rh * np.maximum(self._s0, 0.0)[..., None]
            strength = self.denoise if self.denoise > 0 else _dn.DEFAULT_STRENGTH
            key = self._denoise_key(img, strength) if self.cache is not None else None
            got = None if key is None else self.cache.load("denoised_reflectance", key)
            if got is None or got.shape != self._rh.shape or got.dtype != np.float32:
                eps = np.float32(1e-4 * max(float(np.percentile(img, 99)), 1e-12))
                ratio = (_dn.denoise(img, strength=strength) + eps) / (img + eps)
                got = (self._rh * np.clip(ratio, 0.1, 10.0)).astype(np.float32)
                if key is not None:
                    self.cache.store("denoised_reflectance", key, got)
            self._rh_dn = got
            self._rh_dn.setflags(write=False)
        return self._rh_dn

    def _normal_basis(self, n: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(9, H W) SH basis and (3, H W) normals of :func:`fill_normals`, read from / kept in :attr:`cache`.

        They are the same for every edit; building them costs a distance transform (and the
        ``scipy.ndimage`` import) and the basis, 0.3-0.8 s of a relight process at 640 x 480.
        """
        key = entry = None
        if self.cache is not None:
            from . import __version__
            from .cache import digest

            key = {"what": "SH basis (l <= 2) and the filled normals", "format": 1, "geo_relight": __version__,
                   "input": digest(n, valid)}
            entry = self.cache.load("normal_basis", key)
        size = valid.size
        if entry is not None and entry.shape == (12, size) and entry.dtype == np.float32:
            return np.ascontiguousarray(entry[:9]), np.ascontiguousarray(entry[9:])
        filled = fill_normals(n, valid)
        basis_t = np.ascontiguousarray(_sh.sh_basis(filled.reshape(-1, 3), 2).T, dtype=np.float32)
        normals_t = np.ascontiguousarray(filled.reshape(-1, 3).T, dtype=np.float32)
        if key is not None:
            self.cache.store("normal_basis", key, np.concatenate([basis_t, normals_t]))
        return basis_t, normals_t

    @staticmethod
    def _denoise_key(img: np.ndarray, strength: float) -> dict:
        """What the denoised reflectance depends on: the denoiser's settings, OpenCV, and the input ``I``."""
        import cv2

        from .cache import digest

        return {"what": "R * shadow * clip((D(I) + eps) / (I + eps), 0.1, 10)", "format": 1,
                "strength": float(strength), "template": int(_dn.DEFAULT_TEMPLATE),
                "second_pass": float(_dn.DEFAULT_SECOND_PASS), "eps": 1e-4, "opencv": cv2.__version__,
                "input": digest(img)}

    # ---- edits as data ---------------------------------------------------------------------------

    def _check_mode(self, mode: str | None) -> str:
        mode = self.default_mode if mode is None else mode
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if mode == "local" and self.local is None:
            raise ValueError("mode='local' needs a Relighter built with local= (a geo_relight.lighting.LocalLighting; "
                             "decompose with segments)")
        return mode

    def lighting_state(self, edits, *, base_dir=None, mode: str | None = None) -> LightingState:
        """Compile ``edits`` into the :class:`geo_relight.render.LightingState` that :meth:`render` draws.

        Parameters
        ----------
        edits : list of dict / Edit, or path of an edits JSON
        base_dir : path-like, optional
            Folder for relative ``envmap`` paths.
        mode : {'global', 'local'}, optional
            ``'local'``: the edits apply on top of every segment's lighting
            (``local_environments`` of :func:`geo_relight.render.compile_edits`).
            Default ``self.default_mode``.
        """
        if isinstance(edits, LightingState):
            return edits
        mode = self._check_mode(mode)
        return compile_edits(
            edits, self.environment0, base_dir=base_dir, envmap_exposure=self.envmap_exposure,
            envmap_method=self.envmap_method, mean_irradiance=self.mean_irradiance,
            local_environments=self.local.environments if mode == "local" else None)

    def hole_fill(self) -> HoleFill | None:
        """The :class:`geo_relight.inpaint.HoleFill` of the pixels without depth (None if off or no hole).

        Built on first use (a sparse LU of the hole pixels, 0.1-0.3 s at
        640 x 480 for 10 % holes), guided by the input ``R * shadow * S``.
        """
        if self.inpaint is None or self._valid_flat.all() and self.inpaint.margin == 0:
            return None
        if self._holes is None:
            guide = self._rh * np.maximum(self._s0, 0.0)[..., None]
            self._holes = HoleFill(self.valid, guide, self.inpaint)
        return self._holes if self._holes.size else None

    @property
    def inpainted(self) -> np.ndarray:
        """(H, W) bool: the pixels whose shading change is inpainted (:mod:`geo_relight.inpaint`).

        The pixels without depth (``~mask``, the bundle's ``mask.npy``) and
        the valid pixels within ``inpaint.margin`` of them; all False when
        ``inpaint=None`` (every pixel relit from its normal, holes with the
        nearest valid one).
        """
        fill = self.hole_fill()
        out = np.zeros(self.shape, bool)
        if fill is not None:
            out.reshape(-1)[fill.holes] = True
        return out

    def samples(self, mode: str | None = None) -> Samples:
        """The image's pixels as :class:`geo_relight.render.Samples` (normals filled, base shading, detail).

        ``mode='local'`` gives the local detail and the segments' membership
        weights. Positions come from the depth (hole-filled) when the
        Relighter has one; without depth, point lights cannot be rendered.
        """
        mode = self._check_mode(mode)
        got = self._samples.get(mode)
        if got is None:
            pts = None if self.shadows is None else self.shadows.points
            fill = self.hole_fill()
            if mode == "local":
                got = Samples(self._normals_t, self._basis_t, self._s0_flat, self.local.detail.reshape(-1), pts,
                              self.local.weights, self._valid_flat, fill)
            else:
                got = Samples(self._normals_t, self._basis_t, self._s0_flat, self._detail_flat, pts, None,
                              self._valid_flat, fill)
            self._samples[mode] = got
        return got

    def shade(self, edits, *, model: str | None = None, base_dir=None, cast_shadows: bool | None = None,
              mode: str | None = None) -> Shading:
        """The edited shading at every pixel (what :meth:`render` multiplies the reflectance with).

        Returns
        -------
        geo_relight.render.Shading
            ``shading`` (H W, C) float32, C = 1 or 3, not clipped, and the
            gamma references (pass them to a render of other samples, e.g.
            points of this frame, to reproduce the image's gamma curve).
        """
        model = self.default_model if model is None else model
        if model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, got {model!r}")
        shadows = self.cast_shadows if cast_shadows is None else bool(cast_shadows)
        if shadows and self._depth is None:
            raise ValueError("cast_shadows=True needs a Relighter built with depth= and intrinsics=")
        state = self.lighting_state(edits, base_dir=base_dir, mode=mode)
        samples = self.samples(state.mode)  # a compiled state carries its mode
        if samples.points is None and any(lt.kind == "point" for lt in state.lights):
            raise ValueError("add_point_light needs a Relighter built with depth= and intrinsics= "
                             "(the positions the light falls off with)")
        return render_shading(state, samples, model=model, visibility=self.shadows if shadows else None,
                              exact_lights=self.exact_lights)

    # ---- public API -------------------------------------------------------------------------------

    def render(self, edits, *, model: str | None = None, base_dir=None, cast_shadows: bool | None = None,
               denoise: bool | None = None, mode: str | None = None) -> np.ndarray:
        """Relight the image after ``edits`` (eq. 30; global or local lighting).

        Parameters
        ----------
        edits : list of dict / Edit, path of an edits JSON, or LightingState
            See :func:`geo_relight.envmap.parse_edits`; ``[]`` gives the input
            back (``R * S * shadow``; denoised unless ``denoise=False``). A
            :class:`geo_relight.render.LightingState` of :meth:`lighting_state`
            is rendered as it is (compile once, render many).
        model : {'additive', 'paper'}, optional
            Default ``self.default_model``.
        base_dir : path-like, optional
            Folder for relative ``envmap`` paths (default: the edits file's
            folder when a path is given).
        cast_shadows : bool, optional
            Shadow ``add_light`` and ``add_point_light`` edits by the depth
            mesh (see :meth:`visibility`); default ``self.cast_shadows``.
            ``True`` needs a Relighter built with ``depth`` and ``intrinsics``.
        denoise : bool, optional
            Render with the denoised reflectance (:meth:`reflectance`);
            default ``self.denoise > 0``.
        mode : {'global', 'local'}, optional
            ``'local'`` relights with the per-segment lighting (``local=``);
            default ``self.default_mode``.

        Returns
        -------
        image : (H, W, 3) float32
            Linear RGB.
        """
        s = self.shade(edits, model=model, base_dir=base_dir, cast_shadows=cast_shadows, mode=mode).shading
        np.maximum(s, 0.0, out=s)  # a fresh array
        rh = self.reflectance(denoise)
        return (rh * s.reshape(self.shape + (s.shape[-1],))).astype(np.float32, copy=False)

    def environment(self, edits, base_dir=None) -> np.ndarray:
        """Radiance SH (9, 3) of the (global) environment after ``edits`` (camera frame).

        ``gamma`` and ``add_point_light`` edits leave it unchanged.
        """
        return self.lighting_state(edits, base_dir=base_dir, mode="global").environment
