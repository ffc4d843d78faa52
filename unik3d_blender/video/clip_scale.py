"""Scale Solve to Metres: give a Movie Clip's camera solve real-world scale from a shot's metric
predictions (the maths is `solve_scale`, bpy-free).

What is read: the clip's camera tracking object — its reconstruction (`is_valid`, per-frame camera
matrices), its tracks with bundles and their markers (`co` normalised, origin bottom-left, on clip
frames; movie frame = clip frame + the clip's frame offset) — and a shot reconstructed from the
same footage (its PC2 cache: camera-local points per frame on a grid).

What is changed mirrors Blender's own Set Scale (clip.set_scale) for a camera solve: the camera
that follows the solve (Camera Solver constraint), or its parent when it has one, gets its scale
and location multiplied by the factor; the solve data itself is untouched. Distances are compared
in the space Set Scale measures in (the camera's own matrix without its constraints), so a solve
that was scaled before is measured as it stands and a second run finds a factor of 1.
"""
from __future__ import annotations

import os
from pathlib import Path

import bpy
import numpy as np

from ..errors import AddonError
from . import pc2, shot, solve_scale
from .grid import Grid


def solver_camera(scene, clip):
    """The object that follows `clip`'s camera solve: the scene camera when its Camera Solver
    uses the clip, else the first such object in the scene (as Blender's operators pick it)."""
    def follows(obj) -> bool:
        for con in getattr(obj, "constraints", ()):
            if con.type == "CAMERA_SOLVER":
                used = scene.active_clip if con.use_active_clip else con.clip
                if used == clip:
                    return True
        return False

    if scene.camera is not None and follows(scene.camera):
        return scene.camera
    return next((obj for obj in scene.objects if follows(obj)), None)


def _matrix_without_constraints(obj) -> np.ndarray:
    basis = np.array(obj.matrix_basis, np.float64)
    if obj.parent is None:
        return basis
    return np.array(obj.parent.matrix_world, np.float64) @ \
        np.array(obj.matrix_parent_inverse, np.float64) @ basis


def _shot_meta_for(clip, scene) -> Path:
    """The cache JSON of the shot in this file reconstructed from the clip's movie."""
    movie = os.path.normpath(bpy.path.abspath(clip.filepath, library=clip.library))
    for coll in bpy.data.collections:
        cache = coll.get("unik3d_video_cache")
        if not cache:
            continue
        meta_path = Path(cache).with_suffix(".json")
        meta = shot.load_meta(meta_path)
        video = (meta or {}).get("settings", {}).get("video")
        if isinstance(video, str) and os.path.normpath(video) == movie:
            return meta_path
    raise AddonError(f"clip {clip.name!r}: no shot of {os.path.basename(movie)} in this file; "
                     "reconstruct the same footage (Reconstruct Strip) first")


def _camera_tracking(clip):
    tracking_object = clip.tracking.objects.active
    if tracking_object is None or not tracking_object.is_camera:
        name = tracking_object.name if tracking_object is not None else "?"
        raise AddonError(f"clip {clip.name!r}: tracking object {name!r} is an object track; "
                         "select the camera tracking object to scale the camera solve")
    return tracking_object


def observations(clip, meta_path: str | os.PathLike, mat: np.ndarray) -> dict:
    """Per (track, frame) arrays: track index, clip frame, predicted and solved distances."""
    tracking_object = _camera_tracking(clip)
    rec = tracking_object.reconstruction
    if not rec.is_valid or len(rec.cameras) == 0:
        raise AddonError(f"clip {clip.name!r} has no camera solve; solve the camera first "
                         "(Movie Clip Editor → Solve Camera Motion)")
    tracks = list(tracking_object.tracks)
    bundled = [t for t in tracks if t.has_bundle]
    if not bundled:
        raise AddonError(f"clip {clip.name!r}: none of its {len(tracks)} tracks has a bundle; "
                         "solve the camera again with these tracks")
    meta = shot.load_meta(meta_path)
    if not meta or not meta.get("grid") or not meta.get("records"):
        raise AddonError(f"{meta_path}: not a UniK3D shot cache (or it has no frames yet)")
    grid = Grid(*meta["grid"])
    if tuple(clip.size) != (grid.width, grid.height):
        raise AddonError(f"clip {clip.name!r} is {clip.size[0]}x{clip.size[1]}, the shot's "
                         f"predictions are {grid.width}x{grid.height}: not the same footage")
    head, data = pc2.read(Path(meta_path).with_suffix(".pc2"))
    sample_of = {int(r["v"]): i for i, r in enumerate(meta["records"][: head["samples"]])}
    rot, move = mat[:3, :3], mat[:3, 3]
    centres = {c.frame: rot @ np.array(c.matrix, np.float64)[:3, 3] + move for c in rec.cameras}
    ids, frames, xs, ys, samples, solved = [], [], [], [], [], []
    offset = int(clip.frame_offset)
    for k, track in enumerate(bundled):
        bundle = rot @ np.array(track.bundle, np.float64) + move
        for marker in track.markers:
            f = int(marker.frame)
            sample = sample_of.get(f + offset)
            if marker.mute or f not in centres or sample is None:
                continue
            ids.append(k)
            frames.append(f)
            xs.append(marker.co[0] * grid.width)
            ys.append((1.0 - marker.co[1]) * grid.height)
            samples.append(sample)
            solved.append(float(np.linalg.norm(bundle - centres[f])))
    predicted = np.full(len(ids), np.nan)
    samples_arr = np.array(samples, np.int64)
    xs_arr, ys_arr = np.array(xs), np.array(ys)
    for s in np.unique(samples_arr):  # one frame of the cache in memory at a time
        sel = samples_arr == s
        dist = solve_scale.grid_distances(data[s], grid.shape)
        predicted[sel] = solve_scale.sample_distance(dist, grid.rows, grid.cols, xs_arr[sel], ys_arr[sel])
    return {"track": np.array(ids, np.int64), "frame": np.array(frames, np.int64),
            "predicted": predicted, "solved": np.array(solved)}


def scale_solve(clip, scene=None, meta_path: str | os.PathLike | None = None, apply: bool = True,
                max_spread: float = solve_scale.MAX_SPREAD) -> dict:
    """Measure (and with `apply`, apply) the metric scale of `clip`'s camera solve.

    Returns {"factor", "spread", "tracks", "frames", "markers", "object", "message"}. Every check
    runs before anything changes: bad input raises AddonError (one line) with the scene as it was.
    """
    scene = scene or bpy.context.scene
    if clip is None:
        raise AddonError("no movie clip: open the solved clip in the Movie Clip Editor")
    _camera_tracking(clip)
    camera = solver_camera(scene, clip)
    if camera is None:
        raise AddonError(f"clip {clip.name!r}: no object in scene {scene.name!r} follows its "
                         "solve (Camera Solver constraint); use Setup Tracking Scene first")
    target = camera.parent or camera  # what Set Scale scales
    meta_path = Path(meta_path) if meta_path else _shot_meta_for(clip, scene)
    obs = observations(clip, meta_path, _matrix_without_constraints(camera))
    result = solve_scale.estimate_scale(obs["track"], obs["frame"], obs["predicted"], obs["solved"],
                                        what=f"clip {clip.name!r}", max_spread=max_spread)
    if apply:
        target.scale = [v * result.factor for v in target.scale]
        target.location = [v * result.factor for v in target.location]
        target["unik3d_solve_scale"] = result.factor
        target["unik3d_solve_scale_spread"] = result.spread
    message = f"solve of {clip.name!r} scaled {result.describe()} on {target.name!r}"
    return {"factor": result.factor, "spread": result.spread, "tracks": result.tracks,
            "frames": result.frames, "markers": result.markers, "object": target,
            "message": message if apply else "measured " + message.replace(" scaled", "")}
