"""The managed runtime inside the installed extension: the pin file ships in the zip, and the
runtime's folder is the extension's own user folder (kept across updates, removed with the
extension), found from the package name Blender gives the add-on (`bl_ext.<repo>.unik3d`)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from tests.packaging import build_zip

ROOT = Path(__file__).resolve().parents[1]

_SCRIPT = r'''
import json, os, sys
import bpy
zip_path, user = sys.argv[1], sys.argv[2]
r = {}
r["install"] = sorted(bpy.ops.extensions.package_install_files(
    filepath=zip_path, repo="user_default", enable_on_install=True))
module = "bl_ext.user_default.unik3d"
env = sys.modules[module + ".unik3d_blender.worker.runtime.environment"]
r["package"] = env.ADDON_PACKAGE
r["folder"] = str(env.default_runtime_dir())
r["state"] = env.status().state
r["made"] = os.path.exists(r["folder"])
prefs = sys.modules[module + ".unik3d_blender.ui.settings"]
s = prefs.get_settings()
r["runtime_dir"], r["mode"] = s["runtime_dir"], s["runtime_mode"]
print("RESULT " + json.dumps(r))
'''


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    return build_zip(tmp_path_factory.mktemp("ext_rt"))


def test_the_pin_file_ships_in_the_zip(built) -> None:
    with zipfile.ZipFile(built) as z:
        shipped = z.read("unik3d_blender/worker/runtime/requirements.txt").decode()
    assert shipped == (ROOT / "unik3d_blender" / "worker" / "runtime" / "requirements.txt").read_text()


def test_the_runtime_lives_in_the_extensions_user_folder(built, tmp_path) -> None:
    user = tmp_path / "blender_user"
    user.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("UNIK3D_")}
    env["BLENDER_USER_RESOURCES"] = str(user)
    res = subprocess.run([sys.executable, "-c", _SCRIPT, str(built), str(user)], env=env, cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    lines = [line for line in res.stdout.splitlines() if line.startswith("RESULT ")]
    assert res.returncode == 0 and lines, res.stdout[-3000:] + res.stderr[-3000:]
    r = json.loads(lines[-1][len("RESULT "):])
    assert r["install"] == ["FINISHED"] and r["package"] == "bl_ext.user_default.unik3d"
    expected = user / "extensions" / ".user" / "user_default" / "unik3d" / "runtime"
    assert r["folder"] == r["runtime_dir"] == str(expected)
    assert (r["state"], r["made"], r["mode"]) == ("missing", False, "MANAGED")   # looking creates nothing
