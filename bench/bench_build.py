"""Speed of the add-on's own work, printed (no asserts).

1. Building a 1000×1000 mesh plus a 1 M-point cloud from a prediction (goal ≤ 0.5 s).
2. The overhead of the whole pipeline over model time for a 1 MP image (goal ≤ 10 %): wall time of
   a `ReconstructJob` (worker start excluded, weights already loaded) minus the model time, over
   the model time. The model time is measured alone, by a bare predict request to the same worker
   just before (its "network" stage: preprocessing, network, upsampling), so that Blender work
   done while the network runs (prebuild.py) counts as overhead whenever it slows the network
   down (on a CPU-only machine it competes for the cores). Needs model/ and weights: --weights
   W, else the fixture weights (tests/fixture_weights.py).

Run: python bench/bench_build.py [--weights W | --arch vits|vitb|vitl] [--skip-pipeline] [--runs N]
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import bpy  # noqa: E402

from unik3d_blender import mesh, points, reconstruct  # noqa: E402
from unik3d_blender.prediction import Prediction  # noqa: E402
from fixture import fixture_weights  # noqa: E402  (bench/fixture.py, beside this script)


def synthetic(h: int, w: int) -> Prediction:
    f = w / (2 * math.tan(math.radians(35)))
    u, v = np.meshgrid(np.arange(w, dtype=np.float32) + 0.5, np.arange(h, dtype=np.float32) + 0.5)
    rays = np.stack([(u - w / 2) / f, (v - h / 2) / f, np.ones_like(u)], -1)
    dist = 2.0 + np.sin(u / 50.0) + (u > w / 2)          # smooth, with a depth jump
    img = np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8)
    return Prediction.from_rays(rays, dist, image=img)


class _Fit:
    kind, residual_deg = "PERSP", 0.0

    def apply(self, cam, scene=None):
        cam.lens = 36.0


def bench_build(repeats: int = 3) -> None:
    pred = synthetic(1000, 1000)
    best = {}
    for _ in range(repeats):
        bpy.ops.wm.read_homefile(use_empty=True)
        t0, c0 = time.perf_counter(), time.process_time()
        obj = mesh.build_mesh_object(pred, "bench mesh", step=1)
        t1, c1 = time.perf_counter(), time.process_time()
        pts = points.build_points_object(pred, "bench points", step=1)
        t2, c2 = time.perf_counter(), time.process_time()
        for key, value in (("mesh", t1 - t0), ("points", t2 - t1), ("both", t2 - t0),
                           ("cpu", c2 - c0)):
            best[key] = min(best.get(key, 1e9), value)
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = float("nan")
    print(f"machine: {os.cpu_count()} CPUs, load average {load:.1f} (wall times inflate when loaded)")
    print(f"build 1000x1000 mesh ({len(obj.data.vertices):,} vertices, {len(obj.data.polygons):,} "
          f"triangles): {best['mesh']:.3f} s")
    print(f"build 1M-point cloud ({len(pts.data.points):,} points): {best['points']:.3f} s")
    verdict = lambda t: "OK" if t <= 0.5 else "OVER"  # noqa: E731
    print(f"mesh + points: {best['both']:.3f} s wall ({verdict(best['both'])}), {best['cpu']:.3f} s CPU "
          f"({verdict(best['cpu'])}); goal <= 0.5 s")
    full = {}
    for _ in range(repeats):
        bpy.ops.wm.read_homefile(use_empty=True)
        t0, c0 = time.perf_counter(), time.process_time()
        reconstruct.build_from_prediction(pred, "bench", ("mesh", "points"))
        t1, c1 = time.perf_counter(), time.process_time()
        full["wall"] = min(full.get("wall", 1e9), t1 - t0)
        full["cpu"] = min(full.get("cpu", 1e9), c1 - c0)
    print(f"build_from_prediction mesh + points (arrays in parallel threads, photo packed, materials, "
          f"rig): {full['wall']:.3f} s wall, {full['cpu']:.3f} s CPU (all threads)")
    bpy.ops.wm.read_homefile(use_empty=True)
    t0 = time.perf_counter()
    reconstruct.build_from_prediction(pred, "bench", fit=_Fit())
    print(f"full build_from_prediction with a camera (fit excluded): {time.perf_counter() - t0:.3f} s")
    from unik3d_blender.camera_fit import fit_camera
    t0 = time.perf_counter()
    fit_camera(pred.rays)
    print(f"fit_camera on the 1 MP ray field: {time.perf_counter() - t0:.3f} s")


def bench_pipeline(weights: str | None, level: int, runs: int = 2, arch: str = "vits") -> None:
    from PIL import Image

    from unik3d_blender import worker_client
    tmp = Path(tempfile.mkdtemp(prefix="unik3d_bench_"))
    if weights is None:
        weights = str(fixture_weights(ROOT / "out" / "weights" / f"fixture_{arch}.safetensors", arch))
        print(f"pipeline: fixture weights {weights} (untrained; same compute as real {arch} weights)")
    photo = tmp / "photo_1mp.png"
    Image.open(ROOT / "samples" / "room.jpg").convert("RGB").resize((1155, 866), Image.BICUBIC).save(photo)
    warm = tmp / "warm.png"
    Image.open(ROOT / "samples" / "room.jpg").convert("RGB").resize((64, 48)).save(warm)
    try:
        bpy.ops.wm.read_homefile(use_empty=True)
        t0 = time.perf_counter()
        reconstruct.reconstruct_image(str(warm), weights=weights, resolution_level=level)
        print(f"pipeline: worker start + weight load + tiny image: {time.perf_counter() - t0:.1f} s (not counted)")
        ratios, totals, alones = [], [], []
        for run in range(runs):
            stamps: dict[str, float] = {}

            def progress(stage: str, fraction: float, stamps: dict = stamps) -> None:
                stamps.setdefault(f"{stage}:{fraction:g}", time.perf_counter())

            alone: dict[str, float] = {}

            def on_event(msg: dict, alone: dict = alone) -> None:
                if msg.get("event") == "progress":
                    alone.setdefault(f"{msg.get('stage')}:{msg.get('fraction', 0):g}", time.perf_counter())

            worker = worker_client.get_worker()
            worker.request({"cmd": "predict", "image": str(photo), "resolution_level": level,
                            "out": str(tmp / "alone.npz")}, on_event=on_event)
            model_alone = alone["network:1"] - alone["network:0"]
            bpy.ops.wm.read_homefile(use_empty=True)
            job = reconstruct.ReconstructJob(str(photo), weights=weights, resolution_level=level,
                                             progress=progress)
            t0 = time.perf_counter()
            made = job.run()
            total = time.perf_counter() - t0
            network = stamps["network:1"] - stamps["network:0"]
            worker_seconds = float(job.predict_reply.get("seconds", float("nan")))
            n_mesh = len(made["mesh"].data.vertices)
            overhead = total - model_alone
            ratios.append(overhead / model_alone)
            totals.append(total)
            alones.append(model_alone)
            numpy_phase = stamps["build:0"] - stamps["write:1"]
            blender_phase = stamps["build:1"] - stamps["build:0"]
            print(f"pipeline run {run + 1}, 1 MP ({1155 * 866:,} px, level {level}): total {total:.2f} s, "
                  f"model time alone {model_alone:.2f} s; in the job: network {network:.2f} s (with "
                  f"{job.timings.get('prebuild', 0.0):.2f} s of prebuild beside it), worker request "
                  f"{worker_seconds:.2f} s (decode + network + npz), build after it "
                  f"{job.timings['build']:.2f} s incl. camera fit ({n_mesh:,} mesh vertices; npz read + "
                  f"fit + arrays {numpy_phase:.2f} s, Blender data {blender_phase:.2f} s) -> overhead "
                  f"{overhead:.2f} s = {100 * overhead / model_alone:.1f} %")
        # The model time alone varies by ±10 % between runs here, so the headline figure compares
        # medians rather than picking the luckiest run.
        median = (float(np.median(totals)) - float(np.median(alones))) / float(np.median(alones))
        print(f"pipeline overhead over model time: median {100 * median:.1f} % (median total "
              f"{np.median(totals):.2f} s vs median model time {np.median(alones):.2f} s; per run "
              f"{min(ratios) * 100:.1f}-{max(ratios) * 100:.1f} %) of {runs} runs (goal <= 10 %) -> "
              f"{'OK' if median <= 0.10 else 'OVER'}")
    finally:
        worker_client.shutdown_all()
        import shutil
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None)
    ap.add_argument("--resolution-level", type=int, default=9)
    ap.add_argument("--skip-pipeline", action="store_true")
    ap.add_argument("--skip-build", action="store_true")
    ap.add_argument("--runs", type=int, default=2, help="timed 1 MP pipeline runs")
    ap.add_argument("--arch", default="vits", choices=("vits", "vitb", "vitl"),
                    help="fixture weights' architecture when no --weights (the model time grows with it)")
    a = ap.parse_args()
    if not a.skip_build:
        bench_build()
    if not a.skip_pipeline:
        bench_pipeline(a.weights, a.resolution_level, a.runs, a.arch)
