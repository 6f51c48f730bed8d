"""Relighting clouds and meshes (geo_relight.points), their occluders, and the relit PLY / GLB / OBJ outputs."""

import json
import math
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

from geo_relight import points as P
from geo_relight import sh, synthetic
from geo_relight.cli import main
from geo_relight.envmap import cap_irradiance
from geo_relight.io import linear_to_srgb, srgb_to_linear
from geo_relight.scene import PipelineConfig, Scene, run_pipeline

Y00 = 0.5 / math.sqrt(math.pi)


def constant_lighting(e0=math.pi):
    """Constant radiance L such that the irradiance is ``e0`` everywhere (E_00 = e0 / Y00)."""
    return P.PointLighting.from_irradiance(np.r_[e0 / Y00, np.zeros(8)], mean_irradiance=e0)


def plane(n=40, z=2.0, spacing=0.02):
    """A fronto-parallel square grid of points at depth z, normals toward the camera."""
    u = (np.arange(n) - n / 2) * spacing
    x, y = np.meshgrid(u, u)
    pts = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1).astype(np.float32)
    return pts, np.tile(np.float32([0, 0, -1]), (len(pts), 1))


# --- the lighting --------------------------------------------------------------------------------


def test_point_lighting_known_answers():
    lt = constant_lighting()
    # constant irradiance pi <=> constant radiance 1: L_00 = 2 sqrt(pi), m = L_00 Y00 = 1
    np.testing.assert_allclose(lt.radiance[0], 2 * math.sqrt(math.pi))
    assert lt.mean_radiance == pytest.approx(1.0)
    pts, nrm = plane(5)
    lt2 = P.PointLighting.from_irradiance(np.r_[math.pi / Y00, np.zeros(8)], nrm)
    assert lt2.mean_irradiance == pytest.approx(math.pi)
    with pytest.raises(ValueError, match="normals= .* or mean_irradiance="):
        P.PointLighting.from_irradiance(np.zeros(9))
    with pytest.raises(ValueError, match="radiance must be"):
        P.PointLighting(np.zeros(4), 1.0)
    with pytest.raises(ValueError, match="mean_irradiance"):
        P.PointLighting(np.zeros(9), -1.0)
    with pytest.raises(TypeError, match="lighting must be"):
        P.PointLighting.from_scene(object())


def test_point_lighting_fit_recovers_the_irradiance():
    rng = np.random.default_rng(1)
    n = rng.normal(size=(3000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    e = np.array([2.0, 0.3, -0.4, 0.2, 0.05, -0.1, 0.08, 0.0, 0.1])
    s = sh.sh_basis(n, 2) @ e
    lt = P.PointLighting.fit(s, n)
    np.testing.assert_allclose(sh.radiance_to_irradiance(lt.radiance[:, 0]), e, atol=1e-8)
    assert lt.mean_irradiance == pytest.approx(float(np.mean(s)))
    with pytest.raises(ValueError, match="one value per normal"):
        P.PointLighting.fit(s[:10], n)


# --- relighting ----------------------------------------------------------------------------------


def test_relight_points_known_answers():
    pts, nrm = plane(10)
    rho = np.full(pts.shape, 0.5, np.float32)
    lt = constant_lighting()
    out = P.relight_points(pts, nrm, rho, lt, [])
    assert out.shape == (100, 3) and out.dtype == np.float32
    np.testing.assert_allclose(out, 0.5 * math.pi, rtol=1e-5)  # no pixel: the lighting's own irradiance
    s0 = np.full(100, 0.8, np.float32)
    np.testing.assert_allclose(P.relight_points(pts, nrm, rho, lt, [], shading=s0), 0.4, rtol=1e-6)
    np.testing.assert_allclose(P.relight_points(pts, nrm, rho, lt, [{"type": "exposure", "gain": 3.0}], shading=s0),
                               1.2, rtol=1e-6)
    # add_light k m color E_cap(n . d): the cap faces the plane, nothing occludes it (its own splats must not)
    edits = [{"type": "add_light", "direction": [0, 0, -1], "radius_deg": 20, "intensity": 2.0, "color": [1, 0.5, 0]}]
    want = 0.5 * (0.8 + 2.0 * 1.0 * np.array([1, 0.5, 0]) * float(cap_irradiance(np.array([1.0]), 20.0)[0]))
    for shadows in (False, True):
        np.testing.assert_allclose(P.relight_points(pts, nrm, rho, lt, edits, shading=s0, shadows=shadows),
                                   np.broadcast_to(want, (100, 3)), rtol=2e-3)


def test_relight_points_point_light_inverse_square():
    pts, nrm = plane(10, z=2.0)
    lt = constant_lighting()
    rho = np.ones(pts.shape, np.float32)
    edits = [{"type": "add_point_light", "position": [0, 0, 1.0], "intensity": 1.0, "radius_m": 0.0}]
    out = P.relight_points(pts, nrm, rho, lt, edits, shading=np.zeros(100), shadows=False)
    d = np.array([0, 0, 1.0]) - pts
    want = math.pi * np.maximum(0, np.sum(nrm * d, 1)) / np.linalg.norm(d, axis=1) ** 3  # k E_bar cos / d^2
    np.testing.assert_allclose(out[:, 0], want, rtol=1e-4)


def test_relight_points_open3d_clouds_and_errors():
    import open3d as o3d

    pts, nrm = plane(6)
    srgb = np.random.default_rng(2).random(pts.shape)
    c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
    c.colors = o3d.utility.Vector3dVector(srgb)
    c.normals = o3d.utility.Vector3dVector(nrm.astype(np.float64))
    lt = constant_lighting(1.0)
    out = P.relight_points(c, lighting=lt, edits=[])
    np.testing.assert_allclose(out, srgb_to_linear(srgb), rtol=1e-5)  # colours are sRGB-decoded albedo
    t = o3d.t.geometry.PointCloud.from_legacy(c)
    np.testing.assert_allclose(P.relight_points(t, lighting=lt), out, rtol=1e-6)
    bare = o3d.geometry.PointCloud(c.points)
    with pytest.raises(ValueError, match="normals are required"):
        P.relight_points(bare, lighting=lt)
    bare.normals = c.normals
    with pytest.raises(ValueError, match="albedo is required"):
        P.relight_points(bare, lighting=lt)
    with pytest.raises(ValueError, match="lighting is required"):
        P.relight_points(c)
    with pytest.raises(ValueError, match=r"albedo must have shape \(36, 3\)"):
        P.relight_points(pts, nrm, np.ones((5, 3)), lt)
    with pytest.raises(ValueError, match="normals are zero"):
        P.relight_points(pts, np.zeros_like(nrm), np.ones_like(pts), lt)
    with pytest.raises(TypeError, match="PointCloud or"):
        P.relight_points(np.zeros((4, 2)), lighting=lt)
    with pytest.raises(TypeError, match="shadows must be"):
        P.relight_points(pts, nrm, np.ones_like(pts), lt, shadows="yes")
    with pytest.raises(ValueError, match="edit 0"):
        P.relight_points(pts, nrm, np.ones_like(pts), lt, [{"type": "add_light", "direction": [0, 0]}])


def _plane_and_roof():
    """Open3D mesh: a floor quad at z = 3 facing the camera and, 0.3 m in front of its centre, a small roof."""
    import open3d as o3d

    floor = o3d.geometry.TriangleMesh.create_box(2.0, 2.0, 0.001).translate((-1.0, -1.0, 3.0))
    roof = o3d.geometry.TriangleMesh.create_box(0.4, 0.4, 0.001).translate((-0.2, -0.2, 2.7))
    floor = floor.subdivide_midpoint(6)
    m = floor + roof
    n = np.tile([0.0, 0.0, -1.0], (len(m.vertices), 1))
    m.vertex_normals = o3d.utility.Vector3dVector(n)
    m.vertex_colors = o3d.utility.Vector3dVector(np.full((len(m.vertices), 3), 0.5))
    return m


def test_relight_mesh_shadows_from_its_own_triangles():
    import trimesh

    m = _plane_and_roof()
    lt = constant_lighting()
    edits = [{"type": "add_light", "direction": [0, 0, -1], "radius_deg": 5, "intensity": 3.0}]
    v = np.asarray(m.vertices)
    s0 = np.zeros(len(v))
    lit = P.relight_mesh(m, lt, edits, shading=s0, shadows=False)
    shad = P.relight_mesh(m, lt, edits, shading=s0)  # occluder: the mesh itself (nothing is shell here)
    on_floor = v[:, 2] > 2.99
    under = on_floor & (np.abs(v[:, 0]) < 0.15) & (np.abs(v[:, 1]) < 0.15)
    free = on_floor & ((np.abs(v[:, 0]) > 0.35) | (np.abs(v[:, 1]) > 0.35))
    assert under.sum() > 10 and free.sum() > 100
    assert np.all(shad[under] < 0.02 * lit[under])  # the roof's shadow
    np.testing.assert_allclose(shad[free], lit[free], rtol=1e-3)
    # trimesh: the same mesh, the same result (sRGB vertex bytes decoded as albedo)
    tm = trimesh.Trimesh(v, np.asarray(m.triangles), vertex_normals=np.asarray(m.vertex_normals),
                         vertex_colors=np.full((len(v), 4), [188, 188, 188, 255], np.uint8), process=False)
    out_t = P.relight_mesh(tm, lt, edits, shading=s0, shadows=False)
    ratio = srgb_to_linear(np.float32(188 / 255)) / srgb_to_linear(np.float32(0.5))
    np.testing.assert_allclose(out_t, lit * ratio, rtol=1e-4)
    with pytest.raises(TypeError, match="TriangleMesh or a trimesh"):
        P.relight_mesh(object(), lt)


# --- a frame: the API and the CLI's 3-D outputs --------------------------------------------------


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    syn = synthetic.make_room_scene(seed=4, width=128, height=96)
    scene = run_pipeline(syn.rgb, syn.depth, syn.mask, syn.intrinsics, config=PipelineConfig(segments=None))
    out = tmp_path_factory.mktemp("pts") / "bundle"
    scene.save(out)
    return out


def test_relight_points_of_a_frame_equal_its_image(bundle):
    scene = Scene.load(bundle, cache=False)
    rel = scene.relighter
    rel.shadows.cap_step = 1  # every pixel's cap rays traced, as the cloud's (the adaptive pass: test_render)
    edits = [{"type": "add_light", "direction": [0, -1, 0.3], "radius_deg": 30, "intensity": 4},
             {"type": "add_point_light", "position": [0.2, 0.1, 1.5], "intensity": 3},
             {"type": "gamma", "gamma": 0.8}]
    img = scene.relight(edits)
    sp = P.scene_cloud(scene)
    assert len(sp.pixels) == int(scene.mask.sum())
    s0 = np.asarray(scene.shading).reshape(-1)[sp.pixels]
    out = P.relight_points(sp.points, sp.normals, rel.reflectance().reshape(-1, 3)[sp.pixels], scene, edits,
                           shading=s0, shadows=rel.shadows.for_points(sp.points, sp.normals),
                           gamma_reference=rel.shade(edits).gamma_reference)
    # one renderer: the same numbers up to float32 rounding (the pixel cache traces soft point lights adaptively),
    # except next to holes, where the image inpaints the shading change (Relighter.inpainted) and the cloud,
    # which has no holes, renders its own normals
    keep = ~np.asarray(rel.inpainted).reshape(-1)[sp.pixels]
    assert keep.mean() > 0.9
    np.testing.assert_allclose(out[keep], img.reshape(-1, 3)[sp.pixels][keep], atol=1e-4)
    # the cloud as its own occluder instead of the depth mesh: the same image almost everywhere
    own = P.relight_points(sp.points, sp.normals, rel.reflectance().reshape(-1, 3)[sp.pixels], scene, edits[:1],
                           shading=s0)
    ref = scene.relight(edits[:1]).reshape(-1, 3)[sp.pixels]
    assert np.median(np.abs(own - ref)) < 1e-3 * ref.max()


def _png(path):
    import cv2

    return cv2.imread(str(path), cv2.IMREAD_COLOR)[:, :, ::-1].reshape(-1, 3).astype(int)


def _glb_json(path):
    data = Path(path).read_bytes()
    n = struct.unpack("<I", data[12:16])[0]
    return json.loads(data[20:20 + n])


def test_cli_3d_outputs_agree_with_the_image(bundle, tmp_path):
    import open3d as o3d
    import trimesh

    outs = [tmp_path / f for f in ("r.png", "r.ply", "r.glb", "r.obj", "r.npy")]
    args = ["relight", str(bundle), "--add-light", "-1,-0.5,0.2", "--intensity", "5"]
    assert main(args + [a for o in outs for a in ("--out", str(o))]) == 0
    scene = Scene.load(bundle)
    png = _png(tmp_path / "r.png")
    pix = np.flatnonzero(scene.mask)
    # PLY cloud: the valid pixels in row-major order, their normals, colours = the PNG's bytes
    c = o3d.io.read_point_cloud(str(tmp_path / "r.ply"))
    assert c.has_normals() and c.has_colors() and len(c.points) == len(pix)
    col = np.round(np.asarray(c.colors) * 255).astype(int)
    assert np.abs(col - png[pix]).max() <= 1  # within 8-bit rounding (measured: 0)
    np.testing.assert_allclose(np.asarray(c.normals), scene.normals.reshape(-1, 3)[pix], atol=1e-6)
    np.testing.assert_allclose(np.asarray(c.points), np.asarray(scene.cloud().points), atol=1e-6)
    tp = trimesh.load(tmp_path / "r.ply")
    assert np.array_equal(np.asarray(tp.colors)[:, :3], col)
    assert set(tp.metadata["_ply_raw"]["vertex"]["data"].dtype.names) >= {"nx", "ny", "nz"}
    # the same render as the image: the .npy of the command is the linear image
    img = np.load(tmp_path / "r.npy")
    assert np.array_equal(np.round(linear_to_srgb(img.reshape(-1, 3)[pix]) * 255).astype(int), col)
    # GLB: the depth mesh, linear COLOR_0, unlit, the glTF frame
    g = trimesh.load(tmp_path / "r.glb")
    mesh = list(g.geometry.values())[0]
    sp = P.scene_mesh(scene)
    assert len(mesh.vertices) == len(sp.points) and len(mesh.faces) == len(sp.triangles)
    lin = np.asarray(mesh.visual.vertex_attributes["color"])[:, :3] / 255.0
    np.testing.assert_allclose(lin, np.clip(img.reshape(-1, 3)[sp.pixels], 0, 1), atol=0.5 / 255 + 1e-6)
    assert np.abs(np.asarray(mesh.vertex_normals) - sp.normals).max() < 1e-3
    np.testing.assert_allclose(g.graph["relit"][0], P.GLTF_FROM_CAMERA)
    tree = _glb_json(tmp_path / "r.glb")
    assert "KHR_materials_unlit" in tree["extensionsUsed"]
    assert tree["meshes"][0]["primitives"][0]["material"] == 0
    m3 = o3d.io.read_triangle_mesh(str(tmp_path / "r.glb"))
    assert m3.has_vertex_colors() and m3.has_vertex_normals()
    # OBJ: the same mesh, sRGB colours = the PNG's bytes
    ob = trimesh.load(tmp_path / "r.obj", process=False)
    assert len(ob.vertices) == len(sp.points)
    assert np.abs(np.asarray(ob.visual.vertex_colors)[:, :3].astype(int) - png[sp.pixels]).max() <= 1
    assert ob.vertex_normals.shape == (len(sp.points), 3)


def test_cli_ply_mesh_and_errors(bundle, tmp_path, capsys):
    import trimesh

    out = tmp_path / "m.ply"
    assert main(["relight", str(bundle), "--exposure", "2", "--mesh", "--out", str(out)]) == 0
    m = trimesh.load(out, process=False)
    assert isinstance(m, trimesh.Trimesh) and len(m.faces) == len(P.scene_mesh(Scene.load(bundle)).triangles)
    assert m.visual.kind == "vertex"
    # refused before any work, nothing written
    assert main(["relight", str(bundle), "--exposure", "2", "--out", str(out)]) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err
    assert main(["relight", str(bundle), "--exposure", "2", "--out", str(tmp_path / "x.stl")]) == 2
    assert ".glb or .obj" in capsys.readouterr().err
    assert main(["relight", str(bundle), "--exposure", "2", "--out", str(tmp_path / "a.ply"), "--out",
                 str(tmp_path / "a.ply")]) == 2
    assert "given twice" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.ply"]
    assert main(["relight", str(bundle), "--exposure", "2", "--out", str(out), "--overwrite"]) == 0


# --- several frames ------------------------------------------------------------------------------


def test_fuse_clouds_aligns_scales_and_averages():
    import open3d as o3d

    pts, nrm = plane(30, spacing=0.01)

    def cloud(albedo, shading, shift):
        c = o3d.t.geometry.PointCloud(o3d.core.Tensor(pts + np.float32(shift)))
        c.point.normals = o3d.core.Tensor(nrm)
        c.point.albedo = o3d.core.Tensor(np.full(pts.shape, albedo, np.float32))
        c.point.shading = o3d.core.Tensor(np.full((len(pts), 1), shading, np.float32))
        return c

    # frame 1 sees the same surface with its reflectance gauge off by 2 (I = R S is the same)
    f = P.fuse_clouds([cloud(0.4, 1.0, 0.0), cloud(0.8, 0.5, 0.003)], 0.04)
    assert f.scales[0] == 1.0 and f.scales[1] == pytest.approx(0.5)
    np.testing.assert_allclose(f.cloud.point.albedo.numpy(), 0.4, rtol=1e-5)
    np.testing.assert_allclose(f.cloud.point.shading.numpy(), 1.0, rtol=1e-5)
    np.testing.assert_allclose(f.cloud.point.frames.numpy().sum(1), 1.0, rtol=1e-5)
    assert f.overlap[1] > 50 and len(f.frames) == 2
    with pytest.raises(TypeError, match="frame_cloud"):
        P.fuse_clouds([o3d.t.geometry.PointCloud(o3d.core.Tensor(pts))], 0.04)
    with pytest.raises(ValueError, match="voxel_size"):
        P.fuse_clouds([cloud(0.4, 1.0, 0.0)], 0.0)


def test_fused_cloud_of_three_frames_agrees_across_frames_and_with_ground_truth(tmp_path):
    """seed 3 (not looked at while building this), 128x96 frames, 3 cm voxels."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "data_scripts"))
    import fuse_and_relight

    res = fuse_and_relight.run(3, (128, 96), voxel=0.03)
    rep = res["report"]
    assert rep["views"] == 3 and rep["points_fused"] < rep["points_in"]
    for pair in rep["pairs"]:
        assert pair["voxels"] > 500
        # Tolerance: the relit colour of a voxel is R (S0 + dE), and R S0 is that frame's (denoised, dim,
        # 8-bit) photo. The photos themselves disagree on the same voxels by input_median (2.4-4.8 % at
        # 320x240 seeds 0-3: sensor noise and different pixels in a voxel); the ground truth's by 0.1-0.4 %.
        # Relighting adds the same light to both: it may add at most a quarter of the inputs' own
        # disagreement, plus half a percent. Measured at 320x240 on seeds 0-3: relit / input = 1.02-1.28.
        assert pair["relit_median"] <= 1.25 * pair["input_median"] + 0.005, pair
    gt = rep["vs_gt"]
    # Against the ground truth of one light on the fused scene (si-PSNR over the voxels): well above the
    # unedited input (measured margins: 160x120 seeds 0-2 +2.5 to +7.6 dB before the merge of lightfit,
    # 320x240 seeds 0-3 +3.8 to +7.7 dB after it), and not far below the frames relit one by one by the
    # image path, each with its own lighting
    # (320x240 seeds 0-3: -1.3 / -0.9 / +1.9 / -2.2 dB). That gap follows the fitted mean radiance m, the
    # unit of add_light, which a fit of one frame or of the fused cloud gets 10-20 % off: on seed 0 the same
    # edit at 0.8 / 1.2 x its intensity moved the fused score by +1.0 / -2.1 dB (docs/notes/points.md).
    assert gt["fused_si_psnr_db"] > gt["input_si_psnr_db"] + 2.0, gt
    assert gt["fused_si_psnr_db"] > gt["own_frames_si_psnr_db"] - 3.0, gt
    assert 0.8 < gt["fused_gain"] < 1.25  # one exposure: the absolute scale is right too
    fc = res["fused"].cloud
    path = tmp_path / "fused.glb"
    P.write_cloud(path, fc.point.positions.numpy(), fc.point.normals.numpy(), res["colors"])
    import trimesh

    g = trimesh.load(path)
    assert len(list(g.geometry.values())[0].vertices) == rep["points_fused"]
