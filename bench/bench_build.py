"""Speed of the add-on's own work and the size of what it writes, printed (no asserts).

1. `--sizes` (default 1mp,12mp): a photo of 1155×866 and 4000×3000 (a phone's 12 MP) built with
   the default outputs and density, as after the network: the prediction comes from known rays
   (a lens no parametric camera reproduces, so the exact rig is built) on the network grid,
   resized to the photo's size the official way (`ray_grid.upsample_rays`, checked against
   `model.preprocess` in tests); what the worker sends of it (`runner.sample_arrays`, in this
   process) is written and read back; the photo is a JPEG packed as the file. Prints the time
   per stage after the network (samples written and read, camera fit, mesh and cloud arrays,
   Blender data) and the saved .blend's size, the part of it each datablock takes.
   Goals: ≤ 1.5 s after the network for 12 MP, ≤ 0.3 s per million vertices + points, ≤ 60 MB.
2. Building a 1000×1000 mesh plus a 1 M-point cloud from a prediction (goal ≤ 0.5 s).
3. The overhead of the whole pipeline over model time for a 1 MP image (goal ≤ 10 %): wall time of
   a `ReconstructJob` (worker start excluded, weights already loaded) minus the model time, over
   the model time. The model time is measured alone, by a bare predict request to the same worker
   just before (its "network" stage: preprocessing, network, upsampling), so that Blender work
   done while the network runs (prebuild.py) counts as overhead whenever it slows the network
   down (on a CPU-only machine it competes for the cores). Needs model/ and weights: --weights
   W, else the fixture weights (tests/fixture_weights.py).

4. `--worker` (default 12mp): after the network, through the real worker, for a synthetic photo
   of that size (the sample photo resized, a JPEG): the time from the network's end to the
   built objects, per stage — the worker's validity check and reply, its `sample` (gather +
   write), the add-on's read, the build's numpy and Blender steps — for the job as it runs
   (only the pixels the build reads travel, pipeline/transfer.py) and, interleaved in the same
   worker, as it ran before (every full-size array written, read back, built from); then the
   command line itself on that photo, its own progress lines' `network 100%` → `built`.
   Weights: --weights W, else the bundled demo model (the network's speed does not matter here).
   Goal: ≤ 1.5 s after the network for 12 MP.

Run: python bench/bench_build.py [--sizes 1mp,12mp] [--weights W | --arch vits|vitb|vitl]
     [--skip-pipeline] [--skip-build] [--runs N] [--worker 12mp] [--worker-runs N]
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import bpy  # noqa: E402

from unik3d_blender.lens import camera_fit, ray_grid  # noqa: E402
from unik3d_blender.geometry import mesh, points  # noqa: E402
from unik3d_blender.pipeline import reconstruct, transfer  # noqa: E402
from unik3d_blender.pipeline.options import ReconstructOptions  # noqa: E402
from unik3d_blender.pipeline.prebuild import prebuild  # noqa: E402
from unik3d_blender.prediction import Prediction  # noqa: E402
from fixture import fixture_weights  # noqa: E402  (bench/fixture.py, beside this script)
from model import runner  # noqa: E402  (numpy only: the worker's sampler)


def synthetic(h: int, w: int) -> Prediction:
    f = w / (2 * math.tan(math.radians(35)))
    u, v = np.meshgrid(np.arange(w, dtype=np.float32) + 0.5, np.arange(h, dtype=np.float32) + 0.5)
    rays = np.stack([(u - w / 2) / f, (v - h / 2) / f, np.ones_like(u)], -1)
    dist = 2.0 + np.sin(u / 50.0) + (u > w / 2)          # smooth, with a depth jump
    img = np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8)
    return Prediction.from_rays(rays, dist, image=img)


SIZES = {"1mp": (866, 1155), "12mp": (3000, 4000)}


def network_plan(h: int, w: int, level: int = 9) -> tuple[tuple[int, int, int, int], tuple[int, int]]:
    """Paddings and network size the official preprocessing gives a photo (model/preprocess.py's
    arithmetic with the ViT defaults, repeated here so that this bench never imports torch)."""
    ratio = w / h
    target = min(2.5, max(0.5, ratio))
    pads = (0, 0, 0, 0)
    hp, wp = h, w
    if ratio > target:
        hp = round(w / target)
        top = (hp - h) // 2
        pads = (0, 0, top, hp - h - top)
    elif ratio < target:
        wp = round(h * target)
        left = (wp - w) // 2
        pads = (left, wp - w - left, 0, 0)
    lo, hi = 200_000 + level * 40_000, 200_000 + (level + 1) * 40_000
    f = (min(hi, max(lo, hp * wp)) / (hp * wp)) ** 0.5
    return pads, (math.ceil(round(hp * f) / 14) * 14, math.ceil(round(wp * f) / 14) * 14)


def lens_prediction(h: int, w: int, folder: Path) -> tuple[Path, Path]:
    """(npz, jpeg) of a photo of h × w: network-grid rays of a 70° lens with a lopsided warp no
    Blender camera follows, resized to full size the official way; smooth distances with a jump."""
    from PIL import Image
    pads, (hn, wn) = network_plan(h, w)
    hp, wp = ray_grid.padded_size(h, w, pads)
    u, v = np.meshgrid((np.arange(wn) + 0.5) / wn * wp, (np.arange(hn) + 0.5) / hn * hp)
    f = wp / (2 * math.tan(math.radians(35)))
    x, y = (u - wp / 2) / f, (v - hp / 2) / f
    net = np.stack([x * (1 + 0.08 * (x * x + y * y) + 0.03 * x), y, np.ones_like(x)], -1)
    net = (net / np.linalg.norm(net, axis=-1, keepdims=True)).astype(np.float32)
    rays = ray_grid.upsample_rays(net, pads, h, w)
    cols = np.arange(w, dtype=np.float32)[None, :]
    rows = np.arange(h, dtype=np.float32)[:, None]
    dist = (2.0 + 0.3 * np.sin(cols / (w / 20)) + 0.2 * rows / h + (cols > w / 2)).astype(np.float32)
    photo = Image.open(ROOT / "samples" / "room.jpg").convert("RGB").resize((w, h), Image.BICUBIC)
    jpeg = folder / f"photo_{w}x{h}.jpg"
    photo.save(jpeg, quality=90)
    pred = Prediction.from_rays(rays, dist, image=np.asarray(photo), net_rays=net, paddings=pads)
    npz = folder / f"pred_{w}x{h}.npz"
    pred.save(npz)
    return npz, jpeg


def _blend_parts() -> dict[str, int]:
    """Bytes each big datablock puts into the saved file (packed files, mesh and cloud data)."""
    parts: dict[str, int] = {}
    for img in bpy.data.images:
        if img.packed_file is not None:
            parts[f"image {img.name!r}"] = img.packed_file.size
    return parts


def bench_sizes(names: list[str], folder: Path, repeats: int = 3) -> None:
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = float("nan")
    print(f"machine: {os.cpu_count()} CPUs, load average {load:.1f} (wall times inflate when loaded)")
    for key in names:
        h, w = SIZES[key]
        npz, jpeg = lens_prediction(h, w, folder)
        m_step, p_step = mesh.auto_step(h, w), points.auto_step(h, w)
        # Best of `repeats` for every timing: the machine is shared, and the least disturbed run
        # is the closest to what the code itself costs.
        best: dict[str, float] = {}

        def keep(name: str, seconds: float, best: dict = best) -> None:
            best[name] = min(best.get(name, math.inf), seconds)

        whole = {k: v for k, v in np.load(npz).items()}   # the worker's arrays
        sample = folder / f"sample_{key}.npz"
        for _ in range(repeats):
            bpy.ops.wm.read_homefile(use_empty=True)
            # What the worker sends (its gather and write, here in this process) and the read.
            t0 = time.perf_counter()
            req = transfer.sample_request(h, w, ReconstructOptions(), str(sample), have_image=True)
            runner.write_outputs(runner.sample_arrays(whole, req["grids"], req["full"], req["median"]), sample)
            t1 = time.perf_counter()
            pred = transfer.load_sample(str(sample), req, image=whole["image"])
            keep("sample", t1 - t0)
            keep("load", time.perf_counter() - t1)
            # Alone (inside the build the three run side by side in threads).
            t0 = time.perf_counter()
            fit = camera_fit.fit_camera(pred.ray_field())
            keep("fit", time.perf_counter() - t0)
            t0 = time.perf_counter()
            mesh.grid_geometry(pred, m_step, False)
            keep("mesh", time.perf_counter() - t0)
            t0 = time.perf_counter()
            points.cloud_arrays(pred, p_step, False)
            keep("cloud", time.perf_counter() - t0)
            # What the job builds while the network runs (prebuild.py), then the build after it.
            t0 = time.perf_counter()
            pre = prebuild(pred.image, "bench", reconstruct.OUTPUTS, image_file=str(jpeg))
            keep("pre", time.perf_counter() - t0)
            stamps: dict[str, float] = {}

            def progress(stage: str, fraction: float, stamps: dict = stamps) -> None:
                stamps[f"{stage}:{fraction:g}"] = time.perf_counter()

            t0, c0 = time.perf_counter(), time.process_time()
            made = reconstruct.build_from_prediction(pred, "bench", reconstruct.OUTPUTS, prebuilt=pre,
                                                     progress=progress, ray_map_dir=folder / key)
            t1 = time.perf_counter()
            if t1 - t0 < best.get("build", math.inf):
                best["cpu"] = time.process_time() - c0
                best["numpy"] = stamps["build:0"] - t0
                best["camera"] = stamps["build:0.2"] - stamps["build:0"]
                best["points"] = stamps["build:0.6"] - stamps["build:0.2"]
                best["meshdata"] = stamps["build:1"] - stamps["build:0.6"]
            keep("build", t1 - t0)
        t_load, t_build = best["sample"] + best["load"], best["build"]
        blend = folder / f"{key}.blend"
        t0 = time.perf_counter()
        bpy.ops.wm.save_as_mainfile(filepath=str(blend))
        t_save = time.perf_counter() - t0
        size = blend.stat().st_size
        nv = len(made["mesh"].data.vertices)
        npts = len(made["points"].data.points) if hasattr(made["points"].data, "points") else 0
        after = t_load + t_build
        print(f"{key}: {w}x{h} photo ({jpeg.stat().st_size / 1e6:.1f} MB JPEG), network grid "
              f"{pred.net_rays.shape[1]}x{pred.net_rays.shape[0]}, mesh step {m_step} ({nv:,} vertices), "
              f"points step {p_step} ({npts:,} points), camera {fit.kind} off by {fit.residual_deg:.3f}° "
              f"-> exact rig {bool(made['camera']['unik3d_exact_rig'])}")
        print(f"  after the network (best of {repeats}): the samples written {best['sample']:.2f} s "
              f"({sample.stat().st_size / 1e6:.0f} MB of the prediction's {npz.stat().st_size / 1e6:.0f} MB), "
              f"read {best['load']:.2f} s + build {t_build:.2f} s "
              f"= {after:.2f} s ({best['cpu']:.2f} s CPU in the build, all threads); "
              f"{after / ((nv + npts) / 1e6):.2f} s per million vertices + points")
        print(f"  build stages: numpy (fit + mesh + cloud arrays in threads) {best['numpy']:.2f} s, "
              f"Blender data: camera + exact rig {best['camera']:.2f} s, points {best['points']:.2f} s, "
              f"mesh {best['meshdata']:.2f} s")
        print(f"  alone: camera fit {best['fit']:.2f} s, mesh arrays {best['mesh']:.2f} s, cloud arrays "
              f"{best['cloud']:.2f} s; prebuild while the network runs {best['pre']:.2f} s (not counted)")
        parts = ", ".join(f"{k} {v / 1e6:.1f} MB" for k, v in _blend_parts().items())
        print(f"  .blend {size / 1e6:.1f} MB (saved in {t_save:.2f} s); packed: {parts}")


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
    from unik3d_blender.lens.camera_fit import fit_camera
    t0 = time.perf_counter()
    fit_camera(pred.rays)
    print(f"fit_camera on the 1 MP ray field: {time.perf_counter() - t0:.3f} s")


def bench_pipeline(weights: str | None, level: int, runs: int = 2, arch: str = "vits") -> None:
    from PIL import Image

    from unik3d_blender.worker import client as worker_client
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


def _timeline(stamps: dict[str, float]) -> Callable[[str, float], None]:
    def progress(stage: str, fraction: float) -> None:
        stamps.setdefault(f"{stage}:{fraction:g}", time.perf_counter())
    return progress


def _photo(size: str, folder: Path) -> Path:
    from PIL import Image
    h, w = SIZES[size]
    path = folder / f"photo_{size}.jpg"
    Image.open(ROOT / "samples" / "room.jpg").convert("RGB").resize((w, h), Image.BICUBIC).save(path, quality=90)
    return path


def _sampled_run(photo: Path, weights: str | None, level: int) -> dict[str, float]:
    """The job as it runs: the worker holds its prediction and sends the pixels the build reads."""
    stamps: dict[str, float] = {}
    bpy.ops.wm.read_homefile(use_empty=True)
    job = reconstruct.ReconstructJob(str(photo), weights=weights, resolution_level=level,
                                     progress=_timeline(stamps))
    job.run()
    end = time.perf_counter()
    net = stamps["network:1"]
    return {"after": end - net, "reply": stamps["write:0"] - net,
            "worker": stamps["write:1"] - stamps["write:0"], "read": job.timings["read"],
            "numpy": stamps["build:0"] - stamps["write:1"] - job.timings["read"],
            "blender": stamps["build:1"] - stamps["build:0"], "end": end - stamps["build:1"],
            "mb": job.sample_reply["bytes"] / 1e6}


def _full_run(photo: Path, weights: str | None, level: int, folder: Path) -> dict[str, float]:
    """As it ran before: every full-size array written by the worker, read back, built from
    (with the same head start, made here untimed where the job makes it while the network runs)."""
    from unik3d_blender.worker import client as worker_client
    stamps: dict[str, float] = {}

    def on_event(msg: dict) -> None:
        if msg.get("event") == "progress":
            stamps.setdefault(f"{msg.get('stage')}:{msg.get('fraction', 0):g}", time.perf_counter())

    bpy.ops.wm.read_homefile(use_empty=True)
    worker = worker_client.get_worker(None)
    npz, decoded = folder / "full.npz", folder / "decoded.npy"
    worker.request({"cmd": "predict", "image": str(photo), "resolution_level": level, "out": str(npz),
                    "decoded": str(decoded)}, on_event=on_event)
    replied = time.perf_counter()
    pre = prebuild(np.load(decoded), "full", reconstruct.OUTPUTS, image_file=str(photo))
    t0 = time.perf_counter()
    pred = Prediction.load(npz)
    t1 = time.perf_counter()
    build: dict[str, float] = {}
    reconstruct.build_from_prediction(pred, "full", reconstruct.OUTPUTS, prebuilt=pre,
                                      progress=_timeline(build))
    t2 = time.perf_counter()
    net = stamps["network:1"]
    return {"after": (replied - net) + (t2 - t0), "reply": replied - stamps["write:1"],
            "worker": stamps["write:1"] - stamps["write:0"], "read": t1 - t0,
            "numpy": build["build:0"] - t1, "blender": build["build:1"] - build["build:0"],
            "end": t2 - build["build:1"], "mb": npz.stat().st_size / 1e6}


def _cli_after_network(photo: Path, weights: str | None, level: int, folder: Path) -> tuple[float, str]:
    """`network 100%` → `built …` as the command line's own progress lines print them."""
    import re
    import subprocess
    cmd = [sys.executable, "-m", "unik3d_blender", str(photo), "-o", str(folder / "cli.blend"),
           "--python", sys.executable, "--resolution-level", str(level)]
    if weights:
        cmd += ["--weights", weights]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-2000:])
    seen = {}
    for line in proc.stderr.splitlines():
        m = re.match(r"unik3d \[\s*([\d.]+)s\] (network 100%|built .*)", line)
        if m:
            seen.setdefault("built" if m.group(2).startswith("built") else "network", (float(m.group(1)), m.group(2)))
    return seen["built"][0] - seen["network"][0], seen["built"][1]


def bench_worker(sizes: list[str], weights: str | None, level: int, runs: int = 2) -> None:
    import shutil

    from unik3d_blender.worker import client as worker_client
    tmp = Path(tempfile.mkdtemp(prefix="unik3d_bench_worker_"))
    try:
        warm = tmp / "warm.png"
        from PIL import Image
        Image.open(ROOT / "samples" / "room.jpg").convert("RGB").resize((64, 48)).save(warm)
        bpy.ops.wm.read_homefile(use_empty=True)
        reconstruct.reconstruct_image(str(warm), weights=weights, resolution_level=level)
        print(f"worker: {'weights ' + weights if weights else 'the bundled demo model'}, level {level}; "
              "seconds from the network's end (best of the runs, the machine is shared)")
        for size in sizes:
            photo = _photo(size, tmp)
            h, w = SIZES[size]
            best: dict[str, dict[str, float]] = {"samples": {}, "full-size": {}}
            for _ in range(runs):   # interleaved, so that both see the same machine
                for mode in best:
                    got = (_sampled_run(photo, weights, level) if mode == "samples"
                           else _full_run(photo, weights, level, tmp))
                    if got["after"] < best[mode].get("after", math.inf):
                        best[mode] = got
            for mode, b in best.items():
                sent = "the sampled grids" if mode == "samples" else "the full-size .npz"
                print(f"  {size} ({w}x{h}), {mode}: {b['after']:.2f} s after the network = worker check + "
                      f"reply {b['reply']:.2f} + worker writes {sent} ({b['mb']:.0f} MB) {b['worker']:.2f} "
                      f"+ add-on reads it {b['read']:.2f} + build numpy (fit, mesh, cloud arrays) "
                      f"{b['numpy']:.2f} + Blender data {b['blender']:.2f} + rest {b['end']:.2f}")
            after, line = _cli_after_network(photo, weights, level, tmp)
            print(f"  {size} command line: network 100% -> {line.split(',')[0]}...: {after:.1f} s "
                  f"(its progress lines, 0.1 s steps; goal <= 1.5 s) -> {'OK' if after <= 1.5 else 'OVER'}")
    finally:
        worker_client.shutdown_all()
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None)
    ap.add_argument("--resolution-level", type=int, default=9)
    ap.add_argument("--sizes", default="1mp,12mp",
                    help="photo sizes for the stage/size figures (1mp, 12mp; empty: none)")
    ap.add_argument("--skip-pipeline", action="store_true")
    ap.add_argument("--skip-build", action="store_true")
    ap.add_argument("--runs", type=int, default=2, help="timed 1 MP pipeline runs")
    ap.add_argument("--worker", default="12mp", help="photo sizes for the real-worker stages (empty: none)")
    ap.add_argument("--worker-runs", type=int, default=2, help="runs of each mode per size")
    ap.add_argument("--arch", default="vits", choices=("vits", "vitb", "vitl"),
                    help="fixture weights' architecture when no --weights (the model time grows with it)")
    a = ap.parse_args()
    sizes = [k for k in a.sizes.split(",") if k]
    if sizes:
        import shutil
        tmp = Path(tempfile.mkdtemp(prefix="unik3d_bench_sizes_"))
        try:
            bench_sizes(sizes, tmp)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    if a.worker:
        bench_worker([k for k in a.worker.split(",") if k], a.weights, a.resolution_level, a.worker_runs)
    if not a.skip_build:
        bench_build()
    if not a.skip_pipeline:
        bench_pipeline(a.weights, a.resolution_level, a.runs, a.arch)
