"""Lighting estimation with SH lighting (Bao et al. 2022, §3.3, eqs. 23-28).

The gray shading ``S`` is fitted with SH irradiance on the (refined) normals,
``S(p) ~ A h`` (eqs. 25-27, robust), and the rest is the lighting-detail map
``L = S / SH`` (eq. 28), so that ``S = L * SH`` (eq. 23).
:func:`estimate_lighting` is the global fit; :func:`estimate_local_lighting`
fits one order-2 SH per segment of the scene (the paper's "spatially-varying
relighting", §3.3) and blends them per pixel.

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
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from geo_relight import sh as _sh
from geo_relight.geometry import fill_nearest

__all__ = [
    "LightingConfig",
    "Lighting",
    "estimate_lighting",
    "fill_normals",
    "LocalLightingConfig",
    "LocalLighting",
    "estimate_local_lighting",
    "LocalGeometry",
    "prepare_local_lighting",
    "blend_sh_image",
    "assemble_local_lighting",
    "local_sh_json",
]

log = logging.getLogger(__name__)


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
    ridge : float
        ``ridge`` of :func:`geo_relight.sh.fit_sh`: Tikhonov weight on bands
        ``l >= 1`` relative to the mean diagonal of the normal matrix, the
        constant band free. 0 (default): the plain fit of eq. 26. Normals
        seen from one camera cover about a hemisphere, where the constant
        and the ``z`` / ``z^2`` terms nearly trade off; the constant term sets
        the mean radiance ``m``, the unit of every ``add_light``, and a near
        light's hot spot or noisy normals move it by up to 2x
        (docs/notes/normals_facets.md, "The lamp_wall loss is the unit of
        add_light").
    """

    order: int = 2
    robust: bool = True
    n_iter: int = 8
    huber_k: float = 1.345
    detail_eps: float = 0.05
    detail_max: float = 10.0
    ridge: float = 0.0

    def __post_init__(self):
        if int(self.order) != self.order or self.order < 0:
            raise ValueError(f"order must be an integer >= 0, got {self.order!r}")
        if int(self.n_iter) != self.n_iter or self.n_iter < 1:
            raise ValueError(f"n_iter must be an integer >= 1, got {self.n_iter!r}")
        for name in ("huber_k", "detail_eps", "detail_max"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if not (math.isfinite(self.ridge) and self.ridge >= 0):
            raise ValueError(f"ridge must be a number >= 0, got {self.ridge!r}")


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
                   huber_k=config.huber_k, ridge=config.ridge)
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


# --- spatially varying lighting (§3.3, "Spatially-varying relighting") ------------------------------


@dataclass(frozen=True)
class LocalLightingConfig:
    """Parameters of :func:`estimate_local_lighting` (one order-2 SH per segment, blended).

    Attributes
    ----------
    ridge : float
        ``mu`` of the prior toward the global SH, per pixel of the segment:
        ``h_k = argmin sum_p w_p (S_p - B_p h)^2 + mu (sum_p w_p) ||h - h_g||^2``
        (``w_p`` the Huber weights, 1 without ``robust``). A
        segment whose normals span few directions (a plane determines only
        ``B(n_0) h``) keeps the global SH in the directions it cannot see.
    min_share : float
        Segments with fewer valid pixels than this share of the frame keep
        the global SH (the fallback; so do segments whose fit has a mean
        <= 0).
    blend_radius_m : float
        Radius of the 3-D membership blend (:func:`geo_relight.segments.membership_weights`), metres.
    robust, n_iter, huber_k
        Huber IRLS as in :class:`LightingConfig`.
    """

    ridge: float = 0.05
    min_share: float = 0.004
    blend_radius_m: float = 0.3
    robust: bool = True
    n_iter: int = 6
    huber_k: float = 1.345

    def __post_init__(self):
        for name in ("ridge", "blend_radius_m", "huber_k"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if not 0 <= self.min_share < 1:
            raise ValueError(f"min_share must be in [0, 1), got {self.min_share!r}")
        if int(self.n_iter) != self.n_iter or self.n_iter < 1:
            raise ValueError(f"n_iter must be an integer >= 1, got {self.n_iter!r}")


@dataclass(frozen=True, eq=False)
class LocalLighting:
    """Per-segment SH lighting blended per pixel (:func:`estimate_local_lighting`).

    Attributes
    ----------
    labels : (H, W) int32
        Segment of each pixel, ``0 .. K-1``.
    irradiance : (K, 9) float64
        Gray irradiance SH ``E_lm`` of each segment (the global one where
        ``fallback``).
    fallback : (K,) bool
        Segments that kept the global SH (too small, or a fit with mean <= 0).
    weights : scipy.sparse.csr_matrix, (H W, K) float32
        Membership weights, rows summing to 1.
    sh_image : (H, W) float32
        The blended local SH shading ``SH_loc(p) = sum_k w_k(p) B(n_p) E_k``.
    detail : (H, W) float32
        The lighting detail against it, ``L_loc = S / max(SH_loc, eps)`` (eq. 28).
    global_irradiance : (9,) float64
    """

    labels: np.ndarray
    irradiance: np.ndarray
    fallback: np.ndarray
    weights: object
    sh_image: np.ndarray
    detail: np.ndarray
    global_irradiance: np.ndarray

    @property
    def n_segments(self) -> int:
        return int(self.irradiance.shape[0])

    @property
    def environments(self) -> np.ndarray:
        """(K, 9, 3) radiance SH of each segment (``L_lm = E_lm / A_l``, gray in every channel)."""
        rad = self.irradiance / _sh.lambert_bands(2)[None]
        return np.repeat(rad[:, :, None], 3, axis=2)

    def to_json(self, source: str | None = None) -> dict:
        """The ``local_sh.json`` of a bundle (:func:`local_sh_json`)."""
        return local_sh_json(self.labels, self.irradiance, self.fallback, self.global_irradiance, source)


def local_sh_json(labels, irradiance, fallback, global_irradiance, source: str | None = None) -> dict:
    """The ``local_sh.json`` document: per-segment irradiance SH, row ``k`` for label ``k`` of ``segments.npy``."""
    lab = np.asarray(labels)
    irr = np.asarray(irradiance, dtype=np.float64)
    fb = np.zeros(len(irr), bool) if fallback is None else np.asarray(fallback, bool)
    counts = np.bincount(lab.reshape(-1), minlength=len(irr))
    return {
        "convention": "real orthonormal SH, index l*l+l+m, no Condon-Shortley phase, camera frame; irradiance "
                      "E_lm of the gray shading per segment of segments.npy (entry k is label k); fallback: the "
                      "global SH was kept (segment too small or degenerate)",
        "order": 2,
        "segment_source": source,
        "global_irradiance": [float(v) for v in np.asarray(global_irradiance).reshape(-1)[:9]],
        "segments": [
            {"label": k, "pixels": int(counts[k]), "fallback": bool(fb[k]), "irradiance": [float(v) for v in irr[k]]}
            for k in range(len(irr))
        ],
    }


def _ridge_fit(a: np.ndarray, s: np.ndarray, prior: np.ndarray, mu: float, config: LocalLightingConfig):
    """``argmin sum w (s - a h)^2 + mu sum(w) ||h - prior||^2`` with Huber IRLS weights (9 x 9 normal equations)."""
    w = np.ones(a.shape[0])
    h = prior.copy()
    for _ in range(config.n_iter if config.robust else 1):
        aw = a * w[:, None]
        lam = mu * float(w.sum())  # the prior weighs like mu of each (Huber-weighted) pixel
        lhs = aw.T @ a + lam * np.eye(a.shape[1])
        rhs = aw.T @ s + lam * prior
        h = np.linalg.solve(lhs, rhs)
        if not config.robust:
            break
        r = s - a @ h
        scale = 1.4826 * np.median(np.abs(r - np.median(r))) + 1e-12
        t = np.abs(r) / (config.huber_k * scale)
        w = np.where(t <= 1, 1.0, 1.0 / np.maximum(t, 1e-12))
    return h


def blend_sh_image(irradiance: np.ndarray, weights, basis_t: np.ndarray) -> np.ndarray:
    """(P,) float32 ``sum_k w_k(p) B(n_p) E_k``: per-sample coefficients blended, then evaluated."""
    coef = np.asarray(weights @ np.asarray(irradiance, np.float32), dtype=np.float32)  # (P, 9)
    return np.einsum("pk,kp->p", coef, basis_t)


class LocalGeometry(NamedTuple):
    """What :func:`estimate_local_lighting` needs of the geometry and the segments alone.

    ``valid`` the pixels with a normal (before the shading's own finiteness
    check), ``filled`` the normals with every other pixel given its nearest
    valid one (:func:`fill_normals`), ``basis`` their order-2 SH basis
    ``(H W, 9)``, ``weights`` the segments' 3-D membership weights
    (:func:`geo_relight.segments.membership_weights`).
    """

    valid: np.ndarray
    filled: np.ndarray
    basis: np.ndarray
    weights: object


def prepare_local_lighting(normals: np.ndarray, mask: np.ndarray, labels: np.ndarray, points: np.ndarray,
                           config: LocalLightingConfig = LocalLightingConfig(),  # noqa: B008 - frozen
                           *, fx: float | None = None) -> LocalGeometry:
    """The shading-independent part of :func:`estimate_local_lighting`, to compute before the shading exists.

    :func:`geo_relight.scene.run_pipeline` computes it beside the intrinsic
    solve, with the segmentation; :func:`estimate_local_lighting` then uses
    it when its own valid pixels (``valid`` and a finite shading) are the
    same, so the result is the one it would compute itself.
    """
    from .segments import membership_weights

    n, valid = _check_normals_mask(normals, mask, np.asarray(labels).shape)
    filled = fill_normals(n, valid)
    return LocalGeometry(valid, filled, _sh.sh_basis(filled.reshape(-1, 3), 2),
                         membership_weights(np.asarray(labels), points, config.blend_radius_m, fx=fx))


def estimate_local_lighting(
    shading: np.ndarray,
    normals: np.ndarray,
    mask: np.ndarray,
    labels: np.ndarray,
    points: np.ndarray,
    global_irradiance: np.ndarray,
    config: LocalLightingConfig = LocalLightingConfig(),  # noqa: B008 - frozen, immutable default
    lighting_config: LightingConfig = LightingConfig(),  # noqa: B008
    *,
    fx: float | None = None,
    prepared: LocalGeometry | None = None,
) -> LocalLighting:
    """Fit one order-2 SH per segment, with a prior toward the global SH, and blend them per pixel (§3.3).

    Parameters
    ----------
    shading : (H, W) float
        Gray shading ``S``.
    normals : (H, W, 3) float
        Unit normals, zero where invalid.
    mask : (H, W) bool
    labels : (H, W) int
        Segments ``0 .. K-1`` (:func:`geo_relight.segments.segment_scene`).
    points : (H, W, 3) float
        Camera-frame points of the hole-filled depth (for the 3-D blend).
    global_irradiance : (>= 9,) float
        The global fit ``h_g`` (:func:`estimate_lighting`).
    config : LocalLightingConfig
    lighting_config : LightingConfig
        ``detail_eps`` and ``detail_max`` of the local detail map.
    fx : float, optional
        Focal length in pixels (bounds the blend's image-space search).
    prepared : LocalGeometry, optional
        :func:`prepare_local_lighting` of the same normals, mask, labels and
        points: used where its valid pixels equal this call's (ignored
        otherwise), so only the shading-dependent fits are left.

    Returns
    -------
    LocalLighting

    Notes
    -----
    Segment ``k`` with valid pixels ``P_k`` (``n_k`` of them):
    ``h_k = argmin_h sum_{p in P_k} w_p (S_p - B_p h)^2 + mu (sum_p w_p) ||h - h_g||^2``
    (eqs. 26-27 with a ridge toward the global SH, Huber weights ``w``).
    The blended shading ``SH_loc(p) = sum_k w_k(p) B_p h_k`` uses the
    smooth 3-D membership weights, and the detail map is recomputed against
    it, ``L_loc = S / max(SH_loc, eps)`` (eq. 28), so ``S = L_loc SH_loc``
    where ``SH_loc >= eps``. Without edits, local relighting therefore gives
    the input back, as global relighting does.
    """
    s = np.asarray(shading, dtype=np.float32)
    if s.ndim != 2:
        raise ValueError(f"shading must be a gray (H, W) image, got shape {s.shape}")
    n, valid = _check_normals_mask(normals, mask, s.shape)
    valid &= np.isfinite(s)
    lab = np.asarray(labels)
    if lab.shape != s.shape or lab.dtype.kind not in "iu":
        raise ValueError(f"labels must be an integer (H, W) image of shape {s.shape}, got {lab.dtype} {lab.shape}")
    if lab.min() < 0:
        raise ValueError("labels must be >= 0 at every pixel (geo_relight.segments.relabel fills the rest)")
    hg = np.asarray(global_irradiance, dtype=np.float64).reshape(-1)[:9]
    if hg.shape != (9,):
        raise ValueError(f"global_irradiance must have at least 9 coefficients, got {hg.shape[0]}")
    weights = None
    if prepared is not None and np.array_equal(prepared.valid, valid):
        filled, basis, weights = prepared.filled, prepared.basis, prepared.weights
    else:
        filled = fill_normals(n, valid)
        basis = _sh.sh_basis(filled.reshape(-1, 3), 2)  # (H W, 9)
    k = int(lab.max()) + 1
    flat_lab = lab.reshape(-1)
    flat_valid = valid.reshape(-1)
    s_flat = np.where(np.isfinite(s), s, 0.0).reshape(-1).astype(np.float64)
    min_px = max(10, int(round(config.min_share * flat_valid.sum())))
    irr = np.repeat(hg[None], k, axis=0)
    fallback = np.ones(k, bool)
    for seg in range(k):
        sel = flat_valid & (flat_lab == seg)
        if sel.sum() < min_px:
            continue
        a = basis[sel].astype(np.float64)
        h = _ridge_fit(a, s_flat[sel], hg, config.ridge, config)
        if float(np.mean(a @ h)) <= 0 or not np.all(np.isfinite(h)):
            continue
        irr[seg], fallback[seg] = h, False
    log.debug("local lighting: %d segments, %d fall back to the global SH", k, int(fallback.sum()))
    return assemble_local_lighting(lab, irr, fallback, s, filled, valid, points, hg, config.blend_radius_m,
                                   lighting_config, fx=fx, basis=basis, weights=weights)


def assemble_local_lighting(
    labels: np.ndarray,
    irradiance: np.ndarray,
    fallback: np.ndarray,
    shading: np.ndarray,
    normals: np.ndarray,
    mask: np.ndarray,
    points: np.ndarray,
    global_irradiance: np.ndarray,
    blend_radius_m: float = LocalLightingConfig.blend_radius_m,
    lighting_config: LightingConfig = LightingConfig(),  # noqa: B008 - frozen, immutable default
    *,
    fx: float | None = None,
    basis: np.ndarray | None = None,
    weights=None,
) -> LocalLighting:
    """Blend given per-segment SH into a :class:`LocalLighting` (weights, blended shading, local detail).

    What :func:`estimate_local_lighting` does after its fits, and what a
    bundle does when it reads ``segments.npy`` and ``local_sh.json`` back:
    the result depends only on its inputs.

    Parameters
    ----------
    labels : (H, W) int
        ``0 .. K-1`` everywhere.
    irradiance : (K, 9) float
    fallback : (K,) bool
    shading : (H, W) float
    normals : (H, W, 3) float
        Unit normals (invalid pixels are filled with the nearest valid one).
    mask : (H, W) bool
    points : (H, W, 3) float
        Camera-frame points of the hole-filled depth, metres.
    global_irradiance : (9,) float
    blend_radius_m : float
    lighting_config : LightingConfig
        ``detail_eps``, ``detail_max``.
    basis, weights : optional
        The SH basis of the filled normals and the membership weights, when
        already computed (:func:`prepare_local_lighting`).
    """
    from .segments import membership_weights

    s = np.asarray(shading, dtype=np.float32)
    lab = np.asarray(labels)
    irr = np.asarray(irradiance, dtype=np.float64)
    k = int(lab.max()) + 1
    if irr.shape != (k, 9):
        raise ValueError(f"irradiance must have shape ({k}, 9) for labels 0..{k - 1}, got {irr.shape}")
    n, valid = _check_normals_mask(normals, mask, s.shape)
    valid &= np.isfinite(s)
    if basis is None:
        basis = _sh.sh_basis(fill_normals(n, valid).reshape(-1, 3), 2)
    if weights is None:
        weights = membership_weights(lab, points, blend_radius_m, fx=fx)
    basis_t = np.ascontiguousarray(basis.T, dtype=np.float32)
    sh_img = blend_sh_image(irr, weights, basis_t).reshape(s.shape).astype(np.float32)
    mean_sh = float(np.mean(sh_img[valid])) if valid.any() else 0.0
    if mean_sh <= 0:
        raise ValueError(f"the blended local SH shading has mean {mean_sh:.3g} <= 0 over the valid pixels")
    eps = lighting_config.detail_eps * mean_sh
    detail = np.clip(np.where(np.isfinite(s), s, 0.0) / np.maximum(sh_img, eps), 0.0,
                     lighting_config.detail_max).astype(np.float32)
    return LocalLighting(lab.astype(np.int32), irr, np.asarray(fallback, bool), weights, sh_img, detail,
                         np.asarray(global_irradiance, np.float64).reshape(-1)[:9])
