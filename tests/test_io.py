import warnings

import cv2
import numpy as np
import pytest

from geo_relight import io


def test_srgb_round_trip_and_known_values():
    x = np.linspace(0, 1, 1001, dtype=np.float32)
    np.testing.assert_allclose(io.linear_to_srgb(io.srgb_to_linear(x)), x, atol=2e-6)
    assert io.srgb_to_linear(np.float32(0.5)) == pytest.approx(0.21404, abs=1e-4)
    assert io.srgb_to_linear(np.float32(0.04045)) == pytest.approx(0.04045 / 12.92, rel=1e-5)


@pytest.mark.parametrize("ext", [".png", ".ppm", ".jpg"])
def test_color_is_rgb_linear(tmp_path, ext):
    bgr = np.zeros((8, 10, 3), np.uint8)
    bgr[..., 2] = 255  # red in OpenCV's BGR order
    bgr[..., 1] = 128
    p = tmp_path / f"c{ext}"
    cv2.imwrite(str(p), bgr)
    rgb = io.read_color(p)
    assert rgb.dtype == np.float32 and rgb.shape == (8, 10, 3)
    tol = 0.03 if ext == ".jpg" else 1e-6
    assert rgb[..., 0].mean() == pytest.approx(1.0, abs=tol)
    assert rgb[..., 1].mean() == pytest.approx(io.srgb_to_linear(np.float32(128 / 255)), abs=tol)
    assert rgb[..., 2].mean() == pytest.approx(0.0, abs=tol)


def test_color_16bit_and_gray(tmp_path):
    v = np.full((4, 5), 32768, np.uint16)
    cv2.imwrite(str(tmp_path / "g16.png"), v)
    rgb = io.read_color(tmp_path / "g16.png")
    assert rgb.shape == (4, 5, 3)
    np.testing.assert_allclose(rgb, io.srgb_to_linear(np.float32(32768 / 65535)), rtol=1e-5)


def test_png8_writer_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    lin = io.srgb_to_linear(rng.integers(0, 256, (6, 7, 3)).astype(np.float32) / 255)
    io.write_png8(tmp_path / "a.png", lin)
    np.testing.assert_allclose(io.read_color(tmp_path / "a.png"), lin, atol=1e-6)


def test_depth_png16_scales_and_holes(tmp_path):
    z = np.array([[1000, 0, 2500], [65535, 1, 3000]], np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), z)
    d, m = io.read_depth(tmp_path / "d.png")
    np.testing.assert_allclose(d, z / 1000.0, rtol=1e-6)
    assert m.tolist() == [[True, False, True], [True, True, True]]
    d5, _ = io.read_depth(tmp_path / "d.png", depth_scale=5000)
    np.testing.assert_allclose(d5, z / 5000.0, rtol=1e-6)


def test_depth_png16_writer_round_trip(tmp_path):
    z = np.array([[1.234, 0.0], [2.5, 10.0]], np.float32)
    io.write_png16(tmp_path / "d.png", z)
    d, m = io.read_depth(tmp_path / "d.png")
    np.testing.assert_allclose(d, z, atol=5e-4)
    assert m.tolist() == [[True, False], [True, True]]
    with pytest.raises(ValueError, match="overflows 16 bits"):
        io.write_png16(tmp_path / "e.png", np.full((2, 2), 70.0))


def _pgm(path, arr, byteorder):
    h, w = arr.shape
    path.write_bytes(f"P5 {w} {h} 65535\n".encode() + arr.astype(byteorder + "u2").tobytes())


def test_depth_pgm_big_endian(tmp_path):
    z = np.array([[1500, 0], [3000, 4095]], np.uint16)
    _pgm(tmp_path / "d.pgm", z, ">")
    d, m = io.read_depth(tmp_path / "d.pgm")
    np.testing.assert_allclose(d, z / 1000.0, rtol=1e-6)
    # OpenCV agrees on the byte order of the standard format
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "d.pgm"), cv2.IMREAD_UNCHANGED), z)


def test_depth_nyu_raw_disparity(tmp_path):
    raw = np.array([[700, 2047], [900, 1000]], np.uint16)
    _pgm(tmp_path / "nyu.pgm", raw, "<")
    expect = 351.3 / (1092.5 - raw.astype(np.float64))
    for fmt in ("nyu-raw", "auto"):
        d, m = io.read_depth(tmp_path / "nyu.pgm", depth_format=fmt)
        assert m.tolist() == [[True, False], [True, True]]
        np.testing.assert_allclose(d[m], expect[m], rtol=1e-5)


def test_depth_sun_bitshift(tmp_path):
    mm = np.array([[1234, 0], [4000, 8191]], np.uint16)
    stored = ((mm << 3) | (mm >> 13)).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "sun.png"), stored)
    d, m = io.read_depth(tmp_path / "sun.png", depth_format="sun-bitshift")
    np.testing.assert_allclose(d, mm / 1000.0, rtol=1e-6)


@pytest.mark.parametrize("ext", [".npy", ".exr", ".tiff"])
def test_depth_float_formats(tmp_path, ext):
    z = np.array([[1.5, np.nan], [np.inf, 0.0], [2.25, -1.0]], np.float32)
    p = tmp_path / f"d{ext}"
    if ext == ".npy":
        np.save(p, z)
    elif ext == ".exr":
        io.write_exr(p, z)
    else:
        cv2.imwrite(str(p), z)
    d, m = io.read_depth(p)
    assert m.tolist() == [[True, False], [False, False], [True, False]]
    np.testing.assert_allclose(d, np.where(m, z, 0), rtol=1e-6)


def test_no_surface_depth_is_missing(tmp_path):
    # a renderer's sky (MPI Sintel stores 1e11): no surface, so no valid pixel and no warning flood
    z = np.full((6, 8), 2.0, np.float32)
    z[:2] = 1e11
    z[2, 0] = io.NO_SURFACE_M
    z[2, 1] = 0.99 * io.NO_SURFACE_M
    np.save(tmp_path / "sky.npy", z)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        d, m = io.read_depth(tmp_path / "sky.npy")
    assert not m[:2].any() and not m[2, 0] and m[2, 1] and m[3:].all()
    from geo_relight.geometry import valid_depth

    assert np.all(d[~m] == 0) and np.array_equal(valid_depth(z), m)


def test_exr_rgb_round_trip(tmp_path):
    a = np.random.default_rng(1).random((5, 6, 3)).astype(np.float32) * 10
    io.write_exr(tmp_path / "a.exr", a)
    np.testing.assert_array_equal(io.read_exr(tmp_path / "a.exr"), a)
    io.write_image(tmp_path / "a.npy", a)
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), a)


def test_implausible_depth_warns(tmp_path):
    cv2.imwrite(str(tmp_path / "d.png"), np.full((4, 4), 60000, np.uint16))
    with pytest.warns(UserWarning, match="implausible.*depth scale 1000"):
        io.read_depth(tmp_path / "d.png", depth_scale=1000)


def test_depth_errors(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        io.read_depth(tmp_path / "none.png")
    cv2.imwrite(str(tmp_path / "c.png"), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match="8-bit depth is almost always a visualisation"):
        io.read_depth(tmp_path / "c.png")
    with pytest.raises(ValueError, match="one channel"):  # read as units when a scale is given: still one channel
        io.read_depth(tmp_path / "c.png", depth_scale=10)
    cv2.imwrite(str(tmp_path / "f.tiff"), np.zeros((4, 4), np.float32))
    with pytest.raises(ValueError, match="must be 16-bit"):
        io.read_depth(tmp_path / "f.tiff", depth_format="png16")
    with pytest.raises(ValueError, match="depth_format must be one of"):
        io.read_depth(tmp_path / "c.png", depth_format="kinect")
    with pytest.raises(ValueError, match="depth_scale must be a positive"):
        io.read_depth(tmp_path / "c.png", depth_scale=0)
    with pytest.raises(ValueError, match="extension must be"):
        io.write_image(tmp_path / "x.jpg", np.zeros((2, 2, 3)))


def test_ply_writer(tmp_path):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.default_rng(0).random((10, 3))))
    io.write_ply(tmp_path / "c.ply", pc)
    back = o3d.io.read_point_cloud(str(tmp_path / "c.ply"))
    np.testing.assert_allclose(np.asarray(back.points), np.asarray(pc.points), atol=1e-6)
