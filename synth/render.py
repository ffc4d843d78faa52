"""One Cycles render per sample, and the ground truth read back from it.

The render is made at SUPERSAMPLE (3) times the output size with 1 sample per render pixel and a
box pixel filter of width 0.01, so every render pixel is one camera ray through (within 0.005 px
of) its centre. The RGB image is the mean of each 3×3 block (a box-filtered, anti-aliased pixel);
the ground truth comes from the block's centre render pixel, whose ray passes through the output
pixel's centre: positions, object index and ray directions are never blended across edges.

Passes: Cycles Position (world position of the first hit), Object Index (0 = nothing hit) and the
"ray" AOV that every shader, the world's included, writes (−Incoming = the camera ray direction);
the sky's rays come from that AOV, every hit's ray from its position.
"""
from __future__ import annotations

import contextlib
import os
import sys

import bpy
import numpy as np

from unik3d_blender.geometry.materials import linear_to_srgb_u8
from . import materials as mats
from .exr import read_exr

SUPERSAMPLE = 3
_LAYER = "ViewLayer"


def setup(scene, threads: int = 0) -> None:
    """Cycles settings shared by every sample (set once per session)."""
    scene.render.engine = "CYCLES"
    cyc = scene.cycles
    cyc.device = "CPU"
    # One path per render pixel; the RGB is denoised (OIDN) before the 3×3 downsample. Denoising
    # touches only the Combined pass: Position and Object Index are written by the first sample
    # alone and the AOV is never denoised, so the ground truth stays unblended.
    cyc.samples = 1
    cyc.use_adaptive_sampling = False
    cyc.use_denoising = True
    cyc.denoiser = "OPENIMAGEDENOISE"
    cyc.denoising_input_passes = "RGB_ALBEDO_NORMAL"
    cyc.denoising_prefilter = "FAST"
    cyc.pixel_filter_type = "BOX"
    cyc.filter_width = 0.01
    cyc.max_bounces = 3
    cyc.diffuse_bounces = 2
    cyc.glossy_bounces = 1
    cyc.transmission_bounces = 0
    cyc.volume_bounces = 0
    cyc.transparent_max_bounces = 0
    cyc.caustics_reflective = False
    cyc.caustics_refractive = False
    cyc.sample_clamp_indirect = 3.0
    if hasattr(cyc, "use_auto_tile"):
        cyc.use_auto_tile = False
    render = scene.render
    render.resolution_percentage = 100
    render.pixel_aspect_x = render.pixel_aspect_y = 1.0
    render.use_persistent_data = True
    render.film_transparent = False
    if threads:
        render.threads_mode = "FIXED"
        render.threads = threads
    settings = render.image_settings
    if hasattr(settings, "media_type"):  # 5.0: multilayer EXR is a media type
        settings.media_type = "MULTI_LAYER_IMAGE"
    else:
        settings.file_format = "OPEN_EXR_MULTILAYER"
    settings.exr_codec = "NONE"
    settings.color_depth = "32"
    layer = scene.view_layers[0]
    layer.name = _LAYER
    layer.use_pass_position = True
    layer.use_pass_object_index = True
    for name in ("use_pass_z", "use_pass_normal", "use_pass_mist"):
        setattr(layer, name, False)
    if mats.RAY_AOV not in layer.aovs:
        aov = layer.aovs.add()
        aov.name = mats.RAY_AOV
        aov.type = "COLOR"
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"


def set_resolution(scene, spec: dict) -> None:
    """Render size (×SUPERSAMPLE) and, for the square-frame equidistant fisheye, the crop window."""
    width, height = spec["size"]
    render = scene.render
    blender = spec["blender"]
    if "frame" in blender:
        fw, fh = blender["frame"]
        off_x, off_y = blender["crop"]
        render.resolution_x, render.resolution_y = fw * SUPERSAMPLE, fh * SUPERSAMPLE
        render.use_border = True
        render.use_crop_to_border = True
        # Border fractions are of the full frame, y measured from the bottom.
        render.border_min_x = off_x / fw
        render.border_max_x = (off_x + width) / fw
        render.border_min_y = (fh - off_y - height) / fh
        render.border_max_y = (fh - off_y) / fh
    else:
        render.resolution_x, render.resolution_y = width * SUPERSAMPLE, height * SUPERSAMPLE
        render.use_border = False
        render.use_crop_to_border = False


@contextlib.contextmanager
def _quiet_stdout():
    """Blender prints a "Saved: ..." line per render on the C-level stdout; keep a long run's
    output to the generator's own progress lines (stderr stays untouched)."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:  # no real stdout (embedded): nothing to silence
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def render_arrays(scene, camera_obj, exr_path: str, exposure_key: float = 0.75,
                  exposure: float | None = None) -> dict:
    """Render the current scene and return RGB + ground truth at the output size.

    Returns `image` (H,W,3) uint8, `rays` (H,W,3) float32 unit OpenCV rays (NaN where the lens
    sees nothing), `distance`, `depth` (H,W) float32 (NaN where no surface), `mask` (H,W) bool,
    `object_index` (H,W) uint16 (0 = sky / nothing), `exposure` (the scale applied before sRGB:
    from `exposure_key` by auto-exposure, or `exposure` itself when given — a clip keeps its
    first frame's, so the movie does not pump).
    """
    scene.render.filepath = exr_path
    with _quiet_stdout():
        bpy.ops.render.render(write_still=True)
    planes = read_exr(exr_path)
    os.remove(exr_path)

    def get(pass_name: str, chans: str) -> np.ndarray:
        return np.stack([planes[f"{_LAYER}.{pass_name}.{c}"] for c in chans], -1)

    s = SUPERSAMPLE
    rgb = get("Combined", "RGB")
    hs, ws = rgb.shape[:2]
    h, w = hs // s, ws // s
    rgb = rgb[: h * s, : w * s].reshape(h, s, w, s, 3).mean(axis=(1, 3))
    centre = (slice(s // 2, h * s, s), slice(s // 2, w * s, s))
    pos = get("Position", "XYZ")[centre].astype(np.float64)
    index = np.rint(planes[f"{_LAYER}.Object Index.X"][centre]).astype(np.uint16)
    aov = get(mats.RAY_AOV, "RGB")[centre].astype(np.float64)

    m = np.array(camera_obj.matrix_world, dtype=np.float64)
    rot, origin = m[:3, :3], m[:3, 3]
    # World → Blender camera-local (−Z forward, +Y up) → OpenCV (x right, y down, z forward).
    to_cv = np.diag([1.0, -1.0, -1.0]) @ rot.T
    points = (pos - origin) @ to_cv.T
    dirs = aov @ to_cv.T
    hit = index > 0
    distance = np.linalg.norm(points, axis=-1)
    dir_norm = np.linalg.norm(dirs, axis=-1)
    seen = hit | (dir_norm > 0.5)  # no AOV at all: the lens maps no ray to this pixel
    rays = np.where(hit[..., None], points / np.maximum(distance, 1e-12)[..., None],
                    dirs / np.maximum(dir_norm, 1e-12)[..., None])
    rays[~seen] = np.nan
    distance = np.where(hit, distance, np.nan)
    depth = np.where(hit, points[..., 2], np.nan)

    # Photographic auto-exposure: the 97th luminance percentile of the lens' area maps to
    # `exposure_key` (the raw renders vary a lot between a lamp-lit room and a sunny street).
    lum = rgb @ np.array([0.2126, 0.7152, 0.0722])
    if exposure is None:
        ref = float(np.percentile(lum[seen], 97)) if seen.any() else 1.0
        exposure = exposure_key / max(ref, 1e-6)
    image = linear_to_srgb_u8(rgb * exposure)
    image[~seen] = 0
    return {"image": image, "rays": rays.astype(np.float32), "distance": distance.astype(np.float32),
            "depth": depth.astype(np.float32), "mask": hit, "object_index": index,
            "exposure": exposure, "ray_aov_check": _aov_agreement(dirs, points, hit)}


def _aov_agreement(dirs: np.ndarray, points: np.ndarray, hit: np.ndarray) -> float:
    """Largest angle (degrees) between the AOV ray and the position ray over hit pixels."""
    if not hit.any():
        return 0.0
    a = dirs[hit] / np.linalg.norm(dirs[hit], axis=-1, keepdims=True)
    b = points[hit] / np.linalg.norm(points[hit], axis=-1, keepdims=True)
    return float(np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0))).max())
