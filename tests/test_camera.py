import json

import numpy as np
import pytest

from geo_relight.camera import PRESETS, Intrinsics, parse_intrinsics


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_parse_at_native_size(name):
    intr = parse_intrinsics(name, 640, 480)
    fx, fy, cx, cy = PRESETS[name]
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (abs(fx), abs(fy), cx, cy)
    assert intr.fx > 0 and intr.fy > 0


def test_icl_nuim_negative_fy_is_upright_and_not_mirrored():
    from geo_relight.geometry import backproject

    intr = parse_intrinsics("icl-nuim", 640, 480)
    assert intr.fy == 480.0
    pts = backproject(np.full((480, 640), 2.0, np.float32), intr)
    # rows run down the image and y points down in the OpenCV frame
    assert pts[400, 320, 1] > 0 > pts[50, 320, 1]
    assert pts[240, 600, 0] > 0 > pts[240, 20, 0]


def test_preset_scales_to_image_size():
    intr = parse_intrinsics("primesense", 320, 240)
    assert intr.fx == pytest.approx(262.5)
    assert intr.cx == pytest.approx(159.5)
    assert intr.size == (320, 240)


def test_numbers_and_json_round_trip(tmp_path):
    intr = parse_intrinsics("500,510,300.5,200.25", 640, 480)
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (500, 510, 300.5, 200.25)
    p = tmp_path / "k.json"
    intr.save(p)
    d = json.loads(p.read_text())
    # Open3D's layout: column-major 3x3
    assert d["intrinsic_matrix"][6:8] == [300.5, 200.25]
    assert parse_intrinsics(str(p), 640, 480) == intr


def test_open3d_json_from_open3d_itself(tmp_path):
    import open3d as o3d

    o3 = o3d.camera.PinholeCameraIntrinsic(640, 480, 517.3, 516.5, 318.6, 255.3)
    p = tmp_path / "o3d.json"
    o3d.io.write_pinhole_camera_intrinsic(str(p), o3)
    intr = Intrinsics.load(p)
    np.testing.assert_allclose(intr.K, o3.intrinsic_matrix)
    np.testing.assert_allclose(intr.to_open3d().intrinsic_matrix, o3.intrinsic_matrix)


def test_default_warns():
    with pytest.warns(UserWarning, match="no intrinsics given"):
        intr = parse_intrinsics(None, 640, 480)
    assert intr.fx == 525.0


@pytest.mark.parametrize(
    "spec, match",
    [("nonsense", "not a preset"), ("1,2,3", "four numbers"), ("missing.json", "not found")],
)
def test_bad_specs(spec, match):
    with pytest.raises(ValueError, match=match):
        parse_intrinsics(spec, 640, 480)


def test_size_mismatch_and_bad_values(tmp_path):
    p = tmp_path / "k.json"
    Intrinsics(500, 500, 320, 240, 640, 480).save(p)
    with pytest.raises(ValueError, match="640x480 but the images are 320x240"):
        parse_intrinsics(str(p), 320, 240)
    with pytest.raises(ValueError, match="focal lengths must be > 0"):
        Intrinsics(500, -500, 320, 240, 640, 480)
    with pytest.raises(ValueError, match="size must be positive"):
        Intrinsics(500, 500, 320, 240, 0, 480)
