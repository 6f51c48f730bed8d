"""Tests of geo_relight.refine (§3.1: RTV + shading-based depth refinement).

Analytic inputs with known answers (piecewise-constant image, sphere lit by
known SH) and small synthetic scenes (128x96) with ground truth.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from geo_relight import refine as R
from geo_relight import sh
from geo_relight.camera import Intrinsics
from geo_relight.metrics import angular_error_deg


def _piecewise(h=48, w=64, amp=0.06, seed=0):
    """Two flat regions (0.3 | 0.7) plus a 2-pixel checker texture and a little noise."""
    base = np.full((h, w), 0.3)
    base[:, w // 2 :] = 0.7
    yy, xx = np.mgrid[:h, :w]
    tex = amp * np.where(((yy // 2) + (xx // 2)) % 2 == 0, 1.0, -1.0)
    rng = np.random.default_rng(seed)
    return base, base + tex + 0.01 * rng.standard_normal((h, w))


def _sphere_normals(h=64, w=64, r=0.45, scale=None):
    """Orthographic sphere of radius ``r scale`` px (``scale`` default ``w``): normal = unit position, facing -z."""
    y, x = np.mgrid[:h, :w]
    scale = w if scale is None else scale
    xn = (x - (w - 1) / 2) / (r * scale)
    yn = (y - (h - 1) / 2) / (r * scale)
    rr = xn**2 + yn**2
    inside = rr < 0.95
    nz = -np.sqrt(np.clip(1 - rr, 0, None))
    n = np.stack([xn, yn, nz], -1) * inside[..., None]
    return n, inside


# --- RTV -------------------------------------------------------------------------------------------


def test_rtv_recovers_piecewise_constant_part():
    base, img = _piecewise()
    s = R.rtv_smooth(img)
    assert s.shape == img.shape and s.dtype == np.float32
    err_in = np.abs(img - base).mean()
    err_out = np.abs(s - base).mean()
    # texture amplitude 0.06 -> the structure is within a fifth of it on average
    assert err_out < 0.2 * err_in, (err_out, err_in)
    # the structure edge survives: the step between the two halves stays sharp
    mid = img.shape[1] // 2
    step = s[:, mid + 2 : mid + 6].mean() - s[:, mid - 6 : mid - 2].mean()
    assert step > 0.35
    # interior texture is flattened: row-wise oscillation well below the input's
    assert np.abs(np.diff(s[:, 4 : mid - 4], axis=1)).mean() < 0.1 * np.abs(np.diff(img[:, 4 : mid - 4], axis=1)).mean()


def test_rtv_energy_falls_over_iterations():
    _, img = _piecewise(seed=1)
    cfg = R.RTVConfig()
    energies = []
    R.rtv_smooth(img, cfg, callback=lambda k, s: energies.append(R.rtv_energy(s, img, cfg)))
    assert len(energies) == cfg.n_iter + 1
    assert all(b < a for a, b in zip(energies, energies[1:], strict=False)), energies
    assert energies[-1] < 0.5 * energies[0]


def test_rtv_solvers_agree():
    _, img = _piecewise(h=32, w=40, seed=2)
    s_cg = R.rtv_smooth(img, R.RTVConfig(rtol=1e-6))
    s_amg = R.rtv_smooth(img, R.RTVConfig(solver="amg", rtol=1e-6))
    np.testing.assert_allclose(s_cg, s_amg, atol=1e-4)


def test_rtv_zero_iterations_is_identity_and_constant_is_fixed_point():
    _, img = _piecewise(h=16, w=16)
    np.testing.assert_allclose(R.rtv_smooth(img, R.RTVConfig(n_iter=0)), img, atol=1e-6)
    flat = np.full((20, 24), 0.4)
    np.testing.assert_allclose(R.rtv_smooth(flat), flat, atol=1e-5)


@pytest.mark.parametrize(
    "image, match",
    [
        (np.zeros((8, 8, 3)), "2-D"),
        (np.zeros((1, 8)), "at least 2x2"),
        (np.full((8, 8), np.nan), "finite"),
    ],
)
def test_rtv_rejects_bad_images(image, match):
    with pytest.raises(ValueError, match=match):
        R.rtv_smooth(image)


@pytest.mark.parametrize(
    "kwargs, match",
    [({"lam": 0}, "lam"), ({"sigma": -1}, "sigma"), ({"n_iter": 1.5}, "n_iter"), ({"solver": "lu"}, "solver")],
)
def test_rtv_config_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        R.RTVConfig(**kwargs)


# --- SH-1 lighting ---------------------------------------------------------------------------------


@pytest.mark.parametrize("robust", [False, True])
def test_fit_sh1_exact_on_sphere(robust):
    n, inside = _sphere_normals()
    coeffs = np.array([2.0, 0.3, -0.5, 0.2])  # [Y00, Y1-1 (y), Y10 (z), Y11 (x)]
    s = np.where(inside, sh.eval_sh(coeffs, n), 0.0)
    got = R.fit_sh1(s, n, inside, robust=robust)
    np.testing.assert_allclose(got, coeffs, atol=1e-8)
    # shading_sh1 is eq. 6 in the same convention
    np.testing.assert_allclose(R.shading_sh1(got, n)[inside], s[inside], atol=1e-8)


def test_shading_sh1_is_affine_in_normal():
    c = np.array([1.0, 0.2, 0.3, 0.4])
    h0 = c[0] * 0.5 / np.sqrt(np.pi)
    k = np.sqrt(3 / (4 * np.pi))
    n = np.array([[[0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]])
    np.testing.assert_allclose(R.shading_sh1(c, n)[0], [h0 - k * 0.3, h0 + k * 0.4])
    with pytest.raises(ValueError, match=r"sh1 must have shape \(4,\)"):
        R.shading_sh1(np.ones(9), n)


# --- perspective normals ---------------------------------------------------------------------------


def test_depth_to_normals_known_answers():
    intr = Intrinsics(100.0, 110.0, 31.5, 23.5, 64, 48)
    np.testing.assert_allclose(R.depth_to_normals(np.full((48, 64), 2.0), intr)[10, 10], [0, 0, -1], atol=1e-12)
    # plane z = 2 + 0.5 x (x = (u - cx) z / fx): normal (0.5, 0, -1) / |.|, up to forward-difference bias
    u = np.arange(64)[None, :].repeat(48, 0)
    z = 2.0 / (1.0 - 0.5 * (u - intr.cx) / intr.fx)
    n = R.depth_to_normals(z, intr)
    np.testing.assert_allclose(n[20, 20], np.array([0.5, 0, -1]) / np.sqrt(1.25), atol=3e-3)


# --- depth refinement ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sphere_scene():
    from geo_relight.synthetic import make_sphere

    return make_sphere(width=128, height=96, seed=1, dim=False)


@pytest.fixture(scope="module")
def sphere_result(sphere_scene):
    sc = sphere_scene
    return R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics)


def test_refine_depth_shapes_and_mask(sphere_scene, sphere_result):
    sc, res = sphere_scene, sphere_result
    h, w = sc.depth.shape
    assert res.depth.shape == (h, w) and res.depth.dtype == np.float32
    assert res.normals.shape == (h, w, 3) and res.normals.dtype == np.float32
    for a in (res.structure, res.rho, res.beta):
        assert a.shape == (h, w) and np.all(np.isfinite(a))
    assert res.sh1.shape == (4,)
    assert np.all(res.depth[~sc.mask] == 0)
    assert np.all(res.depth[sc.mask] > 0)
    assert set(res.timings) >= {"rtv", "sh", "rho", "beta", "depth", "normals", "total"}


def test_refine_depth_lowers_normal_error_on_noisy_sphere(sphere_scene, sphere_result):
    sc, res = sphere_scene, sphere_result
    e_raw = angular_error_deg(res.normals_raw, sc.normals, sc.mask)
    e_ref = angular_error_deg(res.normals, sc.normals, sc.mask)
    assert e_ref < 0.75 * e_raw, (e_ref, e_raw)
    # depth itself gets closer to the truth
    m = sc.mask
    assert np.abs(res.depth - sc.depth_clean)[m].mean() < np.abs(sc.depth - sc.depth_clean)[m].mean()


def test_curved_surface_is_facet_free_and_the_shading_term_helps(sphere_scene, sphere_result):
    """On the sphere (ground truth by construction), the blended output normals follow the curvature and the
    shading term, with rho and beta estimated on those normals, lowers the error: refinement without it
    (data_scale 0) and the argmin normals of before 2026-12-14 are both worse."""
    from scipy import ndimage

    from geo_relight.metrics import normal_gradient_energy

    sc, res = sphere_scene, sphere_result
    sph = ndimage.binary_erosion((sc.geometry_ids == 1) & sc.mask, iterations=2)  # primitive 1 is the sphere
    kw = {"structure": res.structure}
    noshade = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics, R.RefineConfig(data_scale=0.0), **kw)
    argmin = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics,
                            R.RefineConfig(normal_blend=None, normal_window=16.0, data_scale=1.0,
                                           albedo_normals="depth"), **kw)
    e_true = normal_gradient_energy(sc.normals, sph)
    ratio = normal_gradient_energy(res.normals, sph) / e_true
    ratio_argmin = normal_gradient_energy(argmin.normals, sph) / e_true
    assert 0.5 < ratio < 2.0, ratio  # measured 1.53
    assert ratio_argmin > 4.0, ratio_argmin  # flat facets (measured 8.1)
    e_full = angular_error_deg(res.normals, sc.normals, sph)
    e_noshade = angular_error_deg(noshade.normals, sc.normals, sph)
    assert e_full < e_noshade, (e_full, e_noshade)  # measured 2.10 vs 2.27 degrees
    assert e_full < 0.6 * angular_error_deg(argmin.normals, sc.normals, sph)  # 4.88


def test_side_window_defaults_beat_the_bilateral_pca_path():
    # the defaults before 2026-12-13 (bilateral prefilter, Open3D PCA output normals) stay available and
    # are far worse in a room (creases, silhouettes; seed 4 is neither the tuning nor an evaluation seed)
    from geo_relight.synthetic import make_room_scene

    sc = make_room_scene(4, 160, 120)
    new = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics)
    old = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics,
                         R.RefineConfig(prefilter="bilateral", output_normals="pca"), structure=new.structure)
    e_new = angular_error_deg(new.normals, sc.normals, sc.mask)
    e_old = angular_error_deg(old.normals, sc.normals, sc.mask)
    assert e_new < 0.5 * e_old, (e_new, e_old)
    assert e_new < 0.5 * angular_error_deg(new.normals_raw, sc.normals, sc.mask)


def test_refine_depth_fills_holes_inside_mask(sphere_scene):
    sc = sphere_scene
    depth = sc.depth.copy()
    depth[40:46, 60:66] = 0.0  # a hole on the sphere
    mask = np.ones(depth.shape, bool)
    res = R.refine_depth(sc.rgb, depth, mask, sc.intrinsics, R.RefineConfig(n_outer=1))
    assert np.all(res.depth > 0)
    assert np.abs(res.depth[40:46, 60:66] - sc.depth_clean[40:46, 60:66]).max() < 0.03


def _corr(a, b, m):
    a = a[m] - a[m].mean()
    b = b[m] - b[m].mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


@pytest.fixture(scope="module")
def checker_plane():
    from geo_relight.synthetic import make_plane

    # 5 cm cells are ~4 px at 128x96: texture at RTV's scale (sigma = 3 px); much larger cells are structure
    return make_plane(1.5, width=128, height=96, checker=True, checker_size=0.05, seed=3, dim=True)


def test_no_texture_copy_on_checkerboard_plane(checker_plane):
    """The structure image removes the checker, so the depth does not learn it.

    A naive refinement that feeds the raw luma as the "structure" and forces a
    constant albedo (rho cannot absorb the checker: huge lambda_rho and a tau
    no edge reaches) must copy the texture; the RTV version must not.
    """
    sc = checker_plane
    m = sc.mask.copy()
    m[:6] = m[-6:] = False
    m[:, :6] = m[:, -6:] = False
    albedo = sc.albedo @ R.LUMA
    strong = R.RefineConfig(data_scale=1e2, lambda_rho=1e4, tau=10.0)  # shading term strong, rho ~ const
    res = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics, strong)
    luma = R.luminance(sc.rgb) / res.intensity_scale
    naive = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics, strong, structure=luma)
    c_rtv = _corr(res.depth - sc.depth_clean, albedo, m)
    c_naive = _corr(naive.depth - sc.depth_clean, albedo, m)
    assert abs(c_rtv) < 0.1, c_rtv
    assert abs(c_naive) > 2 * abs(c_rtv) + 0.2, (c_naive, c_rtv)
    assert angular_error_deg(res.normals, sc.normals, m) < angular_error_deg(naive.normals, sc.normals, m)
    # normal error, default config: refined not worse than the raw depth smoothed by the same prefilter
    dflt = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics)
    smoothed = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics, R.RefineConfig(n_outer=0),
                              structure=dflt.structure)
    e_ref = angular_error_deg(dflt.normals, sc.normals, m)
    e_smooth = angular_error_deg(smoothed.normals, sc.normals, m)
    assert e_ref <= e_smooth + 0.05, (e_ref, e_smooth)
    assert abs(_corr(dflt.depth - sc.depth_clean, albedo, m)) < 0.1


# --- errors ----------------------------------------------------------------------------------------


def _tiny_inputs():
    intr = Intrinsics(50.0, 50.0, 15.5, 11.5, 32, 24)
    rgb = np.full((24, 32, 3), 0.2, np.float32)
    depth = np.full((24, 32), 1.5, np.float32)
    return rgb, depth, np.ones((24, 32), bool), intr


@pytest.mark.parametrize(
    "which, value, exc, match",
    [
        ("rgb", np.zeros((24, 32)), ValueError, r"rgb must be \(H, W, 3\)"),
        ("depth", np.zeros((24, 32, 1)), ValueError, r"depth must be \(H, W\)"),
        ("depth", np.ones((20, 32)), ValueError, "rgb is 32x24 but depth is 32x20"),
        ("mask", np.ones((24, 31), bool), ValueError, "mask shape"),
        ("mask", np.ones((24, 32)), TypeError, "mask must be a bool"),
        ("intrinsics", (50, 50, 16, 12), TypeError, "Intrinsics"),
        ("intrinsics", Intrinsics(50.0, 50.0, 15.5, 11.5, 64, 48), ValueError, "intrinsics are for 64x48"),
        ("depth", np.zeros((24, 32)), ValueError, "at least 16 valid depth pixels"),
    ],
)
def test_refine_depth_rejects_bad_inputs(which, value, exc, match):
    args = dict(zip(("rgb", "depth", "mask", "intrinsics"), _tiny_inputs(), strict=True))
    args[which] = value
    with pytest.raises(exc, match=match):
        R.refine_depth(args["rgb"], args["depth"], args["mask"], args["intrinsics"])


@pytest.mark.parametrize(
    "kwargs, exc, match",
    [
        ({"sigma_s": 0}, ValueError, "sigma_s"),
        ({"lambda_d1": -1}, ValueError, "lambda_d1"),
        ({"lambda_d1": 0, "lambda_d2": 0}, ValueError, "singular"),
        ({"prefilter": "median"}, ValueError, "prefilter"),
        ({"output_normals": "jet"}, ValueError, "output_normals"),
        ({"albedo_normals": "pca"}, ValueError, "albedo_normals"),
        ({"normal_blend": 0.0}, ValueError, "normal_blend"),
        ({"normal_blend": float("inf")}, ValueError, "normal_blend"),
        ({"prefilter_window": 0}, ValueError, "prefilter_window"),
        ({"normal_window": float("nan")}, ValueError, "normal_window"),
        ({"normal_shading": -1.0}, ValueError, "normal_shading"),
        ({"normal_shading_r2": 2.0}, ValueError, "normal_shading_r2"),
        ({"normal_shading_sigma": 0.0}, ValueError, "normal_shading_sigma"),
        ({"n_outer": -1}, ValueError, "n_outer"),
        ({"rho_rtol": 0.0}, ValueError, "rho_rtol"),
        ({"rtv": {"lam": 1}}, TypeError, "RTVConfig"),
    ],
)
def test_refine_config_validation(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        R.RefineConfig(**kwargs)


def test_refine_depth_warns_when_most_depth_missing():
    rgb, depth, mask, intr = _tiny_inputs()
    depth = depth.copy()
    depth[:, 3:] = 0.0
    with pytest.warns(UserWarning, match="valid depth"):
        R.refine_depth(rgb, depth, mask, intr, R.RefineConfig(n_outer=1))


# --- depth-filter baselines (geo_relight.baselines, issue 3) ---------------------------------------


@pytest.mark.parametrize("name", ["guided_filter_depth", "joint_bilateral_depth"])
def test_depth_filter_baselines_fill_filter_remask(name):
    from geo_relight import baselines

    f = getattr(baselines, name)
    rng = np.random.default_rng(0)
    depth = np.full((40, 50), 1.5, np.float32)  # a constant-depth wall is a fixed point
    depth[10:14, 20:24] = 0.0  # hole inside the mask: filled
    mask = np.ones(depth.shape, bool)
    mask[:, :3] = False  # outside the mask: 0
    rgb = rng.random((40, 50, 3)).astype(np.float32)
    out = f(depth, mask, rgb)
    assert out.shape == depth.shape and out.dtype == np.float32
    assert np.all(out[:, :3] == 0)
    np.testing.assert_allclose(out[mask], 1.5, atol=1e-5)
    noisy = depth + np.float32(0.01) * rng.standard_normal(depth.shape).astype(np.float32)
    noisy[10:14, 20:24] = 0.0
    assert np.abs(f(noisy, mask, rgb) - 1.5)[mask].std() < np.abs(noisy - 1.5)[mask & (noisy > 0)].std()
    with pytest.raises(ValueError, match="rgb is 50x40 but depth is 49x40"):
        f(depth[:, :49], mask[:, :49], rgb)
    with pytest.raises(ValueError, match="no valid pixel"):
        f(np.zeros_like(depth), mask, rgb)


def test_depth_multigrid_solver_matches_jacobi(sphere_scene, sphere_result):
    """The V-cycle preconditioner of the depth solves (large grids by default) gives the Jacobi-CG depth."""
    sc = sphere_scene
    res = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics, R.RefineConfig(depth_solver="multigrid"))
    assert R.RefineConfig().depth_solver == "auto"
    d = np.abs(res.depth - sphere_result.depth)[sc.mask]
    assert d.max() < 1e-2 and d.mean() < 5e-4  # metres: both stop at rtol 1e-3 (a few mm at silhouettes)
    e_mg = angular_error_deg(res.normals, sc.normals, sc.mask)
    e_j = angular_error_deg(sphere_result.normals, sc.normals, sc.mask)
    assert abs(e_mg - e_j) < 0.1
    with pytest.raises(ValueError, match="depth_solver"):
        R.RefineConfig(depth_solver="amg")


# --- shading correction of the output normals (shading_normals) ------------------------------------


def _lit_sphere(h=96, w=128, r=0.4):
    """Orthographic sphere normals and a structure image that follows the local ratio model exactly."""
    n, inside = _sphere_normals(h, w, r, scale=h)
    s = np.where(inside, np.exp(-1.0 + n @ np.array([0.3, -0.4, -0.6])), 0.0)  # log S = a0 + a1 . N
    return n, s, np.where(inside, 1.5, 0.0), inside


def test_shading_normals_keeps_normals_that_explain_the_shading():
    n, s, depth, inside = _lit_sphere()
    out = R.shading_normals(s, n, depth, inside, weight=30.0, sigma=6.0)
    assert out.dtype == np.float32 and out.shape == n.shape
    assert np.all(out[~inside] == 0)
    ang = np.degrees(np.arccos(np.clip(np.sum(out * n, -1)[inside], -1, 1)))
    assert ang.max() < 0.1, ang.max()  # measured 0.017 degrees


def test_shading_normals_corrects_normals_toward_the_shading():
    """Normals perturbed at a scale below the window, the shading of the true ones: the error falls."""
    from scipy import ndimage

    n, s, depth, inside = _lit_sphere()
    yy, xx = np.mgrid[: n.shape[0], : n.shape[1]]
    t1 = np.cross(n, [0.0, 0.0, 1.0])
    t1 /= np.maximum(np.linalg.norm(t1, axis=-1, keepdims=True), 1e-9)
    pert = n + 0.06 * np.sin(2 * np.pi * xx / 9)[..., None] * t1 + 0.06 * np.cos(2 * np.pi * yy / 11)[..., None] * (
        np.cross(n, t1))
    pert = np.where(inside[..., None], pert / np.maximum(np.linalg.norm(pert, axis=-1, keepdims=True), 1e-9), 0.0)
    m = ndimage.binary_erosion(inside, iterations=4)
    e_in = angular_error_deg(pert, n, m)
    e_out = angular_error_deg(R.shading_normals(s, pert, depth, inside, weight=30.0, sigma=6.0), n, m)
    assert e_out < 0.8 * e_in, (e_out, e_in)  # measured 2.36 vs 3.29 degrees (one direction per pixel is seen)


def test_shading_normals_in_refinement_no_texture_copy_and_sphere_gain(checker_plane, sphere_scene, sphere_result):
    """On the checkerboard plane the option leaves the RTV path's normals as they are (a raw-luma structure
    image would make it copy the checker); on the sphere scene it lowers the sphere's error."""
    from scipy import ndimage

    sc = checker_plane
    on = R.RefineConfig(normal_shading=30.0)
    base = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics)
    res = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics, on, structure=base.structure)
    change = np.degrees(np.arccos(np.clip(np.sum(base.normals * res.normals, -1)[sc.mask], -1, 1)))
    assert change.max() < 0.2, change.max()  # measured 0.02
    naive = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics, on,
                           structure=R.luminance(sc.rgb) / base.intensity_scale)
    e_naive = angular_error_deg(naive.normals, sc.normals, sc.mask)
    assert e_naive > angular_error_deg(res.normals, sc.normals, sc.mask) + 0.1, e_naive  # 1.52 vs 1.23
    sc, dflt = sphere_scene, sphere_result
    sph = ndimage.binary_erosion((sc.geometry_ids == 1) & sc.mask, iterations=2)
    res = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics, on, structure=dflt.structure)
    e_on, e_off = angular_error_deg(res.normals, sc.normals, sph), angular_error_deg(dflt.normals, sc.normals, sph)
    assert e_on < e_off - 0.05, (e_on, e_off)  # measured 1.89 vs 2.10 degrees


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"weight": 0.0}, "weight must be finite and > 0"),
        ({"sigma": -1.0}, "sigma must be finite and > 0"),
        ({"min_r2": 1.5}, r"min_r2 must be in \[0, 1\]"),
    ],
)
def test_shading_normals_rejects_bad_parameters(kwargs, match):
    n, s, depth, inside = _lit_sphere(24, 32)
    with pytest.raises(ValueError, match=match):
        R.shading_normals(s, n, depth, inside, **kwargs)
    with pytest.raises(ValueError, match="normals must have shape"):
        R.shading_normals(s, n[:, :-1], depth, inside)
    with pytest.raises(ValueError, match="valid must be a bool array"):
        R.shading_normals(s, n, depth, inside.astype(float))


def test_albedo_solve_tolerance_is_its_own():
    """``rho_rtol`` sets the rho solve's tolerance only: a tight one gives the same albedo to within it."""
    rng = np.random.default_rng(2)
    h, w = 40, 50
    s = np.clip(0.5 + 0.1 * rng.standard_normal((h, w)), 0.05, None)
    s[:, 25:] *= 2.0  # an albedo edge
    hh = np.full((h, w), 0.8)
    depth = np.full((h, w), 1500.0)
    valid = np.ones((h, w), bool)
    loose = R.estimate_albedo(s, hh, depth, valid, R.RefineConfig(rho_rtol=1e-2))
    tight = R.estimate_albedo(s, hh, depth, valid, R.RefineConfig(rho_rtol=1e-8))
    assert np.abs(loose - tight).max() < 0.05 * np.abs(tight).max()
    assert np.all(np.isfinite(loose)) and abs(np.median(tight[:, 30:]) / np.median(tight[:, :20]) - 2.0) < 0.2


def test_albedo_two_grid_continuation_reaches_the_same_solution(caplog):
    """A rho solve still short of ``rho_rtol`` after ``rho_two_grid_after`` Jacobi-CG steps goes on two-grid."""
    import logging

    rng = np.random.default_rng(3)
    h, w = 48, 60
    s = np.clip(0.5 + 0.05 * rng.standard_normal((h, w)), 0.05, None)
    s[:, 30:] *= 2.0
    hh = np.full((h, w), 0.05)  # a dim surface: weak data term, a stiff smoothness system
    depth = np.full((h, w), 1500.0)
    valid = np.ones((h, w), bool)
    cfg = dict(rho_rtol=1e-6, lambda_rho=10.0)
    r = R._graph_operator(R._pair_weights(s, depth, valid, R.RefineConfig(**cfg)), h, w)
    from scipy.sparse.linalg import spsolve

    exact = spsolve((sp.diags((hh**2).ravel()) + 10.0 * (r.T @ r)).tocsc(), (hh * s).ravel()).reshape(h, w)
    jacobi = R.estimate_albedo(s, hh, depth, valid, R.RefineConfig(**cfg, rho_two_grid_after=500))
    with caplog.at_level(logging.DEBUG, logger="geo_relight.refine"):
        switched = R.estimate_albedo(s, hh, depth, valid, R.RefineConfig(**cfg, rho_two_grid_after=3))
        from_start = R.estimate_albedo(s, hh, depth, valid, R.RefineConfig(**cfg, rho_two_grid_after=0))
    assert any("rho (two-grid)" in m for m in caplog.messages)
    for got in (switched, from_start):
        assert np.abs(got - exact).max() < 1e-3 * np.abs(exact).max()
    assert np.abs(jacobi - exact).max() > 1e-3 * np.abs(exact).max()  # 500 Jacobi-CG steps fall short here
    with pytest.raises(ValueError, match="rho_two_grid_after"):
        R.RefineConfig(rho_two_grid_after=-1)


# --- confidence of the depth update's shading term (RefineConfig.data_confidence) ------------------


def test_data_confidence_high_where_the_local_model_explains_the_shading_low_on_texture():
    """An untextured sphere whose ``log S`` is exactly ``a0 + a1 . N``: confidence ~1; the same sphere
    with an albedo texture multiplied in: the confidence fades with the texture's strength."""
    from scipy import ndimage

    n, s, depth, inside = _lit_sphere()
    cfg = R.RefineConfig(data_confidence=0.05)
    m = ndimage.binary_erosion(inside, iterations=3)
    c = R._data_confidence(s, n, depth * 1000.0, inside, cfg)
    assert c.shape == s.shape and np.all((c >= 0) & (c <= 1))
    assert c[m].mean() > 0.9, c[m].mean()  # measured 0.965
    yy, xx = np.mgrid[: s.shape[0], : s.shape[1]]
    means = []
    for amp in (0.1, 0.3):
        alb = 1.0 + amp * np.sin(2 * np.pi * xx / 24) * np.sin(2 * np.pi * yy / 24)
        means.append(R._data_confidence(s * alb, n, depth * 1000.0, inside, cfg)[m].mean())
    assert means[0] < c[m].mean() - 0.05 and means[1] < 0.3, means  # measured 0.84, 0.15
    fine = 1.0 + 0.3 * np.sin(2 * np.pi * xx / 12) * np.sin(2 * np.pi * yy / 12)
    assert R._data_confidence(s * fine, n, depth * 1000.0, inside, cfg)[m].max() < 0.05  # all albedo edges: 0


def test_data_confidence_stops_texture_copy_and_keeps_the_sphere_gain(checker_plane, sphere_scene, sphere_result):
    """Fed the raw luma (checker left in ``S``), a heavy shading term copies the checker into the normals;
    with the confidence it does not. On the RTV path the plane is unchanged, and the sphere gains."""
    from scipy import ndimage

    sc = checker_plane
    on = R.RefineConfig(data_confidence=0.05, data_scale=80.0)
    base = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics)
    res = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics, on, structure=base.structure)
    e_rtv = angular_error_deg(res.normals, sc.normals, sc.mask)
    assert abs(e_rtv - angular_error_deg(base.normals, sc.normals, sc.mask)) < 0.05  # measured equal
    luma = R.luminance(sc.rgb) / base.intensity_scale
    heavy = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics, R.RefineConfig(data_scale=80.0), structure=luma)
    naive = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics, on, structure=luma)
    e_heavy = angular_error_deg(heavy.normals, sc.normals, sc.mask)
    e_naive = angular_error_deg(naive.normals, sc.normals, sc.mask)
    assert e_heavy > e_rtv + 0.5 and e_naive < e_rtv + 0.1, (e_heavy, e_naive, e_rtv)  # 2.19, 1.23, 1.23
    sc, dflt = sphere_scene, sphere_result
    sph = ndimage.binary_erosion((sc.geometry_ids == 1) & sc.mask, iterations=2)
    off = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics, R.RefineConfig(data_scale=0.0),
                         structure=dflt.structure)
    res = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics, on, structure=dflt.structure)
    e_on, e_off = angular_error_deg(res.normals, sc.normals, sph), angular_error_deg(off.normals, sc.normals, sph)
    assert e_on < e_off - 0.1, (e_on, e_off)  # measured 2.07 vs 2.27 degrees (the default: 2.12)


@pytest.mark.parametrize("kwargs, match", [({"data_confidence": -0.1}, "data_confidence must be finite and >= 0"),
                                           ({"data_confidence_sigma": 0.0}, "data_confidence_sigma must be finite")])
def test_data_confidence_rejects_bad_config(kwargs, match):
    with pytest.raises(ValueError, match=match):
        R.RefineConfig(**kwargs)


# --- the local shading fit on a coarse grid (RefineConfig.local_fit_grid) ------------------------------


def test_local_shading_fit_on_a_coarse_grid_agrees_with_the_full_fit():
    """The exact model ``log S = a0 + a1 . N`` on a 240x320 sphere (12 px window, the one used at 640x480):
    solved on grids 2 and 3 times coarser, the fit gives the full-resolution fit's ``(a0, a1)`` (the true one
    up to the 1e-6 ridge's shrinkage, 2.5e-3 at most here), a near-zero residual and full cover inside the
    sphere; along the silhouette, where the window is cut, the cover agrees with the full fit's."""
    from scipy import ndimage

    n, s, depth, inside = _lit_sphere(240, 320)
    truth = np.array([-1.0, 0.3, -0.4, -0.6])
    full = R._local_shading_fit(s, n, depth, inside, 12.0, 0.03)
    core = ndimage.binary_erosion(inside, iterations=40)
    band = inside & ~ndimage.binary_erosion(inside, iterations=6)
    assert np.abs(full[1][core] - truth).max() < 5e-3
    for f in (2, 3):
        fit = R._local_shading_fit(s, n, depth, inside, 12.0, 0.03, coarse=f, coarse_solve=True)
        assert fit[3].tolist() == full[3].tolist()  # the same gate
        assert np.abs(fit[1][core] - full[1][core]).max() < 1e-4  # measured 1.3e-5 (grid 2), 3.2e-5 (grid 3)
        assert np.nanmax(fit[4][core]) < 1e-8 and fit[5][core].min() > 0.99  # measured 1.8e-9, 0.997 (as full)
        assert np.all(np.isfinite(fit[4][inside])) and np.all(np.isnan(fit[4][~inside]))
        band_diff = np.abs(fit[5][band] - full[5][band]).mean()
        assert band_diff < 2e-3, band_diff  # measured 4e-5 (grid 2), 1.4e-4 (grid 3)
    with pytest.raises(ValueError, match="prior"):
        R._local_shading_fit(s, n, depth, inside, 12.0, 0.03, prior=(0.1, np.zeros(n.shape)), coarse=2,
                             coarse_solve=True)


def test_shading_normals_on_a_coarse_grid():
    """``coarse=2`` keeps the normals that explain the shading, as ``coarse=1`` does."""
    n, s, depth, inside = _lit_sphere(240, 320)
    out = R.shading_normals(s, n, depth, inside, weight=30.0, sigma=12.0, coarse=2)
    ang = np.degrees(np.arccos(np.clip(np.sum(out * n, -1)[inside], -1, 1)))
    assert ang.max() < 0.1, ang.max()  # measured 0.018 degrees (coarse=1: 0.018)
    with pytest.raises(ValueError, match="coarse must be an int"):
        R.shading_normals(s, n, depth, inside, coarse=0)


@pytest.mark.parametrize("grid", [0, 1.5, True, "2"])
def test_local_fit_grid_rejects_bad_values(grid):
    with pytest.raises(ValueError, match="local_fit_grid"):
        R.RefineConfig(local_fit_grid=grid)


def test_local_fit_grid_is_the_fits_grid():
    """``None``: ``max(1, sigma // 6)`` (2 for the 12 px windows at 640, 1 at 128 wide); an int: that grid."""
    assert R._fit_grid(R.RefineConfig(), 12.0) == 2
    assert R._fit_grid(R.RefineConfig(), 2.4) == 1
    assert R._fit_grid(R.RefineConfig(local_fit_grid=1), 12.0) == 1
    assert R._fit_grid(R.RefineConfig(local_fit_grid=3), 2.4) == 3


# --- local lighting of the depth update's shading term (RefineConfig.data_lighting) ----------------


def test_depth_step_per_pixel_lighting_equals_the_global_one_when_constant():
    """The per-pixel path of the depth step (h0 (H, W), h1 (H, W, 3)) with every pixel's lighting equal to
    the global SH-1 gives the global step (the default path, unchanged)."""
    h, w = 24, 32
    intr = Intrinsics(fx=30.0, fy=30.0, cx=(w - 1) / 2, cy=(h - 1) / 2, width=w, height=h)
    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[:h, :w]
    z0 = 1500.0 + 20.0 * np.sin(xx / 5.0) + 10.0 * np.cos(yy / 4.0) + rng.normal(0, 1.0, (h, w))
    rho = 0.8 + 0.1 * rng.random((h, w))
    beta = 0.01 * rng.standard_normal((h, w))
    s = 0.5 + 0.05 * rng.standard_normal((h, w))
    h0, h1 = 0.4, np.array([0.1, -0.2, -0.3])
    cfg = R.RefineConfig()
    ltl = R._laplacian_5pt(h, w).T @ R._laplacian_5pt(h, w)
    cx, cy = R._diff_ops(h, w)
    dw = np.full((h, w), 20.0)
    z_g, _ = R._depth_step(z0, z0, rho, beta, s, h0, h1, dw, intr, cfg, ltl.tocsr(), cx, cy)
    z_p, _ = R._depth_step(z0, z0, rho, beta, s, np.full((h, w), h0), np.broadcast_to(h1, (h, w, 3)).copy(), dw,
                           intr, cfg, ltl.tocsr(), cx, cy)
    assert np.abs(z_g - z0).max() > 0.1  # the step does something
    np.testing.assert_allclose(z_p, z_g, rtol=0, atol=1e-6 * np.abs(z_g).max())


def test_local_lighting_recovers_the_local_light_direction():
    """A sphere whose ``log S`` is exactly ``a0 + a1 . N`` and a global SH-1 with another light direction:
    the depth update's linearised shading follows ``a1`` (``h1 = S a1``, anchored at ``rho H + beta = S``);
    with a huge ridge it is the global direction again."""
    from scipy import ndimage

    n, s, depth, inside = _lit_sphere()
    a1 = np.array([0.3, -0.4, -0.6])
    h0, h1 = 0.5, np.array([-0.2, 0.1, -0.3])  # not parallel to a1
    hg = h0 + n @ h1
    rho = np.where(inside, s / hg, 1.0)  # rho H(N0) + beta = S, as eq. (10) gives it nearly
    beta = np.zeros_like(s)
    m = ndimage.binary_erosion(inside, iterations=3)
    cfg = R.RefineConfig(data_lighting="local", data_lighting_sigma=60.0, data_lighting_ridge=1e-6)
    r_l, b_l, h0_l, h1_l = R._local_lighting(s, n, depth * 1000.0, inside, rho, beta, h0, h1, cfg)
    assert h1_l.shape == n.shape and h0_l.shape == s.shape
    np.testing.assert_allclose(r_l[m], 1.0)
    np.testing.assert_allclose(b_l[m], 0.0)
    np.testing.assert_allclose(h1_l[m], s[m, None] * a1, rtol=2e-3, atol=1e-6)  # measured 7e-4 (the ridges)
    np.testing.assert_allclose(h0_l[m] + np.sum(h1_l[m] * n[m], -1), s[m], rtol=1e-6)  # the anchor: S at N0
    stiff = R.RefineConfig(data_lighting="local", data_lighting_sigma=60.0, data_lighting_ridge=1e6)
    _, _, _, h1_g = R._local_lighting(s, n, depth * 1000.0, inside, rho, beta, h0, h1, stiff)
    np.testing.assert_allclose(h1_g[m], s[m, None] * h1 / hg[m, None], rtol=1e-3, atol=1e-6)
    # off the fitted surface (no valid pixels) the global model stays
    assert np.all(h1_l[~inside] == h1) and np.all(r_l[~inside] == rho[~inside])


def test_data_lighting_local_runs_and_default_is_global(sphere_scene, sphere_result):
    sc, dflt = sphere_scene, sphere_result
    assert R.RefineConfig().data_lighting == "global"
    res = R.refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics, R.RefineConfig(data_lighting="local"),
                         structure=dflt.structure)
    assert res.normals.shape == dflt.normals.shape and np.all(np.isfinite(res.depth))
    assert angular_error_deg(res.normals, sc.normals, sc.mask) < angular_error_deg(dflt.normals_raw, sc.normals,
                                                                                    sc.mask)


@pytest.mark.parametrize("kwargs, match", [({"data_lighting": "sh2"}, "data_lighting must be 'global' or 'local'"),
                                           ({"data_lighting_sigma": 0.0}, "data_lighting_sigma must be finite"),
                                           ({"data_lighting_ridge": -1.0}, "data_lighting_ridge must be finite")])
def test_data_lighting_rejects_bad_config(kwargs, match):
    with pytest.raises(ValueError, match=match):
        R.RefineConfig(**kwargs)
