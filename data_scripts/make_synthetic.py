"""Render a synthetic room scene with ground truth and write it to a folder.

Example::

    python data_scripts/make_synthetic.py --seed 0 --size 640x480 --out data/synthetic/seed0

Writes ``color.png`` (dim 8-bit sRGB capture), ``depth.png`` (16-bit millimetres,
0 = hole), ``intrinsics.json`` (Open3D PinholeCameraIntrinsic) and ``gt.npz``
(true depth, normals, albedo, shading, SH lighting, ...); see
:func:`geo_relight.synthetic.save_scene`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT in pixels, e.g. 640x480, got {text!r}") from None
    return w, h


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0, help="random seed of the scene (default 0)")
    ap.add_argument("--size", type=_size, default=(640, 480), help="image size WIDTHxHEIGHT in pixels")
    ap.add_argument("--out", type=Path, required=True,
                    help="output folder (an earlier synthetic scene folder is replaced; anything else is refused)")
    ap.add_argument("--family", default="point", help="lighting: point, sun, two_lights or lamp_wall (default point)")
    ap.add_argument("--bright", action="store_true", help="normal exposure instead of a dim capture")
    ap.add_argument("--untextured", action="store_true", help="piecewise-constant albedo only")
    ap.add_argument("--no-noise", action="store_true", help="no sensor noise, no depth noise or holes")
    args = ap.parse_args(argv)

    from geo_relight.outputs import atomic_dir, check_output_dir
    from geo_relight.synthetic import make_room_scene, save_scene

    def ours(p: Path) -> bool:  # what save_scene writes
        return (p / "gt.npz").is_file() and (p / "intrinsics.json").is_file()

    try:
        check_output_dir(args.out, ours, "synthetic scene folder")  # before the rendering, not after
        scene = make_room_scene(args.seed, *args.size, family=args.family, dim=not args.bright,
                                textured=not args.untextured, noise=not args.no_noise)
        atomic_dir(args.out, lambda tmp: save_scene(scene, tmp), is_ours=ours, what="synthetic scene folder")
    except (ValueError, OSError) as exc:
        print(f"make_synthetic: error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {args.out} (seed {args.seed}, {args.size[0]}x{args.size[1]}, exposure {scene.exposure:.4f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
