"""A prediction → the rig in the scene: camera, point cloud, mesh, in one new collection.

The steps, in order: check the inputs; make the numpy arrays (camera fit, mesh and cloud) side
by side in threads, touching nothing; then the Blender side, which only copies finished arrays
in: image, collection and rig, camera, points, mesh, provenance, and last the scene settings.
A failure anywhere removes whatever was created, so the scene is as it was.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Callable, Iterable

import bpy

from ..camera import rig
from ..camera.rays import fit_camera
from ..errors import AddonError
from ..geometry import materials, mesh, points
from ..layout import floor
from ..layout import placement as layout
from ..prediction import PixelSource, Prediction, SampledPrediction
from .cleanup import remove_ids
from .options import ReconstructOptions
from .prebuild import PARTS, Prebuilt

Progress = Callable[[str, float], None]


@dataclass
class _Arrays:
    """What the numpy step made: the camera fit and the mesh and cloud arrays (None if unasked)."""
    fit: object = None
    geo: object = None
    cloud: object = None
    floor: object = None      # floor.FloorFit when an align other than level was asked


class Reconstruction(dict):
    """What a build made, by role — "collection", "rig", and per output "camera" / "mesh" /
    "points" / "rays", plus "image" and the materials — and what actually ran: `align`
    ("floor" or "level", whatever was asked) with `align_note` saying why; `precision`,
    `precision_note` (fast fell back to exact), `demo` (the bundled demo model) and `timings`
    when the network ran (`ReconstructJob` fills them)."""

    def __init__(self, made: dict | None = None) -> None:
        super().__init__(made or {})
        self.align = "level"
        self.align_note = ""
        self.precision: str | None = None
        self.precision_note: str | None = None
        self.demo = False
        self.timings: dict[str, float] = {}


def grid_steps(opts: ReconstructOptions, height: int, width: int) -> tuple[int, int]:
    """(mesh step, points step) of a build of a height × width prediction."""
    return (opts.mesh_step or mesh.auto_step(height, width),
            opts.points_step or points.auto_step(height, width))


def build_from_prediction(pred: PixelSource, name: str, outputs: Iterable[str] | None = None, *,
                          options: ReconstructOptions | None = None,
                          scene: bpy.types.Scene | None = None, image: bpy.types.Image | None = None,
                          fit=None, progress: Progress | None = None, metadata: dict | None = None,
                          prebuilt: Prebuilt | None = None, **option_fields: Any) -> Reconstruction:
    """Build the rig for `pred` into a new collection named `name` (made unique by Blender).

    What to build comes as one `ReconstructOptions` (`options`) or as its fields (`outputs`,
    `mesh_step`, `points_step`, `max_stretch`, `exact_rig`, `ray_map_dir`, `align`, `scale`,
    `passes`: the compositing passes EXR, written once the rig is placed, ...), checked once,
    when the options are made. `image` reuses an existing image datablock for the materials
    and the camera background instead of packing the prediction's pixels.
    `exact_rig`: "auto" (the exact OSL camera when no parametric one reproduces the rays, Blender
    ≥ 4.5), "always" or "never"; its ray-map EXR goes to `ray_map_dir` (default: next to the saved
    .blend, else a temporary folder) and is packed into the file. `prebuilt`: a `Prebuilt` made
    from the same image while the network ran; this build owns it from here on (uses what fits,
    removes the rest, and all of it on failure). `align` and `scale` place the rig (layout/).
    Returns a `Reconstruction`: the datablocks by role, and what was done."""
    if outputs is not None:
        option_fields["outputs"] = outputs
    try:
        opts = ReconstructOptions.make(options, **option_fields)
    except AddonError:
        if prebuilt is not None:
            prebuilt.discard()
        raise
    if not isinstance(pred, (Prediction, SampledPrediction)):
        raise AddonError(f"expected a Prediction, got {type(pred).__name__}")
    if not isinstance(name, str) or not name.strip():
        raise AddonError("the reconstruction needs a non-empty name")
    rig.check_supported(opts.exact_rig)
    opts.check_image_size(pred.height, pred.width)
    mesh_step, points_step = grid_steps(opts, pred.height, pred.width)
    max_stretch = opts.max_stretch or mesh.DEFAULT_MAX_STRETCH
    if image is not None and not isinstance(image, bpy.types.Image):
        raise AddonError(f"image must be a bpy Image datablock, got {type(image).__name__}")
    outputs = opts.outputs
    if ("mesh" in outputs or "points" in outputs) and not _has_points(pred):
        raise AddonError(f"{pred.source or 'prediction'}: no finite 3D points to build")
    scene = scene or bpy.context.scene
    if scene is None:
        raise AddonError("no scene to build into")

    pre = _adopt(prebuilt, pred, mesh_step, points_step)
    created: list = list(pre.ids) if pre is not None else []
    report = progress or (lambda stage, fraction: None)
    try:
        arrays = _arrays(pred, outputs, fit, mesh_step, points_step, pre, opts.align)
        chosen, note = layout.decide(arrays.floor, opts.align)  # `floor` without a floor fails here
        report("build", 0.0)
        name = name.strip()
        result = _rig(pred, name, outputs, scene, image, pre, arrays, opts.exact_rig, opts.ray_map_dir,
                      created)
        report("build", 0.2)
        # Points before the mesh: converting them updates the view layer, which would otherwise
        # also evaluate the mesh's Geometry Nodes cleanup for nothing.
        if "points" in outputs:
            _points(pred, name, result, points_step, pre, arrays, created)
        report("build", 0.6)
        if "mesh" in outputs:
            _mesh(pred, name, result, mesh_step, max_stretch, pre, arrays, created)
        layout.place(result["rig"], arrays.floor, chosen, note)
        if opts.scale is not None and opts.scale != 1.0:
            layout.scale_rig(result["rig"], opts.scale)
        _provenance(result["rig"], pred, metadata)
        if opts.passes:
            from ..handoff.photo import write_prediction_passes
            write_prediction_passes(opts.passes, pred, result["rig"], up_axis=opts.up_axis,
                                    half=opts.passes_half, fit=arrays.fit)
        _scene_settings(scene, pred, result)
        if pre is not None:
            # Prebuilt parts this build did not use (the user's own image shown, a prediction
            # with invalid pixels, ...).
            used = [result.get("image"), result.get("points"), result["mesh"].data if "mesh" in result else None]
            pre.discard([p for p in PARTS if getattr(pre, p) is not None and getattr(pre, p) not in used])
        report("build", 1.0)
        made = Reconstruction(result)
        made.align, made.align_note = chosen, note
        return made
    except BaseException:
        remove_ids(created)
        raise


def _has_points(pred: PixelSource) -> bool:
    """Whether any pixel has a finite point at a positive distance: a sampled prediction is
    only sent when every pixel has."""
    if isinstance(pred, SampledPrediction):
        return True
    return bool(mesh.finite_mask(pred.points, None, pred.distance).any())


def _adopt(prebuilt: Prebuilt | None, pred: PixelSource, mesh_step: int, points_step: int) -> Prebuilt | None:
    """`prebuilt` when it was made for this prediction's image and grid and is intact; else it is
    removed and None returned."""
    if prebuilt is None:
        return None
    if prebuilt.alive() and prebuilt.matches(pred.height, pred.width, mesh_step, points_step):
        return prebuilt
    prebuilt.discard()
    return None


def _arrays(pred: PixelSource, outputs: tuple[str, ...], fit, mesh_step: int, points_step: int,
            pre: Prebuilt | None, align: str = "level") -> _Arrays:
    """The numpy work, side by side in threads (numpy releases the GIL); touches no Blender data."""
    with ThreadPoolExecutor(max_workers=4) as pool:
        floor_job = (pool.submit(floor.fit_floor, pred.full("points"), pred.full("confidence"))
                     if align != "level" else None)
        fit_job = pool.submit(fit_camera, pred.ray_field()) if "camera" in outputs and fit is None else None
        geo_job = (pool.submit(mesh.grid_geometry, pred, mesh_step, pre is None or pre.mesh is None)
                   if "mesh" in outputs else None)
        cloud_job = (pool.submit(points.cloud_arrays, pred, points_step, pre is None or pre.cloud is None)
                     if "points" in outputs else None)
        return _Arrays(fit=fit_job.result() if fit_job is not None else fit,
                       geo=geo_job.result() if geo_job is not None else None,
                       cloud=cloud_job.result() if cloud_job is not None else None,
                       floor=floor_job.result() if floor_job is not None else None)


def _rig(pred: PixelSource, name: str, outputs: tuple[str, ...], scene: bpy.types.Scene,
         image: bpy.types.Image | None, pre: Prebuilt | None, arrays: _Arrays, exact_rig: str,
         ray_map_dir, created: list) -> dict[str, bpy.types.ID]:
    """The photo, the collection, the rig empty, the camera and the ray fan."""
    img = image
    if img is None and pre is not None and pre.image is not None:
        img = pre.image
    if img is None and pred.image is not None:
        img = materials.new_image(name, pred.image)
        created.append(img)
    result: dict[str, bpy.types.ID] = {}
    if img is not None:
        result["image"] = img
    coll = rig.new_collection(name, scene, created)
    result["collection"] = coll
    rig_obj = rig.new_rig_empty(f"{name} Rig", coll, created)
    result["rig"] = rig_obj
    if "camera" in outputs:
        cam = rig.build_camera(pred, f"{name} Camera", img, created, fit=arrays.fit, exact_rig=exact_rig,
                               directory=ray_map_dir)
        rig.attach(cam, rig_obj, coll)
        result["camera"] = cam
    if "rays" in outputs:
        result["rays"] = rig.build_ray_fan(pred, f"{name} Ray Fan", rig_obj, coll, created)
    return result


def _points(pred: PixelSource, name: str, result: dict, step: int, pre: Prebuilt | None, arrays: _Arrays,
            created: list) -> None:
    mean = (0.6, 0.6, 0.6)
    if pred.image is not None:
        mean = tuple(float(v) for v in materials.srgb_to_linear(
            pred.image[::8, ::8].reshape(-1, 3)).mean(axis=0))
    pmat = materials.attribute_material(f"{name} Points", points.COLOR_ATTRIBUTE, mean)
    created.append(pmat)
    result["points_material"] = pmat
    pts = points.build_points_object(pred, f"{name} Points", step=step, material=pmat, created=created,
                                     arrays=arrays.cloud, prebuilt=pre.cloud if pre is not None else None)
    rig.attach(pts, result["rig"], result["collection"])
    result["points"] = pts


def _mesh(pred: PixelSource, name: str, result: dict, step: int, max_stretch: float,
          pre: Prebuilt | None, arrays: _Arrays, created: list) -> None:
    mat = materials.image_material(f"{name} Photo", result.get("image"))
    created.append(mat)
    result["material"] = mat
    mesh_obj = mesh.build_mesh_object(pred, f"{name} Mesh", step=step, max_stretch=max_stretch,
                                      material=mat, created=created, geo=arrays.geo,
                                      prebuilt=pre.mesh if pre is not None else None)
    rig.attach(mesh_obj, result["rig"], result["collection"])
    result["mesh"] = mesh_obj


def _provenance(rig_obj: bpy.types.Object, pred: PixelSource, metadata: dict | None) -> None:
    """Where the reconstruction came from, on the rig, for scripts and for the user."""
    rig_obj["unik3d_size"] = [pred.width, pred.height]
    for key, value in (metadata or {}).items():
        if value is not None:
            rig_obj[f"unik3d_{key}"] = value


def _scene_settings(scene: bpy.types.Scene, pred: PixelSource, result: dict) -> None:
    """Last, so that nothing can fail after the user's scene settings changed."""
    rig.set_render_size(scene, pred.width, pred.height)
    if "camera" in result and scene.camera is None:
        scene.camera = result["camera"]
