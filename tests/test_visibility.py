"""Shadow casting on the depth mesh: known answers on a floor, a box and a room corner."""

import numpy as np
import pytest

from geo_relight import visibility as vis
from geo_relight.camera import Intrinsics
from geo_relight.render import CapLight

W, H = 128, 96


def floor_and_box(box=True):
    """A 'floor' plane at z = 2 m facing the camera and a box whose top is at z = 1.5 m (columns 64-109, rows 24-71)."""
    intr = Intrinsics(100.0, 100.0, 64.0, 48.0, W, H)
    depth = np.full((H, W), 2.0, np.float32)
    if box:
        depth[24:72, 64:110] = 1.5
    normals = np.zeros((H, W, 3), np.float32)
    normals[..., 2] = -1.0
    return depth, np.ones((H, W), bool), intr, normals


def test_disk_samples_are_uniform_in_area():
    d = vis.disk_samples(4000)
    r = np.linalg.norm(d, axis=1)
    assert r.max() <= 1.0
    assert np.mean(r < 0.5) == pytest.approx(0.25, abs=0.005)  # area fraction of the inner half-radius disk
    np.testing.assert_allclose(d.mean(axis=0), 0.0, atol=0.01)
    with pytest.raises(ValueError, match="n must be"):
        vis.disk_samples(0)


def test_point_irradiance_is_inverse_square_with_cosine_on_a_plane():
    # plane z = 2 facing the camera, light at (0.3, -0.2, 1): E = cos / d^2 = (z_p - z_c) / d^3 exactly
    depth, _, intr, normals = floor_and_box(box=False)
    from geo_relight.geometry import backproject

    p = backproject(depth, intr).reshape(-1, 3)
    c = np.array([0.3, -0.2, 1.0])
    e = vis.point_irradiance(p, normals.reshape(-1, 3), c)
    d = np.linalg.norm(p - c, axis=1)
    np.testing.assert_allclose(e, (2.0 - 1.0) / d**3, rtol=1e-5)
    # the foot of the light, 1 m away, facing it: exactly 1
    foot = np.argmin(np.linalg.norm(p[:, :2] - c[:2], axis=1))
    assert e[foot] == pytest.approx(1.0 / np.linalg.norm(p[foot] - c) ** 3, rel=1e-6)
    # a light behind the plane adds nothing
    assert np.all(vis.point_irradiance(p, normals.reshape(-1, 3), [0, 0, 3.0]) == 0)


def test_point_light_above_a_box_shadows_its_footprint_only():
    depth, valid, intr, normals = floor_and_box()
    cache = vis.ShadowCache(depth, valid, intr, normals)
    # 0.5 m in front of the box top and right of it: a floor point (x, y, 2) reaches the box top's
    # plane z = 1.5 at (0.5 x + 0.5, 0.5 y): in the box for x in [-1, 0.38], |y| < 0.72, i.e. the
    # visible floor left of the box, columns 14-63, rows 12-84
    light = np.array([1.0, 0.0, 1.0])
    v = cache.point(light, 0.0).reshape(H, W)
    assert np.all(v[20:76, 20:60] == 0)
    # the box top itself, and floor far from the box, see the light
    assert np.all(v[30:66, 70:104] == 1)
    assert np.all(v[:, :8] == 1) and np.all(v[:, 112:] == 1)
    assert len(cache) == 1
    np.testing.assert_array_equal(cache.point(light + 1e-12, 0.0).reshape(H, W), v)  # cached
    assert len(cache) == 1


def test_soft_point_light_has_a_penumbra_that_grows_with_the_radius():
    depth, valid, intr, normals = floor_and_box()
    cache = vis.ShadowCache(depth, valid, intr, normals, point_samples_n=32)
    light = np.array([1.0, 0.0, 1.0])
    hard = cache.point(light, 0.0).reshape(H, W)
    soft = cache.point(light, 0.1).reshape(H, W)
    softer = cache.point(light, 0.25).reshape(H, W)
    edge = (hard == 0)[:, :64]
    partial = lambda v: np.mean((v > 0.02) & (v < 0.98))  # noqa: E731
    assert partial(hard) == 0  # a point light: visible or not
    assert partial(soft) > 0 and partial(softer) > partial(soft)
    assert softer[:, :64][edge].mean() > soft[:, :64][edge].mean() > 0  # light reaches into the hard umbra
    assert np.all(soft[:, 112:] == 1)  # far from the box: unshadowed whatever the radius
    with pytest.raises(ValueError, match="radius_m"):
        cache.point(light, -0.1)


def test_cap_visibility_matches_the_relighters():
    from geo_relight import relight

    depth, valid, intr, normals = floor_and_box()
    cache = vis.ShadowCache(depth, valid, intr, normals)
    v = cache.cap([1.0, 0.0, -0.6], 4.0)
    assert v.dtype == np.float32 and v.shape == (H * W,)
    assert 0 <= v.min() and v.max() <= 1 and v.min() < 0.05  # the box's umbra on the floor
    r = np.full((H, W, 3), 0.4, np.float32)
    s = np.full((H, W), 0.5, np.float32)
    e = np.zeros(9)
    e[0] = 1.0
    rel = relight.Relighter(r, s, np.ones_like(s), normals, valid, e, depth=depth, intrinsics=intr, denoise=0.0)
    np.testing.assert_array_equal(rel.visibility([1.0, 0.0, -0.6], 4.0).ravel(), v)


def test_point_light_is_shadowed_by_walls_but_caps_are_not():
    # distant caps ignore the room shell (the light is outside the room); a point light is inside it
    depth, valid, intr, normals = floor_and_box(box=False)
    cache = vis.ShadowCache(depth, valid, intr, normals)
    assert cache.caster(distant=True)[0] is not cache.caster(distant=False)[0]
    behind_wall = np.array([0.0, 0.0, 2.5])
    assert np.all(cache.point(behind_wall) == 0)


def test_directional_light_terms_cosine_and_shadow():
    # a floor-like wall at z = 2 with a box in front of its left half: a sun from straight ahead of the
    # wall (toward the camera) lights the wall with cos = 1 except behind the box
    from geo_relight.camera import Intrinsics
    from geo_relight.geometry import depth_raycaster
    from geo_relight.visibility import directional_light_terms

    h, w = 40, 60
    k = Intrinsics(fx=50.0, fy=50.0, cx=w / 2 - 0.5, cy=h / 2 - 0.5, width=w, height=h)
    z = np.full((h, w), 2.0, np.float32)
    z[10:30, 5:25] = 1.0  # the box face, 1 m in front of the wall
    rc, pts = depth_raycaster(z, np.ones((h, w), bool), k)
    pts = pts.reshape(-1, 3)
    nrm = np.tile([0.0, 0.0, -1.0], (h * w, 1))
    up = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [-np.sin(0.5), 0.0, -np.cos(0.5)]])
    g = directional_light_terms(rc, pts, nrm, up)
    assert g.shape == (3, h * w)
    lit = g[0].reshape(h, w)
    np.testing.assert_allclose(lit[:, 40:], 1.0)  # the wall away from the box faces the sun
    np.testing.assert_allclose(lit[15:25, 10:20], 1.0)  # the box face too
    assert np.all(g[1] == 0)  # a sun behind the wall: every surface faces away
    # from the left at 0.5 rad: a wall point at x sees the box plane 1 m nearer at x - tan(0.5) m, so
    # the box (x in [-0.49, -0.11] m) shadows the wall at x in [0.06, 0.44] m, columns 31-40;
    obl = g[2].reshape(h, w)
    np.testing.assert_allclose(obl[15:25, 45:55], np.cos(0.5), rtol=1e-6)
    assert np.all(obl[16:24, 32:40] == 0)  # rows: the box spans y in [-0.19, 0.19] m, rows 15-24 at z = 2
    np.testing.assert_allclose(obl[15:25, 10:20], np.cos(0.5), rtol=1e-6)  # the box face is lit


def _plane(n=40, z=2.0, spacing=0.02):
    """A fronto-parallel square grid of points at depth z, normals toward the camera."""
    u = (np.arange(n) - n / 2) * spacing
    x, y = np.meshgrid(u, u)
    pts = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1).astype(np.float32)
    return pts, np.tile(np.float32([0, 0, -1]), (len(pts), 1))


def test_splats_shadow_like_the_surface_and_not_themselves():
    pts, nrm = _plane(60, z=3.0, spacing=0.02)  # 1.2 m floor seen from the front
    rng = np.random.default_rng(3)
    noisy = pts + rng.normal(0, 0.002, pts.shape).astype(np.float32)  # 2 mm depth noise
    roof, rn = _plane(12, z=2.7, spacing=0.02)  # a 0.24 m square 0.3 m in front
    cloud = np.concatenate([noisy, roof])
    normals = np.concatenate([nrm, rn])
    g = vis.GeometryShadows(cloud, normals, drop_shell=False)
    lt = CapLight(np.array([0.0, 0.0, -1.0]), 5.0, np.ones(3))
    v = g(lt)[: len(pts)]
    x, y = pts[:, 0], pts[:, 1]
    under = (np.abs(x) < 0.08) & (np.abs(y) < 0.08)
    # splats fatten an occluder by their half-size, 3 x the 4th-neighbour distance (0.07 m here): the roof
    # (0.12 m from its centre) shadows out to 0.12 + 0.07 + its 5-degree penumbra (0.03 m)
    free = (np.abs(x) > 0.25) | (np.abs(y) > 0.25)
    assert v[under].max() < 0.05
    assert v[free].min() > 0.9 and v[free].mean() > 0.999
    floor_only = vis.GeometryShadows(noisy, nrm, drop_shell=False)
    assert floor_only(lt).min() == 1.0  # no self-shadowing of the noisy floor's splats
    assert len(g) == 1 and g(lt) is g(lt)  # cached per light geometry
    r = vis.splat_radii(cloud)
    assert r.shape == (len(cloud),) and np.median(r) == pytest.approx(3 * 0.02 * np.sqrt(2), rel=0.3)
    sub = g.for_points(pts[under], nrm[under])
    assert sub(lt).max() < 0.05
    with pytest.raises(ValueError, match="triangles must index"):
        vis.GeometryShadows(pts, nrm, triangles=[[0, 1, 10**6]])
