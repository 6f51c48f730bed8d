"""Tests of geo_relight.lightfit: the light fit chooses its lights by evidence (known scenes)."""

from __future__ import annotations

import numpy as np
import pytest

from geo_relight.geometry import estimate_normals
from geo_relight.lightfit import LIGHT_KINDS, estimate_room_light
from geo_relight.synthetic import make_plane, make_room_scene


def test_ambient_only_scene_gets_no_light():
    # a textured plane under the SH environment alone: every light the search proposes is rejected
    p = make_plane(1.5, width=128, height=96, checker=True)
    n = estimate_normals(p.depth, p.mask, p.intrinsics)
    fit = estimate_room_light(p.rgb, p.depth, p.mask, n, p.intrinsics)
    assert fit.lights == () and fit.light_intensity == 0.0 and np.all(fit.light_position == 0)
    assert [d for d, _ in fit.selection][0] == "ambient" and len(fit.selection) == 2  # one rejected trial
    np.testing.assert_allclose(fit.shadow, 1.0)  # no light, no cast shadow
    assert fit.labels.shape == p.mask.shape and fit.labels.max() >= 0


def test_two_point_lights_are_found():
    # noise-free, untextured two_lights room with its true geometry. The default plain least squares
    # (weight_power 0) places both lamps within 0.8 m (measured 0.55 and 0.64 m; the fit's third light is
    # spurious but weak); the relative one (1 / y^2, which weighs the dim, AO-dominated corners as much as
    # the lit ones) finds them only with refit_kinds (without it no light is kept), 1.05 and 1.35 m off
    sc = make_room_scene(0, 160, 120, family="two_lights", noise=False, textured=False)
    args = (sc.rgb, sc.depth_clean, sc.mask, sc.normals, sc.intrinsics)
    fit = estimate_room_light(*args, normal_window=None)
    found = np.array([lt.vector for lt in fit.lights if lt.kind == "point"])
    assert len(found) >= 2
    for true in sc.lights:
        assert np.min(np.linalg.norm(found - np.asarray(true.position), axis=1)) < 0.8
    assert np.all(fit.unshadowed >= fit.shading * (1 - 1e-5))  # shadows only remove light
    rel = estimate_room_light(*args, normal_window=None, weight_power=2.0, refit_kinds=True)
    assert sum(lt.kind == "point" for lt in rel.lights) >= 2


def test_sun_through_an_unseen_window_is_found():
    # the window frame is behind the camera, so the depth mesh cannot shadow the room: only the aperture
    # search (visibility = the image's lit patch) places the sun; measured 15 degrees off
    sc = make_room_scene(0, 160, 120, family="sun", noise=False, textured=False)
    fit = estimate_room_light(sc.rgb, sc.depth_clean, sc.mask, sc.normals, sc.intrinsics, normal_window=None,
                              clusters=3, aperture_lights=True)
    key = fit.lights[0]
    assert key.kind == "directional" and key.aperture
    angle = np.degrees(np.arccos(np.clip(key.vector @ sc.lights[0].direction, -1, 1)))
    assert angle < 25
    # its predicted shadow follows the true one (the window frame's and the furniture's); measured 0.99 and
    # 0.29: the direction's error makes the predicted sun too weak on some lit faces (decompose's energy
    # corrects most of it: test_shadow_prior_puts_cast_shadows_into_h)
    assert np.mean(fit.shadow[sc.key_shadow] < 0.7) > 0.8 and np.mean(fit.shadow[sc.key_lit] < 0.7) < 0.4


def test_sun_with_an_unseen_occluder_is_a_masked_light():
    # the same room: with masked_lights the sun's visibility is a free mask fitted with its direction (the
    # window frame is not in the depth mesh). One segment: with 3 the light is kept or not depending on the
    # re-segmentation (docs/notes/intrinsic_others_data.md). Measured 2026-12-15: the mask > 1/2 on 0.83 of
    # the truly lit pixels and 0.004 of the shadowed ones; the fit's shadow < 0.7 on 0.95 of the true
    # shadow and 0.04 of the lit pixels (the aperture light: 0.99 and 0.29); the direction is 27 degrees
    # off (a free mask leaves it identified only by the lit faces' relative brightness)
    sc = make_room_scene(0, 160, 120, family="sun", noise=False, textured=False)
    fit = estimate_room_light(sc.rgb, sc.depth_clean, sc.mask, sc.normals, sc.intrinsics, normal_window=None,
                              clusters=1, masked_lights=True)
    masked = [lt for lt in fit.lights if lt.visibility is not None]
    assert len(masked) == 1 and masked[0].kind == "directional" and not masked[0].aperture
    vis = masked[0].visibility
    assert vis.shape == sc.mask.shape and vis.min() >= 0 and vis.max() <= 1
    assert np.mean(vis[sc.key_lit] > 0.5) > 0.75 and np.mean(vis[sc.key_shadow] > 0.5) < 0.05
    assert np.mean(fit.shadow[sc.key_shadow] < 0.7) > 0.85 and np.mean(fit.shadow[sc.key_lit] < 0.7) < 0.1
    angle = np.degrees(np.arccos(np.clip(masked[0].vector @ sc.lights[0].direction, -1, 1)))
    assert angle < 35


def test_aperture_em_refines_the_suns_direction():
    # the noisy, textured sun room of the tuning seed, raw depth and its Open3D normals: the first aperture
    # search (its visibility: the samples much brighter than the ambient-only fit) puts the sun several
    # degrees off; alternating the direction with the image-read visibility (aperture_em) brings it within
    # 3 degrees, drops the spurious point light, and the fit's shadow covers the true one (figures of the
    # runs: docs/notes/intrinsic_others_data.md)
    sc = make_room_scene(0, 160, 120, family="sun")
    args = (sc.rgb, sc.depth, sc.mask, estimate_normals(sc.depth, sc.mask, sc.intrinsics), sc.intrinsics)
    true = np.asarray(sc.lights[0].direction)

    def angle(fit):
        ap = [lt for lt in fit.lights if lt.aperture]
        assert len(ap) == 1
        return np.degrees(np.arccos(np.clip(ap[0].vector @ true, -1, 1)))

    plain = estimate_room_light(*args, clusters=3, aperture_lights=True)
    em = estimate_room_light(*args, clusters=3, aperture_lights=True, aperture_em=3)
    assert angle(plain) > 4 and angle(em) < 3
    assert [lt.kind for lt in em.lights] == ["directional"]
    assert np.mean(em.shadow[sc.key_shadow] < 0.7) > 0.8 and np.mean(em.shadow[sc.key_lit] < 0.7) < 0.03


def test_aperture_options_change_nothing_without_an_aperture_light():
    # the textured plane under the SH environment alone keeps no light: the EM, the fill and the invariant
    # segments act only on a kept aperture light, so the fit is bit-identical
    p = make_plane(1.5, width=128, height=96, checker=True)
    n = estimate_normals(p.depth, p.mask, p.intrinsics)
    args = (p.rgb, p.depth, p.mask, n, p.intrinsics)
    base = estimate_room_light(*args, aperture_lights=True)
    opt = estimate_room_light(*args, aperture_lights=True, aperture_em=3, aperture_fill=1.0, aperture_invariant=True)
    assert base.lights == () and opt.lights == ()
    np.testing.assert_array_equal(base.shading, opt.shading)
    np.testing.assert_array_equal(base.shadow, opt.shadow)


def test_fill_small_holes_known_answer():
    from geo_relight.lightfit import _fill_small_holes

    lit = np.ones((12, 12), bool)
    lit[2:4, 2:4] = False  # a hole of 4 pixels
    lit[6:10, 6:10] = False  # a hole of 16 pixels
    lit[0:3, 9:12] = False  # unlit, but touching the border: not a hole
    got = _fill_small_holes(lit, 4.0)
    assert got[2:4, 2:4].all() and not got[6:10, 6:10].any() and not got[0:3, 9:12].any()
    assert not _fill_small_holes(lit, 16.0)[0:3, 9:12].any() and _fill_small_holes(lit, 16.0)[6:10, 6:10].all()


def test_masked_light_is_rejected_without_a_lit_patch():
    # the textured plane under the SH environment alone: the mask's cost (its boundary's description
    # length) keeps the criterion from explaining the checker by a masked light
    p = make_plane(1.5, width=128, height=96, checker=True)
    n = estimate_normals(p.depth, p.mask, p.intrinsics)
    fit = estimate_room_light(p.rgb, p.depth, p.mask, n, p.intrinsics, masked_lights=True)
    assert fit.lights == ()


def test_mask_grid_helpers_known_answers():
    from geo_relight.lightfit import _bilinear_matrix, _grid_differences

    nx, ny = 5, 4
    node = np.add.outer(2.0 * np.arange(ny), 0.5 * np.arange(nx)).ravel()  # linear in x and y: exact
    gx, gy = np.array([0.0, 1.25, 3.5, 4.0, 7.0]), np.array([0.0, 2.5, 1.0, 3.0, -1.0])  # last: clipped
    got = _bilinear_matrix(gx, gy, nx, ny) @ node
    np.testing.assert_allclose(got, 2.0 * np.clip(gy, 0, ny - 1) + 0.5 * np.clip(gx, 0, nx - 1))
    d = _grid_differences(nx, ny)
    assert d.shape == ((nx - 1) * ny + nx * (ny - 1), nx * ny)
    np.testing.assert_allclose(d @ np.ones(nx * ny), 0.0)  # a constant mask has no roughness
    np.testing.assert_allclose(np.sort(np.unique(np.abs(d @ node))), [0.5, 2.0])


def test_light_fit_arguments_are_checked():
    sc = make_room_scene(0, 64, 48, noise=False)
    args = (sc.rgb, sc.depth, sc.mask, sc.normals, sc.intrinsics)
    for kw, name in (({"max_lights": -1}, "max_lights"), ({"kinds": ("spot",)}, "kinds"),
                     ({"shadow_softness": -0.1}, "shadow_softness"), ({"weight_power": 3.0}, "weight_power"),
                     ({"weight_power": float("nan")}, "weight_power"), ({"mask_cell": 0.0}, "mask_cell"),
                     ({"mask_smooth": -1.0}, "mask_smooth"), ({"mask_rounds": 0}, "mask_rounds"),
                     ({"aperture_em": -1}, "aperture_em"), ({"aperture_em": 1.5}, "aperture_em"),
                     ({"aperture_em_tol": -1.0}, "aperture_em_tol"), ({"aperture_fill": 1.5}, "aperture_fill")):
        with pytest.raises(ValueError, match=name):
            estimate_room_light(*args, **kw)
    assert LIGHT_KINDS == ("point", "directional")


def test_segment_als_from_moments_matches_the_per_sample_rounds():
    # the fit's ALS works on per-segment moments; a round written on the (P, q) design, as the model
    # y = rho[seg] * (basis @ theta) states it, must give the same iterates (to rounding)
    from geo_relight.lightfit import _segment_als

    rng = np.random.default_rng(3)
    p, q, k = 900, 6, 5
    basis = rng.normal(size=(p, q)) + np.r_[3.0, np.zeros(q - 1)]
    seg = rng.integers(0, k - 1, p)  # segment k - 1 has no sample: its ratio must come out 0
    y = rng.uniform(0.5, 1.5, k)[seg] * (basis @ rng.normal(size=q)) + 0.01 * rng.normal(size=p)
    w = rng.uniform(0.2, 1.0, p)
    pen = np.r_[0.0, np.full(q - 1, 0.01)]
    rho, prev = np.ones(k), np.inf
    for _ in range(2000):
        a = rho[seg, None] * basis
        gram = (a * w[:, None]).T @ a
        theta = np.linalg.solve(gram + np.diag(pen * np.trace(gram) / q) + 1e-9 * np.eye(q), (a * w[:, None]).T @ y)
        sfit = basis @ theta
        rho = np.bincount(seg, w * y * sfit, k) / (np.bincount(seg, w * sfit * sfit, k) + 1e-12)
        sse = float(np.sum(w * (y - rho[seg] * sfit) ** 2))
        scale = float(np.median(rho[rho > 0]))
        rho, theta = rho / scale, theta * scale
        if prev - sse <= 1e-9 * sse:
            break
        prev = sse
    theta_m, rho_m, sse_m = _segment_als(y, basis, seg, k, w, 2000, pen)
    np.testing.assert_allclose(theta_m, theta, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(rho_m, rho, rtol=1e-9, atol=1e-12)
    assert rho_m[k - 1] == 0.0
    assert sse_m == pytest.approx(float(np.sum(w * (y - rho[seg] * (basis @ theta)) ** 2)), rel=1e-9)


def test_distinct_rows_counts_up_to_the_cap():
    from geo_relight.lightfit import _distinct_rows

    rng = np.random.default_rng(0)
    for n, levels in [(20000, 1000), (20000, 2), (7, 7), (1, 1)]:
        x = np.round(rng.integers(0, levels, (n, 2)) / levels, 4)
        for cap in (1, 3, 8):
            assert _distinct_rows(x, cap) == min(cap, len(np.unique(x, axis=0)))
