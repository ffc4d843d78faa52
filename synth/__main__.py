"""CLI: python -m synth --out DIR --count N --seed S [--size WxH] [--groups ...]"""
from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m synth",
                                     description="Render synthetic RGB + ground-truth rays/distance/depth.")
    parser.add_argument("--out", required=True, help="dataset folder (created)")
    parser.add_argument("--count", type=int, required=True, help="number of samples")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (sample i is fixed by seed and i)")
    parser.add_argument("--start", type=int, default=0, help="index of the first sample (to extend a set)")
    parser.add_argument("--size", default="160x120", help="WIDTHxHEIGHT (panoramas use WIDTHx(WIDTH/2))")
    parser.add_argument("--groups", default="pinhole,fisheye,pano", help="camera groups, comma-separated")
    parser.add_argument("--lens", default=None, help="force one fisheye type, e.g. FISHEYE_EQUISOLID")
    parser.add_argument("--tilt", type=float, default=None, metavar="DEG",
                        help="draw pitch and roll uniformly within ±DEG (default: mostly level poses)")
    parser.add_argument("--threads", type=int, default=0, help="Cycles threads (0 = all cores)")
    args = parser.parse_args(argv)
    from unik3d_blender.errors import AddonError
    try:
        from . import cameras
        from .generate import generate, parse_groups, parse_size
        if args.lens is not None and args.lens not in cameras.FISHEYE_TYPES:
            raise AddonError(f"--lens {args.lens!r}: choose from {','.join(cameras.FISHEYE_TYPES)}")
        generate(args.out, args.count, args.seed, parse_size(args.size), parse_groups(args.groups),
                 start=args.start, threads=args.threads, lens=args.lens,
                 tilt_deg=args.tilt)
    except AddonError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
