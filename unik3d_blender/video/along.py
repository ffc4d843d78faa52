"""A shot along an animated camera: the rig follows a tracked camera, so that every frame's
camera-local geometry lands in world space.

The shot's cache is camera-local (Blender camera axes), whatever camera it is shown along, so the
same cache serves a static rig and a tracked one. The rig copies the tracked camera's world
location and rotation through constraints (evaluated by Blender at every frame, so it follows
keyframes, a Camera Solver constraint, parents or drivers frame-exactly) but not its scale: the
predictions are metric and a solve scaled by Set Scale (or Scale Solve to Metres) carries that
scale on the camera object. The tracked camera itself is only read, never changed; the
reconstructed lens goes to the rig's own camera, which rides with the rig.
"""
from __future__ import annotations

from ..errors import AddonError

LOCATION = "UniK3D Along Camera (location)"
ROTATION = "UniK3D Along Camera (rotation)"


def _animated(obj) -> bool:
    """Whether anything can move the object over time: keys, drivers or constraints on it or on
    one of its parents."""
    while obj is not None:
        ad = obj.animation_data
        if ad is not None and (ad.action is not None or len(ad.drivers) or len(ad.nla_tracks)):
            return True
        if any(not con.mute for con in obj.constraints):
            return True
        obj = obj.parent
    return False


def check_camera(scene, name: str | None):
    """The animated camera object called `name` in `scene` (None when no name is given)."""
    if not name:
        return None
    obj = scene.objects.get(name)
    if obj is None:
        raise AddonError(f"along camera {name!r}: no object of that name in scene {scene.name!r}")
    if obj.type != "CAMERA":
        raise AddonError(f"along camera {name!r} is a {obj.type.lower()} object, not a camera")
    if not _animated(obj):
        raise AddonError(f"along camera {name!r} is not animated (no keys, drivers or constraints); "
                         "choose the tracked camera")
    return obj


def attach(rig, camera) -> None:
    """Make the rig follow `camera` (or, with None, stand still again where it was built)."""
    for key in (LOCATION, ROTATION):
        con = rig.constraints.get(key)
        if con is not None:
            rig.constraints.remove(con)
    if camera is None:
        rig.pop("unik3d_along_camera", None)
        return
    loc = rig.constraints.new("COPY_LOCATION")
    loc.name = LOCATION
    rot = rig.constraints.new("COPY_ROTATION")
    rot.name = ROTATION
    rot.mix_mode = "REPLACE"
    for con in (loc, rot):
        con.target = camera
        con.target_space = con.owner_space = "WORLD"
    rig["unik3d_along_camera"] = camera.name


def along_name(rig) -> str | None:
    return rig.get("unik3d_along_camera") if rig is not None else None
