"""The GPU check, prepared to run in one go on a machine with CUDA: the CUDA path against CPU fp32
on the same fixture weights (exact and fast: how far each lands from the CPU), and ViT-S/B/L
timings at resolution levels 9 and 0.

    python bench/bench_cuda.py [--archs vits,vitb,vitl] [--levels 9,0] [--repeats 5]
                               [--size 640x480] [--json results.json] [--device cuda]

Deviations are measured on fixture weights (untrained; tests/fixture_weights.py), which amplify
reduced-precision error far beyond trained weights (bench_precision.py measures fast mode on the
demo model), so the fast rows say where fp16 lands, not how good it is. Exact must match the CPU
to the parity tolerances (rays 5e-4 rad, distance 1e-3 relative). Timings are the median of
`--repeats` runs after two warm-ups, synchronised, with the peak GPU memory of each. `--device
cpu` runs the same logic on the CPU against itself (a dry run: every deviation is 0).
Without a CUDA device the script says so in one line and exits with status 2.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fixture import fixture_weights  # noqa: E402  (bench/fixture.py, beside this script)

TOLERANCE = {"rays_rad": 5e-4, "distance_rel": 1e-3}


def photo(width: int, height: int) -> np.ndarray:
    """The sample room photo at width × height (a fixed, real picture for every run)."""
    from PIL import Image
    return np.asarray(Image.open(ROOT / "samples" / "room.jpg").convert("RGB").resize((width, height)))


def deviations(ref: dict, out: dict) -> dict:
    """How far `out` lands from `ref`: ray angle (rad) mean / max, distance relative error median
    / max, confidence largest absolute difference, intrinsics largest relative difference."""
    a, b = ref["rays"].astype(np.float64), out["rays"].astype(np.float64)
    cos = np.clip((a * b).sum(-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1)), -1, 1)
    ang = np.arccos(cos)
    d0, d1 = ref["distance"].astype(np.float64), out["distance"].astype(np.float64)
    rel = np.abs(d1 - d0) / np.maximum(np.abs(d0), 1e-9)
    i0, i1 = ref["intrinsics"].astype(np.float64), out["intrinsics"].astype(np.float64)
    return {"rays_mean_rad": float(ang.mean()), "rays_max_rad": float(ang.max()),
            "distance_median_rel": float(np.median(rel)), "distance_max_rel": float(rel.max()),
            "confidence_max_abs": float(np.abs(out["confidence"] - ref["confidence"]).max()),
            "intrinsics_max_rel": float((np.abs(i1 - i0) / np.maximum(np.abs(i0), 1e-9)).max())}


def timing(pred, image: np.ndarray, level: int, repeats: int, device: str) -> dict:
    import torch
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    for _ in range(2):
        pred.predict(image, resolution_level=level)
    sync()
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        pred.predict(image, resolution_level=level)
        sync()
        times.append(time.perf_counter() - t0)
    peak = torch.cuda.max_memory_allocated() / 2**30 if device.startswith("cuda") else None
    return {"median_s": float(np.median(times)), "times_s": times, "peak_gpu_gib": peak}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--archs", default="vits,vitb,vitl")
    ap.add_argument("--levels", default="9,0")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--size", default="640x480", help="WIDTHxHEIGHT of the input photo")
    ap.add_argument("--json", help="also write every figure here")
    args = ap.parse_args(argv)
    import torch

    import model
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print(f"bench_cuda: no CUDA device here (torch {torch.__version__}); run it on a GPU machine",
              file=sys.stderr)
        return 2
    archs = [a.strip() for a in args.archs.split(",") if a.strip()]
    levels = [int(v) for v in args.levels.split(",") if v.strip()]
    width, height = (int(v) for v in args.size.lower().split("x"))
    image = photo(width, height)
    card = torch.cuda.get_device_name(0) if args.device.startswith("cuda") else "CPU"
    print(f"device: {card}; torch {torch.__version__}; {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; "
          f"input {width}x{height} (samples/room.jpg)")
    results: dict = {"device": card, "torch": torch.__version__, "size": [width, height], "archs": {}}
    failed = False
    with tempfile.TemporaryDirectory() as tmp:
        for arch in archs:
            weights = str(fixture_weights(Path(tmp) / f"{arch}.safetensors", arch))
            cpu = model.load(weights, device="cpu", precision="exact")
            ref = {lv: cpu.predict(image, resolution_level=lv) for lv in levels}
            del cpu
            row: dict = {"parity": {}, "timing": {}}
            for precision in ("exact", "fast"):
                pred = model.load(weights, device=args.device, precision=precision)
                for lv in levels:
                    dev = deviations(ref[lv], pred.predict(image, resolution_level=lv))
                    row["parity"][f"{precision} level {lv}"] = dev
                    ok = ""
                    if precision == "exact":
                        good = (dev["rays_max_rad"] <= TOLERANCE["rays_rad"]
                                and dev["distance_max_rel"] <= TOLERANCE["distance_rel"])
                        failed |= not good
                        ok = " (within the parity tolerances)" if good else " (OUTSIDE the parity tolerances)"
                    rays = np.degrees([dev["rays_mean_rad"], dev["rays_max_rad"]])
                    print(f"{arch} {precision:5} level {lv} vs CPU fp32: rays mean {rays[0]:.2e}° max {rays[1]:.2e}°, "
                          f"distance median {dev['distance_median_rel']:.2e} max {dev['distance_max_rel']:.2e} "
                          f"(relative), confidence max {dev['confidence_max_abs']:.2e}, intrinsics max "
                          f"{dev['intrinsics_max_rel']:.2e}{ok}")
                    t = timing(pred, image, lv, args.repeats, args.device)
                    row["timing"][f"{precision} level {lv}"] = t
                    memory = (f", peak GPU memory {t['peak_gpu_gib']:.2f} GiB"
                              if t["peak_gpu_gib"] is not None else "")
                    print(f"{arch} {precision:5} level {lv}: median {1000 * t['median_s']:.1f} ms "
                          f"(runs {', '.join(f'{1000 * v:.1f}' for v in t['times_s'])}){memory}")
                del pred
                if args.device.startswith("cuda"):
                    torch.cuda.empty_cache()
            results["archs"][arch] = row
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
