"""The scene bundle: the pipeline's results on disk, and the small API over them.

A bundle is a directory whose file names are a contract (scripts outside the
project read them):

============================  ======================================================
``scene.json``                inputs, intrinsics, every parameter used, versions,
                              per-stage timings, reconstruction error, envmap exposure,
                              the room light fitted for the intrinsic guide
``rgb.npy``                   (H, W, 3) float32 linear input color
``depth_raw.npy``             (H, W) float32 metres, the input depth (0 missing)
``depth.npy``                 (H, W) float32 metres, refined (= raw with ``--no-refine``)
``mask.npy``                  (H, W) bool, valid depth
``normals_raw.npy``           (H, W, 3) float32 normals of the raw depth
``normals.npy``               (H, W, 3) float32 normals of the refined depth
``structure.npy``             (H, W) float32 RTV structure image (refinement only)
``reflectance.npy``           (H, W, 3) float32 linear
``shading.npy``, ``shadow.npy``, ``detail.npy``  (H, W) float32
``sh.json``                   fitted irradiance SH (and the radiance it implies)
``segments.npy``              (H, W) int32 segment labels 0..K-1 (Open3D planes + region growing,
                              or the user's label map; absent with ``--segments none``)
``segments.png``              their colours (preview)
``local_sh.json``             per-segment irradiance SH (local lighting, §3.3), row k = label k
``cloud.ply``                 Open3D point cloud, colored, with the refined normals
``*.png``                     previews (color, normals, structure, R, S, H, detail, envmap)
``cache/*.npz``               created by ``relight`` (not by ``decompose``): edit-independent
                              arrays, each with the key it was computed for
                              (:mod:`geo_relight.cache`): ``denoised_reflectance.npz``,
                              ``normal_basis.npz`` (filled normals, SH basis),
                              ``caster-<hash>.npz`` (shadow-caster points, triangles),
                              ``visibility-<hash>.npz`` (one per light geometry); a
                              stale entry is recomputed, at most 64 entries are kept (least
                              recently used go first), the folder is safe to delete
============================  ======================================================

Outputs of stages that did not run are absent, never faked.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from . import __version__
from .camera import Intrinsics
from .geometry import NormalConfig, check_rgbd
from .viz import display as _display
from .viz import normals_to_rgb

__all__ = ["PipelineConfig", "Scene", "run_pipeline", "is_bundle", "ARRAY_NAMES"]

#: Version of the bundle layout this code writes and the newest it reads (``scene.json`` ``bundle_format``).
BUNDLE_FORMAT = 1

#: Fewest valid depth pixels, as a fraction of the frame, that the pipeline accepts.
MIN_VALID_FRACTION = 0.01

#: Arrays of a bundle, in the order they are produced.
ARRAY_NAMES = (
    "rgb",
    "depth_raw",
    "depth",
    "mask",
    "normals_raw",
    "normals",
    "structure",
    "reflectance",
    "shading",
    "shadow",
    "detail",
    "segments",
)


def _default_refine():
    from .refine import RefineConfig

    return RefineConfig()


def _default_intrinsic():
    from .intrinsic import IntrinsicConfig

    return IntrinsicConfig()


def _default_lighting():
    from .relight import LightingConfig

    return LightingConfig()


def _default_segments():
    from .segments import SegmentConfig

    return SegmentConfig()


def _default_local():
    from .lighting import LocalLightingConfig

    return LocalLightingConfig()


@dataclass(frozen=True)
class PipelineConfig:
    """Every stage's configuration; ``refine=None`` skips depth refinement (paper Fig. 13 ablation).

    ``segments=None`` skips the segmentation and the local lighting (global
    relighting only); ``local`` configures the per-segment SH fit.
    """

    normals: NormalConfig = field(default_factory=NormalConfig)
    refine: object | None = field(default_factory=_default_refine)
    intrinsic: object = field(default_factory=_default_intrinsic)
    lighting: object = field(default_factory=_default_lighting)
    segments: object | None = field(default_factory=_default_segments)
    local: object = field(default_factory=_default_local)


@dataclass
class Scene:
    """An RGB-D frame with everything the pipeline derived from it.

    Build one with :func:`run_pipeline` (or :meth:`Scene.from_files`), store it
    with :meth:`save`, reopen it with :meth:`load`, and relight it with
    :meth:`relight`. Arrays follow the project's conventions (see the module
    docstring); absent stages are ``None``.
    """

    rgb: np.ndarray
    depth_raw: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    normals_raw: np.ndarray
    normals: np.ndarray
    intrinsics: Intrinsics
    structure: np.ndarray | None = None
    reflectance: np.ndarray | None = None
    shading: np.ndarray | None = None
    shadow: np.ndarray | None = None
    detail: np.ndarray | None = None
    segments: np.ndarray | None = None  # (H, W) int32 labels of the local scene blocks
    irradiance: np.ndarray | None = None  # (9,) fitted irradiance SH of the gray shading
    local_irradiance: np.ndarray | None = None  # (K, 9) per-segment irradiance SH
    local_fallback: np.ndarray | None = None  # (K,) bool: segments that kept the global SH
    meta: dict = field(default_factory=dict)

    # ---- construction ---------------------------------------------------------------------------

    @classmethod
    def from_files(
        cls,
        color,
        depth,
        *,
        intrinsics=None,
        depth_scale: float | None = None,
        depth_format: str = "auto",
        config: PipelineConfig | None = None,
        progress: Callable[[str], None] | None = None,
        labels=None,
        **load_options,
    ) -> Scene:
        """Load a color + depth pair and run the pipeline.

        ``load_options`` go to :func:`geo_relight.datasets.load_rgbd`
        (``depth_upsample``, ``depth_intrinsics``, ``max_width``,
        ``exif_orientation``) and are recorded in ``meta["inputs"]``.
        ``labels`` (an integer label PNG such as NYU's, or an (H, W) array of
        the loaded frame's size) replaces the automatic segmentation of the
        local lighting.
        """
        from .datasets import load_rgbd

        frame = load_rgbd(
            color, depth, intrinsics=intrinsics, depth_scale=depth_scale, depth_format=depth_format, **load_options
        )
        if labels is not None and isinstance(labels, (str, os.PathLike)):
            from .segments import load_labels

            labels = load_labels(labels, frame[0].shape[:2])
        scene = run_pipeline(*frame, config=config, progress=progress, labels=labels)
        scene.meta["inputs"] = {
            "color": str(color),
            "depth": str(depth),
            "depth_scale": depth_scale,
            "depth_format": depth_format,
            **{k: (v if v is None or isinstance(v, (str, int, float)) else str(v)) for k, v in load_options.items()},
            "intrinsics": intrinsics
            if isinstance(intrinsics, str) or intrinsics is None
            else str(intrinsics),
        }
        return scene

    # ---- relighting -----------------------------------------------------------------------------

    @property
    def relighter(self):
        """A :class:`geo_relight.relight.Relighter` over this scene (built once, SH basis precomputed)."""
        cached = self.__dict__.get("_relighter")
        if cached is None:
            from .relight import Relighter

            missing = [
                n for n in ("reflectance", "shading", "detail", "irradiance") if getattr(self, n) is None
            ]
            if missing:
                raise ValueError(f"this scene has no {', '.join(missing)}: run the full pipeline first")
            cached = Relighter(
                self.reflectance,
                self.shading,
                self.detail,
                self.normals,
                self.mask,
                self.irradiance,
                shadow=self.shadow,
                depth=self.depth,
                intrinsics=self.intrinsics,
                envmap_exposure=self.meta.get("envmap_exposure"),
                cache=self.__dict__.get("_cache"),
            )
            # one tone mapping for every export of this scene, so edited PNGs re-import at the right scale
            self.meta["envmap_exposure"] = float(cached.envmap_exposure)
            self.__dict__["_relighter"] = cached
        return cached

    @property
    def local_lighting(self):
        """The :class:`geo_relight.lighting.LocalLighting` of the segments (built once), or None without them."""
        cached = self.__dict__.get("_local")
        if cached is None and self.segments is not None and self.local_irradiance is not None:
            from .geometry import backproject, fill_depth_holes
            from .lighting import LightingConfig, LocalLightingConfig, assemble_local_lighting

            params = self.meta.get("params", {})
            lc = params.get("lighting") or {}
            lcfg = LightingConfig(**{k: v for k, v in lc.items() if k in LightingConfig.__dataclass_fields__})
            radius = (params.get("local") or {}).get("blend_radius_m", LocalLightingConfig.blend_radius_m)
            fallback = self.local_fallback if self.local_fallback is not None else \
                np.zeros(len(self.local_irradiance), bool)
            points = backproject(fill_depth_holes(self.depth, self.mask), self.intrinsics)
            cached = assemble_local_lighting(self.segments, self.local_irradiance, fallback, self.shading,
                                             self.normals, self.mask, points, self.irradiance, radius, lcfg,
                                             fx=self.intrinsics.fx)
            self.__dict__["_local"] = cached
        return cached

    def relight(self, edits, *, model: str | None = None, base_dir=None, denoise: bool | None = None,
                mode: str | None = None) -> np.ndarray:
        """Render the scene under edited lighting.

        Parameters
        ----------
        edits : list of dict, or path of an edits JSON
            The edits contract of :func:`geo_relight.envmap.parse_edits`.
        model : {"additive", "paper"}, optional
            ``paper``: I' = R L SH' (eq. 30); ``additive``: I' = R (S + dE) H.
            Default: the relighter's default (the one the benchmark found closer
            to ground truth).
        base_dir : path, optional
            Folder that relative ``envmap`` paths are resolved against (default:
            the edits file's folder, or the working directory).
        denoise : bool, optional
            Render with the NL-means-denoised reflectance so added light does
            not brighten the photo's noise (default: on, see
            :class:`geo_relight.relight.Relighter`); ``False`` keeps the noise
            and gives the input back exactly for ``[]``.
        mode : {"global", "local"}, optional
            ``local``: the edits apply on top of every segment's lighting
            (needs ``segments``); default
            :data:`geo_relight.relight.DEFAULT_MODE`.

        Returns
        -------
        image : (H, W, 3) float32
            Linear RGB in the units of the decoded input.
        """
        kwargs = {} if model is None else {"model": model}
        if denoise is not None:
            kwargs["denoise"] = bool(denoise)
        if base_dir is None and isinstance(edits, (str, os.PathLike)):
            base_dir = Path(edits).resolve().parent
        rel = self.relighter
        if mode == "local" and rel.local is None:
            local = self.local_lighting
            if local is None:
                raise ValueError("this scene has no segments/local lighting: decompose with --segments auto "
                                 "(or a label map) for --mode local")
            rel.local = local
        return rel.render(edits, base_dir=base_dir, mode=mode, **kwargs)

    def environment(self, edits=(), *, base_dir=None) -> np.ndarray:
        """Radiance SH (9, 3) of the environment after ``edits`` (camera frame)."""
        return self.relighter.environment(
            list(edits) if not isinstance(edits, (str, os.PathLike)) else edits, base_dir=base_dir
        )

    def export_envmap(self, path, *, edits=(), layout: str = "cross", size: int = 64, base_dir=None) -> float:
        """Write the (edited) environment as a cube cross / faces / equirect image; returns the exposure.

        The exposure stored in ``scene.json`` (``envmap_exposure``) is reused so
        that every export of one scene shares one tone mapping, and an edited
        PNG re-imports with the same scale. ``base_dir`` resolves relative
        ``envmap`` paths in ``edits`` (see :meth:`relight`).
        """
        from .envmap import export_envmap

        env = self.environment(edits, base_dir=base_dir)  # builds the relighter, which fixes meta["envmap_exposure"]
        return float(
            export_envmap(env, path, layout=layout, size=size, exposure=self.meta["envmap_exposure"])
        )

    # ---- geometry views -------------------------------------------------------------------------

    def cloud(self, colors: np.ndarray | None = None, *, refined: bool = True):
        """Open3D point cloud (valid pixels, row-major) with normals; ``colors`` (H, W, 3) linear, default the input."""
        from .geometry import depth_to_cloud

        depth, normals = (self.depth, self.normals) if refined else (self.depth_raw, self.normals_raw)
        return depth_to_cloud(
            depth, self.mask, self.intrinsics, self.rgb if colors is None else colors, normals
        )

    def mesh(self, colors: np.ndarray | None = None, *, refined: bool = True):
        """Open3D triangle mesh of the (refined) depth, cut at discontinuities."""
        from .geometry import depth_to_mesh

        depth = self.depth if refined else self.depth_raw
        return depth_to_mesh(depth, self.mask, self.intrinsics, rgb=self.rgb if colors is None else colors)

    # ---- bundle I/O -----------------------------------------------------------------------------

    def save(self, directory) -> Path:
        """Write the bundle atomically: built in a temporary folder, then swapped in for ``directory``.

        ``directory`` may exist only as a previous bundle (it has a
        ``scene.json``) or as an empty folder; anything else raises
        :class:`geo_relight.outputs.OutputExistsError` (a ``ValueError``) and
        nothing is touched. The old bundle stays readable until the new one
        is complete (:func:`geo_relight.outputs.atomic_dir`).
        """
        from . import io
        from .outputs import atomic_dir

        meta = dict(self.meta)
        meta["intrinsics"] = self.intrinsics.to_dict()
        meta["bundle_format"] = BUNDLE_FORMAT
        meta.setdefault("versions", _versions())
        meta["arrays"] = [n for n in ARRAY_NAMES if getattr(self, n) is not None]

        def build(tmp: Path) -> None:
            from .threads import in_parallel

            def envmap():
                self.export_envmap(tmp / "envmap.png")
                meta["envmap_exposure"] = self.meta["envmap_exposure"]

            # independent files, written side by side (PNG encoding and file writes release the GIL)
            jobs = [lambda: io.write_ply(tmp / "cloud.ply", self.cloud())]
            if self.irradiance is not None and self.reflectance is not None:
                jobs.append(envmap)
            jobs += self._preview_jobs(tmp, io)
            for name in ARRAY_NAMES:
                arr = getattr(self, name)
                if arr is not None:
                    jobs.append(lambda name=name, arr=arr: np.save(tmp / f"{name}.npy", arr))
            if self.irradiance is not None:
                jobs.append(lambda: (tmp / "sh.json").write_text(json.dumps(_sh_json(self.irradiance), indent=2)))
            if self.local_irradiance is not None and self.segments is not None:
                jobs.append(lambda: (tmp / "local_sh.json").write_text(json.dumps(_local_sh_json(self), indent=2)))
            in_parallel(lambda job: job(), jobs)
            (tmp / "scene.json").write_text(json.dumps(_jsonable(meta), indent=2))

        target = atomic_dir(directory, build, is_ours=is_bundle, what="geo_relight scene bundle (no scene.json)")
        self.meta = meta
        return target

    def _preview_jobs(self, d: Path, io) -> list:
        """One call per preview PNG of the bundle (each writes its file)."""
        def png(name, image_fn, srgb=True):
            return lambda: io.write_png8(d / name, image_fn(), srgb=srgb)

        jobs = [
            png("color.png", lambda: self.rgb),
            png("normals_raw.png", lambda: normals_to_rgb(self.normals_raw), srgb=False),
            png("normals.png", lambda: normals_to_rgb(self.normals), srgb=False),
            png("normals_compare.png",
                lambda: np.concatenate([normals_to_rgb(self.normals_raw), normals_to_rgb(self.normals)], 1),
                srgb=False),
        ]
        if self.structure is not None:
            jobs.append(png("structure.png", lambda: self.structure))
        if self.reflectance is not None:
            jobs.append(png("reflectance.png", lambda: _display(self.reflectance)))
        for name in ("shading", "shadow", "detail"):
            arr = getattr(self, name)
            if arr is not None:
                jobs.append(png(f"{name}.png", lambda arr=arr, name=name: (
                    _display(arr) if name != "shadow" else np.clip(arr, 0, 1))))
        if self.segments is not None:
            from .segments import labels_to_rgb

            jobs.append(png("segments.png", lambda: labels_to_rgb(self.segments), srgb=False))
        return jobs

    @classmethod
    def load(cls, directory, *, cache: bool = True) -> Scene:
        """Read a bundle written by :meth:`save`; arrays come back bit-identical.

        ``cache`` (default True): the scene's :attr:`relighter` keeps what
        every relight needs and no edit changes (the denoised reflectance,
        each light's cast-shadow visibility) in the bundle's ``cache/``
        folder (:class:`geo_relight.cache.ArrayCache`), read back by later
        processes when its key (settings and input digest) still matches;
        a bundle without it, or one that cannot be written, works the same.
        False: nothing is read from or written to ``cache/``.

        Raises
        ------
        ValueError
            Naming the bundle and the file: no ``scene.json``, a bundle format
            newer than :data:`BUNDLE_FORMAT`, a missing or unreadable array, or
            arrays whose shapes or dtypes disagree with the intrinsics.
        """
        d = Path(directory)
        meta_path = d / "scene.json"
        if not meta_path.is_file():
            raise ValueError(f"{d} is not a geo_relight scene bundle (no scene.json)")
        try:
            meta = json.loads(meta_path.read_text())
            intrinsics = Intrinsics.from_dict(meta["intrinsics"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"bundle {d}: scene.json is not readable ({type(exc).__name__}: {exc})") from None
        fmt = meta.get("bundle_format", 1)  # bundles before the field existed are format 1
        if not isinstance(fmt, int) or fmt < 1 or fmt > BUNDLE_FORMAT:
            raise ValueError(
                f"bundle {d} has format {fmt!r} (written by geo_relight {meta.get('geo_relight', '?')}); this "
                f"geo_relight {__version__} reads formats 1-{BUNDLE_FORMAT}: re-run decompose, or update geo_relight"
            )
        arrays = {}
        for name in ARRAY_NAMES:
            p = d / f"{name}.npy"
            try:
                arrays[name] = np.load(p) if p.is_file() else None
            except (OSError, ValueError, EOFError) as exc:
                raise ValueError(f"bundle {d}: {name}.npy is not readable ({exc})") from None
        for name in ("rgb", "depth_raw", "depth", "mask", "normals_raw", "normals"):
            if arrays[name] is None:
                raise ValueError(f"bundle {d} lacks {name}.npy")
        hw = (intrinsics.height, intrinsics.width)
        for name, arr in arrays.items():
            if arr is None:
                continue
            want = hw + (3,) if name in ("rgb", "normals_raw", "normals", "reflectance") else hw
            kind = {"mask": "b", "segments": "i"}.get(name, "f")
            if arr.shape != want or arr.dtype.kind != kind:
                raise ValueError(
                    f"bundle {d}: {name}.npy is {arr.dtype} {arr.shape}, expected "
                    f"{ {'b': 'bool', 'i': 'int'}.get(kind, 'float')} "
                    f"{want} for the {intrinsics.width}x{intrinsics.height} frame of scene.json"
                )
        if arrays.get("segments") is not None and arrays["segments"].min() < 0:
            raise ValueError(f"bundle {d}: segments.npy must hold labels >= 0")
        irr = None
        if (d / "sh.json").is_file():
            try:
                irr = np.asarray(json.loads((d / "sh.json").read_text())["irradiance"], dtype=np.float64)
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"bundle {d}: sh.json is not readable ({type(exc).__name__}: {exc})") from None
            if irr.ndim != 1 or irr.shape[0] < 9 or not np.all(np.isfinite(irr)):
                raise ValueError(f"bundle {d}: sh.json irradiance must be >= 9 finite numbers, got shape {irr.shape}")
        local = fallback = None
        if (d / "local_sh.json").is_file():
            try:
                segs = json.loads((d / "local_sh.json").read_text())["segments"]
                local = np.asarray([sg["irradiance"] for sg in segs], dtype=np.float64).reshape(-1, 9)
                fallback = np.asarray([bool(sg.get("fallback", False)) for sg in segs], dtype=bool)
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"bundle {d}: local_sh.json is not readable ({type(exc).__name__}: {exc})") from None
            if not np.all(np.isfinite(local)):
                raise ValueError(f"bundle {d}: local_sh.json irradiance must be finite")
            seg = arrays.get("segments")
            if seg is None or int(seg.max()) + 1 != len(local):
                raise ValueError(f"bundle {d}: local_sh.json has {len(local)} segments but segments.npy "
                                 f"{'is missing' if seg is None else f'has {int(seg.max()) + 1}'}")
        scene = cls(intrinsics=intrinsics, irradiance=irr, local_irradiance=local, local_fallback=fallback,
                    meta=meta, **arrays)
        if cache:
            from .cache import ArrayCache

            scene.__dict__["_cache"] = ArrayCache(d)
        return scene


def is_bundle(path) -> bool:
    """Whether ``path`` is a folder written by :meth:`Scene.save` (it holds ``scene.json``)."""
    return (Path(path) / "scene.json").is_file()


def _sh_json(irradiance: np.ndarray) -> dict:
    from .sh import irradiance_to_radiance, order_of

    e = np.asarray(irradiance, dtype=np.float64)
    out = {
        "convention": "real orthonormal SH, index l*l+l+m, no Condon-Shortley phase, camera frame "
        "(x right, y down, z forward); irradiance E_lm of the gray shading, radiance L_lm = E_lm / A_l",
        "order": order_of(e.shape[0]),
        "irradiance": e.tolist(),
    }
    if out["order"] <= 2:
        out["radiance"] = irradiance_to_radiance(e).tolist()
    else:
        out["radiance"] = irradiance_to_radiance(e[:9]).tolist()
    return out


def _local_sh_json(scene: Scene) -> dict:
    from .lighting import local_sh_json

    return local_sh_json(scene.segments, scene.local_irradiance, scene.local_fallback, scene.irradiance,
                         (scene.meta.get("segments") or {}).get("source"))


def _versions() -> dict:
    import platform
    import sys
    from importlib import metadata

    v = {"geo_relight": __version__, "python": platform.python_version(), "numpy": np.__version__}
    for mod, dists in (("scipy", ("scipy",)), ("open3d", ("open3d", "open3d-cpu")),
                       ("cv2", ("opencv-contrib-python-headless",)), ("pyamg", ("pyamg",))):
        if mod in sys.modules:
            v[mod] = getattr(sys.modules[mod], "__version__", None)
            continue
        for dist in dists:  # a module the run did not import is not imported for its version (pyamg: 50 ms)
            try:
                v[mod] = metadata.version(dist)
                break
            except metadata.PackageNotFoundError:  # a missing optional module is only unreported
                continue
    return v


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _config_dict(cfg) -> dict | None:
    if cfg is None:
        return None
    try:
        return asdict(cfg)
    except TypeError:
        return {f.name: getattr(cfg, f.name) for f in fields(cfg)}


def _timed(fn, *args):
    """``(fn(*args), seconds it took)``."""
    t0 = time.perf_counter()
    return fn(*args), time.perf_counter() - t0


def run_pipeline(
    rgb: np.ndarray,
    depth: np.ndarray,
    mask: np.ndarray,
    intrinsics: Intrinsics,
    *,
    config: PipelineConfig | None = None,
    progress: Callable[[str], None] | None = None,
    labels: np.ndarray | None = None,
) -> Scene:
    """Run geometry, depth refinement (§3.1), intrinsic decomposition (§3.2) and lighting (§3.3).

    Parameters
    ----------
    rgb : (H, W, 3) float32 linear
    depth : (H, W) float32 metres, 0 missing
    mask : (H, W) bool
    intrinsics : Intrinsics
    config : PipelineConfig
    progress : callable, optional
        Called with a one-line message as each stage starts and ends.
    labels : (H, W) int, optional
        A user segmentation (e.g. NYU's labels; :func:`geo_relight.segments.load_labels`)
        in place of the automatic one (``config.segments``) for the local
        lighting.

    Returns
    -------
    Scene

    Notes
    -----
    The lighting stage fits the global SH, then (unless ``config.segments``
    is None and no ``labels`` are given) segments the refined cloud
    (:func:`geo_relight.segments.segment_scene`: Open3D RANSAC planes and
    region growing; the paper uses Mask R-CNN, we use geometry because it
    needs no model weights and follows the 3-D structure) and fits one SH per
    segment (:func:`geo_relight.lighting.estimate_local_lighting`).
    """
    from .geometry import estimate_normals, valid_depth
    from .intrinsic import decompose
    from .relight import estimate_lighting

    config = PipelineConfig() if config is None else config
    rgb = np.asarray(rgb, dtype=np.float32)
    depth = np.asarray(depth, dtype=np.float32)
    check_rgbd(rgb, depth, mask, intrinsics)
    mask = np.asarray(mask, dtype=bool) & valid_depth(depth)
    if mask.mean() < MIN_VALID_FRACTION:
        raise ValueError(
            f"only {100 * mask.mean():.2g} % of the depth pixels are valid (need >= {100 * MIN_VALID_FRACTION:g} %): "
            "check the depth file, --depth-scale and --depth-format"
        )
    depth = np.where(mask, depth, 0.0).astype(np.float32)
    timings: dict[str, float] = {}
    say = progress or (lambda msg: None)

    @contextmanager
    def stage(name):
        say(f"{name} ...")
        t0 = time.perf_counter()
        yield
        timings[name] = round(time.perf_counter() - t0, 3)
        say(f"{name} done in {timings[name]:.2f} s")

    with stage("geometry"):
        normals_raw = estimate_normals(depth, mask, intrinsics, config.normals)
    structure = None
    if config.refine is not None:
        from dataclasses import replace

        from .refine import refine_depth

        # the refinement estimates the refined normals itself (side-window planes by default); with
        # output_normals="pca" it uses the pipeline's Open3D settings, the same as normals_raw.npy
        config = replace(
            config,
            refine=replace(config.refine, normal_radius=config.normals.radius, normal_max_nn=config.normals.max_nn),
        )
        with stage("refine"):
            res = refine_depth(rgb, depth, mask, intrinsics, config.refine, normals_raw=normals_raw)
            depth_ref = np.where(mask, res.depth, 0.0).astype(np.float32)
            normals = np.where(mask[..., None], res.normals, 0.0).astype(np.float32)
            structure = np.asarray(res.structure, dtype=np.float32)
    else:
        depth_ref, normals = depth.copy(), normals_raw
    # The lighting stage's geometric steps (the segmentation, the filled points, the local fit's SH basis
    # and blend weights) need only the refined geometry. They start on the background thread once the
    # intrinsic stage's light fit is done: from then on that stage's solve leaves the second core mostly
    # idle (its products are short).
    early: dict = {}
    wants_local = labels is not None or config.segments is not None

    def lighting_geometry():
        """``(points, None)``, or with automatic segments ``(points, (segmentation, its seconds, prepared))``."""
        from .geometry import backproject, fill_depth_holes
        from .lighting import prepare_local_lighting
        from .segments import segment_scene

        points = backproject(fill_depth_holes(depth_ref, mask), intrinsics)
        if labels is not None:
            return points, None
        seg, seg_time = _timed(segment_scene, depth_ref, mask, normals, intrinsics, config.segments)
        return points, (seg, seg_time, prepare_local_lighting(normals, mask, seg.labels, points, config.local,
                                                              fx=intrinsics.fx))

    def start_lighting_geometry():
        from .threads import background, trim_heap

        trim_heap()  # the background thread's arena cannot reuse the main thread's freed pages
        early["geometry"] = background(lighting_geometry)

    with stage("intrinsic"):
        ir = decompose(rgb, depth_ref, mask, normals, intrinsics, config.intrinsic, structure=structure,
                       on_core_free=start_lighting_geometry if wants_local else None)
    segments = local = None
    seg_meta: dict = {}
    with stage("lighting"):
        li = estimate_lighting(ir.shading, normals, mask, config.lighting)
        if wants_local:
            from .lighting import estimate_local_lighting
            from .segments import relabel

            points, auto = early["geometry"].result() if "geometry" in early else lighting_geometry()
            t0 = time.perf_counter()
            if labels is not None:
                lab = np.asarray(labels)
                if lab.shape != depth.shape or lab.dtype.kind not in "iu":
                    raise ValueError(f"labels must be an integer {depth.shape} image, got {lab.dtype} {lab.shape}")
                segments, prepared = relabel(lab), None
                seg_meta = {"source": "user", "time_s": round(time.perf_counter() - t0, 3)}
            else:
                seg, seg_time, prepared = auto
                segments = seg.labels
                seg_meta = {"source": "auto", "planes": int(sum(k == "plane" for k in seg.kinds)),
                            "time_s": round(seg_time, 3)}  # its own time, wherever it ran
            seg_meta["count"] = int(segments.max()) + 1
            t0 = time.perf_counter()
            local = estimate_local_lighting(ir.shading, normals, mask, segments, points, li.irradiance,
                                            config.local, config.lighting, fx=intrinsics.fx, prepared=prepared)
            seg_meta["local_time_s"] = round(time.perf_counter() - t0, 3)
            seg_meta["fallback"] = int(local.fallback.sum())
    meta = {
        "geo_relight": __version__,
        "params": {
            "normals": _config_dict(config.normals),
            "refine": _config_dict(config.refine),
            "intrinsic": _config_dict(config.intrinsic),
            "lighting": _config_dict(config.lighting),
            "segments": _config_dict(config.segments) if labels is None else None,
            "local": _config_dict(config.local) if segments is not None else None,
        },
        "timings_s": timings,
        # each stage's own steps (refine_depth's and decompose's timings): where a stage's time goes
        "step_timings_s": {
            "refine": None if config.refine is None else {k: round(float(v), 3) for k, v in res.timings.items()},
            "intrinsic": {k: round(float(v), 3) for k, v in ir.timings.items()},
        },
        "reconstruction_error": float(ir.reconstruction_error),
        # the lighting fitted for the decomposition's guide (intensities up to the albedo scale)
        "room_light": None if ir.room_light is None else {
            "light_position": [float(v) for v in ir.room_light.light_position],
            "light_intensity": float(ir.room_light.light_intensity),
            "irradiance": [float(v) for v in ir.room_light.irradiance],
            "segments": int(ir.room_light.segments),
            # every light the model selection kept (key light first): kind, position (m) or direction, power
            "lights": [{"kind": lt.kind, "vector": [float(v) for v in lt.vector], "intensity": float(lt.intensity),
                        "aperture": bool(lt.aperture)} for lt in ir.room_light.lights],
        },
        "size": [int(depth.shape[1]), int(depth.shape[0])],
        "segments": seg_meta or None,
        "valid_fraction": float(mask.mean()),
        "versions": _versions(),
    }
    scene = Scene(
        rgb=rgb,
        depth_raw=depth,
        depth=depth_ref,
        mask=mask,
        normals_raw=normals_raw,
        normals=normals,
        intrinsics=intrinsics,
        structure=structure,
        reflectance=np.asarray(ir.reflectance, dtype=np.float32),
        shading=np.asarray(ir.shading, dtype=np.float32),
        shadow=np.asarray(ir.shadow, dtype=np.float32),
        detail=np.asarray(li.detail, dtype=np.float32),
        segments=segments,
        irradiance=np.asarray(li.irradiance, dtype=np.float64),
        local_irradiance=None if local is None else local.irradiance,
        local_fallback=None if local is None else local.fallback,
        meta=meta,
    )
    if local is not None:
        scene.__dict__["_local"] = local
    return scene
