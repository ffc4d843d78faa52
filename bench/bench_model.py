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


def work_gflop(pred, image) -> dict:
    """GFLOP of one predict by kind (torch's FLOP counter, with a formula for the CPU flash
    attention kernel, which it does not count: 2·b·h·n_q·n_k·(d_qk + d_v))."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode, register_flop_formula
    op = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu
    try:
        @register_flop_formula(op)
        def _attention(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs):
            b, h, n_q, d = query_shape
            return 2 * b * h * n_q * key_shape[-2] * (d + value_shape[-1])
    except RuntimeError:  # a newer torch counts it already
        pass
    with FlopCounterMode(display=False) as counter:
        pred.predict(image, resolution_level=9)
    counts = {str(k).split(".")[-1]: v / 1e9 for k, v in counter.get_flop_counts()["Global"].items()}
    return {"total": sum(counts.values()), **counts}


def gemm_gflops(repeats: int = 7, n: int = 2048) -> float:
    """This CPU's fp32 matrix-multiply rate at the current thread count (median of `repeats`)."""
    import numpy as np
    import torch
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        torch.mm(a, b)
        times.append(time.perf_counter() - t0)
    return 2 * n ** 3 / float(np.median(times)) / 1e9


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
    # After the timed runs (the counter slows a run down): the work, and what GEMM reaches here.
    gemm = gemm_gflops()
    work = work_gflop(pred, image) if precision == "exact" else None
    return {"median_s": float(np.median(times)), "times_s": times, "load_s": load_s, "warm_s": warm_s,
            "median_cpu_s": float(np.median(cpu)), "cpu_s": cpu, "loadavg": load,
            "peak_rss_gb": rss_kb * 1024 / 1e9, "net_hw": [int(v) for v in out["net_hw"]],
            "threads": threads, "precision": pred.precision, "note": pred.precision_plan.note,
            "work_gflop": work, "gemm_gflops": gemm}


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
            if r["work_gflop"]:
                w = r["work_gflop"]
                kinds = ", ".join(f"{k} {v:.0f}" for k, v in sorted(w.items(), key=lambda kv: -kv[1])
                                  if k != "total" and v >= 1)
                rate = w["total"] / r["median_s"]
                print(f"  work {w['total']:.0f} GFLOP a run ({kinds}): {rate:.0f} GFLOP/s at the median run;"
                      f" fp32 GEMM (2048², {r['threads']} threads) reaches {r['gemm_gflops']:.0f} GFLOP/s here,"
                      f" so this work takes at least {w['total'] / r['gemm_gflops']:.2f} s at that rate"
                      f" ({100 * rate / r['gemm_gflops']:.0f} % of it reached)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
