"""Video pipeline benchmark: per-frame decode / inference / writing / ingest, pipeline overhead
over pure inference, and peak memory for a short vs a long shot (flat = streaming works).

    python bench/bench_video.py                       # all parts, small and modest on CPU
    python bench/bench_video.py --size 1280x720 --infer-ms 200 --long 300
    python bench/bench_video.py --real 4              # + the fixture network and the real
                                                      #   worker's cancel latency

"Inference" is a stand-in predictor that sleeps `--infer-ms` (a network's cost without burning
the shared CPUs) and returns outputs shaped like the model's; `--real N` also times N frames of
the actual network on the deterministic fixture weights. The whole path is the real one:
PyAV decode → predict → npz → Blender ingest into the PC2 cache, keyframes and objects, with the
worker replaced by a thread (`synth/frame_runner.py`).
Goals: overhead ≤ 10 % of inference; peak memory 30 → 300 frames grows < 5 %.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fixture import fixture_weights  # noqa: E402  (bench/fixture.py, beside this script)


def make_clip(path: Path, n: int, w: int, h: int) -> Path:
    import av
    container = av.open(str(path), "w")
    stream = container.add_stream("libx264", rate=24)
    stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
    stream.options = {"preset": "ultrafast"}
    xs = np.linspace(0, 255, w, dtype=np.float32)[None, :]
    for k in range(1, n + 1):
        img = np.zeros((h, w, 3), np.uint8)
        img[..., 0] = (20 * k) % 256
        img[..., 1] = ((xs + 3 * k) % 256).astype(np.uint8)
        img[..., 2] = 128
        for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
            container.mux(packet)
    for packet in stream.encode():
        container.mux(packet)
    container.close()
    return path


class SleepPredictor:
    """Model-shaped outputs (pinhole rays, colour-dependent distance) plus a fixed sleep."""

    def __init__(self, infer_ms: float):
        self.infer_s = infer_ms / 1000.0
        self._rays: dict = {}

    def _pinhole(self, h: int, w: int) -> np.ndarray:
        if (h, w) not in self._rays:
            u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
            f = 0.9 * w
            d = np.stack([(u - w / 2) / f, (v - h / 2) / f, np.ones_like(u)], -1)
            self._rays[(h, w)] = (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)
        return self._rays[(h, w)]

    def predict(self, image, camera=None, rays=None, resolution_level=9):
        t0 = time.perf_counter()
        image = np.asarray(image)
        h, w = image.shape[:2]
        r = self._pinhole(h, w) if rays is None else np.asarray(rays, np.float32)
        dist = (1.0 + image[..., 0] * np.float32(1 / 100)).astype(np.float32)
        pts = r * dist[..., None]
        out = {"points": pts, "rays": r, "depth": pts[..., 2].copy(), "distance": dist,
               "confidence": np.zeros((h, w), np.float32),
               "intrinsics": np.array([1.2, 0.7, w / 2, h / 2], np.float32),
               "sh_coeffs": np.zeros((15, 3), np.float32), "image": image,
               "net_hw": np.array([h, w], np.int64)}
        left = self.infer_s - (time.perf_counter() - t0)
        if left > 0:
            time.sleep(left)
        return out


def run_pipeline(clip: Path, frames: list[int], predictor, cache: Path, **options) -> dict:
    """The real pipeline with `predictor` in a thread; returns timings."""
    import bpy
    from model import video as model_video
    from synth.frame_runner import threaded_runner
    from unik3d_blender.video import reconstruct_video

    bpy.ops.wm.read_homefile(use_empty=True)
    events: list[dict] = []
    inner = threaded_runner(lambda req, emit: model_video.predict_frames(predictor, req, emit))

    def runner(request, on_event):
        def record(msg):
            if msg.get("event") == "frame":
                events.append(msg)
            on_event(msg)
        return inner(request, record)

    holder: dict = {}
    t0 = time.perf_counter()
    summary = reconstruct_video(str(clip), frames, cache_dir=cache, n_frames=max(frames),
                                runner=runner, job_out=holder, **options)
    wall = time.perf_counter() - t0
    job = holder["job"]
    return {"wall": wall, "events": events, "ingest": list(job.frame_seconds),
            "done": summary["done"], "grid": job.grid}


def part_timing(args, tmp: Path) -> None:
    w, h = args.w, args.h
    n = args.short
    clip = make_clip(tmp / "timing.mp4", n, w, h)
    res = run_pipeline(clip, list(range(1, n + 1)), SleepPredictor(args.infer_ms), tmp / "cache_t")
    ev = res["events"]
    dec = np.array([e["decode_s"] for e in ev])
    inf = np.array([e["infer_s"] for e in ev])
    wri = np.array([e["write_s"] for e in ev])
    ing = np.array(res["ingest"])
    g = res["grid"]
    print(f"== timing: {n} frames {w}x{h}, grid {g.shape[1]}x{g.shape[0]} (stride {g.stride}), "
          f"stand-in inference {args.infer_ms:.0f} ms")
    print("per frame (ms)    median   mean    max")
    for name, arr in (("decode", dec), ("inference", inf), ("write npz", wri), ("ingest (Blender)", ing)):
        print(f"  {name:<16} {1e3 * np.median(arr):6.1f} {1e3 * arr.mean():6.1f} {1e3 * arr.max():6.1f}")
    overhead = (res["wall"] - inf.sum()) / inf.sum()
    print(f"pipeline wall {res['wall']:.2f} s vs pure inference {inf.sum():.2f} s: overhead "
          f"{100 * overhead:.1f} % (goal <= 10 %; decode and writing overlap inference in threads)")


def part_real(args, tmp: Path) -> None:
    weights = fixture_weights(tmp / "fixture.safetensors")
    import model
    from model import video as model_video
    import torch
    torch.set_num_threads(1)  # the CPUs are shared; also makes the two timings comparable
    predictor = model.load(str(weights), device="cpu")
    n = args.real
    clip = make_clip(tmp / "real.mp4", n, args.w, args.h)
    frames = [img for _, img, _ in model_video.iter_frames(clip, list(range(1, n + 1)))]
    level = args.level
    predictor.predict(frames[0], resolution_level=level)  # warm-up (allocations, kernels)
    t0 = time.perf_counter()
    for img in frames:
        predictor.predict(img, resolution_level=level)
    pure = time.perf_counter() - t0
    res = run_pipeline(clip, list(range(1, n + 1)), predictor, tmp / "cache_r",
                       resolution_level=level)
    infer = sum(e["infer_s"] for e in res["events"])
    print(f"== real network (fixture ViT-S, level {level}, CPU, 1 thread): {n} frames {args.w}x{args.h}")
    print(f"predict() alone {1e3 * pure / n:.0f} ms/frame; in the pipeline: inference "
          f"{1e3 * infer / n:.0f} ms/frame, wall {1e3 * res['wall'] / n:.0f} ms/frame")
    print(f"overhead over the pipeline's own inference {100 * (res['wall'] - infer) / infer:.1f} %, "
          f"over predict() alone {100 * (res['wall'] - pure) / pure:.1f} % (goal <= 10 %; "
          "noisy when the CPUs are shared)")


def part_cancel(args, tmp: Path) -> None:
    """ESC latency: the real worker process on fixture weights, cancelled mid-frame."""
    weights = fixture_weights(tmp / "fixture.safetensors")  # the same file part_real made, if it ran
    import bpy
    from unik3d_blender.worker import client as worker_client
    from unik3d_blender.video import make_strip_job
    from unik3d_blender.ui.strip_run import StripRun
    from unik3d_blender.worker.protocol import LoadSettings
    clip = make_clip(tmp / "cancel.mp4", 4, args.w, args.h)
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    editor = scene.sequence_editor_create()
    strips = getattr(editor, "strips", None)
    strip = (strips if strips is not None else editor.sequences).new_movie("c", str(clip), 1, 1)
    job = make_strip_job(strip, scene, cache_dir=tmp / "cache_c", resolution_level=args.level)
    run = StripRun(job, sys.executable, LoadSettings(str(weights)))
    run.start()
    while job.done < 1:
        run.step()
        time.sleep(0.02)
    time.sleep(0.3)  # well inside the next frame's inference
    proc = run.worker.proc
    t0 = time.perf_counter()
    run.cancel()
    latency = time.perf_counter() - t0
    print(f"== cancel (ESC) on the real worker mid-frame: worker gone after {1e3 * latency:.0f} ms "
          f"(exit {proc.poll()}), {job.done}/{job.total} frames kept (goal < 1 s)")
    worker_client.shutdown_all()


def child_memory(n: int, w: int, h: int, tmp: Path) -> None:
    """Run one shot of n frames in this process and print its peak RSS (MiB) as JSON."""
    clip = make_clip(tmp / f"mem_{n}.mp4", n, w, h)
    res = run_pipeline(clip, list(range(1, n + 1)), SleepPredictor(0.0), tmp / f"cache_m{n}")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    cache_mb = sum(p.stat().st_size for p in (tmp / f"cache_m{n}").glob("*.pc2")) / 2**20
    print(json.dumps({"frames": n, "done": res["done"], "peak_mib": peak, "cache_mib": cache_mb,
                      "wall": res["wall"]}))


def part_memory(args, tmp: Path) -> None:
    results = []
    for n in (args.short, args.long):
        out = subprocess.run([sys.executable, __file__, "--child", str(n), "--size", f"{args.w}x{args.h}",
                              "--tmp", str(tmp)], capture_output=True, text=True, cwd=ROOT)
        if out.returncode != 0:
            print(out.stderr[-2000:])
            raise SystemExit(f"memory child for {n} frames failed")
        results.append(json.loads(out.stdout.strip().splitlines()[-1]))
    a, b = results
    growth = (b["peak_mib"] - a["peak_mib"]) / a["peak_mib"]
    print(f"== peak memory ({args.w}x{args.h}, whole process incl. Blender):")
    for r in results:
        print(f"  {r['frames']:4d} frames: peak {r['peak_mib']:7.1f} MiB, cache on disk "
              f"{r['cache_mib']:6.1f} MiB, {1e3 * r['wall'] / r['frames']:.0f} ms/frame")
    print(f"growth {a['frames']} → {b['frames']} frames: {100 * growth:+.2f} % (goal < 5 %)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", default="640x360")
    p.add_argument("--infer-ms", type=float, default=150.0)
    p.add_argument("--short", type=int, default=30)
    p.add_argument("--long", type=int, default=300)
    p.add_argument("--real", type=int, default=0, help="frames through the fixture network")
    p.add_argument("--level", type=int, default=0, help="resolution level for --real")
    p.add_argument("--parts", default="timing,memory,real,cancel")
    p.add_argument("--child", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--tmp", help=argparse.SUPPRESS)
    args = p.parse_args()
    args.w, args.h = (int(v) for v in args.size.lower().split("x"))
    if args.child:
        child_memory(args.child, args.w, args.h, Path(args.tmp))
        return
    with tempfile.TemporaryDirectory(prefix="unik3d_bench_video_") as tmp:
        tmp = Path(tmp)
        parts = args.parts.split(",")
        if "timing" in parts:
            part_timing(args, tmp)
        if "real" in parts and args.real:
            part_real(args, tmp)
        if "cancel" in parts and args.real:
            part_cancel(args, tmp)
        if "memory" in parts:
            part_memory(args, tmp)


if __name__ == "__main__":
    main()
