"""Several photos in one run against one run per photo, printed (no asserts).

N photos (generated, W×H) reconstructed with the default outputs, three ways, interleaved over
--runs rounds in this one process:

- `separate`: `reconstruct_image` per photo, each with a worker of its own (started, weights
  loaded), as N command lines would (less Blender's own start);
- `warm`: `reconstruct_image` per photo with the worker and weights already loaded: the cost of
  the photos alone, one after another;
- `batch`: `reconstruct_images` of all N from a cold start: one worker, one load, and each
  photo's build overlapping the next photo's network;
- `warm batch`: the same with the worker already loaded (against `warm`: the overlap alone).

Needs model/ and torch: --weights W, else the bundled demo model.

Run: python bench/bench_batch.py [--count 4] [--size 640x480] [--level 5] [--runs 2] [--weights W]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _photos(folder: Path, count: int, width: int, height: int) -> list[str]:
    from PIL import Image
    u, v = np.meshgrid(np.linspace(0, 1, width), np.linspace(0, 1, height))
    out = []
    for k in range(count):
        rng = np.random.default_rng(k)
        base = np.stack([u * 255, v * 255, (u + v + k / count) % 1 * 255], -1)
        noise = rng.normal(0, 12, base.shape)
        path = folder / f"photo_{k:02d}.jpg"
        Image.fromarray(np.clip(base + noise, 0, 255).astype(np.uint8)).save(path, quality=92)
        out.append(str(path))
    return out


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--count", type=int, default=4)
    parser.add_argument("--size", default="640x480")
    parser.add_argument("--level", type=int, default=5)
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument("--weights", default=None)
    args = parser.parse_args()
    width, height = (int(x) for x in args.size.lower().split("x"))

    import bpy

    import unik3d_blender as u
    from unik3d_blender.worker import client
    options = dict(weights=args.weights, python=sys.executable, resolution_level=args.level)
    times: dict[str, list[float]] = {"separate": [], "batch": [], "warm": [], "warm batch": []}
    with tempfile.TemporaryDirectory() as tmp:
        photos = _photos(Path(tmp), args.count, width, height)

        def separate() -> None:
            for photo in photos:
                client.shutdown_all()
                u.reconstruct_image(photo, **options)

        def warm() -> None:
            for photo in photos:
                u.reconstruct_image(photo, **options)

        def batch() -> None:
            client.shutdown_all()
            u.reconstruct_images(photos, **options)

        def warm_batch() -> None:
            u.reconstruct_images(photos, **options)

        bpy.ops.wm.read_homefile(use_empty=True)
        u.reconstruct_image(photos[0], **options)          # imports and caches, not measured
        for _ in range(args.runs):
            for name, body in (("separate", separate), ("batch", batch), ("warm", warm),
                               ("warm batch", warm_batch)):
                if name.startswith("warm"):
                    u.reconstruct_image(photos[0], **options)   # the worker up and loaded first
                bpy.ops.wm.read_homefile(use_empty=True)
                t = time.perf_counter()
                body()
                times[name].append(time.perf_counter() - t)
        client.shutdown_all()

    print(f"{args.count} photos of {width}×{height}, resolution level {args.level}, "
          f"{args.weights or 'bundled demo model'}, {args.runs} interleaved rounds (median):")
    for name, values in times.items():
        total = statistics.median(values)
        print(f"  {name:10s} {total:7.2f} s   {total / args.count:6.2f} s per photo")
    sep, bat, wrm, wbat = (statistics.median(times[k]) for k in ("separate", "batch", "warm", "warm batch"))
    print(f"  cold: the batch saves {sep - bat:.2f} s over separate runs ({(sep - bat) / sep:.0%})")
    print(f"  warm: the batch saves {wrm - wbat:+.2f} s over one photo after another "
          f"({(wrm - wbat) / wrm:+.0%}: each build overlapping the next photo's network)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
