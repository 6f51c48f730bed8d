"""Tests of geo_relight.synthetic: ground truth built by construction, known answers."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from geo_relight import synthetic as syn
from geo_relight.io import linear_to_srgb

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def room():
    return syn.make_room_scene(7, 160, 120)


@pytest.fixture(scope="module")
def plane():
    return syn.make_plane(1.5, noise=False)


@pytest.fixture(scope="module")
def sphere():
    return syn.make_sphere(0.3, 1.2, noise=False)


@pytest.fixture(scope="module")
def step():
    return syn.make_step(1.2, 1.8, width=160, height=120)


def _shading_of(scene, relit):
    """Back out the per-channel shading of a relit image (albedo > 0 everywhere)."""
    return relit / (scene.exposure * scene.albedo)


def _cap_integral(r_deg):
    """int over the cap of w(theta) cos(theta) d omega, for a normal on the cap axis."""
    from scipy.integrate import quad

    def w(t):
        return min(1.0, max(0.0, (r_deg + 1.0 - math.degrees(t)) / 2.0))

    kinks = [math.radians(max(r_deg - 1.0, 0.0))]
    val, _ = quad(lambda t: w(t) * math.cos(t) * math.sin(t) * 2 * math.pi, 0, math.radians(r_deg + 1),
                  points=kinks, limit=200)
    return val


# --- construction ---------------------------------------------------------------------------------


def test_kinect_sigma_known_values():
    np.testing.assert_allclose(syn.kinect_sigma(np.array([0.4, 2.4])), [0.0012, 0.0012 + 0.0019 * 4.0])


@pytest.mark.parametrize("maker", ["room", "plane", "sphere", "step"])
def test_shapes_and_dtypes(maker, request):
    s = request.getfixturevalue(maker)
    h, w = s.depth.shape
    assert (s.intrinsics.width, s.intrinsics.height) == (w, h)
    expected = {"rgb": ((h, w, 3), np.float32), "rgb8": ((h, w, 3), np.uint8), "depth": ((h, w), np.float32),
                "mask": ((h, w), np.bool_), "depth_clean": ((h, w), np.float32),
                "normals": ((h, w, 3), np.float32), "albedo": ((h, w, 3), np.float32),
                "shading": ((h, w), np.float32), "sh_radiance": ((9,), np.float64)}
    for name, (shape, dtype) in expected.items():
        a = getattr(s, name)
        assert a.shape == shape and a.dtype == dtype, (name, a.shape, a.dtype)
    np.testing.assert_allclose(np.linalg.norm(s.normals, axis=-1), 1.0, atol=1e-5)
    assert np.all(np.sum(s.normals * s.points, -1) < 0), "normals must face the camera"
    assert np.all(s.depth_clean > 0) and np.array_equal(s.mask, s.depth > 0)
    assert np.all(s.shading >= 0) and np.all((s.albedo > 0) & (s.albedo < 1))
    assert s.intrinsics.fx == pytest.approx(525.0 * w / 640)


def test_deterministic_from_seed():
    a, b, c = (syn.make_room_scene(s, 96, 72) for s in (3, 3, 4))
    for name in ("rgb8", "depth", "shading", "albedo", "normals"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert not np.array_equal(a.rgb8, c.rgb8) and not np.allclose(a.sh_radiance, c.sh_radiance)
    clean = syn.make_room_scene(3, 96, 72, noise=False)  # noise is drawn last: same scene, clean capture
    assert np.array_equal(clean.shading, a.shading) and clean.exposure == a.exposure
    assert np.array_equal(clean.depth, clean.depth_clean) and not np.array_equal(a.depth, a.depth_clean)


def test_room_content(room):
    s = room
    up = np.array([0.0, -1.0, 0.0]) @ s.cam_to_world[:3, :3]  # world up in the camera frame
    facing_up = s.normals @ up > 0.99
    assert 0.15 < facing_up.mean() < 0.8, "floor (and box tops) should be visible"
    assert up[1] < -0.9 and up[2] < -0.15, "camera tilted down: world up points back toward the camera"
    furn = [i for i, p in enumerate(s.primitives) if p.furniture]
    assert len(furn) >= 3 and all((s.geometry_ids == i).sum() > 0 for i in furn)
    assert any(s.primitives[i].kind in ("sphere", "cylinder") for i in furn)
    # curvature: many distinct normal directions on furniture, beyond the 5 box/wall orientations
    assert len(np.unique(np.round(s.normals[s.furniture_mask], 2), axis=0)) > 200
    luma = s.rgb_clean @ syn.LUMA
    assert 0.05 <= luma.mean() <= 0.1, "captured dim"
    assert 0 < s.light_visibility.mean() < 1, "the point light casts shadows"
    assert s.ao.min() < 0.7 and np.median(s.ao) > 0.8


def test_room_textured_and_flat_albedo():
    flat = syn.make_room_scene(2, 96, 72, textured=False, noise=False)
    tex = syn.make_room_scene(2, 96, 72, textured=True, noise=False)
    n_flat = max(len(np.unique(flat.albedo[flat.geometry_ids == i], axis=0)) for i in range(len(flat.primitives)))
    n_tex = max(len(np.unique(tex.albedo[tex.geometry_ids == i], axis=0)) for i in range(len(tex.primitives)))
    assert n_flat == 1 and n_tex > 1
    assert np.array_equal(flat.shading, tex.shading), "same scene, only the albedo differs"


def test_plane_normals_and_depth(plane):
    np.testing.assert_allclose(plane.normals, np.broadcast_to([0, 0, -1.0], plane.normals.shape), atol=1e-6)
    np.testing.assert_allclose(plane.depth_clean, 1.5, atol=1e-5)
    np.testing.assert_allclose(plane.ao, 1.0)  # nothing occludes the hemisphere
    e = syn.sh.eval_sh(syn.sh.radiance_to_irradiance(plane.sh_radiance), np.array([0, 0, -1.0]))
    np.testing.assert_allclose(plane.shading, e, rtol=1e-5)  # shading = E_env(n) exactly
    assert plane.mask.all() and np.array_equal(plane.depth, plane.depth_clean)  # noise=False


def test_plane_checker_albedo():
    s = syn.make_plane(1.0, checker=True, checker_size=0.1, noise=False)
    x, y = s.points[..., 0], s.points[..., 1]
    odd = (np.floor(x / 0.1) + np.floor(y / 0.1)) % 2 == 1
    away = (np.abs(x / 0.1 - np.round(x / 0.1)) > 0.05) & (np.abs(y / 0.1 - np.round(y / 0.1)) > 0.05)
    a = s.albedo[..., 0]
    assert len(np.unique(a[away & odd])) == 1 and len(np.unique(a[away & ~odd])) == 1
    assert a[away & odd][0] != a[away & ~odd][0]


def test_sphere_matches_analytic_intersection(sphere):
    c, r = np.array([0.0, 0.0, 1.2]), 0.3
    d = syn._pixel_rays(sphere.intrinsics)
    a, b, cc = np.sum(d * d, -1), -2 * d @ c, c @ c - r * r
    disc = b * b - 4 * a * cc
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    n_true = (d * t[..., None] - c) / r
    inside = (disc > 0) & (n_true[..., 2] < -0.5)  # away from the grazing silhouette
    assert inside.sum() > 500
    # the 96-ring mesh is within ~0.3 mm of the true sphere along its normal; along the ray this
    # grows as 1 / |n.v| (<= 2 at n_z < -0.5), hence 1 mm
    np.testing.assert_allclose(sphere.depth_clean[inside], t[inside], atol=1e-3)
    cos = np.sum(sphere.normals[inside] * n_true[inside], -1)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 0.5
    np.testing.assert_allclose(sphere.normals[disc < 0], np.broadcast_to([0, 0, -1.0], (int((disc < 0).sum()), 3)),
                               atol=1e-6)


# --- lighting families ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def families():
    return {f: syn.make_room_scene(5, 128, 96, family=f, noise=False) for f in syn.ROOM_FAMILIES}


def _light_part(s):
    """``shading_rgb - E_env(n) AO``: what the scene's lights add, per channel."""
    e = np.maximum(syn.sh.eval_sh(syn.sh.radiance_to_irradiance(s.sh_radiance), s.normals.astype(np.float64)), 0)
    return s.shading_rgb.astype(np.float64) - (e * s.ao)[..., None]


def test_point_family_is_the_default_room():
    a, b = syn.make_room_scene(3, 96, 72), syn.make_room_scene(3, 96, 72, family="point")
    for name in ("rgb8", "depth", "shading", "shading_rgb", "albedo", "light_visibility", "key_shadow"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert np.array_equal(a.shading_rgb, np.repeat(a.shading[..., None], 3, axis=2))  # white light
    assert len(a.lights) == 1 and a.lights[0].kind == "point" and a.family == "point"
    np.testing.assert_array_equal(a.lights[0].position, a.light_position)
    assert np.array_equal(a.rgb_clean, (a.exposure * a.albedo * a.shading[..., None]).astype(np.float32))
    assert np.array_equal(a.key_shadow, (a.light_visibility == 0) & (np.sum(a.normals * (a.light_position - a.points),
                                                                             -1) > 0))


def test_families_share_the_room(families):
    ref = families["point"]
    for f, s in families.items():
        assert s.family == f
        # the near wall (with the sun's window) is behind the camera: every family sees the same surfaces
        assert np.array_equal(s.depth_clean, ref.depth_clean) and np.array_equal(s.albedo, ref.albedo), f
        np.testing.assert_allclose(s.shading, s.shading_rgb @ syn.LUMA, rtol=1e-5, atol=1e-7)
        assert np.array_equal(s.key_shadow & s.key_lit, np.zeros_like(s.key_shadow))
        assert 0.01 < s.key_shadow.mean() and 0.02 < s.key_lit.mean()
        assert 0.05 <= float((s.rgb_clean @ syn.LUMA).mean()) <= 0.1, "captured dim"
        relit = syn.render_relit(s, [{"type": "exposure", "gain": 1.0}])
        np.testing.assert_allclose(relit, s.rgb_clean, rtol=1e-6)  # the truth uses the colour shading


def test_sun_family_known_answer(families):
    s = families["sun"]
    (sun,) = s.lights
    assert sun.kind == "directional" and s.light_intensity == 0
    d = np.asarray(sun.direction)
    assert abs(np.linalg.norm(d) - 1) < 1e-9
    up = np.array([0.0, -1.0, 0.0]) @ s.cam_to_world[:3, :3]
    assert d @ up > 0.2, "the sun is above the horizon"
    # lights part = I max(0, n.d) color where the sun is seen, 0 in its cast shadow
    expect = sun.intensity * np.maximum(s.normals.astype(np.float64) @ d, 0)[..., None] * sun.color
    part = _light_part(s)
    np.testing.assert_allclose(part[s.key_lit], expect[s.key_lit], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(part[s.key_shadow], 0.0, atol=1e-5)
    # the window frame and the furniture both shadow: the lit patch is a minority of the floor
    assert 0.05 < s.key_lit.mean() < 0.6
    assert np.array_equal(s.key_lit, (s.light_visibility > 0.5) & (s.normals @ d > 0))


def test_two_lights_family_has_coloured_shading(families):
    s = families["two_lights"]
    a, b = s.lights
    assert a.kind == b.kind == "point" and not np.allclose(a.color, b.color)
    for lt in (a, b):
        assert float(np.asarray(lt.color) @ syn.LUMA) == pytest.approx(1.0)
    chroma = s.shading_rgb[..., 0] / s.shading_rgb[..., 2]
    assert np.percentile(chroma, 95) / np.percentile(chroma, 5) > 1.1, "the shading changes colour in the image"
    # both lights hang below the ceiling, on different sides
    assert np.linalg.norm(np.asarray(a.position) - np.asarray(b.position)) > 0.5


def test_lamp_wall_family(families):
    s = families["lamp_wall"]
    (lamp,) = s.lights
    walls = [p for p in s.primitives if p.name == "wall_far"]
    v = walls[0].vertices.astype(np.float64)
    nrm = np.cross(v[1] - v[0], v[3] - v[0])
    nrm /= np.linalg.norm(nrm)
    dist = abs((np.asarray(lamp.position) - v[0]) @ nrm)
    assert 0.15 < dist < 0.45
    part = _light_part(s) @ syn.LUMA
    far = s.geometry_ids == [p.name for p in s.primitives].index("wall_far")
    # the lamp's irradiance on the far wall peaks where the wall is nearest to it
    pk = np.unravel_index(np.argmax(np.where(far, part, 0)), part.shape)
    assert np.linalg.norm(s.points[pk] - lamp.position) < dist + 0.3


def test_bad_family_raises():
    with pytest.raises(ValueError, match="family"):
        syn.make_room_scene(0, 32, 24, family="candle")


# --- capture and depth noise ------------------------------------------------------------------------


def test_capture_without_noise_is_exact_quantisation(plane):
    s = syn.make_sphere(noise=False, checker=True)
    expect = np.round(linear_to_srgb(s.rgb_clean) * 255).astype(np.uint8)
    assert np.abs(expect.astype(int) - s.rgb8.astype(int)).max() <= 1  # float32 rounding ties


def test_capture_noise_follows_sensor_model():
    s = syn.make_room_scene(1, 160, 120)
    x = s.rgb_clean.astype(np.float64)
    z = (s.rgb - x) / np.sqrt(s.shot_noise * x + s.read_noise**2)
    sel = x > 0.02  # clipping at 0 biases the darkest pixels
    assert sel.mean() > 0.3
    assert abs(z[sel].mean()) < 0.05
    assert 0.9 < z[sel].std() < 1.1  # 8-bit steps add < 0.3 % of the noise variance at these levels


@pytest.mark.parametrize("distance", [1.0, 3.0])
def test_depth_noise_matches_kinect_sigma(distance):
    s = syn.make_plane(distance, width=160, height=120, holes=False)
    err = (s.depth - s.depth_clean).astype(np.float64)
    assert s.mask.all()
    np.testing.assert_allclose(np.round(s.depth * 1000) / 1000, s.depth, atol=1e-6)  # millimetre steps
    expect = math.sqrt(syn.kinect_sigma(distance) ** 2 + 1e-6 / 12)  # + uniform quantisation error
    assert err.std() == pytest.approx(expect, rel=0.1)
    corr = np.corrcoef(err[:, :-1].ravel(), err[:, 1:].ravel())[0, 1]
    assert corr > 0.3, "noise is spatially correlated"


def test_holes_at_depth_discontinuities(step):
    cx = step.intrinsics.cx
    u = np.arange(step.depth.shape[1])
    edge = np.abs(u - cx) < 1.0
    far = np.abs(u - cx) > 6
    assert (~step.mask[:, edge]).mean() > 0.95
    assert (~step.mask[:, far]).mean() < 0.05  # only the random dropouts
    # no holes without noise unless asked for
    assert syn.make_step(width=160, height=120, noise=False).mask.all()
    assert not syn.make_step(width=160, height=120, noise=False, holes=True).mask[:, edge].any()


def test_room_holes_at_silhouettes(room):
    z = room.depth_clean
    jump = np.abs(np.diff(z, axis=1)) / z[:, :-1] > 0.2
    sil = np.zeros_like(z, bool)
    sil[:, :-1] |= jump
    sil[:, 1:] |= jump
    assert sil.sum() > 50
    assert (~room.mask[sil]).mean() > 0.95
    assert 0.7 < room.mask.mean() < 0.99


# --- ground-truth relighting --------------------------------------------------------------------------


def test_relit_identity_and_zero_intensity(room):
    clean = room.rgb_clean
    np.testing.assert_allclose(syn.render_relit(room, []), clean, rtol=1e-6)
    zero = syn.render_relit(room, [{"type": "add_light", "direction": [0, -1, 0], "radius_deg": 10, "intensity": 0}])
    np.testing.assert_allclose(zero, clean, rtol=1e-6)


@pytest.mark.parametrize("r_deg", [0.5, 3.0, 15.0, 60.0])
def test_add_light_known_answer_on_plane(plane, r_deg):
    # the plane faces the light: dE = k m int_cap w cos d omega, with m from the SH fit
    k = 2.0
    out = syn.render_relit(plane, [{"type": "add_light", "direction": [0, 0, -1], "radius_deg": r_deg, "intensity": k}])
    de = _shading_of(plane, out) - plane.shading[..., None]
    m = syn.mean_radiance(plane)
    assert m == pytest.approx(plane.mean_radiance)
    np.testing.assert_allclose(de, k * m * _cap_integral(r_deg), rtol=2e-3)  # quadrature of the soft cap edge


def test_add_light_oblique_is_cosine_weighted(plane):
    d = np.array([0.6, 0.0, -0.8])
    ops = [{"type": "add_light", "direction": (3 * d).tolist(), "radius_deg": 10, "intensity": 1}]  # unnormalised
    de = _shading_of(plane, syn.render_relit(plane, ops)) - plane.shading[..., None]
    np.testing.assert_allclose(de, plane.mean_radiance * _cap_integral(10) * 0.8, rtol=2e-3)


def test_add_light_brightens_surfaces_facing_it(sphere):
    d = np.array([-1.0, -1.0, -1.0]) / math.sqrt(3)
    ops = [{"type": "add_light", "direction": d.tolist(), "radius_deg": 5, "intensity": 50}]
    de = (_shading_of(sphere, syn.render_relit(sphere, ops)) - sphere.shading[..., None])[..., 0]
    ball = sphere.furniture_mask
    cos = sphere.normals @ d
    assert np.abs(de[ball & (cos < -0.2)]).max() < 1e-5 * de.max()  # facing away: nothing (float32 round-off)
    facing = ball & (cos > 0.8)
    ratio = de[facing] / cos[facing]
    assert ratio.std() / ratio.mean() < 0.02  # Lambertian on the lit side
    assert np.corrcoef(de[ball & (cos > 0.2)], cos[ball & (cos > 0.2)])[0, 1] > 0.99


def test_furniture_casts_shadow_of_added_light(step):
    # light from the left: the box (x < 0, z in [1.2, 1.8]) shades the wall for x < 0.6 m
    ops = [{"type": "add_light", "direction": [-1, 0, -1], "radius_deg": 3, "intensity": 20}]
    de = (_shading_of(step, syn.render_relit(step, ops)) - step.shading[..., None])[..., 0]
    x = step.points[..., 0]
    wall = ~step.furniture_mask
    shadow, lit = wall & (x > 0.05) & (x < 0.5), wall & (x > 0.75)
    assert shadow.sum() > 100 and lit.sum() > 100
    assert de[shadow].max() < 0.02 * de[lit].mean()
    np.testing.assert_allclose(de[lit], de[lit].mean(), rtol=1e-3)  # plane, fully visible


def test_room_shell_does_not_occlude_added_light(room):
    # light straight from world-up: the ceiling must not block it, so bare floor gets the full dE
    up = np.array([0.0, -1.0, 0.0]) @ room.cam_to_world[:3, :3]
    k = 5.0
    ops = [{"type": "add_light", "direction": up.tolist(), "radius_deg": 8, "intensity": k}]
    de = (_shading_of(room, syn.render_relit(room, ops)) - room.shading[..., None])[..., 0]
    floor = room.geometry_ids == 0
    free = k * room.mean_radiance * _cap_integral(8)
    assert np.median(de[floor]) == pytest.approx(free, rel=5e-3)
    # floor points whose upward ray hits furniture (checked independently) are in its shadow
    rc = syn.build_raycasting_scene(room, furniture_only=True)
    o = room.points[floor] + 4e-3 * room.normals[floor]
    rays = np.concatenate([o, np.broadcast_to(up, o.shape)], -1).astype(np.float32)
    under = rc.test_occlusions(rays).numpy()
    assert under.sum() > 5
    assert np.median(de[floor][under]) < 0.5 * free, "furniture shades part of the floor"


def test_colored_light_and_edit_order(sphere):
    ops = [{"type": "add_light", "direction": [0, 0, -1], "radius_deg": 20, "intensity": 3, "color": [1, 0, 0]}]
    out = syn.render_relit(sphere, ops)
    clean = sphere.rgb_clean
    assert np.all(out[..., 0] >= clean[..., 0] - 1e-7) and (out[..., 0] > clean[..., 0] * 1.01).mean() > 0.5
    np.testing.assert_allclose(out[..., 1:], clean[..., 1:], rtol=1e-6)
    both = syn.render_relit(sphere, ops + [{"type": "exposure", "gain": 0.5}])
    np.testing.assert_allclose(both, 0.5 * out, rtol=1e-5)


def test_exposure_and_gamma_known_answers(room):
    clean = room.rgb_clean
    np.testing.assert_allclose(syn.render_relit(room, [{"type": "exposure", "gain": 2.5}]), 2.5 * clean, rtol=1e-5)
    s = room.shading.astype(np.float64)
    s_ref = np.percentile(s[room.mask], 99)
    g = syn.render_relit(room, [{"type": "gamma", "gamma": 0.5}])
    expect = room.exposure * room.albedo * (s_ref * np.sqrt(s / s_ref))[..., None]
    np.testing.assert_allclose(g, expect, rtol=1e-5)
    np.testing.assert_allclose(syn.render_relit(room, [{"type": "gamma", "gamma": 1.0}]), clean, rtol=1e-5)
    # order: gain then gamma (S_ref stays that of the true shading)
    gg = syn.render_relit(room, [{"type": "exposure", "gain": 2.0}, {"type": "gamma", "gamma": 0.5}])
    np.testing.assert_allclose(gg, room.exposure * room.albedo * (s_ref * np.sqrt(2 * s / s_ref))[..., None],
                               rtol=1e-5)


@pytest.mark.parametrize(
    ("edits", "match"),
    [
        ([{"type": "exposure", "gain": 1}, {"type": "relight_all"}], r"edits\[1\].*relight_all"),
        ([{"type": "add_light", "direction": [0, 0, 0], "radius_deg": 5, "intensity": 1}], r"edits\[0\].*non-zero"),
        ([{"type": "add_light", "direction": [0, 0, 1], "intensity": 1}], r"edits\[0\].*radius_deg"),
        ([{"type": "add_light", "direction": [0, 1], "radius_deg": 5, "intensity": 1}], r"edits\[0\].*direction"),
        ([{"type": "exposure", "gain": -1}], r"edits\[0\].*gain"),
        ([{"type": "gamma", "gamma": 0}, {"type": "exposure", "gain": 1}], r"edits\[0\].*gamma"),
        ([{"type": "exposure", "gain": 1}, {"type": "exposure", "gain": 1}, "gain"], r"edits\[2\].*dict"),
        ({"type": "exposure", "gain": 1}, r"list"),
    ],
)
def test_bad_edits_raise(plane, edits, match):
    with pytest.raises(ValueError, match=match):
        syn.render_relit(plane, edits)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="width"):
        syn.make_room_scene(0, 0, 10)
    with pytest.raises(ValueError, match="near"):
        syn.make_step(2.0, 1.0)
    with pytest.raises(TypeError, match="SyntheticScene"):
        syn.render_relit(np.zeros((4, 4)), [])


# --- files ------------------------------------------------------------------------------------------


def test_save_scene_round_trip(tmp_path, step):
    import cv2

    paths = syn.save_scene(step, tmp_path / "scene")
    assert set(paths) == {"color", "depth", "intrinsics", "gt"} and all(p.is_file() for p in paths.values())
    color = cv2.cvtColor(cv2.imread(str(paths["color"]), cv2.IMREAD_UNCHANGED), cv2.COLOR_BGR2RGB)
    assert np.array_equal(color, step.rgb8)
    depth = cv2.imread(str(paths["depth"]), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and np.array_equal(depth == 0, ~step.mask)
    np.testing.assert_allclose(depth / 1000.0, step.depth, atol=1e-6)
    intr = json.loads(paths["intrinsics"].read_text())
    np.testing.assert_allclose(np.reshape(intr["intrinsic_matrix"], (3, 3)).T, step.intrinsics.K)
    gt = np.load(paths["gt"])
    for name in ("depth_clean", "normals", "albedo", "shading", "sh_radiance", "shading_rgb", "key_shadow"):
        assert np.array_equal(gt[name], getattr(step, name)), name
    assert float(gt["exposure"]) == step.exposure


def test_save_scene_records_the_lights(tmp_path):
    s = syn.make_room_scene(2, 64, 48, family="two_lights", noise=False)
    gt = np.load(syn.save_scene(s, tmp_path / "two")["gt"])
    assert list(gt["light_kinds"]) == ["point", "point"] and str(gt["family"]) == "two_lights"
    np.testing.assert_allclose(gt["light_vectors"], [lt.position for lt in s.lights])
    np.testing.assert_allclose(gt["light_colors"], [lt.color for lt in s.lights])


def test_make_synthetic_cli(tmp_path):
    out = tmp_path / "cli"
    cmd = [sys.executable, str(ROOT / "data_scripts" / "make_synthetic.py"), "--seed", "2", "--size", "64x48",
           "--out", str(out)]
    subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=120)
    assert json.loads((out / "intrinsics.json").read_text())["width"] == 64
    assert (out / "color.png").is_file() and (out / "gt.npz").is_file()
    bad = subprocess.run(cmd[:-4] + ["--size", "64by48", "--out", str(out)], capture_output=True, text=True)
    assert bad.returncode != 0 and "size" in bad.stderr


def test_make_room_views_are_one_room():
    views = syn.make_room_views(2, 96, 72, n_views=3, baseline=0.4)
    first = syn.make_room_scene(2, 96, 72)
    assert np.array_equal(views[0].rgb8, first.rgb8) and np.array_equal(views[0].depth, first.depth)
    assert len({v.exposure for v in views}) == 1  # locked exposure
    c = [v.cam_to_world[:3, 3] for v in views]
    assert np.linalg.norm(c[1] - c[0]) == pytest.approx(0.4) and np.linalg.norm(c[2] - c[0]) == pytest.approx(0.4)
    k = views[0].intrinsics.K
    for v in views[1:]:
        rel = np.linalg.inv(v.cam_to_world) @ views[0].cam_to_world
        x = views[0].points.reshape(-1, 3) @ rel[:3, :3].T + rel[:3, 3]
        uvw = x @ k.T
        u, w = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        ui, wi = np.round(u).astype(int), np.round(w).astype(int)
        ok = (ui >= 0) & (ui < 96) & (wi >= 0) & (wi < 72) & (np.abs(u - ui) < 0.2) & (np.abs(w - wi) < 0.2)
        ok[ok] &= np.abs(v.depth_clean[wi[ok], ui[ok]] - x[ok, 2]) < 0.005 * x[ok, 2]
        assert ok.sum() > 300
        # Lambertian and one exposure: a world point has the same clean colour in both views
        a, b = views[0].rgb_clean.reshape(-1, 3)[ok], v.rgb_clean[wi[ok], ui[ok]]
        assert np.median(np.abs(a - b) / (a + 1e-3)) < 0.01
        # the same world environment
        np.testing.assert_allclose(v.sh_radiance[0], views[0].sh_radiance[0], rtol=1e-3)
        assert not np.array_equal(v.rgb8, views[0].rgb8)
    with pytest.raises(ValueError, match="poses"):
        syn.make_room_views(2, 96, 72, poses=[np.eye(3)])
    with pytest.raises(ValueError, match="vertical"):
        syn.look_at([0, 0, 0], [0, 1, 0])
