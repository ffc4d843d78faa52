"""CLI: python -m synth --out DIR --count N --seed S [--size WxH] [--groups ...]            (samples)
       python -m synth clips --out DIR --count N --seed S [--frames 8] [--size 96x72]
                             [--groups pinhole,fisheye] [--layout room|outdoor]            (clips)"""
from __future__ import annotations

import argparse
import sys


def _common(parser: argparse.ArgumentParser, what: str, size: str, groups: str) -> None:
    """The options samples and clips share; `what` names the unit (sample, clip)."""
    parser.add_argument("--out", required=True, help="folder (created)")
    parser.add_argument("--count", type=int, required=True, help=f"number of {what}s")
    parser.add_argument("--seed", type=int, default=0, help=f"set seed ({what} i is fixed by seed and i)")
    parser.add_argument("--start", type=int, default=0, help=f"index of the first {what} (to extend a set)")
    parser.add_argument("--size", default=size, help="WIDTHxHEIGHT")
    parser.add_argument("--groups", default=groups, help="camera groups, comma-separated")
    parser.add_argument("--lens", default=None, help="force one fisheye type, e.g. FISHEYE_EQUISOLID")
    parser.add_argument("--threads", type=int, default=0, help="Cycles threads (0 = all cores)")


def _check_lens(lens: str | None) -> None:
    from unik3d_blender.errors import AddonError

    from . import cameras
    if lens is not None and lens not in cameras.FISHEYE_TYPES:
        raise AddonError(f"--lens {lens!r}: choose from {','.join(cameras.FISHEYE_TYPES)}")


def clips_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m synth clips",
                                     description="Render short clips through a moving camera, with per-frame "
                                                 "ground truth, the camera path and a lossless movie.")
    _common(parser, "clip", "96x72", "pinhole,fisheye")
    parser.add_argument("--frames", type=int, default=8, help="frames per clip")
    parser.add_argument("--layout", choices=("room", "outdoor"), default=None,
                        help="pin the scene layout (default: drawn per clip, 60 %% rooms)")
    args = parser.parse_args(argv)
    from unik3d_blender.errors import AddonError
    try:
        _check_lens(args.lens)
        from .generate import parse_size
        size = parse_size(args.size)
        groups = tuple(g.strip() for g in args.groups.split(",") if g.strip())
        from .clips import generate_clips
        generate_clips(args.out, args.count, args.seed, size, groups, frames=args.frames, start=args.start,
                       threads=args.threads, lens=args.lens, layout=args.layout)
    except AddonError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["clips"]:
        return clips_main(argv[1:])
    parser = argparse.ArgumentParser(prog="python -m synth",
                                     description="Render synthetic RGB + ground-truth rays/distance/depth.")
    _common(parser, "sample", "160x120", "pinhole,fisheye,pano")  # panoramas: WIDTHx(WIDTH/2)
    parser.add_argument("--tilt", type=float, default=None, metavar="DEG",
                        help="draw pitch and roll uniformly within ±DEG (default: mostly level poses)")
    args = parser.parse_args(argv)
    from unik3d_blender.errors import AddonError
    try:
        _check_lens(args.lens)
        from .generate import generate, parse_groups, parse_size
        generate(args.out, args.count, args.seed, parse_size(args.size), parse_groups(args.groups),
                 start=args.start, threads=args.threads, lens=args.lens,
                 tilt_deg=args.tilt)
    except AddonError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
