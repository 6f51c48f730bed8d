"""Issue 19: several --edits in one relight process, and the bundle's cache/ of edit-independent arrays."""

import json
import os

import numpy as np
import pytest

from geo_relight import synthetic
from geo_relight.cache import CACHE_DIR, ArrayCache
from geo_relight.cli import main
from geo_relight.scene import Scene

CAP = [{"type": "add_light", "direction": [0, -1, 0.3], "radius_deg": 30, "intensity": 5}]
POINT = [{"type": "add_point_light", "position": [0.2, -0.5, 1.5], "intensity": 2, "radius_m": 0.05}]
GAMMA = [{"type": "gamma", "gamma": 0.7}]


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    d = tmp_path_factory.mktemp("input")
    paths = synthetic.save_scene(synthetic.make_room_scene(seed=5, width=96, height=72), d)
    out = tmp_path_factory.mktemp("b") / "bundle"
    assert main(["decompose", str(paths["color"]), str(paths["depth"]), "--intrinsics", str(paths["intrinsics"]),
                 "--segments", "none", "--out", str(out), "--quiet"]) == 0
    assert not (out / CACHE_DIR).exists()  # decompose writes no cache
    return out


@pytest.fixture
def bundle(source, tmp_path):
    """A fresh copy of the bundle (no cache yet) per test."""
    Scene.load(source, cache=False).save(tmp_path / "bundle")
    return tmp_path / "bundle"


@pytest.fixture
def edits(tmp_path):
    d = tmp_path / "edits"
    d.mkdir()
    for name, ops in (("cap", CAP), ("point", POINT), ("gamma", GAMMA)):
        (d / f"{name}.json").write_text(json.dumps(ops))
    return d


def _files(d):
    return sorted(str(p.relative_to(d)) for p in d.rglob("*") if p.is_file())


def test_several_edits_equal_single_calls(bundle, edits, tmp_path):
    names = ("cap", "point", "gamma")
    for n in names:  # the contract before: one --edits, one process each, no cache to read
        assert main(["relight", str(bundle), "--edits", str(edits / f"{n}.json"),
                     "--out", str(tmp_path / f"single_{n}.npy")]) == 0
    outs = [str(tmp_path / f"multi_{n}.npy") for n in names]
    args = ["relight", str(bundle)]
    for n in names:
        args += ["--edits", str(edits / f"{n}.json")]
    assert main([*args, *sum((["--out", o] for o in outs), [])]) == 0
    for n, o in zip(names, outs, strict=True):
        np.testing.assert_array_equal(np.load(o), np.load(tmp_path / f"single_{n}.npy"))
    # one --out folder: <edits file stem>.png each
    assert main([*args, "--out", str(tmp_path / "folder")]) == 0
    assert _files(tmp_path / "folder") == ["cap.png", "gamma.png", "point.png"]
    # and with the cache off, the same pixels
    fresh = Scene.load(bundle, cache=False).relight(str(edits / "point.json"))
    np.testing.assert_array_equal(fresh, np.load(tmp_path / "multi_point.npy"))


def test_several_edits_errors(bundle, edits, tmp_path, capsys):
    e = ["--edits", str(edits / "cap.json"), "--edits", str(edits / "gamma.json")]
    assert main(["relight", str(bundle), *e, "--out", str(tmp_path / "a.png")]) == 2
    assert "2 --edits files need 2 --out files" in capsys.readouterr().err
    assert main(["relight", str(bundle), *e, "--out", str(tmp_path / "a.png"), "--out", str(tmp_path / "a.png")]) == 2
    assert "given twice" in capsys.readouterr().err
    assert main(["relight", str(bundle), *e[:2], *e[:2], "--out", str(tmp_path / "f")]) == 2
    assert "given twice" in capsys.readouterr().err
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "cap.json").write_text(json.dumps(GAMMA))
    same_stem = [*e[:2], "--edits", str(tmp_path / "other" / "cap.json")]
    assert main(["relight", str(bundle), *same_stem, "--out", str(tmp_path / "f")]) == 2
    assert "named 'cap'" in capsys.readouterr().err
    # an existing output without --overwrite, or a bad edits file: nothing is written at all
    (tmp_path / "f").mkdir()
    (tmp_path / "f" / "gamma.png").write_bytes(b"user's")
    assert main(["relight", str(bundle), *e, "--out", str(tmp_path / "f")]) == 2
    assert "exists" in capsys.readouterr().err and _files(tmp_path / "f") == ["gamma.png"]
    (tmp_path / "bad.json").write_text(json.dumps([{"type": "add_light"}]))
    assert main(["relight", str(bundle), *e, "--edits", str(tmp_path / "bad.json"),
                 "--out", str(tmp_path / "g")]) == 2
    assert "bad.json" in capsys.readouterr().err and not (tmp_path / "g").exists()
    assert (tmp_path / "f" / "gamma.png").read_bytes() == b"user's"


def test_cache_written_in_the_bundle_only_and_reused(bundle, edits, tmp_path):
    before = _files(bundle)
    out_dir = tmp_path / "outs"
    assert main(["relight", str(bundle), "--edits", str(edits / "cap.json"), "--edits", str(edits / "point.json"),
                 "--out", str(out_dir)]) == 0
    new = sorted(set(_files(bundle)) - set(before))
    assert new and all(n.startswith(f"{CACHE_DIR}/") and n.endswith(".npz") for n in new)
    assert f"{CACHE_DIR}/denoised_reflectance.npz" in new and sum("visibility-" in n for n in new) == 2
    assert _files(out_dir) == ["cap.png", "point.png"]  # nothing else next to the outputs
    assert not [p for p in tmp_path.rglob("*") if "geo_relight-tmp" in p.name]
    scene = Scene.load(bundle)
    img = scene.relight(str(edits / "cap.json"))
    # read back: the SH basis, the denoised reflectance, the light's visibility, and the caster's points
    # and triangles (the points are the visibility's samples)
    assert scene._cache.hits == 5
    assert sum(n.startswith(f"{CACHE_DIR}/caster-") for n in new) == 3  # one points, triangles of 2 casters
    np.testing.assert_array_equal(img, Scene.load(bundle, cache=False).relight(str(edits / "cap.json")))


def test_stale_or_damaged_cache_is_recomputed(bundle, edits):
    ref = Scene.load(bundle, cache=False).relight(CAP)
    Scene.load(bundle).relight(CAP)  # writes the cache
    entry = bundle / CACHE_DIR / "denoised_reflectance.npz"
    with np.load(entry) as z:
        key = json.loads(str(z["key"]))
    # an entry for other denoiser settings holds other pixels: it must not be used
    ArrayCache(bundle).store("denoised_reflectance", {**key, "strength": 99.0}, np.zeros_like(ref))
    scene = Scene.load(bundle)
    np.testing.assert_array_equal(scene.relight(CAP), ref)
    with np.load(entry) as z:  # and it was replaced by the right one
        assert json.loads(str(z["key"]))["strength"] == key["strength"]
    # a changed bundle array changes the key (the input digest)
    r = np.load(bundle / "reflectance.npy")
    np.save(bundle / "reflectance.npy", r * 0.5)
    changed = Scene.load(bundle, cache=False).relight(CAP)
    np.testing.assert_array_equal(Scene.load(bundle).relight(CAP), changed)
    np.save(bundle / "reflectance.npy", r)
    # damaged files and a missing cache folder
    for p in (bundle / CACHE_DIR).iterdir():
        p.write_bytes(b"not an npz")
    np.testing.assert_array_equal(Scene.load(bundle).relight(CAP), ref)
    for p in (bundle / CACHE_DIR).iterdir():
        p.unlink()
    (bundle / CACHE_DIR).rmdir()
    np.testing.assert_array_equal(Scene.load(bundle).relight(CAP), ref)


def test_read_only_bundle_and_cache_off(bundle, tmp_path):
    ref = Scene.load(bundle, cache=False).relight(GAMMA)
    assert not (bundle / CACHE_DIR).exists()  # cache=False writes nothing
    if os.geteuid() != 0:  # root writes anyway
        os.chmod(bundle, 0o555)
        try:
            np.testing.assert_array_equal(Scene.load(bundle).relight(GAMMA), ref)
            assert not (bundle / CACHE_DIR).exists()
        finally:
            os.chmod(bundle, 0o755)


def test_array_cache_checks(tmp_path):
    with pytest.raises(ValueError, match="not a geo_relight scene bundle"):
        ArrayCache(tmp_path)
    (tmp_path / "scene.json").write_text("{}")
    c = ArrayCache(tmp_path)
    with pytest.raises(ValueError, match="cache entry name"):
        c.path("../escape")
    assert c.load("x", {"a": 1}) is None
    assert c.store("x", {"a": 1}, np.arange(3.0))
    np.testing.assert_array_equal(c.load("x", {"a": 1}), np.arange(3.0))
    assert c.load("x", {"a": 2}) is None
    assert _files(tmp_path) == ["cache/x.npz", "scene.json"]


def test_cache_keeps_the_most_recently_used_entries(tmp_path):
    (tmp_path / "scene.json").write_text("{}")
    (tmp_path / CACHE_DIR).mkdir()
    (tmp_path / CACHE_DIR / "notes.txt").write_text("not ours")  # only entries are ever removed
    c = ArrayCache(tmp_path, max_entries=2)
    for i in range(3):
        assert c.store(f"e{i}", {"i": i}, np.full(2, i))
        os.utime(c.path(f"e{i}"), (1000 + i, 1000 + i))
    assert c.load("e0", {"i": 0}) is None  # the oldest went
    assert c.load("e1", {"i": 1}) is not None  # used now: newest
    assert c.store("e3", {"i": 3}, np.zeros(2))
    assert _files(tmp_path / CACHE_DIR) == ["e1.npz", "e3.npz", "notes.txt"]
    with pytest.raises(ValueError, match="max_entries"):
        ArrayCache(tmp_path, max_entries=0)


def test_cached_caster_arrays_are_the_computed_ones(bundle, edits):
    from geo_relight.visibility import ShadowCache, caster_arrays

    assert main(["relight", str(bundle), "--edits", str(edits / "cap.json"), "--out",
                 str(bundle.parent / "cap_caster.png")]) == 0
    scene = Scene.load(bundle, cache=False)
    r = scene.relighter
    args = (r._depth, r._depth_valid, scene.intrinsics, r._normals_t.T)
    stored = ShadowCache(*args, store=ArrayCache(bundle))
    for drop_shell in (True, False):
        pts, tris = stored._caster_arrays(drop_shell)
        ref_pts, ref_tris = caster_arrays(r._depth, r._depth_valid, scene.intrinsics, drop_shell=drop_shell)
        np.testing.assert_array_equal(pts, ref_pts)
        np.testing.assert_array_equal(tris, ref_tris)
    assert stored.store.hits >= 2  # the distant caster's points and triangles came from the bundle
    np.testing.assert_array_equal(stored.points, ShadowCache(*args).points)


def test_cli_defers_open3d_plotly_import():
    import subprocess
    import sys

    code = ("import sys\n"
            "from geo_relight.cli import defer_open3d_plotly\n"
            "assert defer_open3d_plotly()\n"
            "import open3d as o3d\n"
            "assert 'dash' not in sys.modules and 'plotly' not in sys.modules\n"
            "fig = o3d.visualization.get_plotly_fig([o3d.geometry.TriangleMesh.create_box()])\n"
            "assert type(fig).__name__ == 'Figure' and 'dash' in sys.modules\n"
            "assert not defer_open3d_plotly()\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr


@pytest.mark.parametrize("array", ["normals", "depth"])
def test_normal_basis_and_caster_entries_follow_their_inputs(bundle, array):
    # the SH basis is keyed by the normals and the mask, the caster's mesh by the depth: an edited bundle
    # array must not be served the old entry
    for light in (CAP, POINT):
        Scene.load(bundle).relight(light)  # fills the cache
    a = np.load(bundle / f"{array}.npy")
    changed = a.copy()
    changed[: a.shape[0] // 2] = changed[: a.shape[0] // 2][:, ::-1]  # mirror the top half
    np.save(bundle / f"{array}.npy", changed)
    for light in (CAP, POINT):
        np.testing.assert_array_equal(Scene.load(bundle).relight(light),
                                      Scene.load(bundle, cache=False).relight(light))
        np.testing.assert_array_equal(Scene.load(bundle).relight(light),  # read back, still the new ones
                                      Scene.load(bundle, cache=False).relight(light))
