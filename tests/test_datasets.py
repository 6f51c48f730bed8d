"""The registered real frames in ../shared/data/rgbd load with the right scale and intrinsics."""

import json
import os
import warnings

import numpy as np
import pytest

from geo_relight.datasets import SINTEL_INTRINSICS, load_rgbd, shared_frames, shared_root, sintel_frames

FRAMES = shared_frames()


def test_shared_frames_present():
    if not FRAMES and not os.environ.get("CI"):
        pytest.skip(f"no shared frames at {shared_root()}")
    manifest = json.loads((shared_root() / "manifest.json").read_text())
    assert [f.name for f in FRAMES] == [e["name"] for e in manifest]


@pytest.mark.parametrize("frame", FRAMES, ids=[f.name for f in FRAMES])
def test_frame_loads_with_plausible_metres(frame):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an implausible-scale warning would fail here
        rgbd = frame.load()
    h, w = rgbd.depth.shape
    assert rgbd.rgb.shape == (h, w, 3) and rgbd.rgb.dtype == np.float32
    assert 0.0 <= rgbd.rgb.min() and rgbd.rgb.max() <= 1.0
    assert (rgbd.intrinsics.width, rgbd.intrinsics.height) == (w, h)
    assert (rgbd.intrinsics.fx, rgbd.intrinsics.fy, rgbd.intrinsics.cx, rgbd.intrinsics.cy) == pytest.approx(
        tuple(abs(v) for v in frame.intrinsics)
    )
    med = float(np.median(rgbd.depth[rgbd.mask]))
    assert 1.0 < med < 5.0, f"median depth {med} m: wrong scale?"
    assert rgbd.mask.mean() > 0.5
    assert np.all(rgbd.depth[~rgbd.mask] == 0)


def test_wrong_scale_is_caught():
    tum = next((f for f in FRAMES if f.name.startswith("tum")), None)
    if tum is None:
        pytest.skip("no TUM frame")
    with pytest.warns(UserWarning, match="implausible"):
        load_rgbd(tum.rgb_path, tum.depth_path, intrinsics="tum-fr3", depth_scale=100)
    ok = load_rgbd(tum.rgb_path, tum.depth_path, intrinsics="tum-fr3")  # the preset implies 5000
    assert 1.0 < float(np.median(ok.depth[ok.mask])) < 5.0


def test_aspect_mismatch_is_an_error(tmp_path):
    # sizes may differ (low-resolution depth is upsampled), aspect ratios may not without depth intrinsics
    import cv2

    cv2.imwrite(str(tmp_path / "c.png"), np.zeros((10, 12, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "d.png"), np.full((10, 13), 1000, np.uint16))
    with pytest.raises(ValueError, match=r"is 12x10 \(aspect 1.200\) but depth d.png is 13x10 \(aspect 1.300\)"):
        load_rgbd(tmp_path / "c.png", tmp_path / "d.png", intrinsics="1,1,1,1")


SINTEL = sintel_frames()


def test_sintel_frames_load_without_warnings():
    if not SINTEL:
        pytest.skip("no MPI Sintel frames in ../shared")
    fr = SINTEL[0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rgbd = fr.load()
    albedo, shading = fr.truth()
    assert rgbd.rgb.shape == albedo.shape == shading.shape == (436, 1024, 3)
    assert (rgbd.intrinsics.fx, rgbd.intrinsics.cx, rgbd.intrinsics.cy) == (SINTEL_INTRINSICS[0], 511.5, 217.5)
    assert 0 <= albedo.min() and albedo.max() <= 1 and np.all(rgbd.depth[~rgbd.mask] == 0)
    raw = np.load(fr.depth_path)
    assert np.array_equal(rgbd.mask, raw < 1e10)  # the sky (1e11) is missing
