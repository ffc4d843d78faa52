"""Where a managed runtime lives, whether it is usable, and how it goes away.

A runtime folder holds `env/` (a venv made from Blender's own Python) and `logs/` (the last
installer log). `env/unik3d-runtime.json` is the completion marker: it is written last, only after
the environment imported torch and the worker said hello, so an environment without it (a failed,
cancelled or half-removed install) is never used. The marker records what the runtime was built
from; a runtime whose pin set differs from the add-on's is out of date and refused.
"""
from __future__ import annotations

import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ...errors import AddonError
from . import pins as pinset

MARKER = "unik3d-runtime.json"
MARKER_FORMAT = 1

# Where an artist finds the buttons; every "what to do" line names it.
PREFERENCES_PATH = "Preferences > Add-ons > UniK3D > Install Runtime"
HEADLESS_INSTALL = "python -m unik3d_blender --install-runtime"

# `<root>.unik3d_blender.worker.runtime` → the add-on's own module name (`bl_ext.<repo>.unik3d` once
# installed as an extension), which Blender's user-folder functions are keyed by.
_OWN = __package__ or "unik3d_blender.worker.runtime"
_SUFFIX = ".unik3d_blender.worker.runtime"
ADDON_PACKAGE = _OWN[: -len(_SUFFIX)] if _OWN.endswith(_SUFFIX) else _OWN.split(".", 1)[0]


def default_runtime_dir(create: bool = False) -> Path:
    """The add-on's runtime folder: $UNIK3D_RUNTIME_DIR, else `runtime/` in the extension's user
    folder (Blender keeps it across add-on updates and removes it with the add-on), else, for the
    legacy add-on and the bpy module, `unik3d/runtime` in Blender's user data folder."""
    override = os.environ.get("UNIK3D_RUNTIME_DIR", "").strip()
    if override:
        path = Path(override)
    else:
        try:
            import bpy  # noqa: PLC0415 - optional: this module also runs without Blender
        except ImportError:
            bpy = None
        if bpy is not None and ADDON_PACKAGE.startswith("bl_ext."):
            path = Path(bpy.utils.extension_path_user(ADDON_PACKAGE, path="runtime", create=create))
        elif bpy is not None:
            path = Path(bpy.utils.user_resource('DATAFILES', path=os.path.join("unik3d", "runtime"),
                                                create=create))
        else:
            base = os.environ.get("XDG_DATA_HOME") or os.path.join(os.path.expanduser("~"), ".local", "share")
            path = Path(base) / "unik3d" / "runtime"
    if create:
        path.mkdir(parents=True, exist_ok=True)
    return path


def resolve_dir(runtime_dir: str | os.PathLike | None) -> Path:
    return Path(os.path.abspath(os.path.expanduser(str(runtime_dir)))) if runtime_dir else default_runtime_dir()


def env_dir(runtime_dir: str | os.PathLike | None) -> Path:
    return resolve_dir(runtime_dir) / "env"


def env_python(runtime_dir: str | os.PathLike | None) -> Path:
    env = env_dir(runtime_dir)
    return env / "Scripts" / "python.exe" if sys.platform == "win32" else env / "bin" / "python"


def log_path(runtime_dir: str | os.PathLike | None) -> Path:
    return resolve_dir(runtime_dir) / "logs" / "install.log"


def read_marker(runtime_dir: str | os.PathLike | None) -> dict | None:
    """The completion marker's contents, or None when absent or unreadable (= not installed)."""
    try:
        data = json.loads((env_dir(runtime_dir) / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data.get("format") == MARKER_FORMAT else None


def write_marker(runtime_dir: str | os.PathLike | None, info: dict[str, Any]) -> dict:
    """Write the marker atomically (a reader sees the old state or the whole new one)."""
    data = {"format": MARKER_FORMAT, "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **info}
    target = env_dir(runtime_dir) / MARKER
    tmp = target.with_name(target.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2), encoding="utf-8")
    os.replace(tmp, target)
    return data


@dataclass
class RuntimeStatus:
    """state: "missing" | "incomplete" | "out_of_date" | "ready"; `message`: one line for the UI."""
    state: str
    folder: Path
    message: str
    python: Path | None = None
    marker: dict | None = field(default=None)

    @property
    def ready(self) -> bool:
        return self.state == "ready"


def status(runtime_dir: str | os.PathLike | None = None) -> RuntimeStatus:
    """What is in the runtime folder, without starting anything (cheap enough for a UI redraw)."""
    folder = resolve_dir(runtime_dir)
    env = env_dir(folder)
    python = env_python(folder)
    if not env.exists():
        return RuntimeStatus("missing", folder, f"no UniK3D runtime installed: {PREFERENCES_PATH}")
    marker = read_marker(folder)
    if marker is None or not python.exists():
        return RuntimeStatus("incomplete", folder,
                             f"the UniK3D runtime in {env} is incomplete (an install did not finish): "
                             f"Repair it in {PREFERENCES_PATH.rsplit(' > ', 1)[0]}")
    current = pinset.pin_hash(pinset.read_pins())
    if marker.get("pin_hash") != current:
        return RuntimeStatus("out_of_date", folder,
                             f"the UniK3D runtime in {env} is out of date (built for add-on "
                             f"{marker.get('extension_version', '?')} with other package pins): Update it "
                             f"in {PREFERENCES_PATH.rsplit(' > ', 1)[0]}, or run {HEADLESS_INSTALL}",
                             python, marker)
    devices = ", ".join(marker.get("devices") or []) or "cpu"
    return RuntimeStatus("ready", folder,
                         f"torch {marker.get('torch', '?')} ({marker.get('torch_build', '?')}), "
                         f"devices: {devices}", python, marker)


def runtime_python(runtime_dir: str | os.PathLike | None = None) -> str:
    """The managed runtime's interpreter, or AddonError saying in one line what to do."""
    found = status(runtime_dir)
    if not found.ready:
        raise AddonError(found.message)
    return str(found.python)


def disk_size(path: str | os.PathLike) -> int:
    """Bytes of the regular files under `path` (links not followed)."""
    total = 0
    for root, _dirs, files in os.walk(path):
        for name in files:
            try:
                st = os.lstat(os.path.join(root, name))
            except OSError:
                continue
            if not os.path.islink(os.path.join(root, name)):
                total += st.st_size
    return total


def remove_env(runtime_dir: str | os.PathLike | None) -> None:
    """Delete the environment: the marker first, so that a removal that stops half-way (a file
    still in use on Windows) leaves something that is plainly not installed."""
    env = env_dir(runtime_dir)
    if not env.exists():
        return
    try:
        (env / MARKER).unlink(missing_ok=True)
    except OSError as exc:
        raise AddonError(f"cannot remove the UniK3D runtime in {env}: {exc.strerror or exc}") from None
    last: OSError | None = None
    for attempt in range(5):   # a just-killed process may hold files for a moment (Windows)
        try:
            shutil.rmtree(env)
            return
        except FileNotFoundError:
            return
        except OSError as exc:
            last = exc
            time.sleep(0.2 * (attempt + 1))
    raise AddonError(f"cannot remove all of the UniK3D runtime in {env} "
                     f"({last.strerror if last else 'in use'}): close programs using it and Remove again")
