"""``geo-relight`` command line: argument parsing only; the work is in the library.

Subcommands
-----------
``decompose RGB DEPTH --out DIR``   run the pipeline, write a scene bundle
``envmap DIR --out FILE``           export the (edited) environment map
``relight DIR ... --out OUT``       render the scene under edited lighting (image, relit cloud or mesh)
                                    (several ``--edits``: one render each, in one process)
``enhance RGB --method ... --out``  LIME / gamma baselines on a plain image
``demo --out DIR``                  the whole pipeline on the embedded synthetic scene
``view DIR``                        the pyvista relighting viewer (``--screenshot OUT.png``: off-screen)
``compare-normals DIR``             raw vs refined normals in 3-D, their angular difference
``report DIR --out report.png``     a labelled contact sheet of a bundle
``batch MANIFEST --edits E --out D`` every frame of a manifest as Dask tasks (local or on a cluster)

Library errors become one line on stderr and exit status 2 (an interrupt:
status 130; ``batch``: status 1 when some frames failed). Outputs go through
:mod:`geo_relight.outputs`: written under a
temporary name and swapped in, so a failed or interrupted run leaves nothing
half-written; an output folder may replace only an earlier one of the tool's
(a bundle by its ``scene.json``), and an output file an existing one only
with ``--overwrite``.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
import warnings
from pathlib import Path

__all__ = ["main", "build_parser"]


def _floats(text: str, n: int, what: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != n:
        raise argparse.ArgumentTypeError(f"{what} must be {n} comma-separated numbers, got {text!r}")
    return vals


def _vec3(text: str) -> list[float]:
    return _floats(text, 3, "a direction/color")


#: Options whose value is a comma-separated vector: "-1,0,0" is their value, not an option.
VECTOR_OPTIONS = ("--add-light", "--remove-light", "--color", "--add-point-light")
_VECTOR = re.compile(r"^[-+]?[\d.]+(?:[eE][-+]?\d+)?(?:,[-+]?[\d.]+(?:[eE][-+]?\d+)?)*$")


def _join_vector_values(argv: list[str]) -> list[str]:
    """``--add-light -1,0,0`` -> ``--add-light=-1,0,0``: argparse takes a value starting with "-" for an option."""
    out, i = [], 0
    while i < len(argv):
        tok = argv[i]
        if tok in VECTOR_OPTIONS and i + 1 < len(argv) and argv[i + 1].startswith("-") and _VECTOR.match(argv[i + 1]):
            out.append(f"{tok}={argv[i + 1]}")
            i += 2
            continue
        out.append(tok)
        i += 1
    return out


def _write_file(path, write, overwrite: bool) -> None:
    """Write one output file atomically (:func:`geo_relight.outputs.atomic_file`)."""
    from .outputs import atomic_file

    atomic_file(path, write, overwrite=overwrite)


def _check_image_out(path: str, overwrite: bool) -> Path:
    """Fail before the work, not after it: the output's extension and whether it may be written."""
    from .outputs import check_output_file

    out = Path(path)
    if out.suffix.lower() not in (".png", ".npy", ".exr"):
        raise ValueError(f"output {out}: extension must be .png, .npy or .exr, got {out.suffix.lower() or 'none'!r}")
    return check_output_file(out, overwrite=overwrite)


_IMAGE_EXTENSIONS = (".png", ".npy", ".exr")
_SPATIAL_EXTENSIONS = (".ply", ".glb", ".obj")


def _check_relight_outs(paths: list[str], overwrite: bool) -> list[Path]:
    """Every ``relight --out``: a known extension, writable, no two the same file (checked before the work)."""
    import os

    from .outputs import check_output_file

    outs, seen = [], {}
    for path in paths:
        out = Path(path)
        ext = out.suffix.lower()
        if ext not in _IMAGE_EXTENSIONS + _SPATIAL_EXTENSIONS:
            raise ValueError(f"output {out}: extension must be .png, .npy or .exr (image), .ply (cloud, or mesh "
                             f"with --mesh), .glb or .obj (mesh), got {ext or 'none'!r}")
        key = os.path.abspath(out)
        if key in seen:
            raise ValueError(f"--out {out} is given twice")
        seen[key] = out
        outs.append(check_output_file(out, overwrite=overwrite))
    return outs


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = 0
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return v


def _add_overwrite(parser) -> None:
    parser.add_argument("--overwrite", action="store_true", help="replace the output file if it exists")


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    from .io import DEPTH_FORMATS

    p = argparse.ArgumentParser(
        prog="geo-relight",
        description="Relight a single indoor (low-light) RGB-D photo (Bao et al., Visual Informatics 2022).",
    )
    p.add_argument("--version", action="version", version=f"geo_relight {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("decompose", help="run the pipeline on a color + depth pair and write a scene bundle")
    d.add_argument("rgb", help="color image (PNG/JPG/PPM, 8 or 16 bit, sRGB)")
    d.add_argument(
        "depth", help="depth map (16-bit PNG/PGM, NYU raw PGM, SUN bit-shifted PNG, .npy/.exr/.tiff metres)"
    )
    d.add_argument(
        "--intrinsics",
        help="Open3D intrinsics JSON, a preset (primesense, nyu, tum-fr1/2/3, icl-nuim, sun-xtion) "
        "or fx,fy,cx,cy in pixels; default: primesense scaled to the image, with a warning",
    )
    d.add_argument(
        "--depth-scale", type=float, help="depth units per metre for 16-bit depth (default 1000; TUM 5000)"
    )
    d.add_argument(
        "--depth-format", default="auto", choices=DEPTH_FORMATS, help="depth encoding (default: auto)"
    )
    d.add_argument(
        "--depth-upsample", default="guided", choices=("guided", "nearest", "none"),
        help="depth smaller than the color: guided (default: bilinear within surfaces, edges placed by the color), "
        "nearest samples, or none (work at the depth's resolution)",
    )
    d.add_argument(
        "--depth-intrinsics",
        help="the depth camera's intrinsics (same forms as --intrinsics) when its field of view differs from the "
        "color's",
    )
    d.add_argument(
        "--max-width", type=int, help="work at most this many pixels wide (color area-averaged, intrinsics scaled)"
    )
    d.add_argument(
        "--exif-orientation", default="refuse", choices=("refuse", "apply", "ignore"),
        help="a JPEG whose EXIF orientation rotates it: refuse (default), apply it, or ignore it (keep the "
        "stored pixels, which match a depth in the sensor's orientation)",
    )
    d.add_argument(
        "--no-refine",
        action="store_true",
        help="skip shading-based depth refinement (paper Fig. 13 ablation)",
    )
    d.add_argument(
        "--normal-radius", type=float, default=0.05, help="normal estimation search radius in metres"
    )
    d.add_argument("--normal-max-nn", type=int, default=30, help="normal estimation neighbour count")
    d.add_argument(
        "--segments", default="auto", metavar="auto|none|LABELS.png",
        help="local scene blocks for --mode local: 'auto' (Open3D RANSAC planes + region growing of the cloud; "
        "the paper's Mask R-CNN replaced by geometry, no model weights), 'none', or an integer label PNG "
        "(e.g. NYU labels; 0 = unlabelled) of the image's size (default auto)",
    )
    d.add_argument(
        "--out", required=True,
        help="bundle folder to write; may replace only an earlier bundle (a folder with scene.json) or an empty folder",
    )
    d.add_argument("--quiet", action="store_true", help="no progress messages")

    e = sub.add_parser("envmap", help="export the environment map of a bundle")
    e.add_argument("bundle", help="scene bundle directory")
    e.add_argument("--out", required=True, help="output .png (tone-mapped) or .exr (linear)")
    e.add_argument("--layout", default="cross", choices=("cross", "faces", "equirect"))
    e.add_argument("--size", type=int, default=64, help="cube face size in pixels (equirect: height)")
    e.add_argument("--edits", help="edits JSON applied before export")
    _add_overwrite(e)

    r = sub.add_parser("relight", help="render a bundle under edited lighting")
    r.add_argument("bundle", help="scene bundle directory")
    src = r.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--edits", action="append", metavar="EDITS.json",
        help="edits JSON file (a list of operations). Repeatable: several files are rendered in one process "
        "(the bundle is loaded and the denoising and shadow casters built once); then give one --out per file "
        "(in the same order) or a single --out FOLDER, which gets FOLDER/<edits file name>.png",
    )
    src.add_argument(
        "--add-light", type=_vec3, metavar="X,Y,Z", help="add a light toward this camera-frame direction"
    )
    src.add_argument(
        "--remove-light", type=_vec3, metavar="X,Y,Z", help="remove the lighting around this direction"
    )
    src.add_argument(
        "--add-point-light", type=_vec3, metavar="X,Y,Z",
        help="add a point light at this camera-frame position in metres (inverse-square falloff, cast shadows)",
    )
    src.add_argument("--env", metavar="EDITED", help="an edited envmap export (PNG cross/faces or EXR)")
    src.add_argument("--gamma", type=float, help="shading gamma S_ref (S/S_ref)^g")
    src.add_argument("--exposure", type=float, help="environment gain")
    r.add_argument(
        "--radius", type=float, help="cap radius in degrees (add-light default 30; required for remove-light)"
    )
    r.add_argument(
        "--intensity",
        type=float,
        default=4.0,
        help="add-light: added radiance in units of the mean radiance; add-point-light: irradiance 1 m away, "
        "facing the light, in units of the mean fitted irradiance (default 4)",
    )
    r.add_argument(
        "--radius-m", type=float, default=0.05,
        help="add-point-light: radius of the light in metres, which softens its shadows (default 0.05)",
    )
    r.add_argument("--color", type=_vec3, default=None, metavar="R,G,B", help="light color (default 1,1,1)")
    r.add_argument(
        "--model", choices=("paper", "additive"), default=None, help="relighting model (default: additive)"
    )
    r.add_argument(
        "--mode", choices=("global", "local"), default=None,
        help="relight the one global SH lighting, or every segment's local SH (needs a bundle with segments; "
        "default global)",
    )
    r.add_argument(
        "--no-denoise", action="store_true",
        help="keep the photo's sensor noise (default: render with an NL-means-denoised reflectance)",
    )
    r.add_argument(
        "--out", required=True, action="append", metavar="OUT",
        help="output .png (8-bit sRGB) or .npy/.exr (linear float32) image; .ply: the relit point cloud (valid "
        "pixels, refined normals, sRGB colours); .glb or .obj (or .ply with --mesh): the relit depth mesh "
        "(trimesh). Repeat --out to write several outputs of one render (they agree pixel for point); with "
        "several --edits, one --out per edits file or one folder (see --edits)",
    )
    r.add_argument("--mesh", action="store_true", help="a .ply --out is the depth mesh, not the point cloud")
    _add_overwrite(r)

    n = sub.add_parser("enhance", help="LIME / gamma low-light enhancement baselines")
    n.add_argument("rgb", help="color image")
    n.add_argument("--method", choices=("lime", "gamma"), required=True)
    n.add_argument("--gamma", type=float, default=0.7, help="gamma (LIME: I * T^(gamma-1); plain: I^gamma)")
    n.add_argument("--out", required=True, help="output .png/.npy/.exr")
    _add_overwrite(n)

    m = sub.add_parser("demo", help="run everything on the embedded synthetic scene")
    m.add_argument(
        "--out", default="demo_out", help="output folder (default demo_out); may replace only an earlier demo output"
    )
    m.add_argument("--size", default="640x480", help="WxH of the synthetic scene")
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--quiet", action="store_true")

    b = sub.add_parser(
        "batch", help="decompose and relight every frame of a manifest, as Dask tasks (local or on a cluster)"
    )
    b.add_argument(
        "manifest",
        help="CSV or JSON with rgb, depth, intrinsics (preset, JSON file or fx,fy,cx,cy), optional depth_scale, "
        "depth_format, id; paths relative to the manifest",
    )
    b.add_argument(
        "--edits", action="append", required=True, metavar="EDITS.json",
        help="edits JSON (repeatable); each frame gets <id>/<edits-name>.png",
    )
    b.add_argument(
        "--out", required=True,
        help="output folder: new, empty, or an earlier batch output (it has batch_report.json), which is resumed",
    )
    b.add_argument(
        "--scheduler", default="local", metavar="local|ADDRESS",
        help="'local' (default: a Dask LocalCluster on this machine) or a running scheduler, e.g. tcp://host:8786",
    )
    b.add_argument(
        "--workers", type=_positive_int, metavar="N",
        help="local worker processes (default: one per core, as memory and the frame count allow)",
    )
    b.add_argument(
        "--threads-per-worker", type=_positive_int, metavar="T",
        help="frames run at once by each local worker (default 1); the cores left go to each frame's solver",
    )
    b.add_argument("--no-refine", action="store_true", help="skip shading-based depth refinement (§3.1)")
    b.add_argument(
        "--model", choices=("paper", "additive"), default=None, help="relighting model (default: additive)"
    )
    b.add_argument("--no-denoise", action="store_true", help="render with the photo's sensor noise kept")
    b.add_argument("--quiet", action="store_true", help="no progress, only errors and the summary")
    v = sub.add_parser("view", help="the 3-D relighting viewer: the cloud lit like the 2-D image, widgets, picking")
    v.add_argument("bundle", help="scene bundle directory")
    v.add_argument("--edits", help="edits JSON to start from (default: none; a light from above for --screenshot)")
    v.add_argument("--screenshot", metavar="OUT.png",
                   help="render off-screen (EGL, no display needed), write the window as PNG and exit")
    v.add_argument("--window", default="1280x720", help="window size WxH in pixels (default 1280x720)")
    v.add_argument("--stride", type=int, default=None,
                   help="draw every N-th pixel's point (default: at most 80000 points; 1: every valid pixel)")
    v.add_argument("--mesh", action="store_true", help="start with the depth mesh instead of the points")
    v.add_argument("--mode", choices=("global", "local"), default="global",
                   help="start in global or local (per-segment SH) mode (default global)")
    v.add_argument("--save-edits", default="edits.json", help="where key s writes the edits (default edits.json)")
    v.add_argument("--save-image", default="relit.png", help="where key s writes the relit image (default relit.png)")
    _add_overwrite(v)

    c = sub.add_parser("compare-normals", help="raw vs refined normals in 3-D and their angular difference")
    c.add_argument("bundle", help="scene bundle directory")
    c.add_argument("--screenshot", metavar="OUT.png", help="render off-screen, write the window as PNG and exit")
    c.add_argument("--glyphs", type=int, default=0, metavar="N",
                   help="draw normal arrows on about N points of each cloud (default 0: none)")
    c.add_argument("--window", default="1800x600", help="window size WxH in pixels (default 1800x600)")
    _add_overwrite(c)

    rp = sub.add_parser("report", help="a labelled contact sheet of a bundle (input, depth, normals, R S H, relit)")
    rp.add_argument("bundle", help="scene bundle directory")
    rp.add_argument("--out", required=True, help="output .png")
    rp.add_argument("--tile-width", type=int, default=320, help="tile width in pixels (default 320)")
    _add_overwrite(rp)
    return p


def edits_from_args(args) -> list[dict]:
    """The edit operations a ``relight`` command line stands for (the same JSON as ``--edits``)."""
    if args.add_light is not None:
        op = {
            "type": "add_light",
            "direction": args.add_light,
            "radius_deg": args.radius or 30.0,
            "intensity": args.intensity,
        }
        if args.color is not None:
            op["color"] = args.color
        return [op]
    if getattr(args, "add_point_light", None) is not None:
        op = {
            "type": "add_point_light",
            "position": args.add_point_light,
            "intensity": args.intensity,
            "radius_m": args.radius_m,
        }
        if args.color is not None:
            op["color"] = args.color
        return [op]
    if args.remove_light is not None:
        if args.radius is None:
            raise ValueError("--remove-light needs --radius (degrees)")
        return [{"type": "remove_light", "direction": args.remove_light, "radius_deg": args.radius}]
    if args.env is not None:
        return [{"type": "envmap", "path": str(Path(args.env).resolve())}]
    if args.gamma is not None:
        return [{"type": "gamma", "gamma": args.gamma}]
    if args.exposure is not None:
        return [{"type": "exposure", "gain": args.exposure}]
    raise ValueError("no edit given")


def _progress(quiet: bool):
    if quiet:
        return None
    t0 = time.perf_counter()
    return lambda msg: print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)


def _cmd_decompose(args) -> None:
    from dataclasses import replace

    from .geometry import NormalConfig
    from .outputs import check_output_dir
    from .scene import PipelineConfig, Scene, is_bundle

    check_output_dir(args.out, is_bundle, "geo_relight scene bundle (no scene.json)")  # before minutes of work
    config = PipelineConfig(normals=NormalConfig(args.normal_radius, args.normal_max_nn))
    if args.no_refine:
        config = PipelineConfig(normals=config.normals, refine=None)
    labels_path = None
    if args.segments == "none":
        config = replace(config, segments=None)
    elif args.segments != "auto":
        labels_path = Path(args.segments)
        if not labels_path.is_file():
            raise ValueError(f"--segments: label map not found: {labels_path} (or use auto / none)")
    scene = Scene.from_files(
        args.rgb,
        args.depth,
        intrinsics=args.intrinsics,
        depth_scale=args.depth_scale,
        depth_format=args.depth_format,
        config=config,
        progress=_progress(args.quiet),
        labels=labels_path,
        depth_upsample=args.depth_upsample,
        depth_intrinsics=args.depth_intrinsics,
        max_width=args.max_width,
        exif_orientation=args.exif_orientation,
    )
    out = scene.save(args.out)
    if not args.quiet:
        print(f"wrote {out}", file=sys.stderr)


def _cmd_envmap(args) -> None:
    import os
    import shutil
    import tempfile

    from .envmap import _face_paths
    from .outputs import TEMP_TAG, check_output_file
    from .scene import Scene

    out = Path(args.out)
    if out.suffix.lower() not in (".png", ".exr"):
        raise ValueError(f"envmap path must end in .png or .exr, got {out.name!r}")
    targets = _face_paths(out) if args.layout == "faces" else [out]  # faces: six files named after out
    for t in targets:
        check_output_file(t, overwrite=args.overwrite)
    scene = Scene.load(args.bundle)
    edits = args.edits or ()
    base = Path(args.edits).resolve().parent if args.edits else None

    def export(path):
        scene.export_envmap(path, edits=edits, layout=args.layout, size=args.size, base_dir=base)

    if args.layout != "faces":
        _write_file(out, export, args.overwrite)
        return
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.stem}{TEMP_TAG}", dir=out.parent))
    try:  # all six faces first, then each moved into place
        export(tmp / out.name)
        for t in targets:
            _write_file(t, lambda p, t=t: os.replace(tmp / t.name, p), args.overwrite)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _relight_jobs(args) -> list[tuple[object, Path, list[Path]]]:
    """``(edits, base_dir, outputs)`` of each render a ``relight`` command line asks for (checked before the work).

    One ``--edits`` file (or a single-edit option): one render, every ``--out`` an output of it (the contract
    before several ``--edits`` existed). N > 1 ``--edits`` files: N renders, and either N ``--out`` files (the
    i-th written from the i-th edits file) or exactly one ``--out`` that is a folder (an existing folder, a
    path ending in ``/``, or one without an extension), which gets ``<edits file stem>.png`` per edits file.
    """
    import os

    if not args.edits:
        return [(edits_from_args(args), Path.cwd(), _check_relight_outs(args.out, args.overwrite))]
    files = [Path(e) for e in args.edits]
    if len(files) == 1:  # exactly as before several --edits existed
        return [(args.edits[0], files[0].resolve().parent, _check_relight_outs(args.out, args.overwrite))]
    keys = [os.path.abspath(f) for f in files]
    if len(set(keys)) != len(keys):
        dup = next(f for f, k in zip(files, keys, strict=True) if keys.count(k) > 1)
        raise ValueError(f"--edits {dup} is given twice")
    for f in files:
        if not f.is_file():
            raise ValueError(f"--edits {f}: no such file")
    if len(args.out) == 1 and (Path(args.out[0]).is_dir() or args.out[0].endswith(("/", os.sep))
                               or not Path(args.out[0]).suffix):
        folder = Path(args.out[0])
        if os.path.lexists(folder) and not folder.is_dir():
            raise ValueError(f"--out {folder}: exists and is not a folder")
        stems = [f.stem for f in files]
        if len(set(stems)) != len(stems):
            dup = next(t for t in stems if stems.count(t) > 1)
            raise ValueError(f"--out folder {folder}: two --edits files are named {dup!r} (each writes "
                             f"{dup}.png); give one --out file per --edits file instead")
        outs = _check_relight_outs([str(folder / f"{t}.png") for t in stems], args.overwrite)
        return [(str(f), f.resolve().parent, [o]) for f, o in zip(files, outs, strict=True)]
    if len(args.out) != len(files):
        raise ValueError(f"{len(files)} --edits files need {len(files)} --out files (the i-th --out is written "
                         f"from the i-th --edits) or one --out folder, got {len(args.out)} --out")
    outs = _check_relight_outs(args.out, args.overwrite)
    return [(str(f), f.resolve().parent, [o]) for f, o in zip(files, outs, strict=True)]


def _prefetch_for_relight(jobs):
    """Start importing what the renders will need while the bundle is read (:func:`threads.prefetch_imports`).

    SciPy's sparse solvers always (the holes' inpainting; its future is
    returned); Open3D when an edit adds a light (its cast shadows, unless
    cached in the bundle), on a second thread, while the holes are filled.
    """
    from .envmap import parse_edits
    from .threads import prefetch_imports

    lights = False
    for edits, base, _ in jobs:
        try:
            lights = lights or any(e.type in ("add_light", "add_point_light")
                                   for e in parse_edits(edits, base_dir=base))
        except (ValueError, OSError, TypeError):  # reported by the render itself, with its context
            pass
    if lights:
        prefetch_imports("open3d")
    return prefetch_imports("scipy.sparse.linalg")


def _cmd_relight(args) -> None:
    from .envmap import parse_edits
    from .io import write_image
    from .scene import Scene

    jobs = _relight_jobs(args)
    scipy_job = _prefetch_for_relight(jobs)
    scene = Scene.load(args.bundle)
    if len(jobs) > 1:  # every edits file parsed and compiled before the first render: a bad one fails early
        for edits, base, _ in jobs:
            try:
                parse_edits(edits, base_dir=base)
            except (ValueError, OSError, json.JSONDecodeError) as exc:
                raise ValueError(f"--edits {edits}: {str(exc).splitlines()[0] if str(exc) else exc!r}") from None
    if scipy_job is not None:
        scene.relighter  # noqa: B018 - built (NumPy only) while SciPy is imported; the render's first step
        scipy_job.result()  # from here on SciPy's imports are this thread's: never two threads in one import
    written = []
    for edits, base, outs in jobs:
        img = scene.relight(edits, model=args.model, base_dir=base, denoise=False if args.no_denoise else None,
                            mode=args.mode)
        for out in outs:  # one render, every output from it: the 3-D files take the image's pixels
            if out.suffix.lower() in _IMAGE_EXTENSIONS:
                _write_file(out, lambda t, img=img: write_image(t, img), args.overwrite)
            else:
                from .points import write_relit

                _write_file(out, lambda t, img=img: write_relit(t, scene, img, mesh=args.mesh), args.overwrite)
            written.append(out)
    if len(jobs) > 1:
        print(f"wrote {len(written)} outputs of {len(jobs)} edits files", file=sys.stderr)


def _cmd_enhance(args) -> None:
    from .baselines import gamma_correct, lime
    from .io import read_color, write_image

    out = _check_image_out(args.out, args.overwrite)
    rgb = read_color(args.rgb)
    img = lime(rgb, gamma=args.gamma) if args.method == "lime" else gamma_correct(rgb, args.gamma)
    _write_file(out, lambda t: write_image(t, img), args.overwrite)


def _cmd_demo(args) -> None:
    from .demo import is_demo_output, run_demo
    from .outputs import check_output_dir

    try:
        w, h = (int(v) for v in args.size.lower().split("x"))
    except ValueError as exc:
        raise ValueError(f"--size must be WxH, e.g. 640x480, got {args.size!r}") from exc
    check_output_dir(args.out, is_demo_output, "geo_relight demo folder")
    out = run_demo(args.out, width=w, height=h, seed=args.seed, progress=_progress(args.quiet))
    print(f"demo written to {out} (contact sheet: {out / 'contact_sheet.png'})", file=sys.stderr)


class _BatchProgress:
    """Progress over frames on stderr: a bar that redraws itself on a terminal, one line per frame otherwise."""

    def __init__(self, stream, quiet: bool):
        self.stream, self.quiet = stream, quiet
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self.width = 0

    def _line(self, text: str) -> None:
        if self.tty and self.width:
            self.stream.write("\r" + " " * self.width + "\r")
            self.width = 0
        self.stream.write(text + "\n")
        self.stream.flush()

    def _bar(self, finished: int, todo: int, failed: int) -> None:
        elapsed = time.perf_counter() - self.t0
        n = 30
        fill = int(n * finished / max(todo, 1))
        eta = f", ~{_hms(elapsed / finished * (todo - finished))} left" if 0 < finished < todo else ""
        text = (f"[{'#' * fill}{'.' * (n - fill)}] {finished}/{todo} frames"
                f"{f', {failed} failed' if failed else ''}, {_hms(elapsed)}{eta}")
        self.stream.write("\r" + text.ljust(self.width))
        self.stream.flush()
        self.width = len(text)

    def __call__(self, event: str, info: dict) -> None:
        if event == "start":
            self.t0 = time.perf_counter()  # the bar's clock starts with the frames, not the cluster
            if info.get("skipped"):
                self._line(f"batch: {info['skipped']} of {info['total']} frames already complete, skipped")
            if not info["todo"]:
                return
            self._line(f"batch: {info['todo']} frame(s) on {info['scheduler']}")
            if info.get("dashboard"):
                self._line(f"batch: Dask dashboard at {info['dashboard']}")
            if self.tty and not self.quiet:
                self._bar(0, info["todo"], 0)
            return
        f, t = info["finished"], info["todo"]
        if info["status"] == "failed":
            self._line(f"batch: frame {info['id']} failed: {info.get('error', '?')}")
        elif not self.tty and not self.quiet:
            secs = info.get("timings_s", {}).get("total")
            self._line(f"[{time.perf_counter() - self.t0:7.1f} s] {f}/{t} frame {info['id']} done"
                       + (f" in {secs:.1f} s" if secs is not None else ""))
        if self.tty and not self.quiet:
            self._bar(f, t, info["failed"])
            if f == t:
                self.stream.write("\n")
                self.width = 0


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60:02d}:{s % 60:02d}"


def _cmd_batch(args) -> int:
    from .batch import BatchOptions, run_batch

    options = BatchOptions(refine=not args.no_refine, model=args.model, denoise=False if args.no_denoise else None)
    show = _BatchProgress(sys.stderr, args.quiet)
    try:
        res = run_batch(args.manifest, args.edits, args.out, scheduler=args.scheduler, workers=args.workers,
                        threads_per_worker=args.threads_per_worker, options=options, progress=show)
    except KeyboardInterrupt:
        show._line(f"geo-relight batch: interrupted; finished frames are kept in {args.out}, "
                   "run the same command again to resume")
        return 130
    c = res.report["counts"]
    print(f"batch: {c['done']} done, {c['skipped']} skipped, {c['failed']} failed of {c['frames']}; "
          f"report {res.path}", file=sys.stderr)
    return 1 if c["failed"] else 0


def _size(text: str, what: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        w = h = 0
    if w <= 0 or h <= 0:
        raise ValueError(f"{what} must be WxH in pixels, e.g. 1280x720, got {text!r}")
    return w, h


def _cmd_view(args) -> None:
    from viewers.relight_view import view

    if args.screenshot:
        from .outputs import check_output_file

        check_output_file(args.screenshot, overwrite=args.overwrite)
    v = view(args.bundle, edits=args.edits, screenshot=args.screenshot, overwrite=args.overwrite,
             window_size=_size(args.window, "--window"), stride=args.stride, mesh=args.mesh,
             save_edits=args.save_edits, save_image=args.save_image, mode=args.mode)
    if args.screenshot:
        print(f"wrote {args.screenshot}", file=sys.stderr)
    if v.status:
        print(f"geo-relight view: {v.status}", file=sys.stderr)


def _cmd_compare_normals(args) -> None:
    from viewers.compare import compare_normals

    if args.screenshot:
        from .outputs import check_output_file

        check_output_file(args.screenshot, overwrite=args.overwrite)
    result = compare_normals(args.bundle, screenshot=args.screenshot, glyphs=args.glyphs,
                             window_size=_size(args.window, "--window"), overwrite=args.overwrite)
    print(result.histogram_text(), flush=True)
    if args.screenshot:
        print(f"wrote {args.screenshot}", file=sys.stderr)


def _cmd_report(args) -> None:
    from viewers.report import write_report

    out = write_report(args.bundle, args.out, overwrite=args.overwrite, tile_width=args.tile_width)
    print(f"wrote {out}", file=sys.stderr)


def _show_warning(message, category, filename, lineno, file=None, line=None):
    print(f"geo-relight: warning: {message}", file=sys.stderr)


_PLOTLY = "open3d.visualization.draw_plotly"


def defer_open3d_plotly() -> bool:
    """Keep ``import open3d`` from importing plotly and dash; True if the stand-in was installed.

    ``open3d/__init__`` imports ``open3d.visualization``, which imports ``draw_plotly``, which imports
    plotly and dash at module level: 0.5-0.8 s of every process that ray casts, of 0.8-1.6 s for all of
    ``import open3d`` (``-X importtime``, docs/notes/speed.md). The CLI never draws with plotly. A stand-in
    module takes ``draw_plotly``'s place in ``sys.modules``: its functions, and any other attribute
    asked of it, load the real module on first use, so ``open3d.visualization.draw_plotly(...)`` works
    as before, only later. Does nothing once open3d is imported, or if its layout is not the expected one.
    Written by hand: Open3D has no switch for it.
    """
    import importlib.util
    import types

    if "open3d" in sys.modules or _PLOTLY in sys.modules:
        return False
    try:
        spec = importlib.util.find_spec("open3d")  # finds the package without importing it
    except (ImportError, ValueError):
        return False
    if spec is None or not spec.submodule_search_locations:
        return False
    path = Path(next(iter(spec.submodule_search_locations))) / "visualization" / "draw_plotly.py"
    if not path.is_file():
        return False
    stub = types.ModuleType(_PLOTLY, "Stand-in for open3d's draw_plotly: loads it on first use (geo_relight.cli).")
    stub.__file__ = str(path)

    def real():
        mod = sys.modules.get(_PLOTLY)
        if mod is not stub and mod is not None:
            return mod
        real_spec = importlib.util.spec_from_file_location(_PLOTLY, path)
        mod = importlib.util.module_from_spec(real_spec)
        sys.modules[_PLOTLY] = mod
        try:
            real_spec.loader.exec_module(mod)
        except BaseException:
            sys.modules[_PLOTLY] = stub
            raise
        return mod

    def forward(name):
        def call(*args, **kwargs):
            return getattr(real(), name)(*args, **kwargs)

        call.__name__ = call.__qualname__ = name
        return call

    for name in ("get_plotly_fig", "draw_plotly", "draw_plotly_server"):
        setattr(stub, name, forward(name))
    def attribute(name):  # PEP 562: anything else loads the real module (not the import system's dunders)
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(real(), name)

    stub.__getattr__ = attribute
    sys.modules[_PLOTLY] = stub
    return True


def main(argv=None) -> int:
    """Entry point of the ``geo-relight`` console script."""
    from .outputs import install_signal_handlers, restore_signal_handlers

    defer_open3d_plotly()

    parser = build_parser()
    args = parser.parse_args(_join_vector_values(list(sys.argv[1:] if argv is None else argv)))
    warnings.showwarning = _show_warning
    # SIGTERM cleans up like Ctrl-C: no partial output, no temporary folder
    old_handlers = install_signal_handlers() if threading_is_main() else {}
    commands = {
        "decompose": _cmd_decompose,
        "envmap": _cmd_envmap,
        "relight": _cmd_relight,
        "enhance": _cmd_enhance,
        "demo": _cmd_demo,
        "batch": _cmd_batch,
        "view": _cmd_view,
        "compare-normals": _cmd_compare_normals,
        "report": _cmd_report,
    }
    try:
        status = commands[args.command](args)
    except (ValueError, OSError, json.JSONDecodeError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"geo-relight {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"geo-relight {args.command}: interrupted; nothing was written", file=sys.stderr)
        return 130
    finally:
        restore_signal_handlers(old_handlers)
    return int(status or 0)


def threading_is_main() -> bool:
    """Signal handlers can only be installed from the main thread (``main`` may run in a worker)."""
    import threading

    return threading.current_thread() is threading.main_thread()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
