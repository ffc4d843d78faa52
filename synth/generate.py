"""The generator loop: one Blender session, many samples, each deterministic from (seed, index)."""
from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path
from typing import Callable, Sequence

import bpy
import numpy as np

from unik3d_blender.errors import AddonError
from . import cameras, materials, render, scenes, writer


def _pose(rng: np.random.Generator, group: str, layout: str, look=None) -> tuple[float, float, float]:
    """(pitch, roll, yaw) in radians: mostly level, fisheyes sometimes tilted up or down; the yaw
    turns the view towards the xy direction `look` (± 30°) when given."""
    if group == "pano":
        pitch, roll = rng.normal(0.0, 0.05), rng.normal(0.0, 0.03)
    elif group == "fisheye":
        pitch = rng.normal(0.0, 0.35) if rng.random() < 0.8 else rng.choice([-1.0, 1.0]) * rng.uniform(0.6, 1.4)
        roll = rng.normal(0.0, 0.08)
    else:
        pitch = rng.normal(0.1 if layout == "outdoor" else 0.0, 0.2)
        roll = rng.normal(0.0, 0.05)
    if look is None:
        yaw = rng.uniform(-math.pi, math.pi)
    else:  # yaw 0 looks along +Y; yaw ψ along (−sin ψ, cos ψ)
        yaw = math.atan2(-look[0], look[1]) + rng.normal(0.0, 0.5)
    return float(np.clip(pitch, -1.5, 1.5)), float(roll), float(yaw)


def measured_fov(rays: np.ndarray) -> dict:
    """FoV facts from the GT rays: horizontal span of the central row, and twice the largest
    off-axis angle (both in degrees; a full panorama gives 360)."""
    h = rays.shape[0]
    row = rays[h // 2]
    row = row[np.isfinite(row[:, 0])]
    lon = np.unwrap(np.arctan2(row[:, 0], row[:, 2])) if len(row) else np.zeros(1)
    z = rays[..., 2][np.isfinite(rays[..., 2])]
    off_axis = float(np.degrees(np.arccos(np.clip(z.min(), -1, 1)))) if z.size else 0.0
    return {"hfov_deg": float(np.degrees(lon.max() - lon.min() + (lon.max() - lon.min()) / max(len(lon) - 1, 1))),
            "max_off_axis_deg": off_axis}


class Session:
    """An emptied Blender file set up for synthesis (materials and world built once)."""

    def __init__(self, threads: int = 0, work_dir: str | None = None):
        bpy.ops.wm.read_homefile(use_empty=True)
        self.scene = bpy.context.scene
        render.setup(self.scene, threads)
        self.library = materials.library()
        self.scene.world = self.library["world"]
        self.collection = bpy.data.collections.new("synth")
        self.scene.collection.children.link(self.collection)
        cam_data = bpy.data.cameras.new("synth_camera")
        self.camera = bpy.data.objects.new("synth_camera", cam_data)
        self.scene.collection.objects.link(self.camera)
        self.scene.camera = self.camera
        self._tmp = tempfile.TemporaryDirectory(prefix="unik3d_synth_", dir=work_dir)

    def build(self, rng: np.random.Generator, group: str, size: tuple[int, int], lens: str | None = None,
              layout: str | None = None, fov_deg: float | None = None) -> tuple[dict, str, dict, "scenes.Builder"]:
        """Draw a lens and build a scene (and its sky) from `rng`: (camera spec, layout, scene
        facts, builder). The camera is not placed and nothing is rendered."""
        width, height = cameras.output_size(group, *size)
        spec = cameras.sample_camera(rng, group, width, height, lens, fov_deg)
        layout = layout or ("room" if rng.random() < 0.6 else "outdoor")
        scenes.clear(self.collection)
        builder = scenes.Builder(self.collection, self.library, rng)
        facts = scenes.room(builder) if layout == "room" else scenes.outdoor(builder)
        if layout == "room":
            materials.set_sky(self.library["world"], (0.6, 0.6, 0.6), (0.6, 0.6, 0.6), 0.2)
        else:
            hz = scenes.random_colour(rng, (0.0, 0.25), (0.75, 1.0))
            zen = scenes.random_colour(rng, (0.3, 0.7), (0.5, 0.9))
            materials.set_sky(self.library["world"], hz, zen, float(rng.uniform(0.6, 1.5)))
        return spec, layout, facts, builder

    def sample(self, seed: int, index: int, group: str, size: tuple[int, int],
               lens: str | None = None, layout: str | None = None,
               fov_deg: float | None = None, tilt: tuple[float, float] | None = None) -> tuple[dict, dict]:
        """Build, render and read back sample `index`; returns (arrays, info). `lens`, `layout`
        ("room"/"outdoor"), `fov_deg` (a fisheye's, a pinhole's horizontal) and `tilt` ((pitch,
        roll) in radians) pin what is otherwise drawn at random."""
        rng = np.random.default_rng([seed, index])
        spec, layout, facts, builder = self.build(rng, group, size, lens, layout, fov_deg)
        width, height = spec["size"]
        pitch, roll, yaw = _pose(rng, group, layout, facts.get("look"))
        if tilt is not None:  # drawn anyway, so the rest of the sample stays what (seed, index) makes
            pitch, roll = float(tilt[0]), float(tilt[1])
        self.camera.location = [float(v) for v in facts["camera"]]
        self.camera.rotation_euler = (math.pi / 2 + pitch, roll, yaw)
        cameras.apply_camera(self.camera.data, spec)
        render.set_resolution(self.scene, spec)
        self.scene.cycles.seed = int(rng.integers(1 << 30))
        bpy.context.view_layer.update()
        exr = str(Path(self._tmp.name) / "render.exr")
        arrays = render.render_arrays(self.scene, self.camera, exr, float(rng.uniform(0.6, 0.9)))
        valid = arrays["distance"][arrays["mask"]]
        info = {
            "id": f"{index:06d}", "index": index, "seed": seed, "group": group,
            "metric_group": spec["metric_group"],
            "camera": {"blender": spec["blender"], "official": spec["official"],
                       "size": [width, height],
                       **{k: v for k, v in spec.items() if k.startswith("nominal")}},
            "pose": {"location": list(self.camera.location), "rotation_euler": list(self.camera.rotation_euler),
                     "matrix_world": [list(r) for r in self.camera.matrix_world],
                     # The floor is z = 0 in both layouts, so the height above it is location z.
                     "pitch_deg": math.degrees(pitch), "roll_deg": math.degrees(roll),
                     "yaw_deg": math.degrees(yaw), "height": float(self.camera.location[2])},
            "fov": measured_fov(arrays["rays"]),
            "scene": {"layout": layout, **{k: v for k, v in facts.items() if k not in ("camera", "layout", "look")},
                      "objects": builder.objects},
            "distance_range": [float(valid.min()), float(valid.max())] if valid.size else None,
            "valid_fraction": float(arrays["mask"].mean()),
            "exposure": arrays["exposure"],
            "ray_aov_max_deg": arrays["ray_aov_check"],
        }
        return arrays, info


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise AddonError(f"--size {text!r}: expected WIDTHxHEIGHT, e.g. 160x120") from None
    if not (8 <= h <= w <= 4096):
        raise AddonError(f"--size {text!r}: need 8 ≤ height ≤ width ≤ 4096 (landscape)")
    return w, h


def parse_groups(text: str) -> tuple[str, ...]:
    groups = tuple(g.strip() for g in text.split(",") if g.strip())
    bad = [g for g in groups if g not in cameras.GROUPS]
    if not groups or bad:
        raise AddonError(f"--groups {text!r}: choose from {','.join(cameras.GROUPS)}")
    return groups


def generate(out: str | Path, count: int, seed: int = 0, size: tuple[int, int] = (160, 120),
             groups: Sequence[str] = cameras.GROUPS, start: int = 0, threads: int = 0,
             lens: str | None = None, progress: Callable[[str], None] | None = print,
             tilt_deg: float | None = None) -> list[dict]:
    """Write samples start..start+count−1 into `out` (sample i uses group i mod len(groups)).
    `tilt_deg`: pitch and roll drawn uniformly within ±tilt_deg instead of the usual, mostly
    level, poses (layout tests need steep ones)."""
    if count < 1:
        raise AddonError(f"--count {count}: must be at least 1")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    session = Session(threads, work_dir=str(out))
    entries = []
    t0 = time.perf_counter()
    for k, index in enumerate(range(start, start + count)):
        group = groups[index % len(groups)]
        tilt = None
        if tilt_deg is not None:
            # Its own stream, so that the sample's scene and lens do not change with the option.
            tilt = tuple(np.radians(np.random.default_rng([seed, index, 1]).uniform(-tilt_deg, tilt_deg, 2)))
        arrays, info = session.sample(seed, index, group, size, lens=lens, tilt=tilt)
        writer.write_sample(out, info["id"], arrays, info)
        entries.append({"id": info["id"], "seed": seed, "group": group, "metric_group": info["metric_group"],
                        "lens": info["camera"]["blender"].get("panorama_type", "PERSP"),
                        "size": info["camera"]["size"]})
        if progress and ((k + 1) % 10 == 0 or k + 1 == count):
            rate = (k + 1) / (time.perf_counter() - t0) * 3600
            progress(f"{k + 1}/{count} samples, {rate:.0f} samples/hour")
    writer.write_meta(out, {"size": list(size), "groups": list(groups)}, entries)
    return entries
