"""Exact camera rig: a Cycles CUSTOM (OSL) camera that renders every pixel's predicted ray.

Blender ≥ 4.5 only (`compat.HAS_CUSTOM_CAMERA`). The rays go into a float EXR (RGB = OpenCV ray,
A = 1 where the pixel has a ray) written next to the .blend — or to a temporary folder for an
unsaved file — and optionally packed so the .blend carries it; `ensure_ray_map_file` writes the
file back from the packed copy when it is missing. The OSL shader (`ray_map_camera.osl`) looks
each pixel up with nearest filtering.

The parametric fit stays stored on the camera (`unik3d_parametric`, JSON) as the fallback for
EEVEE, Workbench and Blender < 4.5: `use_parametric` / `use_exact` switch between the two.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from . import compat
from .errors import AddonError

SHADER_FILE = Path(__file__).with_name("ray_map_camera.osl")
SHADER_TEXT = "unik3d_ray_map.osl"
# Offer the exact rig when the best parametric camera is off by more than this (mean, degrees).
EXACT_THRESHOLD_DEG = 0.1


def recommend_exact(fit: Any, threshold_deg: float = EXACT_THRESHOLD_DEG) -> bool:
    """Whether to offer the exact rig for a `CameraFit`: worse than the threshold, and possible."""
    return compat.HAS_CUSTOM_CAMERA and (
        not np.isfinite(fit.residual_deg) or fit.residual_deg > threshold_deg or fit.coverage < 1.0)


def setup_camera(camera_data: Any, rays: Any, fit: Any = None, *, exact: str = "AUTO",
                 threshold_deg: float = EXACT_THRESHOLD_DEG,
                 directory: str | os.PathLike | None = None, pack: bool = True) -> tuple[Any, bool]:
    """Fit (unless given) and apply the camera; add the exact rig when asked or worth it.

    `exact`: "AUTO" (the rig when `recommend_exact`), "EXACT" (always; Blender ≥ 4.5) or
    "PARAMETRIC" (never). The parametric fit is stored on the camera either way, so
    `use_parametric` / `use_exact` can switch later. Returns (fit, whether the rig is active).
    """
    if exact not in ("AUTO", "EXACT", "PARAMETRIC"):
        raise AddonError(f"camera rig: exact must be AUTO, EXACT or PARAMETRIC, got {exact!r}")
    if fit is None:
        from .camera_fit import fit_camera
        fit = fit_camera(rays)
    fit.apply(camera_data)
    camera_data["unik3d_parametric"] = json.dumps(fit.to_dict())
    use = exact == "EXACT" or (exact == "AUTO" and recommend_exact(fit, threshold_deg))
    if use:
        build_exact_rig(camera_data, rays, fit, directory=directory, pack=pack)
    camera_data["unik3d_exact_rig"] = bool(use)
    return fit, bool(use)


def _check_rays(rays: Any) -> np.ndarray:
    arr = np.asarray(rays)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise AddonError(f"exact camera rig: rays must be an (H, W, 3) array, got shape {arr.shape}")
    if arr.dtype not in (np.float32, np.float64):
        arr = arr.astype(np.float32)
    return arr


def ray_map_pixels(rays: Any) -> np.ndarray:
    """(H, W, 4) float32 RGBA with unit rays and A = validity, rows bottom-first (Blender order)."""
    arr = _check_rays(rays)[::-1]
    # float32 throughout (a 1 MP map is written after every prediction); float64 only when
    # squaring the values could overflow float32 (rays given as far-away points).
    with np.errstate(all="ignore"):
        big = np.nanmax(np.abs(arr), initial=0.0) > 1e15
        work = arr.astype(np.float64 if big else np.float32, copy=False)
        norm = np.sqrt(np.einsum("...i,...i->...", work, work))
        valid = np.isfinite(norm) & (norm > 1e-12)
        out = np.empty(arr.shape[:2] + (4,), dtype=np.float32)
        np.divide(work, norm[..., None], out=out[..., :3], casting="unsafe")
    np.copyto(out[..., :3], 0.0, where=~valid[..., None])
    out[..., 3] = valid
    return out


def _default_directory() -> str:
    import bpy
    if bpy.data.filepath:
        return os.path.dirname(bpy.path.abspath(bpy.data.filepath))
    return os.path.join(tempfile.gettempdir(), "unik3d")


def write_ray_map(rays: Any, path: str | os.PathLike, *, pack: bool = False, name: str | None = None):
    """Write the ray map EXR (32-bit float, Non-Color) and return its `bpy.types.Image`."""
    import bpy
    pixels = ray_map_pixels(rays)
    h, w = pixels.shape[:2]
    path = os.path.abspath(os.fspath(path))
    os.makedirs(os.path.dirname(path), exist_ok=True)
    image = bpy.data.images.new(name or Path(path).stem, w, h, alpha=True, float_buffer=True,
                                is_data=True)
    image.colorspace_settings.name = "Non-Color"
    image.alpha_mode = "STRAIGHT"
    image.pixels.foreach_set(pixels.ravel())
    image.file_format = "OPEN_EXR"
    image.use_half_precision = False
    image.filepath_raw = path
    try:
        image.save()
    except RuntimeError as exc:
        bpy.data.images.remove(image)
        raise AddonError(f"exact camera rig: cannot write ray map {path}: {exc}") from None
    image.source = "FILE"
    image.filepath = path
    if pack:
        image.pack()
    return image


def _oslquery_importable() -> None:
    """The bpy module ships `oslquery` in Blender's own site-packages, off sys.path."""
    try:
        import oslquery  # noqa: F401
        return
    except ImportError:
        pass
    import bpy
    base = Path(bpy.utils.resource_path("LOCAL")) / "python" / "lib"
    for site in sorted(base.glob("python3*/site-packages")):
        if (site / "oslquery").exists() and str(site) not in sys.path:
            sys.path.append(str(site))
    try:
        import oslquery  # noqa: F401
    except ImportError:
        raise AddonError("exact camera rig: Cycles' OSL tools (oslquery) are not available in "
                         "this Blender") from None


def _shader_text():
    import bpy
    text = bpy.data.texts.get(SHADER_TEXT)
    source = SHADER_FILE.read_text()
    if text is None:
        text = bpy.data.texts.new(SHADER_TEXT)
    if text.as_string().rstrip() != source.rstrip():
        text.clear()
        text.write(source)
    return text


def _compile(camera_data: Any) -> None:
    _oslquery_importable()
    from cycles import osl  # Cycles' own compile + parameter sync for custom cameras

    messages: list[str] = []

    def report(kind, message):
        if "ERROR" in kind:
            messages.append(message)

    osl.update_custom_camera_shader(camera_data, report)
    if messages or not camera_data.custom_bytecode:
        raise AddonError("exact camera rig: the OSL camera shader did not compile: "
                         + ("; ".join(messages) or "no bytecode"))


def build_exact_rig(camera_data: Any, rays: Any, fit: Any = None, *,
                    directory: str | os.PathLike | None = None, name: str | None = None,
                    pack: bool = True) -> Any:
    """Turn `camera_data` into a CUSTOM camera that renders exactly `rays` (H, W, 3, OpenCV).

    `fit` (a `CameraFit`) is stored as the parametric fallback (see `use_parametric`). The EXR goes
    to `directory` (default: next to the saved .blend, else a temporary folder) and is packed into
    the .blend when `pack`. Returns the camera data.
    """
    if not compat.HAS_CUSTOM_CAMERA:
        raise AddonError("exact camera rig needs Blender 4.5 or newer (custom OSL cameras); "
                         "use the parametric camera")
    arr = _check_rays(rays)
    h, w = arr.shape[:2]
    base = name or camera_data.name
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in base) or "camera"
    # The file name carries a digest of the rays: two rigs of the same name (two .blend files in
    # one folder, or a rebuild) never overwrite each other's map.
    digest = hashlib.sha1(np.ascontiguousarray(arr, dtype=np.float32).tobytes()).hexdigest()[:10]
    path = os.path.join(os.fspath(directory) if directory else _default_directory(),
                        f"{safe}_rays_{digest}.exr")
    import bpy
    old = bpy.data.images.get(camera_data.get("unik3d_ray_map_image", ""))
    if old is not None and old.users <= int(old.use_fake_user):  # rebuilding: drop the old map
        bpy.data.images.remove(old)
    image = write_ray_map(arr, path, pack=pack, name=f"{base} rays")
    # Only named in a custom property, the map has no real user: without a fake user Blender
    # would drop it (packed copy and all) when the file is saved.
    image.use_fake_user = True
    if fit is not None:
        camera_data["unik3d_parametric"] = json.dumps(fit.to_dict())
    camera_data["unik3d_ray_map_image"] = image.name
    camera_data["unik3d_ray_map_resolution"] = [w, h]
    use_exact(camera_data)
    return camera_data


def use_exact(camera_data: Any) -> Any:
    """Switch a rig camera to its exact CUSTOM (OSL) form (Cycles, Blender ≥ 4.5)."""
    import bpy
    if not compat.HAS_CUSTOM_CAMERA:
        raise AddonError("exact camera rig needs Blender 4.5 or newer")
    image_name = camera_data.get("unik3d_ray_map_image")
    image = bpy.data.images.get(image_name) if image_name else None
    if image is None:
        raise AddonError(f"camera {camera_data.name!r} has no UniK3D ray map (build_exact_rig first)")
    path = ensure_ray_map_file(image)
    camera_data.type = "CUSTOM"
    camera_data.custom_mode = "INTERNAL"
    camera_data.custom_shader = _shader_text()
    # No shift/sensor games: the ray map covers the frame exactly.
    camera_data.shift_x = camera_data.shift_y = 0.0
    _compile(camera_data)
    camera_data.cycles_custom["ray_map"] = path
    camera_data["unik3d_exact_rig"] = True
    camera_data.update_tag()
    return camera_data


def use_parametric(camera_data: Any) -> Any:
    """Switch a rig camera back to the stored parametric fit (works in EEVEE and Blender 4.2)."""
    from .camera_fit import CameraFit
    stored = camera_data.get("unik3d_parametric")
    if not stored:
        raise AddonError(f"camera {camera_data.name!r} has no stored parametric fit")
    CameraFit.from_dict(json.loads(stored)).apply(camera_data)
    camera_data["unik3d_exact_rig"] = False
    return camera_data


def ensure_ray_map_file(image: Any) -> str:
    """Absolute path of the ray map on disk, writing it from the packed copy when missing."""
    import bpy
    path = bpy.path.abspath(image.filepath_raw or image.filepath)
    if not os.path.exists(path):
        if not image.packed_file:
            raise AddonError(f"ray map {path} is missing and not packed in the .blend")
        target = os.path.join(_default_directory(), os.path.basename(path) or "rays.exr")
        os.makedirs(os.path.dirname(target), exist_ok=True)
        with open(target, "wb") as fh:
            fh.write(image.packed_file.data)
        image.filepath_raw = target
        path = target
    return os.path.abspath(path)


def rig_rays(camera_data: Any, width: int, height: int) -> np.ndarray:
    """(H, W, 3) rays of a rig camera from its ray map (nearest pixel, as the shader looks up)."""
    import bpy
    image_name = camera_data.get("unik3d_ray_map_image")
    image = bpy.data.images.get(image_name) if image_name else None
    if image is None:
        raise AddonError(f"camera {camera_data.name!r} is CUSTOM but not a UniK3D ray-map rig; "
                         "its rays are only known by rendering (tests/ray_render.py)")
    w0, h0 = image.size
    px = np.empty(w0 * h0 * 4, dtype=np.float32)
    image.pixels.foreach_get(px)
    px = px.reshape(h0, w0, 4)[::-1].astype(np.float64)
    # Pixel centres of the requested grid → nearest texel, like the shader's "closest" lookup.
    cols = np.minimum(((np.arange(width) + 0.5) / width * w0).astype(int), w0 - 1)
    rows = np.minimum(((np.arange(height) + 0.5) / height * h0).astype(int), h0 - 1)
    sub = px[rows][:, cols]
    rays = sub[..., :3].copy()
    rays[sub[..., 3] < 0.5] = np.nan
    return rays


def refresh_rigs() -> int:
    """Re-point every exact rig in the file at an existing ray map (after moving the .blend).

    Meant for a `load_post` handler: a packed map is written next to the .blend when its file
    is missing, and the shader parameter follows. Returns how many rigs were updated.
    """
    import bpy
    count = 0
    for cam in bpy.data.cameras:
        name = cam.get("unik3d_ray_map_image")
        image = bpy.data.images.get(name) if name else None
        if image is None or cam.type != "CUSTOM" or "ray_map" not in cam.cycles_custom:
            continue
        try:
            path = ensure_ray_map_file(image)
        except AddonError:
            continue
        if cam.cycles_custom["ray_map"] != path:
            cam.cycles_custom["ray_map"] = path
            cam.update_tag()
            count += 1
    return count
