"""Floor alignment on synthetic renders with known poses: the ground truth's own rays and
distances, and the bundled demo model's predictions of the same images (run through
`model.load`). Prints, per sample and in summary, the floor normal's error (degrees from the
true up), the camera-height error (%) and what `auto` decided, plus the fit's time.

    python bench/bench_floor.py [--count 12] [--seed 5] [--size 160x120] [--tilt 30] [--weights W]
    python bench/bench_floor.py --street      (only the ray-cast street, no renders, no model)

Samples cycle through pinhole / fisheye / panorama × room / outdoor with pitch and roll drawn
within ±tilt degrees. The demo model is small and trained on synthetic scenes only: its figures
say how the fit copes with a real network's errors, not what an official checkpoint gives.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

COMBOS = (("pinhole", "room", None), ("fisheye", "outdoor", "FISHEYE_EQUISOLID"), ("pano", "room", None),
          ("pinhole", "outdoor", None), ("fisheye", "room", "FISHEYE_EQUIDISTANT"), ("pano", "outdoor", None))


def errors(fit, up_cv: np.ndarray, height: float) -> tuple[float, float]:
    from unik3d_blender.layout import floor
    if not fit.found:
        return math.nan, math.nan
    world = floor.world_from_cv(fit.normal, fit.height)
    tilt = math.degrees(math.acos(float(np.clip((world[:3, :3] @ up_cv)[2], -1.0, 1.0))))
    return tilt, 100.0 * abs(fit.height / height - 1.0)


def summary(label: str, rows: list[tuple[float, float, bool, bool]]) -> str:
    """rows: (normal error °, height error %, auto chose floor, a floor is in view)."""
    seen = [r for r in rows if r[3]]
    unseen = [r for r in rows if not r[3]]
    tilt = np.array([r[0] for r in seen])
    height = np.array([r[1] for r in seen])
    chosen = np.array([r[2] for r in seen], bool)
    ok = chosen & (tilt < 1.0) & (height < 2.0)
    med_t = np.median(tilt[chosen]) if chosen.any() else math.nan
    med_h = np.median(height[chosen]) if chosen.any() else math.nan
    return (f"{label:6s} floor in view {len(seen)}: auto chose floor {chosen.sum()}, median normal error "
            f"{med_t:.2f}°, median height error {med_h:.1f} %, within 1° and 2 % {ok.sum()}/{len(seen)}; "
            f"no floor in view {len(unseen)}: auto fell back to level {sum(not r[2] for r in unseen)}")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--count", type=int, default=12)
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--size", default="160x120")
    parser.add_argument("--tilt", type=float, default=30.0)
    parser.add_argument("--weights", default=None, help="default: the bundled demo model")
    parser.add_argument("--resolution-level", type=int, default=9)
    parser.add_argument("--street", action="store_true", help="only the ray-cast street summary")
    args = parser.parse_args()
    if args.street:
        street_summary()
        return

    import torch
    torch.set_num_threads(2)
    import model
    from synth.generate import Session, parse_size
    from synth.layout_scenes import truth_up_cv
    from unik3d_blender.layout import floor

    size = parse_size(args.size)
    predictor = model.load(args.weights, device="cpu")
    session = Session()
    rng = np.random.default_rng(args.seed)
    rows = {"GT": [], "model": []}
    fit_times, oracle = [], []
    print(f"{'sample':22s} {'pitch':>6s} {'roll':>6s} | {'GT normal°':>10s} {'height%':>8s} | "
          f"{'model normal°':>13s} {'height%':>8s} {'auto':>6s} {'share':>6s} | {'oracle°':>8s} {'height%':>8s}")
    for i in range(args.count):
        group, layout, lens = COMBOS[i % len(COMBOS)]
        pitch, roll = rng.uniform(-args.tilt, args.tilt, 2)
        arrays, info = session.sample(args.seed, i, group, size, lens=lens, layout=layout,
                                      tilt=(math.radians(pitch), math.radians(roll)))
        up, height = truth_up_cv(info), info["pose"]["height"]
        gt_points = arrays["rays"] * arrays["distance"][..., None]
        with np.errstate(invalid="ignore"):
            on_floor = np.abs(gt_points @ up + height) < 0.01
        in_view = bool(on_floor.mean() >= floor.MIN_SUPPORT)
        gt_fit = floor.fit_floor(arrays["rays"] * arrays["distance"][..., None])
        out = predictor.predict(arrays["image"], resolution_level=args.resolution_level)
        t = time.perf_counter()
        fit = floor.fit_floor(out["points"], out["confidence"])
        fit_times.append(time.perf_counter() - t)
        g = errors(gt_fit, up, height)
        m = errors(fit, up, height)
        # The model's own floor: its points on the true floor pixels, plane by least squares —
        # what a perfect floor segmentation would get from this prediction.
        o = (math.nan, math.nan)
        if in_view:
            pts = out["points"][on_floor]
            o = errors(floor.plane_through(pts[np.isfinite(pts).all(axis=1)]), up, height)
        oracle.append(o)
        rows["GT"].append((*g, gt_fit.enough(), in_view))
        rows["model"].append((*m, fit.enough(), in_view))
        name = group + "/" + layout + ("" if in_view else " (no floor)")
        decided = "floor" if fit.enough() else "level"
        print(f"{name:22s} {pitch:6.1f} {roll:6.1f} | {g[0]:10.3f} {g[1]:8.2f} | "
              f"{m[0]:13.2f} {m[1]:8.1f} {decided:>6s} {fit.share:6.2f} | {o[0]:8.2f} {o[1]:8.1f}")
    print(summary("GT", rows["GT"]))
    print(summary("model", rows["model"]))
    seen = np.array([r for r in oracle if np.isfinite(r[0])])
    if len(seen):
        print(f"oracle (the model's points on the true floor pixels, least squares): median normal error "
              f"{np.median(seen[:, 0]):.2f}°, median height error {np.median(seen[:, 1]):.1f} %")
    print(f"fit_floor on the model's {size[0]}×{size[1]} predictions: median {1000 * np.median(fit_times):.0f} ms")
    street_summary()


def street_summary() -> None:
    """The ray-cast street of synth.layout_scenes (road between pavements a kerb higher, parked
    cars, buildings; ground only low in the frame, at grazing angles) over camera heights,
    pitches, fields of view, yaws and sizes: how many views with the ground in view the fit
    gets exactly (ground truth: no model error)."""
    import itertools

    from synth.layout_scenes import street_prediction
    from unik3d_blender.layout import floor
    worst, exact, views, times = (0.0, 0.0), 0, 0, []
    for seed, height, pitch, fov, yaw, size in itertools.product(
            range(2), (1.2, 3.0, 8.0), (10.0, 20.0, 28.0), (60.0, 90.0, 110.0), (0.0, 15.0), ((160, 120), (480, 360))):
        rays, distance, up, truth = street_prediction(seed, height, width=size[0], height=size[1], hfov_deg=fov,
                                                      pitch_deg=pitch, yaw_deg=yaw)
        pts = rays * distance[..., None]
        with np.errstate(invalid="ignore"):
            ground = np.abs(pts @ up + truth) < 0.2
        if ground.mean() < floor.MIN_SUPPORT:
            continue
        views += 1
        t = time.perf_counter()
        tilt, height_err = errors(floor.fit_floor(pts), up, truth)
        times.append(time.perf_counter() - t)
        exact += bool(tilt < 0.01 and height_err < 0.01)
        worst = (max(worst[0], tilt), max(worst[1], height_err))
    print(f"GT street (ray-cast, {views} views with the ground in view): exact within 0.01° and 0.01 % "
          f"{exact}/{views}, worst normal error {worst[0]:.4f}°, height error {worst[1]:.4f} %; "
          f"fit median {1000 * np.median(times):.0f} ms")


if __name__ == "__main__":
    main()
