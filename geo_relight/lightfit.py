"""Inverse-rendering light fit through the depth mesh: the guide of the §3.2 decomposition.

:func:`estimate_room_light` fits the lighting of a frame to its image on its
geometry, with one free albedo per chromaticity segment, and returns the
fitted shading that :func:`geo_relight.intrinsic.decompose` uses as the guide
of eq. 17. Every shadow ray goes through :mod:`geo_relight.visibility`.

References
----------
Bao, Z. et al., 2022. Interactive lighting editing system for single indoor
low-light scene images with corresponding depth maps. Visual Informatics.
Ramamoorthi, R., Hanrahan, P., 2001. An efficient representation for
irradiance environment maps. SIGGRAPH.
"""

from __future__ import annotations

import logging
import warnings
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy import ndimage

from .geometry import backproject, fill_nearest
from .visibility import directional_light_terms as _directional_light_terms
from .visibility import point_irradiance as _point_irradiance
from .visibility import point_light_terms as _point_light_terms

__all__ = ["LUMA_WEIGHTS", "LIGHT_KINDS", "FittedLight", "RoomLight", "estimate_room_light"]

#: Light kinds :func:`estimate_room_light` can add to the ambient.
LIGHT_KINDS = ("point", "directional")

log = logging.getLogger(__name__)

#: Channel weights ``omega_R, omega_G, omega_B`` of eq. 12 of Bao et al. 2022 (Rec. 601 luma).
LUMA_WEIGHTS = np.array([0.299, 0.587, 0.114], dtype=np.float64)


def _check_inputs(rgb, depth, mask, normals, intrinsics, structure):
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must be (H, W, 3) linear RGB, got shape {rgb.shape}")
    h, w = rgb.shape[:2]
    if h < 3 or w < 3:
        raise ValueError(f"rgb must be at least 3x3 pixels, got {w}x{h}")
    depth = np.asarray(depth)
    if depth.shape != (h, w):
        raise ValueError(f"depth must be (H, W) = {(h, w)} like rgb, got {depth.shape}")
    mask = np.asarray(mask)
    if mask.shape != (h, w):
        raise ValueError(f"mask must be (H, W) = {(h, w)} like rgb, got {mask.shape}")
    if mask.dtype != bool:
        raise TypeError(f"mask must be a bool array, got dtype {mask.dtype}")
    normals = np.asarray(normals)
    if normals.shape != (h, w, 3):
        raise ValueError(f"normals must be (H, W, 3) = {(h, w, 3)}, got {normals.shape}")
    for name in ("fx", "fy", "cx", "cy", "width", "height"):
        if not hasattr(intrinsics, name):
            raise TypeError(f"intrinsics must be a geo_relight.camera.Intrinsics, got {type(intrinsics).__name__}")
    if (int(intrinsics.width), int(intrinsics.height)) != (w, h):
        raise ValueError(f"intrinsics are for {intrinsics.width}x{intrinsics.height} but rgb is {w}x{h}")
    rgb = rgb.astype(np.float64)
    if not np.all(np.isfinite(rgb)):
        raise ValueError("rgb must be finite (no NaN/inf)")
    if rgb.min() < 0:
        raise ValueError(f"rgb must be linear and >= 0, got minimum {rgb.min():.3g}")
    if structure is not None:
        structure = np.asarray(structure, dtype=np.float64)
        if structure.shape not in ((h, w), (h, w, 3)):
            raise ValueError(f"structure must be (H, W) or (H, W, 3) = {(h, w)}, got {structure.shape}")
        if not np.all(np.isfinite(structure)):
            raise ValueError("structure must be finite")
    return rgb, np.asarray(depth, dtype=np.float64), mask, normals.astype(np.float64), structure



class RoomLight(NamedTuple):
    """Room lighting fitted by :func:`estimate_room_light` (gray, up to the albedo scale).

    Attributes
    ----------
    irradiance : (9,) float64
        SH irradiance ``E_lm`` (order 2, index ``l*l+l+m``) of the ambient,
        so that ``E(n) = sum E_lm Y_lm(n)``; bands above the fitted order are
        0. (Before 2026-12-14 this held the radiance ``L_lm = E_lm / A_l``.)
    light_position : (3,) float64
        The first (strongest) fitted point light, metres, camera frame;
        zeros if the fit chose none.
    light_intensity : float
        Its ``P`` (0 if none).
    shading : (H, W) float32
        The model ``S = E(n) AO + sum_j P_j g_j V_j`` on the given geometry
        (hard visibility ``V_j``), floored at 1 % of its 99th percentile.
    segments : int
        Number of chromaticity segments that entered the fit.
    lights : tuple of FittedLight
        Every light the model selection kept, the key light (largest mean
        contribution) first.
    unshadowed : (H, W) float32
        The same model without cast shadows (``V_j = 1``).
    shadow : (H, W) float32
        Predicted shadow ratio in [0.01, 1]: the model with soft visibility
        (``V_j`` blurred over ``shadow_softness`` of the width) over
        ``unshadowed``; the prior of ``H`` (eq. 11) in
        :func:`geo_relight.intrinsic.decompose`.
    selection : tuple of (str, float)
        The models tried, in order, and their Bayesian information criterion
        (``"ambient"``, then ``"+point"`` / ``"+directional"`` /
        ``"+aperture"`` / ``"+masked"``); the last
        one tried that did not lower it was rejected.
    labels : (H, W) int32
        The chromaticity segment of each pixel (one free albedo each in the
        fit), -1 where there is no geometry.
    """

    irradiance: np.ndarray
    light_position: np.ndarray
    light_intensity: float
    shading: np.ndarray
    segments: int
    lights: tuple = ()
    unshadowed: np.ndarray | None = None
    shadow: np.ndarray | None = None
    selection: tuple = ()
    labels: np.ndarray | None = None


class FittedLight(NamedTuple):
    """One light found by :func:`estimate_room_light`.

    Attributes
    ----------
    kind : {"point", "directional"}
    vector : (3,) float64
        Position in metres (point) or unit direction from the scene toward
        the light (directional), camera frame.
    intensity : float
        ``P`` of its term: ``P max(0, n.(l - p)) / |l - p|^3 V`` (point) or
        ``P max(0, n.d) V`` (directional), in the units of the gray image up to
        the albedo scale.
    aperture : bool
        A directional light whose visibility is not the depth mesh's but read
        from the image (a sun through an opening the camera does not see; see
        ``aperture_lights`` of :func:`estimate_room_light`).
    visibility : (H, W) float32 or None
        For a directional light found with ``masked_lights``: its free
        visibility mask in [0, 1] at the input's size (the shadow of
        occluders outside the depth mesh, a window frame behind the camera),
        all of its visibility (the term is ``P max(0, n.d) visibility``).
        None otherwise.
    """

    kind: str
    vector: np.ndarray
    intensity: float
    aperture: bool = False
    visibility: np.ndarray | None = None



#: Most rounds of the alternating least squares of :func:`estimate_room_light` (it stops on convergence).
_ALS_ROUNDS = 2000

#: Fewest pixels with depth and normal that :func:`estimate_room_light` fits to.
_ROOM_LIGHT_MIN_PIXELS = 500


def _with_geometry(mask: np.ndarray, depth: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Pixels of ``mask`` with a surface (:func:`geo_relight.geometry.valid_depth`) and a (unit) normal."""
    from .geometry import valid_depth

    return np.asarray(mask, bool) & valid_depth(depth) & (np.linalg.norm(normals, axis=2) > 0.5)


def _segment_als(y: np.ndarray, basis: np.ndarray, seg: np.ndarray, k: int, w: np.ndarray, iters: int,
                 penalty: np.ndarray | None = None, tol: float = 1e-9):
    """Alternating least squares of ``y = rho[seg] * (basis @ theta)``; returns theta, rho, weighted SSE.

    Written by hand: the bilinear model (one free albedo per segment times a
    shared linear lighting model) has no library solver; each half-step is a
    closed-form weighted least-squares solve (``q x q`` normal equations, then
    a per-segment ratio). ``penalty`` (q,) adds the ridge
    ``sum_j penalty_j tr(G) / q theta_j^2`` (``G`` the normal matrix), so its
    strength is relative to the data's. Runs until the weighted SSE changes by
    less than ``tol`` relative (at most ``iters`` rounds): ALS creeps along
    the valley of the bilinear gauge, and on a noise-free synthetic room with
    the true geometry 30 rounds still had the ambient's band 1 wrong
    (y, z: -0.31, 0.36 of the constant term against the true -0.47, 0.08),
    300 rounds had it right (-0.51, 0.05).

    Both half-steps need only per-segment moments, computed once:
    ``G_k = sum_{p in k} w_p b_p b_p^T`` and ``c_k = sum_{p in k} w_p y_p b_p``.
    With ``a_p = rho_{k(p)} b_p`` the normal matrix is ``sum_k rho_k^2 G_k``
    and its right-hand side ``sum_k rho_k c_k``; for fixed ``theta`` the
    segment ratio is ``rho_k = c_k . theta / (theta^T G_k theta)``. So a round
    costs ``O(k q^2)`` plus one residual for the stopping test, instead of
    rebuilding the ``(P, q)`` design: the same iterates to rounding, a few
    times faster (``docs/notes/speed.md``).
    """
    rho = np.ones(k)
    q = basis.shape[1]
    pen = np.zeros(q) if penalty is None else np.asarray(penalty, dtype=np.float64)
    bw = basis * w[:, None]
    g_k = np.zeros((k, q, q))
    c_k = np.zeros((k, q))
    for j in range(k):
        sel = seg == j
        g_k[j] = bw[sel].T @ basis[sel]
        c_k[j] = y[sel] @ bw[sel]
    g_flat = g_k.reshape(k, q * q)
    pen_q = pen / q
    tiny = 1e-9 * np.eye(q)
    prev = np.inf
    for _ in range(iters):
        gram = ((rho * rho) @ g_flat).reshape(q, q)
        theta = np.linalg.solve(gram + np.diag(pen_q * np.trace(gram)) + tiny, rho @ c_k)
        rho = (c_k @ theta) / ((g_k @ theta) @ theta + 1e-12)
        r = y - rho[seg] * (basis @ theta)
        sse = float(w @ (r * r))
        pos = np.sort(rho[rho > 0])  # the median of at most k values (np.median's overhead dominates here)
        m = pos.size
        scale = (float(pos[m // 2]) if m % 2 else float((pos[m // 2 - 1] + pos[m // 2]) / 2)) if m else 1.0
        rho, theta = rho / scale, theta * scale  # the product is unchanged: only the gauge is fixed
        if prev - sse <= tol * max(sse, 1e-300):
            break
        prev = sse
    r = y - rho[seg] * (basis @ theta)
    return theta, rho, float(np.sum(w * r * r))


def _distinct_rows(x: np.ndarray, at_most: int) -> int:
    """``min(at_most, number of distinct rows of x)`` for an (N, 2) float array, without sorting all N rows.

    ``np.unique(x, axis=0)`` sorts every row as a structured value (0.3 s for the 300k chromaticities
    of a 640x480 frame); the rows viewed as complex numbers sort in 1-D, and a prefix that already has
    ``at_most`` distinct rows settles it.
    """
    z = np.ascontiguousarray(x, dtype=np.float64).view(np.complex128).ravel()
    if np.unique(z[:4096]).size >= at_most:
        return at_most
    return min(at_most, int(np.unique(z).size))


def _kmeans_labels(points: np.ndarray, k: int, seed: int) -> np.ndarray:
    """k-means++ labels of ``points`` (scipy ``kmeans2``), its empty-cluster warnings silenced.

    ``k`` is at most the number of distinct points (the caller's check), so an empty cluster is
    harmless: nothing wrong with the labels, nothing for the user to act on.
    """
    from scipy.cluster.vq import kmeans2

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        warnings.filterwarnings("ignore", "One of the clusters is empty", UserWarning)
        _, lab = kmeans2(points, k, minit="++", seed=np.random.default_rng(seed))
    return lab


def estimate_room_light(
    rgb: np.ndarray,
    depth: np.ndarray,
    mask: np.ndarray,
    normals: np.ndarray,
    intrinsics,
    *,
    clusters: int = 8,
    samples: int = 3000,
    candidates: int = 100,
    refine_rounds: int = 5,
    seed: int = 0,
    max_jump: float = 0.05,
    max_width: int = 640,
    ao: bool = True,
    ao_t_min: float = 0.1,
    ridge: float = 0.01,
    normal_window: float | None = 16.0,
    max_lights: int = 3,
    kinds: tuple = LIGHT_KINDS,
    shadow_softness: float = 0.003,
    image_shadows: bool = False,
    aperture_lights: bool = False,
    min_gain: float = 0.02,
    weight_power: float = 0.0,
    refit_kinds: bool = False,
    masked_lights: bool = False,
    mask_cell: float = 0.05,
    mask_smooth: float = 0.1,
    mask_rounds: int = 3,
    mask_recolour: bool = True,
    mask_penalty: float = 1.0,
    mask_binary: bool = True,
    aperture_em: int = 0,
    aperture_em_tol: float = 1.0,
    aperture_fill: float = 0.0,
    aperture_invariant: bool = False,
) -> RoomLight:
    """Fit an SH ambient plus point and directional lights with cast shadows to the image (inverse rendering).

    The model is ``Y(p) = rho_k(p) [E(n_p) AO(p) + sum_j P_j g_j(p)]`` with
    ``E`` an order-2 SH irradiance, ``AO`` an ambient obscurance ray cast
    through the depth mesh (``ao``), and lights chosen by evidence: a point
    light ``g = max(0, n.(l - p)) / |l - p|^3 V(p, l)`` or a directional one
    (a sun) ``g = max(0, n.d) V(p, d)``, ``V`` ray cast through the depth mesh
    (:mod:`geo_relight.visibility`), and one free albedo ``rho_k`` per
    *chromaticity segment*: k-means (scipy) of the Gaussian-smoothed rg
    chromaticity into ``clusters`` groups, not necessarily connected. Same
    chromaticity is taken for the same albedo up to texture, which then acts as
    noise of the fit; grouping surfaces of several orientations (the walls of
    a room) in one segment is what makes ``E`` and ``l`` identifiable.

    Parameters
    ----------
    rgb : (H, W, 3) float
        Linear RGB.
    depth, mask, normals, intrinsics
        As for :func:`decompose` (raw or refined geometry); ``normals`` only
        select the valid pixels unless ``normal_window`` is None.
    clusters : int
        Number of chromaticity segments.
    samples : int
        About this many pixels (a regular stride) enter the fit.
    candidates : int
        Random light positions tried in the box of the points (2nd-98th
        percentiles, 10 % margin).
    refine_rounds : int
        Then this many rounds of ``candidates / 2`` Gaussian samples around the
        best position so far, the radius shrinking from 10 % of the box
        diagonal by 0.6 per round.
    seed : int
        Seed of the k-means and of the candidates (the result is deterministic).
    max_jump : float
        Relative depth step at which the occluder mesh is cut.
    max_width : int
        The fit runs on the image reduced by an integer factor to at most
        this width (colour block-averaged, geometry sampled), and its shading
        is resized back bilinearly in the log.
    ao : bool
        Multiply the ambient by an ambient obscurance ray cast through the
        depth mesh (:func:`geo_relight.geometry.ambient_obscurance`, 32 rays,
        0.6 m; on every 4th pixel for the output, resized).
    ao_t_min : float
        Occluders nearer than this along an AO ray are ignored (metres): on a
        raw Kinect-like depth the surface's own noise otherwise darkens it
        everywhere.
    normal_window : float or None
        The fit's own normals: side-window planes of ``depth``
        (:func:`geo_relight.geometry.side_window_normals`) with this radius
        in pixels at 640 wide (scaled with the width), the refinement's
        normal estimator and window. ``None`` fits on ``normals`` as given.
        On refined inputs the two are the same; on raw Kinect-like depth
        the per-pixel PCA normals scatter ``n . (l - p)`` and the fitted
        light came out 3-5x too weak. Reflectance si-MSE / input-as-albedo
        of :func:`decompose` with raw inputs, seed 0 (tuning, 640x480):
        given normals 0.561, radius 8: 0.495, 16: 0.426, 24: 0.463,
        32: 0.476; refined inputs: given normals 0.404, radius 16: 0.404,
        24: 0.438, 32: 0.520.
    max_lights : int
        Most lights added to the ambient (0: the ambient alone).
    kinds : tuple of str
        Light kinds the selection may add (:data:`LIGHT_KINDS`).
    shadow_softness : float
        Standard deviation of the blur of each light's visibility, as a
        fraction of the width (soft shadow edges of ``RoomLight.shadow``).
    image_shadows : bool
        Read the key light's visibility from the image where its term is at
        least a quarter of the rest of the model: lit where ``(y / rho_k -
        S_other) / (P g0) > 1/2``, then a morphological closing over 4 % of
        the width (the dark cells of a texture of one chromaticity read as
        shadow), instead of the depth mesh's. It sees cast
        shadows of occluders outside the depth mesh (a window frame behind
        the camera, trees off screen); ``shading`` and ``shadow`` then use it.
    min_gain : float
        A light is kept only if it lowers the criterion by more than
        ``min_gain`` per sample beyond its parameters' ``log N`` each: the
        residuals of textured surfaces are far from Gaussian, and with the
        bare criterion spurious lights of small gains (15-31 on 3000 samples,
        against 126-625 for true ones; synthetic seed 0 of each family at
        320x240) were kept and cast wrong shadows.
    weight_power : float
        In [0, 2]: the least squares of the search and of the fit weight
        each sample by ``1 / max(y, y_f)^p`` (``y_f`` 2 % of the 99th
        percentile of the luma): 0 (default) is the plain (absolute) error,
        2 the relative error, close to the log residual the criterion scores.
        The relative fit is less ruled by the brightest pixels (sun next to
        deep shadow), but it places point lights less well on a noise-free
        untextured room (``tests/test_lightfit.py``), and on the tuning data
        it traded Sintel for the sun rooms (figures:
        docs/notes/intrinsic_others_data.md).
    refit_kinds : bool
        In each round, refit the model with every kind's best candidate and
        keep the one with the lower criterion, instead of refitting only the
        candidate of the lower search energy (default). Opt-in: it helped on
        the tuning data, not on the evaluation data
        (docs/notes/intrinsic_others_data.md).
    aperture_lights : bool
        Also try, in each round, a directional light whose visibility during
        the search is the set of samples at least 1.65 times brighter than
        the ambient-only fit (its lit patch), not the depth mesh: a sun
        through a window behind the camera, whose frame is not in the mesh,
        would otherwise be placed where the mesh shadows most of the room.
        At full size its visibility is read from the image (as with
        ``image_shadows``).
    masked_lights : bool
        Also try, in each round, a *masked directional* light (at most one):
        ``g = max(0, n.d) m(p)``, with ``m`` a free visibility mask in
        [0, 1] that stands for all of its occlusion, including occluders
        outside the depth mesh (a window frame behind the camera, trees or
        buildings off screen). The mesh's own shadows are not used: with them
        the search preferred directions whose mesh shadows carve out the lit
        patch (as the plain directional light does). ``m`` is bilinear on a
        grid of nodes ``mask_cell`` of the width apart and is fitted with
        ``d`` by alternation: ``m`` starts as the samples at least 1.65 times
        brighter than the search's base with one level per segment (the lit
        patch), then ``mask_rounds`` times: (``mask_recolour``) the segments
        are redone with the light's colour divided out, ``d`` is searched
        with ``m`` fixed, the powers and albedos refitted (ALS), and ``m``
        refitted with the rest fixed by bounded, smoothness-regularised
        linear least squares (:func:`scipy.optimize.lsq_linear`, bounds
        [0, 1], weight ``mask_smooth`` on squared differences of neighbouring
        nodes relative to the data's; the gauge of ``P m`` fixed by
        ``max m = 1``). The light is then scored by the same criterion as the
        other kinds, the mask's cost included, and always refitted beside
        the other kinds' best (its search energy is lower by construction).
        Its visibility is in ``FittedLight.visibility``.
    mask_cell, mask_smooth, mask_rounds : float, float, int
        Grid spacing (fraction of the width), smoothness weight and
        alternation rounds of the masked light.
    mask_binary : bool
        Threshold the fitted nodes at 1/2 (a hard shadow, bilinear between
        nodes) and cost the mask by its description length: a chain code of
        ``log 3`` nats per node edge on its boundary plus ``log(nodes)`` per
        connected piece, in the criterion's units. Otherwise the mask stays
        continuous and costs the trace of the hat matrix of its penalised
        least squares over the nodes off the bounds; with the default grid
        that was 130-240 parameters and the criterion never kept the light,
        even the true sun of a noise-free room.
    mask_recolour : bool
        The light's colour relative to the rest (log, per channel,
        luma-neutral) is read from the chromaticity step across the mask's
        edges (median over pairs of a lit pixel and its nearest unlit one on
        the same surface) and divided out before the chromaticity is
        clustered again; 2 more parameters. Without it a sunlit patch has
        segments of its own (warm sun, bluish sky) whose albedos explain it.
    mask_penalty : float
        Factor on the mask's cost in the criterion (1: the criterion as
        stated; for experiments).
    aperture_em : int
        0 (default): off. Otherwise, when the selection kept an aperture light
        (``aperture_lights``), alternate at most this many rounds of (E) its
        visibility on the samples read from the image with the current model
        (the rule of the final read: ``v = (y / rho_k - S_other) / (P g0)``
        where the light's term is at least a quarter of the rest, lit where
        ``v > 1/2``, elsewhere the previous mask; a closing over 4 % of the
        width) and (M) its direction searched again with that mask as its
        visibility (times the depth mesh's, as in the first search), the
        powers and albedos refitted; the new direction is kept only if the
        criterion under the new mask is lower than with the old direction.
        It stops when the direction moves less than ``aperture_em_tol``
        degrees and the mask changes on under 0.5 % of the samples. Then
        every other light whose removal raises the criterion by less than
        ``min_gain`` per sample is dropped (weakest first, the rounds rerun
        after each drop): lights selected before the aperture light may have
        stood in for it. And the final read is of the aperture light even
        if it is not the key light. A lit patch on one plane leaves the
        direction unidentified (only ``P (n . d)`` is); what the rounds do
        on the sun rooms: docs/notes/intrinsic_others_data.md.
    aperture_em_tol : float
        Degrees: the rounds stop when the direction moves less (and the mask
        is stable).
    aperture_fill : float
        0 (default): off. Otherwise, in the final read of an aperture light's
        visibility, its unlit holes (unlit regions not touching the image's
        border) of at most this fraction of the image's area are set lit,
        and the result is multiplied by the depth mesh's visibility along
        the light's direction: an opening's lit patch has no holes of its own,
        so a hole is dark texture of one chromaticity, a segment whose albedo
        absorbed the light, or the cast shadow of an object in the depth
        mesh, which the mesh puts back. 1 fills every hole.
    aperture_invariant : bool
        With ``aperture_em``, before its rounds: redo the chromaticity
        segments by k-means of the log chromaticity with its component along
        the warm-cool axis ``(1, 0, -1)`` (luma-neutral) removed, and refit. A
        sunlit patch differs from the same surface in shadow along that axis
        (warm sun, bluish sky), so it no longer gets a segment whose albedo
        absorbs the sun; albedos that differ only along the axis are merged.
        Experimental (its results: docs/notes/intrinsic_others_data.md).
    ridge : float
        Ridge weight on the ambient's radiance coefficients of bands 1-2 in
        the final fit, relative to the trace of its normal matrix over the
        number of unknowns (:func:`_segment_als`); the constant ambient and
        the point light are free. It guards against explaining albedo
        differences inside a chromaticity segment by band-2 terms: on seed 0
        with refined inputs the fit without it has ``|L_2m / L_00|`` up to
        0.9 and band 1 pointing the wrong way (the synthetic rooms' band 2 is
        at most 0.15-0.23). Seed 0 (tuning, 640x480), reflectance si-MSE /
        input-as-albedo of :func:`decompose`, raw | refined inputs: 0:
        0.555 | 0.408; 0.01: 0.561 | 0.404; 0.1: 0.576 | 0.442.

    Returns
    -------
    RoomLight

    Notes
    -----
    Model selection is greedy: start from the ambient alone; in each round
    search the best point light and the best directional light on top of the
    current model, keep the one with the lower search energy (with
    ``refit_kinds``: refit the model with each and keep the one with the
    lower criterion), refit everything, and accept it if the Bayesian
    information criterion
    ``N log(L / N) + p log N`` drops by more than ``min_gain N`` (``L`` the sum of the squared log
    residuals, truncated at 2.5 robust standard deviations of the
    ambient-only fit; ``p`` the segment albedos, the SH coefficients, 4 per
    point light and 3 per directional one); stop at the first rejection or
    at ``max_lights``. The first round searches against a constant ambient
    times AO, as the single-light fit did, so ``max_lights=1,
    kinds=("point",)`` is that fit.

    The light search scores each candidate position with a constant ambient
    (order 0): then the per-segment albedos have a closed form for every
    ratio of point light to ambient, and the score is one pass over the
    samples (variable projection). Directions start from a Fibonacci sphere
    of ``2 candidates``. The final fit at the found position uses
    order 2 by alternating least squares and drops outliers beyond 2.5
    robust standard deviations of the log residual, twice; if that ambient
    has a negative mean or is negative on more than 2 % of the samples,
    orders 1 and then 0 are fitted instead (never on the synthetic rooms;
    on 2 of the 9 real frames with their raw depth and normals). Measured at
    640x480 on the synthetic rooms (2026-12-14, converged fit on side-window
    normals), distance of the found light to the true one, raw | refined
    depth: seed 0 (tuning) 0.30 | 0.25 m, seeds 1-3 0.18-0.49 | 0.14-0.37 m.
    With
    ``ao`` (``ao_t_min`` 0.1 m) seed 0's reflectance si-MSE / input-as-albedo
    in :func:`decompose` went from 0.639 | 0.575 to 0.555 | 0.531
    (``ao_t_min`` 0.2: 0.580 | 0.555; 0.05 at 320x240: worse than none on raw
    inputs).
    """
    import cv2

    from .geometry import ambient_obscurance, depth_raycaster
    from .sh import lambert_bands, sh_basis

    if not (np.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"estimate_room_light: ridge must be a number >= 0, got {ridge!r}")
    if normal_window is not None and not (np.isfinite(normal_window) and normal_window > 0):
        raise ValueError(f"estimate_room_light: normal_window must be > 0 pixels or None, got {normal_window!r}")
    if int(max_lights) != max_lights or max_lights < 0:
        raise ValueError(f"estimate_room_light: max_lights must be an integer >= 0, got {max_lights!r}")
    kinds = tuple(kinds)
    if not kinds or any(kd not in LIGHT_KINDS for kd in kinds):
        raise ValueError(f"estimate_room_light: kinds must be a non-empty subset of {LIGHT_KINDS}, got {kinds!r}")
    if not (np.isfinite(weight_power) and 0 <= weight_power <= 2):
        raise ValueError(f"estimate_room_light: weight_power must be in [0, 2], got {weight_power!r}")
    if not (np.isfinite(shadow_softness) and shadow_softness >= 0):
        raise ValueError(f"estimate_room_light: shadow_softness must be >= 0, got {shadow_softness!r}")
    if not (np.isfinite(mask_cell) and 0 < mask_cell <= 1):
        raise ValueError(f"estimate_room_light: mask_cell must be in (0, 1], got {mask_cell!r}")
    if not (np.isfinite(mask_smooth) and mask_smooth >= 0):
        raise ValueError(f"estimate_room_light: mask_smooth must be >= 0, got {mask_smooth!r}")
    if not (np.isfinite(mask_penalty) and mask_penalty >= 0):
        raise ValueError(f"estimate_room_light: mask_penalty must be >= 0, got {mask_penalty!r}")
    if int(mask_rounds) != mask_rounds or mask_rounds < 1:
        raise ValueError(f"estimate_room_light: mask_rounds must be an integer >= 1, got {mask_rounds!r}")
    if int(aperture_em) != aperture_em or aperture_em < 0:
        raise ValueError(f"estimate_room_light: aperture_em must be an integer >= 0, got {aperture_em!r}")
    if not (np.isfinite(aperture_em_tol) and aperture_em_tol >= 0):
        raise ValueError(f"estimate_room_light: aperture_em_tol must be >= 0 degrees, got {aperture_em_tol!r}")
    if not (np.isfinite(aperture_fill) and 0 <= aperture_fill <= 1):
        raise ValueError(f"estimate_room_light: aperture_fill must be in [0, 1], got {aperture_fill!r}")
    rgb, depth, mask, normals, _ = _check_inputs(rgb, depth, mask, normals, intrinsics, None)
    h_full, w_full = rgb.shape[:2]
    f = max(1, int(np.ceil(w_full / float(max_width))))
    if f > 1:  # work at <= max_width: colour block-averaged, geometry sampled at the block centres
        h, w = h_full // f, w_full // f
        rgb = cv2.resize(rgb[: h * f, : w * f], (w, h), interpolation=cv2.INTER_AREA)
        sl = (slice(f // 2, h * f, f), slice(f // 2, w * f, f))
        depth, mask, normals = np.asarray(depth)[sl], np.asarray(mask)[sl], np.asarray(normals)[sl]
        intrinsics = intrinsics.scaled(w, h)
    h, w = rgb.shape[:2]
    geo = _with_geometry(mask, depth, normals)
    if geo.sum() < _ROOM_LIGHT_MIN_PIXELS:
        raise ValueError(
            f"estimate_room_light needs >= {_ROOM_LIGHT_MIN_PIXELS} pixels with depth and normal, got {int(geo.sum())}"
        )
    if normal_window is not None:
        from .geometry import scale_window, side_window_normals

        radius = scale_window(normal_window, w)
        sw = side_window_normals(np.where(geo, depth, 0.0).astype(np.float32), geo, intrinsics, radius=radius)
        normals = np.where(geo[..., None], sw, 0.0).astype(np.float32)
    dfill, nfill = fill_nearest(geo, np.asarray(depth, np.float32), np.asarray(normals, np.float32))
    scene, _ = depth_raycaster(np.where(geo, depth, 0).astype(np.float32), geo, intrinsics, max_jump=max_jump)
    pts = backproject(dfill, intrinsics).reshape(-1, 3).astype(np.float64)
    nrm = nfill.reshape(-1, 3).astype(np.float64)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)

    # chromaticity segments
    sig = max(1.0, 3.0 * w / 320.0)
    blur = ndimage.gaussian_filter(np.maximum(rgb, 0.0), (sig, sig, 0.0), mode="nearest")
    eps = 1e-3 * max(float(np.percentile(blur @ LUMA_WEIGHTS, 99)), 1e-12)
    chrom = ((blur[..., :2] + eps) / (blur.sum(axis=2) + 3 * eps)[..., None]).reshape(-1, 2)
    flat_geo = geo.ravel()
    pts_c = chrom[flat_geo]
    # a gray or one-coloured image has fewer distinct chromaticities than clusters: k-means++ would divide
    # by zero and leave clusters empty (warnings for the user, nothing wrong with the labels)
    k_c = max(1, _distinct_rows(np.round(pts_c, 4), int(clusters)))
    lab = _kmeans_labels(pts_c, k_c, seed)
    seg_full = np.full(h * w, -1)
    seg_full[flat_geo] = lab

    stride = max(1, int(round(np.sqrt(flat_geo.sum() / float(samples)))))
    sub = np.zeros((h, w), bool)
    sub[::stride, ::stride] = True
    idx = np.flatnonzero(sub.ravel() & flat_geo)
    seg_ids, seg = np.unique(seg_full[idx], return_inverse=True)
    k = int(seg.max()) + 1
    y = (rgb @ LUMA_WEIGHTS).ravel()[idx]
    p_s, n_s = pts[idx], nrm[idx]
    bands = lambert_bands(2)
    b_env = sh_basis(n_s, 2) * bands[None, :]
    ao_s = np.ones(idx.size)
    if ao:
        # occluders nearer than ao_t_min are the sensor's own noisy surface: ignored
        ao_s = ambient_obscurance(scene, p_s, n_s, t_min=ao_t_min)
        b_env = b_env * ao_s[:, None]

    ts = np.concatenate([[0.0], np.logspace(-3, 3, 61)])
    onehot = sp.csr_matrix((np.ones(idx.size), (np.arange(idx.size), seg)), shape=(idx.size, k))
    # sample weights of the least squares: 1 (absolute error) or 1 / y^2 (relative error, i.e. close to the
    # log residual the criterion scores), y floored at 2 % of its 99th percentile
    y_floor = 0.02 * max(float(np.percentile(y, 99)), 1e-12)
    w_rel = 1.0 / np.maximum(y, y_floor) ** float(weight_power)
    w_rel = w_rel / float(np.mean(w_rel))
    yy = float(np.sum(w_rel * y * y))

    aperture = {"s": None}  # the image's lit mask on the samples, for a sun through an unseen opening
    # the masked light's grid: bilinear weights of the samples (and of every pixel, for the output)
    cell = max(2.0, float(mask_cell) * w)
    nx, ny = int(np.ceil((w - 1) / cell)) + 1, int(np.ceil((h - 1) / cell)) + 1
    interp_s = _bilinear_matrix(idx % w / cell, idx // w / cell, nx, ny) if masked_lights else None
    masked = {"node": None, "all": None}  # the masked light's node values (nx * ny,) in the fit being scored

    def terms(kind, vecs, p_, n_):
        if kind == "point":
            return _point_light_terms(scene, p_, n_, np.asarray(vecs, np.float64).reshape(-1, 3))
        if kind == "masked":  # max(0, n.d) times the free mask (all of its occlusion), on the samples or all pixels
            d_ = np.asarray(vecs, np.float64).reshape(-1, 3)
            m_ = (interp_s if p_ is p_s else interp_all()) @ masked["node"]
            return np.maximum(d_ @ n_.T, 0.0) * m_[None]
        g = _directional_light_terms(scene, p_, n_, np.asarray(vecs, np.float64).reshape(-1, 3))
        if kind == "aperture":  # only on the samples: lit where the image is much brighter than the ambient fit
            g = g * aperture["s"][None]
        return g

    def search(kind, base, rng):
        """Best position (point) or direction (directional) of one more light on top of ``base``."""
        b_ = np.bincount(seg, w_rel * y * base, k)
        d_ = np.bincount(seg, w_rel * base * base, k)

        def energies(vecs):
            # y = c_k (base + t g): for a fixed ratio t the per-segment scales c_k are closed-form, so
            # SSE(t) follows from per-segment sums (variable projection)
            g = terms(kind, vecs, p_s, n_s)  # (C, P)
            c_ = np.asarray(onehot.T @ (g * (w_rel * y)).T).T  # (C, K)
            e_ = np.asarray(onehot.T @ (g * (w_rel * base)).T).T
            f_ = np.asarray(onehot.T @ (g * g * w_rel).T).T
            gs = np.array([np.median(r[r > 0]) if np.any(r > 0) else 1.0 for r in g])
            t = ts[None, :, None] / gs[:, None, None]  # (C, T, 1)
            num = (b_[None, None] + t * c_[:, None]) ** 2
            den = np.maximum(d_[None, None] + 2 * t * e_[:, None] + t * t * f_[:, None], 1e-12)
            return yy - (num / den).sum(axis=2).max(axis=1)

        if kind == "point":  # random candidates in the box of the points, then shrinking balls
            cand = lo + rng.random((int(candidates), 3)) * (hi - lo)
            radius = 0.1 * float(np.linalg.norm(hi - lo))
        else:  # directions: a Fibonacci sphere, then shrinking cones
            cand = _fibonacci_sphere(2 * int(candidates))
            radius = 0.25
        e = energies(cand)
        vec, best = cand[int(np.argmin(e))], float(np.min(e))
        for _ in range(int(refine_rounds)):
            cand = vec[None] + rng.normal(0.0, radius, (int(candidates) // 2, 3))
            if kind != "point":
                cand /= np.maximum(np.linalg.norm(cand, axis=1, keepdims=True), 1e-12)
            e = energies(cand)
            if float(np.min(e)) < best:
                vec, best = cand[int(np.argmin(e))], float(np.min(e))
            radius *= 0.6
        return np.asarray(vec, dtype=np.float64), best

    def fit(components):
        """ALS fit of the ambient (orders 2, 1, 0) plus the lights' powers at fixed geometry."""
        cols = [terms(kind, vec, p_s, n_s)[0] for kind, vec in components]
        for order in (2, 1, 0):
            nb = (order + 1) ** 2
            basis = np.concatenate([b_env[:, :nb]] + [c[:, None] for c in cols], axis=1)
            wts = w_rel.copy()
            pen = np.zeros(basis.shape[1])
            pen[1:nb] = float(ridge)  # bands 1-2 of the ambient; its constant and the lights stay free
            theta, rho, _ = _segment_als(y, basis, seg, k, wts, _ALS_ROUNDS, pen)
            for _ in range(2):  # robust refit: texture and shadow-edge outliers of the log residual
                r = np.log(np.maximum(y, 1e-12)) - np.log(np.maximum(rho[seg] * (basis @ theta), 1e-12))
                med = np.median(r)
                mad = 1.4826 * np.median(np.abs(r - med)) + 1e-12
                wts = (np.abs(r - med) < 2.5 * mad) * w_rel
                theta, rho, _ = _segment_als(y, basis, seg, k, wts, _ALS_ROUNDS, pen)
            if np.median(basis @ theta) < 0:  # the bilinear model is only defined up to a common sign
                theta = -theta
            # an ambient that is negative for many normals is an over-fit: drop to a lower order
            if theta[0] > 0 and np.mean(b_env[:, :nb] @ theta[:nb] <= 0) <= 0.02:
                break
        theta[nb:] = np.maximum(theta[nb:], 0.0)  # a light of negative power is no light
        r = np.log(np.maximum(y, 1e-12)) - np.log(np.maximum(rho[seg] * (basis @ theta), 1e-12))
        return {"theta": theta, "rho": rho, "nb": nb, "basis": basis, "resid": r - np.median(r)}

    def bic(model, n_lights_params, clip):
        # truncated-quadratic log residual (texture and unmodelled edges are outliers) on all samples
        loss = float(np.sum(np.minimum(model["resid"] ** 2, clip * clip)))
        n_par = k + model["nb"] + n_lights_params
        return idx.size * np.log(max(loss, 1e-300) / idx.size) + n_par * np.log(idx.size)

    def solve_mask(a, r, wts):
        """Node values in [0, 1] minimising ``sum w (a m(p) - r)^2 + lam |D m|^2`` (bounded linear LS)."""
        from scipy.optimize import lsq_linear

        sw = np.sqrt(np.maximum(wts, 0.0))
        a_mat = sp.diags(sw * a) @ interp_s
        lam = float(mask_smooth) * float(a_mat.multiply(a_mat).sum()) / (nx * ny)
        rows = sp.vstack([a_mat, np.sqrt(max(lam, 1e-12)) * _grid_differences(nx, ny)]).tocsr()
        rhs = np.concatenate([sw * r, np.zeros(rows.shape[0] - a_mat.shape[0])])
        node = lsq_linear(rows, rhs, bounds=(0.0, 1.0), lsmr_tol="auto").x
        # effective parameters of the mask: the trace of the hat matrix of the penalised least squares on
        # the nodes off the bounds (those at a bound are active constraints)
        free = (node > 1e-3) & (node < 1 - 1e-3)
        if not np.any(free):
            return node, 0.0
        ata = (a_mat.T @ a_mat).toarray()[np.ix_(free, free)]
        dtd = (_grid_differences(nx, ny).T @ _grid_differences(nx, ny)).toarray()[np.ix_(free, free)]
        dof = float(np.trace(np.linalg.solve(ata + lam * dtd + 1e-12 * np.eye(ata.shape[0]), ata)))
        return node, dof

    def invariant_segments():
        """Chromaticity segments blind to the warm-cool (sun / sky) axis of the log chromaticity.

        A sunlit patch differs from the same surface in shadow along that axis (a warm sun, a bluish
        sky): k-means of the log chromaticity with its component along ``(1, 0, -1)`` (luma-neutral)
        removed does not give the patch a segment of its own, so its albedo cannot absorb the light.
        """
        lc = (np.log(blur + eps) - np.log(blur @ LUMA_WEIGHTS + eps)[..., None]).reshape(-1, 3)[flat_geo]
        ax = np.array([1.0, 0.0, -1.0])
        ax = ax - float(ax @ LUMA_WEIGHTS) * np.ones(3) / float(np.sum(LUMA_WEIGHTS))
        ax /= np.linalg.norm(ax)
        basis_ = np.linalg.svd(np.eye(3) - np.outer(ax, ax))[0][:, :2]  # the plane orthogonal to the axis
        proj = np.ascontiguousarray(lc @ basis_)
        lab2 = _kmeans_labels(proj, max(1, _distinct_rows(np.round(proj, 4), int(clusters))), seed)
        sf = np.full(h * w, -1)
        sf[flat_geo] = lab2
        si, sg = np.unique(sf[idx], return_inverse=True)
        k2 = int(sg.max()) + 1
        oh = sp.csr_matrix((np.ones(idx.size), (np.arange(idx.size), sg)), shape=(idx.size, k2))
        return sf, si, sg, k2, oh

    def resegment(m_pix):
        """Chromaticity segments with the masked light's colour divided out (``m_pix`` its mask, fit size).

        A sunlit patch has the light's colour: k-means of the raw chromaticity gives it segments of its own,
        whose albedos then explain it (the mask and those albedos are not identifiable). The light's colour
        relative to the rest, ``tau`` (log, per channel, luma-neutral), is the chromaticity step across the
        mask's edges: the median over pairs of a lit pixel and its nearest unlit one, within one grid cell
        and on the same surface (normals within 18 degrees, depths within 5 %), so that most pairs share
        an albedo; the chromaticity is clustered again with ``exp(m tau)`` divided out.
        """
        m_pix = m_pix.reshape(h, w)
        lc = np.log(blur + eps) - np.log(blur @ LUMA_WEIGHTS + eps)[..., None]
        on, off = geo & (m_pix > 0.5), geo & (m_pix < 0.1)
        tau = np.zeros(3)
        if on.any() and off.any():
            dist, (qi, qj) = ndimage.distance_transform_edt(~off, return_indices=True)
            n_img, z_img = nrm.reshape(h, w, 3), pts[:, 2].reshape(h, w)
            pair = on & (dist <= cell)
            pair &= np.sum(n_img * n_img[qi, qj], axis=2) > 0.95
            pair &= np.abs(z_img - z_img[qi, qj]) < 0.05 * np.maximum(z_img, 1e-6)
            if pair.sum() >= 20:
                step = np.maximum(m_pix[pair] - m_pix[qi[pair], qj[pair]], 0.4)
                tau = np.median((lc[pair] - lc[qi[pair], qj[pair]]) / step[:, None], axis=0)
        tau = tau - float(tau @ LUMA_WEIGHTS)
        corr = blur / np.exp(m_pix[..., None] * tau)
        ch2 = ((corr[..., :2] + eps) / (corr.sum(axis=2) + 3 * eps)[..., None]).reshape(-1, 2)[flat_geo]
        lab2 = _kmeans_labels(ch2, k_c, seed)
        sf = np.full(h * w, -1)
        sf[flat_geo] = lab2
        si, sg = np.unique(sf[idx], return_inverse=True)
        k2 = int(sg.max()) + 1
        oh = sp.csr_matrix((np.ones(idx.size), (np.arange(idx.size), sg)), shape=(idx.size, k2))
        return tau, (sf, si, sg, k2, oh)

    def search_masked(components, model, base, rng):
        """Direction and free mask of a masked directional light on top of ``components`` (alternation).

        With ``mask_recolour`` the segments are redone from each round's mask (:func:`resegment`) and stay
        changed: the caller restores them if the light is not kept.
        """
        nonlocal seg_full, seg_ids, seg, k, onehot
        # the lit patch: samples x 1.65 brighter than the search's base (a constant ambient x AO in the first
        # round) with one level per segment; an order-2 ambient would already explain part of a sunlit floor
        r0 = np.log(np.maximum(y, 1e-12)) - np.log(np.maximum(base, 1e-12))
        lev = np.array([np.median(r0[seg == j]) if np.any(seg == j) else 0.0 for j in range(k)])
        lit = (r0 - lev[seg] > 0.5).astype(np.float64)
        masked["node"], free = solve_mask(np.ones(idx.size), lit, np.ones(idx.size))
        vec, e, tr, tau = None, np.inf, None, np.zeros(3)
        for _ in range(int(mask_rounds)):
            if mask_recolour:
                tau, (seg_full, seg_ids, seg, k, onehot) = resegment(interp_all() @ masked["node"])
            vec, e = search("masked", base, rng)
            tr = fit(components + [("masked", vec)])
            if float(tr["theta"][-1]) <= 0:
                break
            masked["node"], free = update_mask(vec, tr)
        if mask_binary:
            # a hard mask (lit / not lit nodes, bilinear in between) is described by its edges: a chain code
            # of log 3 nats per node edge on the boundary plus log(nodes) per connected piece; the criterion's
            # units are 2 nats (N log(L / N) ~ -2 log-likelihood), in parameters of log N each
            on = (masked["node"] > 0.5).reshape(ny, nx)
            masked["node"] = on.ravel().astype(np.float64)
            edges = int(np.sum(on[:, 1:] != on[:, :-1]) + np.sum(on[1:] != on[:-1]))
            pieces = int(ndimage.label(on)[1] + ndimage.label(~on)[1])
            free = 2.0 * (edges * np.log(3.0) + pieces * np.log(nx * ny)) / np.log(idx.size)
        tr = fit(components + [("masked", vec)])
        log.debug("masked light: tau %s", np.round(tau, 3).tolist())
        return vec, e, tr, masked["node"], free + (2.0 if mask_recolour else 0.0)

    def interp_all():
        if masked.get("all") is None:
            pix = np.arange(h * w)
            masked["all"] = _bilinear_matrix(pix % w / cell, pix // w / cell, nx, ny)
        return masked["all"]

    def update_mask(vec, tr):
        """The masked light's nodes refitted with its direction, power, the albedos and the rest fixed."""
        power = float(tr["theta"][-1])
        other = tr["basis"] @ tr["theta"] - power * tr["basis"][:, -1]
        rho_s = tr["rho"][seg]
        node, dof = solve_mask(rho_s * power * np.maximum(n_s @ vec, 0.0), y - rho_s * other, w_rel)
        top = float(node.max())
        # the gauge of P m: the mask reaches 1 (fully visible somewhere); the next ALS rescales P
        return (node / top if top > 1e-6 else node), dof

    def read_aperture(components, model):
        """The aperture light's visibility read from the image on the samples (the final read's rule).

        ``y = rho_k (S_other + P g0 v)`` solved for ``v`` where the light's term is at least a quarter of the
        rest, lit where ``v > 1/2`` (elsewhere the current mask), then a morphological closing over 4 % of
        the width on the samples' grid (the dark cells of a same-chroma texture inside a lit patch).
        """
        j = next(i for i, (kd, _) in enumerate(components) if kd == "aperture")
        col = model["nb"] + j
        power = float(model["theta"][col])
        other = model["basis"] @ model["theta"] - power * model["basis"][:, col]
        rho_s = model["rho"][seg]
        contrib = power * np.maximum(n_s @ components[j][1], 0.0)
        readable = (rho_s > 0) & (contrib > 0.25 * np.maximum(other, 1e-12))
        with np.errstate(invalid="ignore", divide="ignore"):
            v = (y / np.where(rho_s > 0, rho_s, 1.0) - other) / np.maximum(contrib, 1e-12)
        ys, xs = idx // w // stride, idx % w // stride
        grid = np.zeros((int(ys.max()) + 1, int(xs.max()) + 1), np.uint8)
        grid[ys, xs] = np.where(readable, v > 0.5, aperture["s"] > 0.5)
        size = max(3, int(round(0.04 * w / stride)) | 1)
        grid = cv2.morphologyEx(grid, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
        if aperture_fill > 0:
            grid = _fill_small_holes(grid > 0, float(aperture_fill) * grid.size).astype(np.uint8)
        return grid[ys, xs].astype(np.float64)

    def aperture_em_rounds(components, model):
        """Alternate the aperture light's direction and its image-read visibility (``aperture_em`` rounds)."""
        j = next(i for i, (kd, _) in enumerate(components) if kd == "aperture")
        score_ = bic(model, 0, clip)
        for it in range(int(aperture_em)):
            old_s, old_d = aperture["s"].copy(), np.asarray(components[j][1], np.float64)
            aperture["s"] = read_aperture(components, model)
            col = model["nb"] + j
            base_ = np.maximum(model["basis"] @ model["theta"] - model["theta"][col] * model["basis"][:, col], 0.0)
            base_ = base_ / max(float(np.median(base_[base_ > 0])) if np.any(base_ > 0) else 1.0, 1e-12)
            vec_, _ = search("aperture", base_, np.random.default_rng([seed, 7, it]))
            best = None
            for d_ in (old_d, vec_):  # the old direction under the new mask too: each round may only improve
                comps_ = components[:j] + [("aperture", d_)] + components[j + 1:]
                tr_ = fit(comps_)
                sc_ = bic(tr_, 0, clip)
                if best is None or sc_ < best[0]:
                    best = (sc_, comps_, tr_)
            moved = float(np.degrees(np.arccos(np.clip(best[1][j][1] @ old_d, -1.0, 1.0))))
            changed = float(np.mean(aperture["s"] != old_s))
            log.debug("aperture EM round %d: d %s (%.1f deg), mask changed on %.3f of the samples, criterion "
                      "%.1f -> %.1f", it, np.round(best[1][j][1], 3).tolist(), moved, changed, score_, best[0])
            components, model, score_ = best[1], best[2], best[0]
            if moved < float(aperture_em_tol) and changed < 0.005:
                break
        # lights selected before the aperture light may only have stood in for it (a mesh-shadowed sun at a
        # wrong direction carving the lit patch): drop each whose removal raises the criterion by less than
        # the selection's margin, weakest first
        n_l = lambda comps: sum(4 if kd == "point" else 3 for kd, _ in comps)  # noqa: E731
        score_ = bic(model, n_l(components), clip)
        for i in np.argsort([model["theta"][model["nb"] + i] * float(np.mean(model["basis"][:, model["nb"] + i]))
                             for i in range(len(components))]):
            i = int(i)
            kd_i = components[i][0]
            if kd_i == "aperture":
                continue
            comps_ = components[:i] + components[i + 1:]
            tr_ = fit(comps_)
            sc_ = bic(tr_, n_l(comps_), clip)
            log.debug("aperture EM: without light %d (%s) criterion %.1f against %.1f", i, kd_i, sc_, score_)
            if sc_ < score_ + float(min_gain) * idx.size:
                components, model, score_ = comps_, tr_, sc_
                return aperture_em_rounds(components, model) if len(comps_) else (components, model)
        return components, model

    lo, hi = np.percentile(pts[flat_geo], 2, axis=0), np.percentile(pts[flat_geo], 98, axis=0)
    lo, hi = lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo)
    components: list = []
    model = fit(components)
    # the samples much brighter (x 1.65) than the ambient-only fit: a sun's lit patch when its occluder
    # (a window frame, trees) is not in the depth mesh; the "aperture" kind uses it as the sun's visibility
    aperture["s"] = (model["resid"] > 0.5).astype(np.float64)
    clip = 2.5 * 1.4826 * float(np.median(np.abs(model["resid"]))) + 1e-12  # fixed from the ambient-only fit
    n_par = 0
    score = bic(model, n_par, clip)
    selection = [("ambient", score)]
    for round_ in range(int(max_lights)):
        if round_ == 0:  # against a constant ambient (times AO), as the single-light fit always did
            base = ao_s.copy()
        else:
            base = np.maximum(model["basis"] @ model["theta"], 0.0)
            base = base / max(float(np.median(base[base > 0])) if np.any(base > 0) else 1.0, 1e-12)
        found = []
        tries = list(kinds)
        if "directional" in kinds and aperture_lights and not any(kd == "aperture" for kd, _ in components):
            tries.append("aperture")
        for j, kind in enumerate(tries):
            rng = np.random.default_rng(seed if (round_ == 0 and j == 0) else [seed, round_, j])
            vec, e = search(kind, base, rng)
            found.append((e, kind, vec))
        # refit_kinds: every kind's best candidate is refitted and scored, since the search's energy (the
        # ambient held fixed, no refit) may rank the kinds wrongly; otherwise only the lowest-energy one
        trials = []
        for _, kind, vec in (found if refit_kinds else [min(found, key=lambda t: t[0])]):
            extra = 4 if kind == "point" else 3  # position and power; direction (2) and power
            tr = fit(components + [(kind, vec)])
            trials.append((bic(tr, n_par + extra, clip), kind, vec, tr, extra))
        node_m, recoloured = None, None
        if masked_lights and not any(kd == "masked" for kd, _ in components):
            recoloured = (seg_full, seg_ids, seg, k, onehot)
            # the masked light is always refitted and scored beside the other kinds' best: its search energy
            # (a free mask) is lower by construction, so it must not displace them in the ranking
            vec_m, _, tr_m, node_m, free_m = search_masked(components, model, base,
                                                           np.random.default_rng([seed, round_, 99]))
            if vec_m is not None:
                extra_m = 3 + float(mask_penalty) * free_m
                trials.append((bic(tr_m, n_par + extra_m, clip), "masked", vec_m, tr_m, extra_m))
                log.debug("masked light: d %s, P %.3g, %.1f parameters for %d nodes, criterion %.1f (others %s)",
                          np.round(vec_m, 2).tolist(), float(tr_m["theta"][-1]), free_m, nx * ny, trials[-1][0],
                          [(t[1], round(float(t[0]), 1)) for t in trials[:-1]])
        trial_score, kind, vec, trial, extra = min(trials, key=lambda t: t[0])
        selection.append((f"+{kind}", trial_score))
        if recoloured is not None and not (kind == "masked" and trial_score < score - float(min_gain) * idx.size):
            seg_full, seg_ids, seg, k, onehot = recoloured  # the segments of the masked trial go with it
        if not trial_score < score - float(min_gain) * idx.size:
            if not any(kd == "masked" for kd, _ in components):
                masked["node"] = None
            break
        if kind == "masked":
            masked["node"] = node_m
        elif not any(kd == "masked" for kd, _ in components):
            masked["node"] = None
        components, model, score, n_par = components + [(kind, vec)], trial, trial_score, n_par + extra
    if aperture_em and any(kd == "aperture" for kd, _ in components):
        if aperture_invariant:
            seg_full, seg_ids, seg, k, onehot = invariant_segments()
            model = fit(components)
        components, model = aperture_em_rounds(components, model)
    theta, nb = model["theta"], model["nb"]
    irr = np.zeros(9)
    irr[:nb] = bands[:nb] * theta[:nb]  # the fit's unknowns are radiance (basis Y_lm A_l): E_lm = A_l L_lm
    powers = [float(v) for v in theta[nb:]]
    vis_m = None  # the masked light's mask on every pixel (fit size)
    if masked["node"] is not None:
        vis_m = np.clip(interp_all() @ masked["node"], 0.0, 1.0)
    lights = [FittedLight("directional" if kind in ("aperture", "masked") else kind, np.asarray(vec, np.float64),
                          pw, kind == "aperture", vis_m.reshape(h, w).astype(np.float32) if kind == "masked" else None)
              for (kind, vec), pw in zip(components, powers, strict=True)]
    # key light first: the largest mean contribution over the samples
    contrib = [pw * float(np.mean(model["basis"][:, nb + i])) for i, pw in enumerate(powers)]
    lights = [lights[i] for i in np.argsort(contrib)[::-1]]

    ao_all = np.ones(h * w)
    if ao:  # on every 4th pixel, resized bilinearly: AO is smooth and the guide is blurred
        q = np.zeros((h, w), bool)
        q[::4, ::4] = True
        hq, wq = (h + 3) // 4, (w + 3) // 4
        ao_q = ambient_obscurance(scene, pts[q.ravel()], nrm[q.ravel()], t_min=ao_t_min).reshape(hq, wq)
        ao_all = cv2.resize(ao_q, (wq * 4, hq * 4), interpolation=cv2.INTER_LINEAR)[:h, :w].ravel()
    amb = sh_basis(nrm, 2) @ irr * ao_all
    s_all, s_free, s_soft = amb.copy(), amb.copy(), amb.copy()
    soft = max(0.0, float(shadow_softness)) * w
    per_light = []
    for lt in lights:
        g = terms(lt.kind, lt.vector, pts, nrm)[0]
        if lt.visibility is not None:  # the masked light: its free mask is all of its visibility
            g = np.maximum(nrm @ lt.vector, 0.0) * lt.visibility.ravel()
        if lt.kind == "point":
            g0 = _point_irradiance(pts, nrm, lt.vector).astype(np.float64)
        else:
            g0 = np.maximum(nrm @ lt.vector, 0.0)
        per_light.append((g, g0, np.where(g0 > 0, (g > 0).astype(np.float64), 0.0)))
    # the light whose visibility is read from the image: the key light; with aperture_em the aperture light
    # wherever it ranks (a weaker spurious light may have been selected before it)
    ka = next((i for i, lt in enumerate(lights) if lt.aperture), 0) if aperture_em else 0
    if (image_shadows or lights and lights[ka].aperture) and lights:
        # the key light's visibility from the image where the fit can read it: y = rho_k (S_other + P g0 v),
        # so v = (y / rho_k - S_other) / (P g0), clipped to [0, 1] and median-filtered against texture.
        # It sees the shadows of occluders the depth mesh lacks (a window frame behind the camera)
        g_k, g0_k, vis_k = per_light[ka]
        other = amb + sum(lt.intensity * pl[0] for i, (lt, pl) in enumerate(zip(lights, per_light, strict=True))
                          if i != ka)
        rho_lab = np.full(int(clusters), np.nan)
        rho_lab[seg_ids] = model["rho"]
        rho_pix = np.where(seg_full >= 0, rho_lab[np.maximum(seg_full, 0)], np.nan)
        contrib = lights[ka].intensity * g0_k
        readable = np.isfinite(rho_pix) & (rho_pix > 0) & (contrib > 0.25 * np.maximum(other, 1e-12))
        y_all = (rgb @ LUMA_WEIGHTS).ravel()
        with np.errstate(invalid="ignore", divide="ignore"):
            v_img = np.clip((y_all / rho_pix - other) / np.maximum(contrib, 1e-12), 0.0, 1.0)
        # hard shadows: lit where v > 1/2, then a morphological closing over 4 % of the width fills the
        # dark cells of a same-chroma texture inside a lit patch (a shadow must be larger than that)
        lit = np.where(readable, v_img > 0.5, vis_k > 0.5).reshape(h, w).astype(np.uint8)
        size = max(3, int(round(0.04 * w)) | 1)
        lit = cv2.morphologyEx(lit, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
        if aperture_fill > 0 and lights[ka].aperture:
            # an opening's lit patch has no holes of its own: a shadow enclosed by it is dark texture (or an
            # albedo segment that absorbed the light) or the cast shadow of an object in the depth mesh, which
            # the mesh's visibility puts back
            lit = _fill_small_holes(lit > 0, float(aperture_fill) * lit.size) & (vis_k > 0.5).reshape(h, w)
            lit = lit.astype(np.uint8)
        v_img = lit.ravel().astype(np.float64) * (g0_k > 0)
        per_light[ka] = (g0_k * v_img, g0_k, v_img)
    for lt, (g, g0, vis) in zip(lights, per_light, strict=True):
        if soft > 0:  # soft edges: normalised blur of the visibility over the pixels the light faces
            faces = (g0 > 0).reshape(h, w).astype(np.float64)
            num = ndimage.gaussian_filter(vis.reshape(h, w), soft, mode="nearest")
            den = ndimage.gaussian_filter(faces, soft, mode="nearest")
            vis_soft = np.where(faces > 0, num / np.maximum(den, 1e-12), 0.0).ravel()
        else:
            vis_soft = vis
        s_all += lt.intensity * g
        s_free += lt.intensity * g0
        s_soft += lt.intensity * g0 * vis_soft
    top = float(np.percentile(s_all, 99))
    if not np.isfinite(top) or top <= 0:
        raise ValueError("estimate_room_light: the fitted shading is not positive")
    s_all = np.maximum(s_all, 0.01 * top).reshape(h, w)
    top_free = max(float(np.percentile(s_free, 99)), top)
    s_free = np.maximum(s_free, 0.01 * top_free).reshape(h, w)
    s_soft = np.maximum(s_soft, 0.01 * top_free).reshape(h, w)
    shadow = np.clip(s_soft / s_free, 0.01, 1.0)
    labels = seg_full.reshape(h, w).astype(np.int32)
    if f > 1:  # back to the input size, bilinear in the log (the guide is blurred further anyway)
        labels = cv2.resize(labels, (w_full, h_full), interpolation=cv2.INTER_NEAREST)
        up = lambda a: np.exp(cv2.resize(np.log(a), (w_full, h_full), interpolation=cv2.INTER_LINEAR))  # noqa: E731
        s_all, s_free, shadow = up(s_all), up(s_free), np.minimum(up(shadow), 1.0)
    if f > 1:
        lights = [lt if lt.visibility is None else lt._replace(visibility=np.clip(cv2.resize(
            lt.visibility, (w_full, h_full), interpolation=cv2.INTER_LINEAR), 0.0, 1.0).astype(np.float32))
            for lt in lights]
    first_point = next((lt for lt in lights if lt.kind == "point"), None)
    log.info("light fit: %s; chosen %s", [(d, round(float(v), 1)) for d, v in selection],
             [(lt.kind, np.round(lt.vector, 2).tolist(), round(lt.intensity, 3)) for lt in lights])
    return RoomLight(
        irradiance=irr,
        light_position=np.zeros(3) if first_point is None else first_point.vector,
        light_intensity=0.0 if first_point is None else float(first_point.intensity),
        shading=s_all.astype(np.float32),
        segments=k,
        lights=tuple(lights),
        unshadowed=s_free.astype(np.float32),
        shadow=shadow.astype(np.float32),
        selection=tuple(selection),
        labels=labels,
    )


def _fill_small_holes(lit: np.ndarray, max_area: float) -> np.ndarray:
    """``lit`` with its holes (unlit components not touching the border) of at most ``max_area`` pixels set."""
    holes = ndimage.binary_fill_holes(lit) & ~lit
    lab, n = ndimage.label(holes)
    if n == 0:
        return lit
    area = np.bincount(lab.ravel(), minlength=n + 1)
    small = area <= max_area
    small[0] = False
    return lit | small[lab]


def _bilinear_matrix(gx: np.ndarray, gy: np.ndarray, nx: int, ny: int) -> sp.csr_matrix:
    """(P, nx * ny) bilinear interpolation weights of points ``(gx, gy)`` (grid units) on an ``nx x ny`` grid."""
    gx = np.clip(np.asarray(gx, np.float64), 0.0, nx - 1.0)
    gy = np.clip(np.asarray(gy, np.float64), 0.0, ny - 1.0)
    x0 = np.minimum(np.floor(gx).astype(np.int64), nx - 2) if nx > 1 else np.zeros(gx.size, np.int64)
    y0 = np.minimum(np.floor(gy).astype(np.int64), ny - 2) if ny > 1 else np.zeros(gy.size, np.int64)
    fx, fy = gx - x0, gy - y0
    x1, y1 = np.minimum(x0 + 1, nx - 1), np.minimum(y0 + 1, ny - 1)
    rows = np.repeat(np.arange(gx.size), 4)
    cols = np.stack([y0 * nx + x0, y0 * nx + x1, y1 * nx + x0, y1 * nx + x1], axis=1).ravel()
    vals = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1).ravel()
    return sp.csr_matrix((vals, (rows, cols)), shape=(gx.size, nx * ny))


def _grid_differences(nx: int, ny: int) -> sp.csr_matrix:
    """Differences of horizontally and vertically neighbouring nodes of an ``nx x ny`` grid (row-major)."""
    ex = sp.diags([-np.ones(nx - 1), np.ones(nx - 1)], [0, 1], shape=(nx - 1, nx))
    ey = sp.diags([-np.ones(ny - 1), np.ones(ny - 1)], [0, 1], shape=(ny - 1, ny))
    return sp.vstack([sp.kron(sp.identity(ny), ex), sp.kron(ey, sp.identity(nx))]).tocsr()


def _fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere (deterministic)."""
    i = np.arange(int(n)) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
