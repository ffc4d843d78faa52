"""The add-on's ray maths works without Blender, and its modules form layers: the lens maths,
camera fit, camera JSON, ray grid and prediction import without bpy (checked in a process where
`import bpy` fails), no module imports one above it (also not inside a function), and nothing
imports another module's private names."""
from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "unik3d_blender"
NUMPY_ONLY = ("lens", "camera_fit", "camera_json", "prediction", "ray_grid", "ray_map")

SCRIPT = r"""
import importlib.abc, json, sys

class NoBlender(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("bpy", "mathutils", "cycles", "torch"):
            raise ImportError(f"{name} is blocked in this test")
        return None

sys.meta_path.insert(0, NoBlender())
import numpy as np
from unik3d_blender import camera_fit, camera_json, lens, prediction, ray_grid
from unik3d_blender.video import attrs, fuse, fuse_mesh, grid, pc2, solve_scale, stabilise

props = {"type": "PANO", "panorama_type": "FISHEYE_EQUISOLID", "sensor_fit": "AUTO",
         "sensor_width": 36.0, "sensor_height": 24.0, "fisheye_fov": 3.0, "fisheye_lens": 10.5,
         "shift_x": 0.0, "shift_y": 0.0}
u, v = lens.pixel_grid(48, 64)
rays = lens.rays_from_props(props, 64, 48)
fit = camera_fit.fit_camera(rays)
doc, err = camera_json.export_camera_json(fit)
net = rays[::4, ::4].astype(np.float32)
net[~np.isfinite(net)] = 0.0
full = ray_grid.upsample_rays(net, (0, 0, 0, 0), 48, 64)
pred = prediction.Prediction.from_rays(full, np.ones((48, 64)), net_rays=net, paddings=(0, 0, 0, 0))
pred.save(sys.argv[1])
back = prediction.Prediction.load(sys.argv[1])
# The shot maths: two views of the same points fuse into the same voxels.
fusion = fuse.VoxelFusion(0.5)
pts = np.random.default_rng(0).uniform(-2, 2, (100, 3))
fusion.add(pts)
fusion.add(pts + 1e-3)
surface = fuse_mesh.SurfaceFusion(0.1)
surface.add(np.zeros(3), np.array([[0.0, 0.0, 1.0]]), np.array([1.0]))
print("RESULT " + json.dumps({
    "grid": list(u.shape), "kind": fit.kind, "residual": fit.residual_deg, "json": doc["name"],
    "err": err, "pads": list(back.paddings), "net": list(back.net_rays.shape),
    "fused_views": int(fusion.result().views.max()), "band": surface.size,
    "blocked": [m for m in ("bpy", "mathutils", "torch") if m in sys.modules]}))
"""


def test_numpy_only_modules_work_where_bpy_cannot_be_imported(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    res = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path / "p.npz")], cwd=tmp_path,
                         env=env, capture_output=True, text=True, timeout=120)
    lines = [line for line in res.stdout.splitlines() if line.startswith("RESULT ")]
    assert res.returncode == 0 and lines, res.stderr[-3000:]
    out = json.loads(lines[0][7:])
    assert out["grid"] == [48, 64]
    assert out["kind"] == "FISHEYE_EQUISOLID" and out["residual"] < 1e-3
    assert out["json"] in ("Fisheye624", "MEI") and out["err"] < 0.5
    assert out["pads"] == [0, 0, 0, 0] and out["net"] == [12, 16, 3]
    assert out["fused_views"] == 2
    assert out["band"] == 7  # ± 3 voxels of 0.1 m along one ray through the surface's voxel
    assert out["blocked"] == []


def _imports(path: Path) -> tuple[set[str], list[str]]:
    """(sibling modules imported anywhere in the file, private names imported from them)."""
    tree = ast.parse(path.read_text())
    # lens.render_rays renders with Cycles to check the maths: a test helper, not the layer.
    tree.body = [n for n in tree.body if getattr(n, "name", None) != "render_rays"]
    mods: set[str] = set()
    private: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 1:
            if node.module:
                mods.add(node.module.split(".")[0])
                private += [f"{node.module}.{a.name}" for a in node.names if a.name.startswith("_")]
            else:
                mods.update(a.name for a in node.names)
    return mods, private


def test_no_import_cycles_and_no_private_names_across_modules():
    graph = {p.stem: _imports(p) for p in PKG.glob("*.py") if p.stem != "__init__"}
    private = [name for _, (_, names) in graph.items() for name in names]
    assert not private, f"private names imported across modules: {private}"

    def reach(start: str) -> set[str]:
        seen, todo = set(), [start]
        while todo:
            for dep in graph.get(todo.pop(), (set(),))[0]:
                if dep in graph and dep not in seen:
                    seen.add(dep)
                    todo.append(dep)
        return seen

    # No module of the package imports itself through others (the camera side: lens maths →
    # fit → JSON → OSL rig → rig; the pipeline: options → job → build → prebuild → cleanup).
    cycles = sorted(m for m in graph if m in reach(m))
    assert not cycles, f"modules that import themselves through others: {cycles}"
    # The numpy-only layer never reaches a bpy-level module.
    for mod in NUMPY_ONLY:
        assert reach(mod) <= set(NUMPY_ONLY) | {"errors"}, (mod, reach(mod))


def test_lens_pixel_grid_takes_height_then_width_like_model_cameras():
    from unik3d_blender.lens import pixel_grid
    u, v = pixel_grid(2, 3)
    assert u.shape == v.shape == (2, 3)
    np.testing.assert_array_equal(u[0], [0.5, 1.5, 2.5])
    np.testing.assert_array_equal(v[:, 0], [0.5, 1.5])
    torch = pytest.importorskip("torch")
    from model.cameras import pixel_grid as model_grid
    uv = model_grid(2, 3).numpy()
    np.testing.assert_array_equal(uv[..., 0], u)
    np.testing.assert_array_equal(uv[..., 1], v)
    del torch


def test_predictions_read_as_written_and_bad_files_are_one_line(tmp_path):
    from unik3d_blender.errors import AddonError
    from unik3d_blender.prediction import Prediction, read_npz
    arrays = {"points": np.arange(24, dtype=np.float32).reshape(2, 4, 3),
              "fortran": np.asfortranarray(np.ones((3, 5), np.float64)),
              "image": np.full((2, 4, 3), 7, np.uint8), "paddings": np.array([0, 1, 2, 3])}
    for save in (np.savez, np.savez_compressed):
        save(tmp_path / "a.npz", **arrays)
        got = read_npz(str(tmp_path / "a.npz"))
        assert sorted(got) == sorted(arrays)
        for key, value in arrays.items():
            assert got[key].dtype == value.dtype
            np.testing.assert_array_equal(got[key], value)
    np.savez(tmp_path / "obj.npz", points=np.array([object(), object()]))
    with pytest.raises(AddonError, match="obj.npz: not a readable prediction .npz"):
        Prediction.load(tmp_path / "obj.npz")
    data = (tmp_path / "a.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(AddonError, match="cut.npz: not a readable prediction .npz"):
        Prediction.load(tmp_path / "cut.npz")
