"""Fast-vs-exact error on trained weights: the bundled demo model on a synthetic evaluation set.

    python -m synth --out /tmp/eval99 --count 60 --seed 99 --size 160x120
    python bench/bench_precision.py --data /tmp/eval99 [--weights W] [--limit N]

Runs every sample in exact (fp32) and fast precision and prints the deviation of fast from
exact (ray angle mean / p99 in degrees, distance relative error median / p99, intrinsics) and the
paper's metrics (`training.evaluate`) of both, side by side. On a CPU without native bf16 the fast
path is run anyway, through torch's emulated bf16 (`--emulate`, on by default there): the bf16
rounding of the weights and activations is the same as on AMX / AVX-512-BF16 hardware (only the
fp32 accumulation order differs), so the error figures carry over; its time does not.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def ray_angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0))).ravel()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a `python -m synth` folder (seed 99 is held out)")
    ap.add_argument("--weights", default=None, help="checkpoint (default: the bundled demo model)")
    ap.add_argument("--resolution-level", type=int, default=9)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--kernels", choices=("auto", "torch", "onednn-bf16"), default="auto",
                    help="fast mode's CPU kernels: what this CPU would pick (auto), torch's own (the "
                         "AMX path) or the oneDNN bf16 ones (the AVX512-BF16 path); see model/precision.py")
    args = ap.parse_args()

    import torch
    torch.set_num_threads(args.threads)
    import model
    from model import precision
    from training import evaluate, metrics
    from training.dataset import SynthDataset

    feature = precision.native_cpu_bf16()
    pred = model.load(args.weights)
    exact_plan = precision.plan(pred.device, "exact")
    fast_plan = precision.plan(pred.device, "fast", cpu_bf16=lambda: feature or "emulated")
    if args.kernels != "auto":
        fast_plan = dataclasses.replace(fast_plan, kernels=args.kernels)
    dataset = SynthDataset(args.data)
    count = min(args.limit or len(dataset), len(dataset))
    samples = [dataset[k] for k in range(count)]

    outputs: dict[str, list[dict]] = {"exact": [], "fast": []}
    seconds = {"exact": 0.0, "fast": 0.0}

    def predictor_for(name: str, plan):
        def predict(sample):
            pred.precision_plan = plan
            t0 = time.process_time()
            out = pred.predict(sample["image"], resolution_level=args.resolution_level)
            seconds[name] += time.process_time() - t0
            outputs[name].append(out)
            return out
        return predict

    results = {}
    for name, plan in (("exact", exact_plan), ("fast", fast_plan)):
        rows, _ = evaluate.evaluate(predictor_for(name, plan), samples, name)
        results[name] = metrics.aggregate(rows)
    pred.precision_plan = exact_plan

    angles = np.concatenate([ray_angles_deg(f["rays"], e["rays"])
                             for f, e in zip(outputs["fast"], outputs["exact"])])
    rel = np.concatenate([(np.abs(f["distance"] - e["distance"]) / e["distance"]).ravel()
                          for f, e in zip(outputs["fast"], outputs["exact"])])
    fov = np.array([np.degrees(np.abs(f["intrinsics"][:2] - e["intrinsics"][:2])).max()
                    for f, e in zip(outputs["fast"], outputs["exact"])])
    net = outputs["exact"][0]["net_hw"]
    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo")
                   if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    print(f"{Path(pred.source).parent.name or pred.source} ({pred.arch.name}) on {args.data}: {count} samples, "
          f"level {args.resolution_level} (first net size {net[0]}x{net[1]}), {args.threads} threads")
    print(f"machine: {cpu}, {os.cpu_count()} CPUs; native bf16: {feature or 'none'}"
          + ("" if feature else " (fast run through emulated bf16: same rounding, slower)")
          + f"; fast kernels: {fast_plan.kernels}; {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    print("fast vs exact:")
    print(f"  ray angle     mean {angles.mean():.4f} deg, p99 {np.percentile(angles, 99):.4f} deg, "
          f"max {angles.max():.4f} deg")
    print(f"  distance      relative error median {np.median(rel):.5f}, p99 {np.percentile(rel, 99):.5f}, "
          f"max {rel.max():.4f}")
    print(f"  FoV (h, v)    largest difference per image: median {np.median(fov):.4f} deg, "
          f"max {fov.max():.4f} deg")
    print(f"  CPU time      exact {seconds['exact']:.1f} s, fast {seconds['fast']:.1f} s "
          f"({'native' if feature else 'emulated, not a speed figure'})")
    print("paper's metrics (group means), exact and fast:")
    print(evaluate.format_table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
