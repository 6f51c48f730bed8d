"""Relighting pixels without depth: the shading change inpainted from the surrounding surface.

Pixels without depth (a sensor's invalid border, far or dark floor, the
silhouettes of objects) have no normal and no position, so an edit's
irradiance there is unknown. Copying the nearest valid pixel's normal
relights them as blocks and smears. Instead, :func:`geo_relight.render.render_shading`
relights them by the *ratio* of each shading step, ``r = S_out / S_in``,
interpolated from the valid pixels around the hole: a hole pixel becomes
``S_in * r_hat``, so its relit colour is the input's colour times the change
of its neighbourhood, whatever the decomposition put in its shading. An
extension of the paper (which relights every pixel from its normal).

Model
-----
With ``K`` the known pixels (valid depth, eroded by ``margin``: the normals
next to a hole are the least reliable), ``U`` the unknown hole pixels within
``max_distance`` of ``K`` and ``F`` the hole pixels beyond, the inpainted
field ``x`` minimises the guided membrane energy

    sum over 4-neighbour pairs (p, q) touching U of  w_pq (x_p - x_q)^2,
    w_pq = max(exp(-|g_p - g_q|^2 / (2 sigma^2)), weight_floor),

with ``x = t`` on ``K`` (the field being inpainted) and ``x = avg(t)`` on
``F``, ``avg`` the scene-average ratio (the ``S_in``-weighted mean of ``t``
over ``K``, i.e. ``sum Delta / sum S_in``). ``g`` is the input in sRGB
(relative to its 99.9th percentile), so the ratio spreads along the
surface of similar colour and not across an occluding edge (the
colorization weights of Levin et al. 2004). The normal equations
``A_UU x_U = B t_K + b_F avg(t)`` are factorised once (``splu``); an
edit's fields are then one triangular solve each. The operator is linear,
so the ratio ``g_step + Delta / S_in`` of a step splits into the fields of
its parts: the nine SH basis functions times the detail (solved once per
model) and each added light (solved once per light geometry and cached).

Point lights: the margin's pixels (they have depth) keep their own rendered
change. A lamp's inverse-square fall-off changes faster than the
interpolation can follow, and a lamp a few centimetres from an occluding
edge lost its hot spot when the margin was inpainted (a benchmark room:
26.8 dB with the old nearest-normal fill, 8.8 dB with the margin
inpainted, 27.0 dB with this rule; docs/notes/relight_holes_noise.md).

References
----------
Levin, A., Lischinski, D., Weiss, Y., 2004. Colorization using optimization.
SIGGRAPH.
Bao, Z., Fu, G., Duan, L., Xiao, C., 2022. Interactive lighting editing system
for single indoor low-light scene images with corresponding depth maps.
Visual Informatics.
"""

from __future__ import annotations

import logging
import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

__all__ = ["InpaintConfig", "HoleFill"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class InpaintConfig:
    """How :class:`HoleFill` inpaints the shading change into pixels without depth.

    Lengths are in pixels of a 640-wide image, scaled by ``W / 640``
    and rounded, at least 1 (the convention of
    :class:`geo_relight.refine.RefineConfig`).

    Attributes
    ----------
    margin : float
        Valid pixels within this distance of a hole are inpainted too
        (their side-window normals straddle the hole). 2 (1 px at 320 wide),
        chosen on synthetic seed 0 (docs/notes/relight_holes_noise.md);
        0 inpaints exactly the pixels without depth.
    max_distance : float
        Hole pixels farther than this from every known pixel take the
        scene-average ratio; between, the guided interpolation runs. So a
        hole wider than twice this (a large invalid border, a far floor
        without depth) is relit by the scene-average change in its middle.
        32 (not tuned: the synthetic holes are smaller).
    sigma : float
        Scale of the guide's colour distance ``sigma`` (sRGB, 0-1 per
        channel). 0.1, chosen on seed 0; ``inf`` gives the plain Laplace
        (membrane) interpolation.
    weight_floor : float
        Smallest pair weight, so every hole stays connected to its border.
    eps : float
        The ratio's denominator is ``max(S_in, eps * mean S_in)`` (known
        pixels), so nearly black shading does not blow the ratio up.
    cache_size : int
        Inpainted light fields kept (one per light geometry, model and
        visibility), least recently used dropped.
    """

    margin: float = 2.0
    max_distance: float = 32.0
    sigma: float = 0.1
    weight_floor: float = 1e-3
    eps: float = 0.02
    cache_size: int = 64

    def __post_init__(self):
        for name in ("margin", "max_distance", "sigma", "weight_floor", "eps"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not math.isnan(v) and v >= 0):
                raise ValueError(f"InpaintConfig.{name} must be a number >= 0, got {v!r}")
        if not self.max_distance > 0 or not self.sigma > 0:
            raise ValueError(f"InpaintConfig.max_distance and sigma must be > 0, got {self.max_distance!r}, "
                             f"{self.sigma!r}")
        if int(self.cache_size) != self.cache_size or self.cache_size < 0:
            raise ValueError(f"InpaintConfig.cache_size must be an integer >= 0, got {self.cache_size!r}")


def _guide(image: np.ndarray) -> np.ndarray:
    """(P, 3) float32 sRGB of a linear image relative to its 99.9th percentile, clipped to [0, 1]."""
    from .io import linear_to_srgb

    img = np.nan_to_num(np.asarray(image, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    white = max(float(np.percentile(img, 99.9)), 1e-12)
    g = linear_to_srgb(np.clip(img / white, 0.0, 1.0)).astype(np.float32)
    return g.reshape(-1, g.shape[-1] if g.ndim == 3 else 1)


class HoleFill:
    """The inpainting operator of one image's holes (see the module Notes), factorised once.

    Parameters
    ----------
    valid : (H, W) bool
        Pixels with depth (the bundle's ``mask.npy``); at least one.
    guide : (H, W, 3) or (H, W) float, optional
        Linear image whose colour edges stop the interpolation (the input
        photo); None: plain Laplace weights.
    config : InpaintConfig

    Attributes
    ----------
    known : (H, W) bool
        Pixels that keep their rendered shading (``valid`` eroded by the margin).
    holes : (N,) int64
        Flat indices of the inpainted pixels (``~known``), unknown then far.
    n_unknown : int
        The first ``n_unknown`` of ``holes`` are interpolated; the others
        (farther than ``max_distance``) take the scene average.
    margin_rows : (M,) int64
        Rows of ``holes`` that have depth (within the margin of a hole).

    Notes
    -----
    Building costs a distance transform and one sparse LU of the hole
    pixels within ``max_distance`` (0.1-0.3 s at 640x480 for 10 % holes);
    each :meth:`fill` is one triangular solve per channel.
    """

    def __init__(self, valid: np.ndarray, guide: np.ndarray | None = None, config: InpaintConfig | None = None):
        import cv2
        import scipy.sparse as sp
        import scipy.sparse.linalg as spl

        cfg = InpaintConfig() if config is None else config
        if not isinstance(cfg, InpaintConfig):
            raise TypeError(f"config must be an InpaintConfig, got {type(cfg).__name__}")
        v = np.asarray(valid, dtype=bool)
        if v.ndim != 2:
            raise ValueError(f"valid must be an (H, W) mask, got shape {v.shape}")
        if not v.any():
            raise ValueError("valid has no pixel: nothing to inpaint from")
        h, w = v.shape
        self.config = cfg
        self.shape = (h, w)
        scale = w / 640.0
        margin = max(1, int(round(cfg.margin * scale))) if cfg.margin > 0 else 0
        known = v
        if margin > 0:
            k = np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)
            eroded = cv2.erode(v.astype(np.uint8), k, borderType=cv2.BORDER_REPLICATE) > 0
            known = eroded if eroded.any() else v
        self.known = known
        self._known_flat = known.reshape(-1)
        hole = ~known
        dist = cv2.distanceTransform(hole.astype(np.uint8), cv2.DIST_L2, 3) if hole.any() else np.zeros((h, w))
        unknown = hole & (dist <= max(cfg.max_distance * scale, 1.0))
        far = hole & ~unknown
        uu = np.flatnonzero(unknown.reshape(-1))
        self.holes = np.concatenate([uu, np.flatnonzero(far.reshape(-1))])
        self.n_unknown = n = len(uu)
        # rows of ``holes`` that have depth (the margin): point lights render them from their own normals
        self.margin_rows = np.flatnonzero(v.reshape(-1)[self.holes])
        self._cache: OrderedDict = OrderedDict()
        self._lu = None
        if n == 0:
            self._b = None
            self._farw = np.zeros(0)
            return
        g = None if guide is None or not math.isfinite(cfg.sigma) else _guide(guide)
        if g is not None and g.shape[0] != h * w:
            raise ValueError(f"guide must be an image of {w}x{h}, got {np.shape(guide)}")
        idx = np.full(h * w, -1, np.int64)
        idx[uu] = np.arange(n)
        yy, xx = np.divmod(uu, w)
        kflat, fflat = known.reshape(-1), far.reshape(-1)
        rows, cols, vals, brow, bcol, bval = [], [], [], [], [], []
        diag = np.zeros(n)
        farw = np.zeros(n)
        for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            y2, x2 = yy + dy, xx + dx
            ok = (y2 >= 0) & (y2 < h) & (x2 >= 0) & (x2 < w)
            p = np.flatnonzero(ok)
            q = y2[ok] * w + x2[ok]
            if g is None:
                wt = np.ones(len(p))
            else:
                d2 = np.sum((g[uu[p]] - g[q]).astype(np.float64) ** 2, axis=-1)
                wt = np.maximum(np.exp(-d2 / (2.0 * cfg.sigma**2)), cfg.weight_floor)
            diag[p] += wt
            j = idx[q]
            inner = j >= 0
            rows.append(p[inner])
            cols.append(j[inner])
            vals.append(-wt[inner])
            kb = kflat[q]
            brow.append(p[kb])
            bcol.append(q[kb])
            bval.append(wt[kb])
            fb = fflat[q]
            np.add.at(farw, p[fb], wt[fb])
        # a weak tie of every unknown to the scene average keeps the system regular even for a hole
        # component that touches neither a known nor a far pixel (it cannot, up to the grid's geometry)
        diag += 1e-9
        farw += 1e-9
        a = sp.csc_matrix((np.concatenate(vals + [diag]), (np.concatenate(rows + [np.arange(n)]),
                                                           np.concatenate(cols + [np.arange(n)]))), shape=(n, n))
        bc = np.concatenate(bcol)
        # columns of B are the known pixels next to the holes only (compressed)
        self._border, inv = np.unique(bc, return_inverse=True)
        self._b = sp.csr_matrix((np.concatenate(bval), (np.concatenate(brow), inv)), shape=(n, len(self._border)))
        self._farw = farw
        self._lu = spl.splu(a, permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
        log.debug("inpaint: %d hole pixels (%d interpolated, margin %d px), %d border pixels", len(self.holes), n,
                  margin, len(self._border))

    @property
    def size(self) -> int:
        """Number of inpainted pixels."""
        return int(len(self.holes))

    @property
    def border(self) -> np.ndarray:
        """Flat indices of the known pixels the interpolation reads (4-neighbours of the holes)."""
        return self._border if self._lu is not None else np.zeros(0, np.int64)

    def fill(self, field: np.ndarray, average) -> np.ndarray:
        """Inpaint a per-pixel field into the holes.

        Parameters
        ----------
        field : (P,) or (P, C) float
            Values at every pixel (only the known ones next to holes are read).
        average : float or (C,) float
            The value of the far hole pixels (the scene average of the field).

        Returns
        -------
        values : (N,) or (N, C) float32
            At :attr:`holes`, in that order.
        """
        t = np.asarray(field)
        avg = np.asarray(average, dtype=np.float64)
        out = np.empty((len(self.holes),) + t.shape[1:], np.float32)
        if self._lu is not None:
            rhs = self._b @ np.asarray(t[self._border], dtype=np.float64)
            rhs += self._farw.reshape((-1,) + (1,) * (t.ndim - 1)) * avg
            out[: self.n_unknown] = self._lu.solve(rhs)
        out[self.n_unknown:] = avg.astype(np.float32)
        return out

    def cached(self, key, make):
        """``make()`` once per ``key`` (least recently used dropped beyond ``config.cache_size``)."""
        got = self._cache.get(key)
        if got is None:
            got = make()
            if self.config.cache_size > 0:
                self._cache[key] = got
                while len(self._cache) > self.config.cache_size:
                    self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        return got
