"""Short clips through a moving camera: one procedural scene and one lens per clip, a smooth camera
path, and per frame the same ground truth as a sample (format: docs/DATASET.md, "Clip sets").

Clip i of a set is fixed by (seed, i): its random stream is (seed, i, CLIP_STREAM), apart from the
samples' (seed, i), so a clip and sample i of the same seed are different scenes.

The path is a dolly: the camera travels a straight line centred on the scene's camera position
(the spot the scene builder keeps clear of furniture), turning slightly (pan and tilt) as it goes,
and keeps looking towards the scene (the room's middle, or a drawn direction outdoors). In a room
the line is short (0.3–0.6 m) and clipped to stay 0.4 m inside the walls; outdoors it is 1–3 m at
a constant height above the ground.

Rendering needs bpy (loaded when a clip is rendered); the helpers `world_points` and
`voxel_downsample` are numpy only.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from unik3d_blender.errors import AddonError

FORMAT = "unik3d-synth-clips"       # the set's meta.json
CLIP_FORMAT = "unik3d-synth-clip"   # each clip's camera_path.json
FORMAT_VERSION = 1
CLIP_STREAM = 7919
FPS = 24
SCENE_VOXEL = 0.01   # metres: the ground-truth scene cloud's voxel
GROUPS = ("pinhole", "fisheye")


def frame_name(frame: int) -> str:
    return f"{frame:06d}"


def clip_name(index: int) -> str:
    return f"clip_{index:06d}"


def camera_path(rng: np.random.Generator, frames: int, group: str, layout: str, facts: dict
                ) -> list[tuple[np.ndarray, tuple[float, float, float]]]:
    """Per frame (location, Blender rotation_euler) of a dolly with a slight pan and tilt."""
    from .generate import _pose
    pitch, roll, yaw = _pose(rng, group, layout, facts.get("look"))
    pitch = float(np.clip(pitch, -0.5, 0.5))  # steep views of the floor or ceiling say little
    start = np.asarray(facts["camera"], np.float64)
    heading = rng.uniform(-math.pi, math.pi)
    direction = np.array([math.cos(heading), math.sin(heading), 0.0])
    if layout == "room":
        length = rng.uniform(0.3, 0.6)
        w, d, _h = facts["room"]
        half = np.array([w / 2 - 0.4, d / 2 - 0.4])
    else:
        length = rng.uniform(1.0, 3.0)
        half = None
    pan = math.radians(rng.uniform(3.0, 8.0)) * rng.choice([-1.0, 1.0])
    tilt = math.radians(rng.uniform(-3.0, 3.0))
    out = []
    for k in range(frames):
        u = k / (frames - 1) - 0.5 if frames > 1 else 0.0
        loc = start + u * length * direction
        if half is not None:
            loc[:2] = np.clip(loc[:2], -half, half)
        out.append((loc, (math.pi / 2 + pitch + u * tilt, roll, yaw + u * pan)))
    return out


def face_open_space(scene, path: list, misses: float = 50.0) -> list:
    """The path turned (about the vertical, all frames alike) to look where the scene is deepest
    from its middle frame: a clip that stares at a wall or a cupboard a metre away says little
    about fusing a shot. Ray casts a small fan per candidate heading (30° apart); a ray that hits
    nothing counts `misses` metres. Deterministic for a given scene."""
    import bpy
    from mathutils import Vector
    loc, (rx, _ry, rz) = path[len(path) // 2]
    pitch = rx - math.pi / 2
    depsgraph = bpy.context.evaluated_depsgraph_get()

    def depth(yaw: float) -> float:
        out = []
        for dy in np.radians([-15.0, -7.5, 0.0, 7.5, 15.0]):
            for dp in np.radians([-5.0, 0.0, 5.0]):
                p, y = pitch + dp, yaw + dy
                d = Vector((-math.sin(y) * math.cos(p), math.cos(y) * math.cos(p), math.sin(p)))
                hit, where, *_ = scene.ray_cast(depsgraph, Vector(loc.tolist()), d)
                out.append((where - Vector(loc.tolist())).length if hit else misses)
        return float(np.median(out))

    turns = np.radians([0.0, 30.0, -30.0, 60.0, -60.0, 90.0, -90.0, 120.0, -120.0, 150.0, -150.0, 180.0])
    scores = [depth(rz + t) for t in turns]
    best = turns[int(np.argmax(scores))]  # the first of equal scores: the smallest turn
    return [(loc, (e[0], e[1], e[2] + best)) for loc, e in path]


def keyed_camera(scene, record: dict, name: str = "Tracked"):
    """A camera keyed on a clip's true path (camera_path.json's frames), as a tracker would leave
    it: world location and rotation keyed at each frame."""
    import bpy
    from mathutils import Matrix
    cam = bpy.data.objects.new(name, bpy.data.cameras.new(name))
    scene.collection.objects.link(cam)
    cam.rotation_mode = "QUATERNION"
    for f in record["frames"]:
        loc, rot, _ = Matrix(f["matrix_world"]).decompose()
        cam.location, cam.rotation_quaternion = loc, rot
        cam.keyframe_insert("location", frame=f["frame"])
        cam.keyframe_insert("rotation_quaternion", frame=f["frame"])
    return cam


def world_points(arrays: dict, matrix_world: np.ndarray) -> np.ndarray:
    """The frame's ground-truth surface points in world space (N, 3), hit pixels only."""
    m = np.asarray(matrix_world, np.float64)
    p = arrays["rays"][arrays["mask"]].astype(np.float64) * arrays["distance"][arrays["mask"]][:, None]
    return (p * [1.0, -1.0, -1.0]) @ m[:3, :3].T + m[:3, 3]


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per occupied voxel: the mean of the points in it."""
    points = np.asarray(points, np.float64)
    if not len(points):
        return np.zeros((0, 3), np.float32)
    keys = np.floor(points / voxel).astype(np.int64)
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    sums = np.stack([np.bincount(inv, points[:, k]) for k in range(3)], 1)
    return (sums / counts[:, None]).astype(np.float32)


def write_movie(path: Path, images: Sequence[np.ndarray]) -> bool:
    """Lossless FFV1 .mkv of the frames (frame v of the movie = frame v of the clip); False,
    with one line on stderr, when PyAV is not installed."""
    try:
        import av
    except ImportError:
        import sys
        print(f"note: PyAV (av) is not installed: {path.name} not written (the PNG frames are)", file=sys.stderr)
        return False
    h, w = images[0].shape[:2]
    container = av.open(str(path), "w")
    try:
        stream = container.add_stream("ffv1", rate=FPS)
        stream.width, stream.height, stream.pix_fmt = w, h, "bgr0"
        for img in images:
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    finally:
        container.close()
    return True


def render_clip(session, out: Path, seed: int, index: int, group: str, size: tuple[int, int],
                frames: int, lens: str | None = None, layout: str | None = None) -> dict:
    """Build, render and write clip `index` into out/clip_NNNNNN/ with a `generate.Session`;
    returns its meta entry."""
    import bpy

    from . import cameras, render, writer
    from .generate import measured_fov
    rng = np.random.default_rng([seed, index, CLIP_STREAM])
    spec, layout, facts, builder = session.build(rng, group, size, lens, layout)
    width, height = spec["size"]
    path = camera_path(rng, frames, group, layout, facts)
    bpy.context.view_layer.update()
    path = face_open_space(session.scene, path)
    cameras.apply_camera(session.camera.data, spec)
    render.set_resolution(session.scene, spec)
    base_seed = int(rng.integers(1 << 30))
    key = float(rng.uniform(0.6, 0.9))
    folder = out / clip_name(index)
    folder.mkdir(parents=True, exist_ok=True)
    exr = str(Path(session._tmp.name) / "render.exr")
    exposure = None
    images, clouds, poses = [], [], []
    camera_info = {"blender": spec["blender"], "official": spec["official"], "size": [width, height],
                   **{k: v for k, v in spec.items() if k.startswith("nominal")}}
    scene_info = {"layout": layout, **{k: (v.tolist() if isinstance(v, np.ndarray) else v)
                                       for k, v in facts.items() if k not in ("camera", "layout", "look")},
                  "objects": builder.objects}
    for v, (loc, euler) in enumerate(path, start=1):
        session.camera.location = [float(c) for c in loc]
        session.camera.rotation_euler = euler
        session.scene.cycles.seed = base_seed + v
        bpy.context.view_layer.update()
        arrays = render.render_arrays(session.scene, session.camera, exr, key, exposure)
        exposure = arrays["exposure"]  # the first frame's auto-exposure, kept for the clip
        m = np.array(session.camera.matrix_world, np.float64)
        valid = arrays["distance"][arrays["mask"]]
        info = {"id": frame_name(v), "clip": clip_name(index), "frame": v, "index": index, "seed": seed,
                "group": group, "metric_group": spec["metric_group"], "camera": camera_info,
                "pose": {"location": list(session.camera.location),
                         "rotation_euler": list(session.camera.rotation_euler),
                         "matrix_world": m.tolist(), "height": float(session.camera.location[2])},
                "fov": measured_fov(arrays["rays"]), "scene": scene_info,
                "distance_range": [float(valid.min()), float(valid.max())] if valid.size else None,
                "valid_fraction": float(arrays["mask"].mean()), "exposure": exposure,
                "ray_aov_max_deg": arrays["ray_aov_check"]}
        writer.write_sample(folder, frame_name(v), arrays, info)
        images.append(arrays["image"])
        clouds.append(world_points(arrays, m))
        poses.append(m)
    scene_points = voxel_downsample(np.concatenate(clouds), SCENE_VOXEL)
    np.savez_compressed(folder / "scene_points.npz", points=scene_points, voxel=np.float64(SCENE_VOXEL))
    movie = write_movie(folder / "clip.mkv", images)
    record = {"format": CLIP_FORMAT, "version": FORMAT_VERSION, "id": clip_name(index), "seed": seed,
              "index": index, "group": group, "metric_group": spec["metric_group"], "layout": layout,
              "fps": FPS, "size": [width, height], "camera": camera_info,
              "frames": [{"frame": v, "id": frame_name(v), "matrix_world": m.tolist()}
                         for v, m in enumerate(poses, start=1)],
              "movie": "clip.mkv" if movie else None, "scene_points": "scene_points.npz",
              "scene_voxel": SCENE_VOXEL}
    (folder / "camera_path.json").write_text(json.dumps(record, indent=1))
    return {"id": clip_name(index), "seed": seed, "group": group, "metric_group": spec["metric_group"],
            "lens": spec["blender"].get("panorama_type", "PERSP"), "layout": layout,
            "frames": frames, "size": [width, height]}


def write_meta(out: Path, settings: dict, clips: list[dict]) -> None:
    """meta.json of a clip set, merged with the clips already listed (so `--start` extends it)."""
    from .writer import write_meta as write_index
    write_index(out, settings, clips, fmt=FORMAT, version=FORMAT_VERSION, list_key="clips")


def generate_clips(out: str | Path, count: int, seed: int = 0, size: tuple[int, int] = (96, 72),
                   groups: Sequence[str] = GROUPS, frames: int = 8, start: int = 0, threads: int = 0,
                   lens: str | None = None, layout: str | None = None,
                   progress: Callable[[str], None] | None = print) -> list[dict]:
    """Write clips start..start+count−1 into `out` (clip i uses group i mod len(groups))."""
    if count < 1:
        raise AddonError(f"--count {count}: must be at least 1")
    if not 2 <= frames <= 1000:
        raise AddonError(f"--frames {frames}: a clip needs 2 to 1000 frames")
    bad = [g for g in groups if g not in GROUPS]
    if bad or not groups:
        raise AddonError(f"--groups {','.join(groups)!r}: clips are made with {','.join(GROUPS)}")
    out = Path(out)
    if (out / "meta.json").exists():
        try:
            fmt = json.loads((out / "meta.json").read_text()).get("format")
        except ValueError:
            fmt = None
        if fmt != FORMAT:
            raise AddonError(f"{out}: holds another kind of set (meta.json format {fmt!r}); use a new folder")
    out.mkdir(parents=True, exist_ok=True)
    from .generate import Session
    session = Session(threads, work_dir=str(out))
    entries = []
    t0 = time.perf_counter()
    for k, index in enumerate(range(start, start + count)):
        entries.append(render_clip(session, out, seed, index, groups[index % len(groups)], size, frames, lens,
                                   layout))
        if progress:
            rate = (k + 1) * frames / (time.perf_counter() - t0)
            progress(f"{k + 1}/{count} clips ({rate:.1f} frames/s)")
    write_meta(out, {"size": list(size), "groups": list(groups), "frames": frames, "layout": layout}, entries)
    return entries
