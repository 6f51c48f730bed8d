"""`geo-relight batch`: manifests, the LocalCluster plan, and a run on 4 small frames (one broken) with its resume."""

import json
import os
import shutil

import numpy as np
import pytest

from geo_relight import batch, io, synthetic
from geo_relight.cli import main
from geo_relight.outputs import TEMP_TAG

W, H = 96, 72
EDITS = {
    "above": [{"type": "add_light", "direction": [0, -1, 0.3], "radius_deg": 30, "intensity": 6}],
    "brighter": [{"type": "exposure", "gain": 2.0}],
}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """4 synthetic frames as files, a CSV manifest, two edits files; frame f3's depth is not an image."""
    d = tmp_path_factory.mktemp("dataset")
    rows = ["id,rgb,depth,intrinsics,depth_scale"]
    for i in range(4):
        paths = synthetic.save_scene(synthetic.make_room_scene(seed=i, width=W, height=H), d / f"f{i}")
        rows.append(f"f{i},f{i}/{paths['color'].name},f{i}/{paths['depth'].name},f{i}/intrinsics.json,1000")
    (d / "f3" / "depth.png").write_bytes(b"this is not a PNG")  # the deliberately broken frame
    (d / "manifest.csv").write_text("\n".join(rows) + "\n")
    for name, ops in EDITS.items():
        (d / f"{name}.json").write_text(json.dumps(ops))
    return d


def _args(d, out, *extra):
    return ["batch", str(d / "manifest.csv"), "--edits", str(d / "above.json"), "--edits", str(d / "brighter.json"),
            "--out", str(out), *extra]


def _report(out):
    return json.loads((out / batch.REPORT_NAME).read_text())


# --- the manifest ----------------------------------------------------------------------------------


def test_csv_manifest_resolves_paths_relative_to_it(dataset):
    frames = batch.read_manifest(dataset / "manifest.csv")
    assert [f.id for f in frames] == ["f0", "f1", "f2", "f3"]
    assert frames[1].rgb == str((dataset / "f1" / "color.png").resolve())
    assert frames[1].intrinsics == str((dataset / "f1" / "intrinsics.json").resolve())
    assert frames[1].depth_scale == 1000.0 and frames[1].depth_format == "auto" and frames[1].row == 2


def test_json_manifest_presets_numbers_and_default_ids(dataset):
    m = dataset / "m.json"
    m.write_text(json.dumps({"frames": [
        {"rgb": "f0/color.png", "depth": "f0/depth.png", "intrinsics": "NYU"},
        {"rgb": "f1/color.png", "depth": "f1/depth.png", "intrinsics": [80, 80, 47.5, 35.5], "depth_scale": None,
         "depth_format": "png16"},
    ]}))
    f0, f1 = batch.read_manifest(m)
    assert f0.intrinsics == "nyu" and f1.intrinsics == (80.0, 80.0, 47.5, 35.5)
    assert f1.depth_scale is None and f1.depth_format == "png16"
    assert (f0.id, f1.id) == ("f0_color", "f1_color")  # both files are color.png: ids from the relative paths


@pytest.mark.parametrize(
    "text, match",
    [
        ("rgb,depth\nf0/color.png,f0/depth.png\n", r"missing column 'intrinsics'"),
        ("rgb,depth,intrinsics\nf0/color.png,f0/nope.png,nyu\n", r"manifest.csv row 1: depth file not found: .*nope"),
        ("id,rgb,depth,intrinsics\na,f0/color.png,f0/depth.png,nyu\nb,f1/color.png,f1/depth.png,\n",
         r"row 2 \(id b\): intrinsics is empty"),
        ("rgb,depth,intrinsics,depth_scale\nf0/color.png,f0/depth.png,nyu,-3\n",
         r"row 1: depth_scale must be a positive number, got '-3'"),
        ("rgb,depth,intrinsics,depth_format\nf0/color.png,f0/depth.png,nyu,kinect\n", r"row 1: depth_format must be"),
        ("rgb,depth,intrinsics\nf0/color.png,f0/depth.png,nyu.json\n", r"row 1: intrinsics file not found"),
        ("id,rgb,depth,intrinsics\na,f0/color.png,f0/depth.png,nyu\na,f1/color.png,f1/depth.png,nyu\n",
         r"row 2 \(id a\): id 'a' repeats row 1"),
        ("id,rgb,depth,intrinsics\n../x,f0/color.png,f0/depth.png,nyu\n", r"row 1 \(id \.\./x\): id '\.\./x' is not"),
    ],
)
def test_bad_manifest_is_one_line_naming_row_and_field(dataset, text, match):
    m = dataset / "manifest_bad" / "manifest.csv"
    m.parent.mkdir(exist_ok=True)
    m.write_text(text.replace("f0/", "../f0/").replace("f1/", "../f1/"))
    with pytest.raises(ValueError, match=match):
        batch.read_manifest(m)


def test_extra_columns_are_ignored_with_a_warning(dataset):
    m = dataset / "extra.csv"
    m.write_text("rgb,depth,intrinsics,split\nf0/color.png,f0/depth.png,nyu,train\n")
    with pytest.warns(UserWarning, match="ignoring column.*split"):
        assert len(batch.read_manifest(m)) == 1


def test_edits_files_must_have_distinct_names(dataset, tmp_path):
    (tmp_path / "above.json").write_text(json.dumps(EDITS["brighter"]))
    with pytest.raises(ValueError, match="share the name 'above'"):
        batch.read_edits_files([dataset / "above.json", tmp_path / "above.json"])
    (tmp_path / "bad.json").write_text('[{"type": "exposure", "gain": -1}]')
    with pytest.raises(ValueError, match="gain must be > 0"):
        batch.read_edits_files([tmp_path / "bad.json"])


# --- the local cluster's shape ---------------------------------------------------------------------


@pytest.mark.parametrize("cpus", [1, 2, 8, 32])
@pytest.mark.parametrize("frames", [1, 3, 100])
def test_plan_never_oversubscribes_the_cores(cpus, frames):
    p = batch.plan_local_cluster(frames, cpus=cpus, memory_bytes=1e12)
    assert p.workers * p.threads_per_worker * p.solver_threads <= cpus
    assert p.workers == min(cpus, frames)  # one frame per core while there are frames
    assert p.solver_threads == max(1, cpus // p.workers)  # the cores left go to the solver


def test_plan_follows_the_user_and_the_memory():
    assert batch.plan_local_cluster(10, workers=2, cpus=8, memory_bytes=1e12) == batch.ClusterPlan(2, 1, 4)
    assert batch.plan_local_cluster(10, workers=2, threads_per_worker=2, cpus=8).solver_threads == 2
    # 640x480 frames take about 1.6 GB each: 4 GB hold 2 workers even on 8 cores
    p = batch.plan_local_cluster(10, cpus=8, memory_bytes=4e9, frame_pixels=640 * 480)
    assert (p.workers, p.solver_threads) == (2, 4)
    with pytest.raises(ValueError, match="workers must be an integer >= 1, got 0"):
        batch.plan_local_cluster(3, workers=0)


# --- a run, its report, its resume -----------------------------------------------------------------


@pytest.fixture(scope="module")
def first_run(dataset, tmp_path_factory):
    """The default path: `geo-relight batch ... --workers 2` on its own LocalCluster."""
    out = tmp_path_factory.mktemp("batch") / "out"
    env_before = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "GEO_RELIGHT_THREADS", "OPENBLAS_NUM_THREADS")}
    rc = main(_args(dataset, out, "--workers", "2", "--threads-per-worker", "1", "--quiet"))
    env_after = {k: os.environ.get(k) for k in env_before}
    return out, rc, env_before, env_after


@pytest.fixture(scope="module")
def cluster():
    """An 'existing' scheduler with 2 worker processes, for the re-runs (`--scheduler ADDRESS`)."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c:
        yield c


def test_run_writes_frames_and_report_and_fails_nonzero(first_run, dataset):
    out, rc, env_before, env_after = first_run
    assert rc == 1  # one frame failed
    assert env_after == env_before  # the cluster's thread settings did not leak into this process
    rep = _report(out)
    assert rep["status"] == "done"
    assert rep["counts"] == {"done": 3, "skipped": 0, "failed": 1, "pending": 0, "frames": 4}
    assert [e["id"] for e in rep["succeeded"]] == ["f0", "f1", "f2"]
    (bad,) = rep["failed"]
    assert bad["id"] == "f3" and "depth" in bad["error"] and "f3" in bad["error"] and "\n" not in bad["error"]
    assert rep["scheduler"]["workers"] == 2 and rep["scheduler"]["solver_threads"] >= 1
    assert len({e["worker"] for e in rep["succeeded"] + rep["failed"]}) == 2  # both workers got frames
    for e in rep["succeeded"]:
        t = e["timings_s"]
        assert {"geometry", "refine", "intrinsic", "lighting", "save", "total"} <= set(t)
        assert set(t["relight"]) == set(EDITS) and t["total"] > 0
    assert rep["stages_s"]["intrinsic"]["frames"] == 3
    assert not (out / "f3").exists()  # nothing half-written for the broken frame
    for fid in ("f0", "f1", "f2"):
        meta = json.loads((out / fid / "bundle" / "scene.json").read_text())
        assert meta["timings_s"] == {k: rep["succeeded"][int(fid[1])]["timings_s"][k] for k in meta["timings_s"]}
        for name in EDITS:
            img = io.read_color(out / fid / f"{name}.png")
            assert img.shape == (H, W, 3)
        rgb = np.load(out / fid / "bundle" / "rgb.npy")
        # exposure x2 really doubled the input (8-bit rounding, clipping at 1 aside)
        bright = io.read_color(out / fid / "brighter.png")
        ok = rgb < 0.45
        assert abs(np.median(bright[ok] / np.maximum(rgb[ok], 1e-3)) - 2.0) < 0.15
    assert not [p for p in out.iterdir() if TEMP_TAG in p.name]


def test_rerun_skips_complete_frames(first_run, dataset, cluster, capsys):
    out, *_ = first_run
    before = {fid: (out / fid / "frame.json").stat().st_mtime_ns for fid in ("f0", "f1", "f2")}
    rc = main(_args(dataset, out, "--scheduler", cluster.scheduler_address))
    assert rc == 1  # f3 is still broken, and tried again
    err = capsys.readouterr().err
    assert "3 of 4 frames already complete, skipped" in err and "frame f3 failed" in err
    rep = _report(out)
    assert rep["counts"]["skipped"] == 3 and rep["counts"]["failed"] == 1 and rep["counts"]["done"] == 0
    assert rep["scheduler"]["kind"] == "address"
    assert {fid: (out / fid / "frame.json").stat().st_mtime_ns for fid in before} == before  # untouched
    assert all(e["timings_s"]["intrinsic"] > 0 for e in rep["succeeded"])  # timings from the earlier run


def test_half_written_or_changed_frames_are_redone(first_run, dataset, cluster):
    out, *_ = first_run
    shutil.rmtree(out / "f1")  # as if the run had been killed while building f1:
    (out / f".f1{TEMP_TAG}killed").mkdir()  # its temporary folder is left
    (out / f".f1{TEMP_TAG}killed" / "rgb.npy").write_bytes(b"partial")
    (out / "f2" / "above.png").unlink()  # a relight gone missing: the bundle is reused
    bundle_inode = (out / "f2" / "bundle" / "depth.npy").stat().st_ino
    rc = main(_args(dataset, out, "--scheduler", cluster.scheduler_address, "--quiet"))
    assert rc == 1
    rep = _report(out)
    status = {e["id"]: e["status"] for e in rep["succeeded"] + rep["failed"]}
    assert status == {"f0": "skipped", "f1": "done", "f2": "done", "f3": "failed"}
    f2 = next(e for e in rep["succeeded"] if e["id"] == "f2")
    assert f2["reused_bundle"] and set(f2["timings_s"]["relight"]) == {"above"}
    assert (out / "f2" / "bundle" / "depth.npy").stat().st_ino == bundle_inode  # hard-linked, not recomputed
    assert (out / "f1" / "bundle" / "scene.json").is_file() and (out / "f2" / "above.png").is_file()
    assert rep["removed_leftovers"] == [f".f1{TEMP_TAG}killed"]
    assert not [p for p in out.iterdir() if TEMP_TAG in p.name]


def test_out_must_be_ours_and_manifest_errors_write_nothing(dataset, tmp_path, capsys):
    user = tmp_path / "photos"
    user.mkdir()
    (user / "holiday.jpg").write_bytes(b"precious")
    assert main(_args(dataset, user)) == 2
    assert "not a geo_relight batch output" in capsys.readouterr().err
    assert [p.name for p in user.iterdir()] == ["holiday.jpg"]
    bad = tmp_path / "m.csv"
    bad.write_text("rgb,intrinsics\nx.png,nyu\n")
    out = tmp_path / "new"
    assert main(["batch", str(bad), "--edits", str(dataset / "above.json"), "--out", str(out)]) == 2
    assert "missing column 'depth'" in capsys.readouterr().err
    assert not out.exists()
    assert main(_args(dataset, out, "--scheduler", "tcp://127.0.0.1:8786", "--workers", "2")) == 2
    assert "--workers/--threads-per-worker size the local cluster" in capsys.readouterr().err


def test_plan_keeps_the_users_solver_threads():
    p = batch.plan_local_cluster(10, solver_threads=2, cpus=8, memory_bytes=1e12)
    assert p == batch.ClusterPlan(4, 1, 2)
