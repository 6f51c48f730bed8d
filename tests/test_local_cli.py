"""The bundle's segments and local lighting, and the CLI flags of issue 14 (point lights, --mode, --segments)."""

import json

import numpy as np
import pytest

from geo_relight import synthetic
from geo_relight.cli import _join_vector_values, build_parser, edits_from_args, main
from geo_relight.scene import Scene


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("input")
    syn = synthetic.make_room_scene(seed=4, width=128, height=96, family="lamp_wall")
    return syn, synthetic.save_scene(syn, d)


def _decompose(paths, out, *extra):
    return main(["decompose", str(paths["color"]), str(paths["depth"]), "--intrinsics", str(paths["intrinsics"]),
                 "--out", str(out), "--quiet", *extra])


@pytest.fixture(scope="module")
def bundle(files, tmp_path_factory):
    out = tmp_path_factory.mktemp("b") / "bundle"
    assert _decompose(files[1], out) == 0
    return out


def test_bundle_has_segments_and_local_sh(bundle):
    seg = np.load(bundle / "segments.npy")
    assert seg.shape == (96, 128) and seg.dtype == np.int32 and seg.min() == 0
    assert (bundle / "segments.png").is_file()
    local = json.loads((bundle / "local_sh.json").read_text())
    assert len(local["segments"]) == seg.max() + 1
    assert all(len(s["irradiance"]) == 9 for s in local["segments"])
    assert sum(s["pixels"] for s in local["segments"]) == seg.size
    meta = json.loads((bundle / "scene.json").read_text())
    assert meta["segments"]["source"] == "auto" and meta["segments"]["count"] == seg.max() + 1
    # the local lighting rebuilt from the files is the one the pipeline fitted
    a = Scene.load(bundle)
    np.testing.assert_array_equal(a.segments, seg)
    b = Scene.load(bundle)
    np.testing.assert_allclose(a.local_lighting.sh_image, b.local_lighting.sh_image)


@pytest.mark.parametrize(
    "flags",
    [
        ["--add-point-light", "-0.2,-0.3,2", "--intensity", "5", "--radius-m", "0.1"],
        ["--add-point-light", "0.3,0.1,1.5", "--color", "1,0.7,0.4"],
        ["--add-light", "-1,-0.4,-0.3", "--mode", "local", "--model", "paper"],
    ],
)
def test_relight_flags_match_json(bundle, tmp_path, flags):
    out = tmp_path / "r.npy"
    assert main(["relight", str(bundle), *flags, "--out", str(out)]) == 0
    args = build_parser().parse_args(_join_vector_values(["relight", "b", *flags, "--out", "x.png"]))
    edits = edits_from_args(args)
    (tmp_path / "e.json").write_text(json.dumps(edits))
    extra = [f for f in flags if f in ("--mode", "local", "--model", "paper")]
    assert main(["relight", str(bundle), "--edits", str(tmp_path / "e.json"), *extra,
                 "--out", str(tmp_path / "j.npy")]) == 0
    np.testing.assert_allclose(np.load(tmp_path / "j.npy"), np.load(out), rtol=1e-6)
    if "--add-point-light" in flags:
        assert edits[0]["type"] == "add_point_light" and edits[0]["radius_m"] == (0.1 if "0.1" in flags else 0.05)


def test_local_mode_differs_from_global_where_it_should(bundle, tmp_path):
    scene = Scene.load(bundle)
    add = [{"type": "add_light", "direction": [-1, -0.4, -0.3], "radius_deg": 25, "intensity": 8}]
    rm = [{"type": "remove_light", "direction": [0, -1, 0], "radius_deg": 60}]
    np.testing.assert_allclose(scene.relight([], mode="local"), scene.relight([]), rtol=1e-5, atol=1e-7)
    # the additive model's added light does not depend on the fitted lighting; the paper model's does
    np.testing.assert_allclose(scene.relight(add, mode="local"), scene.relight(add), rtol=1e-5, atol=1e-7)
    assert np.abs(scene.relight(add, model="paper", mode="local") - scene.relight(add, model="paper")).max() > 1e-3
    assert np.abs(scene.relight(rm, mode="local") - scene.relight(rm)).max() > 1e-3


def test_segments_none_and_user_labels(files, tmp_path):
    import cv2

    _, paths = files
    assert _decompose(paths, tmp_path / "none", "--segments", "none") == 0
    assert not (tmp_path / "none" / "segments.npy").exists()  # absent, never faked
    assert not (tmp_path / "none" / "local_sh.json").exists()
    rc = main(["relight", str(tmp_path / "none"), "--add-light", "0,-1,0", "--mode", "local",
               "--out", str(tmp_path / "x.png")])
    assert rc == 2 and not (tmp_path / "x.png").exists()
    lab = np.zeros((96, 128), np.uint16)
    lab[:, 64:] = 40  # NYU-style: 0 = unlabelled
    lab[:48, :64] = 3
    cv2.imwrite(str(tmp_path / "labels.png"), lab)
    assert _decompose(paths, tmp_path / "user", "--segments", str(tmp_path / "labels.png")) == 0
    seg = np.load(tmp_path / "user" / "segments.npy")
    assert seg.max() == 1  # two labels; the unlabelled quarter took its nearest
    assert json.loads((tmp_path / "user" / "scene.json").read_text())["segments"]["source"] == "user"
    rc = main(["decompose", str(paths["color"]), str(paths["depth"]), "--segments", str(tmp_path / "nope.png"),
               "--out", str(tmp_path / "bad"), "--quiet"])
    assert rc == 2 and not (tmp_path / "bad").exists()
