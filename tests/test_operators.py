"""The add-on's operators and preferences as a user meets them, on the bpy module (fresh file per
test): bad input is refused with one clear line and leaves the file exactly as it was, settings come
from the preferences (or their defaults), and "Check" says what the worker's Python lacks."""
from __future__ import annotations

import subprocess
import sys
import venv
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _snapshot(bpy) -> dict:
    """Everything a reconstruction could add or change, by name."""
    data = {name: sorted(x.name for x in getattr(bpy.data, name))
            for name in ("objects", "meshes", "collections", "images", "materials", "cameras",
                         "node_groups", "pointclouds")}
    scene = bpy.context.scene
    data["render"] = (scene.render.resolution_x, scene.render.resolution_y)
    data["scene_camera"] = scene.camera.name if scene.camera else None
    data["children"] = sorted(c.name for c in scene.collection.children)
    data["objects_in_scene"] = sorted(o.name for o in scene.collection.all_objects)
    return data


def _error_lines(exc: BaseException) -> list[str]:
    return [line for line in str(exc).splitlines() if line.strip()]


@pytest.fixture
def addon(bpy_fresh, monkeypatch, tmp_path):
    """The add-on enabled the way Blender enables it, with its own preferences; weights go to a
    temporary folder so nothing touches the real user folders."""
    import addon_utils
    monkeypatch.setenv("UNIK3D_WEIGHTS_DIR", str(tmp_path / "weights"))
    monkeypatch.delenv("UNIK3D_PYTHON", raising=False)
    addon_utils.enable("unik3d_blender", default_set=True, handle_error=None)
    from unik3d_blender.ui import settings as addon_settings
    prefs = addon_settings.addon_preferences()
    assert prefs is not None, "the add-on's preferences are not registered"
    yield bpy_fresh, prefs
    addon_utils.disable("unik3d_blender", default_set=True)


def _existing_scene(bpy):
    """A file with the user's own work in it: an object and the scene camera."""
    mesh = bpy.data.meshes.new("UserMesh")
    mesh.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [(0, 1, 2)])
    obj = bpy.data.objects.new("UserObject", mesh)
    obj.location = (1.0, 2.0, 3.0)
    bpy.context.scene.collection.objects.link(obj)
    cam = bpy.data.objects.new("UserCamera", bpy.data.cameras.new("UserCamera"))
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.scene.camera = cam
    bpy.context.view_layer.update()
    return obj


# -- bad input --------------------------------------------------------------------------------------
def _bad_cases(tmp: Path) -> list[tuple[dict, str]]:
    empty = tmp / "empty.png"
    empty.write_bytes(b"")
    return [
        ({"filepath": str(tmp / "missing.png")}, "missing.png"),
        ({"filepath": str(tmp)}, "directory"),
        ({"filepath": str(empty)}, "empty"),
        ({"filepath": "", "source": 'FILE'}, "No image file chosen"),
        ({"source": 'IMAGE', "image": "NoSuchImage"}, "NoSuchImage"),
        ({"filepath": str(tmp / "x.png"), "use_mesh": False, "use_points": False, "use_camera": False},
         "at least one output"),
        ({"filepath": str(tmp / "x.png"), "camera": 'SCENE'}, "no camera"),
        ({"filepath": str(tmp / "x.png"), "camera": 'JSON', "camera_json": str(tmp / "nocam.json")},
         "nocam.json"),
    ]


def test_bad_input_reports_one_error_and_changes_nothing(addon, tmp_path) -> None:
    bpy, _ = addon
    (tmp_path / "x.png").write_bytes(b"\x89PNG not really")  # exists: only the other input is bad
    for kwargs, fragment in _bad_cases(tmp_path):
        bpy.ops.wm.read_homefile(use_empty=True)
        if kwargs.get("camera") != 'SCENE':
            _existing_scene(bpy)
        before = _snapshot(bpy)
        with pytest.raises(RuntimeError) as info:
            bpy.ops.unik3d.reconstruct_image(**kwargs)
        lines = _error_lines(info.value)
        assert len(lines) == 1, (kwargs, lines)
        assert fragment.lower() in lines[0].lower(), (kwargs, lines[0])
        assert "Traceback" not in lines[0]
        assert _snapshot(bpy) == before, kwargs


def test_movie_image_is_refused(addon, tmp_path) -> None:
    bpy, _ = addon
    img = bpy.data.images.new("Clip", 4, 4)
    img.source = 'MOVIE'
    before = _snapshot(bpy)
    with pytest.raises(RuntimeError, match="Reconstruct Strip"):
        bpy.ops.unik3d.reconstruct_image(source='IMAGE', image="Clip")
    assert _snapshot(bpy) == before


def test_missing_local_weights_are_refused(addon, tmp_path) -> None:
    bpy, prefs = addon
    image = tmp_path / "photo.png"
    image.write_bytes(b"\x89PNG")
    prefs.model_source = 'LOCAL'
    prefs.local_weights = ""
    with pytest.raises(RuntimeError, match="No local weights chosen"):
        bpy.ops.unik3d.reconstruct_image(filepath=str(image))
    prefs.local_weights = str(tmp_path / "nowhere.safetensors")
    with pytest.raises(RuntimeError) as info:
        bpy.ops.unik3d.reconstruct_image(filepath=str(image))
    assert _error_lines(info.value) == [f"Error: Weights not found: {tmp_path / 'nowhere.safetensors'}"]


def test_hub_weights_need_online_access_or_a_download(addon, tmp_path) -> None:
    bpy, prefs = addon
    from unik3d_blender.ui import settings as addon_settings
    assert not bpy.app.online_access  # the bpy module's default, and what a test machine has
    image = tmp_path / "photo.png"
    image.write_bytes(b"\x89PNG")
    prefs.model_source = 'HUB'
    prefs.hub_variant = 'vitb'
    with pytest.raises(RuntimeError, match="online access is off"):
        bpy.ops.unik3d.reconstruct_image(filepath=str(image))
    # Once downloaded into the add-on's weights folder, the hub choice works offline.
    folder = Path(addon_settings.weights_dir()) / "unik3d-vitb"
    folder.mkdir(parents=True)
    (folder / "config.json").write_text("{}")
    (folder / "model.safetensors").write_bytes(b"")
    assert addon_settings.resolve_weights(addon_settings.get_settings()) == (str(folder), False)


def test_download_is_refused_when_online_access_is_off(addon, tmp_path) -> None:
    bpy, _ = addon
    with pytest.raises(RuntimeError) as info:
        bpy.ops.unik3d.download_weights(variant='vits')
    assert _error_lines(info.value) == [
        "Error: Online access is off (Preferences > System > Network): not downloading weights"]
    assert not (tmp_path / "weights").exists()


# -- settings ---------------------------------------------------------------------------------------
def test_settings_defaults_without_the_addon(bpy_fresh, monkeypatch) -> None:
    monkeypatch.delenv("UNIK3D_PYTHON", raising=False)
    from unik3d_blender.ui import settings as addon_settings
    assert addon_settings.addon_preferences() is None
    s = addon_settings.get_settings()
    assert {k: s[k] for k in addon_settings.DEFAULTS if k != "python"} == {
        "model_source": "DEFAULT", "hub_variant": "vits", "local_weights": "", "device": "cpu",
        "resolution_level": 9, "runtime_mode": "MANAGED", "runtime_torch": "auto", "align": "AUTO",
        "precision": "exact"}
    # In the bpy module the interpreter running Blender is a normal Python: it is the default.
    assert s["python"] == sys.executable
    assert s["online_access"] is False
    assert addon_settings.resolve_weights(s) == (None, False)
    monkeypatch.setenv("UNIK3D_PYTHON", "/opt/torch/bin/python")
    assert addon_settings.get_settings()["python"] == "/opt/torch/bin/python"


def test_settings_follow_the_preferences(addon, tmp_path) -> None:
    bpy, prefs = addon
    from unik3d_blender.ui import settings as addon_settings
    weights = tmp_path / "mine.safetensors"
    weights.write_bytes(b"")
    prefs.model_source = 'LOCAL'
    prefs.local_weights = str(weights)
    prefs.device = 'cuda'
    prefs.resolution_level = 2
    prefs.runtime_mode = 'CUSTOM'
    prefs.python = str(tmp_path / "python")
    s = addon_settings.get_settings()
    assert (s["model_source"], s["local_weights"], s["device"], s["resolution_level"], s["python"]) == (
        "LOCAL", str(weights), "cuda", 2, str(tmp_path / "python"))
    assert addon_settings.resolve_weights(s) == (str(weights), False)
    with pytest.raises(Exception, match="Python interpreter not found"):
        addon_settings.resolve_python(s)


def test_a_saved_interpreter_is_used_until_a_runtime_is_installed(addon, tmp_path, monkeypatch) -> None:
    bpy, prefs = addon
    from unik3d_blender.worker import client as worker_client
    from unik3d_blender.errors import AddonError
    from unik3d_blender.ui import settings as addon_settings

    def no_runtime(runtime_dir=None):
        raise AddonError("no UniK3D runtime installed")

    monkeypatch.setattr(worker_client, "default_python", no_runtime)
    saved = tmp_path / "python"
    saved.write_text("")
    prefs.runtime_mode = 'MANAGED'
    prefs.python = str(saved)
    assert addon_settings.get_settings()["python"] == str(saved)
    prefs.python = ""
    assert addon_settings.get_settings()["python"] == ""
    with pytest.raises(AddonError, match="no UniK3D runtime installed"):
        addon_settings.resolve_python(addon_settings.get_settings())


# -- Check Worker -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def python_without_torch(tmp_path_factory) -> str:
    """A plain venv of the same Python: everything the worker needs except torch."""
    folder = tmp_path_factory.mktemp("notorch") / "venv"
    venv.create(folder, with_pip=False)
    python = folder / "bin" / "python"
    probe = subprocess.run([str(python), "-c", "import torch"], capture_output=True)
    if probe.returncode == 0:
        pytest.skip("the base interpreter has torch, so no torch-less venv can be made here")
    return str(python)


def test_check_worker_names_missing_torch(addon, python_without_torch) -> None:
    bpy, prefs = addon
    with pytest.raises(RuntimeError) as info:
        bpy.ops.unik3d.check_worker(python=python_without_torch)
    lines = _error_lines(info.value)
    assert len(lines) == 1
    assert "torch" in lines[0] and python_without_torch in lines[0]
    assert prefs.worker_status == lines[0].removeprefix("Error: ")


def test_check_worker_names_a_missing_interpreter(addon, tmp_path) -> None:
    bpy, prefs = addon
    missing = str(tmp_path / "no" / "python")
    with pytest.raises(RuntimeError) as info:
        bpy.ops.unik3d.check_worker(python=missing)
    assert _error_lines(info.value) == [f"Error: Python interpreter not found: {missing}"]


def test_check_worker_reports_torch_and_devices(addon) -> None:
    bpy, prefs = addon
    import torch
    prefs.python = sys.executable
    assert bpy.ops.unik3d.check_worker() == {'FINISHED'}
    assert f"torch {torch.__version__.split('+')[0]}" in prefs.worker_status
    assert "cpu" in prefs.worker_status


# -- a real run -------------------------------------------------------------------------------------
def test_reconstruct_makes_a_new_collection_each_run_and_keeps_user_data(addon, fixture_checkpoint,
                                                                         tmp_path, monkeypatch) -> None:
    bpy, prefs = addon
    from PIL import Image
    rng = np.random.default_rng(3)
    pixels = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    pixels[:, :16] = (255, 0, 0)  # asymmetric, so a flipped image would be visible
    photo = tmp_path / "street.png"
    Image.fromarray(pixels).save(photo)
    prefs.model_source = 'LOCAL'
    prefs.local_weights = str(fixture_checkpoint("vits"))
    prefs.python = sys.executable
    user_obj = _existing_scene(bpy)
    user_matrix = [list(row) for row in user_obj.matrix_world]
    before = _snapshot(bpy)

    assert bpy.ops.unik3d.reconstruct_image(filepath=str(photo), resolution_level=0) == {'FINISHED'}
    first = [c for c in bpy.context.scene.collection.children if c.name not in before["children"]]
    assert [c.name for c in first] == ["street"]
    kinds = sorted(o.type for o in first[0].all_objects)
    assert kinds.count("CAMERA") == 1 and kinds.count("EMPTY") == 1 and "MESH" in kinds
    # The user's data is all still there, unchanged.
    after = _snapshot(bpy)
    for key in ("objects", "meshes", "cameras", "materials"):
        assert set(before[key]) <= set(after[key]), key
    assert [list(row) for row in user_obj.matrix_world] == user_matrix
    assert bpy.context.scene.camera.name == "UserCamera"

    # Running again makes another collection; the same image and settings reuse the last
    # prediction (what "Adjust Last Operation" relies on), so no worker is needed.
    from unik3d_blender.worker import client as worker_client

    def no_worker(*args, **kwargs):
        raise AssertionError("the repeated run started a worker")
    monkeypatch.setattr(worker_client, "get_worker", no_worker)
    assert bpy.ops.unik3d.reconstruct_image(filepath=str(photo), resolution_level=0) == {'FINISHED'}
    names = sorted(c.name for c in bpy.context.scene.collection.children if c.name not in before["children"])
    assert len(names) == 2 and names[0] == "street" and names[1].startswith("street")


# -- the modal path, driven by hand (timers never fire in the bpy module) ---------------------------
class _Recorder:
    """Stands in for the window manager and workspace: records what the operator shows."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.timer = object()

    def event_timer_add(self, step, window=None):
        self.calls.append(("timer_add", step))
        return self.timer

    def event_timer_remove(self, timer):
        self.calls.append(("timer_remove",))

    def modal_handler_add(self, op):
        self.calls.append(("modal_handler",))

    def progress_begin(self, lo, hi):
        self.calls.append(("progress_begin",))

    def progress_update(self, value):
        self.calls.append(("progress", value))

    def progress_end(self):
        self.calls.append(("progress_end",))

    def status_text_set(self, text):
        self.calls.append(("status", text))


def _choices(filepath: str, outputs: tuple[str, ...]):
    """The Reconstruct choices as the operator or the sidebar holds them (operators.RECONSTRUCT_PROPS)."""
    import types

    from unik3d_blender.ui.operators import RECONSTRUCT_PROPS
    values = dict(source='FILE', filepath=filepath, image="", camera='NONE', camera_json="", mesh_step=0,
                  exact_rig='AUTO', align='DEFAULT',
                  **{f"use_{o}": o in outputs for o in ("mesh", "points", "camera", "rays")})
    assert set(values) == set(RECONSTRUCT_PROPS)
    return types.SimpleNamespace(**values)


def _modal_driver(bpy):
    from types import SimpleNamespace
    from unik3d_blender.ui.operators import UNIK3D_OT_reconstruct_image as Op

    class Driver:
        # The operator's own methods, on a plain object (a registered operator can't be built here).
        _start_modal, modal, cancel = Op._start_modal, Op.modal, Op.cancel
        _show_progress, _finish_modal, _report_done = Op._show_progress, Op._finish_modal, Op._report_done

        def __init__(self) -> None:
            self.reports: list[tuple[str, str]] = []

        def report(self, level, message) -> None:
            self.reports.append((next(iter(level)), message))

    rec = _Recorder()
    context = SimpleNamespace(window_manager=rec, workspace=rec, screen=None, window=object(),
                              scene=bpy.context.scene)
    return Driver(), context, rec


def _event(kind, timer=None):
    from types import SimpleNamespace
    return SimpleNamespace(type=kind, value='PRESS', timer=timer)


def _photo(tmp_path) -> Path:
    from PIL import Image
    pixels = np.zeros((36, 48, 3), np.uint8)
    pixels[:, :12] = (255, 0, 0)
    path = tmp_path / "modal.png"
    Image.fromarray(pixels).save(path)
    return path


def test_modal_run_shows_progress_and_builds(addon, fixture_checkpoint, tmp_path) -> None:
    import time
    bpy, prefs = addon
    from unik3d_blender.errors import AddonError
    from unik3d_blender.ui import job as jobs
    from unik3d_blender.ui import operators
    prefs.model_source, prefs.local_weights = 'LOCAL', str(fixture_checkpoint("vits"))
    jobs.clear_cache()
    kwargs = jobs.job_kwargs(bpy.context, _choices(str(_photo(tmp_path)), ("mesh", "camera")), resolution_level=0)
    op, context, rec = _modal_driver(bpy)
    assert op._start_modal(context, kwargs) == {'RUNNING_MODAL'}
    assert operators.running_job() is not None
    second, second_context, _ = _modal_driver(bpy)
    with pytest.raises(AddonError, match="already running"):
        second._start_modal(second_context, kwargs)
    before = len(bpy.data.collections)
    assert op.modal(context, _event('MOUSEMOVE')) == {'PASS_THROUGH'}  # the UI stays usable
    deadline = time.monotonic() + 240
    while (result := op.modal(context, _event('TIMER', rec.timer))) == {'PASS_THROUGH'}:
        assert time.monotonic() < deadline, "the modal run never finished"
        time.sleep(0.05)
    assert result == {'FINISHED'}, op.reports
    assert len(bpy.data.collections) == before + 1 and "modal" in bpy.data.collections
    statuses = [c[1] for c in rec.calls if c[0] == "status"]
    assert any(s and "Esc to cancel" in s for s in statuses) and statuses[-1] is None
    assert ("progress_end",) in rec.calls and ("timer_remove",) in rec.calls
    assert operators.running_job() is None
    assert op.reports[-1][0] == 'INFO' and "modal" in op.reports[-1][1]


def test_escape_cancels_kills_the_worker_and_builds_nothing(addon, fixture_checkpoint, tmp_path) -> None:
    bpy, prefs = addon
    from unik3d_blender.ui import job as jobs
    from unik3d_blender.ui import operators
    prefs.model_source, prefs.local_weights = 'LOCAL', str(fixture_checkpoint("vits"))
    jobs.clear_cache()
    kwargs = jobs.job_kwargs(bpy.context, _choices(str(_photo(tmp_path)), ("mesh",)), resolution_level=0)
    before = _snapshot(bpy)
    op, context, rec = _modal_driver(bpy)
    op._start_modal(context, kwargs)
    worker = op._job.worker
    assert worker is not None and worker.alive()
    assert op.modal(context, _event('ESC')) == {'CANCELLED'}
    assert not worker.alive()
    assert operators.running_job() is None
    assert [c for c in rec.calls if c[0] == "status"][-1] == ("status", None)
    assert op.reports == [('WARNING', "UniK3D reconstruction cancelled")]
    assert _snapshot(bpy) == before


# -- drawing: the panels and preferences only use properties that exist ----------------------------
class _Layout:
    """A UILayout stand-in that checks every property and operator it is asked to show."""

    def __init__(self, bpy, shown: list) -> None:
        self.bpy, self.shown = bpy, shown
        self.enabled = True
        self.operator_context = 'INVOKE_DEFAULT'

    def _sub(self, *args, **kwargs):
        return _Layout(self.bpy, self.shown)

    row = column = box = split = _sub

    def label(self, text="", icon='NONE', **kwargs):
        self.shown.append(("label", text))

    def separator(self, **kwargs):
        pass

    def prop(self, data, name, **kwargs):
        assert name in data.bl_rna.properties, f"{type(data).__name__} has no property {name!r}"
        self.shown.append(("prop", name))

    def prop_search(self, data, name, search_data, search_name, **kwargs):
        assert name in data.bl_rna.properties and hasattr(search_data, search_name)
        self.shown.append(("prop_search", name))

    def operator(self, idname, **kwargs):
        module, name = idname.split(".")
        rna = getattr(getattr(self.bpy.ops, module), name).get_rna_type()  # KeyError if unknown
        self.shown.append(("operator", idname))
        allowed = set(rna.properties.keys())

        class Props:
            def __setattr__(self, key, value):
                assert key in allowed, f"{idname} has no property {key!r}"
                object.__setattr__(self, key, value)
        return Props()


class _WithLayout:
    """The real preferences, with a stand-in `layout` (the real one only exists while drawing)."""

    def __init__(self, target, layout) -> None:
        object.__setattr__(self, "_target", target)
        object.__setattr__(self, "layout", layout)

    def __getattr__(self, name):
        return getattr(object.__getattribute__(self, "_target"), name)


def test_panels_and_preferences_draw(addon) -> None:
    from types import SimpleNamespace
    bpy, prefs = addon
    from unik3d_blender.ui import panels
    from unik3d_blender.ui.preferences import UNIK3D_AddonPreferences
    image = bpy.data.images.new("Shown", 4, 4)
    settings = bpy.context.window_manager.unik3d
    for source, camera, model in (('FILE', 'NONE', 'DEFAULT'), ('IMAGE', 'JSON', 'HUB'), ('FILE', 'SCENE', 'LOCAL')):
        settings.source, settings.camera, prefs.model_source = source, camera, model
        context = SimpleNamespace(window_manager=bpy.context.window_manager, scene=bpy.context.scene,
                                  preferences=bpy.context.preferences,
                                  space_data=SimpleNamespace(image=image))
        shown: list = []
        for panel in (panels.UNIK3D_PT_reconstruct, panels.UNIK3D_PT_model, panels.UNIK3D_PT_image_editor):
            panel.draw(SimpleNamespace(layout=_Layout(bpy, shown)), context)
        UNIK3D_AddonPreferences.draw(_WithLayout(prefs, _Layout(bpy, shown)), context)
        assert ("operator", "unik3d.reconstruct_image") in shown
        assert ("operator", "unik3d.check_worker") in shown
        assert any(kind == "label" and "CC BY-NC-SA 4.0" in text for kind, text in shown)
        if model == 'HUB':  # offline: the download is not offered, and the UI says why
            assert ("operator", "unik3d.download_weights") not in shown
            assert any(kind == "label" and "Online access is off" in text for kind, text in shown)


def test_reconstruct_an_image_datablock_reuses_it_unchanged(addon, fixture_checkpoint) -> None:
    bpy, prefs = addon
    prefs.model_source, prefs.local_weights = 'LOCAL', str(fixture_checkpoint("vits"))
    prefs.python = sys.executable
    img = bpy.data.images.new("Painted", 40, 30)
    pixels = np.zeros((30, 40, 4), np.float32)
    pixels[..., 3] = 1.0
    pixels[:, :10, 0] = 1.0  # a red band on the left
    img.pixels.foreach_set(pixels.ravel())
    img.pack()
    original = np.empty(40 * 30 * 4, np.float32)
    img.pixels.foreach_get(original)
    images_before = set(bpy.data.images.keys())

    assert bpy.ops.unik3d.reconstruct_image(source='IMAGE', image="Painted", use_points=False,
                                            resolution_level=0) == {'FINISHED'}
    coll = bpy.data.collections["Painted"]
    mesh = next(o for o in coll.all_objects if o.type == 'MESH')
    used = {n.image.name for m in mesh.data.materials for n in m.node_tree.nodes
            if n.type == 'TEX_IMAGE' and n.image is not None}
    assert used == {"Painted"}  # the existing datablock, not a copy
    # No copy of the photo: the only new image can be the exact camera rig's ray map.
    ray_maps = {c.data.get("unik3d_ray_map_image") for c in coll.all_objects if c.type == 'CAMERA'}
    assert set(bpy.data.images.keys()) - images_before <= ray_maps
    after = np.empty_like(original)
    img.pixels.foreach_get(after)
    assert np.array_equal(after, original) and img.packed_file is not None
