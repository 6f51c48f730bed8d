import numpy as np
import pytest

from geo_relight import geometry as g
from geo_relight.camera import Intrinsics

INTR = Intrinsics(100.0, 100.0, 63.5, 47.5, 128, 96)


def _sphere_depth(center, r, intr=INTR):
    """Exact z of a sphere seen through each pixel (ray-sphere intersection), 0 where missed."""
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], -1)
    c = np.asarray(center, float)
    a = np.sum(rays * rays, -1)
    b = -2 * rays @ c
    disc = b * b - 4 * a * (c @ c - r * r)
    t = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0)
    return np.where(disc > 0, t, 0).astype(np.float32)


def test_backproject_known_answer_and_round_trip():
    z = np.full((96, 128), 2.0, np.float32)
    z[0, 0] = 0
    p = g.backproject(z, INTR)
    assert p.dtype == np.float32 and p.shape == (96, 128, 3)
    assert np.all(p[0, 0] == 0)
    np.testing.assert_allclose(p[10, 20], [(20 - 63.5) * 2 / 100, (10 - 47.5) * 2 / 100, 2.0], rtol=1e-6)
    # project back: returns the pixel grid
    u = p[..., 0] * INTR.fx / p[..., 2].clip(1e-9) + INTR.cx
    v = p[..., 1] * INTR.fy / p[..., 2].clip(1e-9) + INTR.cy
    uu, vv = np.meshgrid(np.arange(128), np.arange(96))
    np.testing.assert_allclose(u[z > 0], uu[z > 0], atol=1e-4)
    np.testing.assert_allclose(v[z > 0], vv[z > 0], atol=1e-4)


def test_plane_normal_faces_camera():
    n = g.estimate_normals(np.full((96, 128), 1.5, np.float32), None, INTR)
    assert n.dtype == np.float32
    np.testing.assert_allclose(n[5:-5, 5:-5].reshape(-1, 3), [[0, 0, -1]] * (86 * 118), atol=1e-5)


def test_tilted_plane_normal():
    # plane z = 2 + 0.5 y  ->  normal ~ (0, 0.5, -1)/|.| facing the camera
    u, v = np.meshgrid(np.arange(128), np.arange(96))
    yr = (v - INTR.cy) / INTR.fy
    z = (2.0 / (1 - 0.5 * yr)).astype(np.float32)
    n = g.estimate_normals(z, None, INTR)
    expect = np.array([0, 0.5, -1]) / np.linalg.norm([0, 0.5, -1])
    np.testing.assert_allclose(n[10:-10, 10:-10].reshape(-1, 3).mean(0), expect, atol=1e-3)


def test_sphere_normals_are_radial():
    c, r = np.array([0.0, 0.0, 1.2]), 0.35
    z = _sphere_depth(c, r)
    mask = z > 0
    n = g.estimate_normals(z, mask, INTR, g.NormalConfig(radius=0.03, max_nn=30))
    p = g.backproject(z, INTR)
    truth = (p - c) / r
    inner = mask & (np.linalg.norm(p[..., :2] - c[:2], axis=-1) < 0.7 * r)
    cos = np.sum(n[inner] * truth[inner], -1)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).mean() < 1.0
    assert np.all(np.sum(n[mask] * p[mask], -1) < 0)  # facing the camera
    assert np.all(n[~mask] == 0)


def test_cloud_order_colors_and_normals():
    z = np.full((96, 128), 2.0, np.float32)
    mask = np.zeros_like(z, bool)
    mask[10:20, 30:50] = True
    rgb = np.zeros((96, 128, 3), np.float32)
    rgb[..., 1] = 1.0
    cloud = g.depth_to_cloud(z, mask, INTR, rgb=rgb, normals=np.dstack([np.zeros_like(z)] * 2 + [-np.ones_like(z)]))
    pts = np.asarray(cloud.points)
    assert len(pts) == mask.sum()
    first = np.argwhere(mask)[0]
    np.testing.assert_allclose(pts[0], g.backproject(z, INTR)[tuple(first)], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(cloud.colors)[0], [0, 1, 0])
    np.testing.assert_allclose(np.asarray(cloud.normals)[0], [0, 0, -1])


def test_mesh_cut_at_step_edge_and_raycastable():
    import open3d as o3d

    z = np.full((96, 128), 1.0, np.float32)
    z[:, 64:] = 2.0  # a step edge
    mesh = g.depth_to_mesh(z, None, INTR, max_jump=0.05)
    tris = np.asarray(mesh.triangles)
    cols = tris % 128
    assert not np.any((cols.min(1) < 64) & (cols.max(1) >= 64))  # nothing bridges the step
    assert len(tris) == 2 * 95 * 126
    tn = np.asarray(mesh.triangle_normals)
    assert np.all(tn[:, 2] < -0.99)  # faces the camera
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    rays = o3d.core.Tensor([[0, 0, 0, (10 - 63.5) / 100, 0, 1], [0, 0, 0, (100 - 63.5) / 100, 0, 1]],
                           dtype=o3d.core.float32)
    t = scene.cast_rays(rays)["t_hit"].numpy()
    # directions have unit z, so the ray parameter at the hit is the depth itself
    np.testing.assert_allclose(t, [1.0, 2.0], rtol=1e-4)


@pytest.mark.parametrize("method", ["nearest", "inpaint"])
def test_fill_holes(method):
    z = np.full((96, 128), 2.0, np.float32)
    z[:, 64:] = 3.0
    mask = np.ones_like(z, bool)
    mask[40:50, 20:30] = False
    mask[0:5, :] = False
    filled = g.fill_depth_holes(np.where(mask, z, 0), mask, method=method)
    assert np.all(filled > 0) and np.all(np.isfinite(filled))
    np.testing.assert_array_equal(filled[mask], z[mask])
    np.testing.assert_allclose(filled[40:50, 20:30], 2.0, atol=1e-3)
    with pytest.raises(ValueError, match="method must be"):
        g.fill_depth_holes(z, mask, method="magic")
    with pytest.raises(ValueError, match="no valid depth"):
        g.fill_depth_holes(np.zeros_like(z), None)


def test_errors():
    z = np.ones((96, 128), np.float32)
    with pytest.raises(ValueError, match="intrinsics are for 128x96 but depth is 64x96"):
        g.backproject(z[:, :64], INTR)
    with pytest.raises(ValueError, match="color is 10x96 but depth is 128x96"):
        g.depth_to_cloud(z, None, INTR, rgb=np.zeros((96, 10, 3)))
    with pytest.raises(ValueError, match="radius must be > 0"):
        g.NormalConfig(radius=0)


def test_ambient_obscurance_under_a_ceiling():
    # a point facing up (-y) under an infinite ceiling 0.3 m above, max_dist 0.6 m: a cosine-weighted
    # ray at polar angle t hits at 0.3 / cos t, so AO = E[min(1, 0.5 / sqrt(u))], u = cos^2 t uniform,
    # = 0.25 + 0.5 = 0.75; t_min = 0.1 m < 0.3 m changes nothing, and with no occluder AO = 1
    import open3d as o3d

    big = 100.0
    verts = np.array([[-big, -0.3, -big], [big, -0.3, -big], [big, -0.3, big], [-big, -0.3, big]], np.float32)
    tris = np.array([[0, 1, 2], [0, 2, 3]], np.uint32)
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(tris))
    p = np.array([[0.0, 0.0, 1.0]])
    n = np.array([[0.0, -1.0, 0.0]])
    for t_min in (0.0, 0.1):
        ao = g.ambient_obscurance(rc, p, n, n_rays=64, max_dist=0.6, t_min=t_min, offset=0.0)
        assert ao[0] == pytest.approx(0.75, abs=0.02)
    # facing away from the ceiling: nothing is hit
    assert g.ambient_obscurance(rc, p, -n, max_dist=0.6)[0] == pytest.approx(1.0)


def _ray_plane_depth(normal, offset, intr=INTR):
    """Exact z of the plane ``n . X = offset`` through each pixel."""
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], -1)
    return offset / (rays @ np.asarray(normal, float))


def _angles(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1, 1)))


def test_side_window_planes_exact_on_a_tilted_plane():
    n_true = np.array([0.3, -0.4, -1.0]) / np.linalg.norm([0.3, -0.4, -1.0])
    z = _ray_plane_depth(n_true, -2.0)  # n . X = -2: the camera is on the side n points to
    mask = np.ones(z.shape, bool)
    mask[40:50, 60:70] = False  # a hole: fitted from its valid neighbours
    disp, grad, res = g.side_window_planes(np.where(mask, z, 0), mask, 8)
    np.testing.assert_allclose(disp, 1 / z, rtol=1e-9)  # the hole too
    assert np.all(res < 1e-12)
    disp3, _, res3 = g.side_window_planes(np.where(mask, z, 0), mask, 3)
    assert np.isnan(disp3[45, 65]) and np.isinf(res3[45, 65])  # no valid pixel in reach: reported, not invented
    n = g.side_window_normals(z, None, INTR, radius=3)
    assert n.dtype == np.float32
    assert _angles(n, n_true).max() < 0.01  # float32 output


def test_side_window_normals_keep_a_crease_sharp():
    # a convex roof: two planes meeting at x = 0, 1.5 m away, faces tilted 35 deg left and right
    a = np.radians(35)
    n_left, n_right = np.array([-np.sin(a), 0, -np.cos(a)]), np.array([np.sin(a), 0, -np.cos(a)])
    z = np.maximum(_ray_plane_depth(n_left, -1.5 * np.cos(a)), _ray_plane_depth(n_right, -1.5 * np.cos(a)))
    z = z.astype(np.float32)
    truth = np.where((np.arange(INTR.width) < INTR.cx)[None, :, None], n_left, n_right)
    near = np.abs(np.arange(INTR.width) - INTR.cx) < 4  # within 3.5 px of the crease
    sw = _angles(g.side_window_normals(z, None, INTR, radius=3), truth)[5:-5]
    pca = _angles(g.estimate_normals(z, None, INTR), truth)[5:-5]
    assert sw[:, near].max() < 0.1  # exact up to the crease
    assert pca[:, near].mean() > 5  # PCA over a centred neighbourhood rounds it
    assert sw[:, 5:-5].max() < 0.1


def test_side_window_normals_at_a_silhouette_and_errors():
    # a sphere in front of a wall: the wall next to it stays flat, the rim keeps its grazing normals up to the
    # known bias of a one-sided window on a curved surface (the plane's normal is the one at the window's
    # centroid, r / 2 px inwards), where PCA over a centred neighbourhood is exact on clean depth
    c, r = np.array([0.0, 0.0, 1.2]), 0.35
    zs = _sphere_depth(c, r)
    z = np.where(zs > 0, zs, 2.5).astype(np.float32)
    n = g.side_window_normals(z, None, INTR, radius=2)
    p = g.backproject(z, INTR)
    truth = np.where((zs > 0)[..., None], (p - c) / r, [0, 0, -1])
    ring = (zs > 0) & (np.linalg.norm(p[..., :2] - c[:2], axis=-1) > 0.8 * r)  # outer rim of the sphere
    err = _angles(n, truth)
    assert np.median(err[ring]) < 8.0
    assert np.median(err[(zs > 0) & ~ring]) < 4.0  # (PCA: below 1 degree here)
    assert np.median(err[zs == 0]) < 0.01  # the wall next to it stays flat
    assert np.all(np.sum(n[z > 0] * p[z > 0], -1) < 0)
    with pytest.raises(ValueError, match="radius"):
        g.side_window_planes(z, z > 0, 0)
    assert np.all(g.side_window_normals(np.zeros_like(z), None, INTR) == 0)


def test_blended_side_window_normals_exact_on_planes_and_crease():
    # the blend averages window normals: on a plane every window has the plane's normal, and at a crease the
    # windows that cross it misfit by orders of magnitude and weigh nothing
    n_true = np.array([0.3, -0.4, -1.0]) / np.linalg.norm([0.3, -0.4, -1.0])
    z = _ray_plane_depth(n_true, -2.0)
    assert _angles(g.side_window_normals(z, None, INTR, radius=4, blend=0.5), n_true).max() < 0.01  # float32 out
    a = np.radians(35)
    n_left, n_right = np.array([-np.sin(a), 0, -np.cos(a)]), np.array([np.sin(a), 0, -np.cos(a)])
    z = np.maximum(_ray_plane_depth(n_left, -1.5 * np.cos(a)), _ray_plane_depth(n_right, -1.5 * np.cos(a)))
    truth = np.where((np.arange(INTR.width) < INTR.cx)[None, :, None], n_left, n_right)
    err = _angles(g.side_window_normals(z, None, INTR, radius=3, blend=0.5), truth)[5:-5, 5:-5]
    assert np.median(err) < 0.01
    assert err.max() < 1.0  # the pixels on the crease itself: windows on both sides fit exactly
    with pytest.raises(ValueError, match="blend"):
        g.side_window_normals(z, None, INTR, blend=0.0)
    with pytest.raises(ValueError, match="blend"):
        g.side_window_normals(z, None, INTR, blend=20.0)


def test_blended_side_window_normals_are_facet_free_on_a_quantised_sphere():
    # a sphere with Kinect-like 1 mm depth steps plus noise: the argmin tiles it with flat facets (normal-gradient
    # energy many times the truth's), the residual-weighted blend follows the curvature
    from geo_relight.metrics import normal_gradient_energy

    c, r = np.array([0.0, 0.0, 1.0]), 0.3
    zs = _sphere_depth(c, r)
    rng = np.random.default_rng(0)
    z = np.where(zs > 0, np.round((zs + 0.0008 * rng.standard_normal(zs.shape)) * 1000) / 1000, 0).astype(np.float32)
    p = g.backproject(np.where(zs > 0, zs, 0), INTR)
    truth = np.where((zs > 0)[..., None], (p - c) / r, 0)
    inner = (zs > 0) & (np.linalg.norm(p[..., :2] - c[:2], axis=-1) < 0.75 * r)
    e_true = normal_gradient_energy(truth, inner)
    hard = g.side_window_normals(z, zs > 0, INTR, radius=6)
    soft = g.side_window_normals(z, zs > 0, INTR, radius=6, blend=0.5)
    ratio_hard = normal_gradient_energy(hard, inner) / e_true
    ratio_soft = normal_gradient_energy(soft, inner) / e_true
    assert ratio_hard > 3.0, ratio_hard
    assert 0.5 < ratio_soft < 2.0, ratio_soft
    assert _angles(soft, truth)[inner].mean() < _angles(hard, truth)[inner].mean()
