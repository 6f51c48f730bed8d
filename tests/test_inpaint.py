"""Inpainting the shading change into pixels without depth (geo_relight.inpaint) and its use by the renderer."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

from geo_relight import relight, render, sh
from geo_relight.camera import Intrinsics
from geo_relight.inpaint import HoleFill, InpaintConfig

H, W = 48, 64
FAR = 640.0  # max_distance of 64 px at 64 wide: no far pixel in these tests
PLAIN = InpaintConfig(margin=0, sigma=math.inf, max_distance=FAR)  # the membrane (Laplace) fill of exactly ~valid


def _grid():
    v, u = np.mgrid[0:H, 0:W]
    return u.astype(np.float64), v.astype(np.float64)


def _valid_with_box(y0=15, y1=30, x0=20, x1=41):
    valid = np.ones((H, W), bool)
    valid[y0:y1, x0:x1] = False
    return valid


# --- HoleFill ----------------------------------------------------------------------------------------


def test_membrane_reproduces_a_linear_field_in_an_enclosed_hole():
    # a linear function is discrete-harmonic: the 4-neighbour Laplace fill of an enclosed hole is exact
    u, v = _grid()
    field = (0.5 + 0.01 * u - 0.02 * v).reshape(-1)
    fill = HoleFill(_valid_with_box(), config=PLAIN)
    got = fill.fill(field, 123.0)  # the average is only for far pixels: none here
    assert fill.size == 15 * 21 and fill.n_unknown == fill.size
    np.testing.assert_allclose(got, field[fill.holes], rtol=0, atol=1e-5)


def test_constant_stays_constant_and_the_maximum_principle_holds_with_a_guide():
    rng = np.random.default_rng(0)
    guide = rng.uniform(0.0, 1.0, (H, W, 3))
    fill = HoleFill(_valid_with_box(), guide, InpaintConfig(margin=0, max_distance=FAR))
    np.testing.assert_allclose(fill.fill(np.full(H * W, 0.7), 0.7), 0.7, rtol=1e-5)
    field = rng.uniform(1.0, 2.0, H * W)
    got = fill.fill(field, 1.5)
    border = field[fill.border]
    assert got.min() >= border.min() - 1e-5 and got.max() <= border.max() + 1e-5


def test_two_channels_fill_independently():
    u, _ = _grid()
    field = np.stack([u.reshape(-1), 2.0 - u.reshape(-1)], axis=1)
    fill = HoleFill(_valid_with_box(), config=PLAIN)
    got = fill.fill(field, np.array([0.0, 0.0]))
    assert got.shape == (fill.size, 2) and got.dtype == np.float32
    np.testing.assert_allclose(got[:, 0] + got[:, 1], 2.0, atol=1e-4)


def test_far_pixels_take_the_average_and_the_band_is_continuous():
    valid = _valid_with_box(0, H, 8, 56)  # a hole 48 px wide across the whole image
    fill = HoleFill(valid, config=InpaintConfig(margin=0, sigma=math.inf, max_distance=8 * 640 / W))
    assert 0 < fill.n_unknown < fill.size
    out = np.zeros(H * W, np.float32)
    out[fill.holes] = fill.fill(np.ones(H * W), 3.0)
    row = out.reshape(H, W)[H // 2]
    np.testing.assert_allclose(row[8 + 10 : 56 - 10], 3.0)  # beyond 8 px: the average
    assert 1.0 < row[8] < row[12] < 3.0 and 1.0 < row[55] < row[51] < 3.0  # between: the ramp


def test_a_colour_edge_stops_the_interpolation():
    # the hole straddles an edge between a dark and a bright surface; each side keeps its own ratio
    guide = np.full((H, W, 3), 0.05)
    guide[:, W // 2 :] = 0.8
    field = np.where(np.arange(W)[None, :] < W // 2, 1.0, 3.0) * np.ones((H, 1))
    fill = HoleFill(_valid_with_box(), guide, InpaintConfig(margin=0, max_distance=FAR))
    out = field.reshape(-1).copy()
    out[fill.holes] = fill.fill(field.reshape(-1), 2.0)
    out = out.reshape(H, W)
    assert np.abs(out[16:29, 21:W // 2 - 1] - 1.0).max() < 0.05
    assert np.abs(out[16:29, W // 2 + 1 : 40] - 3.0).max() < 0.05
    plain = HoleFill(_valid_with_box(), config=PLAIN)
    mixed = field.reshape(-1).copy()
    mixed[plain.holes] = plain.fill(field.reshape(-1), 2.0)
    assert abs(mixed.reshape(H, W)[22, W // 2 - 3] - 1.0) > 0.2  # without the guide the sides mix


def test_margin_scales_with_the_width_and_no_hole_means_nothing_to_do():
    valid = _valid_with_box()
    assert HoleFill(valid, config=InpaintConfig(margin=0)).size == 15 * 21
    # 20 px at 640 is 2 px at 64 wide: the box grows by 2 on every side; 2 px at 640 is at least 1
    assert HoleFill(valid, config=InpaintConfig(margin=20)).size == 19 * 25
    assert HoleFill(valid, config=InpaintConfig(margin=2)).size == 17 * 23
    empty = HoleFill(np.ones((H, W), bool), config=InpaintConfig(margin=0))
    assert empty.size == 0 and empty.fill(np.ones(H * W), 1.0).shape == (0,)


def test_cache_is_least_recently_used():
    fill = HoleFill(_valid_with_box(), config=InpaintConfig(cache_size=2))
    calls = []
    for key in ("a", "b", "a", "c", "a", "b"):
        fill.cached(key, lambda key=key: calls.append(key) or key)
    assert calls == ["a", "b", "c", "b"]  # 'b' was dropped when 'c' came, 'a' stayed (used last)


@pytest.mark.parametrize("kw, match", [
    ({"margin": -1}, "margin must be a number >= 0"),
    ({"sigma": 0}, "must be > 0"),
    ({"max_distance": float("nan")}, "max_distance must be a number"),
    ({"cache_size": 1.5}, "cache_size must be an integer"),
])
def test_config_errors(kw, match):
    with pytest.raises(ValueError, match=match):
        InpaintConfig(**kw)


def test_hole_fill_errors():
    with pytest.raises(ValueError, match="valid has no pixel"):
        HoleFill(np.zeros((H, W), bool))
    with pytest.raises(ValueError, match=r"valid must be an \(H, W\) mask"):
        HoleFill(np.ones(H * W, bool))
    with pytest.raises(TypeError, match="config must be an InpaintConfig"):
        HoleFill(np.ones((H, W), bool), config={"margin": 0})
    with pytest.raises(ValueError, match="guide must be an image of 64x48"):
        HoleFill(_valid_with_box(), np.ones((10, 10, 3)))


# --- through the renderer ----------------------------------------------------------------------------


def _bowl():
    u, v = _grid()
    n = np.stack([(u + 0.5 - W / 2) / (W / 2) * 1.6, (v + 0.5 - H / 2) / (H / 2) * 1.6, -np.ones_like(u)], -1)
    return (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)


@pytest.fixture
def scene():
    """A bowl of normals under SH light; a hole whose normals are garbage (a block of one wrong normal)."""
    n = _bowl()
    valid = _valid_with_box(10, 22, 8, 24)
    e = np.array([3.0, -0.6, -1.0, 0.3, 0.05, 0.1, -0.1, 0.05, 0.1])
    s = sh.eval_sh(e, n).astype(np.float32)
    r = np.random.default_rng(1).uniform(0.3, 0.7, (H, W, 3)).astype(np.float32)
    n_bad = n.copy()
    n_bad[~valid] = 0.0
    intr = Intrinsics(60.0, 60.0, W / 2, H / 2, W, H)
    depth = np.where(valid, 2.0, 0.0).astype(np.float32)
    return dict(n=n_bad, valid=valid, s=s, r=r, e=e, depth=depth, intr=intr)


#: 1 px of margin at 64 wide (the default's 2 px at 640 would round to 0), no far pixel
CFG = InpaintConfig(margin=10, max_distance=FAR)


def _relighter(sc, **kw):
    kw.setdefault("denoise", 0.0)
    kw.setdefault("inpaint", CFG)
    li = relight.estimate_lighting(sc["s"], sc["n"], sc["valid"])
    return relight.Relighter(sc["r"], sc["s"], li.detail, sc["n"], sc["valid"], li.irradiance, **kw)


EDITS = {
    "cap": [{"type": "add_light", "direction": [-1, -0.3, -0.3], "radius_deg": 25, "intensity": 8}],
    "warm cap": [{"type": "add_light", "direction": [-1, -0.3, -0.3], "radius_deg": 25, "intensity": 8,
                  "color": [1, 0.7, 0.4]}],
    "remove": [{"type": "remove_light", "direction": [0, -1, 0], "radius_deg": 40}],
    "exposure": [{"type": "exposure", "gain": 1.7}],
    "gamma": [{"type": "gamma", "gamma": 0.7}],
    "chain": [{"type": "add_light", "direction": [1, 0, -0.5], "radius_deg": 20, "intensity": 5},
              {"type": "gamma", "gamma": 0.8},
              {"type": "add_light", "direction": [-1, -0.3, -0.3], "radius_deg": 25, "intensity": 8}],
}


@pytest.mark.parametrize("model", relight.MODELS)
@pytest.mark.parametrize("name", list(EDITS))
def test_holes_get_the_interpolated_ratio_of_their_border(scene, model, name):
    rel = _relighter(scene)
    base, out = rel.render([]), rel.render(EDITS[name], model=model)
    near = _relighter(scene, inpaint=None).render(EDITS[name], model=model)
    inp = rel.inpainted
    assert inp[~scene["valid"]].all() and inp.sum() > (~scene["valid"]).sum()  # the holes and the margin
    np.testing.assert_allclose(out[~inp], near[~inp], rtol=1e-5, atol=1e-7)  # known pixels: as rendered
    ratio = out / base
    ring = ndimage.binary_dilation(inp) & ~inp  # the known 4-neighbours of the holes
    for c in range(3):
        rc = ratio[..., c]
        assert rc[inp].min() >= rc[ring].min() - 1e-3 and rc[inp].max() <= rc[ring].max() + 1e-3
    if name == "exposure":
        np.testing.assert_allclose(ratio, 1.7, rtol=1e-5)
    if name == "gamma":  # no normal involved: the holes follow the curve exactly
        np.testing.assert_allclose(out, near, rtol=1e-5)


def test_the_hole_is_not_relit_from_its_copied_normal(scene):
    # the hole's copied normal faces away from the light; its border faces it: the ratio must follow the border
    rel = _relighter(scene)
    cap = [{"type": "add_light", "direction": [-1, -0.3, -0.3], "radius_deg": 25, "intensity": 8}]
    hole = ~scene["valid"]
    out, base = rel.render(cap), rel.render([])
    near = _relighter(scene, inpaint=None).render(cap)
    r, rn = (out / base)[..., 0], (near / base)[..., 0]
    # the hole spans 16 columns of the bowl; nearest-normal fill makes steps at its middle, inpainting is smooth
    row = r[16, 8:24]
    row_near = rn[16, 8:24]
    assert np.abs(np.diff(row)).max() < 0.5 * np.abs(np.diff(row_near)).max()
    assert np.isfinite(out[hole]).all()


def test_the_cached_first_step_equals_the_general_solve(scene):
    # a gamma of 1 first makes the add_light a later step (general path, one solve per channel)
    rel = _relighter(scene)
    warm = EDITS["warm cap"]
    a = rel.render(warm)
    b = rel.render([{"type": "gamma", "gamma": 1.0}] + warm)
    np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-6)
    assert len(rel.hole_fill()._cache) >= 2  # the base denominators, the SH fields, the light
    np.testing.assert_array_equal(rel.render(warm), a)  # from the cache


def test_point_lights_local_mode_and_shadows_inpaint_too(scene):
    from geo_relight.lighting import assemble_local_lighting

    rel = _relighter(scene, depth=scene["depth"], intrinsics=scene["intr"])
    lamp = [{"type": "add_point_light", "position": [0.0, 0.0, 1.0], "intensity": 2}]
    out, base = rel.render(lamp), rel.render([])
    inp = rel.inpainted
    r = (out / base)[..., 0]
    assert r[inp].min() >= r[~inp].min() - 1e-3 and r[inp].max() <= r[~inp].max() + 1e-3
    labels = np.zeros((H, W), np.int32)
    labels[:, W // 2 :] = 1
    li = relight.estimate_lighting(scene["s"], scene["n"], scene["valid"])
    u, v = _grid()
    points = np.stack([(u - W / 2) / 30.0, (v - H / 2) / 30.0, np.full_like(u, 2.0)], -1)
    local = assemble_local_lighting(labels, np.stack([li.irradiance, li.irradiance * 1.2]), np.zeros(2, bool),
                                    scene["s"], scene["n"], scene["valid"], points, li.irradiance, fx=60.0)
    rel.local = local
    rem = EDITS["remove"]
    out_l = rel.render(rem, mode="local", model="paper")
    assert np.isfinite(out_l).all()
    rel_near = _relighter(scene, depth=scene["depth"], intrinsics=scene["intr"], inpaint=None)
    rel_near.local = local
    np.testing.assert_allclose(out_l[~inp], rel_near.render(rem, mode="local", model="paper")[~inp], rtol=1e-5)


def test_a_point_lights_margin_pixels_keep_their_own_fall_off(scene):
    # a lamp 5 cm in front of the plane, next to the hole: its inverse-square hot spot must not be
    # interpolated away on the pixels that have depth (the margin), only in the hole itself
    rel = _relighter(scene, depth=scene["depth"], intrinsics=scene["intr"])
    near = _relighter(scene, depth=scene["depth"], intrinsics=scene["intr"], inpaint=None)
    lamp = [{"type": "add_point_light", "position": [-0.23, -0.14, 1.95], "intensity": 2}]
    out, ref = rel.render(lamp), near.render(lamp)
    valid = scene["valid"]
    margin = rel.inpainted & valid
    assert margin.any()
    np.testing.assert_allclose(out[valid], ref[valid], rtol=1e-4, atol=1e-6)  # every pixel with depth: its own
    assert np.isfinite(out[~valid]).all()
    cap = EDITS["cap"]  # cap lights still inpaint the margin (their normals there are the least reliable)
    assert not np.allclose(rel.render(cap)[margin], near.render(cap)[margin], rtol=1e-3)


def test_samples_holes_must_match(scene):
    rel = _relighter(scene)
    fill = rel.hole_fill()
    n = scene["n"].reshape(-1, 3)
    with pytest.raises(ValueError, match="holes is for 3072 pixels with a base shading; got 3072 samples and no"):
        render.Samples.from_arrays(n, holes=fill)
    with pytest.raises(ValueError, match="got 10 samples"):
        render.Samples.from_arrays(n[:10], shading=np.ones(10), holes=fill)
    with pytest.raises(TypeError, match="inpaint must be a geo_relight.inpaint.InpaintConfig or None"):
        _relighter(scene, inpaint={"margin": 1})
    assert _relighter(scene, inpaint=None).hole_fill() is None and not _relighter(scene, inpaint=None).inpainted.any()
