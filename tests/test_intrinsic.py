"""Tests of geo_relight.intrinsic (§3.2) and the Retinex baseline.

Ground truth is built by construction: a sphere in front of a wall, both with
piecewise-constant albedo, lit by a distant light plus ambient, so the true
shading is ``0.2 + max(0, -n . l)`` and the image is ``albedo * shading``.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp
from scipy import ndimage

from geo_relight.baselines import retinex
from geo_relight.camera import Intrinsics
from geo_relight.geometry import estimate_normals
from geo_relight.intrinsic import (
    IntrinsicConfig,
    IntrinsicResult,
    decompose,
    estimate_room_light,
    lle_weights,
    reconstruction_error,
)
from geo_relight.metrics import si_mse
from geo_relight.synthetic import make_room_scene


def _rays(h, w):
    k = Intrinsics(fx=0.9 * w, fy=0.9 * w, cx=w / 2 - 0.5, cy=h / 2 - 0.5, width=w, height=h)
    u = np.arange(w)[None, :]
    v = np.arange(h)[:, None]
    d = np.stack(np.broadcast_arrays((u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones((h, w))), -1)
    return k, d / np.linalg.norm(d, axis=-1, keepdims=True)


#: Analytic scenes have exact normals, so LLE can use Roweis & Saul's small regulariser (1e-3 of the
#: Gram trace) and reproduce the normal-linear shading; the defaults (0.1, gamma_s 30) are tuned for
#: noisy sensor normals, whose nearly singular Gram matrices give unstable weights. With exact
#: geometry C_B is trustworthy, so its waiver of the intensity similarity is switched on (cb_waive),
#: and the CG tolerance is tightened so that solver stopping does not blur the comparisons.
EXACT = IntrinsicConfig(lle_reg=1e-3, gamma_s=4.0, cb_waive=1.0, tol=1e-5)
#: The sphere-wall scene's distant light casts no shadow (its shading is ``0.2 + max(0, -n . l)`` everywhere),
#: so the fit's directional light, whose shadows are ray cast through the depth mesh, is the wrong model there:
#: it darkens the wall behind the sphere (reflectance si-MSE / input 0.57 with it, 0.23 without; 40x52).
NO_SHADOW_SCENE = replace(EXACT, room_light_kinds=("point",))


def sphere_wall_scene(h=60, w=80, noise=0.0, seed=0):
    """Sphere (radius 0.6 m at z = 2 m) before a wall at z = 3 m; returns inputs and truth."""
    k, dn = _rays(h, w)
    c, r = np.array([0.0, 0.0, 2.0]), 0.6
    b = dn @ c
    disc = b * b - (c @ c - r * r)
    t_s = np.where(disc > 0, b - np.sqrt(np.maximum(disc, 0)), np.inf)
    t_w = 3.0 / dn[..., 2]
    on_s = t_s < t_w
    p = dn * np.minimum(t_s, t_w)[..., None]
    n = np.where(on_s[..., None], (p - c) / r, np.array([0.0, 0.0, -1.0]))
    light = np.array([0.5, -0.7, 0.5])
    light /= np.linalg.norm(light)  # direction the light travels; n . (-l) lights camera-facing surfaces
    shading = 0.2 + np.maximum(0.0, -(n @ light))
    albedo = np.ones((h, w, 3)) * [0.7, 0.6, 0.5]
    u = np.arange(w)[None, :]
    v = np.arange(h)[:, None]
    checker = ((u // 10 + v // 10) % 2).astype(bool) & ~on_s
    albedo[checker] = [0.3, 0.5, 0.7]
    stripe = on_s & (np.floor((p[..., 1] - c[1]) / 0.15) % 2).astype(bool)
    albedo[stripe] = [0.8, 0.3, 0.3]
    rgb = 0.3 * albedo * shading[..., None]
    if noise:
        rgb = rgb + np.random.default_rng(seed).normal(0.0, noise, rgb.shape)
    rgb = np.clip(rgb, 0.0, None).astype(np.float32)
    mask = np.ones((h, w), bool)
    return rgb, p[..., 2].astype(np.float32), mask, n.astype(np.float32), k, albedo, shading


@pytest.fixture(scope="module")
def sphere_result():
    rgb, depth, mask, n, k, albedo, shading = sphere_wall_scene()
    return decompose(rgb, depth, mask, n, k, EXACT), (rgb, albedo, shading, mask)


def test_shapes_dtypes_ranges(sphere_result):
    res, (rgb, *_rest) = sphere_result
    assert isinstance(res, IntrinsicResult)
    h, w = rgb.shape[:2]
    assert res.reflectance.shape == (h, w, 3) and res.reflectance.dtype == np.float32
    for a in (res.shading, res.shadow, res.confidence):
        assert a.shape == (h, w) and a.dtype == np.float32
    for a in (res.reflectance, res.shading, res.shadow):
        assert np.all(np.isfinite(a)) and np.all(a > 0)
    assert 0.0 <= res.confidence.min() and res.confidence.max() <= 1.0
    assert res.lle_fraction == 1.0
    assert isinstance(res.reconstruction_error, float)


def test_piecewise_albedo_separates(sphere_result):
    res, (rgb, albedo, shading, mask) = sphere_result
    # The input image as albedo is the trivial answer: we must beat it by far.
    base_r = si_mse(rgb, albedo, mask)
    base_s = si_mse(np.ones_like(shading), shading, mask)
    assert si_mse(res.reflectance, albedo, mask) < 0.2 * base_r
    assert si_mse(res.shading * res.shadow, shading, mask) < 0.2 * base_s


def test_reconstructs_input(sphere_result):
    res, (rgb, _a, _s, mask) = sphere_result
    rec = res.reflectance * (res.shading * res.shadow)[..., None]
    # soft data term (eq. 12): the residual is what the smoothness terms could not explain
    assert res.reconstruction_error < 0.05
    assert res.reconstruction_error == pytest.approx(reconstruction_error(rgb, res.reflectance, res.shading,
                                                                          res.shadow, mask), rel=1e-5)
    assert np.corrcoef(rec.ravel(), rgb.ravel())[0, 1] > 0.99


def test_scale_equivariant():
    rgb, depth, mask, n, k, *_ = sphere_wall_scene(40, 52)
    a = decompose(rgb, depth, mask, n, k, EXACT)
    b = decompose(4.0 * rgb, depth, mask, n, k, EXACT)
    # R is normalised to a fixed white level, so it is unchanged; S takes the factor 4. Exact in
    # exact arithmetic; 2 % here because the float32 CG stops at rtol 1e-4 and the log shift of the
    # input changes the right-hand side, so the two solves stop at different iterates.
    np.testing.assert_allclose(b.reflectance, a.reflectance, rtol=2e-2, atol=1e-4)
    np.testing.assert_allclose(b.shading * b.shadow, 4.0 * a.shading * a.shadow, rtol=2e-2)


def test_textured_plane_shading_stays_smooth():
    h, w = 48, 64
    k, dn = _rays(h, w)
    depth = np.full((h, w), 2.0, np.float32)  # fronto-parallel plane z = 2 m
    n = np.zeros((h, w, 3), np.float32)
    n[..., 2] = -1.0
    rng = np.random.default_rng(3)
    # random blocky texture (4x4 px blocks), same hue family: only intensity varies
    tex = np.kron(rng.uniform(0.3, 0.9, (h // 4, w // 4)), np.ones((4, 4)))
    albedo = tex[..., None] * np.array([0.8, 0.7, 0.6])
    shading = np.linspace(0.6, 1.0, w)[None, :] * np.ones((h, 1))  # smooth ramp
    rgb = (0.3 * albedo * shading[..., None]).astype(np.float32)
    mask = np.ones((h, w), bool)
    res = decompose(rgb, depth, mask, n, k, EXACT)
    sh = res.shading * res.shadow
    # The texture must go to R: the estimated shading stays close to the ramp, far smoother than the image.
    assert si_mse(sh, shading) < 0.05 * si_mse(rgb.mean(axis=2), shading)
    assert si_mse(res.reflectance, albedo) < 0.1 * si_mse(rgb, albedo)


def test_invalid_depth_pixels_get_values():
    rgb, depth, mask, n, k, albedo, shading = sphere_wall_scene(40, 52)
    hole = np.zeros_like(mask)
    hole[10:20, 5:15] = True
    mask2 = mask & ~hole
    depth2 = np.where(mask2, depth, 0).astype(np.float32)
    n2 = np.where(mask2[..., None], n, 0).astype(np.float32)
    res = decompose(rgb, depth2, mask2, n2, k, NO_SHADOW_SCENE)
    assert res.lle_fraction == pytest.approx(mask2.mean())
    assert np.all(np.isfinite(res.reflectance[hole])) and np.all(res.shading[hole] > 0)
    assert si_mse(res.reflectance, albedo) < 0.5 * si_mse(rgb, albedo)


def test_silhouette_holes_filled_from_nearest_surface():
    # Kinect-like: no depth on a 4-px band around the sphere's silhouette. Image-space averaging
    # there (fill_geometry off) ties the sphere's shading to the wall's; the nearest-surface fill
    # keeps the occlusion edge. Measured (60x80): reflectance si-MSE 0.044 off, 0.0028 on, input 0.022.
    rgb, depth, mask, n, k, albedo, shading = sphere_wall_scene()
    on_s = n[..., 2] > -0.999
    band = ndimage.binary_dilation(on_s, iterations=2) & ~ndimage.binary_erosion(on_s, iterations=2)
    mask2 = mask & ~band
    depth2 = np.where(mask2, depth, 0).astype(np.float32)
    n2 = np.where(mask2[..., None], n, 0).astype(np.float32)
    # without the room-light guide, which would mask what the fill does
    plain = replace(EXACT, room_light=False)
    on = decompose(rgb, depth2, mask2, n2, k, plain)
    off = decompose(rgb, depth2, mask2, n2, k, replace(plain, fill_geometry=False))
    e_in, e_on, e_off = (si_mse(x, albedo) for x in (rgb, on.reflectance, off.reflectance))
    assert on.lle_fraction == pytest.approx(mask2.mean())
    assert e_on < 0.25 * e_in
    assert e_on < 0.2 * e_off


def test_structure_image_accepted():
    rgb, depth, mask, n, k, albedo, _s = sphere_wall_scene(40, 52)
    gray = rgb @ np.array([0.299, 0.587, 0.114], np.float32)  # an (H, W) structure layer
    for structure in (rgb, gray):
        res = decompose(rgb, depth, mask, n, k, NO_SHADOW_SCENE, structure=structure)
        assert np.all(np.isfinite(res.reflectance))
        assert si_mse(res.reflectance, albedo) < 0.5 * si_mse(rgb, albedo)


def _sphere_points(m=2000, seed=0):
    # Fibonacci sphere, radius 0.5 m at z = 2 m: the true normal is the unit offset from the centre
    i = np.arange(m) + 0.5
    phi = np.arccos(1 - 2 * i / m)
    theta = np.pi * (1 + 5**0.5) * i
    nrm = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)
    return np.array([0.0, 0.0, 2.0]) + 0.5 * nrm, nrm


def test_lle_weights_reproduce_normals():
    pts, nrm = _sphere_points()
    w = lle_weights(pts, nrm, k=8, reg=1e-3, normal_scale=0.05)
    assert sp.issparse(w) and w.format == "csr" and w.shape == (len(pts), len(pts))
    np.testing.assert_allclose(np.asarray(w.sum(axis=1)).ravel(), 1.0, atol=1e-10)
    assert np.all(w.diagonal() == 0)  # a point is never its own neighbour
    assert np.all(np.diff(w.indptr) == 8)
    err = np.linalg.norm(nrm - w @ nrm, axis=1)
    spacing = np.sqrt(4 * np.pi / len(pts))  # mean angular spacing of the normals
    # not exact: the Tikhonov term (reg * trace) biases the weights toward the plain average
    assert err.mean() < 0.1 * spacing


def test_lle_weights_plane_are_uniform():
    g = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0)), -1).reshape(-1, 2) * 0.01
    pts = np.concatenate([g, np.full((100, 1), 2.0)], 1)
    nrm = np.tile([0.0, 0.0, -1.0], (100, 1))
    w = lle_weights(pts, nrm, k=4, reg=1e-3, normal_scale=0.05)
    np.testing.assert_allclose(w.data, 0.25)  # Gram = 0: the regulariser gives the plain average


def test_config_validation():
    with pytest.raises(ValueError, match="lambda_s"):
        IntrinsicConfig(lambda_s=0)
    with pytest.raises(ValueError, match="lle_k"):
        IntrinsicConfig(lle_k=1)
    with pytest.raises(ValueError, match="tau_b"):
        IntrinsicConfig(tau_b=2.0)
    with pytest.raises(ValueError, match="beta_r"):
        IntrinsicConfig(beta_r=-1.0)
    with pytest.raises(ValueError, match="aperture_em"):
        IntrinsicConfig(aperture_em=-1)
    with pytest.raises(ValueError, match="aperture_fill"):
        IntrinsicConfig(aperture_fill=2.0)


def test_decompose_errors():
    rgb, depth, mask, n, k, *_ = sphere_wall_scene(20, 24)
    with pytest.raises(ValueError, match=r"rgb must be \(H, W, 3\)"):
        decompose(rgb[..., 0], depth, mask, n, k)
    with pytest.raises(ValueError, match="depth must be"):
        decompose(rgb, depth[:-1], mask, n, k)
    with pytest.raises(TypeError, match="mask must be a bool"):
        decompose(rgb, depth, mask.astype(np.uint8), n, k)
    with pytest.raises(ValueError, match="normals must be"):
        decompose(rgb, depth, mask, n[..., :2], k)
    with pytest.raises(ValueError, match="intrinsics are for"):
        decompose(rgb, depth, mask, n, k.scaled(48, 40))
    with pytest.raises(ValueError, match=">= 0"):
        decompose(-rgb - 1, depth, mask, n, k)
    with pytest.raises(ValueError, match="black"):
        decompose(np.zeros_like(rgb), depth, mask, n, k)
    with pytest.raises(ValueError, match="structure must be"):
        decompose(rgb, depth, mask, n, k, structure=np.ones((3, 3)))
    with pytest.raises(TypeError, match="IntrinsicConfig"):
        decompose(rgb, depth, mask, n, k, config={"lambda_s": 1})


def test_lle_weights_errors():
    pts, nrm = _sphere_points(20)
    with pytest.raises(ValueError, match="points must be"):
        lle_weights(pts[:, :2], nrm, k=4, reg=1e-3, normal_scale=0.05)
    with pytest.raises(ValueError, match="normals must have the shape"):
        lle_weights(pts, nrm[:5], k=4, reg=1e-3, normal_scale=0.05)
    with pytest.raises(ValueError, match="more than k"):
        lle_weights(pts, nrm, k=25, reg=1e-3, normal_scale=0.05)


def test_retinex_baseline():
    rgb, *_ , albedo, shading = sphere_wall_scene(40, 52)
    refl, shd = retinex(rgb, None, sigma=5.0)
    assert refl.shape == rgb.shape and shd.shape == rgb.shape[:2]
    assert refl.dtype == np.float32 and shd.dtype == np.float32
    np.testing.assert_allclose(refl * shd[..., None], rgb, rtol=1e-4, atol=1e-7)
    # a constant image has constant shading and reflectance
    r0, s0 = retinex(np.full((16, 16, 3), 0.2, np.float32))
    np.testing.assert_allclose(s0, s0[0, 0], rtol=1e-5)
    with pytest.raises(ValueError, match="sigma"):
        retinex(rgb, None, sigma=0)
    with pytest.raises(ValueError, match="mask shape"):
        retinex(rgb, np.ones((3, 3), bool))


def corner_scene(h=64, w=96, angle=35.0):
    """Concave corner (two planes meeting at x = 0, z = 2.5 m) with the same checker albedo on both.

    A distant light makes the right plane 3.5x brighter than the left one: the step at the crease
    is pure shading, and the normals are the only cue for it.
    """
    k, dn = _rays(h, w)
    t = np.tan(np.radians(angle))
    left = dn[..., 0] < 0
    z = 2.5 / (1 - np.where(left, 1.0, -1.0) * dn[..., 0] / dn[..., 2] * t)
    n = np.where(left[..., None], [t, 0.0, -1.0], [-t, 0.0, -1.0]) / np.hypot(t, 1.0)
    light = np.array([0.7, 0.1, 0.7])
    light /= np.linalg.norm(light)
    shading = 0.15 + np.maximum(0.0, -(n @ light))
    u = np.arange(w)[None, :]
    v = np.arange(h)[:, None]
    odd = ((u // 8 + v // 8) % 2).astype(bool)
    albedo = np.where(odd[..., None], [0.6, 0.5, 0.4], [0.3, 0.45, 0.6])
    rgb = (0.3 * albedo * shading[..., None]).astype(np.float32)
    return rgb, z.astype(np.float32), np.ones((h, w), bool), n.astype(np.float32), k, albedo, shading, left


def _side_ratio(res, albedo, left):
    """Mean estimated/true luma reflectance on the right plane over the same on the left (1 = equal)."""
    wy = np.array([0.299, 0.587, 0.114])
    q = (res.reflectance @ wy) / (albedo @ wy)
    return float(q[~left].mean() / q[left].mean())


def test_sh_prior_equalises_reflectance_across_orientations():
    rgb, depth, mask, n, k, albedo, shading, left = corner_scene()
    assert shading[~left].mean() / shading[left].mean() == pytest.approx(3.5, rel=0.01)
    # local priors only (lambda_sh = 0, no room-light guide): the crease step goes to R (measured 3.49)
    plain = decompose(rgb, depth, mask, n, k, IntrinsicConfig(room_light=False))
    assert _side_ratio(plain, albedo, left) > 2.0
    # the global SH shading prior explains it by the normals (measured 1.005 with and 1.001 without the
    # refit); tolerance 5 %: the crease pixels (1 - C_B small) are weakly tied to the SH target
    for iters in (0, 1):
        res = decompose(rgb, depth, mask, n, k, IntrinsicConfig(lambda_sh=0.3, sh_iters=iters, room_light=False))
        assert _side_ratio(res, albedo, left) == pytest.approx(1.0, abs=0.05)
        assert si_mse(res.reflectance, albedo) < 0.1 * si_mse(plain.reflectance, albedo)
        assert res.reconstruction_error < 0.05


def test_sh_prior_config_validation():
    for kw, name in (({"lambda_sh": -1.0}, "lambda_sh"), ({"sh_order": 7}, "sh_order"),
                     ({"sh_iters": -1}, "sh_iters"), ({"sh_floor": 0.0}, "sh_floor"),
                     ({"sh_init": "x"}, "sh_init")):
        with pytest.raises(ValueError, match=name):
            IntrinsicConfig(**kw)


def test_structure_image_does_not_hide_texture_from_reflectance_weights():
    # An RTV structure layer is texture-free by design; if it also drove omega^R (structure_rs), the
    # reflectance smoothness would link across the albedo edges and push the texture into S
    # (measured: reflectance si-MSE 1.5e-4 without, 5.0e-3 with structure_rs; input as albedo 3.9e-3).
    h, w = 48, 64
    k, _dn = _rays(h, w)
    depth = np.full((h, w), 2.0, np.float32)
    n = np.zeros((h, w, 3), np.float32)
    n[..., 2] = -1.0
    tex = np.kron(np.random.default_rng(3).uniform(0.3, 0.9, (h // 4, w // 4)), np.ones((4, 4)))
    albedo = tex[..., None] * np.array([0.8, 0.7, 0.6])
    shading = np.linspace(0.6, 1.0, w)[None, :] * np.ones((h, 1))
    rgb = (0.3 * albedo * shading[..., None]).astype(np.float32)
    structure = (shading / shading.max()).astype(np.float32)  # an ideal texture-free structure layer
    mask = np.ones((h, w), bool)
    res = decompose(rgb, depth, mask, n, k, EXACT, structure=structure)
    leak = decompose(rgb, depth, mask, n, k, replace(EXACT, structure_rs=True), structure=structure)
    e, e_leak = (si_mse(r.reflectance, albedo) for r in (res, leak))
    assert e < 0.1 * si_mse(rgb, albedo)
    assert e < 0.5 * e_leak


def test_threaded_solver_matches_serial(monkeypatch):
    """The row-split products (threads) give exactly the single-thread result."""
    from geo_relight import solvers

    rng = np.random.default_rng(0)
    a = sp.random(1001, 1001, density=0.01, format="csr", random_state=1, dtype=np.float32)
    x = rng.random(1001).astype(np.float32)
    for parts in (1, 2, 3, 7):
        np.testing.assert_array_equal(solvers.RowSplitMatrix(a, parts) @ x, a @ x)
    rgb, depth, mask, n, k, *_ = sphere_wall_scene(40, 52)
    threaded = decompose(rgb, depth, mask, n, k)
    monkeypatch.setattr(solvers, "n_threads", lambda: 1)
    serial = decompose(rgb, depth, mask, n, k)
    for name in ("reflectance", "shading", "shadow"):
        np.testing.assert_array_equal(getattr(threaded, name), getattr(serial, name))


def _decompose_small(_):
    rgb, depth, mask, n, k, *_ = sphere_wall_scene(30, 40)
    return float(decompose(rgb, depth, mask, n, k).shading.mean())


def test_decompose_in_forked_worker_after_parent_used_threads():
    """A forked worker (multiprocessing, Dask) gets a fresh thread pool instead of hanging."""
    import multiprocessing as mp

    if "fork" not in mp.get_all_start_methods():
        pytest.skip("no fork on this platform")
    parent = _decompose_small(0)
    with mp.get_context("fork").Pool(1) as pool:
        child = pool.map_async(_decompose_small, [0]).get(timeout=120)
    assert child == [parent]


def test_room_light_guide_equalises_reflectance_across_orientations():
    # the default guide (estimate_room_light: SH ambient + point light, one albedo per chromaticity
    # segment) explains the crease step by the normals too; measured ratio 0.996
    rgb, depth, mask, n, k, albedo, shading, left = corner_scene()
    res = decompose(rgb, depth, mask, n, k, IntrinsicConfig())
    assert _side_ratio(res, albedo, left) == pytest.approx(1.0, abs=0.05)
    plain = decompose(rgb, depth, mask, n, k, IntrinsicConfig(room_light=False))
    assert si_mse(res.reflectance, albedo) < 0.1 * si_mse(plain.reflectance, albedo)


def test_estimate_room_light_finds_the_point_light():
    # synthetic room with its Kinect-like depth and the normals a user would estimate from it
    sc = make_room_scene(0, 160, 120)
    nrm = estimate_normals(sc.depth, sc.mask, sc.intrinsics)
    a = estimate_room_light(sc.rgb, sc.depth, sc.mask, nrm, sc.intrinsics)
    b = estimate_room_light(sc.rgb, sc.depth, sc.mask, nrm, sc.intrinsics)
    assert np.array_equal(a.light_position, b.light_position) and np.array_equal(a.shading, b.shading)
    # measured 0.71 m off at this size (0.02-1.26 m at 640x480, seeds 0-3); the median point of
    # the cloud is 1.87 m off
    assert np.linalg.norm(a.light_position - sc.light_position) < 1.0
    assert a.light_intensity > 0 and a.shading.shape == sc.mask.shape and np.all(a.shading > 0)
    # the fitted shading follows the true one (log correlation; measured 0.59)
    ls, lt = np.log(a.shading[sc.mask]), np.log(sc.shading[sc.mask])
    assert np.corrcoef(ls, lt)[0, 1] > 0.4


def test_room_light_ridge_keeps_band_2_small():
    # refined geometry of room seed 0 at 160x120: without the ridge the fitted radiance has band-2
    # terms of 0.70 x the constant (the true environment's: 0.15); with it 0.12 (measured)
    from geo_relight.refine import refine_depth
    from geo_relight.sh import irradiance_to_radiance

    sc = make_room_scene(0, 160, 120)
    r = refine_depth(sc.rgb, sc.depth, sc.mask, sc.intrinsics)
    depth = np.where(sc.mask, r.depth, 0).astype(np.float32)
    band2 = {}
    for ridge in (0.0, 0.01):
        e = estimate_room_light(sc.rgb, depth, sc.mask, r.normals, sc.intrinsics, ridge=ridge).irradiance
        rad = irradiance_to_radiance(e)
        band2[ridge] = float(np.abs(rad[4:9] / rad[0]).max())
    assert band2[0.01] < 0.3 < band2[0.0]
    with pytest.raises(ValueError, match="ridge"):
        estimate_room_light(sc.rgb, depth, sc.mask, r.normals, sc.intrinsics, ridge=-1.0)
    with pytest.raises(ValueError, match="room_light_ridge"):
        IntrinsicConfig(room_light_ridge=float("nan"))


def test_segment_als_recovers_the_true_room_lighting():
    # noise-free, untextured room with its true geometry and AO, one segment per primitive: the
    # model is exact, so the fit must return the true radiance and light power up to scale. Mostly
    # planar segments make a slow ALS valley: 30 rounds (the old fixed count) had band 1 at
    # (-0.31, 0.36, -0.01) against the true (-0.47, 0.08, 0.07); converged it is right.
    from geo_relight.geometry import backproject, depth_raycaster
    from geo_relight.lightfit import _segment_als
    from geo_relight.sh import lambert_bands, sh_basis
    from geo_relight.visibility import point_light_terms as _point_light_terms

    sc = make_room_scene(1, 320, 240, textured=False, noise=False)
    depth = np.where(sc.mask, sc.depth_clean, 0).astype(np.float32)
    rc, _ = depth_raycaster(depth, sc.mask, sc.intrinsics)
    idx = np.flatnonzero(sc.mask.ravel())[::7]
    pts = backproject(depth, sc.intrinsics).reshape(-1, 3)[idx].astype(np.float64)
    nrm = sc.normals.reshape(-1, 3)[idx].astype(np.float64)
    env = sh_basis(nrm, 2) * lambert_bands(2)[None] * sc.ao.ravel()[idx, None]
    g = _point_light_terms(rc, pts, nrm, np.asarray(sc.light_position)[None])[0]
    basis = np.concatenate([env, g[:, None]], axis=1)
    y = (sc.rgb_clean.reshape(-1, 3) @ np.array([0.299, 0.587, 0.114]))[idx]
    seg = np.unique(sc.geometry_ids.ravel()[idx], return_inverse=True)[1]
    theta, _, _ = _segment_als(y, basis, seg, int(seg.max()) + 1, np.ones(idx.size), 2000)
    truth = np.concatenate([sc.sh_radiance, [sc.light_intensity]])
    np.testing.assert_allclose(theta[1:4] / theta[0], truth[1:4] / truth[0], atol=0.05)
    assert theta[-1] / theta[0] == pytest.approx(truth[-1] / truth[0], rel=0.1)


def test_room_light_fits_on_its_own_side_window_normals():
    # raw Kinect-like depth of room seed 0 at 320x240 with its Open3D normals: on those normals the
    # fitted light is too weak (P / E_00 0.34 against the true 0.77) and the shading's log
    # correlation with the truth 0.68; on side-window normals of the same depth 0.61 and 0.80
    from geo_relight.sh import radiance_to_irradiance

    sc = make_room_scene(0, 320, 240)
    nrm = estimate_normals(sc.depth, sc.mask, sc.intrinsics)
    true_ratio = sc.light_intensity / radiance_to_irradiance(sc.sh_radiance)[0]
    fits = {nw: estimate_room_light(sc.rgb, sc.depth, sc.mask, nrm, sc.intrinsics, normal_window=nw)
            for nw in (None, 16.0)}
    ratio = {nw: f.light_intensity / f.irradiance[0] for nw, f in fits.items()}
    corr = {nw: np.corrcoef(np.log(f.shading[sc.mask]), np.log(sc.shading[sc.mask]))[0, 1] for nw, f in fits.items()}
    assert abs(ratio[16.0] - true_ratio) < 0.5 * abs(ratio[None] - true_ratio)
    assert corr[16.0] > corr[None] + 0.05
    with pytest.raises(ValueError, match="normal_window"):
        estimate_room_light(sc.rgb, sc.depth, sc.mask, nrm, sc.intrinsics, normal_window=0.0)
    with pytest.raises(ValueError, match="room_light_normal_window"):
        IntrinsicConfig(room_light_normal_window=-3.0)


def test_shading_guide_and_room_light_validation():
    rgb, depth, mask, n, k, albedo, _s = sphere_wall_scene(40, 52)
    with pytest.raises(ValueError, match="shading_guide"):
        decompose(rgb, depth, mask, n, k, shading_guide=np.ones((10, 10)))
    with pytest.raises(ValueError, match="shading_guide"):
        decompose(rgb, depth, mask, n, k, shading_guide=np.zeros(mask.shape))
    for kw, name in (({"room_light_clusters": 0}, "room_light_clusters"), ({"guide_blur": -1.0}, "guide_blur")):
        with pytest.raises(ValueError, match=name):
            IntrinsicConfig(**kw)
    with pytest.raises(ValueError, match="500 pixels"):
        estimate_room_light(rgb, depth, np.zeros_like(mask), n, k)
    with pytest.raises(ValueError, match="depth must be"):
        estimate_room_light(rgb, depth[:, :-1], mask, n, k)


def test_shading_guide_recovers_albedo():
    # a perfect guide leaves only noise in R; with the plain energy the room's shading leaks into R.
    # Measured (seed 1, 160x120), reflectance si-MSE / input-as-albedo: true shading as the guide
    # 0.12, the default room-light guide 0.76, no guide 0.98.
    sc = make_room_scene(1, 160, 120)
    nrm = estimate_normals(sc.depth, sc.mask, sc.intrinsics)
    true_guide = decompose(sc.rgb, sc.depth, sc.mask, nrm, sc.intrinsics, shading_guide=sc.shading)
    default = decompose(sc.rgb, sc.depth, sc.mask, nrm, sc.intrinsics)
    plain = decompose(sc.rgb, sc.depth, sc.mask, nrm, sc.intrinsics, IntrinsicConfig(room_light=False))
    e_in, e_true, e_def, e_plain = (si_mse(x, sc.albedo) for x in (sc.rgb, true_guide.reflectance,
                                                                   default.reflectance, plain.reflectance))
    assert e_true < 0.3 * min(e_in, e_plain)
    assert e_def < 0.9 * e_plain


def test_shadow_prior_puts_cast_shadows_into_h():
    # sun through a window (hard shadows of the window frame and the furniture), the noisy capture and its
    # raw depth: with the shadow prior H < 0.7 covers the true shadow and spares the lit patch; measured
    # 0.95 / 0.05 at this size (0.96 / 0.10 at 320x240), against 0.00 / 0.00 with the defaults
    sc = make_room_scene(0, 160, 120, family="sun")
    nrm = estimate_normals(sc.depth, sc.mask, sc.intrinsics)
    cfg = IntrinsicConfig(shadow_prior=1.0, aperture_lights=True, room_light_clusters=3)
    res = decompose(sc.rgb, sc.depth, sc.mask, nrm, sc.intrinsics, cfg)
    assert np.mean(res.shadow[sc.key_shadow] < 0.7) > 0.8
    assert np.mean(res.shadow[sc.key_lit] < 0.7) < 0.1
    assert res.room_light.lights[0].kind == "directional"


def test_sky_depth_is_no_surface():
    # a renderer's sky (1e11, MPI Sintel) or NaN given straight to decompose: no error, finite output,
    # the same result as 0 (missing) there
    rgb, depth, mask, n, k, *_ = sphere_wall_scene(40, 52)
    sky = depth.copy()
    sky[:6] = 1e11
    sky[6:8] = np.nan
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        a = decompose(rgb, sky, mask, n, k)
    zero = np.where(np.isfinite(sky) & (sky < 1e10), sky, 0.0)
    b = decompose(rgb, zero, mask, n, k)
    assert np.all(np.isfinite(a.reflectance)) and np.all(a.shading > 0)
    np.testing.assert_allclose(a.reflectance, b.reflectance, rtol=1e-5, atol=1e-7)


def test_new_config_fields_are_checked():
    for kw, name in (({"shadow_prior": -1.0}, "shadow_prior"), ({"lambda_a": float("nan")}, "lambda_a"),
                     ({"room_light_kinds": ("sun",)}, "room_light_kinds"),
                     ({"room_light_max_lights": 1.5}, "room_light_max_lights"),
                     ({"room_light_max_width": 8}, "room_light_max_width"),
                     ({"guide_residual_sigma": -0.1}, "guide_residual_sigma"),
                     ({"room_light_weight_power": -1.0}, "room_light_weight_power"),
                     ({"absolute_levels": "pixel"}, "absolute_levels"), ({"absolute_sigma": -0.1}, "absolute_sigma")):
        with pytest.raises(ValueError, match=name):
            IntrinsicConfig(**kw)


def _sym_without_one_diagonal(rng, n, density, row):
    """A random symmetric sparse (n, n) matrix with a unit diagonal, except row ``row`` (no diagonal entry)."""
    a = sp.random(n, n, density=density, format="csr", random_state=rng)
    a = (a + a.T + sp.identity(n)).tolil()
    a[row, row] = 0.0
    a = a.tocsr()
    a.eliminate_zeros()
    return a


@pytest.mark.parametrize("chunk", [1 << 21, 7])
def test_interleave3_equals_kron_form(monkeypatch, chunk):
    """The interleaved gray matrix, built directly, is entry for entry the Kronecker form it replaced."""
    from geo_relight import solvers

    monkeypatch.setattr(solvers, "_CHUNK", chunk)
    rng = np.random.default_rng(3)
    n = 300
    mats = [_sym_without_one_diagonal(rng, n, 0.03, 5) for _ in range(3)]
    c = rng.random(n) + 0.1
    unit = [sp.csr_matrix(([1.0], ([j], [j])), shape=(3, 3)) for j in range(3)]
    ref = (sum(sp.kron(m, u) for m, u in zip(mats, unit, strict=True))
           + sp.kron(sp.diags(c), sp.csr_matrix(np.ones((3, 3)) - np.eye(3)))).tocsr()
    ref.sort_indices()
    got = solvers.interleave3(mats, c)
    np.testing.assert_array_equal(got.indptr, ref.indptr)
    np.testing.assert_array_equal(got.indices, ref.indices)
    np.testing.assert_array_equal(got.data, ref.data)


def test_low_frequency_absolute_prior_keeps_texture():
    # a checkerboard plane (cells of one chromaticity, albedo ratio 2) under the SH environment: the absolute
    # prior on rho itself, one global level, flattens the checker into S (measured: si-MSE 0.0175, a constant
    # albedo 0.0198); on its low frequencies only (absolute_sigma) the checker's contrast stays in R (1.4e-5)
    from geo_relight.synthetic import make_plane

    p = make_plane(1.5, width=128, height=96, checker=True, noise=False)
    n = estimate_normals(p.depth, p.mask, p.intrinsics)
    full = IntrinsicConfig(lambda_a=10.0, absolute_levels="global")
    low = replace(full, absolute_sigma=0.1)
    e = {name: si_mse(decompose(p.rgb, p.depth, p.mask, n, p.intrinsics, c).reflectance, p.albedo)
         for name, c in (("full", full), ("low", low))}
    e_const = si_mse(np.ones_like(p.albedo), p.albedo)
    assert e["full"] > 0.5 * e_const and e["low"] < 0.01 * e_const


def test_grid_multigrid_preconditions_a_biharmonic_grid_system():
    """V-cycle PCG on (fidelity + biharmonic) of a 60x45 grid: the direct solution, in far fewer steps than Jacobi."""
    import scipy.sparse.linalg as sla

    from geo_relight import solvers

    h, w = 45, 60
    def second_difference(k):
        return sp.diags([-1.0, 2.0, -1.0], [-1, 0, 1], shape=(k, k))

    lap = sp.kronsum(second_difference(w), second_difference(h))
    rng = np.random.default_rng(0)
    a = (lap.T @ lap + sp.diags(1e-3 + 1e-2 * rng.random(h * w))).tocsr()
    b = rng.standard_normal(h * w)
    ref = sla.spsolve(a.tocsc(), b)
    m = solvers.grid_multigrid(a, (h, w), coarse_pixels=200)
    counts = {}
    for name, pre in (("mg", m), ("jacobi", sp.diags(1.0 / a.diagonal()))):
        k = [0]
        x, info = sla.cg(a, b, rtol=1e-8, maxiter=5000, M=pre, callback=lambda _x, k=k: k.__setitem__(0, k[0] + 1))
        assert info == 0
        counts[name] = k[0]
        np.testing.assert_allclose(x, ref, rtol=0, atol=1e-4 * np.abs(ref).max())
    assert counts["mg"] * 5 < counts["jacobi"]
    with pytest.raises(ValueError, match="grid"):
        solvers.grid_multigrid(a, (h, w + 1))


def test_chroma_levels_are_the_mean_over_similar_chromaticities():
    """``chroma_levels``: one level per well-separated chromaticity, the global mean within one."""
    from geo_relight.guide import chroma_levels

    rng = np.random.default_rng(0)
    n = 4000
    group = rng.random(n) < 0.5
    chroma = np.where(group[:, None], [0.45, 0.30], [0.25, 0.40]) + rng.normal(0, 0.004, (n, 2))
    values = np.where(group, 1.0, 3.0) + rng.normal(0, 0.1, n)
    weights = rng.uniform(0.5, 1.0, n)
    lv = chroma_levels(values, weights, chroma, 0.03)
    for g in (True, False):
        sel = group == g
        want = np.sum(weights[sel] * values[sel]) / np.sum(weights[sel])
        assert np.max(np.abs(lv[sel] - want)) < 0.02
    # a pixel of zero weight does not move a level; one chromaticity gives the (weighted) global mean
    w0 = weights.copy()
    w0[0] = 0.0
    v0 = values.copy()
    v0[0] = 1e6
    assert np.allclose(chroma_levels(v0, w0, chroma, 0.03)[1:], chroma_levels(values, w0, chroma, 0.03)[1:])
    one = np.full((n, 2), 0.33) + rng.normal(0, 0.002, (n, 2))
    assert np.allclose(chroma_levels(values, weights, one, 0.03), np.sum(weights * values) / weights.sum(), atol=0.05)


def test_guide_levels_are_checked():
    from geo_relight.intrinsic import IntrinsicConfig

    with pytest.raises(ValueError, match="guide_levels"):
        IntrinsicConfig(guide_levels="kmeans")
    with pytest.raises(ValueError, match="guide_chroma_sigma"):
        IntrinsicConfig(guide_chroma_sigma=0.0)


def test_interleaved3_operator_matches_the_assembled_matrix():
    """``Interleaved3``: product, planar product, added diagonal and Galerkin matrix equal ``interleave3``'s."""
    from geo_relight import solvers

    rng = np.random.default_rng(6)
    n = 150
    mats = [_sym_without_one_diagonal(rng, n, 0.05, 9) for _ in range(3)]
    c = rng.random(n) + 0.1
    op = solvers.Interleaved3(mats, c, parts=3, dtype=np.float64)
    big = solvers.interleave3(mats, c)
    x = rng.standard_normal(3 * n)
    np.testing.assert_allclose(op @ x, big @ x, rtol=1e-12, atol=1e-12)
    planar = np.ascontiguousarray(x.reshape(n, 3).T).ravel()
    np.testing.assert_allclose(op.matvec_planar(planar), (big @ x).reshape(n, 3).T.ravel(), rtol=1e-12, atol=1e-12)
    d = rng.random(n)
    op.add_diagonal(2, d)
    big = big + sp.diags(np.stack([np.zeros(n), np.zeros(n), d], 1).ravel())
    np.testing.assert_allclose(op @ x, big @ x, rtol=1e-12, atol=1e-12)
    agg = rng.integers(0, 20, n)
    agg[:20] = np.arange(20)  # every aggregate used
    q = sp.csr_matrix((np.ones(3 * n), (np.arange(3 * n), (3 * agg[:, None] + np.arange(3)).ravel())),
                      shape=(3 * n, 60))
    np.testing.assert_allclose(op.galerkin(agg, 20).toarray(), (q.T @ big @ q).toarray(), rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="three"):
        solvers.Interleaved3(mats[:2], c)


def test_prolonged_blocks_give_a_times_p():
    """``galerkin_and_prolonged``: ``mats[j] Q e_j + c (sum_i (Q e)_i - (Q e)_j)`` is ``A P e``; ``P^T A P``."""
    from geo_relight import solvers

    rng = np.random.default_rng(8)
    n, nc = 120, 15
    mats = [_sym_without_one_diagonal(rng, n, 0.05, 9) for _ in range(3)]
    c = rng.random(n) + 0.1
    op = solvers.Interleaved3(mats, c, dtype=np.float64)
    agg = rng.integers(0, nc, n)
    agg[:nc] = np.arange(nc)
    ac, mq = op.galerkin_and_prolonged(agg, nc)
    q = sp.csr_matrix((np.ones(3 * n), (np.arange(3 * n), (3 * agg[:, None] + np.arange(3)).ravel())),
                      shape=(3 * n, 3 * nc))
    big = solvers.interleave3(mats, c)
    e = rng.standard_normal(3 * nc)
    qe = e.reshape(nc, 3)[agg]
    ape = np.stack([mq[j] @ e.reshape(nc, 3)[:, j] + c * (qe.sum(1) - qe[:, j]) for j in range(3)], 1).ravel()
    np.testing.assert_allclose(ape, big @ (q @ e), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ac.toarray(), (q.T @ big @ q).toarray(), rtol=1e-12, atol=1e-12)


def test_plus_diagonal_equals_the_sparse_sum():
    """``plus_diagonal``: the values of ``m + diags(d)``; a missing stored diagonal entry takes scipy's merge."""
    from geo_relight import solvers

    rng = np.random.default_rng(9)
    m = _sym_without_one_diagonal(rng, 40, 0.1, 3)
    d = rng.random(40)
    np.testing.assert_array_equal(solvers.plus_diagonal(m, d).toarray(), (m + sp.diags(d)).toarray())  # fallback
    full = (m + sp.identity(40)).tocsr()
    before = full.toarray()
    out = solvers.plus_diagonal(full, d)
    np.testing.assert_array_equal(out.toarray(), (full + sp.diags(d)).toarray())
    np.testing.assert_array_equal(full.toarray(), before)  # not in place unless asked
    solvers.plus_diagonal(full, d, inplace=True)
    np.testing.assert_array_equal(full.toarray(), out.toarray())
    with pytest.raises(ValueError, match="square"):
        solvers.plus_diagonal(sp.csr_matrix((3, 4)), np.ones(3))


def test_inverse_3x3_matches_numpy():
    from geo_relight.solvers import _inverse_3x3

    rng = np.random.default_rng(10)
    a = rng.standard_normal((500, 3, 3))
    b = a @ a.transpose(0, 2, 1) + 3 * np.eye(3)
    np.testing.assert_allclose(_inverse_3x3(b), np.linalg.inv(b), rtol=1e-10, atol=1e-12)


def test_two_grid_solver_gives_the_direct_solution():
    """Two-grid PCG on the planar operator: the direct solution of the assembled matrix, on interleaved vectors."""
    from geo_relight import solvers

    rng = np.random.default_rng(7)
    h, w = 12, 15
    n = h * w
    ex = sp.diags([1.0, -1.0], [0, 1], shape=(w - 1, w))
    ey = sp.diags([1.0, -1.0], [0, 1], shape=(h - 1, h))
    grad = sp.vstack([sp.kron(sp.identity(h), ex), sp.kron(ey, sp.identity(w))])
    lap = (grad.T @ grad).tocsr()  # 5-point grid Laplacian
    wgt = rng.random(n) + 0.5
    mats = [(sp.diags(wgt + 0.2) + k * lap).tocsr() for k in (1.0, 5.0, 0.5)]
    big = solvers.interleave3(mats, wgt)
    blocks = np.repeat(wgt[:, None, None], 3, axis=1).repeat(3, axis=2)
    for j, m_ in enumerate(mats):
        blocks[:, j, j] = m_.diagonal()
    rhs = rng.standard_normal(3 * n)
    solve = solvers.two_grid_solver(solvers.Interleaved3(mats, wgt), blocks, (h, w))
    from scipy.sparse.linalg import spsolve

    ref = spsolve(big.tocsc(), rhs)
    assert np.abs(solve(rhs, None, 1e-6, 200) - ref).max() < 1e-4 * np.abs(ref).max()
    assert np.abs(solve(rhs, ref, 1e-6, 200) - ref).max() < 1e-4 * np.abs(ref).max()  # warm start
    with pytest.raises(TypeError, match="Interleaved3"):
        solvers.two_grid_solver(big, blocks, (h, w))


def test_light_fit_at_a_lower_width_guides_the_full_size_split():
    """``room_light_max_width`` below the image width: the fit runs block-averaged, its outputs at full size."""
    from geo_relight.metrics import si_mse
    from geo_relight.synthetic import make_room_scene

    sc = make_room_scene(0, 160, 120)
    nrm = estimate_normals(sc.depth, sc.mask, sc.intrinsics)
    full = decompose(sc.rgb, sc.depth, sc.mask, nrm, sc.intrinsics, IntrinsicConfig(room_light_max_width=160))
    half = decompose(sc.rgb, sc.depth, sc.mask, nrm, sc.intrinsics, IntrinsicConfig(room_light_max_width=80))
    assert half.room_light.shading.shape == (120, 160) and np.all(np.isfinite(half.reflectance))
    assert not np.array_equal(half.room_light.shading, full.room_light.shading)  # the fit did run at 80 wide
    e_in = si_mse(sc.rgb, sc.albedo, sc.mask)
    assert si_mse(half.reflectance, sc.albedo, sc.mask) / e_in < 0.8  # still far better than the input


def test_fit_explained_is_the_share_of_low_frequency_luma_the_fit_accounts_for():
    """``fit_explained``: 1 when the fit is the shading, 0 with no fit, 1 - (1 - a)^2 for a fraction a of it."""
    from geo_relight.guide import fit_explained

    h, w = 48, 64
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[0:h, 0:w]
    shading = 0.8 * np.sin(xx / w * np.pi) + 0.5 * (yy / h)  # low-frequency log shading
    left = xx < w // 2
    chroma = np.where(left[..., None], [0.45, 0.30], [0.25, 0.40]).reshape(-1, 2)
    albedo = np.where(left, 0.0, -1.2)  # one log level per chromaticity: the levels remove it
    i_log = (shading + albedo).ravel()
    wts = rng.uniform(0.5, 1.0, h * w)
    args = (wts, chroma, 0.03, 6.0, (h, w))
    assert fit_explained(i_log, shading.ravel(), *args) > 0.999
    assert fit_explained(i_log, np.zeros(h * w), *args) == 0.0
    assert abs(fit_explained(i_log, 0.5 * shading.ravel(), *args) - 0.75) < 0.01


def test_evidence_prior_flattens_only_what_the_fit_leaves_unexplained():
    # a uniform plane under the SH environment with a soft dark band across it (a shadow cast from outside
    # the frame: no geometry predicts it). The fit explains none of it (R^2 = 0 < evidence_r2), so the gated
    # absolute prior takes the band for shading: measured si-MSE of R 5.5e-4 off, 1.6e-6 on (the input:
    # 1.3e-2). Without the band the fit explains the plane (R^2 = 1): the result is exactly the same.
    from geo_relight.synthetic import make_plane

    p = make_plane(1.5, width=128, height=96, noise=False)
    n = estimate_normals(p.depth, p.mask, p.intrinsics)
    xx = np.arange(128)[None, :]
    band = 1.0 - 0.6 * np.exp(-0.5 * ((xx - 70) / 12.0) ** 2)
    rgb = (p.rgb * np.broadcast_to(band, p.mask.shape)[..., None]).astype(np.float32)
    on = IntrinsicConfig(evidence_prior=0.3)
    off = IntrinsicConfig()
    e_on = si_mse(decompose(rgb, p.depth, p.mask, n, p.intrinsics, on).reflectance, p.albedo)
    e_off = si_mse(decompose(rgb, p.depth, p.mask, n, p.intrinsics, off).reflectance, p.albedo)
    assert e_on < 0.05 * e_off
    r_on = decompose(p.rgb, p.depth, p.mask, n, p.intrinsics, on).reflectance
    r_off = decompose(p.rgb, p.depth, p.mask, n, p.intrinsics, off).reflectance
    np.testing.assert_array_equal(r_on, r_off)
    with pytest.raises(ValueError, match="evidence_r2"):
        IntrinsicConfig(evidence_r2=0.0)
    with pytest.raises(ValueError, match="evidence_prior"):
        IntrinsicConfig(evidence_prior=-1.0)


def test_paint_regions_tell_paint_from_geometry_and_from_a_warm_light():
    """``paint_regions``: a same-hue step on a flat plane is paint (two regions); the same step on a depth
    discontinuity is geometry, and a step warmer on its bright side is illumination (one region each)."""
    from geo_relight.guide import paint_regions
    from geo_relight.synthetic import make_plane

    p = make_plane(1.5, width=128, height=96, noise=False)
    n = estimate_normals(p.depth, p.mask, p.intrinsics)
    right = np.broadcast_to(np.arange(128)[None, :] >= 80, p.mask.shape)
    kw = dict(edge=0.08, chroma_edge=0.01, radius=3.0, warm=0.15)
    paint = (p.rgb * np.where(right, 0.45, 1.0)[..., None]).astype(np.float32)
    lab, _ = paint_regions(paint, p.depth, n, p.mask, None, **kw)
    assert len(np.unique(lab)) == 2 and len(np.unique(lab[:, 84:])) == 1 and len(np.unique(lab[:, :76])) == 1
    assert lab[0, 0] != lab[0, -1]
    step = np.where(right, 1.8, p.depth).astype(np.float32)  # the right part 0.3 m further: an occlusion edge
    lab, _ = paint_regions(paint, step, n, p.mask, None, **kw)
    assert len(np.unique(lab)) == 1
    # lit by a warm light on the right, by a bluer ambient on the left: log(R/B) rises toward the bright side
    lit = np.where(right[..., None], np.array([1.0, 0.9, 0.7]), np.array([0.35, 0.4, 0.5]))
    warm = (p.rgb * lit).astype(np.float32)
    assert len(np.unique(paint_regions(warm, p.depth, n, p.mask, None, **kw)[0])) == 1
    assert len(np.unique(paint_regions(warm, p.depth, n, p.mask, None, **dict(kw, warm=None))[0])) == 2
    # warm_floor: the dark side's luma is 0.44 of the bright side's (~ the 99th percentile); an edge whose
    # dark side lies under the floor does not vote for an illuminant change
    assert len(np.unique(paint_regions(warm, p.depth, n, p.mask, None, **dict(kw, warm_floor=0.3))[0])) == 1
    assert len(np.unique(paint_regions(warm, p.depth, n, p.mask, None, **dict(kw, warm_floor=0.6))[0])) == 2
    # warm_planck: that light step moves log(R/G) by 0.24 and log(G/B) by 0.47 (both up: an illuminant's
    # direction), so it still merges at 0.25; a red paint beside a grey one, brighter and warmer too (log(R/B)
    # +1.20, all of it in log(R/G)), merges without the test and not with it
    assert len(np.unique(paint_regions(warm, p.depth, n, p.mask, None, **dict(kw, warm_planck=0.25))[0])) == 1
    red = (p.rgb * np.where(right[..., None], np.array([1.0, 0.3, 0.3]), np.array([0.2, 0.2, 0.2]))).astype(np.float32)
    assert len(np.unique(paint_regions(red, p.depth, n, p.mask, None, **kw)[0])) == 1
    assert len(np.unique(paint_regions(red, p.depth, n, p.mask, None, **dict(kw, warm_planck=0.25))[0])) == 2


def test_block_mean_and_block_expand_known_answers():
    from geo_relight.guide import block_expand, block_mean

    a = np.arange(20, dtype=np.float64).reshape(4, 5)  # the last column is past the last whole 2x2 block
    m, wt = block_mean(a, 2)
    np.testing.assert_allclose(m, [[3.0, 5.0], [13.0, 15.0]])
    np.testing.assert_allclose(wt, 4.0)
    valid = np.ones((4, 5), bool)
    valid[0, 0] = False  # the weighted mean of the first block leaves it out: (1 + 5 + 6) / 3
    m, wt = block_mean(a, 2, valid)
    assert m[0, 0] == pytest.approx(4.0) and wt[0, 0] == 3.0
    m3, _ = block_mean(np.stack([a, 2 * a], axis=2), 2)
    np.testing.assert_allclose(m3[..., 1], 2 * m3[..., 0])
    assert block_mean(np.ones((2, 2)), 2, np.zeros((2, 2)))[0][0, 0] == 0.0
    up = block_expand(np.array([[0, 1], [2, 3]]), 2, (5, 5))
    np.testing.assert_array_equal(up, [[0, 0, 1, 1, 1], [0, 0, 1, 1, 1], [2, 2, 3, 3, 3], [2, 2, 3, 3, 3],
                                       [2, 2, 3, 3, 3]])
    with pytest.raises(ValueError, match="f must be"):
        block_mean(a, 0)
    with pytest.raises(ValueError, match="smaller than one block"):
        block_mean(a, 8)


def test_merge_partition_keeps_apart_only_cells_split_by_enough_edge():
    from geo_relight.guide import merge_partition

    parts = np.repeat(np.arange(4)[None, :], 2, axis=1).repeat(8, axis=0)  # 8x8, four vertical strips 2 px wide
    edges = np.zeros((8, 8), bool)
    np.testing.assert_array_equal(merge_partition(parts, edges, 0.5), 0)  # no edge: one region
    edges[:, 4] = True  # the line between strips 1 and 2 (the first column of strip 2)
    lab = merge_partition(parts, edges, 0.5)
    np.testing.assert_array_equal(lab[0], [0, 0, 0, 0, 1, 1, 1, 1])
    edges[4:, 4] = False  # half of that boundary's 8 pixel pairs touch the edge
    assert merge_partition(parts, edges, 0.5).max() == 1  # 4 of 8 >= 0.5: still apart
    assert merge_partition(parts, edges, 0.6).max() == 0  # 4 of 8 < 0.6: merged
    with pytest.raises(ValueError, match="one shape"):
        merge_partition(parts, edges[:4], 0.5)


def test_watershed_cells_follow_the_edge_not_the_seed_grid():
    from geo_relight.guide import watershed_cells

    img = np.zeros((16, 24, 3), np.uint8)
    img[:, 10:] = 100  # a step at column 10; the seed blocks are 8 px wide (their border at 8 and 16)
    grad = np.zeros((16, 24))
    grad[:, 9:11] = 1.0
    cells = watershed_cells(img, grad, 8)
    assert cells.shape == (16, 24) and cells.dtype == np.int32 and cells.max() == 5  # 2 x 3 seeds
    assert len(np.unique(cells[:, :10])) == 2 and len(np.unique(cells[:, 10:16])) == 2
    assert not np.intersect1d(cells[:, :10], cells[:, 10:]).size  # no cell crosses the step
    np.testing.assert_array_equal(cells[0, 16:], cells[0, 16])  # flat: the blocks' own borders


def test_paint_regions_at_a_capped_width_and_on_superpixels():
    """``max_width``: at or below it nothing changes; above it the regions of a 2x image are those of the image
    (block-averaged inputs, labels back by nearest). ``partition="slic"``: the same paint / geometry decisions
    on merged superpixels."""
    from geo_relight.guide import paint_regions
    from geo_relight.synthetic import make_plane

    kw = dict(edge=0.08, chroma_edge=0.01, radius=3.0, warm=0.15)
    out = []
    for wd in (128, 256):
        p = make_plane(1.5, width=wd, height=wd * 3 // 4, noise=False)
        n = estimate_normals(p.depth, p.mask, p.intrinsics)
        right = np.broadcast_to(np.arange(wd)[None, :] >= wd * 80 // 128, p.mask.shape)
        paint = (p.rgb * np.where(right, 0.45, 1.0)[..., None]).astype(np.float32)
        out.append((p, n, right, paint))
    p, n, right, paint = out[0]
    a, _ = paint_regions(paint, p.depth, n, p.mask, None, **kw)
    b, _ = paint_regions(paint, p.depth, n, p.mask, None, max_width=128, **kw)
    np.testing.assert_array_equal(a, b)  # at max_width: the same call
    p2, n2, right2, paint2 = out[1]
    c, st = paint_regions(paint2, p2.depth, n2, p2.mask, None, max_width=128, **kw)
    assert st["block"] == 2 and c.shape == (192, 256)
    np.testing.assert_array_equal(c[::2, ::2], a)
    for part in ("slic", "watershed"):
        for dep in (p.depth, np.where(right, 1.8, p.depth).astype(np.float32)):
            lab, _ = paint_regions(paint, dep, n, p.mask, None, partition=part, **kw)
            if dep is p.depth:  # a paint step: two regions, split at the step
                assert len(np.unique(lab)) == 2 and len(np.unique(lab[:, 84:])) == 1
                assert len(np.unique(lab[:, :76])) == 1
            else:  # the same step on an occlusion edge: shading, one region
                assert len(np.unique(lab)) == 1
    with pytest.raises(ValueError, match="partition"):
        paint_regions(paint, p.depth, n, p.mask, None, partition="seeds", **kw)
    with pytest.raises(ValueError, match="evidence_partition"):
        IntrinsicConfig(evidence_partition="seeds")
    with pytest.raises(ValueError, match="evidence_max_width"):
        IntrinsicConfig(evidence_max_width=8)


def test_evidence_regions_keep_a_paint_step_that_the_global_prior_flattens():
    # a flat plane with a soft dark band (a shadow from outside the frame) and a same-hue paint step (x >= 80
    # at 0.45 of the albedo). The fit explains neither (R^2 < evidence_r2). The global evidence prior takes
    # both for shading (measured step ratio of R 0.999, true 0.45); with evidence_regions (the step is a
    # paint edge: a luminance edge on flat geometry) and the region levels in the guide it keeps the step
    # (0.54) and still takes the band for shading (R across the band 0.99 of its neighbours, 0.80 off).
    from geo_relight.synthetic import make_plane

    p = make_plane(1.5, width=128, height=96, noise=False)
    n = estimate_normals(p.depth, p.mask, p.intrinsics)
    xx = np.broadcast_to(np.arange(128)[None, :], p.mask.shape)
    band = 1.0 - 0.6 * np.exp(-0.5 * ((xx - 40) / 10.0) ** 2)
    rgb = (p.rgb * (band * np.where(xx >= 80, 0.45, 1.0))[..., None]).astype(np.float32)

    def ratios(cfg):
        y = decompose(rgb, p.depth, p.mask, n, p.intrinsics, cfg).reflectance @ np.array([0.299, 0.587, 0.114])
        ref = np.median(y[:, 50:70])
        return np.median(y[:, 96:]) / ref, np.median(y[:, 36:44]) / ref

    step_g, band_g = ratios(IntrinsicConfig(evidence_prior=0.3))
    step_r, band_r = ratios(IntrinsicConfig(evidence_prior=0.3, evidence_regions=True, evidence_warm=0.15,
                                            evidence_region_guide=True))
    assert step_g > 0.9 and band_g > 0.95
    assert step_r < 0.65 and band_r > 0.95
    # off (no evidence prior) the region options change nothing, bit for bit
    off = decompose(rgb, p.depth, p.mask, n, p.intrinsics, IntrinsicConfig()).reflectance
    opt = decompose(rgb, p.depth, p.mask, n, p.intrinsics,
                    IntrinsicConfig(evidence_regions=True, evidence_warm=0.15, evidence_region_guide=True)).reflectance
    np.testing.assert_array_equal(off, opt)
    with pytest.raises(ValueError, match="evidence_edge"):
        IntrinsicConfig(evidence_edge=0.0)


def test_evidence_max_move_bounds_the_prior_target():
    # the soft dark band of the tests above, which the fit does not explain: the evidence prior acts. A bound
    # above every pixel's move (100 log units) is the unbounded rule bit for bit, as is 0 (off); a bound of
    # 0.01 draws rho toward i - g - h instead of the level and changes R.
    from geo_relight.synthetic import make_plane

    p = make_plane(1.5, width=128, height=96, noise=False)
    n = estimate_normals(p.depth, p.mask, p.intrinsics)
    xx = np.broadcast_to(np.arange(128)[None, :], p.mask.shape)
    band = 1.0 - 0.6 * np.exp(-0.5 * ((xx - 40) / 10.0) ** 2)
    rgb = (p.rgb * band[..., None]).astype(np.float32)

    def run(**kw):
        return decompose(rgb, p.depth, p.mask, n, p.intrinsics, IntrinsicConfig(evidence_prior=0.3, **kw)).reflectance

    free = run()
    np.testing.assert_array_equal(free, run(evidence_max_move=0.0))
    np.testing.assert_array_equal(free, run(evidence_max_move=100.0))
    assert not np.array_equal(free, run(evidence_max_move=0.01))
    with pytest.raises(ValueError, match="evidence_max_move"):
        IntrinsicConfig(evidence_max_move=-1.0)
    with pytest.raises(ValueError, match="evidence_warm_floor"):
        IntrinsicConfig(evidence_warm_floor=1.0)
    with pytest.raises(ValueError, match="evidence_warm_planck"):
        IntrinsicConfig(evidence_warm_planck=0.6)


@pytest.mark.parametrize("room_light", [True, False])
def test_decompose_calls_on_core_free_once_and_its_work_changes_nothing(room_light):
    # the hook runs once, after the light fit (or without one), on the calling thread; work started
    # there on another thread (as run_pipeline's segmentation) leaves the decomposition bit-identical
    import threading

    from geo_relight.threads import background

    sc = make_room_scene(1, 96, 72)
    nrm = estimate_normals(sc.depth, sc.mask, sc.intrinsics)
    cfg = IntrinsicConfig(room_light=room_light)
    calls, jobs = [], []

    def hook():
        calls.append(threading.current_thread().name)
        jobs.append(background(estimate_normals, sc.depth, sc.mask, sc.intrinsics))

    a = decompose(sc.rgb, sc.depth, sc.mask, nrm, sc.intrinsics, cfg, on_core_free=hook)
    b = decompose(sc.rgb, sc.depth, sc.mask, nrm, sc.intrinsics, cfg)
    assert calls == [threading.current_thread().name]
    assert np.array_equal(jobs[0].result(), nrm)
    for name in ("reflectance", "shading", "shadow"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
