"""The extension as a user gets it: Blender's own tool builds the zip from a clean copy of the
repository, validates it, and bpy 5.0 installs, enables, disables and uninstalls it in a throwaway
BLENDER_USER_RESOURCES (set in a subprocess, because bpy reads it when it is imported)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from tests.packaging import build_zip, run_blender_ext

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def built_zip(tmp_path_factory) -> Path:
    return build_zip(tmp_path_factory.mktemp("ext"))


def test_source_manifest_validates() -> None:
    res = run_blender_ext("validate", str(ROOT), cwd=ROOT)
    assert res.returncode == 0, res.stdout + res.stderr


def test_zip_validates(built_zip: Path) -> None:
    res = run_blender_ext("validate", str(built_zip), cwd=built_zip.parent)
    assert res.returncode == 0, res.stdout + res.stderr
    assert built_zip.name == "unik3d-0.1.0.zip" or built_zip.name.startswith("unik3d-")


# What an artist installs: the extension shell, the add-on and the inference package. The
# whitelist in blender_manifest.toml must give exactly these top-level entries.
SHIPPED_TOP_LEVEL = {"__init__.py", "blender_manifest.toml", "LICENSE", "README.md", "unik3d_blender", "model"}
# Modules that only develop, train, evaluate or test the model; none of them may ship.
DEV_MODULES = {"train", "train_data", "losses", "ema", "finetune", "evaluate", "metrics", "dataset",
               "fixture_weights", "ray_render", "frame_runner", "hf_fake_hub", "packaging", "conftest"}


def test_zip_ships_exactly_the_runtime(built_zip: Path) -> None:
    names = zipfile.ZipFile(built_zip).namelist()
    print(f"\n{built_zip.name}: {built_zip.stat().st_size / 1e6:.1f} MB, {len(names)} files")
    for required in ("blender_manifest.toml", "__init__.py", "unik3d_blender/__init__.py",
                     "unik3d_blender/ui/__init__.py", "model/__init__.py", "model/worker.py",
                     "model/weights_demo/model.safetensors", "unik3d_blender/camera/ray_map_camera.osl"):
        assert required in names, f"{required} missing from the zip"
    assert {n.split("/", 1)[0] for n in names} == SHIPPED_TOP_LEVEL
    stems = {Path(n).stem for n in names if n.endswith(".py")}
    assert not stems & DEV_MODULES, f"development modules shipped: {sorted(stems & DEV_MODULES)}"
    assert not [n for n in names if "/synth/" in n or n.startswith(("synth/", "training/", "tests/"))]
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc")]
    # Test helpers live under tests/: the shipped modules no longer define them.
    zf = zipfile.ZipFile(built_zip)
    assert b"def render_rays" not in zf.read("unik3d_blender/lens/rays.py")
    assert b"def threaded_runner" not in zf.read("unik3d_blender/video/shot.py")


_LIFECYCLE = r'''
import json, os, sys
import bpy, addon_utils

zip_path, user = sys.argv[1], sys.argv[2]
result = {}

def files_under(root):
    out = set()
    for folder, dirs, files in os.walk(root):
        for f in files:
            out.add(os.path.relpath(os.path.join(folder, f), root))
    return out

before = files_under(user)
repos = bpy.context.preferences.extensions.repos
repo_index = [r.module for r in repos].index("user_default")
result["install"] = sorted(bpy.ops.extensions.package_install_files(
    filepath=zip_path, repo="user_default", enable_on_install=True))
module = "bl_ext.user_default.unik3d"
result["enabled"] = module in bpy.context.preferences.addons
result["ops"] = sorted(dir(bpy.ops.unik3d))
addon = bpy.context.preferences.addons.get(module)
result["prefs_class"] = type(addon.preferences).__name__ if addon and addon.preferences else None
settings_mod = sys.modules[module + ".unik3d_blender.ui.settings"]
result["settings_from_prefs"] = settings_mod.get_settings()["model_source"]
addon.preferences.resolution_level = 4
result["level_after_edit"] = settings_mod.get_settings()["resolution_level"]
result["weights_dir"] = settings_mod.weights_dir()
result["installed_files"] = sorted(files_under(os.path.join(user, "extensions", "user_default", "unik3d")))
# The worker runs from the installed folder (model/ ships inside the extension).
client = sys.modules[module + ".unik3d_blender.worker.client"]
result["worker_root"] = str(client.PROJECT_ROOT)
try:
    result["hello"] = client.check_worker(sys.executable)
except Exception as exc:
    result["hello"] = {"error": str(exc)}
import_menu = [getattr(f, "__module__", "") for f in bpy.types.TOPBAR_MT_file_import._dyn_ui_initialize()]
result["menu_entry"] = any(m.startswith(module) for m in import_menu)

addon_utils.disable(module, default_set=True)
result["enabled_after_disable"] = module in bpy.context.preferences.addons
result["ops_after_disable"] = sorted(dir(bpy.ops.unik3d))
import_menu = [getattr(f, "__module__", "") for f in bpy.types.TOPBAR_MT_file_import._dyn_ui_initialize()]
result["menu_after_disable"] = any(m.startswith(module) for m in import_menu)
result["wm_prop_after_disable"] = hasattr(bpy.types.WindowManager, "unik3d")

result["uninstall"] = sorted(bpy.ops.extensions.package_uninstall(repo_index=repo_index, pkg_id="unik3d"))
after = files_under(user)
# Blender keeps its own bookkeeping (.blender_ext, .cache); anything else new is ours and left behind.
result["left_behind"] = sorted(p for p in after - before
                               if not any(part in (".blender_ext", ".cache") for part in p.split(os.sep)))
result["user_dir_gone"] = not os.path.exists(os.path.join(user, "extensions", ".user", "user_default", "unik3d"))
print("RESULT " + json.dumps(result))
'''


def test_install_enable_disable_uninstall(built_zip: Path, tmp_path: Path) -> None:
    user = tmp_path / "blender_user"
    user.mkdir()
    script = tmp_path / "lifecycle.py"
    script.write_text(_LIFECYCLE)
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(user))
    env.pop("UNIK3D_PYTHON", None)
    env.pop("UNIK3D_WEIGHTS_DIR", None)
    res = subprocess.run([sys.executable, str(script), str(built_zip), str(user)], env=env, cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    lines = [line for line in res.stdout.splitlines() if line.startswith("RESULT ")]
    assert res.returncode == 0 and lines, res.stdout[-3000:] + res.stderr[-3000:]
    r = json.loads(lines[-1][len("RESULT "):])

    assert r["install"] == ["FINISHED"] and r["enabled"]
    # reconstruct_strip comes from video/ui.py through ui's optional-module hook.
    assert {"reconstruct_image", "check_worker", "download_weights", "reconstruct_strip"} <= set(r["ops"])
    assert r["prefs_class"] == "UNIK3D_AddonPreferences"
    assert r["settings_from_prefs"] == "DEFAULT" and r["level_after_edit"] == 4
    assert r["weights_dir"].startswith(str(user / "extensions" / ".user" / "user_default" / "unik3d"))
    assert "model/__init__.py" in r["installed_files"] and "unik3d_blender/ui/operators.py" in r["installed_files"]
    assert not [f for f in r["installed_files"] if f.startswith(("tests/", "scripts/", "bench/", "docs/"))]
    assert Path(r["worker_root"]) == user / "extensions" / "user_default" / "unik3d"
    assert r["menu_entry"]

    assert not r["enabled_after_disable"]
    assert r["ops_after_disable"] == []
    assert not r["menu_after_disable"] and not r["wm_prop_after_disable"]

    assert r["uninstall"] == ["FINISHED"]
    assert r["left_behind"] == [], r["left_behind"]
    assert r["user_dir_gone"]
    # Checked last: it needs model/worker.py, the rest is the extension shell alone.
    assert r["hello"].get("ok") is True and r["hello"].get("torch"), r["hello"]
