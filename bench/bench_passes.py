"""Writing the compositing passes and the scene export, timed on this machine (no asserts).

1. Passes EXR (`handoff/passes.py` + `handoff/exr.py`) of a 1 MP and a 12 MP (4000×3000)
   prediction of a room-like scene (a pinhole; planes and a sphere, so the normals and the ZIP
   coder see edges): seconds and file size, float32 and half.
2. The scene export of a 1 MP reconstruction (default density: mesh, cloud, camera) to .usdc,
   .usda and .abc: seconds and sizes.

Run: python bench/bench_passes.py [--sizes 1mp,12mp] [--skip-scene]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SIZES = {"1mp": (1155, 866), "12mp": (4000, 3000)}


def room(width: int, height: int) -> dict:
    """Unit rays of a 60° pinhole and the distances to a box room 4 m deep with a ball."""
    f = 0.5 * width / np.tan(np.radians(30.0))
    u, v = np.meshgrid(np.arange(width, dtype=np.float32) + 0.5, np.arange(height, dtype=np.float32) + 0.5)
    rays = np.stack([(u - width / 2) / f, (v - height / 2) / f, np.ones_like(u)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    with np.errstate(divide="ignore"):
        walls = np.minimum.reduce([np.where(rays[..., 2] > 0, 4.0 / rays[..., 2], np.inf),
                                   np.where(np.abs(rays[..., 0]) > 0, 2.0 / np.abs(rays[..., 0]), np.inf),
                                   np.where(np.abs(rays[..., 1]) > 0, 1.5 / np.abs(rays[..., 1]), np.inf)])
    c = np.array([0.4, 0.3, 2.5], np.float32)
    b = rays @ c
    disc = b ** 2 - (c @ c - 0.49)
    hit = disc > 0
    dist = np.where(hit, np.minimum(walls, b - np.sqrt(np.where(hit, disc, 0))), walls).astype(np.float32)
    image = (np.clip(rays * 0.5 + 0.5, 0, 1) * 255).astype(np.uint8)
    return {"rays": rays.astype(np.float32), "distance": dist, "image": image}


def bench_passes(sizes: list[str], folder: str) -> None:
    from unik3d_blender.handoff import passes
    from unik3d_blender.lens.stmap import Pinhole
    print("passes EXR (R G B A Z distance P N confidence), ZIP")
    for key in sizes:
        w, h = SIZES[key]
        arrays = room(w, h)
        points = arrays["rays"] * arrays["distance"][..., None]
        conf = np.zeros((h, w), np.float32)
        f = 0.5 * w / np.tan(np.radians(30.0))
        frame = passes.Frame(np.eye(4), w, h, Pinhole(f, f, w / 2, h / 2, w, h))
        for half in (False, True):
            path = os.path.join(folder, f"{key}_{'half' if half else 'float'}.exr")
            t = time.perf_counter()
            passes.write(path, passes.array_rows(points, conf, arrays["image"]), frame, half=half)
            dt = time.perf_counter() - t
            mb = os.path.getsize(path) / 1e6
            print(f"  {key} {w}×{h} {'half ' if half else 'float'}: {dt:6.2f} s, {mb:7.1f} MB "
                  f"({mb * 1e6 / (w * h * 13):.2f} bytes per channel value)")


def bench_scene(folder: str) -> None:
    import bpy

    from unik3d_blender.handoff.scene import export_scene
    from unik3d_blender.pipeline.build import build_from_prediction
    from unik3d_blender.prediction import Prediction
    w, h = SIZES["1mp"]
    arrays = room(w, h)
    bpy.ops.wm.read_homefile(use_empty=True)
    made = build_from_prediction(Prediction.from_rays(arrays["rays"], arrays["distance"], image=arrays["image"]),
                                 "room", exact_rig="never")
    print(f"scene export of a {w}×{h} reconstruction (mesh {len(made['mesh'].data.vertices):,} vertices, "
          f"cloud {len(made['points'].data.points) if made['points'].type == 'POINTCLOUD' else 0:,} points)")
    for ext in (".usdc", ".usda", ".abc"):
        path = os.path.join(folder, "room" + ext)
        t = time.perf_counter()
        export_scene(path, made["collection"])
        print(f"  {ext:6s}: {time.perf_counter() - t:6.2f} s, {os.path.getsize(path) / 1e6:7.1f} MB")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1mp,12mp")
    parser.add_argument("--skip-scene", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="unik3d_bench_passes_") as folder:
        bench_passes([s for s in args.sizes.split(",") if s], folder)
        if not args.skip_scene:
            bench_scene(folder)
    return 0


if __name__ == "__main__":
    sys.exit(main())
