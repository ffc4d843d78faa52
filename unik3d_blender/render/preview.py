"""Quick Cycles renders of a reconstruction (CPU, few samples) to PNG.

* `render_preview`: one render through the rig camera (it reproduces the photo).
* `render_views`: one PNG with two panels side by side, the photo's own view and a view from a
  second camera orbited around the reconstruction (`orbit.py`), which shows whether the depth is
  right, with captions saying which panel is which and which model made it.

The scene's render settings, camera and world are changed only for the duration of the render and
restored after, and the second camera is removed again, so previewing never alters the user's
file.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import struct
import tempfile
import zlib
from typing import Iterator

import bpy
import numpy as np

from ..errors import AddonError

# Settings touched for the preview: (owner attribute path, property name).
_SAVED = (("render", "engine"), ("render", "resolution_percentage"), ("render", "filepath"),
          ("render", "film_transparent"), ("render", "use_file_extension"),
          ("render.image_settings", "media_type"),
          ("render.image_settings", "file_format"), ("render.image_settings", "color_mode"),
          ("view_settings", "view_transform"), ("view_settings", "look"),
          ("cycles", "device"), ("cycles", "samples"), ("cycles", "use_denoising"),
          ("cycles", "use_adaptive_sampling"), (None, "camera"), (None, "world"))

BACKGROUND = (0.18, 0.18, 0.2)         # the backdrop behind the side view (sRGB, 0-1)


def _owner(scene: bpy.types.Scene, path: str | None):
    obj = scene
    for part in (path.split(".") if path else ()):
        obj = getattr(obj, part)
    return obj


@contextlib.contextmanager
def kept_settings(scene: bpy.types.Scene, extra: tuple = ()) -> Iterator[None]:
    """Everything in `_SAVED` (+ `extra`) is put back as it was when the block ends."""
    saved = []
    for owner_path, name in _SAVED + tuple(extra):
        try:
            saved.append((owner_path, name, getattr(_owner(scene, owner_path), name)))
        except AttributeError:
            pass
    results = {i.name for i in bpy.data.images if i.type == "RENDER_RESULT"}
    try:
        yield
    finally:
        # A render makes a "Render Result" image: drop it again unless the file had one.
        for img in [i for i in bpy.data.images if i.type == "RENDER_RESULT" and i.name not in results]:
            bpy.data.images.remove(img)
        for owner_path, name, value in reversed(saved):
            try:
                setattr(_owner(scene, owner_path), name, value)
            except (AttributeError, TypeError, ValueError):
                pass


@contextlib.contextmanager
def plain_world(scene: bpy.types.Scene, color=BACKGROUND) -> Iterator[None]:
    """A flat backdrop while rendering (a temporary world, removed after; the scene's own world
    is put back by `kept_settings`)."""
    from .. import compat
    from ..geometry.materials import srgb_to_linear
    world = bpy.data.worlds.new("UniK3D Preview Backdrop")
    try:
        compat.enable_nodes(world)
        lin = [float(v) for v in srgb_to_linear(np.rint(np.array([color]) * 255).astype(np.uint8))[0]]
        world.color = lin
        bg = world.node_tree.nodes.get("Background") if world.node_tree else None
        if bg is not None:
            bg.inputs[0].default_value = (*lin, 1.0)
        scene.world = world
        yield
    finally:
        if scene.world == world:
            scene.world = None
        bpy.data.worlds.remove(world)


def set_quick_cycles(scene: bpy.types.Scene, max_size: int, samples: int) -> None:
    """Cycles on the CPU, `samples` samples, at most `max_size` pixels on the long side, the
    materials' colours shown as they are. Call inside `kept_settings`."""
    render = scene.render
    render.engine = "CYCLES"
    longest = max(render.resolution_x, render.resolution_y, 1)
    render.resolution_percentage = max(1, min(100, int(100 * max_size / longest)))
    render.film_transparent = False
    # The materials emit the photo's colours: show them as they are (no filmic curve).
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.cycles.device = "CPU"
    scene.cycles.samples = int(samples)
    scene.cycles.use_denoising = False
    scene.cycles.use_adaptive_sampling = True


def _still_png(scene: bpy.types.Scene, path: str) -> None:
    settings = scene.render.image_settings
    if hasattr(settings, "media_type"):        # 5.0: the media type picks the formats offered
        settings.media_type = "IMAGE"
    settings.file_format = "PNG"
    settings.color_mode = "RGB"
    scene.render.use_file_extension = False
    scene.render.filepath = os.path.abspath(path)
    bpy.ops.render.render(write_still=True, scene=scene.name)
    if not os.path.isfile(path):
        raise AddonError(f"{path}: the preview render wrote no file")


def _check_folder(path: str) -> None:
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise AddonError(f"{path}: folder {folder} does not exist")


def render_preview(path: str, *, scene: bpy.types.Scene | None = None,
                   camera: bpy.types.Object | None = None, max_size: int = 480,
                   samples: int = 16) -> str:
    """Render `camera` (default: the scene camera) at most `max_size` pixels on the long side."""
    scene = scene or bpy.context.scene
    camera = camera or scene.camera
    if camera is None or camera.type != "CAMERA":
        raise AddonError("preview: no camera to render through (build with the 'camera' output)")
    _check_folder(path)
    with kept_settings(scene):
        set_quick_cycles(scene, max_size, samples)
        scene.camera = camera
        _still_png(scene, path)
    return path


# -- two panels ------------------------------------------------------------------------------------
def model_label(rig: bpy.types.Object | None) -> str:
    """Which model made the rig, as the caption says it."""
    if rig is None or rig.get("unik3d_demo_weights") is None:
        return "MODEL: NOT RECORDED (BUILT FROM A PREDICTION)"
    if rig.get("unik3d_demo_weights"):
        return "MODEL: BUNDLED DEMO (SMALL, SYNTHETIC TRAINING ONLY: NOT REAL GEOMETRY)"
    arch = str(rig.get("unik3d_arch", "") or "").upper()
    name = os.path.basename(str(rig.get("unik3d_weights", "") or "").rstrip("/\\"))
    return f"MODEL: OFFICIAL UNIK3D {arch} CHECKPOINT {name}".rstrip()


def read_png(path: str) -> np.ndarray:
    """An 8-bit PNG as (H, W, 3) float 0-1, top row first (through a temporary image datablock)."""
    img = bpy.data.images.load(path, check_existing=False)
    try:
        w, h = img.size
        buf = np.empty(w * h * img.channels, np.float32)
        img.pixels.foreach_get(buf)
        return buf.reshape(h, w, img.channels)[::-1, :, :3].copy()
    finally:
        bpy.data.images.remove(img)


def write_png(path: str, rgb: np.ndarray) -> None:
    """(H, W, 3) float 0-1, top row first → an 8-bit RGB PNG (no image datablock needed)."""
    px = np.clip(np.rint(np.asarray(rgb)[..., :3] * 255.0), 0, 255).astype(np.uint8)
    h, w = px.shape[:2]
    raw = np.concatenate([np.zeros((h, 1), np.uint8), px.reshape(h, w * 3)], axis=1).tobytes()

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def compose_panels(left: np.ndarray, right: np.ndarray, captions: tuple[str, str], footer: str,
                   gap: int = 4) -> tuple[np.ndarray, list[tuple[int, int, int, int]]]:
    """Two renders side by side over a caption bar; returns the canvas and the panels' boxes
    (x0, y0, x1, y1), the captions under each panel and the footer across the bottom."""
    from .bitmap_font import GLYPH_H
    h = max(left.shape[0], right.shape[0])
    scale = 2 if h >= 360 else 1
    line = (GLYPH_H + 4) * scale
    bar = 2 * line + 4 * scale
    width = left.shape[1] + gap + right.shape[1]
    canvas = np.zeros((h + bar, width, 3), np.float32)
    canvas[:] = 0.08
    boxes = []
    x = 0
    for panel, caption in zip((left, right), captions):
        ph, pw = panel.shape[:2]
        canvas[:ph, x:x + pw] = panel
        boxes.append((x, 0, x + pw, ph))
        _caption(canvas, caption, x + 3 * scale, h + 2 * scale, scale, x + pw)
        x += pw + gap
    _caption(canvas, footer, 3 * scale, h + line + 2 * scale, scale, width, color=(1.0, 0.85, 0.4))
    return canvas, boxes


def _caption(canvas: np.ndarray, text: str, x: int, y: int, scale: int, x_end: int,
             color=(1.0, 1.0, 1.0)) -> None:
    from .bitmap_font import GLYPH_W, draw_text
    room = max(0, (x_end - x) // ((GLYPH_W + 1) * scale))
    if len(text) > room:                 # clip at the panel's edge, marking the cut
        text = text[: max(0, room - 2)] + ".." if room > 2 else text[:room]
    draw_text(canvas, text, x, y, scale=scale, color=color)


def render_views(path: str, made: dict, *, scene: bpy.types.Scene | None = None,
                 max_size: int = 480, samples: int = 16, azimuth_deg: float | None = None,
                 elevation_deg: float | None = None) -> dict:
    """The two-panel preview of a reconstruction `made` (what `build_from_prediction` returns:
    its camera plus the mesh and/or points) as one PNG at `path`.

    Returns {"path", "panels": [(x0, y0, x1, y1) photo view, ... side view], "view": OrbitView}.
    """
    from . import orbit
    scene = scene or bpy.context.scene
    camera = made.get("camera")
    if camera is None or camera.type != "CAMERA":
        raise AddonError("preview: no camera to render through (build with the 'camera' output)")
    shown = [made.get(k) for k in ("mesh", "points") if made.get(k) is not None]
    _check_folder(path)
    kw = {}
    if azimuth_deg is not None:
        kw["azimuth_deg"] = azimuth_deg
    if elevation_deg is not None:
        kw["elevation_deg"] = elevation_deg
    view = orbit.orbit_view(camera, shown, **kw)
    work = tempfile.mkdtemp(prefix="unik3d_preview_")
    side = None
    try:
        with kept_settings(scene, ((("render", "use_persistent_data"),))), plain_world(scene):
            set_quick_cycles(scene, max_size, samples)
            # Only the camera changes between the two renders: keep the scene loaded.
            scene.render.use_persistent_data = True
            scene.camera = camera
            _still_png(scene, os.path.join(work, "photo.png"))
            side = orbit.new_orbit_camera(view, scene)
            scene.camera = side
            _still_png(scene, os.path.join(work, "side.png"))
        photo_px = read_png(os.path.join(work, "photo.png"))
        side_px = read_png(os.path.join(work, "side.png"))
    finally:
        orbit.remove_camera(side)
        shutil.rmtree(work, ignore_errors=True)
    canvas, boxes = compose_panels(
        photo_px, side_px, ("PHOTO VIEW (THE RECONSTRUCTED CAMERA)", "SIDE VIEW: " + view.label),
        model_label(made.get("rig")))
    write_png(path, canvas)
    return {"path": path, "panels": boxes, "view": view}
