"""Blender 4.2 LTS, the oldest version the manifest allows: the add-on registers, builds a
reconstruction (mesh, point cloud through Geometry Nodes "Mesh to Points", camera) where the rays
say, and the extension zip validates and installs there.

Runs in a subprocess with `.venv42/bin/python` (bpy 4.2, made by `scripts/setup42.sh`; the
`run42` fixture in conftest.py); skipped when that venv is absent.
"""
from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from tests.packaging import build_zip

ROOT = Path(__file__).resolve().parents[1]
PY42 = ROOT / ".venv42" / "bin" / "python"


_BUILD = r'''
import json, sys
sys.path.insert(0, sys.argv[1])
import numpy as np
import bpy

r = {"version": list(bpy.app.version)}
bpy.ops.wm.read_homefile(use_empty=True)
import unik3d_blender
unik3d_blender.register()
r["ops"] = sorted(dir(bpy.ops.unik3d))
r["prefs_registered"] = hasattr(bpy.types, "UNIK3D_AddonPreferences") or any(
    c.__name__ == "UNIK3D_AddonPreferences" for c in bpy.types.AddonPreferences.__subclasses__())
r["import_menu"] = any((getattr(f, "__module__", "") or "").startswith("unik3d_blender")
                       for f in bpy.types.TOPBAR_MT_file_import._dyn_ui_initialize())
from unik3d_blender.ui.settings import get_settings
r["settings"] = {k: get_settings()[k] for k in ("model_source", "device", "resolution_level")}

from unik3d_blender.prediction import Prediction
from unik3d_blender.pipeline.reconstruct import build_from_prediction

# A 8x6 pinhole view of two walls: 2 m on the left half, 20 m on the right (a depth jump).
h, w, f = 6, 8, 6.0
u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
rays = np.stack([(u - w / 2) / f, (v - h / 2) / f, np.ones_like(u)], -1)
rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
dist = np.full((h, w), 2.0, np.float32)
dist[:, w // 2:] = 20.0
img = np.zeros((h, w, 3), np.uint8)
img[..., 0] = np.arange(w) * 30
img[..., 1] = (np.arange(h) * 40)[:, None]
pred = Prediction.from_rays(rays, dist, image=img)
before = {name: len(getattr(bpy.data, name)) for name in ("objects", "meshes", "collections")}
res = build_from_prediction(pred, "T42", ("mesh", "points", "camera"), mesh_step=1)
r["roles"] = {k: getattr(v, "type", None) for k, v in res.items() if hasattr(v, "type")}
r["new_objects"] = len(bpy.data.objects) - before["objects"]

cv = (rays * dist[..., None]).reshape(-1, 3)
expected = np.stack([cv[:, 0], cv[:, 2], -cv[:, 1]], -1)  # OpenCV camera frame -> Blender world
dg = bpy.context.evaluated_depsgraph_get()

def world_positions(data, matrix):
    co = np.empty(len(data.attributes["position"].data) * 3, np.float32)
    data.attributes["position"].data.foreach_get("vector", co)
    co = co.reshape(-1, 3)
    m = np.array(matrix)
    return co @ m[:3, :3].T + m[:3, 3]

def max_gap(actual, wanted):
    # every expected point has an actual point at it, and the counts match
    d = np.linalg.norm(actual[:, None, :] - wanted[None, :, :], axis=-1)
    return float(max(d.min(0).max(), d.min(1).max()))

mesh_obj = res["mesh"]
r["mesh_vertices"] = len(mesh_obj.data.vertices)
r["mesh_gap"] = max_gap(world_positions(mesh_obj.data, mesh_obj.matrix_world), expected)
ev_mesh = mesh_obj.evaluated_get(dg).data
r["mesh_faces"], r["mesh_faces_evaluated"] = len(mesh_obj.data.polygons), len(ev_mesh.polygons)
r["mesh_uv"] = len(mesh_obj.data.uv_layers)

# Depsgraph instances only live while iterating: read what we need inside the loop.
clouds = []
for inst in dg.object_instances:
    if inst.object.type == "POINTCLOUD" and inst.object.original == res["points"]:
        cloud = inst.object.data
        clouds.append({"points": len(cloud.points),
                       "gap": max_gap(world_positions(cloud, inst.matrix_world.copy()), expected),
                       "attrs": sorted(a.name for a in cloud.attributes)})
r["cloud_instances"] = len(clouds)
if clouds:
    r["cloud_points"], r["cloud_gap"], r["cloud_attrs"] = clouds[0]["points"], clouds[0]["gap"], clouds[0]["attrs"]
# The same from a prebuild (the head start built while the network runs).
from unik3d_blender.pipeline.prebuild import prebuild
pre = prebuild(img, "P42", ("mesh", "points", "camera"), mesh_step=1)
pre_cloud = pre.cloud
res2 = build_from_prediction(pred, "P42", ("mesh", "points", "camera"), mesh_step=1, prebuilt=pre)
r["prebuilt_used"] = res2["points"] == pre_cloud
r["prebuilt_mesh_gap"] = max_gap(world_positions(res2["mesh"].data, res2["mesh"].matrix_world), expected)
dg = bpy.context.evaluated_depsgraph_get()
gaps = [max_gap(world_positions(inst.object.data, inst.matrix_world.copy()), expected)
        for inst in dg.object_instances
        if inst.object.type == "POINTCLOUD" and inst.object.original == res2["points"]]
r["prebuilt_cloud_gaps"] = gaps
r["prebuilt_cloud_material"] = [m.name for m in res2["points"].data.materials]
cam = res["camera"]
r["camera"] = {"type": cam.data.type, "lens": cam.data.lens, "sensor": cam.data.sensor_width,
               "forward": list(cam.matrix_world.to_3x3() @ __import__("mathutils").Vector((0, 0, -1)))}
unik3d_blender.unregister()
r["ops_after"] = sorted(dir(bpy.ops.unik3d))
print("RESULT " + json.dumps(r))
'''


def test_registers_and_builds_in_blender_42(run42) -> None:
    r = run42(_BUILD)
    assert r["version"][:2] == [4, 2]
    assert {"reconstruct_image", "check_worker", "download_weights", "reconstruct_strip"} <= set(r["ops"])
    assert r["prefs_registered"] and r["import_menu"]
    assert r["settings"] == {"model_source": "DEFAULT", "device": "cpu", "resolution_level": 9}
    assert r["roles"]["rig"] == "EMPTY" and r["roles"]["camera"] == "CAMERA" and r["roles"]["mesh"] == "MESH"
    assert r["new_objects"] == 4  # rig, camera, mesh, points
    # Every vertex and every point sits where its ray says, in world space (Z up, looking +Y).
    assert r["mesh_vertices"] == 48 and r["mesh_gap"] < 1e-4
    assert r["cloud_instances"] == 1 and r["cloud_points"] == 48 and r["cloud_gap"] < 1e-4
    assert {"Color", "confidence", "radius"} <= set(r["cloud_attrs"])
    # The 5 rows x 1 column of cells across the 2 m / 20 m jump lose their 10 triangles.
    assert r["mesh_faces"] == 70 and r["mesh_faces_evaluated"] == 60
    assert r["mesh_uv"] >= 1
    # The fitted lens is the rays' focal length: f = 6 px over the 8 px width of the sensor.
    assert r["camera"]["type"] == "PERSP"
    assert r["camera"]["lens"] * 8 / r["camera"]["sensor"] == pytest.approx(6.0, rel=1e-4)
    fwd = r["camera"]["forward"]
    assert fwd[1] > 0.999 and abs(fwd[0]) < 1e-3 and abs(fwd[2]) < 1e-3
    assert r["ops_after"] == []
    assert r["prebuilt_used"] and r["prebuilt_mesh_gap"] < 1e-4
    assert len(r["prebuilt_cloud_gaps"]) == 1 and r["prebuilt_cloud_gaps"][0] < 1e-4
    assert r["prebuilt_cloud_material"] == ["P42 Points"]


_INSTALL = r'''
import json, os, sys
import bpy, addon_utils
zip_path = sys.argv[2]
r = {}
repos = bpy.context.preferences.extensions.repos
index = [x.module for x in repos].index("user_default")
r["install"] = sorted(bpy.ops.extensions.package_install_files(
    filepath=zip_path, repo="user_default", enable_on_install=True))
module = "bl_ext.user_default.unik3d"
r["enabled"] = module in bpy.context.preferences.addons
r["ops"] = sorted(dir(bpy.ops.unik3d))
addon_utils.disable(module, default_set=True)
r["ops_after_disable"] = sorted(dir(bpy.ops.unik3d))
r["uninstall"] = sorted(bpy.ops.extensions.package_uninstall(repo_index=index, pkg_id="unik3d"))
r["gone"] = not os.path.exists(os.path.join(os.environ["BLENDER_USER_RESOURCES"], "extensions",
                                            "user_default", "unik3d"))
print("RESULT " + json.dumps(r))
'''


def test_zip_validates_and_installs_in_blender_42(tmp_path: Path, run42) -> None:
    zip_path = build_zip(tmp_path)
    ext42 = next((ROOT / ".venv42" / "lib").glob("python3*/site-packages/bpy/4.2/scripts/addons_core/"
                                                  "bl_pkg/cli/blender_ext.py"))
    check = subprocess.run([str(PY42), str(ext42), "validate", str(zip_path)], capture_output=True,
                           text=True, timeout=120)
    assert check.returncode == 0, check.stdout + check.stderr
    user = tmp_path / "user42"
    user.mkdir()
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(user))
    r = run42(_INSTALL, str(zip_path), env=env)
    assert r["install"] == ["FINISHED"] and r["enabled"]
    assert {"reconstruct_image", "check_worker", "download_weights", "reconstruct_strip"} <= set(r["ops"])
    assert r["ops_after_disable"] == []
    assert r["uninstall"] == ["FINISHED"] and r["gone"]
