"""`python -m model --weights W --image I --out O.npz [--ply O.ply] ...`: one image → one .npz.
`python -m model frames VIDEO --frames A-B --out DIR ...`: video frames → one .npz each
(model/frames_cli.py).

Exit status, as for every command line of this project: 0 success; 2 bad input or usage (one
line `error: ...` on stderr, and no output file: results are written to a temporary file beside
the target and renamed at the end); 130 interrupted; 1 an unexpected failure (a bug or the
environment; UNIK3D_DEBUG=1 shows its traceback).
"""
from __future__ import annotations

import argparse
import os
import sys
from typing import Sequence

from .errors import UniK3DError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line instead of argparse's usage + message
        sys.stderr.write(f"error: {message} (see python -m model --help)\n")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m model",
                description="UniK3D: metric 3D points, rays and depth for one image, any camera.")
    p.add_argument("--weights", default=None,
                   help="a .safetensors file, a Hugging Face snapshot folder, a .bin/.pth state dict "
                        "or a hub id such as lpiccinelli/unik3d-vits (default: the bundled model)")
    p.add_argument("--image", required=True, help="the input image (any Pillow format, or a .npy H×W×3 uint8)")
    p.add_argument("--camera", default=None,
                   help='a camera JSON file {"name": ..., "params": [...]} (Pinhole, OPENCV, '
                        "Fisheye624, MEI, EUCM, Spherical) in input-image pixels")
    p.add_argument("--rays", default=None, help="a .npy (H, W, 3) ray map at the input size")
    p.add_argument("--resolution-level", default="9",
                   help="0..9 picks the network resolution band (official scripts: 9)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or mps (default cpu)")
    p.add_argument("--precision", default="exact", choices=("exact", "fast"),
                   help="exact (fp32, default) or fast: bf16 on CPUs with AMX / AVX-512-BF16, fp16 "
                        "on CUDA and MPS; runs exact, with a note, where the hardware lacks it")
    p.add_argument("--allow-network", action="store_true",
                   help="allow downloading a hub id's weights into the Hugging Face cache")
    p.add_argument("--out", required=True, help="the output .npz")
    p.add_argument("--ply", default=None, help="also write a binary PLY point cloud (OpenCV frame)")
    return p


def run(args: argparse.Namespace) -> None:
    from . import runner
    # Cheap checks first, so a typo is reported before the weights are read.
    weights = args.weights if args.weights and os.path.isfile(args.weights) else None
    runner.check_outputs(args.out, args.ply, args.image,
                         {"--camera": args.camera, "--rays": args.rays, "--weights": weights})
    level = runner.check_level(args.resolution_level, whole_band=False)
    from .images import load_image
    image = load_image(args.image)
    camera = runner.load_camera(args.camera)
    try:
        from . import predictor
    except ImportError as exc:
        missing = getattr(exc, "name", None) or str(exc)
        raise UniK3DError(f"{missing} is not installed for {sys.executable}") from None
    pred = predictor.load(args.weights, device=args.device, allow_network=args.allow_network,
                          precision=args.precision)
    rays = runner.load_rays(args.rays, image.shape[:2])
    runner.predict_to_files(pred, image, args.out, camera=camera, rays=rays,
                            resolution_level=level, ply=args.ply)
    if pred.demo:  # after success, so that a failure stays one line
        sys.stderr.write("note: used the bundled DEMO model (small, trained on synthetic scenes "
                         "only; its camera estimate is not reliable); for real photos pass "
                         "--weights with an official UniK3D checkpoint (non-commercial licence)\n")


def main(argv: Sequence[str] | None = None) -> int:
    from .threads import passive_openmp_waits
    passive_openmp_waits()   # before torch loads
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["frames"]:   # video frames → per-frame files (a farm node's Infer task)
        from .frames_cli import main as frames_main
        return frames_main(argv[1:])
    args = build_parser().parse_args(argv)
    from .exit_status import exit_status
    return exit_status(lambda: run(args), interrupted=_interrupted_line(args.out))


def _stamp(path: str) -> int | None:
    try:
        return os.stat(path).st_mtime_ns
    except (OSError, ValueError, TypeError):
        return None


def _interrupted_line(out: str):
    """What a Ctrl-C says: the outputs are renamed into place all together
    (runner.write_outputs), so a new --out means every output was written in full."""
    before = _stamp(out)

    def line() -> str:
        after = _stamp(out)
        if after is not None and after != before:
            return "interrupted after every output had been written (they are complete)"
        return "interrupted; nothing written"

    return line


if __name__ == "__main__":
    code = main()
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # the run has ended and said how
    sys.exit(code)
