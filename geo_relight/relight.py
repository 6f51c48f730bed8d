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

Both reproduce the input exactly without edits. The default is the model the
benchmark (``benchmarks/bench_relight.py``) finds closer to ground truth,
``'paper'``: with the real pipeline (refinement + intrinsic decomposition) it
won all 10 add_light edits, by 0.7 dB on average (23.8 vs 23.1 dB si-PSNR,
seeds 1-3, 320x240); with an oracle decomposition (true shading) the additive
model was 0.4 dB better (29.5 vs 29.1 dB), winning 6 of 10. The reason is
structural: since ``R S H = I``, the paper model's increment
``R L dSH H = I dSH / SH`` depends only on the input image, the normals and
the smooth SH fit, not on how the decomposition split ``I`` into ``R`` and
``S``; the additive increment ``R dE H = I dE / S`` inherits every error of
``S``.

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

from geo_relight import envmap as _env
from geo_relight import sh as _sh

__all__ = [
    "DEFAULT_MODEL",
    "MODELS",
    "LightingConfig",
    "Lighting",
    "estimate_lighting",
    "fill_normals",
    "Relighter",
]

log = logging.getLogger(__name__)

MODELS = ("additive", "paper")
#: Default relighting model, chosen by the ground-truth benchmark (see the module docstring).
DEFAULT_MODEL = "paper"
_Y00 = 0.5 / math.sqrt(math.pi)
_MU_TABLE = np.linspace(-1.0, 1.0, 8193)  # cos(normal, light) samples of the exact cap irradiance


def _lookup_table(table: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """Nearest sample of a table on :data:`_MU_TABLE` (step 2.4e-4 in cos), float32; 20x np.interp's speed."""
    half = np.float32((len(_MU_TABLE) - 1) / 2)
    i = (mu * half + (half + np.float32(0.5))).astype(np.int32)
    np.clip(i, 0, len(_MU_TABLE) - 1, out=i)
    return table.astype(np.float32)[i]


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
    n = np.asarray(normals, dtype=np.float32)
    v = np.asarray(valid, dtype=bool)
    if not v.any():
        raise ValueError("no valid normal to fill from (mask is empty)")
    if v.all():
        return n.copy()
    from scipy.ndimage import distance_transform_edt

    idx = distance_transform_edt(~v, return_distances=False, return_indices=True)
    return n[idx[0], idx[1]]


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

    The output is ``R * max(S, 0) * shadow``. For the paper model
    ``S' = S + L dSH = L SH'`` wherever ``SH >= eps`` (eq. 30).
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

    def _run(self, edits, base_dir, model: str | None, image: bool):
        model = self.default_model if model is None else model
        if model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, got {model!r}")
        ops = _env.parse_edits(edits, base_dir=base_dir)
        env = self.environment0.copy()
        s = None  # (H, W, C) shading, C = 1 while gray; materialised on the first edit that needs it
        pending = np.zeros((9, 3))  # radiance change not yet shaded
        lights: list[list] = []  # add_light caps shaded exactly: [direction, radius, (3,) radiance scale]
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
                mu = nx * np.float32(d[0])
                mu += ny * np.float32(d[1])
                mu += nz * np.float32(d[2])
                e = _lookup_table(_env.cap_irradiance(_MU_TABLE, radius), mu)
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
                if self.exact_lights and isinstance(op, _env.AddLight):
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
        if s is None:
            return (self._rh * np.maximum(self._s0, 0.0)[..., None]).astype(np.float32, copy=False)
        np.maximum(s, 0.0, out=s)  # s is a fresh array here
        return (self._rh * s).astype(np.float32, copy=False)

    # ---- public API -------------------------------------------------------------------------------

    def render(self, edits, *, model: str | None = None, base_dir=None) -> np.ndarray:
        """Relight the image after ``edits`` (global mode, eq. 30).

        Parameters
        ----------
        edits : list of dict / Edit, or path of an edits JSON
            See :func:`geo_relight.envmap.parse_edits`; ``[]`` gives the input
            back (``R * S * shadow``).
        model : {'additive', 'paper'}, optional
            Default ``self.default_model``.
        base_dir : path-like, optional
            Folder for relative ``envmap`` paths (default: the edits file's
            folder when a path is given).

        Returns
        -------
        image : (H, W, 3) float32
            Linear RGB.
        """
        return self._run(edits, base_dir, model, image=True)

    def environment(self, edits, base_dir=None) -> np.ndarray:
        """Radiance SH (9, 3) of the environment after ``edits`` (camera frame).

        ``gamma`` edits act on the shading only and leave it unchanged.
        """
        return self._run(edits, base_dir, None, image=False)
