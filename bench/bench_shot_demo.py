"""A shot in world space with the demo model's own predictions, against ground truth.

    python bench/bench_shot_demo.py [--frames 12] [--size 96x72] [--resolution-level 0]

The analytic set (synth/moving_set.py) is rendered with Cycles along its known camera path; the
bundled demo model reconstructs the clip through the real worker, along the keyed true camera.
Printed, each beside the same figure for exact (ground-truth) predictions:
  - Scale Solve to Metres: the clip is solved by Blender's own solver from exact markers (as in
    tests/test_shot_scale.py); the factor recovered from the predictions vs the true one;
  - flicker: the spread over frames of the per-frame scale error (median log ratio of predicted
    to true distance), stabilise off and scale;
  - the fused cloud (every frame, 5 cm voxels): accuracy (distance of its points to the set) and
    completeness (share of the true surface seen within 10 cm of the cloud).
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _scale_errors(truth, pc2_path, grid) -> np.ndarray:
    from unik3d_blender.video import pc2
    _, data = pc2.read(pc2_path)
    out = []
    for i in range(len(data)):
        ref = np.linalg.norm(grid.positions(truth.prediction(i + 1)["points"]), axis=1)
        got = np.linalg.norm(np.asarray(data[i], np.float64), axis=1)
        ok = (got > 0) & np.isfinite(got)
        out.append(np.median(np.log(got[ok] / ref[ok])))
    return np.array(out)


def _measure(name: str, truth, movie: str, tmp: Path, runner, level: int) -> None:
    import bpy
    from synth.tracked_shot import keyed_camera, solved_clip, solver_camera
    from synth.moving_set import surface_distance
    from unik3d_blender import video as uvideo
    from unik3d_blender.errors import AddonError
    from unik3d_blender.video import clip_scale, shot_cloud, shot_stabilise
    from unik3d_blender.video.grid import Grid
    from scipy.spatial import cKDTree

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    keyed_camera(scene, truth)
    summary = uvideo.reconstruct_video(movie, None, n_frames=truth.n, cache_dir=tmp / name,
                                       runner=runner, python=sys.executable, scene=scene,
                                       along_camera="Tracked", resolution_level=level,
                                       max_vertices=10**7)
    grid = Grid(truth.width, truth.height, 1)
    # Scale Solve to Metres on a clip of the same footage solved by Blender.
    clip = solved_clip(Path(movie), truth)
    cam = solver_camera(scene, clip, scale=1.0)
    frames = range(1, truth.n + 1)
    centres = []
    for f in frames:
        scene.frame_set(f)
        centres.append(np.array(cam.matrix_world.translation))
    centres = np.array(centres)
    true_c = np.array([truth.camera_matrix(f)[:3, 3] for f in frames])
    expected = float(np.median(np.linalg.norm(true_c[1:] - true_c[0], axis=1)
                               / np.linalg.norm(centres[1:] - centres[0], axis=1)))
    try:
        rep = clip_scale.scale_solve(clip, scene, summary["meta"], apply=False,
                                     max_spread=float("inf"))
        verdict = "" if rep["spread"] <= 0.15 else " (the operator would refuse: spread > 15 %)"
        print(f"[{name}] scale solve: factor {rep['factor']:.4f} vs true {expected:.4f} "
              f"({100 * (rep['factor'] / expected - 1):+.2f} %), spread ±{100 * rep['spread']:.1f} % "
              f"over {rep['tracks']} tracks{verdict}")
    except AddonError as exc:
        print(f"[{name}] scale solve refused: {exc}")
    # Flicker, off and scale (stabilised on a copy of the same cache).
    off = _scale_errors(truth, summary["cache"], grid)
    copy = tmp / f"{name}_stab.pc2"
    shutil.copy(summary["cache"], copy)
    shutil.copy(Path(summary["cache"]).with_suffix(".attrs"), copy.with_suffix(".attrs"))
    from unik3d_blender.video import shot as shot_mod
    meta = shot_mod.load_meta(summary["meta"])
    shot_stabilise.stabilise_cache(copy, grid, meta["records"], summary["objects"]["rig"], scene)
    on = _scale_errors(truth, copy, grid)
    print(f"[{name}] flicker (std of per-frame log scale error): off {off.std():.4f}, "
          f"scale {on.std():.4f}; mean scale error off {100 * np.expm1(off.mean()):+.1f} %, "
          f"scale {100 * np.expm1(on.mean()):+.1f} %")
    out = shot_cloud.fuse_shot(summary["meta"], scene, every=1, voxel=0.05)
    pos = out["fused"].positions[out["kept"]]
    acc = surface_distance(pos)
    seen = np.concatenate([truth.world_points(v) for v in frames])
    near, _ = cKDTree(pos).query(seen)
    print(f"[{name}] fused cloud: {out['points']} points ({out['dropped']} voxels dropped); "
          f"accuracy median {100 * np.median(acc):.2f} cm, 90th pct {100 * np.percentile(acc, 90):.2f} cm; "
          f"completeness within 10 cm {100 * np.mean(near < 0.10):.1f} %")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--size", default="96x72")
    ap.add_argument("--resolution-level", type=int, default=0)
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    from synth.moving_set import Truth, render_clip, truth_runner
    truth = Truth(n=args.frames, width=w, height=h, f_px=56.0 * w / 64,
                  yaw_deg=2.0 * 12 / args.frames,
                  step=tuple(s * 12 / args.frames for s in (0.12, 0.05, 0.02)))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        movie = render_clip(truth, str(tmp / "set.mkv"))
        _measure("ground truth", truth, movie, tmp, truth_runner(truth), args.resolution_level)
        _measure("demo model", truth, movie, tmp, None, args.resolution_level)
    from unik3d_blender.worker import client as worker_client
    worker_client.shutdown_all()


if __name__ == "__main__":
    main()
