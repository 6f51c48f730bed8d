"""viewers/: the edit state and its callbacks (no rendering), the panes' content, off-screen renders, the CLI.

Everything renders off-screen (``PYVISTA_OFF_SCREEN=true`` in conftest; EGL, no
display). Callbacks are called directly, as pyvista's own widget tests do.
"""

import json
import math

import numpy as np
import pytest

from geo_relight import envmap, synthetic
from geo_relight.cli import main
from geo_relight.scene import Scene, run_pipeline
from viewers.frames import Frames, auto_stride, encode_srgb8, environment_cross
from viewers.state import COLOR_PRESETS, EditState, ViewerConfig, point_light_edit

LIGHT = {"type": "add_light", "direction": [0.0, -1.0, 0.3], "radius_deg": 30.0, "intensity": 6.0}
WINDOW = (1200, 600)


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    syn = synthetic.make_room_scene(3, 96, 72)
    scene = run_pipeline(syn.rgb, syn.depth, syn.mask, syn.intrinsics)
    return scene.save(tmp_path_factory.mktemp("viewer") / "bundle")


@pytest.fixture(scope="module")
def scene(bundle):
    return Scene.load(bundle)


@pytest.fixture
def viewer(scene, tmp_path):
    from viewers.relight_view import RelightViewer

    v = RelightViewer(scene, edits=[LIGHT], window_size=WINDOW, off_screen=True,
                      save_edits=tmp_path / "edits.json", save_image=tmp_path / "relit.npy")
    yield v
    v.close()


def _supported(edit) -> bool:
    try:
        envmap.parse_edits([edit])
    except ValueError:
        return False
    return True


# ---- state: plain Python, no rendering -------------------------------------------------------------


def test_point_light_edit_is_the_contract():
    e = point_light_edit([0.1, 0.2, 2.0], [0.0, 0.0, -2.0], offset_m=0.3, intensity=5, color=(1, 0.8, 0.6),
                         radius_m=0.05)
    assert e == {"type": "add_point_light", "position": [0.1, 0.2, 1.7], "intensity": 5.0,
                 "color": [1.0, 0.8, 0.6], "radius_m": 0.05}
    assert list(e) == ["type", "position", "intensity", "color", "radius_m"]
    n = np.array([0.0, -1.0, -1.0]) / math.sqrt(2)  # a non-unit normal is normalised
    e = point_light_edit([0, 0, 1], [0, -3, -3], offset_m=0.5, intensity=1)
    np.testing.assert_allclose(e["position"], np.array([0, 0, 1]) + 0.5 * n, atol=1e-4)
    with pytest.raises(ValueError, match="normal"):
        point_light_edit([0, 0, 1], [0, 0, 0], offset_m=0.3, intensity=1)
    with pytest.raises(ValueError, match="offset_m"):
        point_light_edit([0, 0, 1], [0, 0, -1], offset_m=0, intensity=1)


def test_state_round_trips_an_edits_list():
    edits = [LIGHT, {"type": "remove_light", "direction": [1, 0, 0], "radius_deg": 40},
             {"type": "exposure", "gain": 1.5}, {"type": "gamma", "gamma": 0.7}]
    st = EditState(edits)
    assert st.edits == edits and (st.exposure, st.gamma) == (1.5, 0.7)
    assert json.loads(st.to_json()) == edits
    assert st.selected == 1  # the last light
    assert EditState([]).edits == [] and EditState([]).selected is None
    with pytest.raises(ValueError, match="edit 0"):
        EditState([{"direction": [0, 0, 1]}])


def test_state_callbacks_change_the_edits_list():
    st = EditState([], ViewerConfig(intensity=4.0, radius_deg=20.0))
    assert st.set_intensity(9.0) is False and st.edits == []  # no light yet: the next light's value
    assert st.add_light() and st.edits == [{"type": "add_light", "direction": [0.0, -0.9578, 0.2873],
                                            "radius_deg": 20.0, "intensity": 9.0, "color": [1.0, 1.0, 1.0]}]
    assert st.set_direction([1, 0, 0]) and st.edits[0]["direction"] == [1.0, 0.0, 0.0]
    assert st.set_radius(12.345) and st.edits[0]["radius_deg"] == 12.35
    assert st.set_color("warm") and st.edits[0]["color"] == list(COLOR_PRESETS["warm"])
    assert st.set_exposure(2.0) and st.edits[-1] == {"type": "exposure", "gain": 2.0}
    assert st.set_gamma(0.8) and st.edits[-1] == {"type": "gamma", "gamma": 0.8}
    assert st.set_exposure(1.0) and [e["type"] for e in st.edits] == ["add_light", "gamma"]
    assert st.add_remove_light() and st.edits[1] == {"type": "remove_light", "direction": [1.0, 0.0, 0.0],
                                                     "radius_deg": 12.35}
    with pytest.raises(ValueError, match="color preset"):
        st.set_color("ultraviolet")
    with pytest.raises(ValueError, match="radius_deg"):
        st.set_radius(-1)


def test_undo_merges_a_drag_and_restores_each_step():
    st = EditState([LIGHT])
    for k in (7.0, 8.0, 9.5):  # one slider drag
        st.set_intensity(k)
    st.set_radius(10)
    assert st.edits[0]["intensity"] == 9.5 and st.edits[0]["radius_deg"] == 10
    assert st.undo() and st.edits[0]["radius_deg"] == 30.0 and st.edits[0]["intensity"] == 9.5
    assert st.undo() and st.edits == [LIGHT]
    assert not st.undo()
    st.place_point_light([0, 0, 2], [0, 0, -1])
    assert st.delete_selected() and st.edits == [LIGHT] and st.selected == 0
    assert st.undo() and st.edits[-1]["type"] == "add_point_light" and st.selected == 1
    assert st.select_next() and st.selected == 0 and st.intensity == 6.0


# ---- frames: what the panes show (no VTK) -------------------------------------------------------------


def test_frame_is_the_cli_image_and_colours_the_points(scene):
    f = Frames(scene, stride=1)
    fr = f.render([LIGHT])
    np.testing.assert_array_equal(fr.image, scene.relight([LIGHT]))  # what `relight --edits` renders
    np.testing.assert_array_equal(fr.rgb8, encode_srgb8(fr.image))
    g = f.geometry()
    assert len(g.points) == np.count_nonzero(scene.mask) == len(np.asarray(scene.cloud().points))
    np.testing.assert_array_equal(f.point_colors(fr), fr.rgb8.reshape(-1, 3)[np.flatnonzero(scene.mask)])
    assert fr.skipped == [] and not fr.preview
    prev = f.render([LIGHT], preview=True)
    assert scene.relighter.cast_shadows and prev.preview  # the preview leaves out the cast shadows
    assert not np.array_equal(prev.image, fr.image)


def test_frame_skips_what_the_library_cannot_render(scene):
    f = Frames(scene)
    future = {"type": "future_light", "strength": 3}
    fr = f.render([LIGHT, future, {"type": "exposure", "gain": 2.0}])
    assert [i for i, _ in fr.skipped] == [1] and "future_light" in fr.skipped[0][1]
    np.testing.assert_array_equal(fr.image, scene.relight([LIGHT, {"type": "exposure", "gain": 2.0}]))
    point = point_light_edit([0, 0, 2.0], [0, 0, -1], offset_m=0.3, intensity=6)
    fr = f.render([point])
    if _supported(point):  # the spatial branch's point lights: rendered, and they change the image
        assert fr.skipped == [] and not np.array_equal(fr.image, scene.relight([]))
    else:
        assert [i for i, _ in fr.skipped] == [0] and "add_point_light" in fr.skipped[0][1]


def test_environment_cross_draws_the_caps(scene):
    env = scene.environment([])
    plain = environment_cross(env, [], exposure=1.0, size=16)
    assert plain.shape == (48, 64, 3) and plain.dtype == np.uint8
    cap = {"type": "add_light", "direction": [0, 0, 1], "radius_deg": 20}  # +Z face centre: cross cell (1, 1)
    drawn = environment_cross(env, [(0, cap)], exposure=1.0, size=16, selected=0)
    assert tuple(drawn[24, 24]) == (255, 60, 200)  # the centre mark, in the selected colour
    changed = np.any(drawn != plain, axis=-1)
    assert changed[16:32, 16:32].sum() > 20 and not changed[:16, :16].any()  # a ring on the front face only


def test_stride_subsamples_the_drawn_points(scene):
    assert auto_stride(76_800) == 1 and auto_stride(300_000) == 2
    f = Frames(scene, stride=3)
    g = f.geometry()
    u, v = g.pixels % 96, g.pixels // 96
    assert np.all(u % 3 == 0) and np.all(v % 3 == 0) and np.all(scene.mask.reshape(-1)[g.pixels])
    verts, tris, pix = f.mesh()
    assert len(verts) == len(pix) == 24 * 32 and tris.max() < len(verts)
    full = np.asarray(scene.mesh().vertices)  # the subsampled mesh keeps each pixel's exact position
    ok = scene.mask.reshape(-1)[pix]
    np.testing.assert_allclose(verts[ok], full[pix[ok]], atol=1e-5)


# ---- the viewer, off-screen ------------------------------------------------------------------------------


def test_viewer_panes_show_the_frame(viewer, scene):
    data, actor = viewer.current_geometry
    assert data.n_points == np.count_nonzero(scene.mask) and actor.GetVisibility()
    rgb = np.asarray(data.point_data["rgb"])
    np.testing.assert_array_equal(rgb, viewer.frame.rgb8.reshape(-1, 3)[np.flatnonzero(scene.mask)])
    assert rgb.max() > 60 and rgb.std() > 5  # lit, not blank
    shot = viewer.screenshot()
    assert shot.shape == (WINDOW[1], WINDOW[0], 3)
    left, right = shot[:, : WINDOW[0] // 2].astype(float), shot[: 2 * WINDOW[1] // 3, WINDOW[0] // 2:].astype(float)
    assert left.std() > 10 and right.std() > 10
    # the right pane is the 2-D image: its mean colour is the image's (letterboxed in black)
    img = viewer.frame.rgb8.astype(float)
    lit = right[right.sum(-1) > 0]
    np.testing.assert_allclose(lit.mean(0), img.reshape(-1, 3).mean(0), atol=12)


def test_viewer_callbacks_edit_and_rerender(viewer, scene):
    before = viewer.frame.image.copy()
    assert viewer.on_intensity(12.0) and viewer.state.edits[0]["intensity"] == 12.0
    assert viewer.frame.image.mean() > before.mean()
    np.testing.assert_array_equal(viewer.frame.image, scene.relight(viewer.state.edits))
    d = np.array([-1.0, -1.0, 0.0])
    assert viewer.on_direction_widget(viewer._pivot + d)
    assert viewer.state.edits[0]["direction"] == [-0.7071, -0.7071, 0.0] and viewer.frame.preview
    assert viewer.end_drag() and not viewer.frame.preview
    assert viewer.on_exposure(2.0) and viewer.state.edits[-1] == {"type": "exposure", "gain": 2.0}
    assert viewer.on_color_preset("cool") and viewer.state.edits[0]["color"] == list(COLOR_PRESETS["cool"])
    assert viewer.key_add_light() and len(viewer.state.ops) == 2
    assert viewer.key_undo() and len(viewer.state.ops) == 1
    assert viewer.key_remove_light() and viewer.state.ops[-1]["type"] == "remove_light"
    assert viewer.key_delete() and [e["type"] for e in viewer.state.ops] == ["add_light"]


def test_picking_places_a_point_light(viewer, scene):
    g = viewer.frames.geometry()
    i = len(g.points) // 2
    edit = viewer.on_pick(g.points[i] + 1e-4)  # a click lands near, not on, a point
    expected = point_light_edit(g.points[i], g.normals[i], offset_m=0.3, intensity=6.0, radius_m=0.05)
    assert edit == expected and viewer.state.edits[-1] == expected
    assert viewer._markers.n_points == 1
    np.testing.assert_allclose(viewer._markers.points[0], expected["position"], atol=1e-6)
    rendered = [k for k in range(len(viewer.state.edits)) if k not in dict(viewer.frame.skipped)]
    assert rendered == ([0, 1] if _supported(expected) else [0])  # kept either way
    if not _supported(expected):
        assert "add_point_light" in viewer.status
    assert viewer.key_undo() and viewer.state.edits == [LIGHT]


def test_checkboxes(viewer, scene):
    ok, why = viewer.frames.local_mode()
    if not ok:  # disabled, never faked
        assert not viewer.on_local_mode(True) and viewer.mode == "global" and why in viewer.status
        assert not viewer._checkboxes["local"].GetProcessEvents()
    else:
        assert viewer.on_local_mode(True) and viewer.mode == "local"
        np.testing.assert_array_equal(viewer.frame.image, scene.relight([LIGHT], mode="local"))
        viewer.on_local_mode(False)
    assert viewer.on_raw_normals(True) and viewer.frame.raw_normals
    data, actor = viewer.current_geometry
    assert actor.GetVisibility() and data.n_points == np.count_nonzero(scene.mask & (scene.depth_raw > 0))
    np.testing.assert_allclose(np.asarray(data.points), np.asarray(scene.cloud(refined=False).points), atol=1e-6)
    assert not np.array_equal(viewer.frame.image, scene.relight([LIGHT]))  # other normals, other light
    viewer.on_raw_normals(False)
    assert viewer.on_mesh(True)
    data, actor = viewer.current_geometry
    assert data.n_cells > 0 and actor.GetVisibility() and data.n_points == scene.mask.size
    np.testing.assert_array_equal(np.asarray(data.point_data["rgb"]), viewer.frame.rgb8.reshape(-1, 3))


def test_saved_edits_reproduce_the_image_through_the_cli(viewer, bundle, tmp_path):
    viewer.on_intensity(9.0)
    viewer.on_gamma(0.8)
    viewer.on_raw_normals(True)  # the save still writes what the CLI renders
    ep, ip = viewer.save()
    assert json.loads(ep.read_text()) == viewer.state.edits
    assert main(["relight", str(bundle), "--edits", str(ep), "--out", str(tmp_path / "cli.npy")]) == 0
    np.testing.assert_array_equal(np.load(tmp_path / "cli.npy"), np.load(ip))  # bit-exact
    viewer.on_raw_normals(False)
    np.testing.assert_array_equal(viewer.frame.image, np.load(ip))  # and it is what the panes show
    png = tmp_path / "relit.png"
    viewer.save(image_path=png)
    assert main(["relight", str(bundle), "--edits", str(ep), "--out", str(tmp_path / "cli.png")]) == 0
    assert (tmp_path / "cli.png").read_bytes() == png.read_bytes()
    viewer.on_intensity(3.0)
    viewer.save()  # the viewer's own files are replaced
    assert json.loads(ep.read_text())[0]["intensity"] == 3.0
    foreign = tmp_path / "mine.json"
    foreign.write_text("keep me")
    with pytest.raises(ValueError, match="--overwrite"):
        viewer.save(edits_path=foreign)
    assert foreign.read_text() == "keep me"


def test_cli_view_screenshot(bundle, tmp_path, capsys):
    out = tmp_path / "view.png"
    edits = tmp_path / "e.json"
    edits.write_text(json.dumps([LIGHT, {"type": "exposure", "gain": 1.5}]))
    assert main(["view", str(bundle), "--edits", str(edits), "--screenshot", str(out), "--window", "1200x600"]) == 0
    import cv2

    img = cv2.imread(str(out))
    assert img.shape[1] >= 1200
    assert img[:, :600].std() > 10 and img[:400, 600:].std() > 10
    assert main(["view", str(bundle), "--screenshot", str(out)]) == 2  # exists: refused
    assert "--overwrite" in capsys.readouterr().err


def test_cli_view_starts_in_local_mode(bundle, scene, tmp_path, capsys):
    from viewers.relight_view import build_viewer

    out = tmp_path / "local.png"
    if not build_viewer(bundle, screenshot=True).frames.local_mode()[0]:
        assert main(["view", str(bundle), "--mode", "local", "--screenshot", str(out)]) == 2
        assert "local mode is unavailable" in capsys.readouterr().err and not out.exists()
        return
    v = build_viewer(bundle, screenshot=True, mode="local")
    assert v.mode == "local" and v._checkboxes["local"].GetRepresentation().GetState() == 1
    np.testing.assert_array_equal(v.frame.image, scene.relight(v.state.edits, mode="local"))
    v.close()
    assert main(["view", str(bundle), "--mode", "local", "--screenshot", str(out)]) == 0 and out.is_file()


def test_compare_normals(bundle, scene, tmp_path, capsys):
    from viewers.compare import angular_difference, build_comparison

    a = np.zeros((2, 2, 3))
    a[..., 2] = -1
    t = math.radians(30)
    b = np.broadcast_to([0, -math.sin(t), -math.cos(t)], (2, 2, 3)).copy()
    b[1, 1] = 0
    ang = angular_difference(a, 2 * b)
    np.testing.assert_allclose(ang[:1], 30.0, atol=1e-4)
    assert np.isnan(ang[1, 1])
    res = build_comparison(scene, glyphs=50, window_size=(1200, 400), off_screen=True)
    assert len(res.angles_deg) == res.counts.sum() == np.count_nonzero(np.isfinite(
        angular_difference(scene.normals_raw, scene.normals, scene.mask)))
    assert 0 < np.median(res.angles_deg) < 90
    shot = np.asarray(res.plotter.screenshot(return_img=True))
    for k in range(3):
        assert shot[:, k * 400:(k + 1) * 400].std() > 10
    res.plotter.close()
    out = tmp_path / "cmp.png"
    assert main(["compare-normals", str(bundle), "--screenshot", str(out), "--window", "1200x400"]) == 0
    printed = capsys.readouterr().out
    assert "median" in printed and printed.count(" deg ") >= 9
    import cv2

    assert cv2.imread(str(out)).shape[1] == 1200


def test_report(bundle, tmp_path):
    import shutil

    import cv2

    no_seg = tmp_path / "no_seg_bundle"  # a bundle decomposed with --segments none
    shutil.copytree(bundle, no_seg)
    for f in ("segments.npy", "segments.png", "local_sh.json"):
        (no_seg / f).unlink(missing_ok=True)
    out = tmp_path / "report.png"
    assert main(["report", str(no_seg), "--out", str(out), "--tile-width", "160"]) == 0
    sheet = cv2.imread(str(out))[..., ::-1]
    tile_h = 22 + 120  # label bar + 96x72 scaled to 160 wide
    assert sheet.shape == (4 * tile_h, 4 * 160, 3)
    seg_cell = sheet[2 * tile_h + 22: 3 * tile_h, 3 * 160:]
    assert seg_cell.min() == 255  # no segments in this bundle: the cell is left empty, not faked
    relit = sheet[3 * tile_h + 22:, :3 * 160]
    assert relit.std() > 10
    with_seg = tmp_path / "seg_bundle"
    shutil.copytree(no_seg, with_seg)
    labels = np.zeros((72, 96), np.int32)
    labels[:, 48:] = 1
    np.save(with_seg / "segments.npy", labels)
    assert main(["report", str(with_seg), "--out", str(tmp_path / "r2.png"), "--tile-width", "160"]) == 0
    seg_cell = cv2.imread(str(tmp_path / "r2.png"))[2 * tile_h + 22: 3 * tile_h, 3 * 160:]
    assert seg_cell.std() > 10
    assert main(["report", str(no_seg), "--out", str(out)]) == 2  # exists: refused without --overwrite


def test_view_without_display_says_what_to_do(bundle, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view", str(bundle)]) == 2
    assert "--screenshot" in capsys.readouterr().err


def test_readme_viewer_commands_run(bundle, tmp_path, monkeypatch):
    """The off-screen commands of the README's viewer block, on the small bundle (scene_tum -> it)."""
    import re
    import shlex
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    i = readme.index("## Viewer, normals comparison, report")
    block = re.compile(r"```sh\n(.*?)```", re.S).search(readme, i).group(1)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "edits.json").write_text(json.dumps([LIGHT]))
    ran = 0
    for line in block.splitlines():
        words = shlex.split(line, comments=True)
        assert words[0] == "geo-relight"
        if "--screenshot" not in words and "--out" not in words:
            continue  # the interactive window
        args = [str(bundle) if w == "scene_tum" else w for w in words[1:]]
        assert main(args) == 0, line
        out = args[args.index("--screenshot" if "--screenshot" in args else "--out") + 1]
        assert (tmp_path / out).stat().st_size > 10_000
        ran += 1
    assert ran == 3
