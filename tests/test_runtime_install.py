"""The managed runtime, really installed on this machine from the package sources pip's own
configuration names (torch's CPU build from the local wheels), then used: everything runs in
`.venv42/bin/python`, a Python with bpy (4.2 LTS) and no torch, as Blender's own Python is.

One real install (`--install-runtime`, module fixture) serves the headless CLI and the operator
path; the failure, cancel, broken-torch and out-of-date checks work on a second folder, whose
Repair is the second (and last) real install and reuses pip's cache.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
PY42 = ROOT / ".venv42" / "bin" / "python"
ROOM = ROOT / "samples" / "room.jpg"
ROOM_CAMERA = ROOT / "samples" / "room_camera.json"
# The room photo's known pinhole: fx = 355.56 px over 640 px.
ROOM_HFOV = math.degrees(2 * math.atan(320 / 355.55555555555554))


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("UNIK3D_PYTHON", "UNIK3D_RUNTIME_DIR", "UNIK3D_RUNTIME_REQUIREMENTS", "PYTHONPATH")}
    env.update({k: str(v) for k, v in extra.items()})
    return env


def _run42(script: str, *args, timeout: int = 600, **env) -> dict:
    res = subprocess.run([str(PY42), "-c", script, str(ROOT), *map(str, args)], capture_output=True,
                         text=True, timeout=timeout, cwd=ROOT, env=_env(**env))
    lines = [line for line in res.stdout.splitlines() if line.startswith("RESULT ")]
    assert res.returncode == 0 and lines, res.stdout[-4000:] + res.stderr[-4000:]
    return json.loads(lines[-1][len("RESULT "):])


@pytest.fixture(scope="module")
def py42():
    if not PY42.exists():
        pytest.skip(".venv42 not found: run scripts/setup42.sh")
    probe = subprocess.run([str(PY42), "-c", "import importlib.util as u, bpy; "
                            "print(u.find_spec('torch') is None)"], capture_output=True, text=True)
    assert probe.stdout.strip() == "True", "the test needs a Python with bpy and without torch"
    return PY42


@pytest.fixture(scope="module")
def installed(py42, tmp_path_factory):
    """A runtime installed by `python -m unik3d_blender --install-runtime` (the farm path)."""
    folder = tmp_path_factory.mktemp("runtime") / "user folder"   # a space, as in real user paths
    t0 = time.perf_counter()
    res = subprocess.run([str(py42), "-m", "unik3d_blender", "--install-runtime", "--runtime-dir",
                          str(folder), "--torch", "auto"], capture_output=True, text=True,
                         timeout=900, cwd=ROOT, env=_env())
    seconds = time.perf_counter() - t0
    print(f"\nmanaged runtime install (CPU torch, headless): {seconds:.0f} s")
    assert res.returncode == 0, res.stderr[-4000:]
    return folder, res.stderr, seconds


def test_headless_install_then_the_cli_reconstructs_the_room(installed, py42, tmp_path) -> None:
    folder, stderr, _ = installed
    from unik3d_blender.worker.runtime import environment, pins
    lines = stderr.splitlines()
    assert any("creating the environment" in line for line in lines)
    assert any("installing packages" in line for line in lines)
    assert lines[-1].startswith(f"unik3d: runtime ready in {folder} (torch 2.13.0 (CPU), devices: cpu)")
    marker = environment.read_marker(folder)
    assert marker["pin_hash"] == pins.pin_hash(pins.read_pins())
    assert (marker["torch"], marker["torch_build"], marker["devices"]) == ("2.13.0", "CPU", ["cpu"])
    assert marker["torch_requirement"] == "torch==2.13.0+cpu"   # no driver on this machine
    assert marker["base_python"] == str(py42)
    assert abs(marker["size_bytes"] - environment.disk_size(folder / "env")) < 1_000_000  # + caches since
    log = environment.log_path(folder).read_text()
    assert "Successfully installed" in log and "/opt/wheels/torch-2.13.0+cpu" in log
    assert "retrying with" not in log            # pip's own configuration had the CPU build
    # Nothing went into the installing Python itself.
    probe = subprocess.run([str(py42), "-c", "import importlib.util as u; print(u.find_spec('torch'))"],
                           capture_output=True, text=True)
    assert probe.stdout.strip() == "None"

    # The room through the runtime, and the same through the developer's own torch Python
    # (`.venv`, the same pins) as the reference: the runtime must compute the same prediction.
    runs = {}
    for name, where in (("runtime", ["--runtime-dir", str(folder)]), ("reference", ["--python", sys.executable])):
        out = tmp_path / f"{name}.blend"
        res = subprocess.run([str(py42), "-m", "unik3d_blender", str(ROOM), "--camera", str(ROOM_CAMERA),
                              "--resolution-level", "0", *where, "-o", str(out),
                              "--prediction", str(tmp_path / f"{name}.npz")],
                             capture_output=True, text=True, timeout=600, cwd=ROOT, env=_env())
        assert res.returncode == 0, res.stderr[-3000:]
        assert out.stat().st_size > 100_000
        assert "built mesh 307,200 vertices, points 307,200, camera PERSP" in res.stderr   # 640 × 480
        runs[name] = np.load(tmp_path / f"{name}.npz")
    for key in ("distance", "rays", "confidence"):
        np.testing.assert_allclose(runs["runtime"][key], runs["reference"][key], rtol=1e-4, atol=1e-5)
    assert runs["runtime"]["distance"].shape == (480, 640)


_OPERATOR = r'''
import json, os, sys
sys.path.insert(0, sys.argv[1])
folder, room, room_cam, reference = sys.argv[2:6]
import bpy, addon_utils
r = {}
bpy.ops.wm.read_homefile(use_empty=True)
# reconstruct_image() with runtime_dir=, before the add-on is enabled (a headless script).
import unik3d_blender
made = unik3d_blender.reconstruct_image(room, camera=room_cam, resolution_level=0,
                                        outputs=("mesh", "camera"), runtime_dir=folder)
import math
lens = lambda cam: (cam.data.type, math.degrees(cam.data.angle_x))   # the fitted camera's lens
r["function"] = {"vertices": len(made["mesh"].data.vertices), "lens": lens(made["camera"])}
# The same through a torch Python of the developer's (the same pins): the reference.
ref = unik3d_blender.reconstruct_image(room, camera=room_cam, resolution_level=0,
                                       outputs=("camera",), python=reference)
r["reference_lens"] = lens(ref["camera"])
from unik3d_blender.worker import client as worker_client
worker_client.shutdown_all()

os.environ["UNIK3D_RUNTIME_DIR"] = folder     # the add-on's user folder, for this test
bpy.ops.wm.read_homefile(use_empty=True)
addon_utils.enable("unik3d_blender", default_set=True, handle_error=None)
from unik3d_blender.ui import settings as addon_settings
prefs = addon_settings.addon_preferences()
r["mode"] = prefs.runtime_mode
r["python"] = addon_settings.get_settings()["python"]
assert bpy.ops.unik3d.check_worker() == {'FINISHED'}
r["status"] = prefs.worker_status
before = len(bpy.data.objects)
res = bpy.ops.unik3d.reconstruct_image(filepath=room, camera='JSON', camera_json=room_cam,
                                       resolution_level=0, use_points=False)
r["op"] = list(res)
cam = [o for o in bpy.data.objects if o.type == 'CAMERA'][0]
mesh = [o for o in bpy.data.objects if o.type == 'MESH'][0]
r["op_objects"] = len(bpy.data.objects) - before
r["op_vertices"], r["op_lens"] = len(mesh.data.vertices), lens(cam)
r["torch_here"] = "torch" in sys.modules
addon_utils.disable("unik3d_blender", default_set=True)
print("RESULT " + json.dumps(r))
'''


def test_the_operator_and_reconstruct_image_use_the_managed_runtime(installed) -> None:
    folder, _, _ = installed
    r = _run42(_OPERATOR, folder, ROOM, ROOM_CAMERA, sys.executable)
    assert r["mode"] == "MANAGED"
    assert r["python"] == str(folder / "env" / "bin" / "python")
    assert r["status"] == "Python 3.11.7, torch 2.13.0, devices: cpu"
    assert r["function"]["vertices"] == 640 * 480 and r["op_vertices"] == 640 * 480
    assert r["op"] == ["FINISHED"] and r["op_objects"] >= 3            # rig, camera, mesh
    for kind, hfov in (r["function"]["lens"], r["op_lens"]):
        assert kind == r["reference_lens"][0] == "PERSP"
        assert hfov == pytest.approx(r["reference_lens"][1], abs=1e-3)  # what torch in .venv gives
        assert hfov == pytest.approx(ROOM_HFOV, abs=5.0)                 # near the known lens, 84°
    assert r["torch_here"] is False                                     # never in Blender's process


_NO_RUNTIME = r'''
import json, sys
sys.path.insert(0, sys.argv[1])
room = sys.argv[2]
import bpy, addon_utils
bpy.ops.wm.read_homefile(use_empty=True)
addon_utils.enable("unik3d_blender", default_set=True, handle_error=None)
bpy.data.objects.new("Mine", None)
KINDS = ("objects", "meshes", "images", "cameras", "collections")
snap = lambda: {n: sorted(x.name for x in getattr(bpy.data, n)) for n in KINDS}
before = snap()
r = {}
try:
    bpy.ops.unik3d.reconstruct_image(filepath=room)
except RuntimeError as exc:
    r["op"] = [l for l in str(exc).splitlines() if l.strip()]
import unik3d_blender
from unik3d_blender.errors import AddonError
try:
    unik3d_blender.reconstruct_image(room)
except AddonError as exc:
    r["function"] = str(exc)
r["same"] = snap() == before
print("RESULT " + json.dumps(r))
'''


def test_without_a_runtime_one_line_says_what_to_do(py42, tmp_path) -> None:
    r = _run42(_NO_RUNTIME, ROOM, UNIK3D_RUNTIME_DIR=tmp_path / "none")
    line = ("no UniK3D runtime installed: Preferences > Add-ons > UniK3D > Install Runtime "
            "(or run python -m unik3d_blender --install-runtime), or set a custom interpreter")
    assert r["op"] == [f"Error: {line}"]
    assert r["function"] == line
    assert r["same"] is True
    assert not (tmp_path / "none").exists()


_LIFECYCLE = r'''
import json, os, shutil, sys, time
sys.path.insert(0, sys.argv[1])
good, folder, room, bad_pins, other_pins = sys.argv[2:7]
os.environ["UNIK3D_RUNTIME_DIR"] = folder
import bpy, addon_utils
bpy.ops.wm.read_homefile(use_empty=True)
addon_utils.enable("unik3d_blender", default_set=True, handle_error=None)
from unik3d_blender.errors import AddonError
from unik3d_blender.worker.runtime import environment
from unik3d_blender.worker.runtime.install import InstallJob
from unik3d_blender.ui import settings as addon_settings
prefs = addon_settings.addon_preferences()
r = {}

def error_lines(call):
    try:
        call()
    except (RuntimeError, AddonError) as exc:
        return [l for l in str(exc).splitlines() if l.strip()]
    return []

# Offline: refused, nothing made.
r["offline"] = error_lines(lambda: bpy.ops.unik3d.runtime_install(action='INSTALL'))
r["offline_made"] = os.path.exists(folder)
bpy.context.preferences.system.use_online_access = True

# A pin that cannot be resolved: one line naming the log; no environment left.
os.environ["UNIK3D_RUNTIME_REQUIREMENTS"] = bad_pins
t = time.perf_counter()
r["failed"] = error_lines(lambda: bpy.ops.unik3d.runtime_install(action='INSTALL'))
r["failed_s"] = time.perf_counter() - t
r["failed_state"] = environment.status(folder).state
r["failed_env"] = os.path.exists(os.path.join(folder, "env"))
r["failed_log"] = open(environment.log_path(folder)).read()[-3000:]
del os.environ["UNIK3D_RUNTIME_REQUIREMENTS"]

# Cancel while pip runs: the process tree is killed, nothing is kept.
job = InstallJob(folder, torch="cpu", online=True)
job.start()
while job.phase not in ("installing",) and job.poll() == "running":
    time.sleep(0.2)
pid = job._proc.pid if job._proc is not None else None
r["cancel_phase"] = job.phase
job.cancel()
r["cancel_state"] = job.wait(interval=0.1)
r["cancel_error"] = job.error
try:
    os.killpg(pid, 0)
    r["cancel_group_alive"] = True
except (ProcessLookupError, TypeError):
    r["cancel_group_alive"] = False
r["cancel_env"] = os.path.exists(os.path.join(folder, "env"))
r["cancel_status"] = environment.status(folder).state

# A runtime that matches other pins than the add-on's: out of date, refused with the fix named.
shutil.copytree(os.path.join(good, "env"), os.path.join(folder, "env"), symlinks=True)
os.environ["UNIK3D_RUNTIME_REQUIREMENTS"] = other_pins
r["stale_status"] = environment.status(folder).message
r["stale_settings_python"] = addon_settings.get_settings()["python"]
r["stale_reconstruct"] = error_lines(lambda: bpy.ops.unik3d.reconstruct_image(filepath=room))
from unik3d_blender.worker import client as worker_client
w = worker_client.Worker(str(environment.env_python(folder)))
r["stale_worker"] = error_lines(w.launch)
w.kill()
shown = []
class L:
    enabled = True
    def __getattr__(self, name):
        return lambda *a, **k: L()
    def label(self, text="", **k):
        shown.append(text)
    def operator(self, idname, **k):
        shown.append(idname + ":" + k.get("text", ""))
        return L()
from unik3d_blender.ui.runtime_ops import draw_runtime
draw_runtime(L(), prefs)
r["stale_shown"] = shown
del os.environ["UNIK3D_RUNTIME_REQUIREMENTS"]

# A runtime whose torch cannot be imported: hello names it, Repair mends it.
init = [p for p in (os.path.join(folder, "env", "lib", d, "site-packages", "torch", "__init__.py")
        for d in os.listdir(os.path.join(folder, "env", "lib")))][0]
with open(init, "w") as f:
    f.write("raise OSError('libtorch_cpu.so: cannot open shared object file: No such file or directory')\n")
r["broken_check"] = error_lines(lambda: bpy.ops.unik3d.check_worker())
t = time.perf_counter()
r["repair"] = list(bpy.ops.unik3d.runtime_install(action='REPAIR'))
r["repair_s"] = time.perf_counter() - t
r["repair_status"] = prefs.worker_status
r["repaired_state"] = environment.status(folder).state
r["check_after"] = list(bpy.ops.unik3d.check_worker())
worker_client.shutdown_all()
r["remove"] = list(bpy.ops.unik3d.runtime_remove())
r["removed_state"] = environment.status(folder).state
r["removed_env"] = os.path.exists(os.path.join(folder, "env"))
addon_utils.disable("unik3d_blender", default_set=True)
print("RESULT " + json.dumps(r))
'''


def test_offline_failure_cancel_out_of_date_broken_and_repair(installed, tmp_path) -> None:
    good, _, _ = installed
    folder = tmp_path / "second"
    bad = tmp_path / "bad_pins.txt"
    bad.write_text("torch==2.13.0\nnumpy==1.26.4\nunik3d-no-such-package==0.0.1\n")
    other = tmp_path / "other_pins.txt"
    other.write_text((ROOT / "unik3d_blender" / "worker" / "runtime" / "requirements.txt").read_text()
                     .replace("numpy==1.26.4", "numpy==1.26.5"))
    r = _run42(_LIFECYCLE, good, folder, ROOM, bad, other, timeout=900)
    log = folder / "logs" / "install.log"

    assert r["offline"] == ["Error: Online access is off (Preferences > System > Network): not installing "
                            "the UniK3D runtime; allow it, or set a custom interpreter"]
    assert r["offline_made"] is False

    assert len(r["failed"]) == 1, r["failed"]
    assert r["failed"][0].startswith("Error: UniK3D runtime install failed: pip could not install the packages")
    assert "unik3d-no-such-package==0.0.1" in r["failed"][0] and f"(full log: {log})" in r["failed"][0]
    assert "No matching distribution found for unik3d-no-such-package" in r["failed_log"]
    assert (r["failed_state"], r["failed_env"]) == ("missing", False)
    print(f"\nfailed install reported after {r['failed_s']:.0f} s")

    assert r["cancel_phase"] == "installing"
    assert r["cancel_state"] == "cancelled"
    assert r["cancel_error"] == f"UniK3D runtime install cancelled; nothing was kept (log: {log})"
    assert r["cancel_group_alive"] is False
    assert (r["cancel_env"], r["cancel_status"]) == (False, "missing")

    env = folder / "env"
    assert r["stale_status"].startswith(f"the UniK3D runtime in {env} is out of date")
    assert "Update it in Preferences > Add-ons > UniK3D" in r["stale_status"]
    assert r["stale_settings_python"] == ""
    assert r["stale_reconstruct"] == [f"Error: {r['stale_status']}"]
    assert r["stale_worker"] == [r["stale_status"]]
    assert "Runtime out of date — Update" in r["stale_shown"]
    assert "unik3d.runtime_install:Update" in r["stale_shown"]

    assert len(r["broken_check"]) == 1
    assert f"torch cannot be imported by {env / 'bin' / 'python'}" in r["broken_check"][0]
    assert "libtorch_cpu.so: cannot open shared object file" in r["broken_check"][0]
    assert "Repair it in Preferences > Add-ons > UniK3D" in r["broken_check"][0]

    assert r["repair"] == ["FINISHED"] and r["repaired_state"] == "ready"
    assert r["repair_status"] == "Python 3.11.7, torch 2.13.0, devices: cpu"
    assert r["check_after"] == ["FINISHED"]
    print(f"repair (a second install, pip's cache warm): {r['repair_s']:.0f} s")

    assert r["remove"] == ["FINISHED"] and r["removed_state"] == "missing" and r["removed_env"] is False


def _tiny_torch_wheel(folder: Path) -> Path:
    """A stand-in torch 2.13.0+cpu wheel (a few bytes, with just what the worker's hello reads),
    so that the index fallback can be tested without unpacking the real one."""
    import zipfile
    wheel = folder / "torch-2.13.0+cpu-py3-none-any.whl"
    dist = "torch-2.13.0+cpu.dist-info"
    files = {
        "torch/__init__.py": "__version__ = '2.13.0+cpu'\n"
                             "class cuda:\n    is_available = staticmethod(lambda: False)\n"
                             "    device_count = staticmethod(lambda: 0)\n"
                             "class backends:\n    mps = None\n",
        f"{dist}/METADATA": "Metadata-Version: 2.1\nName: torch\nVersion: 2.13.0+cpu\n",
        f"{dist}/WHEEL": "Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\nTag: py3-none-any\n",
    }
    files[f"{dist}/RECORD"] = "".join(f"{name},,\n" for name in files) + f"{dist}/RECORD,,\n"
    with zipfile.ZipFile(wheel, "w") as z:
        for name, text in files.items():
            z.writestr(name, text)
    return wheel


def test_the_cpu_build_comes_from_pytorchs_index_only_when_pips_config_has_none(tmp_path, monkeypatch) -> None:
    """First the exact requirement with the user's pip configuration alone; only when pip finds
    no such torch, again with the CPU index added (here a local stand-in for it)."""
    from unik3d_blender.worker.runtime import environment
    from unik3d_blender.worker.runtime.install import InstallJob
    from unik3d_blender.worker.runtime.torch_build import TorchBuild
    if not Path("/opt/pypi/simple/numpy").is_dir():
        pytest.skip("needs this machine's local package index (/opt/pypi)")
    wheel = _tiny_torch_wheel(tmp_path)
    index = tmp_path / "pytorch" / "cpu"
    (index / "torch").mkdir(parents=True)
    url = wheel.as_uri().replace("+", "%2B")
    (index / "torch" / "index.html").write_text(f'<a href="{url}">{wheel.name}</a>\n')
    # The user's pip configuration: an index with numpy but no torch, no find-links.
    monkeypatch.setenv("PIP_CONFIG_FILE", os.devnull)
    monkeypatch.delenv("PIP_FIND_LINKS", raising=False)
    monkeypatch.setenv("PIP_INDEX_URL", "file:///opt/pypi/simple")
    pins = tmp_path / "pins.txt"
    pins.write_text("torch==2.13.0\nnumpy==1.26.4\n")
    build = TorchBuild("torch==2.13.0+cpu", "CPU", fallback_index_url=index.as_uri())
    job = InstallJob(tmp_path / "rt", online=True, requirements=pins, build=build)
    job.start()
    assert job.wait(interval=0.2) == "done", job.error
    log = environment.log_path(tmp_path / "rt").read_text()
    first, _, second = log.partition("torch not found with pip's configuration; retrying with")
    assert "No matching distribution found for torch==2.13.0+cpu" in first
    assert "--extra-index-url" not in first          # the first try used the user's config alone
    assert f"--extra-index-url {index.as_uri()}" in second and "Successfully installed" in second
    marker = environment.read_marker(tmp_path / "rt")
    assert (marker["torch"], marker["torch_requirement"]) == ("2.13.0", "torch==2.13.0+cpu")


class _Recorder:
    """What the modal operator shows: the window manager's progress and the status bar."""

    def __init__(self) -> None:
        self.progress: list[int] = []
        self.status: list[str | None] = []
        self.windows: list = []

    def progress_update(self, value):
        self.progress.append(value)

    def status_text_set(self, text):
        self.status.append(text)

    def event_timer_remove(self, timer):
        pass

    def progress_end(self):
        pass


def _drive_modal(job, events):
    """Run the install operator's modal() the way Blender's event loop does, on its own timer."""
    from types import SimpleNamespace
    from unik3d_blender.ui import runtime_ops
    wm = _Recorder()
    context = SimpleNamespace(window_manager=wm, workspace=wm, screen=None)
    reports: list[tuple[str, str]] = []
    op = SimpleNamespace(_install=job, _timer=object(),
                         report=lambda kind, text: reports.append((sorted(kind)[0], text)))
    op._end = lambda ctx: runtime_ops.UNIK3D_OT_runtime_install._end(op, ctx)
    runtime_ops._RUNNING["job"] = job
    result = None
    for event in events(op._timer):
        result = runtime_ops.UNIK3D_OT_runtime_install.modal(op, context, event)
        if result != {'PASS_THROUGH'}:
            break
        time.sleep(0.2)
    return result, reports, wm, runtime_ops.running_install()


def test_the_modal_install_shows_progress_and_esc_cancels(bpy_fresh, tmp_path) -> None:
    from types import SimpleNamespace
    from unik3d_blender.worker.runtime import environment
    from unik3d_blender.worker.runtime.install import InstallJob
    job = InstallJob(tmp_path / "rt", torch="cpu", online=True)
    job.start()

    def events(timer):
        for _ in range(600):
            if job.phase == "resolving":      # pip has started: the artist presses Esc
                yield SimpleNamespace(type='ESC', value='PRESS', timer=None)
            yield SimpleNamespace(type='TIMER', value='NOTHING', timer=timer)

    result, reports, wm, still = _drive_modal(job, events)
    assert result == {'CANCELLED'}
    assert reports == [("WARNING", f"UniK3D runtime install cancelled; nothing was kept "
                                   f"(log: {environment.log_path(tmp_path / 'rt')})")]
    shown = [s for s in wm.status if s]
    assert shown and all(s.startswith("UniK3D runtime: ") and s.endswith(", Esc to cancel") for s in shown)
    assert any("creating the environment" in s for s in shown)
    assert wm.progress == sorted(wm.progress) and wm.status[-1] is None   # cleared at the end
    assert still is None and environment.status(tmp_path / "rt").state == "missing"
    assert not (tmp_path / "rt" / "env").exists()


def test_the_preferences_show_each_runtime_state_and_its_button(bpy_fresh, tmp_path, monkeypatch) -> None:
    """Missing → Install; half-built → Repair; other pins → "Runtime out of date — Update"; ready →
    torch, devices, size and folder. Online access off: the buttons are there but greyed, and a
    line says why."""
    import addon_utils
    from tests.test_operators import _Layout, _WithLayout
    from unik3d_blender.worker.runtime import environment, pins
    folder = tmp_path / "rt"
    monkeypatch.setenv("UNIK3D_RUNTIME_DIR", str(folder))
    monkeypatch.delenv("UNIK3D_PYTHON", raising=False)
    addon_utils.enable("unik3d_blender", default_set=True, handle_error=None)
    try:
        from unik3d_blender.ui import settings as addon_settings
        from unik3d_blender.ui.preferences import UNIK3D_AddonPreferences
        prefs = addon_settings.addon_preferences()

        def shown() -> list:
            seen: list = []
            UNIK3D_AddonPreferences.draw(_WithLayout(prefs, _Layout(bpy_fresh, seen)), bpy_fresh.context)
            return seen

        missing = shown()
        assert any("No runtime installed" in t for k, t in missing if k == "label")
        assert ("operator", "unik3d.runtime_install") in missing
        assert ("operator", "unik3d.runtime_remove") not in missing
        assert any("Online access is off, so the runtime can't be installed" in t for k, t in missing)

        env = folder / "env"
        (env / "bin").mkdir(parents=True)
        (env / "pyvenv.cfg").write_text("home = /usr\n")
        (env / "bin" / "python").symlink_to(sys.executable)
        half = shown()
        assert any("Runtime incomplete" in t and "Repair" in t for k, t in half if k == "label")

        info = {"pin_hash": "0" * 16, "torch": "2.13.0", "torch_build": "CPU", "devices": ["cpu"],
                "size_bytes": 1_234_000_000}
        environment.write_marker(folder, info)
        assert any(t == "Runtime out of date — Update" for k, t in shown() if k == "label")

        environment.write_marker(folder, dict(info, pin_hash=pins.pin_hash(pins.read_pins())))
        bpy_fresh.context.preferences.system.use_online_access = True
        ready = shown()
        labels = [t for k, t in ready if k == "label"]
        assert "Installed: torch 2.13.0 (CPU), devices: cpu" in labels
        assert f"1.23 GB in {folder}" in labels
        assert ("operator", "unik3d.runtime_remove") in ready and ("operator", "unik3d.check_worker") in ready
        assert not any("Online access is off" in t for t in labels)
        prefs.runtime_mode = 'CUSTOM'
        custom = shown()
        assert ("prop", "python") in custom and ("operator", "unik3d.runtime_install") not in custom
    finally:
        bpy_fresh.context.preferences.system.use_online_access = False
        addon_utils.disable("unik3d_blender", default_set=True)
