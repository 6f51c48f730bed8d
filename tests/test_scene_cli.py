"""End to end: files -> `geo-relight decompose` -> bundle -> envmap / relight / enhance."""

import json
import subprocess
import sys

import numpy as np
import pytest

from geo_relight import io, synthetic
from geo_relight.cli import main
from geo_relight.scene import ARRAY_NAMES, PipelineConfig, Scene, run_pipeline


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("input")
    syn = synthetic.make_room_scene(seed=5, width=160, height=120)
    return syn, synthetic.save_scene(syn, d)


@pytest.fixture(scope="module")
def bundle(files, tmp_path_factory):
    _, paths = files
    out = tmp_path_factory.mktemp("b") / "bundle"
    rc = main(["decompose", str(paths["color"]), str(paths["depth"]), "--intrinsics", str(paths["intrinsics"]),
               "--out", str(out), "--quiet"])
    assert rc == 0
    return out


def test_bundle_contract(bundle):
    names = {p.name for p in bundle.iterdir()}
    for a in ARRAY_NAMES:
        assert f"{a}.npy" in names
    for f in ("scene.json", "sh.json", "cloud.ply", "envmap.png", "color.png", "normals.png", "normals_raw.png",
              "structure.png", "reflectance.png", "shading.png", "shadow.png", "detail.png"):
        assert f in names, f
    meta = json.loads((bundle / "scene.json").read_text())
    assert set(meta["timings_s"]) == {"geometry", "refine", "intrinsic", "lighting"}
    assert meta["params"]["refine"]["lambda_d1"] == 0.004
    assert 0 <= meta["reconstruction_error"] < 0.2
    assert meta["intrinsics"]["width"] == 160
    rl = meta["room_light"]  # the lighting fitted for the intrinsic guide
    assert len(rl["light_position"]) == 3 and len(rl["irradiance"]) == 9 and rl["light_intensity"] >= 0
    sh = json.loads((bundle / "sh.json").read_text())
    assert len(sh["irradiance"]) == 9 and len(sh["radiance"]) == 9
    refl = np.load(bundle / "reflectance.npy")
    assert refl.shape == (120, 160, 3) and refl.dtype == np.float32
    assert np.load(bundle / "mask.npy").dtype == bool
    # refinement changed the depth, but only where it is valid
    raw, ref, mask = (np.load(bundle / f"{n}.npy") for n in ("depth_raw", "depth", "mask"))
    assert not np.array_equal(raw, ref)
    assert np.all(ref[~mask] == 0)


def test_load_save_round_trip_is_exact(bundle, tmp_path):
    a = Scene.load(bundle)
    a.save(tmp_path / "copy")
    b = Scene.load(tmp_path / "copy")
    for name in ARRAY_NAMES:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name
    np.testing.assert_array_equal(a.irradiance, b.irradiance)
    assert a.intrinsics == b.intrinsics


def test_no_refine_ablation(files, tmp_path):
    _, paths = files
    rc = main(["decompose", str(paths["color"]), str(paths["depth"]), "--intrinsics", str(paths["intrinsics"]),
               "--no-refine", "--out", str(tmp_path / "b"), "--quiet"])
    assert rc == 0
    assert not (tmp_path / "b" / "structure.npy").exists()  # absent, never faked
    np.testing.assert_array_equal(np.load(tmp_path / "b" / "depth.npy"), np.load(tmp_path / "b" / "depth_raw.npy"))


@pytest.mark.parametrize(
    "flags",
    [
        ["--add-light", "0,-1,0.2", "--radius", "25", "--intensity", "5"],
        ["--add-light", "1,0,0", "--color", "1,0.5,0.2"],
        ["--remove-light", "0,-1,0", "--radius", "60"],
        ["--gamma", "0.7"],
        ["--exposure", "2"],
    ],
)
def test_relight_flags_match_json(bundle, tmp_path, flags):
    from geo_relight.cli import build_parser, edits_from_args

    out = tmp_path / "r.npy"
    assert main(["relight", str(bundle), *flags, "--out", str(out)]) == 0
    img = np.load(out)
    assert img.shape == (120, 160, 3) and img.dtype == np.float32
    edits = edits_from_args(build_parser().parse_args(["relight", "b", *flags, "--out", "x.png"]))
    (tmp_path / "e.json").write_text(json.dumps(edits))
    assert main(["relight", str(bundle), "--edits", str(tmp_path / "e.json"), "--out", str(tmp_path / "j.npy")]) == 0
    np.testing.assert_allclose(np.load(tmp_path / "j.npy"), img, rtol=1e-6)


def test_relight_outputs_and_exposure(bundle, tmp_path):
    scene = Scene.load(bundle)
    base = scene.relight([])
    np.testing.assert_allclose(scene.relight([{"type": "exposure", "gain": 2.0}]), 2 * base, rtol=1e-5, atol=1e-7)
    brighter = scene.relight([{"type": "add_light", "direction": [0, -1, 0], "radius_deg": 30, "intensity": 5}])
    assert brighter[scene.mask].mean() > base[scene.mask].mean()
    for ext in ("png", "exr", "npy"):
        assert main(["relight", str(bundle), "--gamma", "0.7", "--out", str(tmp_path / f"o.{ext}")]) == 0
    np.testing.assert_allclose(io.read_exr(tmp_path / "o.exr"), np.load(tmp_path / "o.npy"))
    png = io.read_color(tmp_path / "o.png")
    np.testing.assert_allclose(png, np.clip(np.load(tmp_path / "o.npy"), 0, 1), atol=0.01)


def test_relight_no_denoise_flag(bundle, tmp_path):
    scene = Scene.load(bundle)
    light = ["--add-light", "0,-1,0", "--radius", "30", "--intensity", "5"]
    assert main(["relight", str(bundle), *light, "--out", str(tmp_path / "d.npy")]) == 0
    assert main(["relight", str(bundle), *light, "--no-denoise", "--out", str(tmp_path / "n.npy")]) == 0
    op = [{"type": "add_light", "direction": [0, -1, 0], "radius_deg": 30, "intensity": 5}]
    np.testing.assert_allclose(np.load(tmp_path / "d.npy"), scene.relight(op), rtol=1e-6)
    np.testing.assert_allclose(np.load(tmp_path / "n.npy"), scene.relight(op, denoise=False), rtol=1e-6)
    base = scene.reflectance * (scene.shading * scene.shadow)[..., None]
    np.testing.assert_allclose(scene.relight([], denoise=False), base, rtol=1e-6)
    assert not np.allclose(scene.relight([]), base, rtol=1e-3)  # the default render is the denoised photo


def test_envmap_export_and_reimport(bundle, tmp_path):
    out = tmp_path / "env.png"
    assert main(["envmap", str(bundle), "--out", str(out)]) == 0
    assert out.is_file()
    assert main(["envmap", str(bundle), "--layout", "equirect", "--out", str(tmp_path / "env.exr")]) == 0
    scene = Scene.load(bundle)
    a = scene.relight([])
    b = scene.relight([{"type": "envmap", "path": str(out)}])
    assert np.abs(b - a)[scene.mask].mean() < 0.02 * a[scene.mask].mean() + 1e-6


def test_enhance(files, tmp_path):
    _, paths = files
    for method in ("lime", "gamma"):
        out = tmp_path / f"{method}.npy"
        assert main(["enhance", str(paths["color"]), "--method", method, "--out", str(out)]) == 0
        assert np.load(out).mean() > io.read_color(paths["color"]).mean()


def test_errors_are_one_line_and_leave_nothing(bundle, files, tmp_path, capsys):
    _, paths = files
    out = tmp_path / "never"
    rc = main(["decompose", str(paths["color"]), str(tmp_path / "missing.png"), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "not found" in err[0]
    assert not out.exists()
    (tmp_path / "bad.json").write_text(json.dumps([{"type": "add_light", "direction": [0, 0, 0], "radius_deg": 10,
                                                    "intensity": 1}]))
    rc = main(["relight", str(bundle), "--edits", str(tmp_path / "bad.json"), "--out", str(tmp_path / "x.png")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "0" in err[0]
    assert not (tmp_path / "x.png").exists()
    assert main(["relight", str(bundle), "--remove-light", "0,1,0", "--out", str(tmp_path / "y.png")]) == 2
    assert "--radius" in capsys.readouterr().err
    assert main(["envmap", str(tmp_path), "--out", str(tmp_path / "e.png")]) == 2
    assert "not a geo_relight scene bundle" in capsys.readouterr().err


def test_python_api_and_module_entry(files, tmp_path):
    syn, _ = files
    scene = run_pipeline(syn.rgb, syn.depth, syn.mask, syn.intrinsics, config=PipelineConfig(refine=None))
    assert scene.structure is None and scene.reflectance.shape == syn.rgb.shape
    cloud = scene.cloud()
    assert len(cloud.points) == int(syn.mask.sum()) and cloud.has_normals()
    r = subprocess.run([sys.executable, "-m", "geo_relight", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and "geo_relight" in r.stdout
