"""The add-on's folders are its layers (docs/ARCHITECTURE.md), and what needs no Blender works
without it.

- Every module of a numpy-only folder (`lens/`), and every other module that imports no Blender
  module itself (nor through what it imports when loaded), imports in a process where importing
  bpy, mathutils, cycles or torch fails; the ray and shot maths then run there.
- Imports go one way: a folder imports only its own modules and the folders below it (`LAYERS`),
  no module imports itself through others (imports inside functions and through importlib
  count), and no module imports another module's private names.
"""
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
# Folders whose every module must import without Blender.
NUMPY_ONLY_FOLDERS = ("lens",)
# Bottom to top: a folder (or top-level module) may import the ones before it, never after.
LAYERS = (
    "errors", "files", "choices", "validate", "compat",
    "lens", "prediction",
    "geometry", "camera", "layout", "render", "handoff",
    "worker", "pipeline", "video", "farm",
    "cli", "ui",
    "__init__", "__main__",
)
BLENDER = ("bpy", "mathutils", "bmesh", "cycles", "gpu", "bl_ui", "bl_operators")

BLOCKER = r"""
import importlib.abc, sys

class NoBlender(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("bpy", "mathutils", "bmesh", "cycles", "gpu", "torch"):
            raise ImportError(f"{name} is blocked in this test")
        return None

sys.meta_path.insert(0, NoBlender())
"""


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in sorted(PKG.rglob("*.py"))}


def _base(module: str, path: Path, level: int) -> list[str]:
    parts = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    return parts[: len(parts) - (level - 1)] if level > 1 else parts


def _targets(module: str, path: Path, node: ast.ImportFrom) -> list[tuple[str, str]]:
    """(module imported, name taken from it) for each name of a `from ... import`."""
    if node.level:
        base = ".".join(_base(module, path, node.level) + ([node.module] if node.module else []))
    else:
        base = node.module or ""
    out = []
    for alias in node.names:
        sub = f"{base}.{alias.name}"
        out.append((sub, "") if sub in MODULES else (base, alias.name))
    return out


def _relative_strings(module: str, path: Path, tree: ast.Module) -> list[str]:
    """Modules named by string for importlib: `import_module(".x", __package__)` calls and
    module-level tuples of relative names (the UI's part modules)."""
    names = []
    for node in ast.walk(tree):
        if (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) == "import_module"
                and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            names.append(node.args[0].value)
    for node in tree.body:
        value = getattr(node, "value", None)
        if isinstance(node, (ast.Assign, ast.AnnAssign)) and isinstance(value, ast.Tuple):
            names += [e.value for e in value.elts if isinstance(e, ast.Constant) and isinstance(e.value, str)
                      and e.value.startswith(".")]
    found = []
    for name in names:
        if name.startswith("."):
            level = len(name) - len(name.lstrip("."))
            full = ".".join(_base(module, path, level) + [name.lstrip(".")])
        else:
            full = name
        if full in MODULES:
            found.append(full)
    return found


def _scan(module: str, path: Path) -> dict:
    """What a module imports: package modules anywhere (`all`), at load time (`top`), private
    names, and whether it imports a Blender module itself (anywhere / at load time)."""
    tree = ast.parse(path.read_text())
    top_nodes = {id(n) for n in tree.body}
    for node in tree.body:  # `try: import x` / `if ...: import x` at module level load too
        if isinstance(node, (ast.Try, ast.If)):
            top_nodes.update(id(n) for n in ast.walk(node))
    info = {"all": set(), "top": set(), "private": [], "blender": False, "blender_top": False}
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            for target, name in _targets(module, path, node):
                if target.startswith("unik3d_blender"):
                    if target in MODULES:
                        info["all"].add(target)
                        if id(node) in top_nodes:
                            info["top"].add(target)
                    if name.startswith("_") and not name.startswith("__"):
                        info["private"].append(f"{module}: {target}.{name}")
            names = [node.module or ""] if not node.level else []
        for name in names:
            if name.split(".")[0] in BLENDER:
                info["blender"] = True
                info["blender_top"] |= id(node) in top_nodes
    info["all"].update(_relative_strings(module, path, tree))
    info["all"].discard(module)
    info["top"].discard(module)
    return info


SCANS = {module: _scan(module, path) for module, path in MODULES.items()}


def _parents(module: str) -> list[str]:
    """A package's modules load their packages' `__init__` first."""
    parts = module.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts))]


def _loads_blender(module: str, seen: set | None = None) -> bool:
    seen = set() if seen is None else seen
    if module in seen:
        return False
    seen.add(module)
    scan = SCANS[module]
    deps = scan["top"] | set(_parents(module))
    return scan["blender_top"] or any(_loads_blender(d, seen) for d in deps if d in SCANS)


def _layer(module: str) -> str:
    parts = module.split(".")
    return "__init__" if len(parts) == 1 else parts[1]


def numpy_only_modules() -> list[str]:
    return sorted(m for m in MODULES if not _loads_blender(m))


def test_numpy_only_folders_hold_no_blender_module():
    for folder in NUMPY_ONLY_FOLDERS:
        modules = [m for m in MODULES if _layer(m) == folder]
        assert len(modules) > 1, folder
        offenders = [m for m in modules if SCANS[m]["blender"]]
        assert not offenders, f"modules of the numpy-only folder {folder}/ that import Blender: {offenders}"


def test_every_module_that_needs_no_blender_imports_without_it():
    modules = numpy_only_modules()
    # The maths the architecture promises is Blender-free is among them.
    for expected in ("unik3d_blender.lens.camera_fit", "unik3d_blender.layout.floor",
                     "unik3d_blender.prediction", "unik3d_blender.pipeline.options",
                     "unik3d_blender.validate", "unik3d_blender.video.options", "unik3d_blender.video.fuse",
                     "unik3d_blender.video.stabilise", "unik3d_blender.worker.runtime.install"):
        assert expected in modules, expected
    script = BLOCKER + "import importlib, json\n" + "".join(
        f"importlib.import_module({m!r})\n" for m in modules) + (
        "print('RESULT ' + json.dumps([m for m in ('bpy', 'mathutils', 'torch') if m in sys.modules]))\n")
    res = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True,
                         timeout=120, env={**os.environ, "PYTHONPATH": str(ROOT)})
    lines = [line for line in res.stdout.splitlines() if line.startswith("RESULT ")]
    assert res.returncode == 0 and lines, res.stderr[-3000:]
    assert json.loads(lines[0][7:]) == []


MATHS = BLOCKER + r"""
import json
import numpy as np
from unik3d_blender import prediction
from unik3d_blender.lens import camera_fit, camera_json, ray_grid, rays
from unik3d_blender.video import fuse, fuse_mesh

props = {"type": "PANO", "panorama_type": "FISHEYE_EQUISOLID", "sensor_fit": "AUTO",
         "sensor_width": 36.0, "sensor_height": 24.0, "fisheye_fov": 3.0, "fisheye_lens": 10.5,
         "shift_x": 0.0, "shift_y": 0.0}
u, v = rays.pixel_grid(48, 64)
field = rays.rays_from_props(props, 64, 48)
fit = camera_fit.fit_camera(field)
doc, err = camera_json.export_camera_json(fit)
net = field[::4, ::4].astype(np.float32)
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
    "fused_views": int(fusion.result().views.max()), "band": surface.size}))
"""


def test_ray_and_shot_maths_run_where_blender_cannot_be_imported(tmp_path):
    res = subprocess.run([sys.executable, "-c", MATHS, str(tmp_path / "p.npz")], cwd=tmp_path,
                         env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True,
                         timeout=120)
    lines = [line for line in res.stdout.splitlines() if line.startswith("RESULT ")]
    assert res.returncode == 0 and lines, res.stderr[-3000:]
    out = json.loads(lines[0][7:])
    assert out["grid"] == [48, 64]
    assert out["kind"] == "FISHEYE_EQUISOLID" and out["residual"] < 1e-3
    assert out["json"] in ("Fisheye624", "MEI") and out["err"] < 0.5
    assert out["pads"] == [0, 0, 0, 0] and out["net"] == [12, 16, 3]
    assert out["fused_views"] == 2
    assert out["band"] == 7  # ± 3 voxels of 0.1 m along one ray through the surface's voxel


def test_imports_go_down_the_layers():
    unknown = sorted({_layer(m) for m in MODULES} - set(LAYERS))
    assert not unknown, f"folders missing from LAYERS (and docs/ARCHITECTURE.md): {unknown}"
    upward = []
    for module, scan in SCANS.items():
        here = LAYERS.index(_layer(module))
        for dep in scan["all"]:
            there = LAYERS.index(_layer(dep))
            if _layer(dep) != _layer(module) and there >= here:
                upward.append(f"{module} → {dep}")
    assert not upward, "imports that go up (or sideways) a layer:\n" + "\n".join(sorted(upward))


def test_no_import_cycles_and_no_private_names_across_modules():
    private = [name for scan in SCANS.values() for name in scan["private"]]
    assert not private, f"private names imported across modules: {private}"

    def reach(start: str) -> set[str]:
        seen, todo = set(), [start]
        while todo:
            for dep in SCANS[todo.pop()]["all"]:
                if dep not in seen:
                    seen.add(dep)
                    todo.append(dep)
        return seen

    cycles = sorted(m for m in MODULES if m in reach(m))
    assert not cycles, f"modules that import themselves through others: {cycles}"


def test_lens_pixel_grid_takes_height_then_width_like_model_cameras():
    from unik3d_blender.lens.rays import pixel_grid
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
