"""No user data is ever lost: output folders and files, overwrites, permissions, interrupts, concurrency."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from geo_relight import outputs, synthetic
from geo_relight.cli import main
from geo_relight.scene import Scene

REPO = Path(__file__).resolve().parents[1]


def cli(*args, timeout=300, **kw):
    """``python -m geo_relight ARGS`` in a subprocess (this checkout's package), umask 022."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "geo_relight", *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=timeout, preexec_fn=lambda: os.umask(0o022), **kw)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("in")
    return synthetic.save_scene(synthetic.make_room_scene(seed=5, width=96, height=72), d)


def decompose_args(paths, out):
    return ["decompose", paths["color"], paths["depth"], "--intrinsics", paths["intrinsics"], "--out", out,
            "--quiet", "--no-refine"]


@pytest.fixture(scope="module")
def bundle(inputs, tmp_path_factory):
    out = tmp_path_factory.mktemp("b") / "bundle"
    assert main([str(a) for a in decompose_args(inputs, out)]) == 0
    return out


def tree(d: Path) -> dict:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def test_decompose_refuses_a_folder_that_is_not_a_bundle(inputs, tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "precious.txt").write_text("do not lose me")
    before = tree(out)
    assert main([str(a) for a in decompose_args(inputs, out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a geo_relight scene bundle" in err[0] and str(out) in err[0]
    assert tree(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]  # no temporary folder left either


def test_decompose_refuses_an_existing_file(inputs, tmp_path, capsys):
    out = tmp_path / "notes.txt"
    out.write_text("mine")
    assert main([str(a) for a in decompose_args(inputs, out)]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert out.read_text() == "mine"


def test_decompose_replaces_an_earlier_bundle_and_fills_an_empty_folder(inputs, bundle, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main([str(a) for a in decompose_args(inputs, empty)]) == 0
    assert (empty / "scene.json").is_file()
    first = (empty / "scene.json").stat().st_mtime_ns
    time.sleep(0.01)
    assert main([str(a) for a in decompose_args(inputs, empty)]) == 0  # a bundle now: replaced
    assert (empty / "scene.json").stat().st_mtime_ns > first
    assert not [p for p in tmp_path.iterdir() if outputs.TEMP_TAG in p.name]


def test_scene_save_refuses_user_folders(bundle, tmp_path):
    scene = Scene.load(bundle)
    d = tmp_path / "user"
    d.mkdir()
    (d / "a.txt").write_text("x")
    with pytest.raises(outputs.OutputExistsError, match="refusing"):
        scene.save(d)
    assert (d / "a.txt").read_text() == "x" and len(list(d.iterdir())) == 1


def test_relight_needs_overwrite_for_an_existing_file(bundle, tmp_path, capsys):
    out = tmp_path / "lit.png"
    out.write_bytes(b"user bytes")
    args = ["relight", str(bundle), "--gamma", "0.7", "--out", str(out)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "exists" in err and "--overwrite" in err
    assert out.read_bytes() == b"user bytes"
    assert main([*args, "--overwrite"]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lit.png"]
    for cmd in (["envmap", str(bundle)], ["enhance", str(bundle / "color.png"), "--method", "gamma"]):
        assert main([*cmd, "--out", str(out)]) == 2
        assert "--overwrite" in capsys.readouterr().err


def test_envmap_faces_are_checked_and_written_whole(bundle, tmp_path, capsys):
    out = tmp_path / "env.png"
    (tmp_path / "env_py.png").write_bytes(b"user")
    assert main(["envmap", str(bundle), "--layout", "faces", "--out", str(out)]) == 2
    assert "env_py.png exists" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["env_py.png"]  # no other face was written
    (tmp_path / "env_py.png").unlink()
    assert main(["envmap", str(bundle), "--layout", "faces", "--out", str(out)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f"env_{n}.png" for n in
                                                               ("px", "nx", "py", "ny", "pz", "nz"))


def test_messages_name_the_users_path_not_a_temporary_one(bundle, tmp_path, capsys):
    out = tmp_path / "out" / "home"
    assert main(["relight", str(bundle), "--gamma", "0.7", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert str(out) in err and outputs.TEMP_TAG not in err and "extension" in err
    assert not (tmp_path / "out").exists()

    def failing(tmp):  # a writer that fails, naming the path it was given
        raise ValueError(f"could not write {tmp}")

    with pytest.raises(ValueError) as info:
        outputs.atomic_file(tmp_path / "x.png", failing)
    assert str(tmp_path / "x.png") in str(info.value) and outputs.TEMP_TAG not in str(info.value)
    with pytest.raises(ValueError) as info:
        outputs.atomic_dir(tmp_path / "d", failing, is_ours=lambda p: False)
    assert str(tmp_path / "d") in str(info.value) and outputs.TEMP_TAG not in str(info.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_outputs_get_the_users_umask(inputs, tmp_path):
    out = tmp_path / "b"
    r = cli(*decompose_args(inputs, out))
    assert r.returncode == 0, r.stderr
    assert out.stat().st_mode & 0o777 == 0o755
    assert (out / "scene.json").stat().st_mode & 0o777 == 0o644
    r = cli("relight", out, "--gamma", "0.7", "--out", tmp_path / "g.png")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "g.png").stat().st_mode & 0o777 == 0o644


@pytest.mark.parametrize("flags", [["--add-light", "-1,0,0"], ["--add-light", "-1,-0.5,-1e-1", "--color", "1,0.8,0.6"],
                                   ["--remove-light", "-1,0,0", "--radius", "40"]])
def test_vector_flags_take_negative_components(bundle, tmp_path, flags):
    from geo_relight.cli import _join_vector_values, build_parser, edits_from_args

    out = tmp_path / "o.npy"
    assert main(["relight", str(bundle), *flags, "--out", str(out)]) == 0
    edits = edits_from_args(build_parser().parse_args(_join_vector_values(["relight", "b", *flags, "--out", "x"])))
    assert edits[0]["direction"][0] == -1.0


def test_negative_colour_is_refused_by_the_library_not_the_parser(bundle, tmp_path, capsys):
    rc = main(["relight", str(bundle), "--add-light", "0,-1,0", "--color", "-1,0,0", "--out", str(tmp_path / "o.png")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "color" in err[0]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_interrupt_leaves_no_partial_bundle(tmp_path, sig):
    paths = synthetic.save_scene(synthetic.make_room_scene(seed=2, width=320, height=240), tmp_path / "in")
    out = tmp_path / "work" / "bundle"
    out.parent.mkdir()
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    args = decompose_args(paths, out)[:-2]  # with refinement and progress lines: seconds of work to interrupt
    p = subprocess.Popen([sys.executable, "-m", "geo_relight", *map(str, args)], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and "refine ..." not in (line := p.stderr.readline()):
        assert line or p.poll() is None, "decompose ended before it could be interrupted"
    time.sleep(0.5)
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert "interrupted" in err
    assert list(out.parent.iterdir()) == []  # no bundle, no temporary folder


def test_concurrent_decomposes_end_with_one_complete_bundle(tmp_path):
    a = synthetic.save_scene(synthetic.make_room_scene(seed=3, width=96, height=72), tmp_path / "a")
    b = synthetic.save_scene(synthetic.make_room_scene(seed=4, width=96, height=72), tmp_path / "b")
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    procs = [subprocess.Popen([sys.executable, "-m", "geo_relight", *map(str, decompose_args(p, out))], env=env,
                              stderr=subprocess.PIPE, text=True) for p in (a, b, a, b)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    meta = json.loads((out / "scene.json").read_text())
    src = a if meta["inputs"]["color"] == str(a["color"]) else b
    assert meta["inputs"]["color"] == str(src["color"])
    rgb = np.load(out / "rgb.npy")
    from geo_relight import io

    np.testing.assert_array_equal(rgb, io.read_color(src["color"]))  # every file is from that one run
    assert set(meta["arrays"]) <= {p.stem for p in out.glob("*.npy")}
    assert [p.name for p in tmp_path.iterdir() if outputs.TEMP_TAG in p.name] == []


def test_interrupt_while_writing_a_folder_removes_the_temporary_one(tmp_path):
    old = tmp_path / "bundle"
    old.mkdir()
    (old / "scene.json").write_text("{}")

    def build(tmp):
        (tmp / "scene.json").write_text("{new}")
        raise KeyboardInterrupt  # what SIGINT / SIGTERM raise under install_signal_handlers

    with pytest.raises(KeyboardInterrupt):
        outputs.atomic_dir(old, build, is_ours=lambda p: (p / "scene.json").is_file())
    assert (old / "scene.json").read_text() == "{}"  # the old bundle, untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bundle"]


def test_signals_are_deferred_during_the_swap(tmp_path):
    done = []
    with pytest.raises(KeyboardInterrupt):
        with outputs.critical():
            outputs._handler(signal.SIGTERM, None)  # arrives mid-swap: recorded, not raised
            done.append("swap finished")
    assert done == ["swap finished"]
    with pytest.raises(KeyboardInterrupt):
        outputs._handler(signal.SIGTERM, None)  # outside: raised at once
