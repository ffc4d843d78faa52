"""Training throughput: optimizer steps per second of `training.train` for an architecture, training
size and batch, on random in-memory samples (data pipeline included), and the peak RSS.

    python bench/bench_train.py [--arch vitt] [--size 224x168] [--batch 4] [--steps 20]
                                [--device cpu|cuda] [--amp] [--threads 2]

Use it to size a run: hours = steps / (steps/s) / 3600.
"""
from __future__ import annotations

import argparse
import resource
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from training.train import TrainConfig, train  # noqa: E402
from training.train_data import SampleSet, parse_sizes  # noqa: E402


def random_samples(hw: tuple[int, int], count: int = 8) -> SampleSet:
    rng = np.random.default_rng(0)
    h, w = hw
    f = 0.6 * w
    uu, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([(uu - w / 2) / f, (vv - h / 2) / f, np.ones_like(uu)], -1).astype(np.float32)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    return SampleSet.from_samples([
        {"image": rng.integers(0, 256, (h, w, 3), dtype=np.uint8), "rays": rays,
         "distance": rng.uniform(1, 10, (h, w)).astype(np.float32), "mask": np.ones((h, w), bool),
         "name": f"random{i}"} for i in range(count)])


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--arch", default="vitt")
    p.add_argument("--size", default="224x168")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--device", default="cpu")
    p.add_argument("--amp", action="store_true")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    h, w = parse_sizes(args.size)[0]
    with tempfile.TemporaryDirectory() as tmp:
        cfg = TrainConfig(out=tmp, arch=args.arch, steps=args.steps, batch=args.batch, size=args.size,
                          device=args.device, amp=args.amp, threads=args.threads, warmup=2,
                          log_every=max(1, args.steps // 2), save_every=10 ** 9)
        result = train(cfg, random_samples((int(h * 1.2), int(w * 1.2))), log=lambda s: None)
    # The second half of the run (the first logged window includes start-up).
    rate = result["history"][-1]["steps_per_s"]
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"{args.arch} {args.size} batch {args.batch} on {args.device}{' amp' if args.amp else ''}, "
          f"{args.threads} threads: {rate:.2f} steps/s ({1 / rate:.2f} s/step), peak RSS {rss:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
