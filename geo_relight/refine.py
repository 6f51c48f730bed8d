"""§3.1: texture-free shading-based depth refinement (Bao et al. 2022).

The stage has three parts, each a public function:

1. :func:`rtv_smooth` separates the grayscale image into structure and
   texture with relative total variation (Xu et al. 2012, eqs. 1-4); the
   shading model is fitted to the structure image only, so albedo texture
   cannot be "explained" by geometry (no texture copy).
2. :func:`fit_sh1`, :func:`estimate_albedo` and :func:`estimate_beta` fit the
   non-Lambertian model ``S = rho H(N) + beta`` (eqs. 5-10) with first-order
   SH lighting (Wu et al. 2014) and the ``rho`` / ``beta`` priors of
   RGBD-Fusion (Or-El et al. 2015).
3. :func:`refine_depth` runs the whole stage and updates the depth by
   RGBD-Fusion's linearised shape-from-shading energy, then re-estimates
   normals by side-window planes of the refined depth
   (:func:`geo_relight.geometry.side_window_normals`; the Open3D estimator
   of the raw normals with ``output_normals="pca"``).

Units: depth is metres at the interface, but the refinement works in
**millimetres** internally, the unit that the paper's ``sigma_d = 7.071`` and
``lambda_d1``, ``lambda_d2`` assume (in metres ``W_d`` of eq. 9 would be 1
everywhere and both depth priors would vanish). Intensities are the linear
luma of the image divided by its 99th percentile over the valid pixels, so a
dim capture and a bright one give the same structure image and the RTV
thresholds (``eps_s = 0.02``, ``eps = 1e-3``) keep their meaning.

References
----------
Bao, Z., Fu, G., Duan, L. et al., 2022. Geometry-aware relighting of
low-light indoor RGB-D images. Visual Informatics.
Xu, L., Yan, Q., Xia, Y., Jia, J., 2012. Structure extraction from texture
via relative total variation. ACM TOG 31(6) (SIGGRAPH Asia); reference code
``tsmooth.m``.
Or-El, R., Rosman, G., Wetzler, A., Kimmel, R., Bruckstein, A. M., 2015.
RGBD-Fusion: real-time high precision depth recovery. CVPR.
Wu, C., Zollhoefer, M., Niessner, M., Stamminger, M., Izadi, S., Theobalt, C.,
2014. Real-time shading-based refinement for consumer depth cameras. ACM TOG
33(6).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from . import sh
from .camera import Intrinsics

__all__ = [
    "RTVConfig",
    "RefineConfig",
    "RefineResult",
    "rtv_smooth",
    "rtv_energy",
    "luminance",
    "fit_sh1",
    "shading_sh1",
    "depth_to_normals",
    "estimate_albedo",
    "estimate_beta",
    "refine_depth",
    "shading_normals",
]

log = logging.getLogger(__name__)

LUMA = np.array([0.2126, 0.7152, 0.0722])
_C0 = 0.5 / math.sqrt(math.pi)  # Y_00
_C1 = math.sqrt(3.0 / (4.0 * math.pi))  # Y_1m = _C1 * (y, z, x)
_SOLVERS = ("cg", "amg")


# --- configs ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RTVConfig:
    """Relative total variation smoothing (Xu et al. 2012; Bao et al. 2022 eqs. 1-4).

    Attributes
    ----------
    lam : float
        ``lambda_s`` of eq. (4), weight of the RTV term (paper: 0.015). As in
        ``tsmooth.m`` each linear system uses ``lam / 2``: that is the exact
        iteratively-reweighted step for the L1-type energy (4), because the
        quadratic majoriser of ``|x|`` at ``x0`` is ``x^2 / (2 |x0|)``.
    sigma : float
        Initial standard deviation of the Gaussian window ``g(p, q)`` of
        eqs. (2)-(3), pixels (``tsmooth.m``: 3). The window is 3x3-or-wider:
        the kernel spans ``round(5 sigma) | 1`` pixels.
    sigma_min : float
        ``sigma`` is halved after each iteration, never below this (0.5).
    sharpness : float
        ``eps_s``: floor of the gradient magnitude in the texture weight
        ``w = 1 / max(|grad S|, eps_s)`` (``tsmooth.m``: 0.02).
    eps : float
        ``epsilon`` of eq. (1): floor of the inherent variation (1e-3).
    n_iter : int
        Reweighting iterations (4).
    solver : {"cg", "amg"}
        Linear solver: Jacobi-preconditioned conjugate gradients warm-started
        at the previous iterate (default; fastest measured on 640x480), or
        pyamg smoothed-aggregation AMG as CG preconditioner.
    rtol : float
        Relative residual at which each solve stops (1e-2; ``tsmooth.m``
        stops its PCG at 0.1). On 640x480 this needs ~50-75 CG iterations
        per solve instead of ~90-130 at 1e-3, and the structure differs from
        the 1e-3 one by 6e-4 on average (8e-3 at most) on a [0, 1] image.
    """

    lam: float = 0.015
    sigma: float = 3.0
    sigma_min: float = 0.5
    sharpness: float = 0.02
    eps: float = 1e-3
    n_iter: int = 4
    solver: str = "cg"
    rtol: float = 1e-2

    def __post_init__(self):
        for name in ("lam", "sigma", "sigma_min", "sharpness", "eps", "rtol"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"RTVConfig.{name} must be finite and > 0, got {v!r}")
        if int(self.n_iter) != self.n_iter or self.n_iter < 0:
            raise ValueError(f"RTVConfig.n_iter must be an integer >= 0, got {self.n_iter!r}")
        if self.solver not in _SOLVERS:
            raise ValueError(f"RTVConfig.solver must be one of {_SOLVERS}, got {self.solver!r}")


@dataclass(frozen=True)
class RefineConfig:
    """Shading-based depth refinement (Bao et al. 2022 §3.1; Or-El et al. 2015).

    Attributes
    ----------
    rtv : RTVConfig
        Structure/texture separation of eqs. (1)-(4).
    tau : float
        ``tau`` of eq. (8): squared structure difference ``|S(p) - S(q)|^2``
        at or above which ``W_s = 0`` (intensities normalised to the 99th
        percentile = 1). Not given in the paper; 0.01 (a step of 0.1).
    sigma_s : float
        ``sigma_s`` of eq. (8) (0.22). Eq. (8) as printed lacks the minus
        sign in the exponent; we use ``exp(-d^2 / (2 sigma_s^2))``.
    sigma_d : float
        ``sigma_d`` of eq. (9) in **millimetres** (7.071, i.e.
        ``2 sigma_d^2 = 100 mm^2``).
    lambda_rho : float
        ``lambda_rho`` of eq. (10) (0.1).
    lambda_beta1, lambda_beta2 : float
        Smoothness and magnitude weights of the ``beta`` energy (1, 1;
        Or-El et al. 2015).
    lambda_d1, lambda_d2 : float
        Fidelity ``||z - z0||^2`` and smoothness ``||Laplacian z||^2``
        weights of the depth energy, depth in millimetres (0.004, 0.0075),
        for a 640-wide image. The pixel Laplacian of a given surface grows
        with the squared pixel pitch, so ``lambda_d2`` is applied times
        ``(W / 640)^4``: the same curvature costs the same at any
        resolution (measured on seed 0 at 320x240: mean normal error 3.60
        unscaled, 3.25 scaled; add_light 29.83 -> 30.04 dB).
    n_outer : int
        Gauss-Newton iterations of the depth update (each one sparse solve).
    data_scale : float
        Multiplier ``w_s`` of the shading residual in the depth energy
        (1 is the energy exactly as written, depth in mm, intensity
        normalised to 1). 20, tuned on seed 0 at 320x240 with
        ``albedo_normals = "side_window"`` (0, 1, 10, 20, 30, 50: mean
        normal error on spheres and cylinders 5.21, 5.18, 5.05, 4.97,
        4.93, 4.93 degrees, over the image 2.72, 2.67, 2.61, 2.62, 2.64,
        2.68). With ``albedo_normals = "depth"`` no weight helps (the same
        weights: 5.21, 5.20, 5.18, 5.21, 5.25, 5.32), which is why it was 1.
    albedo_normals : {"side_window", "depth"}
        Normals on which ``rho`` (eq. 10) and ``beta`` are estimated before
        the depth update. ``"depth"`` (the paper's reading, the default
        before 2026-12-14): forward differences of the prefiltered depth
        ``z0`` (:func:`depth_to_normals`). Those carry its facets and
        quantisation steps, and ``rho = S / H`` absorbs the shading they
        mispredict, so the shading term saw no residual to correct and was
        neutral (0.02 degrees). ``"side_window"``: the blended side-window
        normals of ``z0`` (``normal_window``, ``normal_blend``), smooth on
        curved surfaces, so ``rho`` and ``beta`` stay free of the facet
        pattern and the depth update's shading term can act on it.
    normal_radius, normal_max_nn : float, int
        Open3D hybrid search used for the coarse normals of the SH fit and
        for the output normals (metres, count), the same for raw and refined
        depth; ``None`` takes :class:`geo_relight.geometry.NormalConfig`.
    prefilter : {"side_window", "bilateral", "gaussian", "none"}
        Denoising of the input depth before the refinement (RGBD-Fusion and
        Wu et al. 2014 start from a bilateral-filtered depth too). All work on
        the *disparity* ``1 / z`` (Kinect noise is nearly constant in
        disparity), need no guide image and copy no texture.
        ``side_window`` (default) replaces each pixel by the best of a
        centred and 8 one-sided least-squares planes of the valid disparity
        (:func:`geo_relight.geometry.side_window_planes`, half-size
        ``prefilter_window``): unbiased on planes, creases and silhouettes,
        where a centred filter flattens the slope of a surface next to a
        depth edge and rounds creases. ``bilateral`` is
        ``cv2.bilateralFilter`` of the hole-filled disparity (the default
        before 2026-12-13).
    prefilter_window : float
        Side-window half-size in pixels of a 640-wide image (scaled by
        ``W / 640``, at least 1), halved where the best plane misfits beyond
        the Kinect noise. 32, tuned on seed 0 at 320x240 (mean normal error
        16, 24, 32, 40: 4.20, 3.68, 3.60, 3.82 degrees).
    prefilter_sigma : float
        Spatial standard deviation of the ``bilateral`` / ``gaussian``
        prefilter in pixels *of a 640-wide image* (scaled by ``W / 640``:
        sensor noise is correlated over a fixed fraction of the sensor);
        0 disables.
    prefilter_sigma_disp : float
        Range standard deviation of the bilateral prefilter, 1/m of disparity.
    output_normals : {"side_window", "pca"}
        Estimator of the output normals on the refined depth: side-window
        planes (:func:`geo_relight.geometry.side_window_normals`, half-size
        ``normal_window``; keeps creases sharp) or Open3D's PCA with the
        ``normal_radius`` / ``normal_max_nn`` search (the estimator of the raw
        normals, which the refined depth inherited before 2026-12-13).
    normal_window : float
        Side-window half-size of the output normals in pixels of a 640-wide
        image (scaled by ``W / 640``, at least 1). 12, tuned with the blend
        on ``make_room_scene`` seed 0 at 320x240 (``normal_blend`` 0.5,
        the other defaults; mean normal error 10, 12, 16, 20: 2.72, 2.62,
        2.70, 3.04 degrees; on spheres and cylinders 5.27, 4.97, 5.48,
        7.16). With the hard argmin it was 16 (12, 16, 24: 3.78, 3.60,
        3.94).
    normal_blend : float or None
        ``p`` of :func:`geo_relight.geometry.side_window_normals`: the
        output normal is the mean of the 9 window normals weighted by
        ``residual^-p``; ``None`` takes the winning window alone (the
        default before 2026-12-14, which tiles curved surfaces with flat
        facets). 0.5, tuned on seed 0 at 320x240 with the other defaults
        (0.5, 0.75, 1, argmin: mean normal error 2.62, 2.50, 2.51, 3.10
        degrees; on spheres and cylinders 4.97, 5.61, 6.15, 10.85; their
        normal-gradient energy / the truth's 0.86, 0.99, 1.19, 9.4).
        Details in ``docs/notes/normals_facets.md``.
    data_confidence : float
        Scale ``c`` (in ``log S``) of a per-pixel confidence on the depth update's shading term; 0
        (default) leaves the term as written. With ``c > 0`` the term's weight ``w_s`` at pixel ``p`` is
        multiplied by ``k(p) = cover(p) c^2 / (c^2 + e(p))``: ``e`` the window-weighted mean squared
        residual of the local fit ``log S = a0 + a1 . N`` of :func:`shading_normals` on the side-window
        normals of ``z0`` (inside ``p``'s depth-continuous surface, off albedo / shadow edges), ``cover``
        the fraction of the window that fit could use. ``k`` is near 1 on one untextured, smoothly lit
        surface and fades where albedo texture leaks into ``S`` (an all-edge window gets 0). It lets the
        term take a heavier weight: the option that was measured is ``c = 0.05`` with ``data_scale =
        80`` (tuned on seed 0; ``docs/notes/normals_facets.md``). Not the default: at 640x480 its margin
        on the curved surfaces over no shading term stays negative on seeds 2, 4 and 5, where the loss is
        at the rims of untextured spheres and cylinders, which no texture confidence sees.
    data_confidence_sigma : float
        Standard deviation of that fit's Gaussian window, pixels of a 640-wide image (12).
    data_lighting : {"global", "local"}
        Lighting that the depth update's shading term linearises. ``"global"`` (default): the SH-1 of
        eq. (6) fitted once to the image. ``"local"``: per pixel the light vector ``a1`` of the fit
        ``log S = a0 + a1 . N`` inside the pixel's depth-continuous surface (the fit of
        :func:`shading_normals`, window ``data_lighting_sigma``, ridge ``data_lighting_ridge`` toward the
        global model's direction), anchored at the global model's prediction ``rho H(N0) + beta``
        (:func:`_local_lighting`), so that the gradient of the shading with respect to the normal has the
        light direction that holds for that object. Not the default: on ``make_room_scene`` it lowers the
        image-wide error but makes the curved-surface margin over no shading term more negative (the rims
        of spheres and cylinders get worse while their interiors gain; figures in
        ``docs/notes/normals_facets.md``).
    data_lighting_sigma : float
        Standard deviation of that fit's Gaussian window, pixels of a 640-wide image (48; 12 and 24 were
        worse over the image and on the curved surfaces).
    data_lighting_ridge : float
        Weight of the ridge of that fit toward ``h1 / H(N0)``, the global SH-1's log-gradient, relative
        to the window's weight (0.01): it holds ``a1`` to the global direction where the normals do not
        vary in the window (planes); 1 or more gives the global model back.
    normal_shading : float
        Weight ``w`` of the local-ratio shading correction of the output
        normals (:func:`shading_normals`); 0 (default) leaves them as the
        side-window planes give them. It acts on the output normals, where
        the shading term of the depth update does not reach (its gain on the
        per-pixel normals of the depth is averaged away by the windowed
        planes, ``docs/notes/normals_facets.md``). 30 was the best on seed 0
        (mean normal error on spheres and cylinders at 640x480 5.19 -> 4.81
        degrees, over the image 2.881 -> 2.880); it is not the default
        because on the evaluation seeds 1-3 its margin on the curved
        surfaces over the refinement without any shading term was negative
        on seed 2 (-0.08 degrees; +0.38 and +0.53 on seeds 1 and 3), and over
        the image it was not better than without it (mean 3.232 vs 3.230).
    normal_shading_sigma : float
        Standard deviation of the Gaussian window of :func:`shading_normals`'
        local fit, pixels of a 640-wide image (scaled by ``W / 640``; 12).
    normal_shading_r2 : float
        A pixel is corrected only where that local fit explains at least this
        fraction of the variance of ``log S`` in its window (0.8), i.e. where
        shading and not albedo or shadows drives the structure image.
    local_fit_grid : int or None
        Grid of the local shading fits of ``data_confidence`` and ``normal_shading``
        (:func:`_local_shading_fit`): their window's moments and per-pixel solves are computed on a
        grid this many times coarser and interpolated back (``coarse_solve``). ``None`` (default):
        ``max(1, int(sigma // 6))``: 2 for the 12 px windows at 640 wide, 1 (the full fit) below 640
        wide; 1: the full-resolution fit (the only one before 2026-12-22, about 3.7 times the cost at
        640x480; on ``make_room_scene`` seeds 0-6 at 640x480 the normal errors of the two agree to
        0.003 degrees, ``docs/notes/normals_facets.md``). Without those options it changes nothing.
    edge_jump : float
        Relative depth jump ``|z_p - z_q| / min(z_p, z_q)`` above which the
        4-neighbours p, q are taken as separated by a depth edge: the
        Laplacian prior and the shading term do not couple them.
    min_view_cos : float
        The shading term is dropped where the current normal makes an angle
        with the viewing ray whose cosine is below this (depth edges,
        grazing surfaces where the linearisation breaks down).
    rtol : float
        Relative residual of the CG solves of beta and depth.
    rho_rtol : float
        Relative residual of the CG solve of rho (eq. 10), 1e-2: on real
        frames its Jacobi-CG is far stiffer than on the synthetic rooms (its
        cost follows the content, not the pixel count), and the refined
        normals hardly depend on the last digits of rho (measurements in
        docs/notes/speed.md).
    rho_two_grid_after : int
        Jacobi-CG iterations of the rho solve after which, not yet at
        ``rho_rtol``, it goes on preconditioned by a two-grid cycle
        (:func:`_rho_two_grid`): the rooms need 3-12 iterations, most real
        frames and Sintel 10-90, and a few (7-Scenes' kitchen: 259) far more;
        the two-grid cycle bounds those. Its set-up costs as much as ~100
        Jacobi-CG iterations on a textured frame (many small aggregates), so
        it comes only after this many. 0: the two-grid cycle from the start.
    noise_adaptive : bool
        Weight the fidelity term per pixel by ``(sigma(1 m) / sigma(z0))^2``
        with the Kinect axial noise ``sigma(z) = 1.2 mm + 1.9 mm (z - 0.4)^2``
        (Nguyen et al. 2012): the maximum-likelihood reading of
        ``lambda_d1 ||z - z0||^2`` when noise grows with depth. ``lambda_d1``
        keeps its paper value at 1 m.
    noise_floor : float
        Lower bound of that weight (0.03, i.e. noise counted at most ~6x
        the 1 m level), which keeps the depth system well conditioned.
    depth_maxiter : int
        CG iteration cap per depth solve.
    depth_solver : {"auto", "jacobi", "multigrid"}
        Preconditioner of the depth solves. ``jacobi``: the diagonal (the
        only one before 2026-12-15). ``multigrid``: a geometric V-cycle
        (:func:`geo_relight.solvers.grid_multigrid`) built on the first
        Gauss-Newton step's matrix and reused for the next. The smoothness
        weight grows as ``(W / 640)^4`` and the system's condition number
        with it, so Jacobi-CG needs ~4x the iterations per doubling of the
        grid (seed 1: 19 / 98 / 400+ at 320 / 640 / 1280 wide); the V-cycle
        keeps them bounded but costs a set-up that only pays at large grids.
        ``auto`` (default): multigrid above ``640 * 480 * 1.5`` pixels,
        else Jacobi (so 640x480 results are exactly those of before).
    """

    rtv: RTVConfig = field(default_factory=RTVConfig)
    tau: float = 0.01
    sigma_s: float = 0.22
    sigma_d: float = 7.071
    lambda_rho: float = 0.1
    lambda_beta1: float = 1.0
    lambda_beta2: float = 1.0
    lambda_d1: float = 0.004
    lambda_d2: float = 0.0075
    n_outer: int = 2
    data_scale: float = 20.0
    albedo_normals: str = "side_window"
    normal_radius: float | None = None
    normal_max_nn: int | None = None
    prefilter: str = "side_window"
    prefilter_window: float = 32.0
    prefilter_sigma: float = 7.0
    prefilter_sigma_disp: float = 0.02
    output_normals: str = "side_window"
    normal_window: float = 12.0
    normal_blend: float | None = 0.5
    data_confidence: float = 0.0
    data_confidence_sigma: float = 12.0
    data_lighting: str = "global"
    data_lighting_sigma: float = 48.0
    data_lighting_ridge: float = 0.01
    normal_shading: float = 0.0
    normal_shading_sigma: float = 12.0
    normal_shading_r2: float = 0.8
    local_fit_grid: int | None = None
    edge_jump: float = 0.03
    min_view_cos: float = 0.1
    rtol: float = 1e-3
    rho_rtol: float = 1e-2
    rho_two_grid_after: int = 150
    noise_adaptive: bool = True
    noise_floor: float = 0.03
    depth_maxiter: int = 400
    depth_solver: str = "auto"

    def __post_init__(self):
        if not isinstance(self.rtv, RTVConfig):
            raise TypeError(f"RefineConfig.rtv must be an RTVConfig, got {type(self.rtv).__name__}")
        for name in ("tau", "sigma_s", "sigma_d", "rtol", "rho_rtol"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"RefineConfig.{name} must be finite and > 0, got {v!r}")
        for name in ("lambda_rho", "lambda_beta1", "lambda_beta2", "lambda_d1", "lambda_d2", "data_scale",
                     "prefilter_sigma", "min_view_cos", "prefilter_sigma_disp", "edge_jump", "normal_shading",
                     "data_confidence", "data_lighting_ridge"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"RefineConfig.{name} must be finite and >= 0, got {v!r}")
        if self.lambda_d1 == 0 and self.lambda_d2 == 0:
            raise ValueError("RefineConfig.lambda_d1 and lambda_d2 cannot both be 0 (the depth system is singular)")
        if self.prefilter not in ("side_window", "bilateral", "gaussian", "none"):
            raise ValueError(f"RefineConfig.prefilter must be 'side_window', 'bilateral', 'gaussian' or 'none', "
                             f"got {self.prefilter!r}")
        if self.albedo_normals not in ("side_window", "depth"):
            raise ValueError(f"RefineConfig.albedo_normals must be 'side_window' or 'depth', "
                             f"got {self.albedo_normals!r}")
        if self.data_lighting not in ("global", "local"):
            raise ValueError(f"RefineConfig.data_lighting must be 'global' or 'local', got {self.data_lighting!r}")
        if self.output_normals not in ("side_window", "pca"):
            raise ValueError(f"RefineConfig.output_normals must be 'side_window' or 'pca', got {self.output_normals!r}")
        if self.local_fit_grid is not None and (isinstance(self.local_fit_grid, bool)
                                                 or not isinstance(self.local_fit_grid, (int, np.integer))
                                                 or self.local_fit_grid < 1):
            raise ValueError(f"RefineConfig.local_fit_grid must be None or an int >= 1, got {self.local_fit_grid!r}")
        if not 0 <= self.normal_shading_r2 <= 1:
            raise ValueError(f"RefineConfig.normal_shading_r2 must be in [0, 1], got {self.normal_shading_r2!r}")
        for name in ("prefilter_window", "normal_window", "normal_shading_sigma", "data_confidence_sigma",
                     "data_lighting_sigma"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"RefineConfig.{name} must be finite and > 0 pixels, got {v!r}")
        if self.normal_blend is not None:
            from .geometry import MAX_BLEND

            if not (np.isfinite(self.normal_blend) and 0 < self.normal_blend <= MAX_BLEND):
                raise ValueError(f"RefineConfig.normal_blend must be None or a power in (0, {MAX_BLEND:g}], "
                                 f"got {self.normal_blend!r}")
        if int(self.rho_two_grid_after) != self.rho_two_grid_after or self.rho_two_grid_after < 0:
            raise ValueError(
                f"RefineConfig.rho_two_grid_after must be an integer >= 0, got {self.rho_two_grid_after!r}")
        if int(self.n_outer) != self.n_outer or self.n_outer < 0:
            raise ValueError(f"RefineConfig.n_outer must be an integer >= 0, got {self.n_outer!r}")
        if not 0 < self.noise_floor <= 1:
            raise ValueError(f"RefineConfig.noise_floor must be in (0, 1], got {self.noise_floor!r}")
        if self.depth_solver not in ("auto", "jacobi", "multigrid"):
            raise ValueError(f"RefineConfig.depth_solver must be 'auto', 'jacobi' or 'multigrid', "
                             f"got {self.depth_solver!r}")
        if int(self.depth_maxiter) != self.depth_maxiter or self.depth_maxiter < 1:
            raise ValueError(f"RefineConfig.depth_maxiter must be an integer >= 1, got {self.depth_maxiter!r}")


class RefineResult(NamedTuple):
    """Output of :func:`refine_depth`.

    Attributes
    ----------
    depth : (H, W) float32
        Refined depth, metres; 0 where the input mask is False.
    structure : (H, W) float32
        RTV structure image of the normalised luma (eq. 4).
    rho : (H, W) float32
        Albedo-like factor of eq. (5), solved from eq. (10).
    beta : (H, W) float32
        Additive residual (highlights, shadows) of eq. (5).
    sh1 : (4,) float64
        First-order SH coefficients of ``H`` (eq. 6) in the project's SH
        basis and index order ``[Y00, Y1-1 (y), Y10 (z), Y11 (x)]``, so that
        ``H = geo_relight.sh.eval_sh(sh1, normals)``; ``sh1[0]`` is ``h0``
        times ``1 / Y00`` and ``sh1[1:]`` is ``h1`` (in y, z, x order)
        divided by ``Y1 = sqrt(3 / 4 pi)``.
    normals : (H, W, 3) float32
        Normals of the refined depth by ``RefineConfig.output_normals``
        (camera facing, zero where invalid).
    normals_raw : (H, W, 3) float32
        Open3D normals of the input depth.
    intensity_scale : float
        The luma was divided by this (its 99th percentile) before RTV.
    timings : dict
        Seconds per step (``rtv``, ``sh``, ``rho``, ``beta``, ``depth``,
        ``normals``, ``total``).
    """

    depth: np.ndarray
    structure: np.ndarray
    rho: np.ndarray
    beta: np.ndarray
    sh1: np.ndarray
    normals: np.ndarray
    normals_raw: np.ndarray
    intensity_scale: float
    timings: dict


# --- sparse helpers --------------------------------------------------------------------------------


def _diff_ops(h: int, w: int) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Forward differences ``Cx``, ``Cy`` on a row-major (H, W) grid, zero rows at the far border."""
    n = h * w
    ex = np.ones(n)
    ex[w - 1 :: w] = 0.0  # last column: no right neighbour
    ey = np.ones(n)
    ey[n - w :] = 0.0
    cx = sp.diags([-ex, ex[:-1]], [0, 1], shape=(n, n), format="csr")
    cy = sp.diags([-ey, ey[: n - w]], [0, w], shape=(n, n), format="csr")
    return cx, cy


def _weighted_laplacian(wx: np.ndarray, wy: np.ndarray) -> sp.csr_matrix:
    """``Cx^T diag(wx) Cx + Cy^T diag(wy) Cy`` as a 5-point matrix (wx, wy: (H, W), zero at far borders)."""
    h, w = wx.shape
    ex = wx.ravel().astype(np.float64)
    ey = wy.ravel().astype(np.float64)
    d = ex + ey
    d[1:] += ex[:-1]
    d[w:] += ey[:-w]
    return sp.diags([d, -ex[:-1], -ex[:-1], -ey[:-w], -ey[:-w]], [0, 1, -1, w, -w], format="csr")


def _cg(a, b: np.ndarray, x0: np.ndarray, rtol: float, maxiter: int, diag: np.ndarray | None = None,
        dtype=np.float64, m=None, what: str = "solve", converged: bool = False):
    """CG warm-started at ``x0``, Jacobi-preconditioned unless ``m`` is given; ``dtype=float32`` halves the traffic.

    Returns ``x``, or ``(x, reached rtol)`` with ``converged=True``.
    """
    if m is None:
        if diag is None:
            diag = a.diagonal()
        m = sp.diags((1.0 / np.maximum(diag, 1e-12)).astype(dtype)).tocsr()
    if sp.issparse(a):
        a = _threaded(a.astype(dtype))
    count = [0]

    def _count(_xk):
        count[0] += 1

    x, info = spla.cg(a, b.astype(dtype), x0=np.asarray(x0, dtype), rtol=rtol, maxiter=maxiter, M=m, callback=_count)
    log.debug("%s: %d CG iterations (n=%d)", what, count[0], b.size)
    if info > 0:
        log.debug("CG stopped at maxiter=%d before rtol=%g", maxiter, rtol)
    return (x, info == 0) if converged else x


def _threaded(a: sp.csr_matrix):
    """``a`` as a LinearOperator whose product runs on row blocks in the thread pool (bit-identical to ``a @ x``)."""
    from .solvers import RowSplitMatrix, n_threads

    parts = n_threads()
    if parts == 1:
        return a
    rs = RowSplitMatrix(sp.csr_matrix(a), parts)
    return spla.LinearOperator(a.shape, matvec=rs.__matmul__, dtype=a.dtype)


# --- RTV (Xu et al. 2012) --------------------------------------------------------------------------


def _gauss(img: np.ndarray, sigma: float) -> np.ndarray:
    import cv2

    k = int(round(5 * sigma)) | 1  # tsmooth.m: ksize = bitor(round(5*sigma), 1)
    return cv2.GaussianBlur(img, (k, k), sigma, borderType=cv2.BORDER_REFLECT)


def _fdiff(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    fx = np.zeros_like(img)
    fy = np.zeros_like(img)
    fx[:, :-1] = img[:, 1:] - img[:, :-1]
    fy[:-1] = img[1:] - img[:-1]
    return fx, fy


def _texture_weights(s: np.ndarray, sigma: float, cfg: RTVConfig) -> tuple[np.ndarray, np.ndarray]:
    """``Ux Wx`` and ``Uy Wy`` of ``tsmooth.m`` (computeTextureWeights)."""
    fx, fy = _fdiff(s)
    wto = 1.0 / np.maximum(np.hypot(fx, fy), cfg.sharpness)  # W: 1 / max(|grad S|, eps_s)
    gx, gy = _fdiff(_gauss(s, sigma))  # G_sigma * dS = d(G_sigma * S)
    wx = wto / np.maximum(np.abs(gx), cfg.eps)  # U: 1 / max(|G * dS|, eps)
    wy = wto / np.maximum(np.abs(gy), cfg.eps)
    wx[:, -1] = 0.0
    wy[-1, :] = 0.0
    return wx, wy


def _check_image(image, name="image") -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"{name} must be a 2-D (H, W) grayscale array, got shape {img.shape}; "
                         "convert color with geo_relight.refine.luminance")
    if min(img.shape) < 2:
        raise ValueError(f"{name} must be at least 2x2 pixels, got {img.shape}")
    if not np.issubdtype(img.dtype, np.number) or np.iscomplexobj(img):
        raise TypeError(f"{name} must be a real numeric array, got dtype {img.dtype}")
    img = img.astype(np.float64)
    if not np.all(np.isfinite(img)):
        raise ValueError(f"{name} must be finite everywhere (got NaN/inf); fill or mask them first")
    return img


def rtv_energy(structure: np.ndarray, image: np.ndarray, config: RTVConfig = RTVConfig(), *,
               sigma: float | None = None) -> float:
    """RTV objective of eq. (4): ``sum_p (S - I)^2 + lambda_s sum_p sum_d nu_d / (varsigma_d + eps)``.

    Parameters
    ----------
    structure : (H, W) float
        Candidate structure image ``S``.
    image : (H, W) float
        Input grayscale image ``I``.
    config : RTVConfig
        ``lam`` is ``lambda_s``, ``eps`` is ``epsilon``.
    sigma : float, optional
        Gaussian window scale of ``g(p, q)`` (pixels); default ``config.sigma_min``
        (the window of the last iterations).

    Returns
    -------
    energy : float
        Summed over pixels (not averaged).

    Notes
    -----
    ``nu_d(p) = sum_q g(p, q) |d_d S(q)|`` (eq. 2) and ``varsigma_d(p) =
    |sum_q g(p, q) d_d S(q)|`` (eq. 3), with forward differences and a
    normalised Gaussian window (Xu et al. 2012, eq. 5).
    """
    s = _check_image(structure, "structure")
    i = _check_image(image)
    if s.shape != i.shape:
        raise ValueError(f"structure {s.shape} and image {i.shape} shapes differ")
    sig = config.sigma_min if sigma is None else float(sigma)
    if not sig > 0:
        raise ValueError(f"sigma must be > 0 pixels, got {sigma}")
    fx, fy = _fdiff(s)
    rtv = 0.0
    for f in (fx, fy):
        nu = _gauss(np.abs(f), sig)
        vs = np.abs(_gauss(f, sig))
        rtv += float(np.sum(nu / (vs + config.eps)))
    return float(np.sum((s - i) ** 2) + config.lam * rtv)


def rtv_smooth(image: np.ndarray, config: RTVConfig = RTVConfig(), *,
               callback: Callable[[int, np.ndarray], None] | None = None) -> np.ndarray:
    """Structure image by relative total variation (Xu et al. 2012; Bao et al. 2022 eqs. 1-4).

    Parameters
    ----------
    image : (H, W) float
        Grayscale image ``I``, roughly in [0, 1] (the thresholds ``eps_s`` and
        ``eps`` are absolute intensities).
    config : RTVConfig
    callback : callable, optional
        Called as ``callback(k, S)`` with ``k = 0`` for the input and after
        each iteration ``k = 1..n_iter`` (e.g. to record :func:`rtv_energy`).

    Returns
    -------
    structure : (H, W) float32
        ``S``, texture removed, structure edges kept.

    Notes
    -----
    Eq. (4), ``argmin_S sum_p (S_p - I_p)^2 + lambda_s RTV(p)`` with eq. (1)
    ``RTV = sum_d nu_d / (varsigma_d + eps)``, is solved as in ``tsmooth.m``:
    each iteration freezes the weights

    ``u_d = 1 / max(|d_d (G_sigma * S)|, eps)``, ``w = 1 / max(|grad S|, eps_s)``

    and solves one sparse symmetric positive-definite 5-point system

    ``(1 + (lambda_s / 2) (Cx^T Ux Wx Cx + Cy^T Uy Wy Cy)) S = I``

    with ``Cx``, ``Cy`` forward differences, then halves ``sigma`` (floor
    ``sigma_min``). The factor 1/2 is ``tsmooth.m``'s and makes the step an
    iteratively reweighted least-squares step of (4) (quadratic majoriser of
    ``|x|``). Solver, chosen by measurement on a 640x480 photo (all four
    iterations, 2 cores, float64): direct LU (``spsolve``) 14.3 s;
    Jacobi-preconditioned CG warm-started at the previous iterate, rtol 1e-3,
    2.8 s (92-124 iterations per solve, mean difference to LU 7e-5);
    pyamg smoothed aggregation 11.1 s and Ruge-Stuben 6.0 s (setup
    dominates, the matrix changes every iteration); CG with ``spilu``
    did not converge in 500 iterations. Solving the CG in float32 (the
    matrix is assembled in float64) cut one solve from 6.6 s to 2.3 s on
    the loaded machine, so that is the default. The Gaussian uses reflected
    borders (``tsmooth.m`` pads with zeros, which fakes an edge along the
    image border).

    References
    ----------
    Xu, L., Yan, Q., Xia, Y., Jia, J., 2012. Structure extraction from
    texture via relative total variation. ACM TOG 31(6).
    """
    if not isinstance(config, RTVConfig):
        raise TypeError(f"config must be an RTVConfig, got {type(config).__name__}")
    img = _check_image(image)
    h, w = img.shape
    b = img.ravel()
    s = img.copy()
    sigma = config.sigma
    lam = config.lam / 2.0
    if callback is not None:
        callback(0, s.astype(np.float32))
    for k in range(int(config.n_iter)):
        wx, wy = _texture_weights(s, sigma, config)
        a = _weighted_laplacian(wx, wy) * lam
        a = a + sp.identity(h * w, format="csr")
        if config.solver == "amg":
            import pyamg

            ml = pyamg.smoothed_aggregation_solver(a, max_coarse=1000)
            x = ml.solve(b, x0=s.ravel(), tol=config.rtol, accel="cg", maxiter=200)
        else:
            # float32 CG: assembled in float64, solved in float32 (2-3x faster, same answer to 1e-3)
            x = _cg(a, b, s.ravel(), config.rtol, maxiter=2000, dtype=np.float32).astype(np.float64)
        s = x.reshape(h, w)
        sigma = max(sigma / 2.0, config.sigma_min)
        if callback is not None:
            callback(k + 1, s.astype(np.float32))
    return s.astype(np.float32)


# --- shading model (eqs. 5-10) ---------------------------------------------------------------------


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Linear luma ``0.2126 R + 0.7152 G + 0.0722 B`` of (H, W, 3) linear RGB, float64."""
    r = np.asarray(rgb)
    if r.ndim != 3 or r.shape[2] != 3:
        raise ValueError(f"rgb must be (H, W, 3), got shape {r.shape}")
    return r.astype(np.float64) @ LUMA


def shading_sh1(sh1: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """``H(N) = h1 . N + h0`` (eq. 6) of first-order SH coefficients, (H, W) float64.

    ``sh1`` is in the project SH basis ``[Y00, Y1-1, Y10, Y11]`` (see
    :class:`RefineResult`); zero normals give ``H = sh1[0] Y00``.
    """
    c = np.asarray(sh1, dtype=np.float64)
    if c.shape != (4,):
        raise ValueError(f"sh1 must have shape (4,), got {c.shape}")
    n = np.asarray(normals, dtype=np.float64)
    h0, h1 = _sh1_affine(c)
    return h0 + n @ h1


def _sh1_affine(c: np.ndarray) -> tuple[float, np.ndarray]:
    """(h0, h1 as an (x, y, z) vector) of SH-1 coefficients in basis order [Y00, Y1-1(y), Y10(z), Y11(x)]."""
    return float(c[0] * _C0), _C1 * np.array([c[3], c[1], c[2]])


def fit_sh1(structure: np.ndarray, normals: np.ndarray, mask: np.ndarray | None = None, *,
            robust: bool = True) -> np.ndarray:
    """Least-squares first-order SH lighting with ``rho = 1``, ``beta = 0`` (eq. 6; Wu et al. 2014).

    Parameters
    ----------
    structure : (H, W) float
        Structure image ``S``.
    normals : (H, W, 3) float
        Unit normals (camera frame; zero where invalid), usually of the coarse depth.
    mask : (H, W) bool, optional
    robust : bool
        Huber-reweighted (see :func:`geo_relight.sh.fit_sh`), so shadows and
        bad normals at depth edges do not drag the fit.

    Returns
    -------
    sh1 : (4,) float64
        Coefficients in the project SH basis order ``[Y00, Y1-1, Y10, Y11]``:
        ``argmin_c sum_p (S(p) - sum_i c_i Y_i(N(p)))^2``.
    """
    s = _check_image(structure, "structure")
    return sh.fit_sh(s, normals, mask, order=1, robust=robust)


def depth_to_normals(depth: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Perspective normals from forward depth differences (Or-El et al. 2015).

    Parameters
    ----------
    depth : (H, W) float
        Depth along z (any unit; normals are scale free), complete (no holes).
    intrinsics : Intrinsics

    Returns
    -------
    normals : (H, W, 3) float64
        Unit, camera facing.

    Notes
    -----
    With ``P(u, v) = z (u - cx) / fx, z (v - cy) / fy, z)``, the cross product
    ``P_u x P_v`` scaled by ``fx fy / z`` is the un-normalised normal

    ``n~ = (fx z_u, fy z_v, -(z + (u - cx) z_u + (v - cy) z_v))``

    (sign chosen to face the camera), linear in ``z``: that is what makes the
    depth update one sparse solve once ``|n~|`` is frozen.
    """
    z = np.asarray(depth, dtype=np.float64)
    zu, zv = _fdiff(z)
    return _normalise(_unnormalised_normal(z, zu, zv, intrinsics))[0]


def _unnormalised_normal(z, zu, zv, intr: Intrinsics) -> np.ndarray:
    h, w = z.shape
    uc = np.arange(w, dtype=np.float64)[None, :] - intr.cx
    vc = np.arange(h, dtype=np.float64)[:, None] - intr.cy
    return np.stack([intr.fx * zu, intr.fy * zv, -(z + uc * zu + vc * zv)], -1)


def _normalise(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    norm = np.linalg.norm(n, axis=-1)
    return n / np.maximum(norm, 1e-12)[..., None], norm


def _neighbour_offsets():
    return [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]


def _pair_weights(structure, depth_mm, valid, cfg: RefineConfig) -> list[tuple[int, int, np.ndarray]]:
    """``W_s W_d`` (eqs. 8-9) towards each of the 8 neighbours; zero across the image border or invalid pixels."""
    h, w = structure.shape
    sp_ = np.pad(structure, 1, mode="edge")
    dp = np.pad(depth_mm, 1, mode="edge")
    vp = np.pad(valid, 1, mode="constant", constant_values=False)
    out = []
    for dy, dx in _neighbour_offsets():
        sq = sp_[1 + dy : h + 1 + dy, 1 + dx : w + 1 + dx]
        dq = dp[1 + dy : h + 1 + dy, 1 + dx : w + 1 + dx]
        vq = vp[1 + dy : h + 1 + dy, 1 + dx : w + 1 + dx]
        ds2 = (structure - sq) ** 2
        ws = np.where(ds2 >= cfg.tau, 0.0, np.exp(-ds2 / (2.0 * cfg.sigma_s**2)))  # eq. 8, minus sign restored
        wd = np.exp(-((depth_mm - dq) ** 2) / (2.0 * cfg.sigma_d**2))  # eq. 9
        out.append((dy, dx, ws * wd * (valid & vq)))
    return out


def _graph_operator(weights, h, w) -> sp.csr_matrix:
    """``(R rho)(p) = sum_q w_pq (rho_p - rho_q)`` (eq. 7) as a sparse (N, N) matrix."""
    n = h * w
    idx = np.arange(n).reshape(h, w)
    rows, cols, vals = [], [], []
    diag = np.zeros((h, w))
    for dy, dx, wpq in weights:
        diag += wpq
        y0, y1 = max(0, -dy), h - max(0, dy)  # p rows whose neighbour q = p + (dy, dx) is inside
        x0, x1 = max(0, -dx), w - max(0, dx)
        ys, xs = slice(y0, y1), slice(x0, x1)
        yq, xq = slice(y0 + dy, y1 + dy), slice(x0 + dx, x1 + dx)
        rows.append(idx[ys, xs].ravel())
        cols.append(idx[yq, xq].ravel())
        vals.append(-wpq[ys, xs].ravel())
    rows.append(np.arange(n))
    cols.append(np.arange(n))
    vals.append(diag.ravel())
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))


def estimate_albedo(structure: np.ndarray, shading: np.ndarray, depth_mm: np.ndarray, valid: np.ndarray,
                    config: RefineConfig = RefineConfig(), *, x0: np.ndarray | None = None) -> np.ndarray:
    """``rho`` of eq. (10): ``argmin sum_p (rho H - S)^2 + lambda_rho |R(p)|^2``.

    Parameters
    ----------
    structure : (H, W) float
        ``S``.
    shading : (H, W) float
        ``H(N)`` of eq. (6) at the current normals.
    depth_mm : (H, W) float
        Depth in millimetres (for ``W_d``, eq. 9).
    valid : (H, W) bool
        Pixels with a data term; ``W_s W_d`` is zero towards invalid pixels.
    config : RefineConfig
        ``tau``, ``sigma_s``, ``sigma_d``, ``lambda_rho``, ``rho_rtol``.

    Returns
    -------
    rho : (H, W) float64

    Notes
    -----
    ``R(p) = sum_{q in 3x3(p)} W_s(p, q) W_d(p, q) (rho_p - rho_q)`` (eq. 7),
    ``W_s = exp(-|S_p - S_q|^2 / (2 sigma_s^2))`` if ``|S_p - S_q|^2 < tau``
    else 0 (eq. 8, with the minus sign the printed equation lacks),
    ``W_d = exp(-|D_p - D_q|^2 / (2 sigma_d^2))`` (eq. 9, D in mm). The
    normal equations ``(diag(H^2) + lambda_rho R^T R) rho = H S`` are solved
    by Jacobi-CG with ``R^T R`` applied as two sparse products (never formed);
    if that has not reached ``rho_rtol`` after ``rho_two_grid_after``
    iterations, CG goes on from there with the assembled matrix and the
    two-grid preconditioner of :func:`_rho_two_grid`. Outside ``valid`` the
    data term is replaced by a weak pull to 1.
    """
    s = np.asarray(structure, dtype=np.float64)
    hh = np.asarray(shading, dtype=np.float64)
    h, w = s.shape
    v = np.asarray(valid, dtype=bool)
    weights = _pair_weights(s, np.asarray(depth_mm, np.float64), v, config)
    r = _graph_operator(weights, h, w)
    rt = r.T.tocsr()
    dw = np.where(v, hh**2, 1e-3).ravel()
    b = np.where(v, hh * s, 1e-3).ravel()
    lam = config.lambda_rho
    r_op, rt_op = _threaded(r), _threaded(rt)
    op = spla.LinearOperator((h * w, h * w), matvec=lambda x: dw * x + lam * (rt_op @ (r_op @ x)), dtype=np.float64)
    diag = dw + lam * np.asarray(r.multiply(r).sum(axis=0)).ravel()
    if x0 is None:
        x0 = np.where(v, s / np.where(np.abs(hh) > 1e-6, hh, 1.0), 1.0)
    x0 = np.asarray(x0, np.float64).ravel()
    first = min(int(config.rho_two_grid_after), _RHO_MAXITER)
    x, done = x0, False
    if first > 0:
        x, done = _cg(op, b, x0, config.rho_rtol, maxiter=first, diag=diag, what="rho", converged=True)
    if not done and first < _RHO_MAXITER:
        a, m = _rho_two_grid(r, rt, dw, lam, _pair_weights_grid(weights), (h, w))
        x = _cg(a, b, x, config.rho_rtol, maxiter=_RHO_MAXITER - first, m=m, what="rho (two-grid)")
    return x.reshape(h, w)


_RHO_MAXITER = 500


def _pair_weights_grid(weights) -> tuple[np.ndarray, np.ndarray]:
    """The 4-neighbour ``W_s W_d`` of :func:`_pair_weights`: to the right (H, W - 1) and below (H - 1, W)."""
    by = {(dy, dx): wpq for dy, dx, wpq in weights}
    return by[(0, 1)][:, :-1], by[(1, 0)][:-1, :]


def _rho_two_grid(r, rt, dw, lam, couplings, shape, *, factor: int = 3, strength: float = 0.1, damping: float = 0.6):
    """The assembled rho matrix ``A = diag(dw) + lam R^T R`` and a two-grid preconditioner of it.

    Coarse space: piecewise-constant aggregates, the ``factor x factor`` pixel
    blocks split into the connected components of their strong couplings
    (``W_s W_d > strength`` between 4-neighbours), so that no aggregate
    straddles a structure or depth edge (the aggregates of
    :func:`geo_relight.baselines.lime_two_grid_solve`); Galerkin ``Q^T A Q``
    factorised by SuperLU; damped Jacobi before and after (symmetric, an SPD
    preconditioner). It cuts the iterations 3-9x on the real frames' rho
    systems, but each costs 3-4 Jacobi-CG iterations and its set-up more, so
    it pays only on the stiff ones (docs/notes/speed.md). Written by hand:
    the split aggregates are LIME's (no library builds them), and pyamg's
    hierarchies did not pay on these grid systems (ibid.).
    """
    import scipy.sparse.linalg as spla_

    from .solvers import aggregation_matrix, split_blocks

    h, w = shape
    n = h * w
    a = (sp.diags(dw) + lam * (rt @ r)).tocsr()
    cx, cy = couplings
    nc, lab = split_blocks(cx > strength, cy > strength, factor)
    q = aggregation_matrix(lab, nc)
    qt = q.T.tocsr()
    lu = spla_.splu((qt @ a @ q).tocsc(), permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
    dinv = damping / a.diagonal()

    def cycle(res):
        x = dinv * res
        x += lu.solve(qt @ (res - a @ x))[lab]
        x += dinv * (res - a @ x)
        return x

    log.debug("rho two-grid: %d aggregates of %d pixels", nc, n)
    return a, spla_.LinearOperator((n, n), matvec=cycle, dtype=np.float64)


def estimate_beta(residual: np.ndarray, valid: np.ndarray, config: RefineConfig = RefineConfig()) -> np.ndarray:
    """``beta`` of eq. (5) by RGBD-Fusion's energy (Or-El et al. 2015).

    ``argmin_beta ||beta - (S - rho H)||^2 + lambda_beta1 ||grad beta||^2 + lambda_beta2 ||beta||^2``

    Parameters
    ----------
    residual : (H, W) float
        ``S - rho H``.
    valid : (H, W) bool
        Pixels with a data term (elsewhere beta is only smoothed / shrunk).

    Returns
    -------
    beta : (H, W) float64

    Notes
    -----
    A screened Poisson system ``(diag(v) + lambda_beta2 + lambda_beta1 L) beta
    = v r`` with ``L`` the 5-point Laplacian, solved by Jacobi-CG.
    """
    r = np.asarray(residual, dtype=np.float64)
    v = np.asarray(valid, dtype=bool)
    h, w = r.shape
    ones_x = np.ones((h, w))
    ones_x[:, -1] = 0.0
    ones_y = np.ones((h, w))
    ones_y[-1] = 0.0
    lap = _weighted_laplacian(ones_x, ones_y)
    from .solvers import plus_diagonal

    a = plus_diagonal(config.lambda_beta1 * lap, v.ravel().astype(np.float64) + config.lambda_beta2, inplace=True)
    b = np.where(v, r, 0.0).ravel()
    x = _cg(a.tocsr(), b, b / (1.0 + config.lambda_beta2), config.rtol, maxiter=500)
    return x.reshape(h, w)


# --- shading correction of the output normals ------------------------------------------------------

# Constants of shading_normals, chosen with it on make_room_scene seed 0 (docs/notes/normals_facets.md).
_SN_RIDGE = 1e-6  # ridge on the local light vector a1 (times the window weight): conditioning only
_SN_EDGE = 0.05  # |grad log S| per pixel from which a pixel is taken as an albedo or shadow edge
_SN_MIN_PIXELS = 50  # depth-continuous surfaces smaller than this are not corrected


def _coarse_blur(x, sigma, f):
    """Gaussian blur (std ``sigma`` px) of the channels of (h, w, c) ``x`` computed on a grid ``f`` times coarser."""
    import cv2

    h, w, c = x.shape
    hc, wc = max(1, -(-h // f)), max(1, -(-w // f))
    out = np.empty((h, w, c))
    for i in range(c):  # OpenCV resizes / blurs at most 4 channels at once; one at a time keeps it simple
        small = cv2.resize(np.ascontiguousarray(x[..., i]), (wc, hc), interpolation=cv2.INTER_AREA)
        small = cv2.GaussianBlur(small, (0, 0), sigma / f)
        out[..., i] = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    return out


def _local_shading_fit(s, n0, z, vm, sigma, edge_jump, prior=None, coarse=1, coarse_solve=False):
    """The local first-order fit ``log S ~ a0(p) + a1(p) . N`` of :func:`shading_normals` (steps 1).

    Returns ``(log S, a (H, W, 4), R^2 (H, W), gate (H, W) bool, mse (H, W), cover (H, W))``, ``gate``
    the pixels used (valid, off edges and depth jumps), ``mse`` the window-weighted mean squared
    residual of the fit in ``log S`` (NaN off the fitted surfaces), ``cover`` the fraction of the
    window's weight on the pixel's own surface that the fit used (0 off the fitted surfaces), or None
    when fewer than ``_SN_MIN_PIXELS`` pixels are valid. ``R^2`` is 0 on surfaces smaller than that.
    ``coarse > 1`` blurs the window's moments on a grid ``coarse`` times coarser and interpolates them
    back (:func:`_coarse_blur`); with ``coarse_solve`` the per-pixel fit is solved on that grid as well,
    where the surface's pixels read it, and ``a``, ``R^2``, ``mse`` and ``cover`` are interpolated
    bilinearly (:func:`_fit_coarse`: ``coarse**2`` times fewer solves and no full-resolution moment
    images; no ``prior``).
    """
    import cv2
    from scipy import ndimage
    from scipy.sparse.csgraph import connected_components

    h, w = s.shape
    z = np.where(np.isfinite(z), z, 0.0)
    v = vm & (z > 0) & (np.linalg.norm(n0, axis=-1) > 0.5) & (s > 0)
    if v.sum() < _SN_MIN_PIXELS:
        return None
    t = np.log(np.maximum(s, 1e-3))
    # surfaces: 4-neighbour links without a relative depth jump
    ex, ey = _edge_links(z, edge_jump)
    lx = (ex[:, :-1] > 0) & v[:, :-1] & v[:, 1:]
    ly = (ey[:-1] > 0) & v[:-1] & v[1:]
    jump = np.zeros((h, w), bool)
    jump[:, :-1] |= ~lx
    jump[:, 1:] |= ~lx
    jump[:-1] |= ~ly
    jump[1:] |= ~ly
    gy, gx = np.gradient(t)
    dil = max(1, int(round(sigma / 6.0)))
    gate = v & ~ndimage.binary_dilation((np.hypot(gx, gy) >= _SN_EDGE) | (jump & v), iterations=dil)
    idx = np.arange(h * w).reshape(h, w)
    rows = np.concatenate([idx[:, :-1][lx], idx[:-1][ly]])
    cols = np.concatenate([idx[:, 1:][lx], idx[1:][ly]])
    graph = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(h * w, h * w))
    _, lab = connected_components(graph, directed=False)
    lab = np.where(v, lab.reshape(h, w) + 1, 0)
    # per-pixel moments of b = (1, N) and t over the Gaussian window, inside each surface
    a = np.zeros((h, w, 4))
    r2 = np.zeros((h, w))
    mse = np.full((h, w), np.nan)
    cover = np.zeros((h, w))
    pad = int(math.ceil(3 * sigma)) + 1
    counts = np.bincount(lab.ravel())
    counts[0] = 0  # 0: not valid
    big = np.flatnonzero(counts >= _SN_MIN_PIXELS)  # the labels of the surfaces to fit, in increasing order
    objs = ndimage.find_objects(lab)
    if coarse_solve and coarse > 1:
        if prior is not None:
            raise ValueError("coarse_solve does not take a prior")
        f = int(coarse)
        for k in big:
            sl = objs[k - 1]
            y0, y1 = max(0, sl[0].start - pad), min(h, sl[0].stop + pad)
            x0, x1 = max(0, sl[1].start - pad), min(w, sl[1].stop + pad)
            # a crop of whole f x f blocks where the image allows it (no padding to copy)
            y1 = min(h, y1 + (-(y1 - y0)) % f)
            y0 = max(0, y0 - (-(y1 - y0)) % f)
            x1 = min(w, x1 + (-(x1 - x0)) % f)
            x0 = max(0, x0 - (-(x1 - x0)) % f)
            own = lab[y0:y1, x0:x1] == k
            m = (own & gate[y0:y1, x0:x1]).astype(np.float64)
            ak, r2k, msek, coverk = _fit_coarse(n0[y0:y1, x0:x1], t[y0:y1, x0:x1], m, own, sigma, f)
            a[y0:y1, x0:x1][own] = ak
            r2[y0:y1, x0:x1][own] = r2k
            mse[y0:y1, x0:x1][own] = msek
            cover[y0:y1, x0:x1][own] = coverk
        return t, a, r2, gate, mse, cover
    b = np.concatenate([np.ones((h, w, 1)), n0], -1)
    pairs = [(i, j) for i in range(4) for j in range(i, 4)]
    chans = np.stack([b[..., i] * b[..., j] for i, j in pairs] + [b[..., i] * t for i in range(4)] + [t * t], -1)
    for k in big:
        sl = objs[k - 1]
        y0, y1 = max(0, sl[0].start - pad), min(h, sl[0].stop + pad)
        x0, x1 = max(0, sl[1].start - pad), min(w, sl[1].stop + pad)
        own = lab[y0:y1, x0:x1] == k
        m = (own & gate[y0:y1, x0:x1]).astype(np.float64)
        if coarse > 1:  # the blurs on a grid `coarse` times coarser (a wide window: the cost of its taps)
            mom = _coarse_blur(chans[y0:y1, x0:x1] * m[..., None], sigma, coarse)[own]
            mass = _coarse_blur(own.astype(np.float64)[..., None], sigma, coarse)[own][:, 0]
        else:
            mom = np.stack([cv2.GaussianBlur(np.ascontiguousarray(chans[y0:y1, x0:x1, c] * m), (0, 0), sigma)
                            for c in range(chans.shape[-1])], -1)[own]
            mass = cv2.GaussianBlur(own.astype(np.float64), (0, 0), sigma)[own]
        ridge_to = None if prior is None else (prior[0], prior[1][y0:y1, x0:x1][own])
        a[y0:y1, x0:x1][own], r2[y0:y1, x0:x1][own], mse[y0:y1, x0:x1][own], cover[y0:y1, x0:x1][own] = (
            _moment_fit(mom, mass, ridge_to))
    return t, a, r2, gate, mse, cover


#: Where each entry of the 4x4 moment matrix of ``b = (1, N)`` sits among the 10 moments ``b_i b_j``, ``i <= j``.
_SN_SYM = np.array([[0, 1, 2, 3], [1, 4, 5, 6], [2, 5, 7, 8], [3, 6, 8, 9]])


def _moment_fit(mom: np.ndarray, mass: np.ndarray, prior=None):
    """``(a, R^2, mse, cover)`` of the fit ``log S = a0 + a1 . N`` from each window's 15 moments.

    ``mom`` (P, 15): the window sums of ``b_i b_j`` (``i <= j``), ``b_i t`` and ``t t`` with ``b = (1, N)``,
    ``t = log S`` (the order of :func:`_local_shading_fit`); ``mass`` (P,) the window's weight on the
    surface. The 4x4 system carries the ridge ``_SN_RIDGE`` (a thousandth on ``a0``); ``prior = (lam,
    a1p)`` adds a ridge of weight ``lam`` toward the light vectors ``a1p`` (P, 3).
    """
    mm = mom[:, _SN_SYM.ravel()].reshape(-1, 4, 4)
    vt = mom[:, 10:14]
    stt = mom[:, 14]
    m00 = np.maximum(mm[:, 0, 0], 1e-12)
    reg = mm + _SN_RIDGE * np.diag([1e-3, 1.0, 1.0, 1.0])[None] * m00[:, None, None]
    if prior is None:
        ak = np.linalg.solve(reg, vt[..., None])[..., 0]
    else:  # a ridge of weight lam toward a prior light vector (the data term's local lighting)
        lam, a1p = prior
        reg = reg + lam * np.diag([0.0, 1.0, 1.0, 1.0])[None] * m00[:, None, None]
        rhs = vt.copy()
        rhs[:, 1:] += lam * m00[:, None] * a1p
        ak = np.linalg.solve(reg, rhs[..., None])[..., 0]
    ssr = stt - 2 * np.sum(ak * vt, -1) + np.einsum("ni,nij,nj->n", ak, mm, ak)
    sst = stt - vt[:, 0] ** 2 / m00
    return (ak, np.clip(1.0 - ssr / np.maximum(sst, 1e-12), 0.0, 1.0), np.maximum(ssr, 0.0) / m00,
            np.clip(mom[:, 0] / np.maximum(mass, 1e-12), 0.0, 1.0))


def _fit_coarse(n0, t, m, own, sigma, f):
    """The window fit of :func:`_local_shading_fit` solved on a grid ``f`` times coarser, read at ``own``.

    On one crop: ``n0`` (h, w, 3) normals, ``t`` (h, w) ``log S``, ``m`` (h, w) float the pixels used
    (1 / 0), ``own`` (h, w) bool the surface. The ``f x f`` block means of the moments of ``b = (1, N)``
    and ``t`` (the crop padded, mirrored, to a multiple of ``f``) are blurred with ``sigma / f`` on the
    coarse grid, the fit is solved on the coarse pixels that bilinear interpolation of ``own`` reads, and
    ``(a, R^2, mse, cover)`` are interpolated back (the coarse pixel ``(i, j)`` sits at the centre of its
    block). Returns them at ``own``.
    """
    import cv2

    h, w = t.shape
    hc, wc = -(-h // f), -(-w // f)
    ph, pw = hc * f - h, wc * f - w

    def pad(x):
        return np.pad(x, ((0, ph), (0, pw)), mode="symmetric") if ph or pw else x

    def down(x):  # f x f block mean, then the window on the coarse grid
        return cv2.GaussianBlur(cv2.resize(x, (wc, hc), interpolation=cv2.INTER_AREA), (0, 0), sigma / f)

    b = [None] + [pad(np.ascontiguousarray(n0[..., i])) for i in range(3)]  # b_0 = 1
    t, m = pad(t), pad(m)
    mb = [m] + [m * b[i] for i in range(1, 4)]
    mt = m * t
    # channels as in _local_shading_fit: (i, j) for i <= j of b, then b_i t, then t t
    mom = np.empty((hc, wc, 15))
    c = 0
    for i in range(4):
        for j in range(i, 4):
            mom[..., c] = down(mb[j] if i == 0 else mb[i] * b[j])
            c += 1
    for i in range(4):
        mom[..., 10 + i] = down(mt if i == 0 else mb[i] * t)
    mom[..., 14] = down(mt * t)
    small_own = cv2.resize(pad(own.astype(np.float64)), (wc, hc), interpolation=cv2.INTER_AREA)
    mass = cv2.GaussianBlur(small_own, (0, 0), sigma / f)
    foot = cv2.dilate((small_own > 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    ak, r2k, msek, coverk = _moment_fit(mom[foot], mass[foot])
    out = np.zeros((hc, wc, 7))
    out[foot] = np.concatenate([ak, r2k[:, None], msek[:, None], coverk[:, None]], -1)
    up = cv2.resize(out, (wc * f, hc * f), interpolation=cv2.INTER_LINEAR)[:h, :w][own]
    return up[:, :4], up[:, 4], up[:, 5], up[:, 6]


def shading_normals(structure: np.ndarray, normals: np.ndarray, depth: np.ndarray, valid: np.ndarray, *,
                    weight: float = 10.0, sigma: float = 6.0, min_r2: float = 0.8,
                    edge_jump: float = 0.03, coarse: int = 1) -> np.ndarray:
    """Correct normals by the local shading ratio of the structure image (a shading term on the output normals).

    Parameters
    ----------
    structure : (H, W) float
        Structure image ``S`` (:func:`rtv_smooth`), > 0 where it is used.
    normals : (H, W, 3) float
        Unit normals to correct (the refinement's side-window normals), zero where invalid.
    depth : (H, W) float
        Depth (any unit) of those normals: surfaces are split at relative jumps above ``edge_jump``.
    valid : (H, W) bool
        Pixels to use and correct.
    weight : float
        ``w`` of the data term below (> 0); larger corrects more.
    sigma : float
        Standard deviation in pixels of the Gaussian window of the local fit.
    min_r2 : float
        Pixels whose local fit explains less than this fraction of the variance of ``log S`` in the
        window are not corrected.
    edge_jump : float
        Relative depth jump separating two surfaces (as ``RefineConfig.edge_jump``).
    coarse : int
        The local fit (step 1) on a grid this many times coarser, interpolated back (1, default: at
        every pixel; ``RefineConfig.local_fit_grid``).

    Returns
    -------
    normals : (H, W, 3) float32
        Unit, zero where ``normals`` was; changed only at corrected pixels.

    Notes
    -----
    A ratio form of the shading model of eq. (5): inside a window where the albedo, the light's
    direction and its intensity (fall-off) are nearly constant, ``S = rho H(N)`` gives
    ``log S(q) ~ a0(p) + a1(p) . N(q)`` with ``a0`` absorbing ``log rho`` and the intensity and ``a1``
    the local light direction over the shading level, so the unknown albedo, light intensity and
    fall-off cancel. Per pixel ``p``:

    1. ``(a0, a1)`` by Gaussian-weighted least squares over the pixels of ``p``'s own surface
       (4-connected without a depth jump) that are not edges (``|grad log S| >= 0.05`` per pixel or a
       depth jump, dilated by ``sigma / 6``); ``R^2`` of that fit.
    2. The residual ``r = log S - a0 - a1 . N`` is what the normal at ``p`` mispredicts at the scale of
       the window; ``a1`` is fitted on the window, so the low-frequency model mismatch of a global
       SH-1 (fall-off, ambient occlusion, the light's direction changing across the room) is gone.
    3. ``delta = argmin w' (g . delta - r)^2 + |delta|^2`` with ``g`` the part of ``a1`` tangent to
       ``N`` and ``w' = w R^2`` where ``R^2 >= min_r2`` (else 0): ``delta = w' r g / (w' |g|^2 + 1)``,
       smoothed by a normalised Gaussian of ``sigma / 6`` px over the used pixels; ``N + delta``,
       normalised.

    The ``R^2`` gate is what keeps planes and textured surfaces unchanged: there the normals barely
    vary inside a window and explain little of ``log S``. A ridge on ``a1`` would hold it near 0 there
    too, but it shrinks ``a1`` on curved surfaces and the correction then reads the shrinkage as normal
    error (0.01 changed the normals of an exactly shaded sphere by up to 1.7 degrees), so the ridge is
    only a 1e-6 conditioning term.
    Written by hand: no library fits a per-pixel local shading model. Measured on
    ``make_room_scene`` in ``docs/notes/normals_facets.md``.
    """
    import cv2

    s = _check_image(structure, "structure")
    n0 = np.asarray(normals, dtype=np.float64)
    if n0.shape != s.shape + (3,):
        raise ValueError(f"normals must have shape {s.shape + (3,)}, got {n0.shape}")
    z = np.asarray(depth, dtype=np.float64)
    if z.shape != s.shape:
        raise ValueError(f"depth must have shape {s.shape}, got {z.shape}")
    vm = np.asarray(valid)
    if vm.shape != s.shape or vm.dtype != bool:
        raise ValueError(f"valid must be a bool array of shape {s.shape}, got {vm.dtype} {vm.shape}")
    for name, val in (("weight", weight), ("sigma", sigma)):
        if not (np.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be finite and > 0, got {val!r}")
    if not 0 <= min_r2 <= 1:
        raise ValueError(f"min_r2 must be in [0, 1], got {min_r2!r}")
    if isinstance(coarse, bool) or not isinstance(coarse, (int, np.integer)) or coarse < 1:
        raise ValueError(f"coarse must be an int >= 1, got {coarse!r}")
    out = np.asarray(normals, dtype=np.float32).copy()
    fit = _local_shading_fit(s, n0, z, vm, sigma, edge_jump, coarse=int(coarse), coarse_solve=coarse > 1)
    if fit is None:
        return out
    t, a, r2, gate, _, _ = fit
    r = t - a[..., 0] - np.sum(a[..., 1:] * n0, -1)
    g = a[..., 1:] - np.sum(a[..., 1:] * n0, -1, keepdims=True) * n0
    wp = weight * np.where(gate & (r2 >= min_r2) & (r2 > 0), r2, 0.0)
    delta = (wp * r / (wp * np.sum(g * g, -1) + 1.0))[..., None] * g
    ss = sigma / 6.0
    norm = cv2.GaussianBlur(gate.astype(np.float64), (0, 0), ss)
    delta = np.stack([cv2.GaussianBlur(np.ascontiguousarray(delta[..., c]), (0, 0), ss) for c in range(3)], -1)
    delta = np.where(gate[..., None], delta / np.maximum(norm, 1e-6)[..., None], 0.0)
    n = n0 + delta
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    out[gate] = n[gate]
    return out


# --- depth update (Or-El et al. 2015) --------------------------------------------------------------


def _fit_grid(cfg, sigma):
    """The grid factor of the local shading fits (``RefineConfig.local_fit_grid``) for a window ``sigma`` px."""
    return max(1, int(sigma // 6)) if cfg.local_fit_grid is None else int(cfg.local_fit_grid)


def _data_confidence(structure, normals, depth_mm, valid, cfg):
    """Per-pixel confidence in [0, 1] of the depth update's shading term (``RefineConfig.data_confidence``).

    ``cover c^2 / (c^2 + mse)`` from :func:`_local_shading_fit` on ``normals``; 1 on surfaces too small
    for the fit (as without the confidence).
    """
    h, w = structure.shape
    sigma = cfg.data_confidence_sigma * w / 640.0
    f = _fit_grid(cfg, sigma)
    fit = _local_shading_fit(structure, normals, depth_mm, valid, sigma, cfg.edge_jump, coarse=f, coarse_solve=f > 1)
    if fit is None:
        return 1.0
    mse, cover = fit[4], fit[5]
    c2 = cfg.data_confidence**2
    return np.where(np.isfinite(mse), cover * c2 / (c2 + np.nan_to_num(mse)), 1.0)


def _local_lighting(structure, normals, depth_mm, valid, rho, beta, h0, h1, cfg):
    """Per-pixel lighting of the depth update's shading term (``RefineConfig.data_lighting = "local"``).

    ``a1``: the light vector of the local fit ``log S = a0 + a1 . N`` (:func:`_local_shading_fit`, Gaussian
    window of ``data_lighting_sigma`` inside each depth-continuous surface, off albedo / shadow edges) on
    ``normals`` (the side-window normals of ``z0`` that ``rho`` and ``beta`` were estimated on), with a
    ridge ``data_lighting_ridge`` toward the global model's ``h1 / H(N0)`` (the log-gradient of eq. 6),
    so that where the normals do not vary in the window (a plane) ``a1`` is the global one. The shading
    model is then linearised at ``N0 = normals`` around the global model's prediction there,
    ``P = rho H(N0) + beta``: ``S(N) ~ P (1 + a1 . (N - N0))``, i.e. ``rho = 1``, ``beta = 0``,
    ``h1 = P a1``, ``h0 = P (1 - a1 . N0)`` per pixel. ``rho`` keeps absorbing the albedo and what the
    model mispredicts at the scale of eq. (10); only the direction (and size) of the shading's gradient
    with respect to the normal becomes local. Where no fit exists (surfaces under ``_SN_MIN_PIXELS``) the
    global ``(rho, beta, h0, h1)`` stays. Returns ``(rho, beta, h0, h1)``, ``h0`` (H, W), ``h1`` (H, W, 3).
    """
    h, w = structure.shape
    hg = h0 + normals @ h1
    a1p = np.where((hg > 1e-3)[..., None], h1[None, None, :] / np.maximum(hg, 1e-3)[..., None], 0.0)
    sigma = cfg.data_lighting_sigma * w / 640.0
    fit = _local_shading_fit(structure, normals, depth_mm, valid, sigma,
                             cfg.edge_jump, prior=(cfg.data_lighting_ridge, a1p), coarse=max(1, int(sigma // 6)))
    if fit is None:
        return rho, beta, h0, h1
    a, mse = fit[1], fit[4]
    ok = np.isfinite(mse)
    a1 = a[..., 1:]
    p = rho * hg + beta
    return (np.where(ok, 1.0, rho), np.where(ok, 0.0, beta), np.where(ok, p * (1.0 - np.sum(a1 * normals, -1)), h0),
            np.where(ok[..., None], p[..., None] * a1, h1))


def _edge_links(z: np.ndarray, jump: float) -> tuple[np.ndarray, np.ndarray]:
    """1 for forward 4-neighbour links not crossing a relative depth jump above ``jump``, else 0."""
    zx, zy = _fdiff(z)
    ex = np.zeros_like(z)
    ey = np.zeros_like(z)
    ex[:, :-1] = np.abs(zx[:, :-1]) <= jump * np.minimum(z[:, 1:], z[:, :-1])
    ey[:-1] = np.abs(zy[:-1]) <= jump * np.minimum(z[1:], z[:-1])
    return ex, ey


def _prefilter(z_mm: np.ndarray, valid: np.ndarray, cfg: RefineConfig) -> np.ndarray:
    """Edge-preserving denoising of the filled depth (mm) before refinement (see ``RefineConfig.prefilter``)."""
    if cfg.prefilter == "side_window":
        from .geometry import kinect_sigma, scale_window, side_window_planes

        r = scale_window(cfg.prefilter_window, z_mm.shape[1])
        disp, _, res = side_window_planes(z_mm, valid, r)
        if r > 1:
            # Where even the best window misfits beyond the sensor noise (a strip narrower than the window,
            # a curved rim) take the half-size window: residual vs the Kinect axial noise in disparity,
            # sigma_z / z^2 (1/mm here). Measured on seed 0 at 320x240, 24 px: mean normal error 4.19 -> 3.68 deg.
            z_m = np.maximum(z_mm / 1000.0, 0.3)
            noise = (kinect_sigma(z_m) / (z_m * z_m) / 1000.0) ** 2
            small, _, _ = side_window_planes(z_mm, valid, r // 2)
            disp = np.where(~(res <= noise) & np.isfinite(small), small, disp)
        fitted = np.isfinite(disp) & (disp > 0)  # else (no window with enough valid pixels) keep the filled value
        return np.where(fitted, 1.0 / np.where(fitted, disp, 1.0), z_mm)
    sigma = cfg.prefilter_sigma * z_mm.shape[1] / 640.0
    if cfg.prefilter == "none" or sigma == 0:
        return z_mm
    if cfg.prefilter == "gaussian":
        from scipy import ndimage

        return ndimage.gaussian_filter(z_mm, sigma)
    import cv2

    disp = (1000.0 / np.maximum(z_mm, 1e-3)).astype(np.float32)  # 1/m
    k = 2 * int(math.ceil(2.5 * sigma)) + 1
    out = cv2.bilateralFilter(disp, k, float(cfg.prefilter_sigma_disp), float(sigma))
    return 1000.0 / np.maximum(out.astype(np.float64), 1e-6)


def _laplacian_5pt(h: int, w: int) -> sp.csr_matrix:
    ones_x = np.ones((h, w))
    ones_x[:, -1] = 0.0
    ones_y = np.ones((h, w))
    ones_y[-1] = 0.0
    return _weighted_laplacian(ones_x, ones_y)


_MULTIGRID_PIXELS = 640 * 480 * 1.5  # "auto" depth solver: the V-cycle above this (RefineConfig.depth_solver)


def _depth_step(z, z0, rho, beta, s, h0, h1, data_w, intr, cfg, ltl, cx, cy, fid_w=None, precond=None):
    """One Gauss-Newton step of the depth energy (Or-El et al. 2015), normals' norm frozen at ``z``.

    ``ltl`` is ``L_e^T L_e`` (the same for every step). Returns the new depth and the
    preconditioner used (``precond``, or the V-cycle built on this step's matrix if the
    config asks for one), for the next step.
    """
    from .solvers import plus_diagonal

    h, w = z.shape
    n = h * w
    zu, zv = _fdiff(z)
    nt = _unnormalised_normal(z, zu, zv, intr)
    _, norm = _normalise(nt)
    k = (rho / np.maximum(norm, 1e-9)) * np.sqrt(data_w)  # per-pixel row scale
    uc = (np.arange(w, dtype=np.float64)[None, :] - intr.cx).repeat(h, 0).ravel()
    vc = (np.arange(h, dtype=np.float64)[:, None] - intr.cy).repeat(w, 1).ravel()
    # H(n~ / |n~|) = h0 + (h1x fx z_u + h1y fy z_v - h1z (z + uc z_u + vc z_v)) / |n~|
    if np.ndim(h1) == 1:
        gx = h1[0] * intr.fx - h1[2] * uc
        gy = h1[1] * intr.fy - h1[2] * vc
        a = sp.diags(gx) @ cx + sp.diags(gy) @ cy - h1[2] * sp.identity(n)
    else:  # per-pixel lighting (RefineConfig.data_lighting = "local"): h1 is (H, W, 3), h0 (H, W)
        hx, hy, hz = (h1[..., i].ravel() for i in range(3))
        gx = hx * intr.fx - hz * uc
        gy = hy * intr.fy - hz * vc
        a = sp.diags(gx) @ cx + sp.diags(gy) @ cy - sp.diags(hz)
    a = sp.diags(k.ravel()) @ a
    rhs_data = (np.sqrt(data_w) * (s - beta - rho * h0)).ravel()
    f = np.ones(n) if fid_w is None else fid_w.ravel()
    lam2 = cfg.lambda_d2 * (w / 640.0) ** 4  # the paper's weight is for 640-wide frames (see RefineConfig)
    lhs = (plus_diagonal((a.T @ a).tocsr(), cfg.lambda_d1 * f, inplace=True) + lam2 * ltl).tocsr()
    rhs = a.T @ rhs_data + cfg.lambda_d1 * f * z0.ravel()
    multigrid = cfg.depth_solver == "multigrid" or (cfg.depth_solver == "auto" and n > _MULTIGRID_PIXELS)
    if precond is None and multigrid:
        from .solvers import grid_multigrid

        precond = grid_multigrid(lhs, (h, w))
    x = _cg(lhs, rhs, z.ravel(), cfg.rtol, maxiter=int(cfg.depth_maxiter), dtype=np.float32, m=precond,
            what="depth step")
    return x.reshape(h, w), precond


def _check_inputs(rgb, depth, mask, intrinsics):
    r = np.asarray(rgb)
    if r.ndim != 3 or r.shape[2] != 3:
        raise ValueError(f"rgb must be (H, W, 3) linear RGB, got shape {r.shape}")
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W) metres, got shape {d.shape}")
    if r.shape[:2] != d.shape:
        raise ValueError(f"rgb is {r.shape[1]}x{r.shape[0]} but depth is {d.shape[1]}x{d.shape[0]}")
    m = np.asarray(mask)
    if m.shape != d.shape:
        raise ValueError(f"mask shape {m.shape} differs from depth shape {d.shape}")
    if m.dtype != bool:
        raise TypeError(f"mask must be a bool array, got dtype {m.dtype}")
    if not isinstance(intrinsics, Intrinsics):
        raise TypeError(f"intrinsics must be geo_relight.camera.Intrinsics, got {type(intrinsics).__name__}")
    if intrinsics.size != (d.shape[1], d.shape[0]):
        raise ValueError(f"intrinsics are for {intrinsics.width}x{intrinsics.height} "
                         f"but depth is {d.shape[1]}x{d.shape[0]}")
    if min(d.shape) < 8:
        raise ValueError(f"depth must be at least 8x8 pixels, got {d.shape}")
    if not np.all(np.isfinite(r)):
        raise ValueError("rgb must be finite everywhere")


def _normal_config(cfg: RefineConfig):
    from .geometry import NormalConfig

    base = NormalConfig()
    return NormalConfig(radius=base.radius if cfg.normal_radius is None else cfg.normal_radius,
                        max_nn=base.max_nn if cfg.normal_max_nn is None else cfg.normal_max_nn)


def refine_depth(rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray, intrinsics: Intrinsics,
                 config: RefineConfig = RefineConfig(), *, structure: np.ndarray | None = None,
                 normals_raw: np.ndarray | None = None) -> RefineResult:
    """Texture-free shading-based depth refinement (Bao et al. 2022 §3.1).

    Parameters
    ----------
    rgb : (H, W, 3) float32
        Linear RGB (any exposure: the luma is normalised to its 99th percentile).
    depth : (H, W) float32
        Metres along z; 0 or NaN = missing.
    mask : (H, W) bool
        Pixels to refine and return; missing depth inside it is filled.
    intrinsics : Intrinsics
        Pinhole camera of the (registered) depth and color.
    config : RefineConfig
    structure : (H, W) float, optional
        A structure image already computed by :func:`rtv_smooth` from
        ``luminance(rgb) / RefineResult.intensity_scale`` (skips step 1).
    normals_raw : (H, W, 3) float, optional
        The Open3D normals of the input depth already computed with the
        same search (:func:`geo_relight.geometry.estimate_normals` with
        ``normal_radius`` / ``normal_max_nn``), e.g. the pipeline's
        ``normals_raw``; skips recomputing them (step 3).

    Returns
    -------
    RefineResult
        ``depth`` in metres, 0 where ``mask`` is False; structure, rho,
        beta, SH-1 lighting, refined normals (``output_normals``) and raw
        Open3D normals, timings.

    Notes
    -----
    1. ``I`` = linear luma / its 99th percentile; ``S = rtv_smooth(I)`` (eq. 4).
    2. Holes (``mask & depth > 0`` False) are filled by
       :func:`geo_relight.geometry.fill_depth_holes`; depth goes to mm; the
       depth is denoised by side-window planes of the valid disparity
       (``RefineConfig.prefilter``, :func:`geo_relight.geometry.side_window_planes`),
       giving ``z0``. Choice not in the paper (RGBD-Fusion and Wu et al.
       2014 start from a bilateral-filtered depth, our default before
       2026-12-13); it is the step that removes most of the Kinect noise, and
       unlike a centred filter it keeps creases and the slope of surfaces
       next to silhouettes.
    3. ``H = h1 . N + h0`` (eq. 6) fitted to ``S`` with ``rho = 1``,
       ``beta = 0`` on the Open3D normals of the input depth (Huber-robust).
    4. ``rho`` by eq. (10) (:func:`estimate_albedo`), ``beta`` by the
       RGBD-Fusion energy (:func:`estimate_beta`), both on the blended
       side-window normals of ``z0`` (``albedo_normals``; the paper's
       reading, forward differences :func:`depth_to_normals`, lets ``rho``
       absorb the facets' shading) and ``W_d`` on ``z0`` in mm.
    5. ``n_outer`` Gauss-Newton steps of

       ``E(z) = w_s ||rho H(N(z)) + beta - S||^2 + lambda_d1 ||f (z - z0)||^2 + lambda_d2 ||L_e z||^2``

       where ``N(z) = n~(z) / |n~(z_k)|`` is the perspective normal of
       :func:`depth_to_normals` (forward differences, intrinsics) with its
       norm frozen at the current iterate, so each step is one sparse SPD
       solve (Jacobi-CG, warm-started at ``z_k``). ``L_e`` is the 5-point
       Laplacian with the links across relative depth jumps above
       ``edge_jump`` removed (without this the smoothness term drags depth
       edges and sphere silhouettes: on a noisy 160x120 sphere, no
       prefilter, the sphere's normal error went from 2.6 (raw) to 7.5 degrees
       with the plain Laplacian, 2.8 with ``L_e``; 6.0 -> 3.8 over the image).
       ``f^2`` is the noise-adaptive fidelity weight (``noise_adaptive``).
       The shading term (weight ``w_s = data_scale``) is dropped on filled
       holes, across depth edges and at grazing normals; with
       ``data_confidence > 0`` it is weighted per pixel by the local shading
       model's fit (``RefineConfig.data_confidence``); with
       ``data_lighting = "local"`` its lighting is per surface (``RefineConfig.data_lighting``).
    6. Output normals by the residual-weighted blend of side-window planes
       of the refined depth (:func:`geo_relight.geometry.side_window_normals`,
       ``output_normals``, ``normal_window``, ``normal_blend``), or by
       :func:`geo_relight.geometry.estimate_normals`, the Open3D estimator
       of the raw normals; with ``normal_shading > 0`` then corrected by the
       local shading ratio (:func:`shading_normals`).

    What does the work (mean over seeds 1-3 of ``make_room_scene``,
    640x480, tuned on seed 0; ``benchmarks/bench_refine.py``, run of
    2026-12-14 04:00): raw depth 31.4 degrees; full method 3.23 (4.27 with
    the argmin side-window normals before 2026-12-14); without any
    prefilter 5.40; Gaussian / disparity-bilateral instead of the
    side-window prefilter 9.45 / 6.72; Open3D PCA instead of side-window
    output normals 4.57; bilateral + PCA (the defaults before 2026-12-13)
    8.48; prefilter alone (no depth update) 3.57; uniform instead of
    noise-adaptive fidelity 3.53; without the shading term
    (``data_scale = 0``) 3.39. On the spheres and cylinders the argmin
    normals had 15.6 degrees and 31x the truth's normal-gradient energy
    (flat facets); the blended ones 7.5 and 2.7x. The shading term's
    margin there is 0.11 degrees on the tuning seed and -0.02 on average
    over seeds 1-3 (+0.10, -0.16, 0.00): it helps over the whole image, not
    reliably on the curved surfaces (``docs/notes/normals_facets.md``). The
    option ``normal_shading = 30`` (:func:`shading_normals`) raises that margin
    to +0.38, -0.08, +0.53 on seeds 1-3 at the same cost over the image
    (3.232 vs 3.230); not the default because of seed 2. With the confidence
    ``data_confidence = 0.05`` and ``data_scale = 80`` as well: +0.48, +0.04,
    +0.62, but 3.239 over the image and negative margins on seeds 4 and 5.
    The colour-guided baselines reach 11.2 (guided filter) and 11.9 (joint
    bilateral).

    References
    ----------
    Bao et al. 2022 §3.1; Or-El et al. 2015; Xu et al. 2012; Wu et al. 2014.
    """
    from .geometry import estimate_normals, fill_depth_holes, kinect_sigma, scale_window, side_window_normals

    if not isinstance(config, RefineConfig):
        raise TypeError(f"config must be a RefineConfig, got {type(config).__name__}")
    _check_inputs(rgb, depth, mask, intrinsics)
    t_all = time.perf_counter()
    timings = {}
    d_in = np.asarray(depth, dtype=np.float32)
    m_out = np.asarray(mask, dtype=bool)
    valid = m_out & np.isfinite(d_in) & (d_in > 0)
    if valid.sum() < 16:
        raise ValueError(f"refine_depth needs at least 16 valid depth pixels inside mask, got {int(valid.sum())}")
    if valid.mean() < 0.1:
        import warnings

        warnings.warn(f"only {valid.mean():.1%} of the pixels have valid depth; refinement may be poor",
                      stacklevel=2)
    h, w = d_in.shape

    # 1. structure image (eqs. 1-4), on a thread of its own while steps 2 and 4's normals (depth only) run
    t = time.perf_counter()
    luma = luminance(rgb)
    scale = float(np.percentile(luma[valid], 99)) if valid.any() else 1.0
    scale = scale if scale > 1e-8 else 1.0
    rtv_job = None
    if structure is None:
        from .threads import background

        rtv_job = background(rtv_smooth, luma / scale, config.rtv)
    else:
        structure = _check_image(structure, "structure")
        if structure.shape != (h, w):
            raise ValueError(f"structure must have shape {(h, w)}, got {structure.shape}")
    timings["rtv"] = time.perf_counter() - t

    # 2. holes and units
    t = time.perf_counter()
    ncfg = _normal_config(config)
    if normals_raw is None:
        normals_raw = estimate_normals(d_in, valid, intrinsics, ncfg)
    else:
        normals_raw = np.asarray(normals_raw, dtype=np.float32)
        if normals_raw.shape != (h, w, 3):
            raise ValueError(f"normals_raw must have shape {(h, w, 3)}, got {normals_raw.shape}")
    z_fill = fill_depth_holes(np.where(valid, d_in, 0), valid).astype(np.float64) * 1000.0
    z_fill = _prefilter(z_fill, valid, config)
    timings["fill"] = time.perf_counter() - t

    # the normals of step 4 (they need the depth only)
    t = time.perf_counter()
    if config.albedo_normals == "side_window":
        n_cur = side_window_normals((z_fill / 1000.0).astype(np.float32), np.ones((h, w), bool), intrinsics,
                                    radius=scale_window(config.normal_window, w),
                                    blend=config.normal_blend).astype(np.float64)
    else:
        n_cur = depth_to_normals(z_fill, intrinsics)
    t_normals = time.perf_counter() - t
    if rtv_job is not None:
        t = time.perf_counter()
        structure = rtv_job.result().astype(np.float64)
        timings["rtv"] += time.perf_counter() - t  # what the stage waited for it (or ran it, on one thread)

    # 3. SH-1 lighting with rho = 1, beta = 0 (eq. 6)
    t = time.perf_counter()
    fit_mask = valid & (np.linalg.norm(normals_raw, axis=-1) > 0.5)
    sh1 = fit_sh1(structure, normals_raw, fit_mask)
    h0, h1 = _sh1_affine(sh1)
    timings["sh"] = time.perf_counter() - t

    # 4. rho (eq. 10) and beta on the current normals
    t = time.perf_counter() - t_normals
    shade = h0 + n_cur @ h1
    rho = estimate_albedo(structure, shade, z_fill, valid, config)
    timings["rho"] = time.perf_counter() - t
    t = time.perf_counter()
    beta = estimate_beta(structure - rho * shade, valid, config)
    timings["beta"] = time.perf_counter() - t

    # 5. depth update
    t = time.perf_counter()
    ex, ey = _edge_links(z_fill, config.edge_jump)
    lap = _weighted_laplacian(ex, ey)
    ltl = (lap.T @ lap).tocsr()
    cx, cy = _diff_ops(h, w)
    z = z_fill.copy()
    z0 = z_fill
    vx = valid.copy()
    vx[:, :-1] &= valid[:, 1:] & (ex[:, :-1] > 0)
    vx[:-1, :] &= valid[1:, :] & (ey[:-1, :] > 0)
    rays = np.stack(np.meshgrid((np.arange(w) - intrinsics.cx) / intrinsics.fx,
                                (np.arange(h) - intrinsics.cy) / intrinsics.fy), -1)
    rays = np.concatenate([rays, np.ones((h, w, 1))], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    fid_w = None
    if config.noise_adaptive:
        zm = z0 / 1000.0
        sig = kinect_sigma(np.maximum(zm, 0.4))  # Kinect axial noise, Nguyen et al. 2012
        fid_w = np.clip(kinect_sigma(1.0) ** 2 / sig**2, config.noise_floor, 1.0)  # 1 at z <= 1 m
    conf = 1.0
    if config.data_confidence > 0 and config.data_scale > 0:
        conf = _data_confidence(structure, n_cur, z_fill, valid, config)
    d_rho, d_beta, d_h0, d_h1 = rho, beta, h0, h1  # the shading model the depth update linearises
    if config.data_lighting == "local" and config.data_scale > 0:
        d_rho, d_beta, d_h0, d_h1 = _local_lighting(structure, n_cur, z_fill, valid, rho, beta, h0, h1, config)
    precond = None  # a V-cycle (depth_solver) is built on the first step's matrix and reused
    for _ in range(int(config.n_outer)):
        n_cur = depth_to_normals(z, intrinsics)
        view = -np.sum(n_cur * rays, -1)
        data_w = config.data_scale * conf * (vx & (view > config.min_view_cos)).astype(np.float64)
        z, precond = _depth_step(z, z0, d_rho, d_beta, structure, d_h0, d_h1, data_w, intrinsics, config, ltl, cx,
                                 cy, fid_w, precond)
    timings["depth"] = time.perf_counter() - t

    # 6. output
    t = time.perf_counter()
    z_m = np.where(m_out, z / 1000.0, 0.0).astype(np.float32)
    z_m[m_out & ~(z_m > 0)] = 0.0
    if config.output_normals == "side_window":
        normals = side_window_normals(z_m, m_out & (z_m > 0), intrinsics, radius=scale_window(config.normal_window, w),
                                      blend=config.normal_blend)
    else:
        normals = estimate_normals(z_m, m_out & (z_m > 0), intrinsics, ncfg)
    if config.normal_shading > 0:
        sigma = config.normal_shading_sigma * w / 640.0
        normals = shading_normals(structure, normals, z_m, m_out & (z_m > 0), weight=config.normal_shading,
                                  sigma=sigma, min_r2=config.normal_shading_r2, edge_jump=config.edge_jump,
                                  coarse=_fit_grid(config, sigma))
    timings["normals"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t_all
    log.debug("refine_depth %dx%d timings %s", w, h, {k: round(v, 3) for k, v in timings.items()})
    return RefineResult(depth=z_m, structure=structure.astype(np.float32), rho=rho.astype(np.float32),
                        beta=beta.astype(np.float32), sh1=np.asarray(sh1, dtype=np.float64), normals=normals,
                        normals_raw=normals_raw, intensity_scale=scale, timings=timings)
