"""Bad inputs fail cleanly (one line naming the file or field, with a hint); awkward real inputs work.

Each bad case runs through the CLI in a subprocess (exit status, one line on
stderr, nothing written) and through the API (the same ValueError).
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from geo_relight import io, synthetic
from geo_relight.datasets import load_rgbd, resample_depth
from geo_relight.scene import PipelineConfig, Scene

REPO = Path(__file__).resolve().parents[1]
FAST = PipelineConfig(refine=None)


def cli(*args, cwd=None):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "geo_relight", *map(str, args)], capture_output=True, text=True,
                          env=env, cwd=cwd, timeout=300)


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    d = tmp_path_factory.mktemp("room")
    syn = synthetic.make_room_scene(seed=5, width=96, height=72)
    return syn, synthetic.save_scene(syn, d)


@pytest.fixture(scope="module")
def bundle(room, tmp_path_factory):
    _, p = room
    out = tmp_path_factory.mktemp("b") / "bundle"
    Scene.from_files(p["color"], p["depth"], intrinsics=str(p["intrinsics"]), config=FAST).save(out)
    return out


def one_line_error(r, *words):
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1, r.stderr
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


def decompose(tmp_path, color, depth, *extra):
    out = tmp_path / "out"
    r = cli("decompose", color, depth, "--out", out, "--quiet", "--no-refine", *extra)
    return r, out


# --- bad inputs ---------------------------------------------------------------------------------


def test_eight_bit_depth_is_refused_unless_a_scale_is_given(room, tmp_path):
    _, p = room
    d16 = cv2.imread(str(p["depth"]), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(tmp_path / "d8.png"), np.clip(d16 // 20, 0, 255).astype(np.uint8))  # decimetres/2
    r, out = decompose(tmp_path, p["color"], tmp_path / "d8.png", "--intrinsics", p["intrinsics"])
    one_line_error(r, "d8.png", "8-bit", "--depth-scale")
    assert not out.exists()
    with pytest.raises(ValueError, match="8-bit depth"):
        io.read_depth(tmp_path / "d8.png")
    z, m = io.read_depth(tmp_path / "d8.png", depth_scale=50.0)  # given explicitly: read as units
    np.testing.assert_allclose(z[m], np.clip(d16 // 20, 0, 255)[m] / 50.0, rtol=1e-6)
    r, out = decompose(tmp_path, p["color"], tmp_path / "d8.png", "--intrinsics", p["intrinsics"], "--depth-scale",
                       "50")
    assert r.returncode == 0, r.stderr


def test_almost_no_valid_depth_is_refused(room, tmp_path):
    _, p = room
    z = np.zeros((72, 96), np.uint16)
    z[:2, :3] = 2000  # 0.09 % of the pixels
    cv2.imwrite(str(tmp_path / "sparse.png"), z)
    r, out = decompose(tmp_path, p["color"], tmp_path / "sparse.png", "--intrinsics", p["intrinsics"])
    one_line_error(r, "sparse.png", "valid", "1 %")
    assert not out.exists()
    with pytest.raises(ValueError, match="valid"):
        load_rgbd(p["color"], tmp_path / "sparse.png", intrinsics=str(p["intrinsics"]))


@pytest.mark.parametrize("content", [b"", b"not an image at all", b"\x89PNG\r\n\x1a\n\x00\x00truncated"])
@pytest.mark.parametrize("which", ["color", "depth"])
def test_empty_truncated_or_non_image_files_are_refused(room, tmp_path, content, which):
    _, p = room
    bad = tmp_path / "bad.png"
    bad.write_bytes(content)
    args = (bad, p["depth"]) if which == "color" else (p["color"], bad)
    r, out = decompose(tmp_path, *args, "--intrinsics", p["intrinsics"])
    one_line_error(r, "bad.png")
    assert not out.exists()
    with pytest.raises(ValueError, match="bad.png"):
        load_rgbd(*args, intrinsics=str(p["intrinsics"]))


def test_a_bundle_of_an_incompatible_version_is_refused(bundle, tmp_path):
    newer = tmp_path / "newer"
    shutil.copytree(bundle, newer)
    meta = json.loads((newer / "scene.json").read_text())
    assert meta["bundle_format"] == 1
    meta["bundle_format"] = 7
    (newer / "scene.json").write_text(json.dumps(meta))
    one_line_error(cli("relight", newer, "--gamma", "0.7", "--out", tmp_path / "x.png"), "newer", "format 7")
    with pytest.raises(ValueError, match="format 7"):
        Scene.load(newer)
    broken = tmp_path / "broken"
    shutil.copytree(bundle, broken)
    np.save(broken / "shading.npy", np.zeros((10, 10), np.float32))
    one_line_error(cli("relight", broken, "--gamma", "0.7", "--out", tmp_path / "y.png"), "shading.npy", "96x72")
    (broken / "shading.npy").write_bytes(b"garbage")
    one_line_error(cli("envmap", broken, "--out", tmp_path / "e.png"), "shading.npy", "not readable")
    assert not list(tmp_path.glob("*.png"))


def test_an_envmap_edit_of_the_wrong_size_or_layout_is_refused(bundle, tmp_path):
    cv2.imwrite(str(tmp_path / "env.png"), np.zeros((50, 70, 3), np.uint8))
    (tmp_path / "e.json").write_text(json.dumps([{"type": "envmap", "path": "env.png"}]))
    r = cli("relight", bundle, "--edits", tmp_path / "e.json", "--out", tmp_path / "x.png")
    one_line_error(r, "edit 0", "env.png", "cross")
    (tmp_path / "e.json").write_text(json.dumps([{"type": "envmap", "path": "nowhere.png"}]))
    one_line_error(cli("relight", bundle, "--edits", tmp_path / "e.json", "--out", tmp_path / "x.png"), "edit 0",
                   "nowhere.png")
    with pytest.raises(ValueError, match="edit 0"):
        Scene.load(bundle).relight(tmp_path / "e.json")


@pytest.mark.parametrize("edit, words", [
    ({"type": "add_light", "direction": [0, -1, 0], "radius_deg": 30, "intensty": 3}, ["intensty", "'intensity'"]),
    ({"type": "gamma", "gamma": 0.7, "extra": 1}, ["'extra'", "allowed fields: gamma"]),
    ({"type": "add_lite", "direction": [0, -1, 0]}, ["add_lite", "unknown type"]),
    ({"type": "exposure"}, ["missing field 'gain'"]),
])
def test_edits_with_unknown_or_misspelled_fields_name_the_field(bundle, tmp_path, edit, words):
    (tmp_path / "e.json").write_text(json.dumps([{"type": "exposure", "gain": 1.0}, edit]))
    r = cli("relight", bundle, "--edits", tmp_path / "e.json", "--out", tmp_path / "x.png")
    one_line_error(r, "edit 1", *words)
    with pytest.raises(ValueError, match="edit 1"):
        Scene.load(bundle).relight([{"type": "exposure", "gain": 1.0}, edit])
    assert not (tmp_path / "x.png").exists()


# --- awkward inputs that must work --------------------------------------------------------------


def test_sky_nan_and_inf_depth_mean_no_surface(room, tmp_path):
    syn, p = room
    z = syn.depth.astype(np.float32).copy()
    z[:10] = 1e11  # a renderer's sky
    z[10:12] = np.inf
    z[12:14] = np.nan
    z[14:16] = 1e10
    np.save(tmp_path / "sky.npy", z)
    depth, mask = io.read_depth(tmp_path / "sky.npy")
    assert not mask[:16].any() and np.all(depth[:16] == 0)
    assert mask[16:].sum() == int(syn.mask[16:].sum())
    r, out = decompose(tmp_path, p["color"], tmp_path / "sky.npy", "--intrinsics", p["intrinsics"])
    assert r.returncode == 0 and "warning" not in r.stderr, r.stderr
    s = Scene.load(out)
    assert not s.mask[:16].any() and np.all(np.isfinite(s.reflectance)) and np.all(np.isfinite(s.shading))


@pytest.mark.parametrize("kind", ["gray", "gray16", "rgb16", "rgba", "rgba16"])
def test_gray_sixteen_bit_and_rgba_color_work(room, tmp_path, kind):
    _, p = room
    bgr = cv2.imread(str(p["color"]))
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    img = {"gray": gray, "gray16": gray.astype(np.uint16) * 257, "rgb16": bgr.astype(np.uint16) * 257,
           "rgba": cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA),
           "rgba16": cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA).astype(np.uint16) * 257}[kind]
    cv2.imwrite(str(tmp_path / "c.png"), img.astype(np.uint16 if "16" in kind else np.uint8))
    rgb = io.read_color(tmp_path / "c.png")
    assert rgb.shape == (72, 96, 3) and rgb.dtype == np.float32
    ref = io.read_color(p["color"])
    if kind.startswith("gray"):
        assert np.allclose(rgb[..., 0], rgb[..., 2])
    else:
        np.testing.assert_allclose(rgb, ref, atol=1e-6)
    r, out = decompose(tmp_path, tmp_path / "c.png", p["depth"], "--intrinsics", p["intrinsics"])
    assert r.returncode == 0, r.stderr
    assert "warning" not in r.stderr, r.stderr  # a gray image has one chromaticity: no warning flood either


def _jpeg_with_orientation(src: np.ndarray, path: Path, tag: int) -> None:
    from PIL import Image

    im = Image.fromarray(src)
    exif = Image.Exif()
    exif[0x0112] = tag
    im.save(path, exif=exif.tobytes(), quality=95)


def test_jpeg_exif_orientation_is_refused_or_applied_as_asked(room, tmp_path):
    _, p = room
    rgb8 = cv2.cvtColor(cv2.imread(str(p["color"])), cv2.COLOR_BGR2RGB)
    _jpeg_with_orientation(rgb8, tmp_path / "upright.jpg", 1)
    _jpeg_with_orientation(cv2.rotate(rgb8, cv2.ROTATE_180), tmp_path / "rot.jpg", 3)
    assert io.exif_orientation_of(tmp_path / "rot.jpg") == 3
    r, out = decompose(tmp_path, tmp_path / "rot.jpg", p["depth"], "--intrinsics", p["intrinsics"])
    one_line_error(r, "rot.jpg", "EXIF orientation 3", "--exif-orientation")
    applied = io.read_color(tmp_path / "rot.jpg", exif_orientation="apply")
    np.testing.assert_allclose(applied, io.read_color(tmp_path / "upright.jpg"), atol=0.03)
    ignored = io.read_color(tmp_path / "rot.jpg", exif_orientation="ignore")
    np.testing.assert_allclose(ignored[::-1, ::-1], applied, atol=1e-6)
    r, out = decompose(tmp_path, tmp_path / "rot.jpg", p["depth"], "--intrinsics", p["intrinsics"],
                       "--exif-orientation", "apply")
    assert r.returncode == 0, r.stderr
    # 90-degree orientations turn a 96x72 image into 72x96: the depth no longer fits, said plainly
    _jpeg_with_orientation(cv2.rotate(rgb8, cv2.ROTATE_90_COUNTERCLOCKWISE), tmp_path / "r6.jpg", 6)
    assert io.read_color(tmp_path / "r6.jpg", exif_orientation="apply").shape == (72, 96, 3)


@pytest.mark.parametrize("size", [(641, 479), (64, 48), (33, 31)])
def test_odd_and_tiny_sizes_run_the_whole_pipeline(tmp_path, size):
    syn = synthetic.make_room_scene(seed=1, width=size[0], height=size[1])
    p = synthetic.save_scene(syn, tmp_path / "in")
    r = cli("decompose", p["color"], p["depth"], "--intrinsics", p["intrinsics"], "--out", tmp_path / "b", "--quiet")
    assert r.returncode == 0, r.stderr
    r = cli("relight", tmp_path / "b", "--add-light", "-1,-1,0", "--out", tmp_path / "lit.npy")
    assert r.returncode == 0, r.stderr
    lit = np.load(tmp_path / "lit.npy")
    assert lit.shape == (size[1], size[0], 3) and np.all(np.isfinite(lit))


@pytest.mark.parametrize("kind", ["dark", "saturated"])
def test_very_dark_and_saturated_images_work(tmp_path, kind):
    syn = synthetic.make_room_scene(seed=2, width=96, height=72)
    lin = syn.rgb * (0.15 if kind == "dark" else 20.0)
    rgb = np.clip(lin, 0, 1).astype(np.float32)
    if kind == "dark":
        assert rgb.mean() < 0.02
    else:
        assert (rgb >= 1).mean() > 0.2
    from geo_relight.scene import run_pipeline  # the API path, on the decoded arrays

    s = run_pipeline(rgb, syn.depth, syn.mask, syn.intrinsics, config=FAST)
    lit = s.relight([{"type": "add_light", "direction": [0, -1, 0], "radius_deg": 30, "intensity": 4}])
    assert np.all(np.isfinite(lit)) and lit[s.mask].mean() > s.relight([])[s.mask].mean()


# --- depth at a lower resolution than color -----------------------------------------------------


def _lowres_depth_case(tmp_path, factor=4):
    """A 256x192 color room and its depth at 64x48 (nearest samples of the true depth), saved as files."""
    syn = synthetic.make_room_scene(seed=3, width=256, height=192, noise=False)
    d_small = syn.depth_clean[factor // 2::factor, factor // 2::factor]
    paths = synthetic.save_scene(syn, tmp_path / "in")
    io.write_png16(tmp_path / "depth_small.png", d_small)
    return syn, paths, tmp_path / "depth_small.png"


@pytest.mark.parametrize("method", ["guided", "nearest", "none"])
def test_low_resolution_depth_is_brought_to_the_color(tmp_path, method):
    syn, paths, small = _lowres_depth_case(tmp_path)
    f = load_rgbd(paths["color"], small, intrinsics=str(paths["intrinsics"]), depth_upsample=method)
    want = (48, 64) if method == "none" else (192, 256)
    assert f.depth.shape == want and f.rgb.shape == want + (3,) and f.intrinsics.size == want[::-1]
    assert f.mask.mean() > 0.9
    if method != "none":
        rel = np.abs(f.depth - syn.depth_clean)[f.mask] / syn.depth_clean[f.mask]
        assert np.median(rel) < 0.01
        assert np.mean(rel > 0.05) < 0.06  # only pixels at silhouettes land on the other surface
    r = cli("decompose", paths["color"], small, "--intrinsics", paths["intrinsics"], "--depth-upsample", method,
            "--out", tmp_path / f"b_{method}", "--quiet", "--no-refine")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / f"b_{method}" / "scene.json").read_text())["intrinsics"]["width"] == want[1]


def test_guided_upsampling_puts_edges_where_the_color_has_them(tmp_path):
    # a step edge that falls inside a depth pixel: nearest puts it on the depth grid, the guide on the color's
    from geo_relight.camera import Intrinsics

    w, h, f = 64, 48, 8
    col = np.full((h, w, 3), 0.2, np.float32)
    col[:, 26:] = 0.7  # the near object starts at column 26, inside depth pixel 3 (columns 24-31)
    z = np.full((h, w), 2.0, np.float32)
    z[:, 26:] = 1.0
    small = z[f // 2::f, f // 2::f].copy()  # depth pixel 3 samples column 28: the near object
    src, dst = Intrinsics(60 / f, 60 / f, (w / f - 1) / 2, (h / f - 1) / 2, w // f, h // f), \
        Intrinsics(60.0, 60.0, (w - 1) / 2, (h - 1) / 2, w, h)
    near = resample_depth(small, small > 0, src, dst, method="nearest")
    guided = resample_depth(small, small > 0, src, dst, method="guided", guide=col)
    err_near = np.mean(np.abs(near - z) > 0.05)
    err_guided = np.mean(np.abs(guided - z) > 0.05)
    assert err_near == pytest.approx(2 / 64)  # columns 24-25: the near object spread over the whole depth pixel
    assert err_guided == 0
    assert set(np.round(np.unique(guided), 3)) <= {1.0, 2.0}  # no flying pixels between the surfaces


def test_aspect_ratios_must_agree_without_depth_intrinsics(tmp_path):
    syn, paths, _ = _lowres_depth_case(tmp_path)
    io.write_png16(tmp_path / "square.png", syn.depth_clean[:, 32:224][::4, ::4])  # 48x48
    r = cli("decompose", paths["color"], tmp_path / "square.png", "--intrinsics", paths["intrinsics"], "--out",
            tmp_path / "b", "--quiet", "--no-refine")
    one_line_error(r, "aspect", "--depth-intrinsics")
    # the depth camera's intrinsics say where its 48x48 field of view lies in the color frame
    ci = syn.intrinsics
    di = f"{ci.fx / 4},{ci.fy / 4},{(ci.cx - 32 + 0.5) / 4 - 0.5},{(ci.cy + 0.5) / 4 - 0.5}"
    r = cli("decompose", paths["color"], tmp_path / "square.png", "--intrinsics", paths["intrinsics"],
            "--depth-intrinsics", di, "--out", tmp_path / "b", "--quiet", "--no-refine")
    assert r.returncode == 0, r.stderr
    s = Scene.load(tmp_path / "b")
    assert s.mask[:, 40:216].mean() > 0.9 and not s.mask[:, :30].any()  # depth only inside its field of view


def test_max_width_sets_the_working_resolution(tmp_path):
    syn, paths, small = _lowres_depth_case(tmp_path)
    f = load_rgbd(paths["color"], small, intrinsics=str(paths["intrinsics"]), max_width=128)
    assert f.rgb.shape == (96, 128, 3) and f.depth.shape == (96, 128)
    assert f.intrinsics.fx == pytest.approx(syn.intrinsics.fx / 2)
    with pytest.raises(ValueError, match="max_width"):
        load_rgbd(paths["color"], small, intrinsics=str(paths["intrinsics"]), max_width=0)
