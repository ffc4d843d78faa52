"""Exact camera rig: a Cycles CUSTOM (OSL) camera that renders every pixel's predicted ray.

Blender ≥ 4.5 only (`compat.HAS_CUSTOM_CAMERA`). The rays go into a float EXR (RGB = OpenCV ray,
A = 1 where the texel has a ray) written next to the .blend — or to a temporary folder for an
unsaved file — and optionally packed so the .blend carries it; `ensure_ray_map_file` writes the
file back from the packed copy when it is missing.

Two map layouts (`unik3d_ray_map_layout` on the camera), both read by `ray_map_camera.osl`:

* "NETWORK": the rays on the network's own grid (~0.6 MP whatever the photo's size) with the
  paddings the photo got; the shader repeats the official resize (bilinear, align_corners=False,
  cropped, renormalised; `ray_grid`), so every full-size pixel gets exactly its predicted ray.
* "FULL" (files made before, and predictions without network rays): one texel per photo pixel,
  nearest lookup.

The parametric fit stays stored on the camera (`unik3d_parametric`, JSON) as the fallback for
EEVEE, Workbench and Blender < 4.5: `use_parametric` / `use_exact` switch between the two.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from .. import choices, compat
from ..errors import AddonError
from ..lens import ray_grid
from ..lens.camera_fit import CameraFit, RayField
from .ray_map import NETWORK, map_image, rig_rays  # noqa: F401  (rig_rays: public here too)
from .rays import fit_camera

SHADER_FILE = Path(__file__).with_name("ray_map_camera.osl")
SHADER_TEXT = "unik3d_ray_map.osl"
# Offer the exact rig when the best parametric camera is off by more than this (mean, degrees).
EXACT_THRESHOLD_DEG = 0.1
# When to build the exact rig, as the CLI (`--exact-rig auto|always|never`) and the operator say.
EXACT_MODES = choices.values(choices.EXACT_RIG)


def recommend_exact(fit: Any, threshold_deg: float = EXACT_THRESHOLD_DEG) -> bool:
    """Whether to offer the exact rig for a `CameraFit`: worse than the threshold, and possible."""
    return compat.HAS_CUSTOM_CAMERA and (
        not np.isfinite(fit.residual_deg) or fit.residual_deg > threshold_deg or fit.coverage < 1.0)


def planned_camera(rays: Any, exact: str = "AUTO") -> tuple[str | None, bool]:
    """What the build will make of a prediction's rays, decided as `setup_camera` decides: (the
    fitted panorama type, None for a pinhole; whether the exact rig takes over). For refusals
    that depend on the lens, before the build."""
    fit = fit_camera(rays)
    kind = fit.params.get("panorama_type") if fit.is_panorama else None
    return kind, exact == "ALWAYS" or (exact == "AUTO" and recommend_exact(fit))


def setup_camera(camera_data: Any, rays: Any, fit: CameraFit | None = None, *, exact: str = "AUTO",
                 threshold_deg: float = EXACT_THRESHOLD_DEG,
                 directory: str | os.PathLike | None = None, pack: bool = True,
                 net_rays: Any = None, paddings: Any = None) -> tuple[CameraFit, bool]:
    """Fit (unless given) and apply the camera; add the exact rig when asked or worth it.

    `exact`: one of EXACT_MODES — "AUTO" (the rig when `recommend_exact`), "ALWAYS" (Blender
    ≥ 4.5) or "NEVER". The parametric fit is stored on the camera either way, so
    `use_parametric` / `use_exact` can switch later. `net_rays` + `paddings` (the prediction's
    network-resolution rays) give the small "NETWORK" map, else the map is `rays` at full size.
    `rays`: the (H, W, 3) field, or a `RayField` (a prediction sent as samples) with `net_rays`.
    Returns (fit, whether the rig is active).
    """
    if exact not in EXACT_MODES:
        raise AddonError(f"camera rig: exact must be {', '.join(EXACT_MODES)}, got {exact!r}")
    if fit is None:
        fit = fit_camera(rays)
    fit.apply(camera_data)
    camera_data["unik3d_parametric"] = json.dumps(fit.to_dict())
    use = exact == "ALWAYS" or (exact == "AUTO" and recommend_exact(fit, threshold_deg))
    if use:
        build_exact_rig(camera_data, rays, fit, directory=directory, pack=pack,
                        net_rays=net_rays, paddings=paddings)
    camera_data["unik3d_exact_rig"] = bool(use)
    return fit, bool(use)


def _check_rays(rays: Any) -> np.ndarray:
    arr = np.asarray(rays)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise AddonError(f"exact camera rig: rays must be an (H, W, 3) array, got shape {arr.shape}")
    if arr.dtype not in (np.float32, np.float64):
        arr = arr.astype(np.float32)
    return arr


def net_map_pixels(net_rays: Any) -> np.ndarray:
    """(Hn, Wn, 4) float32 RGBA of a network map, rows bottom-first: the rays as they are (the
    official resize blends them before renormalising, so they must not be normalised here; a
    known camera's zero rays in the padding stay zero) and A = 1 where finite."""
    arr = np.asarray(net_rays, dtype=np.float32)[::-1]
    out = np.empty(arr.shape[:2] + (4,), dtype=np.float32)
    valid = np.isfinite(arr).all(axis=-1)
    out[..., :3] = np.where(valid[..., None], arr, 0.0)
    out[..., 3] = valid
    return out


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


def write_ray_map(rays: Any, path: str | os.PathLike, *, pack: bool = False, name: str | None = None,
                  pixels: np.ndarray | None = None):
    """Write the ray map EXR (32-bit float, Non-Color) and return its `bpy.types.Image`.

    `pixels`: the RGBA rows bottom-first as they are to be stored (default: `ray_map_pixels(rays)`)."""
    import bpy
    if pixels is None:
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

    # Cycles compiles an internal shader to a temporary .oso it never removes (checked with
    # bpy 5.0.1): compile inside a folder of our own and remove that.
    work = tempfile.mkdtemp(prefix="unik3d_osl_")
    saved, tempfile.tempdir = tempfile.tempdir, work
    try:
        osl.update_custom_camera_shader(camera_data, report)
    finally:
        tempfile.tempdir = saved
        shutil.rmtree(work, ignore_errors=True)
    if messages or not camera_data.custom_bytecode:
        raise AddonError("exact camera rig: the OSL camera shader did not compile: "
                         + ("; ".join(messages) or "no bytecode"))


def build_exact_rig(camera_data: Any, rays: Any, fit: CameraFit | None = None, *,
                    directory: str | os.PathLike | None = None, name: str | None = None,
                    pack: bool = True, net_rays: Any = None, paddings: Any = None) -> Any:
    """Turn `camera_data` into a CUSTOM camera that renders exactly `rays` (H, W, 3, OpenCV).

    With `net_rays` (Hn, Wn, 3) and `paddings` (left, right, top, bottom) — what the network
    predicted, of which `rays` is the official resize — only the network map is stored and the
    shader resizes it per pixel ("NETWORK" layout); otherwise `rays` themselves ("FULL").
    `fit` (a `CameraFit`) is stored as the parametric fallback (see `use_parametric`). The EXR goes
    to `directory` (default: next to the saved .blend, else a temporary folder) and is packed into
    the .blend when `pack`. Returns the camera data.
    """
    if not compat.HAS_CUSTOM_CAMERA:
        raise AddonError("exact camera rig needs Blender 4.5 or newer (custom OSL cameras); "
                         "use the parametric camera")
    if isinstance(rays, RayField):   # a sampled prediction: the network map decides every ray
        if net_rays is None:
            raise AddonError("exact camera rig: a ray field known at some pixels only needs its network map")
        arr, h, w = None, rays.height, rays.width
    else:
        arr = _check_rays(rays)
        h, w = arr.shape[:2]
    if net_rays is not None:
        net, pads = ray_grid.check_net_map(net_rays, paddings, h, w, "exact camera rig")
        pixels = net_map_pixels(net)
        # The map, its placement and the frame size decide every ray: the name's digest covers all.
        digest_src = pixels.tobytes() + np.array(pads + (w, h), np.int64).tobytes()
    else:
        pixels = ray_map_pixels(arr)
        pads = None
        digest_src = pixels.tobytes()
    base = name or camera_data.name
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in base) or "camera"
    # The file name carries a digest of the map: two rigs of the same name (two .blend files in
    # one folder, or a rebuild) never overwrite each other's map.
    digest = hashlib.sha1(digest_src).hexdigest()[:10]
    path = os.path.join(os.fspath(directory) if directory else _default_directory(),
                        f"{safe}_rays_{digest}.exr")
    import bpy
    old = bpy.data.images.get(camera_data.get("unik3d_ray_map_image", ""))
    if old is not None and old.users <= int(old.use_fake_user):  # rebuilding: drop the old map
        bpy.data.images.remove(old)
    image = write_ray_map(arr, path, pack=pack, name=f"{base} rays", pixels=pixels)
    # Only named in a custom property, the map has no real user: without a fake user Blender
    # would drop it (packed copy and all) when the file is saved.
    image.use_fake_user = True
    if fit is not None:
        camera_data["unik3d_parametric"] = json.dumps(fit.to_dict())
    camera_data["unik3d_ray_map_image"] = image.name
    camera_data["unik3d_ray_map_resolution"] = [w, h]     # the frame it renders (photo size)
    if pads is not None:
        camera_data["unik3d_ray_map_layout"] = NETWORK
        camera_data["unik3d_ray_map_paddings"] = list(pads)
    else:
        for key in ("unik3d_ray_map_layout", "unik3d_ray_map_paddings"):
            if key in camera_data:
                del camera_data[key]
    use_exact(camera_data)
    return camera_data


def shader_parameters(camera_data: Any, image: Any) -> dict[str, Any]:
    """The OSL parameters that place the camera's map in the frame (see ray_map_camera.osl)."""
    if camera_data.get("unik3d_ray_map_layout") != NETWORK:
        return {"bilinear": 0, "map_width": 1, "map_height": 1, "scale_x": 1.0, "offset_x": 0.0,
                "scale_y": 1.0, "offset_y": 0.0}
    w, h = (int(v) for v in camera_data["unik3d_ray_map_resolution"])
    pads = tuple(int(v) for v in camera_data["unik3d_ray_map_paddings"])
    hp, wp = ray_grid.padded_size(h, w, pads)
    return {"bilinear": 1, "map_width": int(image.size[0]), "map_height": int(image.size[1]),
            "scale_x": w / wp, "offset_x": pads[0] / wp, "scale_y": h / hp, "offset_y": pads[2] / hp}


def use_exact(camera_data: Any) -> Any:
    """Switch a rig camera to its exact CUSTOM (OSL) form (Cycles, Blender ≥ 4.5)."""
    if not compat.HAS_CUSTOM_CAMERA:
        raise AddonError("exact camera rig needs Blender 4.5 or newer")
    image = map_image(camera_data)
    if image is None:
        raise AddonError(f"camera {camera_data.name!r} has no UniK3D ray map (build_exact_rig first)")
    path = ensure_ray_map_file(image)
    camera_data.type = "CUSTOM"
    camera_data.custom_mode = "INTERNAL"
    camera_data.custom_shader = _shader_text()
    # No shift/sensor games: the ray map covers the frame exactly.
    camera_data.shift_x = camera_data.shift_y = 0.0
    _compile(camera_data)
    params = camera_data.cycles_custom
    params["ray_map"] = path
    for key, value in shader_parameters(camera_data, image).items():
        params[key] = value
    camera_data["unik3d_exact_rig"] = True
    camera_data.update_tag()
    return camera_data


def use_parametric(camera_data: Any) -> Any:
    """Switch a rig camera back to the stored parametric fit (works in EEVEE and Blender 4.2)."""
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
