"""Speed / memory benchmark: ViT-S, 640x480 input, resolution level 9, 2 torch threads, CPU fp32.

Prints the median seconds of `Predictor.predict` and the peak RSS of the process that loaded
and ran the model (the fixture weights are written by a separate process, so their generation
does not count). The official implementation takes 4.26 s and 1.28 GB for exactly this;
the goal is <= 0.8x that time and <= 1.0 GB.

    python bench/bench_model.py [--repeats 5] [--weights model.safetensors]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

from fixture import fixture_weights  # noqa: E402  (bench/fixture.py, beside this script)


def measure(weights: str, repeats: int, threads: int) -> dict:
    import numpy as np
    import torch
    torch.set_num_threads(threads)
    sys.path.insert(0, str(ROOT))
    import model
    t0 = time.perf_counter()
    pred = model.load(weights, device="cpu")
    load_s = time.perf_counter() - t0
    image = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    pred.predict(image, resolution_level=9)                      # warm-up
    times, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = pred.predict(image, resolution_level=9)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"median_s": sorted(times)[len(times) // 2], "times_s": times, "load_s": load_s,
            "median_cpu_s": sorted(cpu)[len(cpu) // 2], "loadavg": os.getloadavg()[0],
            "peak_rss_gb": rss_kb * 1024 / 1e9, "net_hw": [int(v) for v in out["net_hw"]],
            "threads": threads}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", help="ViT-S checkpoint (default: the fixture weights, tests/fixture_weights.py)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(measure(args.weights, args.repeats, args.threads)))
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        weights = args.weights
        if weights is None:
            weights = str(fixture_weights(Path(tmp) / "model.safetensors"))
        res = subprocess.run([sys.executable, __file__, "--child", "--weights", weights,
                              "--repeats", str(args.repeats), "--threads", str(args.threads)],
                             check=True, capture_output=True, text=True)
    r = json.loads(res.stdout.strip().splitlines()[-1])
    print(f"ViT-S 640x480 level 9 (net {r['net_hw'][0]}x{r['net_hw'][1]}), {r['threads']} threads, CPU fp32")
    print(f"median {r['median_s']:.3f} s, best {min(r['times_s']):.3f} s  "
          f"(runs: {', '.join(f'{t:.2f}' for t in r['times_s'])}; "
          f"goal <= {0.8 * 4.26:.2f} s, official 4.26 s)")
    print(f"peak RSS {r['peak_rss_gb']:.3f} GB  (goal <= 1.0 GB, official 1.28 GB)")
    print(f"process CPU time per run {r['median_cpu_s']:.2f} s (all threads); "
          f"machine load average {r['loadavg']:.1f} on {os.cpu_count()} CPUs "
          f"(wall times are only comparable on an idle machine)")
    print(f"model load {r['load_s']:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
