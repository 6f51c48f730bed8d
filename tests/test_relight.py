"""Lighting estimation and global relighting (geo_relight.relight), LIME and gamma baselines."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from geo_relight import baselines, envmap, relight, sh
from geo_relight.inpaint import InpaintConfig
from geo_relight.io import read_image_float, write_png8

H, W = 48, 64
ENV_E = np.array([3.0, -0.6, -1.0, 0.3, 0.05, 0.1, -0.1, 0.05, 0.1])  # gray irradiance, light from above-front


def scene_normals(h: int = H, w: int = W) -> np.ndarray:
    """A bowl of normals facing the camera (n_z < 0), tilting up to ~60 degrees at the border."""
    v, u = np.mgrid[0:h, 0:w]
    x = (u + 0.5 - w / 2) / (w / 2) * 1.6
    y = (v + 0.5 - h / 2) / (h / 2) * 1.6
    n = np.stack([x, y, -np.ones_like(x)], -1)
    return (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)


@pytest.fixture
def setup():
    """Exact SH shading times a textured detail, random reflectance, a hole in the mask."""
    n = scene_normals()
    mask = np.ones((H, W), bool)
    mask[5:10, 5:12] = False
    n[~mask] = 0.0
    rng = np.random.default_rng(0)
    detail_true = (1.0 + 0.1 * np.sin(np.arange(W) / 3.0))[None, :] * np.ones((H, 1))
    sh_true = sh.eval_sh(ENV_E, relight.fill_normals(n, mask))
    s = (sh_true * detail_true).astype(np.float32)
    r = rng.uniform(0.2, 0.8, (H, W, 3)).astype(np.float32)
    return dict(n=n, mask=mask, s=s, r=r, sh_true=sh_true)


def make_relighter(setup, **kw):
    kw.setdefault("denoise", 0.0)  # the relighting math on a random (noise-like) reflectance
    li = relight.estimate_lighting(setup["s"], setup["n"], setup["mask"])
    return relight.Relighter(setup["r"], setup["s"], li.detail, setup["n"], setup["mask"], li.irradiance, **kw), li


# --- estimate_lighting -------------------------------------------------------------------------


def test_estimate_lighting_known_answer():
    n = scene_normals()
    mask = np.ones((H, W), bool)
    s = sh.eval_sh(ENV_E, n).astype(np.float32)
    li = relight.estimate_lighting(s, n, mask)
    assert li.irradiance.shape == (9,) and li.irradiance.dtype == np.float64
    assert li.detail.shape == (H, W) and li.detail.dtype == np.float32
    assert li.sh_image.dtype == np.float32
    np.testing.assert_allclose(li.irradiance, ENV_E, atol=1e-6)
    np.testing.assert_allclose(li.sh_image, s, rtol=1e-5)
    np.testing.assert_allclose(li.detail, 1.0, atol=1e-5)  # S = L * SH with L = 1 (eq. 23)


def test_detail_floor_keeps_dim_pixels_bounded():
    n = scene_normals()
    mask = np.ones((H, W), bool)
    s = sh.eval_sh(ENV_E, n).astype(np.float32)
    s[0, 0] = 1e4  # a lamp the SH cannot explain
    cfg = relight.LightingConfig(detail_eps=0.05, detail_max=10.0)
    li = relight.estimate_lighting(s, n, mask, cfg)
    assert np.isfinite(li.detail).all() and li.detail.max() <= 10.0
    # pixels whose SH falls below eps get L = S / eps, not S / SH
    dim = np.array([1.0, 0.0, 0, 0, 0, 0, 0, 0, 0]) * 0.01
    s2 = (sh.eval_sh(ENV_E, n) + 0.5).astype(np.float32)
    s2[:, : W // 2] = 0.0  # left half black: the fit dips, possibly below zero there
    li2 = relight.estimate_lighting(s2, n, mask, relight.LightingConfig(robust=False))
    eps = 0.05 * li2.sh_image.mean()
    bound = s2 / eps
    assert np.all(li2.detail <= np.minimum(bound, 10.0) + 1e-4)
    assert dim.shape == (9,)


def test_estimate_lighting_higher_order_goes_into_detail():
    n = scene_normals()
    mask = np.ones((H, W), bool)
    e4 = np.concatenate([ENV_E, 0.05 * np.ones(16)])
    s = sh.eval_sh(e4, n).astype(np.float32)
    li = relight.estimate_lighting(s, n, mask, relight.LightingConfig(order=4))
    assert li.irradiance.shape == (25,)
    # SH map = bands <= 2 only, the rest is detail, and S = L * SH still holds
    np.testing.assert_allclose(li.sh_image, sh.eval_sh(li.irradiance[:9], n), rtol=1e-5)
    np.testing.assert_allclose(li.detail * li.sh_image, s, rtol=1e-4)


def test_estimate_lighting_ridge():
    n = scene_normals()
    mask = np.ones((H, W), bool)
    s = sh.eval_sh(ENV_E, n).astype(np.float32)
    # ridge 0 (the default) is the plain fit, bit for bit
    a = relight.estimate_lighting(s, n, mask)
    b = relight.estimate_lighting(s, n, mask, relight.LightingConfig(ridge=0.0))
    assert np.array_equal(a.irradiance, b.irradiance) and np.array_equal(a.detail, b.detail)
    # the constant band is free: a uniform shading keeps its exact level, the other bands stay 0
    flat = relight.estimate_lighting(np.full((H, W), 2.0, np.float32), n, mask, relight.LightingConfig(ridge=0.01))
    np.testing.assert_allclose(flat.irradiance[0] * 0.5 / math.sqrt(math.pi), 2.0, rtol=1e-6)  # E_00 Y_00
    np.testing.assert_allclose(flat.irradiance[1:], 0.0, atol=1e-9)
    # it shrinks the directional bands toward 0 (a prior, not exact on a pure SH shading)
    r = relight.estimate_lighting(s, n, mask, relight.LightingConfig(ridge=0.01))
    assert np.linalg.norm(r.irradiance[1:]) < np.linalg.norm(ENV_E[1:])
    with pytest.raises(ValueError, match="ridge"):
        relight.LightingConfig(ridge=-1.0)


def test_estimate_lighting_errors():
    n = scene_normals()
    mask = np.ones((H, W), bool)
    with pytest.raises(ValueError, match="gray"):
        relight.estimate_lighting(np.ones((H, W, 3)), n, mask)
    with pytest.raises(ValueError, match="normals must have shape"):
        relight.estimate_lighting(np.ones((H, W)), n[:-1], mask)
    with pytest.raises(ValueError, match="mask must have shape"):
        relight.estimate_lighting(np.ones((H, W)), n, mask[:-1])
    with pytest.raises(ValueError, match="flipped"):
        relight.estimate_lighting(-np.ones((H, W), np.float32), n, mask, relight.LightingConfig(robust=False))
    with pytest.raises(ValueError, match="order must be"):
        relight.LightingConfig(order=-1)
    with pytest.raises(ValueError, match="detail_eps"):
        relight.LightingConfig(detail_eps=0)


def test_fill_normals_nearest():
    n = scene_normals(8, 8)
    valid = np.ones((8, 8), bool)
    valid[0, 0] = False
    out = relight.fill_normals(np.where(valid[..., None], n, 0), valid)
    assert np.all(out[0, 0] == n[0, 1]) or np.all(out[0, 0] == n[1, 0]) or np.all(out[0, 0] == n[1, 1])
    with pytest.raises(ValueError, match="mask is empty"):
        relight.fill_normals(n, np.zeros((8, 8), bool))


# --- Relighter -------------------------------------------------------------------------------


@pytest.mark.parametrize("model", relight.MODELS)
def test_no_edits_returns_input(setup, model):
    rel, li = make_relighter(setup)
    out = rel.render([], model=model)
    assert out.shape == (H, W, 3) and out.dtype == np.float32
    want = setup["r"] * setup["s"][..., None]
    np.testing.assert_allclose(out, want, rtol=1e-6)
    # and the paper's form R * L * SH is the same image (S = L SH, eq. 23)
    np.testing.assert_allclose(setup["r"] * (li.detail * li.sh_image)[..., None], want, rtol=1e-4)


def test_shadow_multiplies(setup):
    shadow = np.full((H, W), 0.5, np.float32)
    rel, _ = make_relighter(setup, shadow=shadow)
    np.testing.assert_allclose(rel.render([]), 0.5 * setup["r"] * setup["s"][..., None], rtol=1e-6)


@pytest.mark.parametrize("model", relight.MODELS)
def test_exposure_known_answer(setup, model):
    rel, _ = make_relighter(setup)
    out = rel.render([{"type": "exposure", "gain": 2.5}], model=model)
    np.testing.assert_allclose(out, 2.5 * rel.render([]), rtol=1e-6)
    np.testing.assert_allclose(rel.environment([{"type": "exposure", "gain": 2.5}]), 2.5 * rel.environment0)


def test_gamma_known_answer(setup):
    rel, _ = make_relighter(setup)
    s = setup["s"]
    s_ref = np.percentile(s[setup["mask"]], 99)
    want = setup["r"] * (s_ref * (s / s_ref) ** 0.7)[..., None]
    np.testing.assert_allclose(rel.render([{"type": "gamma", "gamma": 0.7}]), want, rtol=1e-5)
    # gamma acts on the shading only
    np.testing.assert_allclose(rel.environment([{"type": "gamma", "gamma": 0.7}]), rel.environment0)


def test_environment_is_fitted_radiance(setup):
    rel, li = make_relighter(setup)
    env = rel.environment([])
    assert env.shape == (9, 3)
    np.testing.assert_allclose(env[:, 1], sh.irradiance_to_radiance(li.irradiance))


def test_add_light_whole_sphere_known_answer(setup):
    # a cap of 180 degrees is a constant radiance k m: every normal gains pi k m (additive model)
    rel, _ = make_relighter(setup, inpaint=InpaintConfig(max_distance=640))  # 64 px at 64 wide: no far pixel
    m = rel.environment0[0, 0] / (2 * math.sqrt(math.pi))
    out = rel.render([{"type": "add_light", "direction": [0, 0, 1], "radius_deg": 180, "intensity": 2}],
                     model="additive")
    want = setup["r"] * (setup["s"] + math.pi * 2 * m)[..., None]
    known = ~rel.inpainted
    np.testing.assert_allclose(out[known], want[known], rtol=1e-3)
    # the hole gets its border's ratio (1 + pi k m / S nearby), not its own: close where S is smooth
    np.testing.assert_allclose(out[~known], want[~known], rtol=0.06)


@pytest.mark.parametrize("model", relight.MODELS)
@pytest.mark.parametrize("exact", [False, True])
def test_add_light_brightens_normals_facing_it(setup, model, exact):
    rel, _ = make_relighter(setup, exact_lights=exact)
    light = {"type": "add_light", "direction": [1, 0, -0.3], "radius_deg": 20, "intensity": 10}
    ratio = (rel.render([light], model=model) / rel.render([]))[..., 0]
    n = setup["n"]
    facing = setup["mask"] & (n[..., 0] > 0.4)
    away = setup["mask"] & (n[..., 0] < -0.4)
    assert ratio[facing].mean() > 1.3
    assert ratio[facing].mean() > ratio[away].mean() + 0.2
    if exact:  # an added light never darkens
        assert ratio.min() >= 1.0 - 1e-6
    else:  # band-2 truncation of a small cap rings below zero on the far side (a few %)
        assert ratio.min() > 0.9


def test_add_light_color_and_environment(setup):
    rel, _ = make_relighter(setup)
    light = {"type": "add_light", "direction": [0, -1, 0], "radius_deg": 30, "intensity": 5, "color": [1, 0, 0]}
    base, out = rel.render([]), rel.render([light])
    assert (out[..., 0] > base[..., 0] + 1e-4).mean() > 0.5
    np.testing.assert_allclose(out[..., 1:], base[..., 1:], rtol=1e-5)
    env = rel.environment([light])
    np.testing.assert_allclose(env[:, 1:], rel.environment0[:, 1:])
    assert env[1, 0] < rel.environment0[1, 0]  # Y_1,-1 ~ y: more light toward -y (up)


def test_exact_lights_match_band2_for_broad_caps(setup):
    light = [{"type": "add_light", "direction": [0.3, -1, -0.2], "radius_deg": 90, "intensity": 1}]
    a = make_relighter(setup, exact_lights=True)[0].render(light)
    b = make_relighter(setup, exact_lights=False)[0].render(light)
    np.testing.assert_allclose(a, b, rtol=0.03)


def test_remove_light_whole_sphere_removes_everything(setup):
    rel, _ = make_relighter(setup)
    edit = [{"type": "remove_light", "direction": [0, 0, 1], "radius_deg": 180}]
    assert np.abs(rel.environment(edit)).max() < 1e-3 * np.abs(rel.environment0).max()
    out = rel.render(edit, model="paper")
    assert out.max() < 0.01 * rel.render([]).max()


def test_remove_light_darkens_the_lit_side(setup):
    rel, _ = make_relighter(setup)
    edit = [{"type": "remove_light", "direction": [0, -1, -0.5], "radius_deg": 60}]
    ratio = (rel.render(edit) / rel.render([]))[..., 0]
    n, mask = setup["n"], setup["mask"]
    assert ratio[mask & (n[..., 1] < -0.4)].mean() < ratio[mask & (n[..., 1] > 0.4)].mean()
    assert ratio[mask].max() <= 1.0 + 1e-4


def test_edits_apply_in_order(setup):
    rel, _ = make_relighter(setup)
    light = {"type": "add_light", "direction": [0, -1, 0], "radius_deg": 30, "intensity": 5}
    a = rel.render([light, {"type": "exposure", "gain": 2}])
    b = rel.render([{"type": "exposure", "gain": 2}, light])
    # m is the current mean radiance, so the light added after the gain is twice as strong: same image
    np.testing.assert_allclose(a, b, rtol=1e-5)
    c = rel.render([light, {"type": "gamma", "gamma": 0.5}])
    d = rel.render([{"type": "gamma", "gamma": 0.5}, light])
    assert np.abs(c - d).max() > 1e-3


def test_envmap_edit_round_trip_and_paint(setup, tmp_path):
    rel, _ = make_relighter(setup)
    exposure = envmap.export_envmap(rel.environment0, tmp_path / "env.png", size=32)
    assert exposure == pytest.approx(rel.envmap_exposure)
    # an unedited export changes nothing, also when its clipped negative lobes are lost
    edits_file = tmp_path / "edits.json"
    edits_file.write_text(json.dumps([{"type": "envmap", "path": "env.png"}]))
    np.testing.assert_allclose(rel.environment(edits_file), rel.environment0, atol=1e-9)
    np.testing.assert_allclose(rel.render(edits_file), rel.render([]), rtol=1e-5)
    # paint the -Y (up) face white: light from above
    img = read_image_float(tmp_path / "env.png")
    img[0:32, 32:64] = 1.0
    write_png8(tmp_path / "edited.png", img)
    edit = [{"type": "envmap", "path": "edited.png"}]
    out = rel.render(edit, base_dir=tmp_path)
    n, mask = setup["n"], setup["mask"]
    ratio = (out / rel.render([]))[..., 0]
    assert ratio[mask & (n[..., 1] < -0.4)].mean() > ratio[mask & (n[..., 1] > 0.4)].mean() + 0.1
    with pytest.raises(ValueError, match=r"edit 0 \(envmap\): envmap file not found"):
        rel.render([{"type": "envmap", "path": str(tmp_path / "missing.png")}])


def test_pixels_outside_the_mask_use_the_nearest_normal_without_inpainting(setup):
    rel, _ = make_relighter(setup, inpaint=None)
    light = [{"type": "add_light", "direction": [0, 0, -1], "radius_deg": 30, "intensity": 5}]
    ds = (rel.render(light, model="additive") - rel.render([])) / setup["r"]
    assert np.isfinite(ds).all() and not rel.inpainted.any()
    # the hole (rows 5-9, cols 5-11) gets the irradiance change of its border
    np.testing.assert_allclose(ds[7, 8], ds[7, 4], rtol=0.05)


def test_pixels_outside_the_mask_get_the_inpainted_ratio(setup):
    rel, _ = make_relighter(setup, inpaint=InpaintConfig(max_distance=640))  # 64 px at 64 wide: no far pixel
    light = [{"type": "add_light", "direction": [0, 0, -1], "radius_deg": 30, "intensity": 5}]
    ratio = (rel.render(light) / rel.render([]))[..., 0]
    inp = rel.inpainted
    assert inp[~setup["mask"]].all()
    # the known pixels around the hole bound the inpainted ratio (the maximum principle)
    ring = ~inp & (np.pad(inp, 1)[2:, 1:-1] | np.pad(inp, 1)[:-2, 1:-1] | np.pad(inp, 1)[1:-1, 2:]
                   | np.pad(inp, 1)[1:-1, :-2])
    assert ratio[ring].min() - 1e-4 <= ratio[inp].min() <= ratio[inp].max() <= ratio[ring].max() + 1e-4


def test_relighter_errors(setup):
    rel, li = make_relighter(setup)
    with pytest.raises(ValueError, match=r"edit 0 \(gamma\): gamma must be > 0"):
        rel.render([{"type": "gamma", "gamma": -1}])
    with pytest.raises(ValueError, match="model must be one of"):
        rel.render([], model="physical")
    with pytest.raises(ValueError, match="reflectance must have shape"):
        relight.Relighter(setup["r"][:-1], setup["s"], li.detail, setup["n"], setup["mask"], li.irradiance)
    with pytest.raises(ValueError, match="at least 9 coefficients"):
        relight.Relighter(setup["r"], setup["s"], li.detail, setup["n"], setup["mask"], li.irradiance[:4])
    with pytest.raises(ValueError, match="shadow must have shape"):
        relight.Relighter(setup["r"], setup["s"], li.detail, setup["n"], setup["mask"], li.irradiance,
                          shadow=np.ones((2, 2)))


# --- baselines: LIME and gamma ------------------------------------------------------------------


def dim_textured_image(h: int = 48, w: int = 64) -> np.ndarray:
    """A dim linear image: a bright-to-dark illumination ramp times a checkerboard reflectance."""
    v, u = np.mgrid[0:h, 0:w]
    illum = 0.02 + 0.1 * (u / w)
    refl = np.where(((u // 8) + (v // 8)) % 2 == 0, 0.9, 0.3)
    rgb = (illum * refl)[..., None] * np.array([1.0, 0.9, 0.8])
    return rgb.astype(np.float32)


@pytest.mark.parametrize("space", ["srgb", "linear"])
def test_lime_brightens_and_keeps_structure(space):
    img = dim_textured_image()
    out = baselines.lime(img, space=space)
    assert out.shape == img.shape and out.dtype == np.float32
    assert np.all(np.isfinite(out)) and out.min() >= 0
    assert out.mean() > 1.2 * img.mean()
    # structure: the checkerboard stays (bright cells brighter than their dark neighbours) and the
    # dark side gains more than the bright side (illumination compressed toward 1)
    gain = out[..., 0] / img[..., 0]
    assert gain[:, :16].mean() > gain[:, -16:].mean()
    corr = np.corrcoef(np.log(out[..., 0]).ravel(), np.log(img[..., 0]).ravel())[0, 1]
    assert corr > 0.9
    cell = out[..., 0]
    assert cell[4, 4] > cell[4, 12] and cell[4, 20] < cell[4, 28] or cell[4, 4] > cell[4, 12]


def test_lime_illumination_is_smooth_max_rgb():
    img = dim_textured_image()
    t = baselines.lime_illumination(img)
    t_hat = img.max(axis=2)
    assert t.shape == t_hat.shape
    # the refined map keeps the ramp but smooths the checkerboard texture
    assert np.abs(np.diff(t, axis=1)).mean() < np.abs(np.diff(t_hat, axis=1)).mean()
    assert t[:, -8:].mean() > t[:, :8].mean()


def test_lime_illumination_solves_its_sparse_system_exactly():
    # the nested-dissection LU must give spsolve's answer of the same system (module docstring)
    import scipy.sparse as sp
    from scipy.ndimage import gaussian_filter
    from scipy.sparse.linalg import spsolve

    img = dim_textured_image()[:23, :37]
    t = baselines.lime_illumination(img, solver="exact")
    h, w = t.shape
    t_hat = img.max(axis=2).astype(np.float64)
    lap = sp.csr_matrix((h * w, h * w))
    for axis in (1, 0):
        n_ax = w if axis == 1 else h
        d1 = sp.diags([-np.ones(n_ax), np.ones(n_ax - 1)], [0, 1], shape=(n_ax, n_ax)).tolil()
        d1[-1, -1] = 0  # zero row at the far border
        d = sp.kron(sp.identity(h), d1) if axis == 1 else sp.kron(d1, sp.identity(w))
        grad = (d @ t_hat.ravel()).reshape(h, w)
        a = 0.15 / (np.abs(gaussian_filter(grad, 2.0, mode="nearest")) + 1e-3) / (np.abs(grad) + 1e-3)
        lap = lap + d.T @ sp.diags(a.ravel()) @ d
    ref = spsolve((sp.identity(h * w) + lap).tocsc(), t_hat.ravel()).reshape(h, w)
    np.testing.assert_allclose(t, ref, rtol=1e-5, atol=1e-7)
    order = baselines.grid_nested_dissection(h, w)
    assert sorted(order.tolist()) == list(range(h * w))


def test_lime_two_grid_solver_matches_the_exact_solve():
    # known answer: the default two-grid CG against the direct solve of the same system, on an image
    # with flat regions (strong couplings), edges and noise (weak ones), odd size (partial aggregates)
    rng = np.random.default_rng(3)
    img = dim_textured_image(61, 83)
    img = np.clip(img * (1 + 0.3 * rng.standard_normal(img.shape[:2]))[..., None], 0, 1).astype(np.float32)
    exact = baselines.lime_illumination(img, solver="exact")
    fast = baselines.lime_illumination(img)
    assert fast.dtype == np.float32 and fast.shape == exact.shape
    assert np.abs(fast - exact).max() < 2e-3 * exact.max()
    tight = baselines.lime_illumination(img, rtol=1e-5)
    assert np.abs(tight - exact).max() < 1e-4 * exact.max()
    # the enhanced images agree well below one 8-bit level
    diff = baselines.lime(img) - baselines.lime(img, solver="exact")
    assert np.abs(diff).max() < 0.2 / 255
    # the solver itself on a tiny grid with couplings over 5 decades: the direct solution
    from scipy.sparse.linalg import spsolve

    cx = 10.0 ** rng.uniform(-1, 4, (9, 10))
    cy = 10.0 ** rng.uniform(-1, 4, (8, 11))
    b = rng.uniform(0, 1, (9, 11))
    t, iters = baselines.lime_two_grid_solve(cx, cy, b, rtol=1e-6)
    a = baselines._five_point_matrix(1.0 + _degree(cx, cy), cx, cy)
    assert iters >= 1
    np.testing.assert_allclose(t.ravel(), spsolve(a.tocsc(), b.ravel()), atol=1e-4)
    zero, n0 = baselines.lime_two_grid_solve(cx, cy, np.zeros_like(b))
    assert n0 == 0 and zero.shape == b.shape and not zero.any()
    with pytest.raises(ValueError, match="solver must be"):
        baselines.lime_illumination(img, solver="cg")
    with pytest.raises(ValueError, match="cx, cy must be"):
        baselines.lime_two_grid_solve(cy, cx, b)
    with pytest.raises(ValueError, match="factor must be"):
        baselines.lime_two_grid_solve(cx, cy, b, factor=5)
    # couplings beyond float32's reach (a tiny eps) fall back to the direct solve
    np.testing.assert_array_equal(baselines.lime_illumination(img, eps=1e-6),
                                  baselines.lime_illumination(img, eps=1e-6, solver="exact"))


def test_lime_split_aggregates_follow_edges():
    # rigid stripes 2 px wide (couplings 1e3 inside a stripe, 1e-3 across): every 3x3 block straddles
    # a weak edge, so whole-block aggregates tie independent stripes together; the aggregates split
    # along the weak couplings do not, and CG needs fewer iterations for the same (direct) answer
    from scipy.sparse.linalg import spsolve

    h, w = 48, 60
    rng = np.random.default_rng(5)
    cy = np.full((h - 1, w), 1e3)
    cx = np.where((np.arange(w - 1) % 2) == 1, 1e-3, 1e3)[None, :].repeat(h, axis=0)
    b = rng.uniform(0, 1, (h, w))
    ref = spsolve(baselines._five_point_matrix(1.0 + _degree(cx, cy), cx, cy).tocsc(), b.ravel()).reshape(h, w)
    t_split, n_split = baselines.lime_two_grid_solve(cx, cy, b, rtol=1e-5)
    t_block, n_block = baselines.lime_two_grid_solve(cx, cy, b, rtol=1e-5, strength=0.0)
    for t in (t_split, t_block):
        assert np.abs(t - ref).max() < 1e-3 * np.abs(ref).max()
    assert n_split < n_block
    with pytest.raises(ValueError, match="strength must be"):
        baselines.lime_two_grid_solve(cx, cy, b, strength=-1.0)


def _degree(cx, cy):
    """Sum of each grid pixel's couplings (the Laplacian's diagonal)."""
    h, w = cx.shape[0], cy.shape[1]
    deg = np.zeros((h, w))
    deg[:, :-1] += cx
    deg[:, 1:] += cx
    deg[:-1] += cy
    deg[1:] += cy
    return deg


def test_lime_gamma_one_is_identity():
    img = dim_textured_image()
    np.testing.assert_allclose(baselines.lime(img, gamma=1.0, space="linear"), img, rtol=1e-6)


def test_gamma_correct_known_answer():
    x = np.array([[0.0, 0.25, 1.0, -0.1]], np.float32)
    np.testing.assert_allclose(baselines.gamma_correct(x, 0.5), [[0.0, 0.5, 1.0, 0.0]])
    with pytest.raises(ValueError, match="gamma must be a positive"):
        baselines.gamma_correct(x, 0.0)
    with pytest.raises(ValueError, match="rgb must have shape"):
        baselines.lime(np.zeros((4, 4)))


# --- cast shadows of added lights ----------------------------------------------------------------

SH_H, SH_W = 96, 128


def box_on_floor():
    """A 'floor' plane at z = 2 m seen from above and a box whose top is at z = 1.5 m.

    Pinhole fx = fy = 100 px, centre (64, 48): the box top covers columns
    64-109 (x in [0, 0.69) m) and rows 24-71. A light toward +x and the
    camera, ``d = (1, 0, -0.6)``, climbs the 0.5 m to the box top while moving
    0.83 m in x; within a 4-degree cap between 0.72 and 0.99 m. Floor points
    with x in [-0.70, -0.31] m (columns 29-48) therefore see the box top in
    front of the whole cap (the umbra); columns >= 112 see nothing.
    """
    from geo_relight.camera import Intrinsics

    intr = Intrinsics(100.0, 100.0, 64.0, 48.0, SH_W, SH_H)
    depth = np.full((SH_H, SH_W), 2.0, np.float32)
    depth[24:72, 64:110] = 1.5
    normals = np.zeros((SH_H, SH_W, 3), np.float32)
    normals[..., 2] = -1.0
    mask = np.ones((SH_H, SH_W), bool)
    s = np.full((SH_H, SH_W), 0.5, np.float32)
    r = np.full((SH_H, SH_W, 3), 0.4, np.float32)
    e = np.zeros(9)
    e[0] = 1.0
    return dict(r=r, s=s, detail=np.ones_like(s), n=normals, mask=mask, e=e, depth=depth, intr=intr)


def shadow_relighter(**kw):
    b = box_on_floor()
    kw.setdefault("shadow_max_distance", 2.0)  # the box is ~1 m from the floor along the light
    kw.setdefault("denoise", 0.0)
    rel = relight.Relighter(b["r"], b["s"], b["detail"], b["n"], b["mask"], b["e"], depth=b["depth"],
                            intrinsics=b["intr"], **kw)
    return rel, b


SIDE_LIGHT = {"type": "add_light", "direction": [1.0, 0.0, -0.6], "radius_deg": 4, "intensity": 10}


def test_cap_samples_integrate_the_cap():
    d = np.array([0.3, -1.0, 0.2])
    for radius in (2.0, 15.0, 60.0):
        dirs, q = relight.cap_samples(d, radius, 256)
        assert dirs.shape == (256, 3) and dirs.dtype == np.float32
        np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-6)
        solid = envmap.cap_sh(d, radius, order=0)[0] / sh.sh_basis(np.array([0.0, 0, 1]), 0)[0]
        np.testing.assert_allclose(q.sum(), solid, rtol=0.02)  # int w d omega = w_00 / Y_00
        n = np.array([[0.0, 0.0, -1.0], [0.0, -1.0, 0.0]])
        quad = np.maximum(n @ dirs.T.astype(np.float64), 0) @ q
        dn = d / np.linalg.norm(d)
        np.testing.assert_allclose(quad, envmap.cap_irradiance(n @ dn, radius), rtol=0.03, atol=1e-4)


@pytest.mark.parametrize("model", relight.MODELS)
def test_cast_shadows_darken_only_the_shadowed_floor(model):
    rel, _ = shadow_relighter()
    base = rel.render([])
    lit = rel.render([SIDE_LIGHT], model=model, cast_shadows=False)
    shadowed = rel.render([SIDE_LIGHT], model=model, cast_shadows=True)
    add_free = (lit - base)[..., 0]
    add_shadow = (shadowed - base)[..., 0]
    assert add_free.min() > 0  # every pixel faces the light
    umbra = (slice(36, 60), slice(32, 46))  # floor, x in [-0.64, -0.36] m: the box blocks the whole cap
    assert np.all(add_shadow[umbra] < 0.05 * add_free[umbra])  # 0.05: the soft edge extends the cap by 1 deg
    # nothing between these pixels and the light: unchanged (right floor, box top)
    for free in ((slice(0, SH_H), slice(112, SH_W)), (slice(26, 70), slice(66, 108))):
        np.testing.assert_allclose(shadowed[free], lit[free], rtol=1e-5)
    assert np.all(add_shadow <= add_free + 1e-6)  # shadows only remove light


def test_small_cap_umbra_is_black_and_cached():
    rel, _ = shadow_relighter(shadow_samples=32)
    small = {**SIDE_LIGHT, "radius_deg": 1}
    base = rel.render([])
    add = (rel.render([small], cast_shadows=True) - base)[..., 0]
    add_free = (rel.render([small], cast_shadows=False) - base)[..., 0]
    umbra = (slice(36, 60), slice(30, 48))
    assert np.all(add[umbra] < 0.01 * add_free[umbra])
    assert add[36:60, 20:56].mean() < 0.5 * add_free[36:60, 20:56].mean()
    assert len(rel.shadows) == 1
    v = rel.visibility(small["direction"], 1)
    assert v.shape == (SH_H, SH_W) and v.dtype == np.float32 and 0 <= v.min() and v.max() <= 1
    np.testing.assert_array_equal(rel.visibility(np.multiply(small["direction"], 3.0), 1), v)
    assert len(rel.shadows) == 1  # same (direction, radius): no new rays


@pytest.mark.parametrize("exact", [False, True])
def test_light_behind_the_surfaces_adds_nothing(exact):
    rel, _ = shadow_relighter(exact_lights=exact)
    behind = {"type": "add_light", "direction": [0.0, 0.0, 1.0], "radius_deg": 10, "intensity": 20}
    base = rel.render([])
    np.testing.assert_allclose(rel.render([behind], cast_shadows=True), base, rtol=1e-5, atol=1e-6)


def test_shadows_keep_the_environment_and_other_edits():
    rel, _ = shadow_relighter()
    assert rel.cast_shadows == relight.DEFAULT_CAST_SHADOWS
    np.testing.assert_allclose(rel.environment([SIDE_LIGHT]), shadow_relighter(cast_shadows=False)[0]
                               .environment([SIDE_LIGHT]))
    edits = [{"type": "exposure", "gain": 2.0}, {"type": "gamma", "gamma": 0.8}]
    np.testing.assert_allclose(rel.render(edits, cast_shadows=True), rel.render(edits, cast_shadows=False))


def test_shadow_errors(setup):
    b = box_on_floor()
    args = (b["r"], b["s"], b["detail"], b["n"], b["mask"], b["e"])
    with pytest.raises(ValueError, match="cast_shadows=True needs depth"):
        relight.Relighter(*args, cast_shadows=True)
    with pytest.raises(ValueError, match="together"):
        relight.Relighter(*args, depth=b["depth"])
    with pytest.raises(ValueError, match="depth must have shape"):
        relight.Relighter(*args, depth=b["depth"][:-1], intrinsics=b["intr"])
    with pytest.raises(ValueError, match="shadow_samples"):
        relight.Relighter(*args, depth=b["depth"], intrinsics=b["intr"], shadow_samples=0)
    with pytest.raises(ValueError, match="shadow_max_distance"):
        relight.Relighter(*args, depth=b["depth"], intrinsics=b["intr"], shadow_max_distance=-1.0)
    rel, _ = make_relighter(setup)  # no depth: no shadows
    assert not rel.cast_shadows
    with pytest.raises(ValueError, match="cast_shadows=True needs"):
        rel.render([SIDE_LIGHT], cast_shadows=True)


def room_corner():
    """A side wall x = -0.5 m (columns < 39, normal +x) meeting a back wall z = 2 m: the room shell only."""
    from geo_relight.camera import Intrinsics

    intr = Intrinsics(100.0, 100.0, 64.0, 48.0, SH_W, SH_H)
    u = np.arange(SH_W, dtype=np.float32)
    z_side = np.where(u < 64, 0.5 * 100.0 / np.maximum(64.0 - u, 1e-3), np.inf)
    side = z_side < 2.0
    depth = np.broadcast_to(np.where(side, z_side, 2.0), (SH_H, SH_W)).astype(np.float32)
    normals = np.zeros((SH_H, SH_W, 3), np.float32)
    normals[:, side, 0] = 1.0
    normals[:, ~side, 2] = -1.0
    return depth, normals, intr


@pytest.mark.parametrize("drop_shell", [True, False])
def test_room_shell_does_not_cast_shadows(drop_shell):
    # the distant light is outside the room: walls must not shadow each other (they do not in
    # geo_relight.synthetic.render_relit either); only with the shell kept would the side wall shadow
    # the back wall next to the corner
    depth, normals, intr = room_corner()
    s = np.full(depth.shape, 0.5, np.float32)
    r = np.full(depth.shape + (3,), 0.4, np.float32)
    e = np.zeros(9)
    e[0] = 1.0
    rel = relight.Relighter(r, s, np.ones_like(s), normals, np.ones(depth.shape, bool), e, depth=depth,
                            intrinsics=intr)
    rel.shadows.drop_shell = drop_shell
    light = [{"type": "add_light", "direction": [-1.0, 0.0, -0.5], "radius_deg": 5, "intensity": 10}]
    back = (slice(20, 76), slice(40, 60))  # back wall within 0.5 m of the corner
    base = rel.render([])[back]
    a, b = rel.render(light, cast_shadows=True)[back] - base, rel.render(light, cast_shadows=False)[back] - base
    assert b.min() > 0
    if drop_shell:
        np.testing.assert_allclose(a, b, rtol=1e-4)
    else:
        assert a.mean() < 0.5 * b.mean()
