"""A tracked shot for tests and benchmarks: a numbered plate (a movie whose frames can be told
apart), a camera keyed along a known path, and a Movie Clip solved by Blender's own solver with
markers that are exact projections of points on the analytic set (`moving_set`).

PyAV makes the plate; the Blender parts need bpy and import it when called.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .moving_set import Truth


def frame_image(k: int, w: int = 64, h: int = 48) -> np.ndarray:
    """Frame k (1-based) of the plate: red 20·k, green 255−20·k, a blue left half and a blue
    gradient (so geometry varies over the picture, not only between frames)."""
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = min(255, 20 * k)
    img[..., 1] = max(0, 255 - 20 * k)
    img[:, : w // 2, 2] = 200
    img[..., 2] += (np.arange(w, dtype=np.uint8) // 4)[None, :]
    return img


def frame_number(image: np.ndarray) -> int:
    """The frame number `frame_image` painted, read back (survives lossy compression)."""
    return int(round(float(np.mean(image[..., 0])) / 20.0))


def make_clip(path: Path, n: int = 8, w: int = 64, h: int = 48, codec: str = "ffv1",
              fps: int = 24) -> Path:
    """Write an n-frame plate of `frame_image` frames to `path`."""
    import av
    pix = {"ffv1": "bgr0", "png": "rgb24", "libx264": "yuv420p", "mpeg4": "yuv420p"}[codec]
    container = av.open(str(path), "w")
    stream = container.add_stream(codec, rate=fps)
    stream.width, stream.height, stream.pix_fmt = w, h, pix
    for k in range(1, n + 1):
        for packet in stream.encode(av.VideoFrame.from_ndarray(frame_image(k, w, h), format="rgb24")):
            container.mux(packet)
    for packet in stream.encode():
        container.mux(packet)
    container.close()
    return path


def keyed_camera(scene, truth: Truth, name: str = "Tracked", start: int = 1, scale: float = 1.0):
    """A camera keyed at timeline frame start + v − 1 with the truth's pose of frame v, as a
    camera imported from a tracker would be; `scale` on the object as Set Scale leaves it."""
    import bpy
    from mathutils import Matrix
    cam = bpy.data.objects.new(name, bpy.data.cameras.new(name))
    scene.collection.objects.link(cam)
    cam.rotation_mode = "QUATERNION"
    for v in range(1, truth.n + 1):
        loc, rot, _ = Matrix(truth.camera_matrix(v).tolist()).decompose()
        cam.location, cam.rotation_quaternion = loc, rot
        cam.scale = (scale,) * 3
        t = v + start - 1
        cam.keyframe_insert("location", frame=t)
        cam.keyframe_insert("rotation_quaternion", frame=t)
    return cam


def clip_context(clip):
    import bpy
    win = bpy.context.window_manager.windows[0]
    area = win.screen.areas[0]
    area.type = "CLIP_EDITOR"
    space = area.spaces.active
    space.clip = clip
    region = next(r for r in area.regions if r.type == "WINDOW")
    return bpy.context.temp_override(window=win, area=area, region=region, space_data=space,
                                     edit_movieclip=clip)


def add_tracks(clip, truth: Truth, points: np.ndarray, prefix: str = "T") -> None:
    """A track per world point, with a marker at every frame where the truth's camera sees it."""
    tracking = clip.tracking
    for j, point in enumerate(points):
        track = None
        for f in range(1, truth.n + 1):
            xy, seen = truth.project(f, point[None])
            if not seen[0]:
                continue
            co = (xy[0, 0] / truth.width, 1.0 - xy[0, 1] / truth.height)
            if track is None:
                track = tracking.tracks.new(name=f"{prefix}{j}", frame=f)
                track.markers[0].co = co
            else:
                track.markers.insert_frame(f, co=co)


def solved_clip(movie: Path, truth: Truth, solve: bool = True):
    """The plate as a Movie Clip with the truth's lens and 40 exact tracks, solved by Blender
    (RuntimeError when the solve fails or is off by more than 0.01 px)."""
    import bpy
    clip = bpy.data.movieclips.load(str(movie), check_existing=False)
    cam = clip.tracking.camera
    cam.sensor_width = 36.0
    cam.focal_length = truth.f_px * 36.0 / truth.width
    cam.k1 = cam.k2 = cam.k3 = 0.0
    add_tracks(clip, truth, truth.track_points(40))
    obj = clip.tracking.objects.active
    obj.keyframe_a, obj.keyframe_b = 1, truth.n
    clip.tracking.settings.use_keyframe_selection = False
    if solve:
        with clip_context(clip):
            if bpy.ops.clip.solve_camera() != {"FINISHED"}:
                raise RuntimeError("Blender's camera solve did not finish")
        if not (obj.reconstruction.is_valid and obj.reconstruction.average_error < 0.01):
            raise RuntimeError(f"the camera solve is off by {obj.reconstruction.average_error} px")
    return clip


def solver_camera(scene, clip, scale: float = 1.0, name: str = "Solved"):
    """A camera following the clip's solve through a Camera Solver constraint, scaled by `scale`
    and moved as a user might have (the solve's own scale is its solver's choice)."""
    import bpy
    cam = bpy.data.objects.new(name, bpy.data.cameras.new(name))
    scene.collection.objects.link(cam)
    con = cam.constraints.new("CAMERA_SOLVER")
    con.use_active_clip = False
    con.clip = clip
    scene.camera = cam
    cam.location = (0.3, -0.2, 0.1)
    cam.scale = (scale, scale, scale)
    return cam
