"""A second viewpoint on a reconstruction: where to put a camera that shows its depth.

The rig's own camera reproduces the photo ray for ray, so a render through it looks just like the
photo whether the distances are right or not. A camera moved around the scene shows them:

* photo-like lenses (perspective): the same lens, orbited about the point at the median distance
  straight ahead, a little higher;
* fisheyes: a plain perspective camera, pulled back behind the capture point and orbited the same
  way, so that the whole wide view fits;
* panoramas: a perspective camera well outside the capture point and above it, looking at it,
  with the near half of the surrounding shell cut away (a doll's-house view).

Everything here works on world-space numbers; `new_orbit_camera` makes the (temporary) object.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass

import bpy
import numpy as np

from ..errors import AddonError

AZIMUTH_DEG = 30.0         # how far round the orbit goes (to the right, seen from the camera)
ELEVATION_DEG = 10.0       # and how much higher it looks from
_PANO_KINDS = ("EQUIRECTANGULAR", "CENTRAL_CYLINDRICAL")
_FISHEYE_KINDS = ("FISHEYE_EQUIDISTANT", "FISHEYE_EQUISOLID", "FISHEYE_LENS_POLYNOMIAL")
_MAX_SAMPLES = 50_000


@dataclass
class OrbitView:
    """A viewpoint: camera centre, the point it looks at, and its lens."""
    kind: str                  # "pinhole", "fisheye" or "panorama": what the photo's lens was
    location: np.ndarray       # (3,) world
    target: np.ndarray         # (3,) world
    median_distance: float     # of the scene from the capture point, metres
    lens_mm: float | None      # the photo's own lens (pinholes), else None
    sensor: tuple[str, float, float] | None   # (fit, width, height) with lens_mm
    angle_deg: float           # field of view of the longer image side when lens_mm is None
    label: str                 # what the caption says about this view
    clip_start: float | None = None   # a cut-away: what is nearer than this is not drawn


def lens_kind(camera: bpy.types.Object) -> str:
    """'pinhole', 'fisheye' or 'panorama' for a rig camera (exact rigs by their parametric fit)."""
    data = camera.data
    kind = str(data.get("unik3d_fit_kind", camera.get("unik3d_fit_kind", "")))
    if data.type == "PERSP":
        return "pinhole"
    if data.type == "CUSTOM" and kind == "PERSP":
        return "pinhole"
    if kind in _PANO_KINDS or (data.type == "PANO" and getattr(data, "panorama_type", "") in _PANO_KINDS):
        return "panorama"
    hfov = camera.get("unik3d_hfov_deg")
    if kind in _FISHEYE_KINDS or hfov is None or float(hfov) <= 200.0:
        return "fisheye"
    return "panorama"


def world_points(objects) -> np.ndarray:
    """World positions of the vertices/points of `objects` (mesh or point cloud), subsampled."""
    chunks = []
    for obj in objects:
        if obj is None:
            continue
        if obj.type == "MESH":
            n = len(obj.data.vertices)
            co = np.empty(n * 3, np.float32)
            obj.data.vertices.foreach_get("co", co)
        elif obj.type == "POINTCLOUD":
            n = len(obj.data.points)
            co = np.empty(n * 3, np.float32)
            obj.data.attributes["position"].data.foreach_get("vector", co)
        else:
            continue
        co = co.reshape(-1, 3)[:: max(1, n // _MAX_SAMPLES)]
        m = np.array(obj.matrix_world, np.float64)
        chunks.append(co @ m[:3, :3].T + m[:3, 3])
    if not chunks:
        return np.zeros((0, 3))
    pts = np.concatenate(chunks)
    return pts[np.all(np.isfinite(pts), axis=1)]


def _spherical(offset: np.ndarray) -> tuple[float, float, float]:
    r = float(np.linalg.norm(offset))
    return r, math.atan2(offset[1], offset[0]), math.asin(max(-1.0, min(1.0, offset[2] / max(r, 1e-12))))


def _from_spherical(r: float, azimuth: float, elevation: float) -> np.ndarray:
    return r * np.array([math.cos(elevation) * math.cos(azimuth),
                         math.cos(elevation) * math.sin(azimuth), math.sin(elevation)])


def orbit_view(camera: bpy.types.Object, objects, *, azimuth_deg: float = AZIMUTH_DEG,
               elevation_deg: float = ELEVATION_DEG) -> OrbitView:
    """Where the second camera goes for the rig `camera` and its built `objects`."""
    pts = world_points(objects)
    if len(pts) == 0:
        raise AddonError("preview: the side view needs the mesh or points output")
    m = np.array(camera.matrix_world, np.float64)
    centre = m[:3, 3]
    forward = -m[:3, 2] / max(np.linalg.norm(m[:3, 2]), 1e-12)
    dist = float(np.median(np.linalg.norm(pts - centre, axis=1)))
    if not dist > 0:
        raise AddonError("preview: the reconstruction has no depth to show")
    kind = lens_kind(camera)
    lens_mm = sensor = clip = None
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    if kind == "panorama":
        # From outside the capture point: far behind it and above, looking at it.
        target = centre.copy()
        flat = np.array([forward[0], forward[1], 0.0])
        if np.linalg.norm(flat) < 1e-6:
            flat = np.array([0.0, 1.0, 0.0])
        offset = -flat / np.linalg.norm(flat) * 4.0 * dist
        el = math.radians(25.0) + el
        angle = 60.0
        # A panorama is a closed shell around the capture point: cut away its near side (a
        # doll's-house view), or all one would see is the outside of the shell.
        clip = 4.0 * dist - 0.15 * dist
    else:
        target = centre + forward * dist
        offset = centre - target
        if kind == "fisheye":
            offset = offset * 1.8    # behind the capture point, so the wide field fits
            angle = 75.0
        else:
            data = camera.data
            angle = 60.0
            if data.type == "PERSP":
                lens_mm = float(data.lens)
                sensor = (data.sensor_fit, float(data.sensor_width), float(data.sensor_height))
            elif data.get("unik3d_parametric"):
                # An exact rig whose lens is close to a pinhole: the fitted pinhole's lens.
                p = json.loads(data["unik3d_parametric"]).get("params", {})
                if p.get("type") == "PERSP" and "lens" in p:
                    lens_mm = float(p["lens"])
                    sensor = (p.get("sensor_fit", "AUTO"), float(p.get("sensor_width", data.sensor_width)),
                              float(p.get("sensor_height", data.sensor_height)))
    r, a0, e0 = _spherical(offset)
    location = target + _from_spherical(r, a0 + az, e0 + el)
    side = "RIGHT" if azimuth_deg >= 0 else "LEFT"
    turn = f"{abs(azimuth_deg):.0f}° {side}, {math.degrees(el):.0f}° UP"
    if kind == "pinhole":
        label = f"ORBIT {turn}"
    elif kind == "fisheye":
        label = f"PULLED BACK, {turn}, PINHOLE {angle:.0f}°"
    else:
        label = f"FROM OUTSIDE, {turn}, NEAR HALF CUT AWAY"
    return OrbitView(kind, location, target, dist, lens_mm, sensor, angle, label, clip)


def look_at(location: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The 4×4 world matrix of a Blender camera at `location` looking at `target`, world Z up."""
    fwd = np.asarray(target, float) - np.asarray(location, float)
    fwd /= max(np.linalg.norm(fwd), 1e-12)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:          # looking straight down or up
        right = np.cross(fwd, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    mat = np.eye(4)
    mat[:3, 0], mat[:3, 1], mat[:3, 2], mat[:3, 3] = right, up, -fwd, location
    return mat


def new_orbit_camera(view: OrbitView, scene: bpy.types.Scene, name: str = "UniK3D Orbit") -> bpy.types.Object:
    """A camera object for `view`, linked to `scene` (the caller removes it with `remove_camera`)."""
    from mathutils import Matrix
    data = bpy.data.cameras.new(name)
    data.type = "PERSP"
    if view.lens_mm is not None:
        data.sensor_fit, data.sensor_width, data.sensor_height = view.sensor
        data.lens = view.lens_mm
    else:
        data.sensor_fit = "AUTO"
        data.angle = math.radians(view.angle_deg)
    # Near enough for what is close to the camera, far enough for a sky at the model's range.
    data.clip_start = view.clip_start or max(1e-3, 0.01 * view.median_distance)
    data.clip_end = max(1000.0, 200.0 * view.median_distance)
    obj = bpy.data.objects.new(name, data)
    obj.matrix_world = Matrix(view_matrix(view).tolist())
    scene.collection.objects.link(obj)
    return obj


def view_matrix(view: OrbitView) -> np.ndarray:
    return look_at(view.location, view.target)


def remove_camera(obj: bpy.types.Object | None) -> None:
    """Delete a camera made by `new_orbit_camera`, its data and any animation it was given."""
    if obj is None:
        return
    try:
        data = obj.data
        anim = obj.animation_data
        action = anim.action if anim is not None else None
        bpy.data.objects.remove(obj)
        if action is not None and action.users == 0:
            bpy.data.actions.remove(action)
        if data is not None and data.users == 0:
            bpy.data.cameras.remove(data)
    except ReferenceError:
        pass
