"""Segmentation of the cloud (geo_relight.segments) and per-segment SH lighting, blended (geo_relight.lighting)."""

from __future__ import annotations

import numpy as np
import pytest

from geo_relight import lighting, relight, segments, sh
from geo_relight.camera import Intrinsics
from geo_relight.geometry import backproject

W, H = 160, 120
E_LEFT = np.array([3.0, -0.8, -1.0, 0.6, 0.1, 0.15, -0.1, 0.05, 0.2])  # light from the upper left front
E_RIGHT = np.array([2.0, 0.4, -0.5, -0.9, -0.1, 0.05, 0.1, -0.15, 0.1])  # from the right
E_WALL = np.array([2.5, 0.0, -0.6, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
CENTERS = (np.array([-0.45, 0.0, 1.6]), np.array([0.45, 0.0, 1.6]))
RADIUS = 0.35


def two_spheres():
    """Two spheres (radius 0.35 m at x = -+0.45, z = 1.6) before a wall z = 3, each under its own SH."""
    intr = Intrinsics(120.0, 120.0, W / 2, H / 2, W, H)
    v, u = np.mgrid[0:H, 0:W]
    d = np.stack([(u + 0.5 - W / 2) / 120.0, (v + 0.5 - H / 2) / 120.0, np.ones((H, W))], -1)
    t = 3.0 / d[..., 2]
    which = np.full((H, W), -1)
    for i, c in enumerate(CENTERS):  # ray / sphere: |t d - c|^2 = r^2
        a, b, cc = np.sum(d * d, -1), -2 * d @ c, c @ c - RADIUS**2
        disc = b * b - 4 * a * cc
        ti = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
        closer = ti < t
        t, which = np.where(closer, ti, t), np.where(closer, i, which)
    p = d * t[..., None]
    n = np.zeros_like(p)
    n[..., 2] = -1.0
    for i, c in enumerate(CENTERS):
        n[which == i] = (p[which == i] - c) / RADIUS
    n = n.astype(np.float32)
    depth = p[..., 2].astype(np.float32)
    s = np.where(which == 0, sh.eval_sh(E_LEFT, n), np.where(which == 1, sh.eval_sh(E_RIGHT, n), sh.eval_sh(E_WALL, n)))
    return depth, np.ones((H, W), bool), n, intr, s.astype(np.float32), which


def test_two_spheres_are_separated_and_each_gets_its_own_sh_back():
    depth, mask, n, intr, s, which = two_spheres()
    seg = segments.segment_scene(depth, mask, n, intr)
    lab = seg.labels
    assert lab.shape == (H, W) and lab.dtype == np.int32 and lab.min() == 0
    from scipy import ndimage

    labs = []
    for i in (0, 1):
        inner = ndimage.binary_erosion(which == i, iterations=3)
        vals, counts = np.unique(lab[inner], return_counts=True)
        assert counts.max() / counts.sum() > 0.98  # one segment per sphere
        labs.append(vals[np.argmax(counts)])
    wall = ndimage.binary_erosion(which == -1, iterations=3)
    assert labs[0] != labs[1] and labs[0] not in lab[wall] and labs[1] not in lab[wall]
    assert seg.kinds[int(np.bincount(lab[wall].ravel()).argmax())] == "plane"
    pts = backproject(depth, intr)
    glob = lighting.estimate_lighting(s, n, mask)
    # nearly no prior: the spheres' normals span most of a hemisphere, enough for all nine coefficients, but
    # Y00, Y10 and Y20 are nearly collinear there (the smallest eigenvalue of A^T A / n is ~1e-4)
    cfg = lighting.LocalLightingConfig(ridge=1e-8)
    loc = lighting.estimate_local_lighting(s, n, mask, lab, pts, glob.irradiance, cfg, fx=intr.fx)
    for lb, e in zip(labs, (E_LEFT, E_RIGHT), strict=True):
        assert not loc.fallback[lb]
        np.testing.assert_allclose(loc.irradiance[lb], e, atol=0.02 * np.abs(e).max())
    # the blended local SH explains the shading far better than the one global SH (default prior)
    loc_d = lighting.estimate_local_lighting(s, n, mask, lab, pts, glob.irradiance, fx=intr.fx)
    err_g = np.sqrt(np.mean((glob.sh_image - s) ** 2))
    err_l = np.sqrt(np.mean((loc_d.sh_image - s) ** 2))
    assert err_l < 0.7 * err_g  # the spheres, 0.2 m apart, blend with each other over the default 0.3 m
    assert set(loc_d.to_json()) >= {"segments", "global_irradiance", "order"}


def test_blending_is_continuous_across_a_border():
    # one plane split into two user segments with different lighting levels: the hard labels would jump by the
    # full level difference at the border; the 3-D blend ramps over the blend radius
    intr = Intrinsics(100.0, 100.0, W / 2, H / 2, W, H)
    depth = np.full((H, W), 2.0, np.float32)
    n = np.zeros((H, W, 3), np.float32)
    n[..., 2] = -1.0
    lab = np.zeros((H, W), np.int32)
    lab[:, W // 2:] = 1
    pts = backproject(depth, intr)
    e1, e2 = np.r_[2.0, np.zeros(8)], np.r_[4.0, np.zeros(8)]
    s = np.where(lab == 0, sh.eval_sh(e1, n), sh.eval_sh(e2, n)).astype(np.float32)
    loc = lighting.assemble_local_lighting(lab, np.stack([e1, e2]), np.zeros(2, bool), s, n, np.ones((H, W), bool),
                                           pts, e1, blend_radius_m=0.2, fx=intr.fx)
    w = loc.weights.toarray()
    np.testing.assert_allclose(w.sum(1), 1.0, rtol=1e-6)
    row = loc.sh_image[H // 2]
    jump = abs(sh.eval_sh(e2, n[0, 0]) - sh.eval_sh(e1, n[0, 0]))
    assert np.abs(np.diff(row)).max() < 0.15 * jump  # a 0.2 m blend at 100 px / 2 m spans ~20 px
    assert np.all(np.diff(row) >= -1e-6)  # monotone from one level to the other
    # far from the border each segment has its own lighting exactly
    np.testing.assert_allclose(row[:W // 2 - 12], sh.eval_sh(e1, n[0, 0]), rtol=1e-6)
    np.testing.assert_allclose(row[W // 2 + 12:], sh.eval_sh(e2, n[0, 0]), rtol=1e-6)
    np.testing.assert_allclose(loc.sh_image * loc.detail, s, rtol=1e-5)  # S = L_loc SH_loc


def test_a_single_segment_scene_works_and_local_equals_global():
    intr = Intrinsics(100.0, 100.0, W / 2, H / 2, W, H)
    depth = np.full((H, W), 2.0, np.float32)
    n = np.zeros((H, W, 3), np.float32)
    n[..., 2] = -1.0
    mask = np.ones((H, W), bool)
    seg = segments.segment_scene(depth, mask, n, intr, segments.SegmentConfig(max_extent_m=None))
    assert seg.labels.max() == 0 and seg.kinds == ("plane",)
    tiles = segments.segment_scene(depth, mask, n, intr)  # the 3.2 x 2.4 m plane in blocks of <= 0.7 m
    assert tiles.labels.max() + 1 == 16 and set(tiles.kinds) == {"plane"}  # 5 x 4 blocks, capped at 16
    s = np.full((H, W), 0.5, np.float32)
    glob = lighting.estimate_lighting(s, n, mask)
    loc = lighting.estimate_local_lighting(s, n, mask, seg.labels, backproject(depth, intr), glob.irradiance)
    r = np.full((H, W, 3), 0.4, np.float32)
    rel = relight.Relighter(r, s, glob.detail, n, mask, glob.irradiance, depth=depth, intrinsics=intr, local=loc,
                            denoise=0.0)
    edits = [{"type": "add_light", "direction": [0, -1, -1], "radius_deg": 30, "intensity": 4},
             {"type": "add_point_light", "position": [0, 0, 1.2], "intensity": 2}]
    for model in relight.MODELS:
        np.testing.assert_allclose(rel.render(edits, mode="local", model=model),
                                   rel.render(edits, mode="global", model=model), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(rel.render([], mode="local"), rel.render([]), rtol=1e-6)


def test_local_mode_removes_each_segments_own_light():
    depth, mask, n, intr, s, which = two_spheres()
    lab = np.where(which < 0, 0, which + 1).astype(np.int32)
    glob = lighting.estimate_lighting(s, n, mask)
    loc = lighting.estimate_local_lighting(s, n, mask, lab, backproject(depth, intr), glob.irradiance,
                                           lighting.LocalLightingConfig(ridge=1e-8, blend_radius_m=0.1), fx=intr.fx)
    r = np.full((H, W, 3), 0.5, np.float32)
    rel = relight.Relighter(r, s, glob.detail, n, mask, glob.irradiance, local=loc, denoise=0.0)
    remove_all = [{"type": "remove_light", "direction": [0, 0, -1], "radius_deg": 180}]
    # removing every direction removes each segment's own lighting: local mode leaves ~nothing on the spheres
    out = rel.render(remove_all, mode="local", model="additive")
    spheres = which >= 0
    assert np.abs(out[spheres]).max() < 0.05 * (r[spheres] * s[spheres, None]).max()
    assert rel.local.n_segments == 3
    with pytest.raises(ValueError, match="mode must be one of"):
        rel.render([], mode="regional")
    rel2 = relight.Relighter(r, s, glob.detail, n, mask, glob.irradiance, denoise=0.0)
    with pytest.raises(ValueError, match="mode='local' needs"):
        rel2.render([], mode="local")


def test_labels_png_round_trip_and_errors(tmp_path):
    import cv2

    lab = np.zeros((H, W), np.uint16)
    lab[:, :50] = 7
    lab[:, 50:] = 300
    lab[10:20, 10:20] = 0  # unlabelled: takes its neighbour's label
    cv2.imwrite(str(tmp_path / "l.png"), lab)
    got = segments.load_labels(tmp_path / "l.png", (H, W))
    assert got.dtype == np.int32 and set(np.unique(got)) == {0, 1}
    assert got[0, 0] == got[15, 15] and got[0, 0] != got[0, -1]
    assert got[0, -1] == 0  # the larger segment first
    with pytest.raises(ValueError, match="is 160x120, the image 80x60"):
        segments.load_labels(tmp_path / "l.png", (60, 80))
    with pytest.raises(ValueError, match="not found"):
        segments.load_labels(tmp_path / "missing.png", (H, W))
    with pytest.raises(ValueError, match="plane_threshold"):
        segments.SegmentConfig(plane_threshold=0)
    with pytest.raises(ValueError, match="rest must be"):
        segments.SegmentConfig(rest="kmeans")
    with pytest.raises(ValueError, match="labels must be >= 0"):
        segments.membership_weights(np.full((4, 4), -1), np.ones((4, 4, 3)), 0.1)


def test_prepared_local_geometry_gives_the_same_local_lighting():
    # prepare_local_lighting (run beside the intrinsic solve) + estimate_local_lighting equals the plain call,
    # and a prepared geometry whose valid pixels differ (a non-finite shading pixel) is not used
    depth, mask, n, intr, s, which = two_spheres()
    lab = np.where(which < 0, 0, which + 1).astype(np.int32)
    pts = backproject(depth, intr)
    glob = lighting.estimate_lighting(s, n, mask)
    cfg = lighting.LocalLightingConfig(blend_radius_m=0.1)
    prep = lighting.prepare_local_lighting(n, mask, lab, pts, cfg, fx=intr.fx)
    for shading in (s, np.where(np.arange(s.size).reshape(s.shape) == np.flatnonzero(mask)[7], np.nan, s)):
        plain = lighting.estimate_local_lighting(shading, n, mask, lab, pts, glob.irradiance, cfg, fx=intr.fx)
        fast = lighting.estimate_local_lighting(shading, n, mask, lab, pts, glob.irradiance, cfg, fx=intr.fx,
                                                prepared=prep)
        for name in ("irradiance", "sh_image", "detail"):
            assert np.array_equal(getattr(plain, name), getattr(fast, name), equal_nan=True)
        assert (plain.weights != fast.weights).nnz == 0
