"""One cloud for the shot: memory and time of fusing a long clip, accuracy on ground truth.

    python bench/bench_shot_cloud.py                  # 300 frames at 160x120, voxel 5 cm
    python bench/bench_shot_cloud.py --frames 300 --size 320x240 --voxel 0.02
    python bench/bench_shot_cloud.py --mesh          # the fused mesh too (memory, accuracy)

The clip is the analytic set of synth/moving_set.py seen along a slowly moving camera with exact
predictions, written through the add-on's real path (worker npz → PC2 cache + colours/confidence
→ objects along a keyed camera); then `shot_cloud.fuse_shot` fuses every 4th, 2nd and every
frame of it. Printed:
  - the fusion's memory (numpy and Python allocations, tracemalloc peak) for 75, 150 and 300
    fused frames of the same shot — flat means the voxel grid, not the points, is what is kept —
    beside what keeping every point would take;
  - seconds per fused frame;
  - accuracy (median / 95th percentile distance of fused points to the set) and completeness
    (share of the fused frames' true surface points within one voxel of the cloud).
Goal: peak memory from 75 to 300 fused frames grows < 25 %, while keeping every point grows 4×.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _shot(tmp: Path, truth, frames: int):
    import bpy
    from synth.moving_set import truth_runner
    from synth.tracked_shot import keyed_camera, make_clip
    from unik3d_blender import video as uvideo

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    keyed_camera(scene, truth)
    movie = make_clip(tmp / "plate.mkv", n=frames, w=truth.width, h=truth.height)
    return uvideo.reconstruct_video(str(movie), None, n_frames=frames, cache_dir=tmp / "cache",
                                    runner=truth_runner(truth), scene=scene,
                                    along_camera="Tracked", max_vertices=10**7)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--voxel", type=float, default=0.05)
    ap.add_argument("--mesh", action="store_true", help="also the fused mesh (its memory counts)")
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    from scipy.spatial import cKDTree

    from synth.moving_set import Truth, surface_distance
    from unik3d_blender.video import shot_cloud

    n = args.frames
    # The same path as the tests' 12-frame clip, stretched over n frames.
    k = 12.0 / n
    truth = Truth(n=n, width=w, height=h, f_px=56.0 * w / 64, yaw_deg=2.0 * k,
                  step=(0.12 * k, 0.05 * k, 0.02 * k))
    import bpy
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        summary = _shot(Path(tmp), truth, n)
        print(f"shot: {n} frames {w}x{h} along a keyed camera, built in "
              f"{time.perf_counter() - t0:.1f} s")
        rows = []
        for every in (4, 2, 1):
            tracemalloc.start()
            t1 = time.perf_counter()
            out = shot_cloud.fuse_shot(summary["meta"], bpy.context.scene, every=every,
                                       voxel=args.voxel, mesh=args.mesh)
            dt = time.perf_counter() - t1
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            frames = out["frames"]
            rows.append((frames, peak))
            all_points = frames * w * h * (3 * 4 + 3 + 2)
            print(f"every {every} ({frames:3d} frames fused): {out['voxels']:7d} voxels, "
                  f"{out['points']:7d} kept, peak {peak / 2**20:6.1f} MB (keeping every point: "
                  f"{all_points / 2**20:6.1f} MB), {1000 * dt / frames:5.1f} ms/frame"
                  + (f"; mesh {len(out['mesh'].data.polygons)} faces at {out['mesh_voxel']:.3f} m"
                     if out["mesh"] is not None else ""))
            if every == 1:
                pos = out["fused"].positions[out["kept"]]
                acc = surface_distance(pos)
                seen = np.concatenate([truth.world_points(v) for v in range(1, n + 1, 10)])
                near, _ = cKDTree(pos).query(seen)
                if out["mesh"] is not None:
                    co = np.zeros(len(out["mesh"].data.vertices) * 3)
                    out["mesh"].data.vertices.foreach_get("co", co)
                    macc = surface_distance(co.reshape(-1, 3))
                    mnear, _ = cKDTree(co.reshape(-1, 3)).query(seen)
                    mv = out["mesh_voxel"]
                    print(f"ground truth mesh: accuracy median {1000 * np.median(macc):.2f} mm, 95th pct "
                          f"{1000 * np.percentile(macc, 95):.2f} mm; completeness within one mesh voxel "
                          f"({100 * mv:.1f} cm): {100 * np.mean(mnear < mv):.1f} %")
                print(f"ground truth: accuracy median {1000 * np.median(acc):.2f} mm, 95th pct "
                      f"{1000 * np.percentile(acc, 95):.2f} mm; completeness within "
                      f"{100 * args.voxel:.0f} cm: {100 * np.mean(near < args.voxel):.1f} %")
            bpy.data.objects.remove(out["object"])
            if out["mesh"] is not None:
                bpy.data.objects.remove(out["mesh"])
            del out
        growth = rows[-1][1] / rows[0][1] - 1
        print(f"peak memory {rows[0][0]} -> {rows[-1][0]} frames fused: {100 * growth:+.1f} % "
              "(goal < 25 %)")


if __name__ == "__main__":
    main()
