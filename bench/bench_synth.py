"""Synthetic-data throughput: samples/hour at 160×120 in one Blender session (goal ≥ 1,000/hour on
the 2-core dev machine). Usage: python bench/bench_synth.py [--count 30] [--size 160x120]"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--count", type=int, default=30)
    parser.add_argument("--size", default="160x120")
    parser.add_argument("--seed", type=int, default=1234)
    args = parser.parse_args()
    from synth import cameras, writer
    from synth.generate import Session, parse_size

    size = parse_size(args.size)
    t0 = time.perf_counter()
    session = Session()
    startup = time.perf_counter() - t0
    per_group: dict[str, list[float]] = {}
    with tempfile.TemporaryDirectory() as out:
        t1 = time.perf_counter()
        for i in range(args.count):
            group = cameras.GROUPS[i % 3]
            ts = time.perf_counter()
            arrays, info = session.sample(args.seed, i, group, size)
            writer.write_sample(Path(out), info["id"], arrays, info)
            per_group.setdefault(group, []).append(time.perf_counter() - ts)
        loop = time.perf_counter() - t1
    print(f"session start-up {startup:.2f} s")
    for group, times in per_group.items():
        print(f"{group:8s} {len(times):3d} samples, {sum(times) / len(times):.2f} s/sample")
    print(f"{args.count} samples at {args.size} in {loop:.1f} s: {args.count / loop * 3600:.0f} samples/hour "
          f"({args.count / (loop + startup) * 3600:.0f} with start-up)")


if __name__ == "__main__":
    main()
