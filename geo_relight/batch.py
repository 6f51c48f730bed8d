"""``geo-relight batch``: a manifest of RGB-D frames, decomposed and relit as Dask tasks.

One task per frame runs on a dask.distributed worker: it decomposes the frame
(:meth:`geo_relight.scene.Scene.from_files`), saves the bundle, renders every
edits file, and returns only small metadata; the arrays never leave the
worker. The tasks run on a :class:`distributed.LocalCluster` sized for the
machine (:func:`plan_local_cluster`), or on an existing scheduler.

Manifest
--------
A CSV file (a header row, then one row per frame) or a JSON file (a list of
objects, or ``{"frames": [...]}``) with the fields

==============  ============================================================
``rgb``         color image (required)
``depth``       depth map (required)
``intrinsics``  a preset (``primesense``, ``nyu``, ``tum-fr3``, ...), an Open3D
                intrinsics JSON, or ``fx,fy,cx,cy`` (JSON: a list of 4 numbers)
                (required)
``depth_scale`` depth units per metre for 16-bit depth (optional; empty means
                1000, or 5000 with a TUM preset)
``depth_format`` one of :data:`geo_relight.io.DEPTH_FORMATS` (optional; ``auto``)
``id``          the frame's output folder name (optional; default: the color
                file's name without extension, or its path when names repeat)
==============  ============================================================

Relative paths are relative to the manifest's folder. Other columns are
ignored with a warning.

Output layout
-------------
::

    DIR/batch_report.json       the run: successes, failures (one line each), per-stage timings
    DIR/<id>/bundle/            the frame's scene bundle (geo_relight.scene)
    DIR/<id>/<edits-name>.png   the frame relit by <edits-name>.json (8-bit sRGB)
    DIR/<id>/frame.json         the frame's record: input and edits signatures, outputs, timings

Each ``DIR/<id>/`` is built under a temporary name and swapped in whole
(:func:`geo_relight.outputs.atomic_dir`), so a frame folder is either complete
or absent; ``frame.json`` marks it as ours. ``DIR`` itself may be new, empty,
or an earlier batch output (it has ``batch_report.json``).

Resume rule
-----------
A frame is skipped when ``DIR/<id>/frame.json`` records the same inputs (the
color, depth and intrinsics files' size and modification time, the depth
scale and format, the pipeline options) and, for every requested edits file,
the same content (SHA-256 of the JSON and the size and time of the envmaps it
names) and render options, and every output it lists exists. When only the
edits differ, the bundle is reused (hard-linked) and only the changed relights
are rendered. Anything else is redone. Temporary folders of a killed run
(named with :data:`geo_relight.outputs.TEMP_TAG`) are removed at the start.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import logging
import math
import os
import re
import shutil
import time
import uuid
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from . import __version__

__all__ = [
    "REPORT_NAME",
    "FRAME_MARKER",
    "BUNDLE_DIR",
    "Frame",
    "EditsFile",
    "BatchOptions",
    "ClusterPlan",
    "BatchResult",
    "read_manifest",
    "read_edits_files",
    "plan_local_cluster",
    "is_batch_output",
    "is_frame_dir",
    "frame_is_complete",
    "process_frame",
    "run_batch",
]

log = logging.getLogger(__name__)

#: The run's report; its presence marks ``DIR`` as a batch output.
REPORT_NAME = "batch_report.json"
#: A frame folder's record, written with the folder; its presence marks the folder as ours.
FRAME_MARKER = "frame.json"
#: The scene bundle inside a frame folder.
BUNDLE_DIR = "bundle"
#: Held (flock) while a batch writes into ``DIR``, so two batches cannot share one output folder.
LOCK_NAME = ".geo_relight-batch.lock"

REQUIRED_COLUMNS = ("rgb", "depth", "intrinsics")
OPTIONAL_COLUMNS = ("id", "depth_scale", "depth_format")
_SAFE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]*$")
#: Peak memory of one frame's pipeline, bytes = base + per_pixel * pixels (measured: 1.36 GB at 640x480).
_MEM_BASE, _MEM_PER_PIXEL = 0.5e9, 3.5e3
#: Bounds on how often the report is rewritten while frames complete, seconds.
_REPORT_EVERY_S = 2.0


# --- the manifest --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Frame:
    """One manifest row, with its paths resolved (absolute)."""

    id: str
    row: int  # 1-based data row (CSV: the first line after the header is row 1)
    rgb: str
    depth: str
    intrinsics: str | tuple  # preset name, absolute JSON path, "fx,fy,cx,cy", or (fx, fy, cx, cy)
    depth_scale: float | None = None
    depth_format: str = "auto"


def _where(manifest: Path, row: int, fid: str | None) -> str:
    return f"{manifest.name} row {row}" + (f" (id {fid})" if fid else "")


def _cell(raw, key):
    v = raw.get(key)
    if isinstance(v, str):
        v = v.strip()
        return v or None
    return v


def _intrinsics_spec(value, base: Path, where: str):
    from .camera import PRESETS

    if value is None:
        raise ValueError(f"{where}: intrinsics is empty (give a preset such as 'nyu', an Open3D JSON, or fx,fy,cx,cy)")
    if isinstance(value, (list, tuple)):
        try:
            vals = tuple(float(v) for v in value)
        except (TypeError, ValueError):
            vals = ()
        if len(vals) != 4 or not all(math.isfinite(v) and v > 0 for v in vals[:2]):
            raise ValueError(f"{where}: intrinsics as numbers must be 4 values fx, fy, cx, cy, got {value!r}")
        return vals
    if not isinstance(value, str):
        raise ValueError(f"{where}: intrinsics must be a string or 4 numbers, got {type(value).__name__}")
    if value.lower() in PRESETS:
        return value.lower()
    parts = value.split(",")
    if len(parts) == 4:
        try:
            [float(p) for p in parts]
            return value
        except ValueError:
            pass
    p = base / value
    if not p.is_file():
        raise ValueError(
            f"{where}: intrinsics file not found: {p} (not a preset: {', '.join(PRESETS)}; nor fx,fy,cx,cy)"
        )
    return str(p.resolve())


def _rows(path: Path) -> tuple[list[dict], list[str]]:
    """The manifest's rows as dicts, and its column names."""
    text = path.read_text(encoding="utf-8-sig")
    if path.suffix.lower() == ".json":
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"manifest {path} is not valid JSON: {e}") from None
        if isinstance(obj, dict) and isinstance(obj.get("frames"), list):
            obj = obj["frames"]
        if not isinstance(obj, list) or not all(isinstance(r, dict) for r in obj):
            raise ValueError(f"manifest {path}: expected a JSON list of objects (or {{\"frames\": [...]}})")
        cols = sorted({k for r in obj for k in r})
        missing_by_row = [(i + 1, [c for c in REQUIRED_COLUMNS if c not in r]) for i, r in enumerate(obj)]
        for i, miss in missing_by_row:
            if miss:
                raise ValueError(f"{path.name} row {i}: missing field {', '.join(repr(c) for c in miss)}")
        return obj, cols
    if path.suffix.lower() not in (".csv", ".tsv", ".txt"):
        raise ValueError(f"manifest {path}: extension must be .csv or .json, got {path.suffix or 'none'!r}")
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise ValueError(f"manifest {path} is empty")
    dialect = "excel-tab" if path.suffix.lower() == ".tsv" else "excel"
    reader = csv.DictReader(lines, dialect=dialect)
    cols = [c.strip() for c in (reader.fieldnames or [])]
    reader.fieldnames = cols
    missing = [c for c in REQUIRED_COLUMNS if c not in cols]
    if missing:
        raise ValueError(
            f"manifest {path.name}: missing column {', '.join(repr(c) for c in missing)} "
            f"(header has {', '.join(cols) or 'nothing'}; needed: {', '.join(REQUIRED_COLUMNS)})"
        )
    rows = []
    for i, r in enumerate(reader, start=1):
        if None in r:  # more cells than header names
            raise ValueError(f"{path.name} row {i}: {len(r[None])} more cell(s) than the header has columns")
        rows.append(r)
    return rows, cols


def read_manifest(path) -> list[Frame]:
    """Parse and check a batch manifest (CSV or JSON; see the module docstring).

    Parameters
    ----------
    path : path-like
        The manifest; relative paths in it are resolved against its folder.

    Returns
    -------
    frames : list of Frame
        In manifest order, paths absolute, ids unique.

    Raises
    ------
    ValueError
        One line naming the row and the field: a missing column, an empty
        cell, a file that does not exist, a bad ``depth_scale`` or
        ``depth_format``, a duplicate or unsafe ``id``.
    """
    from .io import DEPTH_FORMATS

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"manifest not found: {path}")
    base = path.resolve().parent
    rows, cols = _rows(path)
    if not rows:
        raise ValueError(f"manifest {path} has no frames")
    extra = [c for c in cols if c not in REQUIRED_COLUMNS + OPTIONAL_COLUMNS]
    if extra:
        warnings.warn(f"manifest {path.name}: ignoring column(s) {', '.join(extra)}", stacklevel=2)
    frames = []
    for i, raw in enumerate(rows, start=1):
        fid = _cell(raw, "id")
        fid = None if fid is None else str(fid)
        where = _where(path, i, fid)
        files = {}
        for key in ("rgb", "depth"):
            v = _cell(raw, key)
            if v is None:
                raise ValueError(f"{where}: {key} is empty")
            p = base / str(v)
            if not p.is_file():
                raise ValueError(f"{where}: {key} file not found: {p}")
            files[key] = str(p.resolve())
        intr = _intrinsics_spec(_cell(raw, "intrinsics"), base, where)
        scale = _cell(raw, "depth_scale")
        if scale is not None:
            try:
                scale = float(scale)
            except (TypeError, ValueError):
                scale = float("nan")
            if not (math.isfinite(scale) and scale > 0):
                raise ValueError(f"{where}: depth_scale must be a positive number, got {_cell(raw, 'depth_scale')!r}")
        fmt = _cell(raw, "depth_format") or "auto"
        if fmt not in DEPTH_FORMATS:
            raise ValueError(f"{where}: depth_format must be one of {', '.join(DEPTH_FORMATS)}, got {fmt!r}")
        if fid is not None and (not _SAFE_ID.match(fid) or fid == REPORT_NAME):
            raise ValueError(
                f"{where}: id {fid!r} is not a folder name (letters, digits, '.', '_', '+', '-'; "
                "not starting with '.')"
            )
        frames.append(Frame(fid or "", i, files["rgb"], files["depth"], intr, scale, str(fmt)))
    frames = _default_ids(frames, base)
    seen: dict[str, int] = {}
    for f in frames:
        if f.id in seen:
            raise ValueError(f"{_where(path, f.row, f.id)}: id {f.id!r} repeats row {seen[f.id]}; ids must be unique")
        seen[f.id] = f.row
    return frames


def _default_ids(frames: list[Frame], base: Path) -> list[Frame]:
    """Frames without an id get the color file's stem, or its manifest-relative path where stems repeat."""
    from dataclasses import replace

    stems = [Path(f.rgb).stem for f in frames if not f.id]
    out = []
    for f in frames:
        if f.id:
            out.append(f)
            continue
        name = Path(f.rgb).stem
        if stems.count(name) > 1:
            try:
                rel = Path(f.rgb).relative_to(base).with_suffix("")
            except ValueError:
                rel = Path(f.rgb).with_suffix("")
            name = "_".join(p for p in rel.parts if p not in ("/", ""))
        name = re.sub(r"[^A-Za-z0-9._+-]", "_", name).lstrip(".") or f"frame_{f.row:05d}"
        out.append(replace(f, id=name))
    return out


# --- edits files ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class EditsFile:
    """An edits JSON, checked; ``name`` (the file's stem) names its outputs ``<id>/<name>.png``."""

    name: str
    path: str  # absolute
    ops: list  # the JSON list, as read
    signature: dict = field(compare=False)  # content hash and the envmaps it names


def _file_sig(path) -> dict:
    p = Path(path)
    st = p.stat()
    return {"path": str(p.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def read_edits_files(paths: Sequence) -> list[EditsFile]:
    """Read and validate edits files (:func:`geo_relight.envmap.parse_edits`); their stems must differ.

    Raises
    ------
    ValueError
        A file that is missing or invalid (naming the edit's index), or two
        files with one name.
    """
    from .envmap import parse_edits

    if not paths:
        raise ValueError("batch needs at least one --edits file")
    out, seen = [], {}
    for p in paths:
        p = Path(p)
        parsed = parse_edits(p)  # raises with the file and the edit's index
        name = p.stem
        if name.startswith(".") or not name:
            raise ValueError(f"edits file {p}: its name must not start with '.' (it names the output {name}.png)")
        if name in seen:
            raise ValueError(f"edits files {seen[name]} and {p} share the name {name!r}; their outputs would collide")
        seen[name] = p
        data = p.read_bytes()
        envmaps = []
        for e in parsed:
            if getattr(e, "path", None) is not None:
                if not Path(e.path).is_file():
                    raise ValueError(f"edits file {p}: envmap file not found: {e.path}")
                envmaps.append(_file_sig(e.path))
        sig = {"sha256": hashlib.sha256(data).hexdigest(), "envmaps": envmaps}  # content, not place
        out.append(EditsFile(name, str(p.resolve()), json.loads(data), sig))
    return out


# --- options, the local cluster ------------------------------------------------------------------


@dataclass(frozen=True)
class BatchOptions:
    """What each frame runs: the pipeline (``refine``: §3.1 or not) and the render (``model``, ``denoise``)."""

    refine: bool = True
    model: str | None = None  # None: the relighter's default
    denoise: bool | None = None  # None: the relighter's default (on)

    def pipeline(self):
        from .scene import PipelineConfig

        return PipelineConfig() if self.refine else PipelineConfig(refine=None)


@dataclass(frozen=True)
class ClusterPlan:
    """A LocalCluster's shape: ``workers`` processes of ``threads_per_worker`` task threads each, every task
    running the library's parallel parts on ``solver_threads`` threads (``GEO_RELIGHT_THREADS``, OpenMP, BLAS,
    OpenCV)."""

    workers: int
    threads_per_worker: int
    solver_threads: int

    def describe(self) -> str:
        return (f"local cluster: {self.workers} worker(s) x {self.threads_per_worker} thread(s), "
                f"{self.solver_threads} solver thread(s) per frame")


def _frame_memory(pixels: int) -> float:
    return _MEM_BASE + _MEM_PER_PIXEL * pixels


def plan_local_cluster(
    n_frames: int,
    *,
    workers: int | None = None,
    threads_per_worker: int | None = None,
    solver_threads: int | None = None,
    cpus: int | None = None,
    memory_bytes: float | None = None,
    frame_pixels: int | None = None,
) -> ClusterPlan:
    """Choose workers x threads for a LocalCluster so that workers x threads x solver threads <= cores.

    Frames are independent, so by default every core gets its own worker
    process running one frame at a time (processes avoid the GIL in the
    pipeline's Python parts), with as many workers as memory holds and no
    more than there are frames. Cores left over (fewer frames or memory than
    cores) go to each frame's solver threads.

    Parameters
    ----------
    n_frames : int
        Frames to process (>= 1).
    workers, threads_per_worker, solver_threads : int, optional
        The user's choice (``solver_threads``: ``GEO_RELIGHT_THREADS``); the
        other values adapt.
    cpus : int, optional
        Cores to use (default :func:`geo_relight.threads.available_cpus`).
    memory_bytes : float, optional
        Memory available (default: 80 % of what ``psutil`` reports available).
    frame_pixels : int, optional
        Pixels of a typical frame, for the memory estimate (default 640x480).

    Returns
    -------
    ClusterPlan
    """
    from .threads import available_cpus

    for name, v in (("workers", workers), ("threads_per_worker", threads_per_worker),
                    ("solver_threads", solver_threads)):
        if v is not None and (not isinstance(v, int) or v < 1):
            raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
    cpus = available_cpus() if cpus is None else max(1, int(cpus))
    if memory_bytes is None:
        try:
            import psutil

            memory_bytes = 0.8 * psutil.virtual_memory().available
        except Exception:  # noqa: BLE001 - no psutil: no memory cap
            memory_bytes = math.inf
    per_frame = _frame_memory(frame_pixels or 640 * 480)
    threads = threads_per_worker or 1
    if workers is None:
        by_memory = max(1, int(memory_bytes // (per_frame * threads)))
        workers = max(1, min(cpus // (threads * (solver_threads or 1)) or 1, max(1, n_frames), by_memory))
    solver = solver_threads or max(1, cpus // (workers * threads))
    return ClusterPlan(workers, threads, solver)


# --- a frame: the Dask task ----------------------------------------------------------------------


def is_batch_output(path) -> bool:
    """Whether ``path`` is a folder written by :func:`run_batch` (it holds ``batch_report.json``)."""
    return (Path(path) / REPORT_NAME).is_file()


def is_frame_dir(path) -> bool:
    """Whether ``path`` is a frame folder of a batch (it holds ``frame.json`` or ``bundle/scene.json``)."""
    p = Path(path)
    return (p / FRAME_MARKER).is_file() or (p / BUNDLE_DIR / "scene.json").is_file()


def _frame_signature(frame: Frame, options: BatchOptions) -> dict:
    sig = {
        "rgb": _file_sig(frame.rgb),
        "depth": _file_sig(frame.depth),
        "intrinsics": list(frame.intrinsics) if isinstance(frame.intrinsics, tuple) else frame.intrinsics,
        "depth_scale": frame.depth_scale,
        "depth_format": frame.depth_format,
        "refine": options.refine,
    }
    if isinstance(frame.intrinsics, str) and os.path.isabs(frame.intrinsics):
        sig["intrinsics_file"] = _file_sig(frame.intrinsics)
    return json.loads(json.dumps(sig))


def _edits_signature(e: EditsFile, options: BatchOptions) -> dict:
    return json.loads(json.dumps({**e.signature, "model": options.model, "denoise": options.denoise}))


def _read_marker(folder: Path) -> dict | None:
    try:
        m = json.loads((folder / FRAME_MARKER).read_text())
    except (OSError, ValueError):
        return None
    return m if isinstance(m, dict) else None


def frame_is_complete(out_dir, frame: Frame, edits: Sequence[EditsFile], options: BatchOptions) -> dict | None:
    """The frame's record if ``out_dir/<id>`` is complete for these inputs, edits and options, else None.

    This is the resume rule of the module docstring.
    """
    folder = Path(out_dir) / frame.id
    m = _read_marker(folder)
    if m is None or m.get("frame") != _frame_signature(frame, options):
        return None
    done = m.get("edits", {})
    for e in edits:
        if done.get(e.name) != _edits_signature(e, options):
            return None
    outputs = [f"{BUNDLE_DIR}/scene.json"] + [f"{e.name}.png" for e in edits]
    if not all((folder / o).is_file() for o in outputs + list(m.get("outputs", []))):
        return None
    return m


def _one_line(exc: BaseException) -> str:
    msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if isinstance(exc, (ValueError, OSError)) and msg:
        return msg
    return f"{type(exc).__name__}: {msg}" if msg else type(exc).__name__


_OUR_THREADS: str | None = None  # the value this module put into GEO_RELIGHT_THREADS in this worker process


def _configure_threads(budgets: dict | None = None) -> int:
    """The task's thread budget on its worker, applied to the library (``GEO_RELIGHT_THREADS``) and OpenCV.

    ``GEO_RELIGHT_THREADS`` set by the user (or by the LocalCluster's plan) is
    kept. Otherwise the budget is ``budgets[this worker]``, the worker host's
    CPUs shared among all task threads of the workers on that host (the client
    computes it), or, for a worker that joined later, its CPUs shared among
    its own task threads.
    """
    global _OUR_THREADS
    from .threads import ENV, available_cpus, n_threads

    current = os.environ.get(ENV, "").strip()
    if not current or current == _OUR_THREADS:
        me, slots = None, 1
        try:
            from distributed import get_worker

            w = get_worker()
            me, slots = w.address, max(1, int(w.state.nthreads))
        except Exception:  # noqa: BLE001 - not on a worker (called directly)
            pass
        n = (budgets or {}).get(me) or max(1, available_cpus() // slots)
        _OUR_THREADS = os.environ[ENV] = str(int(n))
    n = n_threads()
    try:
        import cv2

        cv2.setNumThreads(n)
    except Exception:  # noqa: BLE001 - OpenCV missing: nothing to configure
        pass
    return n


def _thread_budgets(client, probes: dict) -> dict:
    """Per worker: its host's CPUs divided by the task threads of all workers on that host (>= 1)."""
    workers = client.scheduler_info(n_workers=-1)["workers"]
    per_host: dict[str, int] = {}
    for w in workers.values():
        per_host[w["host"]] = per_host.get(w["host"], 0) + int(w["nthreads"])
    return {a: max(1, int(probes[a]["cpus"]) // max(1, per_host[w["host"]]))
            for a, w in workers.items() if a in probes}


def _link_tree(src: Path, dst: Path) -> None:
    """Hard-link a folder's files into ``dst`` (a copy where links are impossible): reuse without copying."""

    def link(s, d):
        try:
            os.link(s, d)
        except OSError:
            shutil.copy2(s, d)

    shutil.copytree(src, dst, copy_function=link)


def _link_file(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _worker_name() -> str | None:
    try:
        from distributed import get_worker

        return get_worker().address
    except Exception:  # noqa: BLE001 - not on a worker
        return None


def process_frame(frame: Frame, edits: Sequence[EditsFile], out_dir, options: BatchOptions,
                  frame_sig: dict, edits_sigs: dict, thread_budgets: dict | None = None) -> dict:
    """Decompose one frame, save its bundle, render every edits file: the body of one Dask task.

    Writes ``out_dir/<id>/`` atomically (built under a temporary name, then
    swapped in). If the folder holds a bundle of the same inputs (its
    ``frame.json`` signature matches), the bundle and the unchanged relights
    are reused by hard links and only the rest is rendered.

    Returns
    -------
    record : dict
        Small metadata only: ``id``, ``status`` ("done" or "failed"),
        ``error`` (one line), ``timings_s``, ``outputs``, ``warnings``,
        ``worker``, ``reused_bundle``. Exceptions are caught and reported here,
        so one frame's failure never stops the others.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    record = {"id": frame.id, "row": frame.row, "worker": _worker_name()}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            record["solver_threads"] = _configure_threads(thread_budgets)
            record.update(_write_frame(frame, edits, Path(out_dir), options, frame_sig, edits_sigs, t0))
            record["status"] = "done"
        except Exception as exc:  # noqa: BLE001 - reported as the frame's one-line error
            record.update(status="failed", error=_one_line(exc))
    msgs = list(dict.fromkeys(str(w.message).splitlines()[0] for w in caught))
    if msgs:
        record["warnings"] = msgs
    timings = record.setdefault("timings_s", {})
    timings["total"] = round(time.perf_counter() - t0, 3)
    # CPU seconds of the worker process while the task ran: the work itself, whatever else loads the machine
    # (exact with one task thread per worker)
    timings["cpu"] = round(time.process_time() - c0, 3)
    return record


def _write_frame(frame, edits, out_dir: Path, options, frame_sig, edits_sigs, t0) -> dict:
    from .io import write_image
    from .outputs import atomic_dir
    from .scene import Scene

    target = out_dir / frame.id
    old = _read_marker(target)
    reuse = (old is not None and old.get("frame") == frame_sig
             and (target / BUNDLE_DIR / "scene.json").is_file())
    info: dict = {"reused_bundle": bool(reuse)}

    def build(tmp: Path) -> None:
        timings: dict = {}
        if reuse:
            _link_tree(target / BUNDLE_DIR, tmp / BUNDLE_DIR)
            scene = Scene.load(tmp / BUNDLE_DIR)
            timings.update({k: v for k, v in old.get("timings_s", {}).items() if k not in ("relight", "total")})
        else:
            scene = Scene.from_files(frame.rgb, frame.depth, intrinsics=frame.intrinsics,
                                     depth_scale=frame.depth_scale, depth_format=frame.depth_format,
                                     config=options.pipeline())
            timings.update(scene.meta.get("timings_s", {}))
            t = time.perf_counter()
            scene.save(tmp / BUNDLE_DIR)
            timings["save"] = round(time.perf_counter() - t, 3)
        relight, done_edits, outputs = {}, {}, [f"{BUNDLE_DIR}/scene.json"]
        if reuse:  # relights of edits not asked for this time stay, with their record
            for name, sig in old.get("edits", {}).items():
                if name not in edits_sigs and (target / f"{name}.png").is_file():
                    _link_file(target / f"{name}.png", tmp / f"{name}.png")
                    done_edits[name] = sig
                    outputs.append(f"{name}.png")
        for e in edits:
            png = f"{e.name}.png"
            if reuse and old.get("edits", {}).get(e.name) == edits_sigs[e.name] and (target / png).is_file():
                _link_file(target / png, tmp / png)
            else:
                t = time.perf_counter()
                img = scene.relight(e.ops, model=options.model, base_dir=Path(e.path).parent, denoise=options.denoise)
                write_image(tmp / png, img)
                relight[e.name] = round(time.perf_counter() - t, 3)
            done_edits[e.name] = edits_sigs[e.name]
            outputs.append(png)
        timings["relight"] = relight
        timings["total"] = round(time.perf_counter() - t0, 3)
        marker = {
            "geo_relight": __version__,
            "id": frame.id,
            "frame": frame_sig,
            "edits": done_edits,
            "outputs": outputs,
            "timings_s": timings,
            "size": scene.meta.get("size"),
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        (tmp / FRAME_MARKER).write_text(json.dumps(marker, indent=2))
        info.update(timings_s=timings, outputs=outputs, size=marker["size"])

    atomic_dir(target, build, is_ours=is_frame_dir, what="geo_relight batch frame folder (no frame.json)")
    return info


# --- the run --------------------------------------------------------------------------------------


@dataclass
class BatchResult:
    """What :func:`run_batch` did: the report (as written to ``DIR/batch_report.json``) and its path."""

    report: dict
    path: Path

    @property
    def failed(self) -> list[dict]:
        return self.report["failed"]

    @property
    def ok(self) -> bool:
        return not self.report["failed"] and self.report["status"] == "done"


@contextlib.contextmanager
def _exclusive(out: Path) -> Iterator[None]:
    """An flock on ``DIR/.geo_relight-batch.lock`` for the run (the file stays; the lock dies with the process)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    fd = os.open(out / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ValueError(
                f"another geo-relight batch is writing {out}; wait for it or choose another --out"
            ) from None
        yield
    finally:
        os.close(fd)


def _clean_leftovers(out: Path) -> list[str]:
    """Remove temporary folders and files of an earlier, killed run (their names carry ``TEMP_TAG``)."""
    from .outputs import TEMP_TAG

    removed = []
    for p in out.iterdir():
        if TEMP_TAG in p.name:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            removed.append(p.name)
    return removed


def _stage_summary(entries: list[dict]) -> dict:
    """Per-stage totals and means over the frames computed in this run (seconds)."""
    sums: dict[str, list[float]] = {}
    for e in entries:
        for k, v in e.get("timings_s", {}).items():
            if e.get("reused_bundle") and k not in ("relight", "total", "cpu"):
                continue  # the decomposition of an earlier run
            if k == "relight" and isinstance(v, dict):
                if v:
                    sums.setdefault("relight", []).append(sum(v.values()))
            elif isinstance(v, (int, float)):
                sums.setdefault(k, []).append(float(v))
    return {k: {"frames": len(v), "total": round(sum(v), 3), "mean": round(sum(v) / len(v), 3)}
            for k, v in sums.items()}


def _frame_pixels(frames: Sequence[Frame]) -> int | None:
    try:
        import cv2

        img = cv2.imread(frames[0].rgb, cv2.IMREAD_UNCHANGED)
        return None if img is None else int(img.shape[0] * img.shape[1])
    except Exception:  # noqa: BLE001 - only an estimate
        return None


_THREAD_ENV = ("GEO_RELIGHT_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def _local_cluster(plan: ClusterPlan, dashboard_address: str | None):
    """A LocalCluster whose workers start with the plan's thread counts in their environment."""
    import dask
    from distributed import LocalCluster

    env = {k: str(plan.solver_threads) for k in _THREAD_ENV}
    # pre-spawn-environ is set before the worker process starts (OpenMP and BLAS read it at load time);
    # the Nanny also writes it into this process's environment, which is put back afterwards.
    saved = {k: os.environ.get(k) for k in (*_THREAD_ENV, "MALLOC_TRIM_THRESHOLD_", "PYTHONHASHSEED")}
    config = {f"distributed.nanny.pre-spawn-environ.{k}": v for k, v in env.items()}
    try:
        with dask.config.set(config):
            cluster = LocalCluster(
                n_workers=plan.workers,
                threads_per_worker=plan.threads_per_worker,
                processes=True,
                dashboard_address=dashboard_address,
                silence_logs=logging.CRITICAL,  # failures are reported per frame
                env=env,
            )
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    try:
        yield cluster
    finally:
        cluster.close()


def _probe(out: str) -> dict:
    """Run on each worker before the frames: can it import geo_relight and see the output folder?"""
    from .threads import available_cpus

    return {"geo_relight": __version__, "sees_out": os.path.isdir(out), "cpus": available_cpus()}


def _has_bokeh() -> bool:
    import importlib.util

    return importlib.util.find_spec("bokeh") is not None


def _dashboard(client) -> str | None:
    """The scheduler's dashboard link, if it serves one (its HTTP server runs without bokeh, the pages do not)."""
    try:
        if "dashboard" in client.scheduler_info().get("services", {}) and client.run_on_scheduler(_has_bokeh):
            return client.dashboard_link
    except Exception:  # noqa: BLE001 - no dashboard then
        pass
    return None


def run_batch(
    manifest,
    edits: Sequence,
    out_dir,
    *,
    scheduler: str = "local",
    workers: int | None = None,
    threads_per_worker: int | None = None,
    options: BatchOptions | None = None,
    progress: Callable[[str, dict], None] | None = None,
    dashboard_address: str | None = ":8787",
    worker_timeout_s: float = 60.0,
) -> BatchResult:
    """Decompose and relight every frame of a manifest as Dask tasks; write ``DIR/batch_report.json``.

    Parameters
    ----------
    manifest : path-like
        CSV or JSON manifest (:func:`read_manifest`).
    edits : sequence of path-like
        Edits JSON files; each frame gets ``<id>/<stem>.png`` per file.
    out_dir : path-like
        ``DIR``: new, empty, or an earlier batch output (else
        :class:`geo_relight.outputs.OutputExistsError`, and nothing is touched).
        On a cluster it must be on a file system the workers share, at the
        same path, as must the manifest's files.
    scheduler : str
        ``"local"`` (a LocalCluster, :func:`plan_local_cluster`) or the
        address of a running scheduler (``tcp://host:8786``).
    workers, threads_per_worker : int, optional
        LocalCluster shape (local only).
    options : BatchOptions, optional
    progress : callable, optional
        ``progress(event, info)`` with ``event`` in ``"start"`` (``info``:
        ``total``, ``todo``, ``skipped``, ``scheduler``, ``dashboard``) and
        ``"frame"`` (``info``: the frame's record plus ``finished``, ``todo``,
        ``failed``).
    dashboard_address : str or None
        LocalCluster dashboard (served only when bokeh is installed).
    worker_timeout_s : float
        How long to wait for a remote scheduler to have a worker.

    Notes
    -----
    The local cluster's workers are new processes (``spawn``): a script that
    calls this must guard its top level with ``if __name__ == "__main__":``,
    as for any Dask LocalCluster or ``multiprocessing`` pool.

    Returns
    -------
    BatchResult
        ``report["succeeded"]``, ``report["failed"]`` (each with its one-line
        ``error``), ``report["stages_s"]`` (per-stage totals and means),
        ``report["status"]`` ("done", or "interrupted" before re-raising
        :class:`KeyboardInterrupt`).
    """
    from .outputs import atomic_file, check_output_dir

    options = options or BatchOptions()
    say = progress or (lambda event, info: None)
    manifest = Path(manifest)
    frames = read_manifest(manifest)
    edit_files = read_edits_files(edits)
    local = scheduler in ("local", "", None)
    if not local and (workers is not None or threads_per_worker is not None):
        raise ValueError("--workers/--threads-per-worker size the local cluster; with --scheduler ADDRESS, "
                         "start workers with `dask worker ADDRESS --nworkers N --nthreads T`")
    out = check_output_dir(out_dir, is_batch_output, "geo_relight batch output (no batch_report.json)")
    out.mkdir(parents=True, exist_ok=True)
    out = out.resolve()
    t_start = time.perf_counter()

    with _exclusive(out):
        leftovers = _clean_leftovers(out)
        frame_sigs = {f.id: _frame_signature(f, options) for f in frames}
        edits_sigs = {e.name: _edits_signature(e, options) for e in edit_files}
        entries: dict[str, dict] = {}
        todo = []
        for f in frames:
            m = frame_is_complete(out, f, edit_files, options)
            if m is None:
                todo.append(f)
                entries[f.id] = {"id": f.id, "row": f.row, "status": "pending"}
            else:
                entries[f.id] = {"id": f.id, "row": f.row, "status": "skipped",
                                 "timings_s": m.get("timings_s", {}), "outputs": m.get("outputs", [])}
        report = {
            "geo_relight": __version__,
            "manifest": str(manifest.resolve()),
            "edits": {e.name: e.path for e in edit_files},
            "out": str(out),
            "options": asdict(options),
            "layout": {"bundle": f"<id>/{BUNDLE_DIR}/", "relit": "<id>/<edits-name>.png",
                       "record": f"<id>/{FRAME_MARKER}"},
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "status": "running",
            "scheduler": None,
            "removed_leftovers": leftovers,
        }
        last_write = [0.0]

        def write_report(final: bool = False) -> Path:
            now = time.perf_counter()
            if not final and now - last_write[0] < _REPORT_EVERY_S:
                return out / REPORT_NAME
            last_write[0] = now
            ordered = [entries[f.id] for f in frames]
            report["counts"] = {s: sum(e["status"] == s for e in ordered)
                                for s in ("done", "skipped", "failed", "pending")}
            report["counts"]["frames"] = len(ordered)
            report["succeeded"] = [e for e in ordered if e["status"] in ("done", "skipped")]
            report["failed"] = [e for e in ordered if e["status"] == "failed"]
            report["pending"] = [e["id"] for e in ordered if e["status"] == "pending"]
            report["stages_s"] = _stage_summary([e for e in ordered if e["status"] == "done"])
            report["wall_s"] = round(now - t_start, 3)
            text = json.dumps(report, indent=2)
            return atomic_file(out / REPORT_NAME, lambda p: p.write_text(text), overwrite=True)

        write_report(final=True)  # marks DIR as ours from the start, so a killed run can be resumed
        info = {"total": len(frames), "todo": len(todo), "skipped": len(frames) - len(todo)}
        try:
            if todo:
                _run_tasks(todo, edit_files, out, options, frame_sigs, edits_sigs, entries, report, say, info,
                           local=local, scheduler=scheduler, workers=workers, threads_per_worker=threads_per_worker,
                           dashboard_address=dashboard_address, worker_timeout_s=worker_timeout_s,
                           write_report=write_report)
            else:
                say("start", {**info, "scheduler": None, "dashboard": None})
        except BaseException as exc:
            if local:  # its workers are gone: what they were building is ours to remove
                report["removed_leftovers"] = leftovers + _clean_leftovers(out)
            report["status"] = "interrupted" if isinstance(exc, KeyboardInterrupt) else "error"
            if not isinstance(exc, KeyboardInterrupt):
                report["error"] = _one_line(exc)
            report["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
            write_report(final=True)
            raise
        report["status"] = "done"
        report["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        path = write_report(final=True)
    return BatchResult(report, path)


def _run_tasks(todo, edit_files, out, options, frame_sigs, edits_sigs, entries, report, say, info, *,
               local, scheduler, workers, threads_per_worker, dashboard_address, worker_timeout_s, write_report):
    from distributed import Client, as_completed

    with contextlib.ExitStack() as stack:
        t0 = time.perf_counter()
        if local:
            from .threads import ENV, n_threads

            plan = plan_local_cluster(len(todo), workers=workers, threads_per_worker=threads_per_worker,
                                      solver_threads=n_threads() if os.environ.get(ENV, "").strip() else None,
                                      frame_pixels=_frame_pixels(todo))
            cluster = stack.enter_context(_local_cluster(plan, dashboard_address))
            client = stack.enter_context(Client(cluster))
            report["scheduler"] = {"kind": "local", **asdict(plan), "address": cluster.scheduler_address}
            described = plan.describe()
        else:
            try:
                client = stack.enter_context(Client(scheduler, timeout=30))
            except OSError as exc:
                raise OSError(f"cannot reach the Dask scheduler at {scheduler}: {_one_line(exc)}") from None
            try:
                client.wait_for_workers(1, timeout=worker_timeout_s)
            except TimeoutError:
                raise ValueError(f"the Dask scheduler at {scheduler} has no worker after {worker_timeout_s:.0f} s; "
                                 f"start some with `dask worker {scheduler}`") from None
            nthreads = client.nthreads()
            report["scheduler"] = {"kind": "address", "address": scheduler, "workers": len(nthreads),
                                   "threads": sum(nthreads.values())}
            described = f"scheduler {scheduler}: {len(nthreads)} worker(s), {sum(nthreads.values())} thread(s)"
        try:
            probes = client.run(_probe, str(out))
        except Exception as exc:  # noqa: BLE001 - e.g. geo_relight missing on a worker
            raise ValueError(f"the Dask workers cannot run geo_relight ({_one_line(exc)}); install it in the "
                             "workers' environment") from None
        blind = [w for w, p in probes.items() if not p["sees_out"]]
        if blind:
            raise ValueError(f"worker {blind[0]} cannot see {out}: --out must be on a file system shared with "
                             "the workers, at the same path")
        report["scheduler"]["start_s"] = round(time.perf_counter() - t0, 3)
        report["scheduler"]["versions"] = sorted({p["geo_relight"] for p in probes.values()})
        if report["scheduler"]["versions"] != [__version__]:
            warnings.warn(f"the workers run geo_relight {', '.join(report['scheduler']['versions'])}, this client "
                          f"{__version__}; results follow the workers' version", stacklevel=3)
        budgets = _thread_budgets(client, probes)
        dash = _dashboard(client)
        report["dashboard"] = dash
        say("start", {**info, "scheduler": described, "dashboard": dash})
        token = uuid.uuid4().hex[:8]
        futures = {}
        for f in todo:
            fut = client.submit(process_frame, f, edit_files, str(out), options, frame_sigs[f.id], edits_sigs,
                                budgets, key=f"geo_relight-frame-{f.id}-{token}", retries=0, pure=False)
            futures[fut] = f
        write_report()
        finished = failed = 0
        try:
            for fut in as_completed(list(futures)):
                f = futures[fut]
                if fut.status == "finished":
                    rec = fut.result()
                else:  # the task itself did not return: its worker died (memory, a crash) or it was cancelled
                    exc = fut.exception() if fut.status == "error" else None
                    if exc is not None and type(exc).__name__ == "KilledWorker":
                        error = ("every worker that ran this frame died (out of memory, or a crash in native "
                                 "code); see the worker logs")
                    else:
                        error = _one_line(exc) if exc is not None else f"task {fut.status}"
                    rec = {"id": f.id, "row": f.row, "status": "failed", "error": error}
                fut.release()
                entries[f.id] = rec
                finished += 1
                failed += rec["status"] == "failed"
                say("frame", {**rec, "finished": finished, "todo": len(todo), "failed": failed})
                write_report()
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise
