"""The bundled demo model's temporal figures on a few generated clips: per-frame scale error and
its spread (flicker) without and with `scale` stabilisation, and the fused cloud against the
ground-truth scene (python -m training.evaluate --clips).

Usage: python bench/bench_clip_eval.py [--count 4] [--frames 8] [--size 96x72] [--seed 100]
                                       [--level 0] [--layout room] [--threads 1] [--keep DIR]
"""
from __future__ import annotations

import argparse
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--count", type=int, default=4)
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--size", default="96x72")
    parser.add_argument("--seed", type=int, default=100)
    parser.add_argument("--level", type=int, default=0, help="resolution level of the model")
    parser.add_argument("--layout", default=None, help="room or outdoor (default: drawn per clip)")
    parser.add_argument("--threads", type=int, default=1, help="Cycles threads")
    parser.add_argument("--weights", default="default")
    parser.add_argument("--keep", help="write the clip set here (kept) instead of a temporary folder")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.keep or Path(tmp) / "clips")
        synth = [sys.executable, "-m", "synth", "clips", "--out", str(out), "--count", str(args.count),
                 "--seed", str(args.seed), "--frames", str(args.frames), "--size", args.size,
                 "--threads", str(args.threads)] + (["--layout", args.layout] if args.layout else [])
        t0 = time.perf_counter()
        subprocess.run(synth, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
        t1 = time.perf_counter()
        run = subprocess.run([sys.executable, "-m", "training.evaluate", "--weights", args.weights, "--clips",
                              str(out), "--resolution-level", str(args.level), "--quiet"],
                             cwd=ROOT, capture_output=True, text=True)
        t2 = time.perf_counter()
        print(run.stdout, end="")
        if run.returncode:
            print(run.stderr, file=sys.stderr)
            return run.returncode
    print(f"{args.count} clips × {args.frames} frames at {args.size}, seed {args.seed}: rendered in {t1 - t0:.1f} s, "
          f"evaluated in {t2 - t1:.1f} s on {platform.node()} ({platform.processor() or platform.machine()}), "
          f"{time.strftime('%Y-%m-%d %H:%M')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
