"""Speed / memory benchmark: ViT-S, 640x480 input, resolution level 9, 2 torch threads, CPU.

For each precision asked for (default: exact, then fast), a fresh process loads the weights,
runs one warm-up `Predictor.predict` and then `--repeats` timed ones, and reports the median wall
and CPU seconds (`time.process_time`, all threads), every run, the peak RSS of that process and
the machine's load average while it ran. The fixture weights are written by another process, so
their generation never counts. Only figures measured here and now are printed: wall times from
another machine, or from a busy one, do not compare (the load average says how busy this one was).

    python bench/bench_model.py [--repeats 5] [--weights model.safetensors] [--precision exact,fast]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

from fixture import fixture_weights  # noqa: E402  (bench/fixture.py, beside this script)


def measure(weights: str, repeats: int, threads: int, precision: str) -> dict:
    import numpy as np
    import torch
    torch.set_num_threads(threads)
    sys.path.insert(0, str(ROOT))
    import model
    t0 = time.perf_counter()
    pred = model.load(weights, device="cpu", precision=precision)
    load_s = time.perf_counter() - t0
    image = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    t0 = time.perf_counter()
    pred.predict(image, resolution_level=9)                      # warm-up
    warm_s = time.perf_counter() - t0
    times, cpu, load = [], [], [os.getloadavg()[0]]
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = pred.predict(image, resolution_level=9)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        load.append(os.getloadavg()[0])
    rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"median_s": float(np.median(times)), "times_s": times, "load_s": load_s, "warm_s": warm_s,
            "median_cpu_s": float(np.median(cpu)), "cpu_s": cpu, "loadavg": load,
            "peak_rss_gb": rss_kb * 1024 / 1e9, "net_hw": [int(v) for v in out["net_hw"]],
            "threads": threads, "precision": pred.precision, "note": pred.precision_plan.note}


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{cpu}, {os.cpu_count()} CPUs"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", help="ViT-S checkpoint (default: the fixture weights, tests/fixture_weights.py)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--precision", default="exact,fast", help="comma list of exact, fast")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(measure(args.weights, args.repeats, args.threads, args.precision)))
        return 0
    wanted = [p.strip() for p in args.precision.split(",") if p.strip()]
    if not wanted or any(p not in ("exact", "fast") for p in wanted):
        print(f"error: --precision {args.precision!r}: expected a comma list of exact, fast", file=sys.stderr)
        return 2
    print(f"machine: {machine()}; {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    with tempfile.TemporaryDirectory() as tmp:
        weights = args.weights or str(fixture_weights(Path(tmp) / "model.safetensors"))
        for precision in wanted:
            # The worker's own default (model/threads.py), unless the caller set one.
            env = {**os.environ, "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "PASSIVE")}
            res = subprocess.run([sys.executable, __file__, "--child", "--weights", weights,
                                  "--repeats", str(args.repeats), "--threads", str(args.threads),
                                  "--precision", precision], check=True, capture_output=True, text=True,
                                 env=env)
            r = json.loads(res.stdout.strip().splitlines()[-1])
            runs = ", ".join(f"{t:.2f}" for t in r["times_s"])
            print(f"\n{precision}: ViT-S 640x480 level 9 (net {r['net_hw'][0]}x{r['net_hw'][1]}), "
                  f"{r['threads']} threads, OMP_WAIT_POLICY {env['OMP_WAIT_POLICY']}, runs as {r['precision']}"
                  + (f"\n  {r['note']}" if r["note"] else ""))
            print(f"  wall  median {r['median_s']:.3f} s, best {min(r['times_s']):.3f} s (runs: {runs})")
            print(f"  CPU   median {r['median_cpu_s']:.2f} s per run (all threads; "
                  f"runs: {', '.join(f'{t:.2f}' for t in r['cpu_s'])})")
            print(f"  peak RSS {r['peak_rss_gb']:.3f} GB (goal <= 1.0 GB); model load {r['load_s']:.2f} s, "
                  f"warm-up run {r['warm_s']:.2f} s")
            print(f"  load average {min(r['loadavg']):.1f}-{max(r['loadavg']):.1f} on {os.cpu_count()} CPUs "
                  "(above ~0.3 other work shared the cores: the wall times are then upper bounds)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
