"""Property-based tests (hypothesis): random sizes, hole patterns, depth scales and edit lists.

The pipeline either succeeds with finite outputs of the right shapes, or fails
with a clean ``ValueError`` (the CLI: exit status 2 and one line). Never a
traceback, never a partial output. Derandomised, so CI runs the same examples
every time; the whole file stays well under two minutes on 2 cores.
"""

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from geo_relight import envmap, io, synthetic
from geo_relight.camera import Intrinsics
from geo_relight.cli import main
from geo_relight.scene import PipelineConfig, run_pipeline

SETTINGS = dict(derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32), st.integers(-5, 5), st.booleans(),
                    st.text(max_size=3), st.none())
vec = st.one_of(st.lists(numbers, min_size=0, max_size=4),
                st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(-2, 2)).map(list))
FIELDS = ["direction", "radius_deg", "intensity", "color", "gain", "gamma", "path", "intensty", "position", "radius_m"]
edit = st.fixed_dictionaries(
    {"type": st.sampled_from(["add_light", "remove_light", "exposure", "gamma", "envmap", "add_point_light", "bogus"])},
    optional={f: st.one_of(numbers, vec) for f in FIELDS},
)
good_edit = st.one_of(
    st.builds(lambda d, r, k: {"type": "add_light", "direction": d, "radius_deg": r, "intensity": k},
              st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).map(list), st.floats(1, 90),
              st.floats(0, 20)),
    st.builds(lambda d, r: {"type": "remove_light", "direction": d, "radius_deg": r},
              st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).map(list), st.floats(1, 90)),
    st.builds(lambda g: {"type": "exposure", "gain": g}, st.floats(0.01, 10)),
    st.builds(lambda g: {"type": "gamma", "gamma": g}, st.floats(0.1, 3)),
)


@settings(max_examples=300, **SETTINGS)
@given(st.lists(edit, max_size=4))
def test_any_edits_list_parses_or_fails_with_a_value_error(edits):
    try:
        ops = envmap.parse_edits(edits)
    except ValueError as exc:
        assert str(exc).startswith("edit "), str(exc)  # names the edit's index
    else:
        assert len(ops) == len(edits)


@st.composite
def frames(draw):
    """A tiny synthetic room with random size, holes and depth encoding, as arrays."""
    w = draw(st.integers(12, 64))
    h = draw(st.integers(10, 48))
    seed = draw(st.integers(0, 3))
    syn = synthetic.make_room_scene(seed=seed, width=w, height=h)
    depth = syn.depth.astype(np.float64).copy()
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    for _ in range(draw(st.integers(0, 4))):  # rectangular holes
        y, x = rng.integers(0, h), rng.integers(0, w)
        depth[y : y + rng.integers(1, h), x : x + rng.integers(1, w)] = 0
    depth[rng.random((h, w)) < draw(st.floats(0, 0.6))] = 0  # dropouts
    fill = draw(st.sampled_from([0.0, np.nan, np.inf, 1e11]))  # how "no depth" is written
    depth[depth == 0] = fill
    scale = draw(st.sampled_from([None, 1000.0, 5000.0, 256.0]))
    return syn, depth.astype(np.float32), scale


@settings(max_examples=25, **SETTINGS)
@given(frames(), st.booleans(), st.lists(good_edit, max_size=3))
def test_pipeline_succeeds_with_finite_outputs_or_fails_cleanly(tmp_path_factory, frame, refine, edits):
    syn, depth, scale = frame
    d = tmp_path_factory.mktemp("f")
    if scale is None:  # float metres, holes as written
        np.save(d / "depth.npy", depth)
        dpath = d / "depth.npy"
    else:  # 16-bit units: what fits is stored, the rest is missing
        z = np.nan_to_num(depth, nan=0, posinf=0) * scale
        io.write_png16(d / "depth.png", np.where(z < 65535, z, 0) / scale, depth_scale=scale)
        dpath = d / "depth.png"
    io.write_png8(d / "color.png", syn.rgb)
    syn.intrinsics.save(d / "intr.json")
    out = d / "bundle"
    args = ["decompose", str(d / "color.png"), str(dpath), "--intrinsics", str(d / "intr.json"), "--out", str(out),
            "--quiet"] + ([] if refine else ["--no-refine"]) + ([] if scale is None else ["--depth-scale", str(scale)])
    rc = main(args)
    assert rc in (0, 2)
    if rc == 2:
        assert not out.exists()  # a failure leaves nothing
        assert [p.name for p in d.iterdir()] and not [p for p in d.iterdir() if "geo_relight-tmp" in p.name]
        return
    from geo_relight.scene import Scene

    s = Scene.load(out)
    h, w = syn.rgb.shape[:2]
    for name in ("reflectance", "shading", "shadow", "detail", "normals"):
        arr = getattr(s, name)
        assert arr.shape[:2] == (h, w) and np.all(np.isfinite(arr)), name
    (d / "e.json").write_text(json.dumps(edits))
    rc = main(["relight", str(out), "--edits", str(d / "e.json"), "--out", str(d / "lit.npy")])
    assert rc in (0, 2)
    if rc == 0:
        lit = np.load(d / "lit.npy")
        assert lit.shape == (h, w, 3) and np.all(np.isfinite(lit)) and lit.min() >= 0
    else:
        assert not (d / "lit.npy").exists()


@settings(max_examples=20, **SETTINGS)
@given(st.integers(8, 40), st.integers(8, 40), st.floats(0.3, 12.0), st.floats(0, 0.995))
def test_api_on_random_planes_either_works_or_raises_value_error(w, h, z0, dropout):
    rng = np.random.default_rng(w * 100 + h)
    intr = Intrinsics(0.8 * w, 0.8 * w, (w - 1) / 2, (h - 1) / 2, w, h)
    depth = np.full((h, w), z0, np.float32) + rng.normal(0, 0.002 * z0, (h, w)).astype(np.float32)
    mask = rng.random((h, w)) >= dropout
    rgb = rng.uniform(0, 0.2, (h, w, 3)).astype(np.float32)
    try:
        s = run_pipeline(rgb, depth, mask, intr, config=PipelineConfig(refine=None))
    except ValueError as exc:  # a clean error, with a message, is allowed: e.g. too little valid depth
        assert str(exc) and "\n" not in str(exc)
        return
    assert np.all(np.isfinite(s.reflectance)) and np.all(np.isfinite(s.shading))
    lit = s.relight([{"type": "add_light", "direction": [0, -1, -1], "radius_deg": 20, "intensity": 3}])
    assert lit.shape == (h, w, 3) and np.all(np.isfinite(lit))


@pytest.mark.parametrize("argv", [["relight"], ["decompose", "a.png"], ["relight", "x", "--gamma", "abc", "--out",
                                                                         "o.png"], ["bogus"]])
def test_bad_command_lines_are_usage_errors_not_tracebacks(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert "Traceback" not in capsys.readouterr().err
