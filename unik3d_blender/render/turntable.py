"""A short orbit around a reconstruction, rendered to a movie for sharing.

Written with Blender's own FFMPEG movie output (H.264 in an MP4 container), not PyAV: Blender's
Python has no PyAV, and Blender can already encode what it renders, so the turntable works the
same in the add-on, in `blender -b` and in the bpy module. Photo-like and fisheye lenses swing to
either side of the photo's viewpoint and back (the back of a single-view reconstruction is
empty); a panorama, seen from above with its near side cut away, turns all the way round.

The orbit camera and its animation are temporary, and the scene's frame range, output settings
and camera are put back afterwards.
"""
from __future__ import annotations

import os
import shutil
import tempfile

import bpy
import numpy as np

from ..errors import AddonError

SWING_DEG = 35.0      # photo-like lenses: the orbit reaches this far to each side


def azimuths(kind: str, frames: int) -> np.ndarray:
    """The orbit's azimuth (degrees) per frame: a loop that ends where it started."""
    t = np.arange(frames) / frames
    if kind == "panorama":
        return 360.0 * t
    return SWING_DEG * np.sin(2 * np.pi * t)


def render_turntable(path: str, made: dict, *, scene: bpy.types.Scene | None = None,
                     frames: int = 48, max_size: int = 320, samples: int = 4, fps: int = 24) -> str:
    """Render `frames` frames orbiting the reconstruction `made` into the movie `path` (.mp4)."""
    from . import orbit, preview
    scene = scene or bpy.context.scene
    if not bpy.app.build_options.codec_ffmpeg:
        raise AddonError("turntable: this Blender was built without FFmpeg, so it cannot write movies")
    if not str(path).lower().endswith(".mp4"):
        raise AddonError(f"{path}: the turntable must end in .mp4")
    if frames < 2:
        raise AddonError(f"turntable: needs at least 2 frames, got {frames}")
    camera = made.get("camera")
    if camera is None or camera.type != "CAMERA":
        raise AddonError("turntable: needs the camera output")
    shown = [made.get(k) for k in ("mesh", "points") if made.get(k) is not None]
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise AddonError(f"{path}: folder {folder} does not exist")
    kind = orbit.lens_kind(camera)
    views = [orbit.orbit_view(camera, shown, azimuth_deg=float(a)) for a in azimuths(kind, frames)]
    work = tempfile.mkdtemp(prefix="unik3d_turntable_")
    cam = None
    extra = ((None, "frame_start"), (None, "frame_end"), (None, "frame_step"), (None, "frame_current"),
             ("render", "resolution_x"), ("render", "resolution_y"), ("render", "fps"),
             ("render", "use_persistent_data"), ("render", "fps_base"), ("render", "use_overwrite"),
             ("render.ffmpeg", "format"), ("render.ffmpeg", "codec"),
             ("render.ffmpeg", "constant_rate_factor"), ("render.ffmpeg", "gopsize"),
             ("render.ffmpeg", "audio_codec"))
    try:
        with preview.kept_settings(scene, extra), preview.plain_world(scene):
            preview.set_quick_cycles(scene, max_size, samples)
            render = scene.render
            # The size set outright, in even pixels (H.264 wants them even).
            scale = max_size / max(render.resolution_x, render.resolution_y, 1)
            render.resolution_x = max(2, 2 * round(render.resolution_x * scale / 2))
            render.resolution_y = max(2, 2 * round(render.resolution_y * scale / 2))
            render.resolution_percentage = 100
            cam = orbit.new_orbit_camera(views[0], scene)
            from mathutils import Matrix
            for i, view in enumerate(views):
                cam.matrix_world = Matrix(orbit.view_matrix(view).tolist())
                cam.keyframe_insert("location", frame=i + 1)
                cam.keyframe_insert("rotation_euler", frame=i + 1)
            scene.frame_start, scene.frame_end, scene.frame_step = 1, frames, 1
            render.fps, render.fps_base = int(fps), 1.0
            settings = render.image_settings
            if hasattr(settings, "media_type"):
                settings.media_type = "VIDEO"
            settings.file_format = "FFMPEG"
            settings.color_mode = "RGB"
            render.ffmpeg.format = "MPEG4"
            render.ffmpeg.codec = "H264"
            render.ffmpeg.constant_rate_factor = "MEDIUM"
            render.ffmpeg.gopsize = min(frames, 12)
            render.ffmpeg.audio_codec = "NONE"
            render.use_file_extension = False
            render.use_overwrite = True
            # Only the camera moves: keep the scene (and its BVH) loaded between frames.
            render.use_persistent_data = True
            render.filepath = os.path.join(work, "turntable_")
            scene.camera = cam
            bpy.ops.render.render(animation=True, scene=scene.name)
        made_files = [os.path.join(work, f) for f in os.listdir(work)]
        if len(made_files) != 1 or os.path.getsize(made_files[0]) == 0:
            raise AddonError(f"{path}: the turntable render wrote no movie")
        shutil.move(made_files[0], path)
    finally:
        orbit.remove_camera(cam)
        shutil.rmtree(work, ignore_errors=True)
    return path
