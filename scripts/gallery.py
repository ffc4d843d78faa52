"""Regenerate the README's gallery (docs/gallery/) from the shipped samples and the bundled demo
model: the room photo beside its reconstruction seen from the side, the street panorama beside
its reconstruction, and the evaluation plot on a small synthetic set.

    scripts/gallery.sh                      (= .venv/bin/python scripts/gallery.py)
    scripts/gallery.py --out DIR --max-size 96 --samples 2 --synth-count 3   (a quick try)

Runs with the bpy module and the worker in this interpreter (torch); Pillow writes the JPEGs.
Every image must stay at most 300 KB, so that the README stays light.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LIMIT_BYTES = 300_000
DEMO_WEIGHTS = ROOT / "model" / "weights_demo"


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="scripts/gallery.py", description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(ROOT / "docs" / "gallery"), help="folder for the images")
    p.add_argument("--max-size", type=int, default=480, help="long side of each panel, pixels")
    p.add_argument("--samples", type=int, default=24, help="Cycles samples per pixel")
    p.add_argument("--synth-count", type=int, default=24, help="synthetic samples for the plot")
    p.add_argument("--seed", type=int, default=7, help="seed of the synthetic set")
    p.add_argument("--weights", default=None,
                   help="weights to use instead of the bundled demo (the room's camera is then estimated)")
    p.add_argument("--quality", type=int, default=85, help="JPEG quality")
    return p.parse_args(argv)


def save_small(png: Path, target: Path, quality: int) -> Path:
    """The PNG as a JPEG (or a palette PNG for .png targets) no larger than LIMIT_BYTES."""
    from PIL import Image
    img = Image.open(png).convert("RGB")
    q = quality
    while True:
        if target.suffix == ".png":
            img.quantize(colors=128).save(target, optimize=True)
        else:
            img.save(target, quality=q, optimize=True)
        if os.path.getsize(target) <= LIMIT_BYTES or q <= 40 or target.suffix == ".png":
            break
        q -= 10
    if os.path.getsize(target) > LIMIT_BYTES:
        raise SystemExit(f"gallery: {target} is {os.path.getsize(target):,} bytes, over {LIMIT_BYTES:,}")
    return target


def reconstructions(work: Path, out: Path, args: argparse.Namespace) -> list[Path]:
    sys.path.insert(0, str(ROOT))
    import bpy

    import unik3d_blender as u
    from unik3d_blender.render import preview
    from unik3d_blender.worker import client as worker_client
    made_files = []
    weights = args.weights or str(DEMO_WEIGHTS)
    room_camera = None if args.weights else str(ROOT / "samples" / "room_camera.json")
    jobs = (("room", ROOT / "samples" / "room.jpg", room_camera),
            ("street_pano", ROOT / "samples" / "street_pano.jpg", None))
    try:
        for name, image, camera in jobs:
            bpy.ops.wm.read_homefile(use_empty=True)
            # The demo model reads the room's camera wrongly (its model card): the room is
            # reconstructed along its known camera, the panorama's camera is the model's own.
            made = u.reconstruct_image(str(image), weights=weights, camera=camera,
                                       resolution_level=0, python=sys.executable)
            png = work / f"{name}.png"
            preview.render_views(str(png), made, max_size=args.max_size, samples=args.samples)
            made_files.append(save_small(png, out / f"{name}.jpg", args.quality))
            print(f"gallery: {made_files[-1]}", flush=True)
    finally:
        worker_client.shutdown_all()
    return made_files


def evaluation_plot(work: Path, out: Path, args: argparse.Namespace) -> Path:
    data = work / "synth"
    run = dict(cwd=ROOT, check=True)
    subprocess.run([sys.executable, "-m", "synth", "--out", str(data),
                    "--count", str(args.synth_count), "--seed", str(args.seed), "--size", "160x120"], **run)
    png = work / "evaluation.png"
    subprocess.run([sys.executable, "-m", "training.evaluate", "--weights", args.weights or str(DEMO_WEIGHTS),
                    "--data", str(data), "--plot", str(png), "--quiet"], **run)
    target = save_small(png, out / "evaluation.png", args.quality)
    print(f"gallery: {target}", flush=True)
    return target


def main(argv=None) -> int:
    args = parse(argv)
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="unik3d_gallery_"))
    try:
        reconstructions(work, out, args)
        evaluation_plot(work, out, args)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
