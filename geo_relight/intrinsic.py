"""§3.2 intrinsic decomposition with depth: reflectance, shading and shadow.

An RGB image is split into a reflectance ``R`` (RGB), a gray shading ``S``
(white light) and a gray shadow ``H`` with ``I_c ~ R_c * S * H`` (Bao et al.
2022, eq. 11), by one sparse linear least-squares solve in the log domain.

Model
-----
With ``i_c = log(I_c + eps)``, ``r_c = log R_c``, ``s = log S``, ``h = log H``
the energy of Bao et al. (2022) eqs. 11-22 is

.. math::

    E = \\sum_p \\omega_{iw}(p) \\sum_c \\omega_c (i_c - r_c - s - h)^2
      + \\lambda_s \\Big[ \\sum_{p\\sim q} (\\beta_R + C_B)\\,\\omega^R_{pq} \\sum_c \\omega_c (r_{c,p} - r_{c,q})^2
      + \\gamma_s \\sum_p (1 - C_B(p)) \\big(s_p - \\sum_q \\omega^N_{pq} s_q\\big)^2
      + \\gamma_h \\sum_{p\\sim q} (1 - C_B) (h_p - h_q)^2 \\Big]
      + \\lambda_c \\Big[ \\sum_p \\sum_c \\omega_c (\\kappa_{c,p} - \\chi_{c,p})^2
      + \\alpha \\sum_{p \\in N_b} h_p^2 \\Big]

(data eq. 12; reflectance sparsity eq. 14; shading LLE eqs. 17-18; shadow
smoothness eq. 19; hue eq. 21; shadow constancy eq. 22), where the log
chromaticities are ``kappa_c = i_c - sum_c w_c i_c`` and ``chi_c = r_c -
rho`` with the gray log reflectance ``rho = sum_c w_c r_c``.

Because ``sum_c w_c = 1``, writing ``r_c = rho + chi_c`` makes every cross
term vanish and the 5N-unknown problem splits *exactly* into

* a gray problem in ``(rho, s, h)`` (3N unknowns, one coupled SPD system), and
* a chroma problem: for each channel ``(w_iw + lambda_c) (kappa_c - chi_c)^2 +
  lambda_s (beta_R + C_B) w^R (chi_p - chi_q)^2``, three right-hand sides of
  one screened-Laplacian matrix.

Beyond the paper, eq. 17 acts by default on ``s - g`` instead of ``s``, with
``g`` the blurred log shading of a lighting (SH ambient with ambient
obscurance plus point and directional lights with cast shadows, chosen by
evidence) fitted to the image by :func:`geo_relight.lightfit.estimate_room_light`,
plus the low-frequency part of what that fit leaves unexplained beyond one
albedo level per chromaticity segment (``guide_residual``): the local terms
alone leave the shading nearly flat in a dim, noisy image (Notes of
:func:`decompose`). Optional, off by default: a prior on ``h`` from the
fitted lights' soft visibility (``shadow_prior``: cast shadows go to ``H``,
the guide is then the unshadowed model), and an absolute reflectance prior
on ``rho`` (``lambda_a``, after Barron & Malik's SIRFS).

Both are assembled vectorised with :mod:`scipy.sparse` (float64) and solved
by preconditioned conjugate gradients (two-grid preconditioner for the gray
system, Jacobi for the chroma one; :mod:`geo_relight.solvers`).

References
----------
Bao, Z., Fu, G., Duan, L., et al., 2022. Interactive lighting editing system
for single indoor low-light scene images with corresponding depth maps.
Visual Informatics.
Jeon, J., Cho, S., Tong, X., Lee, S., 2014. Intrinsic image decomposition
using structure-texture separation and surface normals. ECCV.
Chen, Q., Koltun, V., 2013. A simple model for intrinsic image decomposition
with depth cues. ICCV.
Roweis, S. T., Saul, L. K., 2000. Nonlinear dimensionality reduction by
locally linear embedding. Science 290.
Xu, L., Yan, Q., Xia, Y., Jia, J., 2012. Structure extraction from texture via
relative total variation. ACM TOG (SIGGRAPH Asia).
Grosse, R., Johnson, M. K., Adelson, E. H., Freeman, W. T., 2009. Ground truth
dataset and baseline evaluations for intrinsic image algorithms. ICCV.
Barron, J. T., Malik, J., 2015. Shape, illumination, and reflectance from
shading. IEEE TPAMI 37(8) (SIRFS; its absolute reflectance prior).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy import ndimage

from . import guide, solvers
from .geometry import backproject, fill_nearest
from .lightfit import (
    _ROOM_LIGHT_MIN_PIXELS,
    LIGHT_KINDS,
    LUMA_WEIGHTS,
    RoomLight,
    _check_inputs,
    _with_geometry,
    estimate_room_light,
)
from .threads import trim_heap

__all__ = [
    "LUMA_WEIGHTS",
    "IntrinsicConfig",
    "IntrinsicResult",
    "decompose",
    "lle_weights",
    "boundary_confidence",
    "reconstruction_error",
    "RoomLight",
    "estimate_room_light",
]

log = logging.getLogger(__name__)



@dataclass(frozen=True)
class IntrinsicConfig:
    """Parameters of the §3.2 energy (Bao et al. 2022, eqs. 11-22).

    The paper gives no values for §3.2; defaults were chosen on synthetic
    scene seed 0 (320x240; ``lle_k``, ``tol`` at 640x480) by a small manual
    search; the benchmark evaluates seeds 1-3 at 640x480.

    Attributes
    ----------
    lambda_s : float
        ``lambda_s`` of eq. 11, weight of the smoothness term E_smooth (eq. 13)
        relative to the data term (eq. 12).
    lambda_c : float
        ``lambda_c`` of eq. 11, weight of the constant term E_const (eq. 20):
        the hue term (eq. 21) and, times ``alpha``, the shadow term (eq. 22).
    gamma_s : float
        ``gamma_s`` of eq. 13, weight of the LLE shading smoothness E_ss (eq. 17).
        With the room-light guide, eq. 17 smooths ``s - g``, so a strong
        weight holds the shading to the guide's shape. Seed 0 at 640x480
        (``tol`` 1e-3), reflectance si-MSE / input-as-albedo, raw | refined
        inputs: 30: 0.650 | 0.648; 100: 0.645 | 0.607; 300: 0.639 | 0.575;
        1000: 0.664 | 0.636 (guide without AO). Without the guide 30 was best.
    gamma_h : float
        ``gamma_h`` of eq. 13, weight of the shadow smoothness E_hs (eq. 19).
    alpha : float
        ``alpha`` of eq. 20, weight of the shadow constancy E_sc (eq. 22).
    lle_k : int
        Size of the LLE neighbourhood ``N_l(p)`` of eq. 18 (Roweis & Saul 2000).
        6 vs 10: same metrics on the tuning scene (640x480), 2.5x fewer nonzeros.
    gamma_nl : float
        Weight (like ``gamma_s``) of a second, non-local LLE shading term whose
        neighbours are searched with ``nonlocal_normal_scale`` (Jeon et al.
        2014, non-local shading constraint: pixels with similar normals far
        apart share shading). 0 (default) disables it: on the tuning scene
        (seed 0, 320x240, an earlier parameter set) ``gamma_nl = 10`` lowered
        reflectance si-MSE from 0.0158 to 0.0130 but tripled the solve time.
    nonlocal_normal_scale : float
        ``s`` in metres of the non-local search feature ``[p, s n]``.
    lle_reg : float
        Tikhonov regulariser of the local LLE Gram matrix, relative to its trace
        (Roweis & Saul 2000; the ``reg`` of scikit-learn), plus the same value
        absolutely so flat patches (Gram = 0) get uniform weights.
    normal_scale : float
        ``s`` in metres of the 6-D KD-tree feature ``[p, s n]`` used to find the
        LLE neighbours (Chen & Koltun 2013 search position and normal jointly):
        a normal difference of 0.1 weighs like ``0.1 s`` metres.
    beta_r : float
        ``beta_R``: floor added to ``C_B`` in eq. 14. The literal ``|C_B|``
        (``beta_r = 0``) switches reflectance smoothness off wherever
        ``C_B = 0``, i.e. on every flat surface; see Notes of :func:`decompose`.
    rs_offsets : tuple of int
        Pixel distances of the pairs ``p ~ q`` of eq. 14 (along rows and
        columns). Distance 1 is the 4-neighbourhood; the longer pairs are the
        cheap stand-in for the non-local reflectance pairs of Chen & Koltun
        (2013): same-chromaticity, same-intensity pixels a few stripes apart
        share reflectance, so a shading gradient across a texture is not
        absorbed stripe by stripe. Default ``(1,)``: ``(1, 3, 9, 27)`` gave
        no gain on the tuning scene (si-MSE 0.0157 vs 0.0158) and a 5x slower
        solve (coarse-grid fill).
    cb_waive : float
        In [0, 1]: how much ``C_B`` waives the intensity factor of
        ``omega^R`` (``w C_B + (1 - w C_B) exp(...)``), so that an intensity
        step on a geometric edge is explained by shading. Tuning scene (seed 0,
        320x240): 1 gives reflectance si-MSE 0.0147 / shading si-MSE 0.0389 /
        LMSE 0.0126, 0 gives 0.0136 / 0.0365 / 0.0147; 0 is the default (the
        reflectance target).
    sigma_chroma : float
        ``sigma_c`` of the reflectance weight ``omega^R`` (Jeon et al. 2014,
        local reflectance constraint): Gaussian in the rg-chromaticity distance.
    sigma_intensity : float
        ``sigma_i`` of ``omega^R``: Gaussian in the log-luma difference.
    guide_sigma : float
        Standard deviation in pixels of the Gaussian that denoises the guidance
        image (``structure`` if given, else ``rgb``) before its chromaticity
        enters ``omega^R`` (chromaticity of dim pixels is noisy).
    intensity_sigma : float
        Same for the log luma entering ``omega^R`` and ``V^B`` (smaller: the
        intensity term must see sharp albedo edges).
    cb_sigma : float
        Standard deviation in pixels of the window ``g`` of the windowed
        intrinsic and total variations of eq. 16 (eqs. 2-3, Xu et al. 2012).
    cb_eps_image, cb_eps_normal : float
        ``epsilon`` of eq. 16 for the image (log-luma per pixel) and for the
        geometry (normal change per pixel).
    tau_b : float
        ``C_B`` threshold defining the reliable region ``N_b`` of eq. 22
        (dilated by one pixel: "and its adjacent pixels").
    eps : float
        Offset of the logarithm, relative to the 99th percentile of the luma.
    iw_floor : float
        Smallest image-intensity weight ``omega_iw`` (eq. 12).
    albedo_white : float
        Output scale: the 99th percentile of ``pi * max_c R_c`` over valid
        pixels is set to this (``R`` absorbs ``1/pi``: ``S`` is irradiance).
    tol : float
        Relative residual tolerance of the conjugate-gradient solves (the gray
        system iterates in float32, so keep it >= 1e-5; its right-hand side
        has the mean log luma removed). Tuning scene at 640x480, no guide:
        1e-4 took 55 iterations, 12.2 s, reflectance si-MSE 0.0120; 3e-4 31
        iterations, 9.0 s, 0.0123. With a guide the gray solve starts at it
        (``s = g``, ``rho = i - g``, ``h = 0``), and 1e-3 suffices: seed 0 at
        640x480 (``gamma_s`` 30), si-MSE / input-as-albedo raw | refined,
        3e-4: 0.642 | 0.666 in 9.6 | 9.1 s; 1e-3: 0.650 | 0.648 in 7.4 | 6.4 s.
        (Without the guide 1e-3 gives 0.875 | 1.061 against 0.832 | 1.081.)
    maxiter : int
        Iteration cap of each conjugate-gradient solve.
    lambda_sh : float
        Weight of an optional global geometric shading prior (not in §3.2; it
        borrows the §3.3 model ``S = SH(n)``): ``lambda_sh sum_p (1 - C_B(p))
        (s_p - log SH(n_p))^2`` over pixels with valid depth and normal
        (``1 - C_B``: normals are unreliable on creases and occlusion edges;
        pixels without normals get weight 0). It ties the shading levels of
        surfaces with different orientations, which the local terms cannot
        (an intensity step on a crease otherwise goes to ``R``). 0 (default)
        disables it. Measured on the tuning scene (seed 0, 640x480, noisy
        depth and normals), reflectance si-MSE / input-as-albedo: 0.86 without
        it; 1.50 / 1.54 / 1.57 with ``lambda_sh`` 0.3 / 1 / 3 (``sh_init
        "luma"``, ``sh_iters`` 1); 0.98 with 0.1, ``sh_init "solve"``, ``sh_iters`` 0. It
        hurts there because the room's shading is not low-order in the
        normal: even the SH fit of the *true* shading on the true normals
        leaves ``I / SH`` at 0.82 x input on seed 0 (point light with
        ``1/d^2`` falloff, cast shadows, ambient occlusion), and the floor
        and wall albedos are tied to one orientation each, so a fit to the
        image puts them into ``S``. On a two-plane corner under a distant
        light (equal albedo, shading ratio 3.5) it brings the right/left
        reflectance ratio from 3.49 to 1.005 (tests/test_intrinsic.py).
    sh_order : int
        Band limit of that SH fit (2: nine coefficients, Ramamoorthi &
        Hanrahan 2001 and §3.3).
    sh_iters : int
        Outer iterations: after each solve the SH is refitted to ``I / R`` of
        the current solution and the system re-solved, warm-started, with the
        same matrix (only the right-hand side changes). 0 = one solve.
    sh_ridge : float
        ``ridge`` of :func:`geo_relight.sh.fit_sh` (Huber-robust fit), 1e-2 as
        measured there (stable constant term on a hemisphere of normals).
    sh_floor : float
        The fitted SH is clamped below at this fraction of its 99th percentile
        before the logarithm (an order-2 fit can dip to <= 0).
    structure_rs : bool
        Whether a given ``structure`` image also supplies the intensity factor
        of ``omega^R`` (eq. 14), as the colleague's first version did (after
        Jeon et al. 2014). Default False: the structure image only enters
        ``V^B`` of ``C_B`` (eq. 16) and ``omega^R`` keeps the lightly denoised
        input. RTV (Xu et al. 2012) removes texture by design, and texture
        edges are reflectance edges, so with it ``omega^R`` links across them
        and the texture leaks into ``S``. Measured with the pipeline's inputs
        (refined depth, its normals, the RTV structure of
        ``refine.refine_depth``), reflectance si-MSE / input-as-albedo:
        seed 0 (tuning, 640x480) 2.14 with it, 1.13 without (the refined
        geometry alone, no structure image: 1.11; raw depth and normals with
        the structure image 0.858, without 0.856). The remaining gap to the
        raw inputs comes from the refined normals (the defaults were tuned
        on raw normals); single-parameter changes on seed 0 with the refined
        inputs moved it little (``normal_scale`` 0.5: 1.02, ``gamma_s`` 100:
        1.07, ``cb_eps_normal`` 3: 1.10) and were not adopted.
    fill_geometry : bool
        Give pixels without depth or normal (holes of the sensor, which sit
        mostly on silhouettes) the depth and normal of the nearest measured
        pixel, on their own pixel ray, so they get LLE rows (eq. 17) and
        ``C_B`` like the others. Off, they get image-space 4-neighbour
        averaging rows, which tie the shading of the two sides of an
        occlusion edge: on seed 0 (320x240, refined inputs) 55 % of the LLE
        energy of the *true* shading sat on those 4.4 % of the pixels.
        Measured on seed 0 at 640x480, reflectance si-MSE / input-as-albedo:
        raw inputs 0.856 off, 0.832 on; refined inputs 1.127 off, 1.081 on;
        same time.
    room_light : bool
        Without a ``shading_guide`` argument, fit a room lighting to the
        image on the given geometry (:func:`estimate_room_light`: SH ambient
        plus one point light with cast shadows, one albedo per chromaticity
        segment) and use its shading as the guide of eq. 17 (not in §3.2; see
        Notes of :func:`decompose`). Seed 0 (tuning, 640x480), reflectance
        si-MSE / input-as-albedo, raw | refined inputs: 0.832 | 1.081
        without (and ``gamma_s`` 30), 0.555 | 0.531 with.
    room_light_clusters : int
        ``clusters`` of :func:`estimate_room_light`.
    room_light_ridge : float
        ``ridge`` of :func:`estimate_room_light` (its docstring has the
        measurements).
    room_light_normal_window : float or None
        ``normal_window`` of :func:`estimate_room_light` (px at 640 wide;
        None: the fit uses the ``normals`` given to :func:`decompose`).
    room_light_max_lights : int
        ``max_lights`` of :func:`estimate_room_light` (lights the model
        selection may add to the ambient).
    room_light_max_width : int
        ``max_width`` of :func:`estimate_room_light`: the fit works on the
        image block-averaged to at most this width (its outputs are resized
        back). 320: the fit runs beside the assembly and is the stage's
        critical path at 640x480; at half the width it takes about half the
        time for the same quality on the tuning rooms and on Sintel
        (measurements in docs/notes/speed.md).
    room_light_kinds : tuple of str
        ``kinds`` of :func:`estimate_room_light` (``"point"``, ``"directional"``).
    shadow_prior : float
        ``lambda_H``: weight of ``sum_p (h_p - log H^_p)^2`` with ``H^`` the
        fit's predicted soft shadow ratio (``RoomLight.shadow``), relative to
        the data term (eq. 12 has weight ``omega_iw <= 1``). With it the guide
        of eq. 17 is the fit's *unshadowed* shading, and pixels of a predicted
        shadow leave ``N_b`` (eq. 22), so cast shadows go to ``H`` and ``R``
        stays flat across them. 0 (default) disables it: on the point-light
        rooms it made the reflectance worse on some seeds (spurious lights
        cast wrong shadows; docs/notes/intrinsic_others_data.md).
    shadow_softness : float
        ``shadow_softness`` of :func:`estimate_room_light`.
    image_shadows : bool
        ``image_shadows`` of :func:`estimate_room_light` (the key light's
        visibility read from the image).
    aperture_lights : bool
        ``aperture_lights`` of :func:`estimate_room_light` (a sun through an
        opening that is not in the depth mesh).
    masked_lights : bool
        ``masked_lights`` of :func:`estimate_room_light` (a directional light
        whose visibility is a free, smooth mask in [0, 1] fitted to the image
        with its direction: occluders outside the depth mesh).
    aperture_em : int
        ``aperture_em`` of :func:`estimate_room_light`: rounds of alternation
        between the aperture light's direction and its image-read visibility,
        then dropping the lights it makes redundant (0, default: off; only
        acts with ``aperture_lights`` when the fit keeps an aperture light).
    aperture_fill : float
        ``aperture_fill`` of :func:`estimate_room_light`: the largest hole of
        the aperture light's read visibility filled (fraction of the image's
        area; 0, default: off), the depth mesh's shadows put back.
    aperture_invariant : bool
        ``aperture_invariant`` of :func:`estimate_room_light`: with
        ``aperture_em``, segments blind to the warm-cool (sun / sky) axis of
        the chromaticity before its rounds (default False).
    lambda_a : float
        Weight of an absolute reflectance prior ``sum_p omega_iw (rho_p -
        t_k(p))^2`` drawing the gray log reflectance toward one level per
        chromaticity segment of the fit (the segment's mean of ``i - g - h``;
        Barron & Malik's SIRFS has a prior of this kind). 0 (default): on
        MPI Sintel 0.05-1 lowered the albedo MSE (0.0298 -> 0.0278 at 0.05,
        half size), but it flattens same-chromaticity textures of the
        synthetic rooms (seed 0: 0.34 -> 0.37 at 0.05, 0.64 at 1).
    absolute_levels : {"segments", "global"}
        Levels ``t`` of that prior: one per chromaticity segment of the fit,
        or one for the image (SIRFS-like).
    absolute_sigma : float
        0 (default): the prior acts on ``rho`` itself. Above 0: only on its
        low frequencies, ``target = rho0 - G_sigma (rho0 - t)`` with ``rho0``
        the warm start ``i - g - h`` and ``sigma`` this fraction of the width,
        so that textures finer than sigma keep their contrast. It did not help
        on the tuning data (docs/notes/intrinsic_others_data.md): what the
        global prior gains on Sintel comes from flattening fine luminance
        detail, which is what breaks the rooms' textures.
    room_light_weight_power : float
        ``weight_power`` of :func:`estimate_room_light` (0: absolute error,
        2: relative error).
    room_light_refit_kinds : bool
        ``refit_kinds`` of :func:`estimate_room_light`.
    guide_residual : float
        ``beta``: the guide becomes ``g + beta G_sigma * (i - g - h - t_k)``,
        the low-frequency part of what the fit leaves unexplained beyond an
        albedo level ``t_k`` per chromaticity (``guide_levels``; texture lies
        above ``sigma``); only for the fit's own guide, not for a given
        ``shading_guide``. Measured at 320x240, raw inputs, reflectance
        si-MSE / input-as-albedo, 0 -> 1: point-light seeds 0 / 1 / 2 0.391 /
        0.423 / 0.303 -> 0.342 / 0.323 / 0.284, two_lights seed 0 0.394 ->
        0.352; MPI Sintel albedo MSE (half size) 0.0455 -> 0.0373.
    guide_residual_sigma : float
        ``sigma`` of that low-pass, as a fraction of the width, at least 6 px
        (texture finer than sigma is what the low-pass keeps out of ``S``; on
        a 64-px-wide plane with 4-px blocks 2 % of the width let it in).
        0.01 / 0.04: seed 0 0.42 / 0.33, Sintel 0.0357 / 0.0324, with 3
        segments.
    guide_levels : {"chroma", "segments"}
        The albedo levels ``t`` that the guide residual removes before its
        low-pass: ``"chroma"`` (default), the weighted mean of the residual
        over pixels of similar rg chromaticity (a Gaussian of
        ``guide_chroma_sigma`` in chromaticity, over the whole image;
        :func:`geo_relight.guide.chroma_levels`); ``"segments"``, one level per k-means
        chromaticity segment of the light fit (the default before
        2026-12-15). Hard segments move with the data: a sunlit patch and
        its shadow, or two similar hues, fall in one segment or in two
        depending on the k-means, and with them the level. Tuning data
        (seed 0 of every family, 320x240, raw inputs; Sintel at half size),
        reflectance ratio point / sun / two_lights / lamp_wall and Sintel
        albedo MSE: segments 0.310 / 0.726 / 0.347 / 0.055, 0.0373; chroma
        sigma 0.01: 0.305 / 0.638 / 0.332 / 0.055, 0.0373; 0.02: 0.304 /
        0.563 / 0.329 / 0.053, 0.0365; 0.03: 0.313 / 0.528 / 0.340 / 0.055,
        0.0358; 0.05: 0.489 / 0.459 / 0.527 / 0.091; 0.1: 1.03 / 0.41 /
        1.00 / 0.20 (wider kernels merge real albedo differences into the
        shading). Evaluation: docs/notes/intrinsic_others_data.md.
    guide_chroma_sigma : float
        That Gaussian's standard deviation in rg chromaticity.
    evidence_prior : float
        ``lambda_e``: an absolute prior ``lambda sum_p omega_iw (rho_p - t)^2``
        toward one global level ``t`` (the weighted mean of ``i - g - h``),
        with its weight set per image by how much of the light the geometric
        fit explains: ``lambda = lambda_e max(0, 1 - R^2 / R0)``, ``R0 =
        evidence_r2`` and ``R^2`` the share of the low-frequency log luma at
        constant chromaticity that the fitted shading accounts for
        (:func:`geo_relight.guide.fit_explained`: ``r = i - T_c(i)``, ``q = g - T_c(g)``,
        ``R^2 = 1 - sum w (G r - G q)^2 / sum w (G r)^2``, ``G`` the guide
        residual's low-pass, ``T_c`` the chromaticity levels). Where the
        geometry explains the light (``R^2 >= R0``) nothing changes; where it
        does not, the luminance variation at constant chromaticity is taken
        for shading. 0 (default): off. It lowers the MPI Sintel albedo MSE
        but flattens real same-chromaticity albedo differences of rooms whose
        light the fit rejects (docs/notes/intrinsic_others_data.md). When it
        acts, the gray system's CG starts ``rho`` at the prior's target.
    evidence_r2 : float
        ``R0`` of that rule, in (0, 1].
    evidence_levels : bool
        Shrink the guide residual's chromaticity levels toward their global
        mean by the same evidence: ``t = t0 + min(1, R^2 / R0) (t_c - t0)``
        (off by default).
    evidence_regions : bool
        With ``evidence_prior`` acting (``R^2 < R0``): its level is one per
        region bounded by *paint* edges instead of one for the image
        (:func:`geo_relight.guide.paint_regions`: a luminance edge is paint unless it lies
        near a geometric edge or a predicted shadow's border, a chromaticity
        edge is paint; with ``evidence_warm`` two regions whose shared edge
        is mostly warmer on its bright side, an illuminant change, are
        merged). Cast shadows and shading steps come from geometry, paint
        does not. Off by default: it brings MPI Sintel's albedo under the
        constant-albedo baseline but breaks a synthetic sun room (figures in
        docs/notes/intrinsic_others_data.md, "Evidence about the albedo").
    evidence_edge : float
        Canny's upper threshold of those luminance edges, in log luma per
        pixel at 320 px wide (the lower one is half of it).
    evidence_chroma_edge : float
        Threshold of a chromaticity edge (rg gradient per pixel at 320 wide).
    evidence_radius : float
        Distance (px at 320 wide) from a geometric edge within which a
        luminance edge is taken for shading.
    evidence_min_region : float
        Regions smaller than this fraction of the pixels join their nearest
        larger region (0: none do).
    evidence_close : int
        Dilations of the paint edges before the regions are labelled.
    evidence_warm : float
        Rise of log(R/B) across an edge toward its bright side above which
        the edge pixel counts as an illuminant change (0: no merging).
    evidence_region_guide : bool
        The guide residual also removes the paint regions' levels (instead of
        the chromaticity levels) before its low-pass, so that a same-hue
        paint step is not taken into the guide's shading.
    evidence_max_width : int
        ``max_width`` of :func:`geo_relight.guide.paint_regions`: the paint
        regions are computed on the inputs block-averaged to at most this
        width (as the light fit's ``room_light_max_width``), labels back by
        nearest, so that the rule does not change with the resolution. 0
        (default): at the input size.
    evidence_partition : str
        ``"none"`` (default): the regions are the components between the thin
        paint-edge lines; ``"slic"``: SLICO superpixels merged across the
        boundaries that are not paint edges (closed regions that do not leak
        through gaps of the lines; :func:`geo_relight.guide.merge_partition`);
        ``"watershed"``: the same with marker-watershed cells
        (:func:`geo_relight.guide.watershed_cells`) flooding the log luma and
        chromaticity, whose boundaries lie on the edges.
    evidence_superpixel : float
        Cell width (px at 320 wide) of ``evidence_partition`` "slic" or "watershed".
    evidence_boundary : float
        Share of a superpixel boundary's pixel pairs that must touch a paint
        edge for the boundary to separate two regions, in (0, 1].
    evidence_max_move : float
        With ``evidence_prior`` acting: each pixel's target is at most this
        far (log units) from its ``i - g - h``, i.e. the prior lifts or lowers
        a pixel's reflectance by at most ``exp(evidence_max_move)``. 0
        (default): unbounded.
    evidence_warm_floor : float
        ``warm_floor`` of :func:`geo_relight.guide.paint_regions`: an edge
        pixel votes in ``evidence_warm``'s illuminant-change test only when
        the luma on its dark side is at least this fraction of the 99th
        percentile. Near black, log(R/B) is noise and the camera's offsets
        (on real photos such edges were "warm" on every warm surface and
        merged shadows into the lit floor), so those edges neither merge nor
        count. 0 (default): every edge pixel votes.
    evidence_warm_planck : float
        ``warm_planck`` of :func:`geo_relight.guide.paint_regions`, in [0, 0.5]:
        an edge pixel counts as an illuminant change only when its log
        chromaticity step toward the bright side lies along an illuminant's
        (Planckian) direction, log(R/G) and log(G/B) both rising and each
        carrying at least this share of the log(R/B) step. A red or orange
        paint beside a grey one, brighter and warmer too, moves log(R/G)
        alone (on real photos the warm merge joined such paint to its
        surround). 0 (default): the log(R/B) test alone.
    guide_blur : float
        Standard deviation of the Gaussian applied to the log of the guide,
        as a fraction of the image width (3 px at 320 px): the guide is
        evaluated on noisy normals, and unblurred that noise goes straight
        into ``S`` (seed 0, raw inputs, true lighting: 1.88 unblurred, 0.48
        blurred).
    sh_init : {"luma", "solve"}
        First SH target: ``"luma"`` fits the luma itself (albedo varies
        independently of the normal, so the fit is the albedo-averaged
        shading); ``"solve"`` first solves the energy without the prior and
        fits ``I / R`` of that solution (costs a second preconditioner setup).
    """

    lambda_s: float = 0.3
    lambda_c: float = 1.0
    gamma_s: float = 300.0
    gamma_h: float = 10.0
    alpha: float = 10.0
    lle_k: int = 6
    gamma_nl: float = 0.0
    nonlocal_normal_scale: float = 5.0
    lle_reg: float = 0.1
    normal_scale: float = 0.05
    beta_r: float = 0.3
    rs_offsets: tuple = (1,)
    cb_waive: float = 0.0
    sigma_chroma: float = 0.02
    sigma_intensity: float = 0.1
    guide_sigma: float = 1.5
    intensity_sigma: float = 0.3
    cb_sigma: float = 2.5
    cb_eps_image: float = 0.05
    cb_eps_normal: float = 1.0
    tau_b: float = 0.5
    eps: float = 1e-3
    iw_floor: float = 0.05
    albedo_white: float = 0.9
    tol: float = 1e-3
    maxiter: int = 400
    lambda_sh: float = 0.0
    sh_order: int = 2
    sh_iters: int = 1
    sh_ridge: float = 1e-2
    sh_floor: float = 0.02
    sh_init: str = "luma"
    structure_rs: bool = False
    fill_geometry: bool = True
    room_light: bool = True
    room_light_clusters: int = 8
    room_light_ridge: float = 0.01
    room_light_normal_window: float | None = 16.0
    room_light_max_lights: int = 3
    room_light_max_width: int = 320
    room_light_kinds: tuple = LIGHT_KINDS
    room_light_weight_power: float = 0.0
    room_light_refit_kinds: bool = False
    shadow_prior: float = 0.0
    shadow_softness: float = 0.003
    lambda_a: float = 0.0
    guide_residual: float = 1.0
    absolute_levels: str = "segments"
    absolute_sigma: float = 0.0
    guide_residual_sigma: float = 0.02
    image_shadows: bool = False
    aperture_lights: bool = False
    masked_lights: bool = False
    aperture_em: int = 0
    aperture_fill: float = 0.0
    aperture_invariant: bool = False
    guide_blur: float = 0.005
    guide_levels: str = "chroma"
    evidence_prior: float = 0.0
    evidence_r2: float = 0.5
    evidence_levels: bool = False
    evidence_regions: bool = False
    evidence_edge: float = 0.08
    evidence_chroma_edge: float = 0.01
    evidence_radius: float = 3.0
    evidence_min_region: float = 0.0
    evidence_close: int = 0
    evidence_warm: float = 0.0
    evidence_region_guide: bool = False
    evidence_max_width: int = 0
    evidence_partition: str = "none"
    evidence_superpixel: float = 8.0
    evidence_boundary: float = 0.5
    evidence_max_move: float = 0.0
    evidence_warm_floor: float = 0.0
    evidence_warm_planck: float = 0.0
    guide_chroma_sigma: float = 0.03

    def __post_init__(self):
        for name in (
            "lambda_s",
            "lambda_c",
            "gamma_s",
            "gamma_h",
            "alpha",
            "sigma_chroma",
            "sigma_intensity",
            "guide_sigma",
            "intensity_sigma",
            "cb_sigma",
            "cb_eps_image",
            "cb_eps_normal",
            "eps",
            "albedo_white",
            "tol",
        ):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"IntrinsicConfig.{name} must be a finite number > 0, got {v!r}")
        if not 0 <= self.cb_waive <= 1:
            raise ValueError(f"IntrinsicConfig.cb_waive must be in [0, 1], got {self.cb_waive!r}")
        for name in ("lle_reg", "beta_r", "iw_floor"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"IntrinsicConfig.{name} must be >= 0, got {v!r}")
        if not self.normal_scale >= 0:
            raise ValueError(f"IntrinsicConfig.normal_scale must be >= 0 metres, got {self.normal_scale!r}")
        offs = tuple(self.rs_offsets)
        if not offs or any(int(d) != d or d < 1 for d in offs):
            raise ValueError(f"IntrinsicConfig.rs_offsets must be pixel distances >= 1, got {self.rs_offsets!r}")
        if int(self.lle_k) < 2:
            raise ValueError(f"IntrinsicConfig.lle_k must be >= 2 neighbours, got {self.lle_k!r}")
        if not 0 <= self.tau_b <= 1:
            raise ValueError(f"IntrinsicConfig.tau_b must be in [0, 1], got {self.tau_b!r}")
        if int(self.maxiter) < 1:
            raise ValueError(f"IntrinsicConfig.maxiter must be >= 1, got {self.maxiter!r}")
        for name in ("lambda_sh", "sh_ridge", "room_light_ridge"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"IntrinsicConfig.{name} must be >= 0, got {v!r}")
        if not 0 < self.sh_floor < 1:
            raise ValueError(f"IntrinsicConfig.sh_floor must be in (0, 1), got {self.sh_floor!r}")
        if int(self.sh_order) != self.sh_order or not 0 <= self.sh_order <= 4:
            raise ValueError(f"IntrinsicConfig.sh_order must be an integer in [0, 4], got {self.sh_order!r}")
        if int(self.sh_iters) != self.sh_iters or self.sh_iters < 0:
            raise ValueError(f"IntrinsicConfig.sh_iters must be an integer >= 0, got {self.sh_iters!r}")
        if int(self.room_light_clusters) != self.room_light_clusters or self.room_light_clusters < 1:
            raise ValueError(
                f"IntrinsicConfig.room_light_clusters must be an integer >= 1, got {self.room_light_clusters!r}"
            )
        w_ = self.room_light_normal_window
        number = isinstance(w_, (int, float, np.integer, np.floating))
        if w_ is not None and not (number and np.isfinite(w_) and w_ > 0):
            raise ValueError(f"IntrinsicConfig.room_light_normal_window must be > 0 or None, got {w_!r}")
        if int(self.room_light_max_width) != self.room_light_max_width or self.room_light_max_width < 16:
            raise ValueError(
                f"IntrinsicConfig.room_light_max_width must be an integer >= 16, got {self.room_light_max_width!r}"
            )
        if int(self.room_light_max_lights) != self.room_light_max_lights or self.room_light_max_lights < 0:
            raise ValueError(
                f"IntrinsicConfig.room_light_max_lights must be an integer >= 0, got {self.room_light_max_lights!r}"
            )
        if int(self.aperture_em) != self.aperture_em or self.aperture_em < 0:
            raise ValueError(f"IntrinsicConfig.aperture_em must be an integer >= 0, got {self.aperture_em!r}")
        if not (np.isfinite(self.aperture_fill) and 0 <= self.aperture_fill <= 1):
            raise ValueError(f"IntrinsicConfig.aperture_fill must be in [0, 1], got {self.aperture_fill!r}")
        kinds = tuple(self.room_light_kinds)
        if not kinds or any(kd not in LIGHT_KINDS for kd in kinds):
            raise ValueError(f"IntrinsicConfig.room_light_kinds must be a subset of {LIGHT_KINDS}, got {kinds!r}")
        for name in ("shadow_prior", "shadow_softness", "lambda_a", "guide_residual", "guide_residual_sigma"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"IntrinsicConfig.{name} must be >= 0, got {v!r}")
        if not (np.isfinite(self.room_light_weight_power) and 0 <= self.room_light_weight_power <= 2):
            raise ValueError(
                f"IntrinsicConfig.room_light_weight_power must be in [0, 2], got {self.room_light_weight_power!r}")
        if self.absolute_levels not in ("segments", "global"):
            raise ValueError(
                f"IntrinsicConfig.absolute_levels must be 'segments' or 'global', got {self.absolute_levels!r}")
        if not (np.isfinite(self.absolute_sigma) and self.absolute_sigma >= 0):
            raise ValueError(f"IntrinsicConfig.absolute_sigma must be >= 0, got {self.absolute_sigma!r}")
        if not (np.isfinite(self.guide_blur) and self.guide_blur >= 0):
            raise ValueError(f"IntrinsicConfig.guide_blur must be >= 0, got {self.guide_blur!r}")
        if self.guide_levels not in ("segments", "chroma"):
            raise ValueError(
                f"IntrinsicConfig.guide_levels must be 'segments' or 'chroma', got {self.guide_levels!r}")
        if not (np.isfinite(self.guide_chroma_sigma) and self.guide_chroma_sigma > 0):
            raise ValueError(f"IntrinsicConfig.guide_chroma_sigma must be > 0, got {self.guide_chroma_sigma!r}")
        if not (np.isfinite(self.evidence_prior) and self.evidence_prior >= 0):
            raise ValueError(f"IntrinsicConfig.evidence_prior must be >= 0, got {self.evidence_prior!r}")
        if not (np.isfinite(self.evidence_r2) and 0 < self.evidence_r2 <= 1):
            raise ValueError(f"IntrinsicConfig.evidence_r2 must be in (0, 1], got {self.evidence_r2!r}")
        for name in ("evidence_edge", "evidence_chroma_edge", "evidence_radius"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"IntrinsicConfig.{name} must be > 0, got {v!r}")
        if not (np.isfinite(self.evidence_warm) and self.evidence_warm >= 0):
            raise ValueError(f"IntrinsicConfig.evidence_warm must be >= 0, got {self.evidence_warm!r}")
        if not (np.isfinite(self.evidence_min_region) and 0 <= self.evidence_min_region < 1):
            raise ValueError(f"IntrinsicConfig.evidence_min_region must be in [0, 1), got {self.evidence_min_region!r}")
        if int(self.evidence_close) != self.evidence_close or self.evidence_close < 0:
            raise ValueError(f"IntrinsicConfig.evidence_close must be an int >= 0, got {self.evidence_close!r}")
        if int(self.evidence_max_width) != self.evidence_max_width or not (
                self.evidence_max_width == 0 or self.evidence_max_width >= 16):
            raise ValueError(
                f"IntrinsicConfig.evidence_max_width must be 0 or an integer >= 16, got {self.evidence_max_width!r}")
        if self.evidence_partition not in ("none", "slic", "watershed"):
            raise ValueError(f"IntrinsicConfig.evidence_partition must be 'none', 'slic' or 'watershed', "
                             f"got {self.evidence_partition!r}")
        if not (np.isfinite(self.evidence_superpixel) and self.evidence_superpixel >= 2):
            raise ValueError(f"IntrinsicConfig.evidence_superpixel must be >= 2, got {self.evidence_superpixel!r}")
        if not (np.isfinite(self.evidence_boundary) and 0 < self.evidence_boundary <= 1):
            raise ValueError(f"IntrinsicConfig.evidence_boundary must be in (0, 1], got {self.evidence_boundary!r}")
        if not (np.isfinite(self.evidence_max_move) and self.evidence_max_move >= 0):
            raise ValueError(f"IntrinsicConfig.evidence_max_move must be >= 0 (log units; 0 = off), "
                             f"got {self.evidence_max_move!r}")
        if not (np.isfinite(self.evidence_warm_floor) and 0 <= self.evidence_warm_floor < 1):
            raise ValueError(f"IntrinsicConfig.evidence_warm_floor must be in [0, 1), got {self.evidence_warm_floor!r}")
        if not (np.isfinite(self.evidence_warm_planck) and 0 <= self.evidence_warm_planck <= 0.5):
            raise ValueError(
                f"IntrinsicConfig.evidence_warm_planck must be in [0, 0.5], got {self.evidence_warm_planck!r}")
        if self.sh_init not in ("luma", "solve"):
            raise ValueError(f"IntrinsicConfig.sh_init must be 'luma' or 'solve', got {self.sh_init!r}")


class IntrinsicResult(NamedTuple):
    """Output of :func:`decompose`.

    Attributes
    ----------
    reflectance : (H, W, 3) float32
        Linear RGB reflectance ``R`` (absorbs ``1/pi``).
    shading : (H, W) float32
        Gray shading ``S`` (irradiance, white light).
    shadow : (H, W) float32
        Gray shadow ``H`` (1 = unshadowed, on ``N_b`` by eq. 22).
    confidence : (H, W) float32
        Boundary confidence ``C_B`` of eqs. 15-16, in [0, 1].
    reconstruction_error : float
        ``||R S H - I|| / ||I||`` (relative RMSE) over valid pixels.
    lle_fraction : float
        Fraction of pixels with measured geometry (valid depth and normal).
        The others get LLE rows on filled geometry
        (``IntrinsicConfig.fill_geometry``), or, with that off, image-space
        4-neighbour smoothness.
    timings : dict
        Seconds spent per step (``weights``, ``lle``, ``assemble``, ``guide``
        (waiting for the room-light fit), ``solve_gray``, ``solve_chroma``).
    room_light : RoomLight or None
        The room lighting fitted for the guide (``config.room_light`` and no
        ``shading_guide`` given), else None.
    """

    reflectance: np.ndarray
    shading: np.ndarray
    shadow: np.ndarray
    confidence: np.ndarray
    reconstruction_error: float
    lle_fraction: float = 1.0
    timings: dict | None = None
    room_light: RoomLight | None = None


# ----------------------------------------------------------------------------
# locally linear embedding weights (eq. 18)
# ----------------------------------------------------------------------------


def lle_weights(
    points: np.ndarray, normals: np.ndarray, *, k: int = 10, reg: float = 1e-3, normal_scale: float = 0.05
) -> sp.csr_matrix:
    """Locally linear embedding weights ``omega^N`` of eq. 18 on an Open3D KD-tree.

    Parameters
    ----------
    points : (n, 3) float
        Camera-frame positions in metres.
    normals : (n, 3) float
        Unit normals.
    k : int
        Number of neighbours ``|N_l(p)|`` (the point itself excluded).
    reg : float
        Regulariser of the local Gram matrix: ``G + (reg trace(G) + reg) I``.
    normal_scale : float
        Metres per unit of normal in the 6-D search feature ``[p, s n]``.

    Returns
    -------
    weights : (n, n) scipy.sparse.csr_matrix float64
        Row ``p`` holds ``omega^N_pq`` for the ``k`` neighbours ``q``; every
        row sums to 1.

    Notes
    -----
    Neighbours are the ``k`` nearest points in ``[p, s n]`` found with
    ``open3d.core.nns.NearestNeighborSearch`` (Chen & Koltun 2013 use position
    and normal jointly for their direct-irradiance LLE term). The weights solve
    eq. 18, the constrained LLE problem of Roweis & Saul (2000):

    .. math::

        \\min_w \\|n_p - \\sum_q w_q n_q\\|^2 \\quad \\text{s.t.} \\sum_q w_q = 1,

    i.e. ``(G + r I) w = 1``, ``w /= sum(w)`` with the local Gram matrix
    ``G_jk = (n_p - n_j) . (n_p - n_k)``. Shading of a Lambertian surface under
    distant light is locally linear in the normal, so eq. 17 reconstructs
    ``S_p`` from its neighbours with the same weights (Jeon et al. 2014).
    """
    import open3d as o3d

    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got shape {p.shape}")
    if n.shape != p.shape:
        raise ValueError(f"normals must have the shape of points {p.shape}, got {n.shape}")
    k = int(k)
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if p.shape[0] <= k:
        raise ValueError(f"need more than k={k} points for LLE, got {p.shape[0]}")
    if not (np.isfinite(reg) and reg >= 0):
        raise ValueError(f"reg must be >= 0, got {reg}")
    if not np.all(np.isfinite(p)) or not np.all(np.isfinite(n)):
        raise ValueError("points and normals must be finite")
    m = p.shape[0]
    feat = np.concatenate([p, float(normal_scale) * n], axis=1).astype(np.float32)
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(feat))
    nns.knn_index()
    idx, _ = nns.knn_search(o3d.core.Tensor(feat), k + 1)
    idx = idx.numpy().astype(np.int64)
    # Drop the query itself (not necessarily column 0 when points coincide).
    own = idx == np.arange(m)[:, None]
    has_own = own.any(axis=1)
    own[~has_own, -1] = True  # query not returned: drop the farthest instead
    nbr = idx[~own].reshape(m, k)

    w = np.empty((m, k))

    def part(sl):  # rows are independent: chunks on the thread pool, identical to one batch, less memory
        z = n[nbr[sl]] - n[sl, None, :]  # (m, k, 3)
        gram = np.matmul(z, z.transpose(0, 2, 1))
        tr = np.trace(gram, axis1=1, axis2=2)
        gram[:, np.arange(k), np.arange(k)] += (reg * tr + reg + 1e-12)[:, None]
        w[sl] = np.linalg.solve(gram, np.ones((gram.shape[0], k, 1)))[..., 0]

    solvers.in_parallel(part, solvers.row_slices(m, max(solvers.n_threads(), -(-m // 65536))))
    w /= w.sum(axis=1, keepdims=True)
    # k entries per row: the CSR arrays directly (no COO conversion), columns sorted as tocsr() would
    out = sp.csr_matrix((w.ravel(), nbr.ravel(), np.arange(0, m * k + 1, k)), shape=(m, m))
    out.sort_indices()
    return out


def _lift_rows(m_: sp.csr_matrix, idx: np.ndarray, n: int) -> sp.csr_matrix:
    """The (n, n) CSR matrix with ``m_[i, j]`` at ``(idx[i], idx[j])``, ``idx`` increasing."""
    counts = np.zeros(n, dtype=np.int64)
    counts[idx] = np.diff(m_.indptr)
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(counts, out=indptr[1:])
    return sp.csr_matrix((m_.data, idx[m_.indices], indptr), shape=(n, n))


# ----------------------------------------------------------------------------
# boundary confidence C_B (eqs. 15-16)
# ----------------------------------------------------------------------------


def _relative_variation(channels: np.ndarray, sigma: float, eps: float) -> np.ndarray:
    """``V = sqrt((L_x^2 + L_y^2) / (D_x^2 + D_y^2 + eps^2))`` of eq. 16 over stacked channels.

    ``L_d = |g * d_d f|`` (windowed intrinsic variation, eq. 3) and ``D_d = g *
    |d_d f|`` (windowed total variation, eq. 2) with a Gaussian window ``g``
    (Xu et al. 2012), summed in quadrature over channels.
    """
    num = np.zeros(channels.shape[1:], dtype=np.float64)
    den = np.zeros_like(num)
    for f in channels:
        for axis in (0, 1):
            d = np.diff(f, axis=axis, append=np.take(f, [-1], axis=axis))
            num += ndimage.gaussian_filter(d, sigma, mode="nearest") ** 2
            den += ndimage.gaussian_filter(np.abs(d), sigma, mode="nearest") ** 2
    return np.sqrt(num / (den + eps * eps))


def boundary_confidence(
    log_luma: np.ndarray,
    normals: np.ndarray,
    valid: np.ndarray,
    *,
    sigma: float = 2.5,
    eps_image: float = 0.05,
    eps_normal: float = 1.0,
) -> np.ndarray:
    """Boundary confidence ``C_B = sqrt(V^B V^D)`` of eqs. 15-16.

    Parameters
    ----------
    log_luma : (H, W) float
        Log luma of the (structure) image, the ``B`` channel of eq. 16.
    normals : (H, W, 3) float
        Normals of the refined depth, the ``D`` channels of eq. 16.
    valid : (H, W) bool
        Pixels with geometry; elsewhere ``V^D = 0``.
    sigma : float
        Window standard deviation in pixels.
    eps_image, eps_normal : float
        ``epsilon`` of eq. 16 for each variation.

    Returns
    -------
    confidence : (H, W) float64 in [0, 1]

    Notes
    -----
    ``|g * df| <= g * |df|``, so each ``V`` lies in [0, 1]: close to 1 on a
    structural edge (consistent gradient direction in the window), small on
    texture and noise, ~0 on flat areas (Xu et al. 2012). Eq. 16 names the
    refined depth ``D``; its variation is taken on the normal field of the
    refined depth (its first derivative) because a slanted plane has a constant
    nonzero depth gradient and would score ``V = 1`` everywhere; creases and
    occlusion edges are where normals change. ``C_B`` is high where the image
    edge coincides with a geometric edge, so the image edge is explained by
    shading: eq. 14 then keeps ``R`` smooth while eqs. 17 and 19 let ``S`` and
    ``H`` change.
    """
    vb = _relative_variation(np.asarray(log_luma, dtype=np.float64)[None], sigma, eps_image)
    nrm = np.where(np.asarray(valid)[..., None], np.asarray(normals, dtype=np.float64), 0.0)
    vd = _relative_variation(np.moveaxis(nrm, -1, 0), sigma, eps_normal)
    vd[~np.asarray(valid, dtype=bool)] = 0.0
    return np.clip(np.sqrt(vb * vd), 0.0, 1.0)


# ----------------------------------------------------------------------------
# room-lighting shading guide (not in §3.2)
# ----------------------------------------------------------------------------


# ----------------------------------------------------------------------------
# sparse operators
# ----------------------------------------------------------------------------


def _grid_edges(h: int, w: int, d: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Pixel pairs ``(p, q)`` ``d`` pixels apart along rows and columns (flat row-major indices)."""
    idx = np.arange(h * w).reshape(h, w)
    if d >= w and d >= h:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    a = np.concatenate([idx[:, :-d].ravel(), idx[:-d, :].ravel()])
    b = np.concatenate([idx[:, d:].ravel(), idx[d:, :].ravel()])
    return a, b


def _laplacian(a: np.ndarray, b: np.ndarray, wgt: np.ndarray, n: int) -> sp.csr_matrix:
    """Weighted graph Laplacian ``D^T diag(w) D`` of the pairs ``(a, b)``."""
    deg = np.bincount(a, wgt, n) + np.bincount(b, wgt, n)
    off = sp.coo_matrix((-wgt, (a, b)), shape=(n, n))
    return (off + off.T + sp.diags(deg)).tocsr()


def _grid_average(h: int, w: int) -> sp.csr_matrix:
    """Rows averaging the 4-neighbours of each pixel (rows sum to 1)."""
    a, b = _grid_edges(h, w)
    n = h * w
    adj = sp.coo_matrix((np.ones(a.size), (a, b)), shape=(n, n))
    adj = (adj + adj.T).tocsr()
    deg = np.asarray(adj.sum(axis=1)).ravel()
    return sp.diags(1.0 / deg) @ adj


def _sh_target(shading_lin: np.ndarray, normals: np.ndarray, valid: np.ndarray, cfg) -> np.ndarray:
    """Log of the robust order-``sh_order`` SH fit of a linear gray shading on the normals.

    ``sh.fit_sh`` (Huber IRLS, ridge ``sh_ridge`` on bands >= 1) over ``valid``;
    the fit is clamped below at ``sh_floor`` times its 99th percentile on
    ``valid`` (a band-limited fit can dip to <= 0) before the logarithm.
    """
    from . import sh

    h, w = valid.shape
    coeffs = sh.fit_sh(shading_lin.reshape(h, w), normals, valid, order=int(cfg.sh_order), robust=True,
                       ridge=cfg.sh_ridge)
    val = sh.eval_sh(coeffs, normals).ravel()
    top = float(np.percentile(val[valid.ravel()], 99))
    return np.log(np.maximum(val, cfg.sh_floor * max(top, 1e-12)))


# ----------------------------------------------------------------------------
# the decomposition
# ----------------------------------------------------------------------------


def decompose(
    rgb: np.ndarray,
    depth: np.ndarray,
    mask: np.ndarray,
    normals: np.ndarray,
    intrinsics,
    config: IntrinsicConfig = IntrinsicConfig(),
    *,
    structure: np.ndarray | None = None,
    shading_guide: np.ndarray | None = None,
    on_core_free: Callable[[], None] | None = None,
) -> IntrinsicResult:
    """Split an RGB-D image into reflectance, shading and shadow (Bao et al. 2022, §3.2).

    Parameters
    ----------
    rgb : (H, W, 3) float32
        Linear RGB, may be dim and noisy (an 8-bit capture decoded).
    depth : (H, W) float32
        Refined depth in metres, 0 where missing.
    mask : (H, W) bool
        True where depth is valid.
    normals : (H, W, 3) float32
        Unit camera-frame normals of the refined depth (raw ones when no
        refinement ran), zero where invalid.
    intrinsics : geo_relight.camera.Intrinsics
    config : IntrinsicConfig
    structure : (H, W) or (H, W, 3) float, optional
        RTV structure image from §3.1 (linear, any scale, e.g. the luma
        divided by its 99th percentile). When given, ``V^B`` of ``C_B``
        (eq. 16) is computed on it instead of on a Gaussian-smoothed copy of
        ``rgb``, and, only with ``config.structure_rs``, also the intensity
        part of ``omega^R`` (Jeon et al. 2014 compute their local reflectance
        weights on the structure layer; off by default, see
        ``IntrinsicConfig.structure_rs``); a colour (H, W, 3) structure also
        supplies the chromaticity, a gray one leaves it to the smoothed
        ``rgb``.
    shading_guide : (H, W) float, optional
        A shading estimate (any scale, > 0) that eq. 17 smooths the shading
        *relative to*: ``sum_p (1 - C_B) ((s - g)_p - sum_q w_pq (s - g)_q)^2``
        with ``g`` its blurred log (``guide_blur``). Default: the shading of
        :func:`estimate_room_light` on the given geometry when
        ``config.room_light``, else none (plain eq. 17).
    on_core_free : callable, optional
        Called with no arguments (on this thread) once the light fit, which
        runs on the thread pool beside the weights and the assembly, has
        returned: the solve that follows leaves the second core mostly idle,
        so a caller can start independent work there
        (:func:`geo_relight.scene.run_pipeline` starts the lighting stage's
        segmentation). Called exactly once, with or without a light fit.

    Returns
    -------
    IntrinsicResult
        ``reflectance`` (H, W, 3), ``shading`` and ``shadow`` (H, W) float32
        with ``rgb ~ reflectance * shading * shadow``, the confidence ``C_B``
        and the relative reconstruction error over ``mask``.

    Raises
    ------
    ValueError, TypeError
        On shape, dtype or value errors of the inputs (message names the
        parameter, expected vs got).

    Notes
    -----
    Choices where the paper is implicit, with their sources:

    * Log domain with ``i_c = log(I_c + eps)``, ``eps`` relative to the
      99th-percentile luma (keeps the decomposition scale-equivariant).
    * ``omega_iw`` (eq. 12): the luma ``Y / Y_99`` clipped to
      ``[iw_floor, 1]``; Chen & Koltun (2013) weight their data term by the
      luminance because dark pixels are dominated by noise.
    * ``omega^R_pq`` (eq. 14) on 4-neighbours (``rs_offsets``):
      ``exp(-|c_p - c_q|^2 / 2 sigma_c^2) [C + (1 - C) exp(-(y_p - y_q)^2 /
      2 sigma_i^2)]`` with rg-chromaticity ``c`` and log-luma ``y`` of the
      guidance image (the denoised input; the structure layer only with
      ``structure_rs``);
      chromaticity-and-intensity similarity
      after Jeon et al. (2014, local reflectance constraint) and Chen & Koltun
      (2013). ``C`` is the pair's ``C_B`` times ``cb_waive`` (0 by default):
      the intensity factor can be waived on geometric edges so that a
      crease's intensity step goes to shading (better LMSE, worse global
      si-MSE on the tuning scene; see ``cb_waive``). The channel norm of
      ``||R_p - R_q||`` is weighted by ``omega_c``, which makes the problem
      separate exactly (module docstring); the exponent of eq. 14 is 2
      (least squares).
    * ``C_B`` (eqs. 15-16): :func:`boundary_confidence`. Eq. 14 multiplies by
      ``|C_B|``, which is ~0 on every flat surface and leaves ``R`` held only
      by the data term there; ``beta_R + C_B`` is used. Measured on the tuning
      scene (seed 0, 320x240): literal ``beta_R = 0`` gives reflectance
      si-MSE 0.0143 / shading si-MSE 0.0368 / LMSE 0.0129 in 19.5 s,
      ``beta_R = 0.3`` gives 0.0146 / 0.0388 / 0.0124 in 9.4 s (the floor
      mainly buys conditioning). Pair weights use the mean of the two
      pixels' ``C_B``.
    * ``omega^N`` (eqs. 17-18): :func:`lle_weights` on the Open3D cloud of the
      valid pixels, neighbours in ``[p, s n]``. Pixels with no depth or
      normal take the nearest measured pixel's depth and normal
      (``fill_geometry``); with that off they get image-space 4-neighbour
      averaging rows instead (still rows summing to 1).
    * Hue (eq. 21) in the log domain: ``sum_c omega_c (kappa_c - chi_c)^2``,
      the difference of log chromaticities of ``I`` and ``R``.
    * ``N_b`` (eq. 22): pixels with ``C_B >= tau_b`` dilated by one pixel
      ("strong confidence ... and its adjacent pixels"); if empty, the
      brightest 5% of pixels (lit, hence unshadowed). A ridge of 1e-6 on
      ``s`` and ``h`` fixes the remaining gauge (R vs S scale).
    * Room-light guide (not in §3.2): the local terms cannot tell a smooth
      shading gradient from reflectance in a dim, noisy image, nor tie the
      shading levels of surfaces of different orientation and albedo; the
      solution's shading came out nearly flat (log std 0.02 within a surface
      against the truth's 0.21-0.24). :func:`estimate_room_light` fits a
      physical room lighting to the image instead, and eq. 17 is applied to
      ``s - g`` with ``g`` its blurred log (one extra right-hand side, same
      matrix). The fit runs on a worker thread beside the weights, the LLE
      and the assembly. Measured at 640x480, reflectance si-MSE /
      input-as-albedo, raw | refined inputs: seed 0 (tuning) 0.832 | 1.081
      without, 0.555 | 0.531 with (``gamma_s`` 300), 0.426 | 0.404 since
      the fit converges and uses side-window normals (see
      :func:`estimate_room_light`); the true lighting and AO evaluated on
      our geometry would give 0.378 | 0.481 (320x240).
    * Output scale: ``H`` is left as solved (1 on ``N_b``); ``R`` and ``S``
      are rescaled so that the 99th percentile of ``pi max_c R_c`` equals
      ``albedo_white``.
    * Solver: the gray system (3N unknowns, interleaved per pixel) by
      conjugate gradients with a symmetric two-grid preconditioner (3x3
      block-Jacobi smoothing, exact SuperLU coarse solve on piecewise-constant
      ``f x f`` aggregates), its matrix an operator on the three blocks
      (:class:`geo_relight.solvers.Interleaved3`: interleaving the 10 M entries
      cost 1.2-1.9 s of the assembly at 640x480), iterated in
      float32 (halved the solve time at 640x480, same metrics); the matrix
      products and the block smoothing run on row blocks in a thread pool,
      bit-identical to one thread (seed 1 at 640x480 on 2 cores, four
      interleaved runs each: gray solve 4.6-4.9 s on one thread, 3.6-4.2 s on
      two); the chroma system by Jacobi-preconditioned CG.
      With ``lambda_sh > 0`` the gray matrix gains ``lambda_sh (1 - C_B)`` on
      the ``s`` diagonal and the right-hand side ``lambda_sh (1 - C_B) log
      SH(n)``; the preconditioner is built once and reused by the outer SH
      iterations (warm-started CG).
      pyamg smoothed aggregation was measured first (320x240 synthetic room,
      230k unknowns): scalar SA 260-300 iterations, systems SA (3 near-null
      vectors) 29-37 iterations but 4-12 s of setup, both slower than this.
    """
    cfg = config
    if not isinstance(cfg, IntrinsicConfig):
        raise TypeError(f"config must be an IntrinsicConfig, got {type(cfg).__name__}")
    rgb, depth, mask, normals, structure = _check_inputs(rgb, depth, mask, normals, intrinsics, structure)
    if shading_guide is not None:
        shading_guide = np.asarray(shading_guide, dtype=np.float64)
        if shading_guide.shape != rgb.shape[:2]:
            raise ValueError(f"shading_guide must be (H, W) = {rgb.shape[:2]}, got {shading_guide.shape}")
        if not (np.all(np.isfinite(shading_guide)) and shading_guide.min() > 0):
            raise ValueError("shading_guide must be finite and > 0 everywhere")
    t0 = time.perf_counter()
    timings = {}
    h, w = rgb.shape[:2]
    n = h * w
    wc = LUMA_WEIGHTS

    # --- log image, luma, data weight (eq. 12) --------------------------------
    luma = rgb @ wc
    y99 = float(np.percentile(luma, 99))
    if y99 <= 0:
        raise ValueError("rgb is black (99th-percentile luma is 0): nothing to decompose")
    eps = cfg.eps * y99
    logi = np.log(rgb + eps)  # (H, W, 3)
    ibar = logi @ wc  # omega-weighted mean log, the gray part
    kappa = logi - ibar[..., None]  # log chromaticity (hue term target)
    w_iw = np.clip(luma / y99, cfg.iw_floor, 1.0).ravel()

    # --- guidance images for omega^R and V^B ----------------------------------
    # chromaticity from a colour structure layer or the denoised input; intensity from the
    # structure layer (gray or colour) when given, else from the lightly denoised input
    base_c = structure if structure is not None and structure.ndim == 3 else rgb
    guide_c = ndimage.gaussian_filter(np.maximum(base_c, 0.0), (cfg.guide_sigma, cfg.guide_sigma, 0.0), mode="nearest")
    eps_c = cfg.eps * max(float(np.percentile(guide_c @ wc, 99)), 1e-12)
    chrom = (guide_c[..., :2] + eps_c) / (guide_c.sum(axis=2) + 3 * eps_c)[..., None]  # rg chromaticity
    if structure is None:
        base_i = rgb @ wc
    else:
        base_i = np.maximum(structure if structure.ndim == 2 else structure @ wc, 0.0)
    guide_i = ndimage.gaussian_filter(base_i, cfg.intensity_sigma, mode="nearest")
    glog = np.log(guide_i + cfg.eps * max(float(np.percentile(guide_i, 99)), 1e-12))  # V^B of C_B (eq. 16)
    glog_r = glog  # intensity factor of omega^R (eq. 14)
    if structure is not None and not cfg.structure_rs:
        # RTV removes texture, i.e. exactly the albedo edges omega^R must see: keep the input there
        gi = ndimage.gaussian_filter(rgb @ wc, cfg.intensity_sigma, mode="nearest")
        glog_r = np.log(gi + cfg.eps * max(float(np.percentile(gi, 99)), 1e-12))

    # --- geometry validity, confidence C_B ------------------------------------
    geo = _with_geometry(mask, depth, normals)
    measured = geo.copy()  # before the fill: the SH prior only trusts measured normals
    # E is invariant under (rho, i) -> (rho + c, i + c) (no ridge on rho), so the weighted mean
    # log luma is taken out before the solve and given back to rho: the CG tolerance then applies
    # to the image content, not to the overall exposure.
    i0 = float(np.sum(w_iw * ibar.ravel()) / np.sum(w_iw))
    cf = chrom.reshape(n, 2)

    def guide_state(fit, given, regions):
        """``(guide, log H^, segment labels, g, fit R^2, paint regions)`` of eq. 17's guide term.

        ``g`` is the centred log of the guide (the fit's shading, or ``given``) plus, for a fit, its
        low-frequency residual correction (``guide_residual``). It needs only the image and the fit, so
        with the evidence prior off the fit's job derives it on its thread, beside the weights, the LLE
        and the assembly; ``regions`` False: the paint regions (which read the filled geometry) are
        not available there.
        """
        guide_img, h_log = given, None
        if fit is not None:
            guide_img = fit.shading
            if cfg.shadow_prior > 0 and fit.lights:
                guide_img = fit.unshadowed
                h_log = np.log(np.clip(fit.shadow.astype(np.float64), 1e-2, 1.0)).ravel()
        lab = None if fit is None or fit.labels is None else fit.labels.ravel()
        if lab is not None and lab.shape != (n,):
            lab = None
        h0 = 0.0 if h_log is None else h_log
        reg = None  # evidence_regions: the regions bounded by paint edges, where the evidence prior acts
        fit_r2 = None  # share of the low-frequency log luma the fit explains (evidence_prior / evidence_levels)
        g_log = None
        if guide_img is None:
            return guide_img, h_log, lab, g_log, fit_r2, reg
        g_log = np.log(np.maximum(guide_img.astype(np.float64), 1e-12 * float(guide_img.max())))
        if cfg.guide_blur > 0:
            g_log = ndimage.gaussian_filter(g_log, cfg.guide_blur * w, mode="nearest")
        g_log = (g_log - g_log.mean()).ravel()
        wants_r2 = cfg.evidence_prior > 0 or cfg.evidence_levels or log.isEnabledFor(logging.DEBUG)
        if fit is not None and wants_r2:
            fit_r2 = guide.fit_explained(ibar.ravel() - i0, g_log + h0, w_iw, cf, cfg.guide_chroma_sigma,
                                         max(cfg.guide_residual_sigma * w, 6.0), (h, w))
            log.debug("room-light fit explains R^2 = %.3f of the low-frequency log luma", fit_r2)
        if (regions and cfg.evidence_prior > 0 and cfg.evidence_regions and fit_r2 is not None
                and fit_r2 < cfg.evidence_r2):
            shd = fit.shadow if fit.lights else None
            reg, st = guide.paint_regions(rgb, depth, normals, measured, shd, edge=cfg.evidence_edge,
                                          chroma_edge=cfg.evidence_chroma_edge, radius=cfg.evidence_radius,
                                          min_region=cfg.evidence_min_region, close=cfg.evidence_close,
                                          warm=cfg.evidence_warm if cfg.evidence_warm > 0 else None,
                                          max_width=int(cfg.evidence_max_width), partition=cfg.evidence_partition,
                                          superpixel=float(cfg.evidence_superpixel),
                                          boundary_share=float(cfg.evidence_boundary),
                                          warm_floor=float(cfg.evidence_warm_floor),
                                          warm_planck=float(cfg.evidence_warm_planck))
            reg = reg.ravel()
            log.debug("evidence regions: %s", st)
        if cfg.guide_residual > 0 and fit is not None:  # the fit's own guide, not a given one
            # what the fit leaves unexplained at low frequency, beyond an albedo level per chromaticity
            # (guide_levels), is taken for shading: g += beta G_sigma * (i - g - h - level) (texture is above sigma)
            res_ = ibar.ravel() - i0 - g_log - h0
            if reg is not None and cfg.evidence_region_guide:  # the paint regions' levels, not the chromaticity's
                res_ = (res_ - guide.segment_levels(res_, w_iw, reg)).reshape(h, w)
            elif cfg.guide_levels == "chroma":
                lev = guide.chroma_levels(res_, w_iw, cf, cfg.guide_chroma_sigma)
                if cfg.evidence_levels and fit_r2 is not None:  # shrink toward one level by the fit's evidence
                    glob = float(np.sum(w_iw * res_) / np.sum(w_iw))
                    lev = glob + min(1.0, fit_r2 / cfg.evidence_r2) * (lev - glob)
                res_ = (res_ - lev).reshape(h, w)
            else:
                res_ = (res_ - guide.segment_levels(res_, w_iw, lab)).reshape(h, w)
            sig = max(cfg.guide_residual_sigma * w, 6.0)  # texture must lie above sigma: at least 6 px
            wgt = w_iw.reshape(h, w)
            u = ndimage.gaussian_filter(res_ * wgt, sig, mode="nearest") / np.maximum(
                ndimage.gaussian_filter(wgt, sig, mode="nearest"), 1e-12)
            g_log = g_log + cfg.guide_residual * u.ravel()
            g_log = g_log - g_log.mean()
        return guide_img, h_log, lab, g_log, fit_r2, reg

    guide_job = None
    if shading_guide is None and cfg.room_light and measured.sum() >= _ROOM_LIGHT_MIN_PIXELS:
        early_guide = not (cfg.evidence_prior > 0 and cfg.evidence_regions)

        def fit_and_guide(depth_, normals_):
            """The room-light fit (ray casting, small dense fits), then its guide state (or its ValueError).

            The geometry is passed in: the main thread fills its holes meanwhile (``fill_geometry``).
            """
            try:
                fit = estimate_room_light(
                    rgb, depth_, mask, normals_, intrinsics, clusters=int(cfg.room_light_clusters),
                    ridge=float(cfg.room_light_ridge), normal_window=cfg.room_light_normal_window,
                    max_lights=int(cfg.room_light_max_lights), kinds=tuple(cfg.room_light_kinds),
                    max_width=int(cfg.room_light_max_width),
                    shadow_softness=float(cfg.shadow_softness), image_shadows=bool(cfg.image_shadows),
                    aperture_lights=bool(cfg.aperture_lights), weight_power=float(cfg.room_light_weight_power),
                    refit_kinds=bool(cfg.room_light_refit_kinds), masked_lights=bool(cfg.masked_lights),
                    aperture_em=int(cfg.aperture_em), aperture_fill=float(cfg.aperture_fill),
                    aperture_invariant=bool(cfg.aperture_invariant),
                )
            except ValueError as exc:
                return exc, None
            state = guide_state(fit, None, regions=False) if early_guide else None
            # this thread's malloc arena keeps the fit's freed temporaries; the main thread's assembly,
            # the stage's peak, cannot reuse them (docs/notes/speed.md)
            trim_heap()
            return fit, state

        # the fit and its guide run beside the weights, LLE and assembly
        guide_job = solvers.pool().submit(fit_and_guide, depth, normals)
    measured_fraction = float(measured.mean())
    if cfg.fill_geometry and geo.any() and not geo.all():
        # nearest measured pixel's depth and normal (on the hole pixel's own ray): holes sit on
        # silhouettes, and image-space averaging there would tie the shading of both sides
        depth, normals = fill_nearest(geo, depth.astype(np.float32), normals.astype(np.float32))
        geo = np.ones_like(geo)
    cb = boundary_confidence(
        glog, normals, geo, sigma=cfg.cb_sigma, eps_image=cfg.cb_eps_image, eps_normal=cfg.cb_eps_normal
    )
    cbf = cb.ravel()

    gl = glog_r.ravel()
    ra, rb, w_rs = [], [], []
    for d in cfg.rs_offsets:
        a_d, b_d = _grid_edges(h, w, int(d))
        wr = np.exp(-np.sum((cf[a_d] - cf[b_d]) ** 2, axis=1) / (2 * cfg.sigma_chroma**2))
        cb_d = 0.5 * (cbf[a_d] + cbf[b_d])
        # optionally waive the intensity similarity where C_B says the edge is geometric (shading)
        wv = cfg.cb_waive * cb_d
        wr *= wv + (1.0 - wv) * np.exp(-((gl[a_d] - gl[b_d]) ** 2) / (2 * cfg.sigma_intensity**2))
        ra.append(a_d)
        rb.append(b_d)
        w_rs.append((cfg.beta_r + cb_d) * wr)  # eq. 14 weights
    ra, rb, w_rs = np.concatenate(ra), np.concatenate(rb), np.concatenate(w_rs)
    a, b = _grid_edges(h, w)
    w_hs = 1.0 - 0.5 * (cbf[a] + cbf[b])  # eq. 19 weights
    timings["weights"] = time.perf_counter() - t0

    # --- LLE shading operator (eqs. 17-18) ------------------------------------
    t1 = time.perf_counter()
    geo_idx = np.flatnonzero(geo.ravel())
    avg = _grid_average(h, w)
    if geo_idx.size > cfg.lle_k + 1:
        pts = backproject(depth, intrinsics, geo).astype(np.float64).reshape(n, 3)[geo_idx]
        nn = normals.reshape(n, 3)[geo_idx]
        nn = nn / np.linalg.norm(nn, axis=1, keepdims=True)
        lle_full = _lift_rows(lle_weights(pts, nn, k=cfg.lle_k, reg=cfg.lle_reg, normal_scale=cfg.normal_scale),
                              geo_idx, n)
        is_geo = np.zeros(n, dtype=bool)
        is_geo[geo_idx] = True
        wn = lle_full + sp.diags((~is_geo).astype(np.float64)) @ avg
        if cfg.gamma_nl > 0:
            wn2 = _lift_rows(lle_weights(pts, nn, k=cfg.lle_k, reg=cfg.lle_reg,
                                         normal_scale=cfg.nonlocal_normal_scale), geo_idx, n)
            m_nl = (sp.diags(is_geo.astype(np.float64)) - wn2).tocsr()
    else:
        is_geo = np.zeros(n, dtype=bool)
        wn = avg
    m_s = (sp.identity(n, format="csr") - wn).tocsr()
    if cfg.gamma_nl <= 0 or not is_geo.any():
        m_nl = None
    lle_full = wn2 = None  # memory: in m_s / m_nl now (the stage's peak is in the assembly below)
    timings["lle"] = time.perf_counter() - t1

    # --- reliable region N_b (eq. 22) -----------------------------------------
    nb = ndimage.binary_dilation(cb >= cfg.tau_b).ravel()
    if not nb.any():
        nb = luma.ravel() >= np.percentile(luma, 95)

    # --- gray system in (rho, s, h) -------------------------------------------
    t2 = time.perf_counter()
    ridge = 1e-6
    l_r = _laplacian(ra, rb, w_rs, n)
    del ra, rb, w_rs  # memory: in l_r
    l_s = (m_s.T @ sp.diags(1.0 - cbf) @ m_s).tocsr()
    del wn, avg

    def apply_ls(v):  # l_s @ v through its factors (l_s itself is freed once in a_ss)
        out = m_s.T @ ((1.0 - cbf) * (m_s @ v))
        return out if m_nl is None else out + (cfg.gamma_nl / cfg.gamma_s) * (m_nl.T @ (m_nl @ v))
    if m_nl is not None:
        l_s = (l_s + (cfg.gamma_nl / cfg.gamma_s) * (m_nl.T @ m_nl)).tocsr()
    l_h = _laplacian(a, b, w_hs, n)
    del a, b, w_hs  # memory: in l_h
    # the diagonal terms go into the stored diagonals (solvers.plus_diagonal: scipy's sparse "+" merges the
    # whole matrix); same values, in the same order, as dw + lambda L + diag(...)
    plus_diag = solvers.plus_diagonal
    # a_rr carries the absolute prior on rho (lambda_a)
    a_rr = plus_diag(plus_diag(cfg.lambda_s * l_r, w_iw, inplace=True), cfg.lambda_a * w_iw, inplace=True)
    a_ss = plus_diag(plus_diag(cfg.lambda_s * cfg.gamma_s * l_s, w_iw, inplace=True), ridge, inplace=True)
    del l_s  # memory: in a_ss
    w_sh = None
    if cfg.lambda_sh > 0 and measured.sum() >= 10 * (int(cfg.sh_order) + 1) ** 2:
        # global geometric shading prior: lambda_sh (1 - C_B) (s - log SH(n))^2 on pixels with normals
        w_sh = cfg.lambda_sh * measured.ravel() * (1.0 - cbf)
        a_ss = plus_diag(a_ss, w_sh, inplace=True)
    a_hh = plus_diag(plus_diag(cfg.lambda_s * cfg.gamma_h * l_h, w_iw, inplace=True),
                     cfg.lambda_c * cfg.alpha * nb.astype(np.float64) + ridge, inplace=True)
    # interleaved unknowns x[3p + j], j = (rho, s, h): 3x3 blocks per pixel, coupled by w_iw (eq. 12);
    # the matrix sum_j kron(A_jj, e_j e_j^T) + kron(diag(w_iw), 1 1^T - I) as an operator on its three
    # blocks, never assembled (values in float32: the solver iterates in float32; the 3x3 blocks below
    # keep float64 diagonals)
    big = solvers.Interleaved3((a_rr, a_ss, a_hh), w_iw)
    if w_sh is not None and cfg.sh_init == "solve":
        big_plain = solvers.Interleaved3((a_rr, a_ss - sp.diags(w_sh), a_hh), w_iw)
    # i0 (above) is taken out of the right-hand side and given back to rho after the solve
    rhs_g = np.repeat(w_iw * (ibar.ravel() - i0), 3)
    blocks = np.repeat(w_iw[:, None, None], 3, axis=1).repeat(3, axis=2)
    for j, blk in enumerate((a_rr, a_ss, a_hh)):
        blocks[:, j, j] = blk.diagonal()
    if w_sh is not None and cfg.sh_init == "solve":
        blocks_plain = blocks.copy()
        blocks_plain[:, 1, 1] -= w_sh
    # chroma system: (w_iw + lambda_c) I + lambda_s L_R, three right-hand sides
    a_chi = (sp.diags(w_iw + cfg.lambda_c) + cfg.lambda_s * l_r).tocsr()
    rhs_chi = (w_iw + cfg.lambda_c)[:, None] * kappa.reshape(n, 3)
    del a_rr, a_ss, a_hh, l_r, l_h  # memory: in big, blocks and a_chi now
    timings["assemble"] = time.perf_counter() - t2
    solver_job = None
    if guide_job is not None and cfg.shadow_prior <= 0 and cfg.evidence_prior <= 0:
        # the matrix is final (only the shadow and evidence priors add to it below): its two-grid
        # set-up (Galerkin product, SuperLU, which releases the GIL) starts beside the wait for the light
        # fit and the guide, which change only the right-hand side
        from .threads import background

        solver_job = background(solvers.two_grid_solver, big, blocks, (h, w))

    # --- shading guide: eq. 17 on s - g instead of s (one right-hand-side term) --
    t_g = time.perf_counter()
    room_light = None
    early = None  # the guide's state, when the fit's job derived it
    if guide_job is not None:
        fitted, early = guide_job.result()
        if isinstance(fitted, ValueError):  # no usable lighting fit (e.g. a frame without positive shading)
            log.warning("room-light guide skipped: %s", fitted)
        else:
            room_light = fitted
    if on_core_free is not None:
        on_core_free()
    if early is None:
        early = guide_state(room_light, shading_guide, regions=True)
    shading_guide, h_log, lab, g_log, fit_r2, reg = early
    h0 = 0.0 if h_log is None else h_log
    if h_log is not None:
        # cast shadows go to H: the guide is the unshadowed model, and h is drawn toward the predicted
        # soft shadow ratio, lambda_H sum_p (h_p - log H^_p)^2; predicted-shadow pixels leave N_b
        in_shadow = nb & (h_log < np.log(0.9))
        d_h = cfg.shadow_prior * np.ones(n) - cfg.lambda_c * cfg.alpha * in_shadow
        big.add_diagonal(2, d_h)
        blocks[:, 2, 2] += d_h
        rhs_g[2::3] += cfg.shadow_prior * h_log
    x0_rho = None  # the evidence prior's target, the gray system's warm start for rho when it acts
    if shading_guide is not None:
        rhs_g[1::3] += cfg.lambda_s * cfg.gamma_s * apply_ls(g_log)
    if cfg.evidence_prior > 0 and fit_r2 is not None:
        # absolute prior toward one global level, weighted by what the fit leaves unexplained
        lam_e = cfg.evidence_prior * max(0.0, 1.0 - fit_r2 / cfg.evidence_r2)
        if lam_e > 0:
            resid_e = ibar.ravel() - i0 - g_log - h0
            if reg is not None:  # one level per region bounded by paint edges (not one for the image)
                t_e = guide.segment_levels(resid_e, w_iw, reg)
            else:
                t_e = float(np.sum(w_iw * resid_e) / np.sum(w_iw))
            if cfg.evidence_max_move > 0:  # each pixel's target at most max_move (log) from i - g - h
                mv = t_e - resid_e
                t_e = np.where(np.abs(mv) > cfg.evidence_max_move,
                               resid_e + np.clip(mv, -cfg.evidence_max_move, cfg.evidence_max_move), t_e)
            x0_rho = t_e
            big.add_diagonal(0, lam_e * w_iw)
            blocks[:, 0, 0] += lam_e * w_iw
            rhs_g[0::3] += lam_e * w_iw * t_e
    if cfg.lambda_a > 0:
        # absolute reflectance prior: rho drawn toward one level per chromaticity segment of the light fit,
        # the segment's mean of i - g - h (without a fit: one level for the image)
        resid = ibar.ravel() - i0 - (0.0 if shading_guide is None else g_log) - h0
        a_lab = lab if cfg.absolute_levels == "segments" else None
        target = guide.segment_levels(resid, w_iw, a_lab)
        if cfg.absolute_sigma > 0:
            # only the low frequencies: the warm start's rho with its low-pass deviation from the level removed
            sig_a = max(cfg.absolute_sigma * w, 1.0)
            wgt = w_iw.reshape(h, w)
            dev = ndimage.gaussian_filter(((resid - target) * w_iw).reshape(h, w), sig_a, mode="nearest") / np.maximum(
                ndimage.gaussian_filter(wgt, sig_a, mode="nearest"), 1e-12)
            target = resid - dev.ravel()
        rhs_g[0::3] += cfg.lambda_a * w_iw * target
    timings["guide"] = time.perf_counter() - t_g

    t3 = time.perf_counter()
    solve = solver_job.result() if solver_job is not None else solvers.two_grid_solver(big, blocks, (h, w))
    del big, blocks  # memory: the solver holds its float32 copy and the inverted blocks
    if w_sh is None:
        x0 = None
        if shading_guide is not None:  # warm start at the guide: s = g, rho = i - g - h, h = h^ (or 0)
            x0 = np.zeros(3 * n)
            x0[0::3] = ibar.ravel() - i0 - g_log - (0.0 if h_log is None else h_log)
            x0[1::3] = g_log
            if x0_rho is not None:  # the evidence prior acts: rho starts at its target
                x0[0::3] = x0_rho
            if h_log is not None:
                x0[2::3] = h_log
        sol = solve(rhs_g, x0, cfg.tol, int(cfg.maxiter)).reshape(n, 3)
    else:
        # (b) first target: SH fit to the luma itself; albedo varies independently of the normal,
        # so the fit is the albedo-averaged shading. (a) then refit to I / R and re-solve, warm.
        if cfg.sh_init == "luma":
            t_sh, sol = _sh_target(luma.ravel(), normals, measured, cfg), None
        else:  # "solve": first the plain energy, then the SH fit to I / R of that solution
            sol = solvers.two_grid_solver(big_plain, blocks_plain, (h, w))(rhs_g, None, cfg.tol, int(cfg.maxiter))
            sol = sol.reshape(n, 3)
            t_sh = _sh_target(np.exp(ibar.ravel() - i0 - sol[:, 0]), normals, measured, cfg)
        for it in range(int(cfg.sh_iters) + 1):
            rhs_it = rhs_g.copy()
            rhs_it[1::3] += w_sh * t_sh
            x0 = None if sol is None else sol.ravel()
            sol = solve(rhs_it, x0, cfg.tol, int(cfg.maxiter), f"gray system (SH pass {it})").reshape(n, 3)
            if it < int(cfg.sh_iters):
                t_sh = _sh_target(np.exp(ibar.ravel() - i0 - sol[:, 0]), normals, measured, cfg)
    del solve  # memory: the solver's float32 matrix, smoother blocks and coarse LU
    timings["solve_gray"] = time.perf_counter() - t3
    t4 = time.perf_counter()
    jac = sp.diags(1.0 / a_chi.diagonal())
    kap = kappa.reshape(n, 3)
    chi = np.stack(
        [solvers.cg(a_chi, rhs_chi[:, c], kap[:, c], jac, cfg.tol, int(cfg.maxiter), "chroma") for c in range(3)],
        axis=1,
    )
    timings["solve_chroma"] = time.perf_counter() - t4

    rho, s, hh = sol[:, 0] + i0, sol[:, 1], sol[:, 2]
    r_log = rho[:, None] + chi
    # output scale: 99th percentile of pi * max_c R_c over valid pixels = albedo_white
    sel = mask.ravel() if mask.any() else np.ones(n, dtype=bool)
    rmax = np.max(r_log[sel], axis=1)
    shift = np.log(cfg.albedo_white / np.pi) - np.percentile(rmax, 99)
    refl = np.exp(r_log + shift).reshape(h, w, 3)
    shading = np.exp(s - shift).reshape(h, w)
    shadow = np.exp(hh).reshape(h, w)
    err = reconstruction_error(rgb, refl, shading, shadow, mask)
    timings["total"] = time.perf_counter() - t0
    log.info("intrinsic decomposition %dx%d: %s", w, h, {k_: round(v, 2) for k_, v in timings.items()})
    return IntrinsicResult(
        reflectance=refl.astype(np.float32),
        shading=shading.astype(np.float32),
        shadow=shadow.astype(np.float32),
        confidence=cb.astype(np.float32),
        reconstruction_error=err,
        lle_fraction=measured_fraction,
        timings=timings,
        room_light=room_light,
    )


def reconstruction_error(rgb, reflectance, shading, shadow, mask=None) -> float:
    """Relative RMSE ``||R S H - I|| / ||I||`` over ``mask`` (all pixels if None).

    Parameters
    ----------
    rgb, reflectance : (H, W, 3) float
    shading, shadow : (H, W) float
    mask : (H, W) bool, optional

    Returns
    -------
    error : float
        0 for an exact reconstruction.
    """
    rgb = np.asarray(rgb, dtype=np.float64)
    rec = np.asarray(reflectance, dtype=np.float64) * (
        np.asarray(shading, dtype=np.float64) * np.asarray(shadow, dtype=np.float64)
    )[..., None]
    if rec.shape != rgb.shape:
        raise ValueError(f"reconstruction {rec.shape} and rgb {rgb.shape} shapes differ")
    m = np.ones(rgb.shape[:2], dtype=bool) if mask is None or not np.any(mask) else np.asarray(mask, bool)
    den = float(np.sqrt(np.sum(rgb[m] ** 2)))
    return float(np.sqrt(np.sum((rec[m] - rgb[m]) ** 2)) / den) if den > 0 else 0.0
