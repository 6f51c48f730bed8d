"""Edits as data (geo_relight.render) and positional point lights, through the Relighter and the ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from geo_relight import envmap, relight, render, sh, synthetic
from geo_relight.camera import Intrinsics

W, H = 128, 96
ENV = np.repeat(sh.irradiance_to_radiance(np.array([3.0, -0.6, -1.0, 0.3, 0.05, 0.1, -0.1, 0.05, 0.1]))[:, None], 3, 1)
CAP = {"type": "add_light", "direction": [0.2, -1.0, -0.3], "radius_deg": 20, "intensity": 5, "color": [1, 0.8, 0.6]}


def floor(box: bool):
    """A 'floor' plane z = 2 m facing the camera; optionally a box top at z = 1.5 m (columns 64-109, rows 24-71)."""
    intr = Intrinsics(100.0, 100.0, 64.0, 48.0, W, H)
    depth = np.full((H, W), 2.0, np.float32)
    if box:
        depth[24:72, 64:110] = 1.5
    normals = np.zeros((H, W, 3), np.float32)
    normals[..., 2] = -1.0
    s = np.full((H, W), 0.5, np.float32)
    r = np.full((H, W, 3), 0.4, np.float32)
    e = np.zeros(9)
    e[0] = 1.0
    return relight.Relighter(r, s, np.ones_like(s), normals, np.ones((H, W), bool), e, depth=depth, intrinsics=intr,
                             denoise=0.0), depth, intr


# --- the contract ----------------------------------------------------------------------------------


def test_parse_add_point_light_defaults_and_errors():
    (op,) = envmap.parse_edits([{"type": "add_point_light", "position": [0, -1, 2], "intensity": 3}])
    assert isinstance(op, envmap.AddPointLight)
    assert op.position == (0.0, -1.0, 2.0) and op.intensity == 3 and op.color == (1, 1, 1) and op.radius_m == 0.05
    assert envmap.parse_edits([op])[0] == op  # re-validated from the dataclass
    bad = [
        ({"position": [0, 0], "intensity": 1}, "edit 1 \\(add_point_light\\): position must be a list of 3"),
        ({"position": [0, 0, 1], "intensity": -1}, "edit 1 \\(add_point_light\\): intensity must be >= 0"),
        ({"position": [0, 0, 1], "intensity": 1, "radius_m": -0.1}, "edit 1 \\(add_point_light\\): radius_m"),
        ({"position": [0, 0, 1], "intensity": 1, "color": [1, -1, 0]}, "color components"),
        ({"intensity": 1}, "missing field 'position'"),
        ({"position": [0, 0, 1], "intensity": 1, "radius_deg": 3}, "unknown field 'radius_deg'"),
    ]
    for raw, match in bad:
        with pytest.raises(ValueError, match=match):
            envmap.parse_edits([{"type": "exposure", "gain": 1}, {"type": "add_point_light", **raw}])


# --- compile_edits -----------------------------------------------------------------------------------


def test_compile_folds_exposure_into_the_step_and_splits_at_gamma():
    edits = [CAP, {"type": "exposure", "gain": 2.0}, {"type": "gamma", "gamma": 0.8},
             {"type": "add_point_light", "position": [0, 0, 1], "intensity": 2, "color": [1, 0.5, 0.25]},
             {"type": "exposure", "gain": 3.0}, {"type": "remove_light", "direction": [0, -1, 0], "radius_deg": 30}]
    st = render.compile_edits(edits, ENV, mean_irradiance=0.7)
    kinds = [type(s).__name__ for s in st.steps]
    assert kinds == ["ShadeStep", "GammaStep", "ShadeStep"]
    first, gamma, last = st.steps
    assert first.gain == 2.0 and gamma.gamma == 0.8 and last.gain == 3.0
    m = float(np.mean(ENV[0])) * sh.sh_basis(np.array([0.0, 0, 1]), 0)[0]
    np.testing.assert_allclose(first.lights[0].rgb, 5 * m * np.array([1, 0.8, 0.6]) * 2.0)  # scaled by the exposure
    assert not np.any(first.sh_delta)  # the cap is a light, not an SH change
    pl = last.lights[0]
    assert pl.kind == "point"
    np.testing.assert_allclose(pl.rgb, 2 * 0.7 * np.array([1, 0.5, 0.25]) * 3.0)
    assert np.any(last.sh_delta)  # the remove_light
    # the environment: the cap, x2, x3, minus the cap product; the point light leaves it alone
    no_point = render.compile_edits([e for e in edits if e["type"] != "add_point_light"], ENV)
    np.testing.assert_allclose(st.environment, no_point.environment)
    assert st.lights == (first.lights[0], pl)
    assert render.compile_edits([], ENV).is_identity


def test_compile_point_light_needs_the_mean_irradiance():
    with pytest.raises(ValueError, match="edit 0 \\(add_point_light\\): needs the mean fitted irradiance"):
        render.compile_edits([{"type": "add_point_light", "position": [0, 0, 1], "intensity": 1}], ENV)


def test_add_light_unit_falls_back_to_the_mean_irradiance_when_the_constant_is_not_positive():
    # an environment whose fitted constant came out negative (all of its light in the z band): before,
    # add_light's unit m = L_00 Y_00 was clipped to 0 and the edit silently added nothing
    neg = ENV.copy()
    neg[0] = -0.2
    st = render.compile_edits([CAP], neg, mean_irradiance=0.9)
    np.testing.assert_allclose(st.lights[0].rgb, 5 * (0.9 / np.pi) * np.array([1, 0.8, 0.6]))
    # without E_bar there is no unit: no light, as before
    assert not np.any(render.compile_edits([CAP], neg).lights[0].rgb)
    # a positive constant keeps its own unit, whatever E_bar
    pos = render.compile_edits([CAP], ENV, mean_irradiance=0.9)
    m = float(np.mean(ENV[0])) * sh.sh_basis(np.array([0.0, 0, 1]), 0)[0]
    np.testing.assert_allclose(pos.lights[0].rgb, 5 * m * np.array([1, 0.8, 0.6]))


def test_ground_truth_unit_is_positive_on_every_room():
    # sun seed 3's true shading fits an SH with a negative constant (-0.40 at 320x240): its add_light ground
    # truth removed light. The ground truth follows the pipeline's rule (E_bar / pi there)
    sc = synthetic.make_room_scene(3, 320, 240, family="sun")
    e = sh.fit_sh(sc.shading, sc.normals, sc.mask, order=2, robust=True)
    assert sh.irradiance_to_radiance(e)[0] < 0
    m = synthetic.mean_radiance(sc)
    assert m == pytest.approx(float(np.mean(sh.eval_sh(e, sc.normals)[sc.mask])) / np.pi) and m > 0


def test_local_environments_take_every_edit():
    local = np.stack([ENV, 0.5 * ENV])
    edits = [CAP, {"type": "remove_light", "direction": [0, -1, 0], "radius_deg": 40}, {"type": "exposure", "gain": 2}]
    st = render.compile_edits(edits, ENV, local_environments=local)
    assert st.n_lightings == 2
    cap = np.outer(st.lights[0].sh, st.lights[0].rgb / 2.0)  # the same light (global m) on every lighting
    for k in range(2):
        after_cap = local[k] + cap
        expect = 2.0 * (after_cap - envmap.cap_product_sh(after_cap, [0, -1, 0], 40))
        np.testing.assert_allclose(st.environments[k], expect, atol=1e-12)
    np.testing.assert_allclose(st.environment, render.compile_edits(edits, ENV).environment)


# --- render_shading on arbitrary samples -----------------------------------------------------------


def test_points_render_like_the_pixels_they_are():
    rel, depth, intr = floor(box=True)
    edits = [CAP, {"type": "add_point_light", "position": [0.3, 0.0, 1.0], "intensity": 2, "radius_m": 0.0},
             {"type": "exposure", "gain": 1.5}]
    img = rel.shade(edits).shading
    state = rel.lighting_state(edits)
    pix = rel.samples()
    idx = np.random.default_rng(0).choice(H * W, 500, replace=False)
    pts = pix.points[idx]
    nrm = pix.normals[idx]
    samples = render.Samples.from_arrays(nrm, shading=pix.shading[idx], detail=pix.detail[idx], points=pts)
    got = render.render_shading(state, samples, visibility=rel.shadows.for_points(pts, nrm)).shading
    np.testing.assert_allclose(got, img[idx], rtol=1e-5, atol=1e-6)
    # without a base shading the points start from the environment's own irradiance
    bare = render.Samples.from_arrays(nrm, points=pts)
    base = render.render_shading(render.compile_edits([], rel.environment0), bare).shading
    np.testing.assert_allclose(base[:, 0], sh.eval_sh(np.r_[1.0, np.zeros(8)], nrm), rtol=1e-5)


def test_gamma_reference_carries_over_to_other_samples():
    rel, _, _ = floor(box=False)
    edits = [CAP, {"type": "gamma", "gamma": 0.6}]
    full = rel.shade(edits)
    assert len(full.gamma_reference) == 1 and full.gamma_reference[0] > 0
    pix = rel.samples()
    few = render.Samples.from_arrays(pix.normals[:10], shading=pix.shading[:10], points=pix.points[:10])
    got = render.render_shading(rel.lighting_state(edits), few, gamma_reference=full.gamma_reference).shading
    np.testing.assert_allclose(got, full.shading[:10], rtol=1e-6)
    with pytest.raises(ValueError, match="gamma_reference must hold 1"):
        render.render_shading(rel.lighting_state(edits), few, gamma_reference=())


def test_render_accepts_a_compiled_state():
    rel, _, _ = floor(box=True)
    state = rel.lighting_state([CAP])
    np.testing.assert_array_equal(rel.render(state), rel.render([CAP]))


# --- point lights through the Relighter -------------------------------------------------------------


@pytest.mark.parametrize("shadows", [False, True])
def test_point_light_falloff_is_exact_on_a_plane(shadows):
    # plane z = 2, light at c = (0.3, -0.2, 1): E = k E_bar cos / d^2 = k E_bar (2 - 1) / d^3, nothing occludes
    rel, depth, intr = floor(box=False)
    from geo_relight.geometry import backproject

    c = np.array([0.3, -0.2, 1.0])
    edit = {"type": "add_point_light", "position": c.tolist(), "intensity": 3.0, "color": [1, 0.5, 0.25],
            "radius_m": 0.1}
    added = rel.render([edit], cast_shadows=shadows) - rel.render([])
    p = backproject(depth, intr)
    d = np.linalg.norm(p - c, axis=-1)
    e_bar = rel.mean_irradiance
    assert e_bar == pytest.approx(sh.eval_sh(np.r_[1.0, np.zeros(8)], np.array([0.0, 0, -1])), rel=1e-6)
    expect = 0.4 * 3.0 * e_bar * (1.0 / d**3)[..., None] * np.array([1, 0.5, 0.25])
    np.testing.assert_allclose(added, expect, rtol=2e-5, atol=1e-7)
    # the foot of the light, 1 m away and facing it, receives k E_bar
    foot = np.unravel_index(np.argmin(d), d.shape)
    assert added[foot][0] / 0.4 == pytest.approx(3.0 * e_bar / d[foot] ** 3, rel=1e-5)


def test_point_light_above_a_box_shadows_its_footprint_only():
    rel, _, _ = floor(box=True)
    light = {"type": "add_point_light", "position": [0.35, 0.0, 1.0], "intensity": 2.0, "radius_m": 0.02}
    base = rel.render([])
    free = (rel.render([light], cast_shadows=False) - base)[..., 0]
    shadowed = (rel.render([light], cast_shadows=True) - base)[..., 0]
    assert free.min() > 0  # every pixel faces the light
    # the box top (x in [0, 0.69] m at z = 1.5) throws its shadow onto the floor at x in [-0.35, 1.03], y in +-0.72:
    # left of the box that is columns 47-63, rows 12-84; the floor farther left and the box top see the light
    umbra = (slice(30, 66), slice(50, 62))
    assert np.all(shadowed[umbra] < 0.02 * free[umbra])
    for lit in ((slice(0, H), slice(0, 36)), (slice(26, 70), slice(66, 108))):
        np.testing.assert_allclose(shadowed[lit], free[lit], rtol=1e-5)
    assert np.all(shadowed <= free + 1e-6)


def test_another_intensity_or_colour_of_a_point_light_costs_no_ray():
    rel, _, _ = floor(box=True)
    light = {"type": "add_point_light", "position": [0.35, 0.0, 1.0], "intensity": 2.0, "radius_m": 0.05}
    a = rel.render([light])
    assert len(rel.shadows) == 1
    b = rel.render([{**light, "intensity": 4.0, "color": [1, 0.7, 0.4]}])
    assert len(rel.shadows) == 1
    np.testing.assert_allclose(b[..., 0] - rel.render([])[..., 0], 2 * (a[..., 0] - rel.render([])[..., 0]),
                               rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(rel.environment([light]), rel.environment([]))  # the environment is untouched


def test_point_light_needs_depth():
    b = floor(box=False)[0]
    rel = relight.Relighter(np.full((H, W, 3), 0.4, np.float32), np.full((H, W), 0.5, np.float32),
                            np.ones((H, W), np.float32), b.samples().normals.reshape(H, W, 3), np.ones((H, W), bool),
                            np.r_[1.0, np.zeros(8)], denoise=0.0)
    with pytest.raises(ValueError, match="add_point_light needs a Relighter built with depth"):
        rel.render([{"type": "add_point_light", "position": [0, 0, 1], "intensity": 1}])


# --- ground truth ----------------------------------------------------------------------------------


def test_render_relit_point_light_known_answer_on_a_plane():
    scene = synthetic.make_plane(1.5, noise=False)
    c = np.array([0.2, -0.1, 0.7])
    edit = {"type": "add_point_light", "position": c.tolist(), "intensity": 2.0, "color": [1, 0.5, 0.2],
            "radius_m": 0.05}
    added = synthetic.render_relit(scene, [edit]) - synthetic.render_relit(scene, [])
    d = np.linalg.norm(scene.points - c, axis=-1)
    e_bar = float(np.mean(scene.shading[scene.mask]))
    expect = scene.exposure * scene.albedo * (2.0 * e_bar * (1.5 - 0.7) / d**3)[..., None] * np.array([1, 0.5, 0.2])
    np.testing.assert_allclose(added, expect, rtol=1e-4, atol=1e-7)
    # exposure after the light scales it too
    both = synthetic.render_relit(scene, [edit, {"type": "exposure", "gain": 2.0}])
    np.testing.assert_allclose(both, 2 * synthetic.render_relit(scene, [edit]), rtol=1e-5)


def test_render_relit_point_light_shadow_of_a_step():
    # box face z = 1.2 for x < 0, wall z = 1.8 for x > 0; a light at (-0.3, 0, 0.9) in front of the box: the box
    # hides it from the wall next to the step (x = 0.1 m: the segment crosses x = 0 at z = 1.58, inside the box)
    # and not from the wall farther right (x = 1.5 m crosses x = 0 at z = 1.05 < 1.2)
    scene = synthetic.make_step(1.2, 1.8, width=160, height=120, noise=False)
    edit = {"type": "add_point_light", "position": [-0.3, 0.0, 0.9], "intensity": 1.0, "radius_m": 0.0}
    added = (synthetic.render_relit(scene, [edit]) - synthetic.render_relit(scene, []))[..., 0]
    x, z = scene.points[..., 0], scene.points[..., 2]
    wall = (z > 1.7) & (np.abs(scene.points[..., 1]) < 0.2)
    near, far = wall & (x > 0.03) & (x < 0.15), wall & (x > 0.6)
    assert near.any() and far.any()
    assert np.all(added[near] == 0)
    to = np.array([-0.3, 0.0, 0.9]) - scene.points
    g = -to[..., 2] / np.linalg.norm(to, axis=-1) ** 3  # n = (0, 0, -1): n . (c - p) = z_p - z_c
    e_bar = float(np.mean(scene.shading[scene.mask]))
    np.testing.assert_allclose(added[far], (scene.exposure * scene.albedo[..., 0] * e_bar * g)[far], rtol=1e-4)


def test_render_relit_point_light_errors():
    scene = synthetic.make_plane(1.5, noise=False)
    with pytest.raises(ValueError, match="edits\\[0\\].*'position'"):
        synthetic.render_relit(scene, [{"type": "add_point_light", "intensity": 1}])
    with pytest.raises(ValueError, match="edits\\[0\\].*'radius_m'"):
        synthetic.render_relit(scene, [{"type": "add_point_light", "position": [0, 0, 1], "intensity": 1,
                                        "radius_m": -1}])


def _floor_box_cache_args():
    """``ShadowCache`` arguments of the floor with a box, fronto-parallel normals."""
    _, depth, intr = floor(box=True)
    n = np.zeros((H, W, 3), np.float32)
    n[..., 2] = -1.0
    return depth, np.ones((H, W), bool), intr, n.reshape(-1, 3)


def test_adaptive_point_visibility_equals_full_sampling_on_clean_depth():
    from geo_relight.visibility import ShadowCache

    args = _floor_box_cache_args()
    fast, full = ShadowCache(*args, point_step=4), ShadowCache(*args, point_step=1)
    for c, r in (([0.35, 0.0, 1.0], 0.05), ([0.1, -0.3, 0.8], 0.15)):
        a, b = fast.point(c, r), full.point(c, r)
        assert np.mean(np.abs(a - b) > 1e-6) < 0.002  # the same rays wherever the coarse pass saw a change
        assert 0.05 < b.mean() < 0.99  # there is a shadow to get right
    with pytest.raises(ValueError, match="point_step"):
        ShadowCache(*args, point_step=0)


def test_adaptive_cap_visibility_equals_full_sampling_on_clean_depth():
    from geo_relight.visibility import ShadowCache, cap_samples, cap_visibility

    args = _floor_box_cache_args()
    fast, full = ShadowCache(*args, cap_step=4), ShadowCache(*args, cap_step=1)
    for d, r in (([0.4, -0.3, -1.0], 20.0), ([-0.6, 0.2, -0.8], 35.0)):
        a, b = fast.cap(d, r), full.cap(d, r)
        assert np.mean(np.abs(a - b) > 1e-6) < 0.005  # the same rays wherever the coarse pass saw a change
        assert 0.05 < b.mean() < 0.99  # there is a shadow to get right
        rc, pts = full.caster(distant=True)
        np.testing.assert_array_equal(b, cap_visibility(rc, pts, full.normals, d, r))
    # pairs given as known are not traced: all known and unblocked is the unshadowed cosine weighting
    rc, pts = full.caster(distant=True)
    k = np.ones((pts.shape[0], int(np.sum(cap_samples([0.4, -0.3, -1.0], 20.0, 32)[1] > 0))), bool)
    lit = cap_visibility(rc, pts, full.normals, [0.4, -0.3, -1.0], 20.0, known=k, blocked=~k)
    np.testing.assert_array_equal(lit[lit > 0], 1.0)
    with pytest.raises(ValueError, match="cap_step"):
        ShadowCache(*args, cap_step=0)


def test_point_t_min_ignores_near_occluders():
    from geo_relight.visibility import ShadowCache

    args = _floor_box_cache_args()
    c = [0.35, 0.0, 1.0]  # the box top is 0.5-0.6 m from the shadowed floor along the shadow rays
    near = ShadowCache(*args, point_t_min=0.0).point(c, 0.0).reshape(H, W)
    far = ShadowCache(*args, point_t_min=0.7).point(c, 0.0).reshape(H, W)
    umbra = (slice(30, 66), slice(50, 62))
    assert near[umbra].max() == 0 and far[umbra].min() == 1
    with pytest.raises(ValueError, match="point_t_min"):
        ShadowCache(*args, point_t_min=-1)
