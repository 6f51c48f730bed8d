"""Cube maps, export / re-import and the edits contract (geo_relight.envmap)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from geo_relight import envmap, sh
from geo_relight.io import read_image_float, write_png8


def positive_env() -> np.ndarray:
    """An order-2 RGB radiance that is positive everywhere (so a PNG stores it without clipping)."""
    rng = np.random.default_rng(0)
    c = 0.15 * rng.standard_normal((9, 3))
    c[0] = [2.0, 1.8, 1.5]
    assert envmap.render_cube(c, 16).min() > 0.1
    return c


# --- geometry ---------------------------------------------------------------------------------


@pytest.mark.parametrize("size", [1, 7, 32])
def test_texel_solid_angles_sum_to_4pi(size):
    w = envmap.texel_solid_angles(size)
    assert w.shape == (size, size)
    assert 6 * w.sum() == pytest.approx(4 * math.pi, rel=1e-12)
    assert np.all(w > 0)


def test_cube_directions_faces_and_orientation():
    d = envmap.cube_directions(8)
    assert d.shape == (6, 8, 8, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0)
    axes = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])
    centre = d[:, 3:5, 3:5].mean(axis=(1, 2))
    np.testing.assert_allclose(centre / np.linalg.norm(centre, axis=-1, keepdims=True), axes, atol=1e-12)
    # the front face (+Z) looks like the photo: x grows to the right, y downward
    assert d[4, 4, 7, 0] > d[4, 4, 0, 0] and d[4, 7, 4, 1] > d[4, 0, 4, 1]


def test_cross_has_no_seams():
    # neighbouring pixels across every internal edge of the cross look in nearby directions
    size = 16
    cross = envmap.cube_to_cross(envmap.cube_directions(size))
    filled = np.linalg.norm(cross, axis=-1) > 0.5
    step = 2.5 * (2.0 / size)  # a couple of texel angles
    for axis in (0, 1):
        a, b = (cross[:-1], cross[1:]) if axis == 0 else (cross[:, :-1], cross[:, 1:])
        both = (filled[:-1] & filled[1:]) if axis == 0 else (filled[:, :-1] & filled[:, 1:])
        gap = np.linalg.norm(a - b, axis=-1)[both]
        assert gap.max() < step


def test_cross_round_trip_and_errors():
    faces = np.random.default_rng(0).random((6, 5, 5, 3)).astype(np.float32)
    np.testing.assert_array_equal(envmap.cross_to_cube(envmap.cube_to_cross(faces)), faces)
    with pytest.raises(ValueError, match="horizontal cross"):
        envmap.cross_to_cube(np.zeros((10, 12, 3)))


def test_cube_lookup_inverts_directions():
    d = envmap.cube_directions(9)
    face, row, col = envmap.cube_lookup(d, 9)
    f, r, c = np.meshgrid(np.arange(6), np.arange(9), np.arange(9), indexing="ij")
    np.testing.assert_array_equal(face, f)
    np.testing.assert_array_equal(row, r)
    np.testing.assert_array_equal(col, c)


def test_equirect_solid_angles_sum_to_4pi():
    assert envmap.equirect_solid_angles(10).sum() == pytest.approx(4 * math.pi, rel=1e-12)
    d = envmap.equirect_directions(10)
    assert d.shape == (10, 20, 3)
    np.testing.assert_allclose(d[5, 10], [0, 0, 1], atol=0.2)  # centre = camera forward


# --- rendering and projection -----------------------------------------------------------------


def test_render_then_project_returns_coefficients():
    c = positive_env()
    faces = envmap.render_cube(c, 64)
    assert faces.shape == (6, 64, 64, 3) and faces.dtype == np.float32
    back = envmap.project_cube(faces)
    assert np.abs(back - c).max() < 1e-3 * np.abs(c).max()


def test_render_gray_and_order4():
    rng = np.random.default_rng(3)
    c = rng.standard_normal(25)
    faces = envmap.render_cube(c, 48)
    np.testing.assert_array_equal(faces[..., 0], faces[..., 2])
    assert np.abs(envmap.project_cube(faces[..., :1], order=4)[:, 0] - c).max() < 2e-3 * np.abs(c).max()


def test_project_sphere_samples_eq29():
    c = positive_env()
    back = envmap.project_sphere_samples(envmap.render_cube(c, 64), n=100_000, seed=1)
    # Monte Carlo: error ~ 1 / sqrt(N), about 0.5 % of L_00 here
    assert np.abs(back - c).max() < 0.02 * np.abs(c[0]).max()


def test_project_errors():
    with pytest.raises(ValueError, match=r"faces must have shape \(6, size, size"):
        envmap.project_cube(np.zeros((5, 4, 4, 3)))
    with pytest.raises(ValueError, match="radiance_sh must have shape"):
        envmap.render_cube(np.zeros((9, 2)), 4)
    with pytest.raises(ValueError, match="size must be a positive integer"):
        envmap.render_cube(np.zeros(9), 0)


# --- caps ---------------------------------------------------------------------------------------


def test_cap_sh_known_answers():
    d = np.array([0.2, -0.9, 0.3])
    full = envmap.cap_sh(d, 180.0)
    # whole sphere (the soft edge leaves w = 1/2 only at the antipode): constant 1
    assert full[0] == pytest.approx(2 * math.sqrt(math.pi), rel=1e-4)
    assert np.abs(full[1:]).max() < 1e-4
    r = 30.0
    area = 2 * math.pi * (1 - math.cos(math.radians(r)))  # the linear edge is symmetric: same area
    small = envmap.cap_sh(d, r)
    assert small[0] == pytest.approx(area / (2 * math.sqrt(math.pi)), rel=2e-3)
    # matches a brute-force cube projection of the cap
    dirs = envmap.cube_directions(128)
    w = envmap.cap_weight(dirs @ (d / np.linalg.norm(d)), r)
    np.testing.assert_allclose(small, envmap.project_cube(w)[:, 0], atol=2e-4)


def test_cap_product_sh_matches_cube_round_trip():
    c = positive_env()
    d = np.array([1.0, -1.0, 0.5])
    dirs = envmap.cube_directions(128)
    w = envmap.cap_weight(dirs @ (d / np.linalg.norm(d)), 40.0)
    brute = envmap.project_cube(envmap.render_cube(c, 128) * w[..., None])
    np.testing.assert_allclose(envmap.cap_product_sh(c, d, 40.0), brute, atol=2e-4)


def test_cap_irradiance_of_whole_sphere_is_pi():
    np.testing.assert_allclose(envmap.cap_irradiance(np.linspace(-1, 1, 7), 180.0), math.pi, rtol=1e-4)


# --- export / import ----------------------------------------------------------------------------


def test_unedited_png_export_round_trip(tmp_path):
    c = positive_env()
    p = tmp_path / "env.png"
    exposure = envmap.export_envmap(c, p, layout="cross", size=32)
    img = read_image_float(p)
    assert img.shape == (96, 128, 3)
    # headroom: the maximum sits at 1/4 (linear) of the 8-bit range
    assert img.max() == pytest.approx(1 / envmap.PNG_HEADROOM, rel=0.03)
    back = envmap.import_envmap(p, exposure=exposure)
    assert back.shape == (9, 3)
    assert np.abs(back - c).max() < 0.01 * np.abs(c).max()
    back_s = envmap.import_envmap(p, exposure=exposure, method="samples", seed=3)
    assert np.abs(back_s - c).max() < 0.03 * np.abs(c).max()


@pytest.mark.parametrize("layout, ext", [("faces", "png"), ("equirect", "png"), ("cross", "exr"),
                                         ("equirect", "exr"), ("faces", "exr")])
def test_other_layouts_round_trip(tmp_path, layout, ext):
    c = positive_env()
    p = tmp_path / f"env.{ext}"
    exposure = envmap.export_envmap(c, p, layout=layout, size=32)
    if layout == "faces":
        assert all((tmp_path / f"env_{n}.{ext}").is_file() for n in envmap.FACE_NAMES)
        assert not p.exists()
    tol = 0.01 if ext == "png" else 1e-3  # 8-bit rounding vs float32
    assert np.abs(envmap.import_envmap(p, exposure=exposure) - c).max() < tol * np.abs(c).max()
    if layout == "faces":  # any one face file names the set
        back = envmap.import_envmap(tmp_path / f"env_pz.{ext}", exposure=exposure)
        assert np.abs(back - c).max() < tol * np.abs(c).max()


def test_reference_makes_clipped_export_exact(tmp_path):
    c = positive_env()
    c[1] = [3.0, 3.0, 3.0]  # strong y dipole: negative radiance toward -y, clipped in a PNG
    assert envmap.render_cube(c, 16).min() < 0
    p = tmp_path / "env.png"
    exposure = envmap.export_envmap(c, p)
    plain = envmap.import_envmap(p, exposure=exposure)
    assert np.abs(plain - c).max() > 0.05  # the clipping is visible ...
    exact = envmap.import_envmap(p, exposure=exposure, reference=c)
    np.testing.assert_allclose(exact, c, atol=1e-9)  # ... and compensated


def test_painted_export_moves_light_toward_the_paint(tmp_path):
    c = positive_env()
    p = tmp_path / "env.png"
    exposure = envmap.export_envmap(c, p, size=32)
    img = read_image_float(p)
    s = 32
    # the +X face sits at row 1, column 2 of the cross: paint a white spot at its centre
    img[s + 12 : s + 20, 2 * s + 12 : 2 * s + 20] = 1.0
    write_png8(tmp_path / "edited.png", img)
    edited = envmap.import_envmap(tmp_path / "edited.png", exposure=exposure)
    d = edited - c
    assert np.all(d[0] > 0)  # more light overall
    assert np.all(d[3] > 0)  # Y_11 ~ x grows: light toward +x
    assert np.all(d[3] > 5 * np.abs(d[1])) and np.all(d[3] > 5 * np.abs(d[2]))


def test_export_import_errors(tmp_path):
    c = positive_env()
    with pytest.raises(ValueError, match=r"\.png or \.exr"):
        envmap.export_envmap(c, tmp_path / "env.jpg")
    with pytest.raises(ValueError, match="layout must be"):
        envmap.export_envmap(c, tmp_path / "env.png", layout="sphere")
    with pytest.raises(ValueError, match="exposure must be > 0"):
        envmap.export_envmap(c, tmp_path / "env.png", exposure=0.0)
    p = tmp_path / "env.png"
    envmap.export_envmap(c, p, size=8)
    with pytest.raises(ValueError, match="exposure is required"):
        envmap.import_envmap(p, exposure=None)
    with pytest.raises(ValueError, match="method must be"):
        envmap.import_envmap(p, exposure=1.0, method="mc")
    with pytest.raises(ValueError, match="not found"):
        envmap.import_envmap(tmp_path / "missing.png", exposure=1.0)
    write_png8(tmp_path / "odd.png", np.zeros((10, 13, 3)))
    with pytest.raises(ValueError, match="neither a horizontal cross"):
        envmap.import_envmap(tmp_path / "odd.png", exposure=1.0)


# --- the edits contract -------------------------------------------------------------------------


def test_parse_edits_valid(tmp_path):
    edits = [
        {"type": "add_light", "direction": [0, -2, 0], "radius_deg": 20, "intensity": 3},
        {"type": "add_light", "direction": [1, 0, 0], "radius_deg": 180, "intensity": 0, "color": [1, 0.5, 0]},
        {"type": "remove_light", "direction": [0, 0, 1], "radius_deg": 10.5},
        {"type": "exposure", "gain": 1.5},
        {"type": "gamma", "gamma": 0.7},
        {"type": "envmap", "path": "edited.png"},
    ]
    f = tmp_path / "edits.json"
    f.write_text(json.dumps(edits))
    out = envmap.parse_edits(f)
    assert [e.type for e in out] == [e["type"] for e in edits]
    assert out[0].direction == (0.0, -1.0, 0.0) and out[0].color == (1.0, 1.0, 1.0)
    assert out[1].color == (1.0, 0.5, 0.0)
    assert out[3] == envmap.Exposure(1.5)
    assert out[5].path == str(tmp_path / "edited.png")  # relative to the edits file
    assert envmap.parse_edits(edits, base_dir="/x")[5].path == "/x/edited.png"
    assert envmap.parse_edits(out) == out  # already-parsed edits pass through


OK = {"type": "exposure", "gain": 2}


@pytest.mark.parametrize(
    "bad, message",
    [
        ({"type": "spotlight"}, r"edit 1 \(spotlight\): unknown type"),
        ({"type": "exposure", "gain": 2, "gian": 1}, r"edit 1 \(exposure\): unknown field 'gian'"),
        ({"type": "add_light", "direction": [0, 0, 1], "intensity": 1},
         r"edit 1 \(add_light\): missing field 'radius_deg'"),
        ({"type": "add_light", "direction": [0, 0, 0], "radius_deg": 5, "intensity": 1},
         r"edit 1 \(add_light\): direction must be a nonzero"),
        ({"type": "add_light", "direction": [0, 1], "radius_deg": 5, "intensity": 1},
         r"edit 1 \(add_light\): direction must be a list of 3"),
        ({"type": "add_light", "direction": [0, 0, 1], "radius_deg": 0, "intensity": 1},
         r"edit 1 \(add_light\): radius_deg must be in \(0, 180\]"),
        ({"type": "remove_light", "direction": [0, 0, 1], "radius_deg": 181},
         r"edit 1 \(remove_light\): radius_deg must be in \(0, 180\]"),
        ({"type": "add_light", "direction": [0, 0, 1], "radius_deg": 5, "intensity": -1},
         r"edit 1 \(add_light\): intensity must be >= 0"),
        ({"type": "add_light", "direction": [0, 0, 1], "radius_deg": 5, "intensity": 1, "color": [1, -1, 0]},
         r"edit 1 \(add_light\): color"),
        ({"type": "exposure", "gain": 0}, r"edit 1 \(exposure\): gain must be > 0"),
        ({"type": "exposure", "gain": -2}, r"edit 1 \(exposure\): gain must be > 0"),
        ({"type": "exposure", "gain": "2"}, r"edit 1 \(exposure\): gain must be a number"),
        ({"type": "exposure", "gain": True}, r"edit 1 \(exposure\): gain must be a number"),
        ({"type": "gamma", "gamma": 0}, r"edit 1 \(gamma\): gamma must be > 0"),
        ({"type": "envmap", "path": ""}, r"edit 1 \(envmap\): path must be"),
        ({"gain": 2}, r"edit 1: missing field 'type'"),
        ("exposure", r"edit 1: expected a JSON object"),
    ],
)
def test_parse_edits_errors_name_the_index(bad, message):
    with pytest.raises(ValueError, match=message):
        envmap.parse_edits([OK, bad])


def test_parse_edits_top_level_errors(tmp_path):
    with pytest.raises(ValueError, match="JSON list"):
        envmap.parse_edits({"type": "exposure", "gain": 2})
    with pytest.raises(ValueError, match="not found"):
        envmap.parse_edits(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("[{")
    with pytest.raises(ValueError, match="not valid JSON"):
        envmap.parse_edits(tmp_path / "bad.json")


def test_sh_convention_shared_with_envmap():
    # the cube map uses the project's basis: Y_11 ~ x is largest on the +X face
    faces = envmap.render_cube(np.eye(9)[3], 8)[..., 0]
    assert faces[0].mean() == pytest.approx(faces.max(axis=(1, 2)).max(), rel=0.2)
    assert faces[0].mean() > 0 > faces[1].mean()
    assert sh.sh_basis(np.array([1.0, 0, 0]))[3] > 0
