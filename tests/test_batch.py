"""Several photos at once, as Blender's importers take files: the operator's multiple selection
(the `files` + `directory` convention), a drop onto the 3D View (the file handler), and
`reconstruct_images` in the API. Each photo's collection must be what a run of that photo alone
makes; the model is loaded once; a photo that cannot be read is named and left out; Esc keeps
the finished photos whole and leaves nothing of the one in progress.

Real worker (this interpreter, fixture weights), bpy module: modal timers never fire there, so
the modal path is driven by hand as in test_operators.py.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.test_operators import _event, _modal_driver, _snapshot

# Per-run values that differ between two runs of the same photo.
_VARYING = {"unik3d_model_seconds", "unik3d_row_offset"}


def _photos(folder: Path, names=("alpha", "beta")) -> list[Path]:
    """Small photos that differ from each other (and are asymmetric, so a flip would show)."""
    from PIL import Image
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for k, name in enumerate(names):
        rng = np.random.default_rng(10 + k)
        pixels = rng.integers(0, 255, (36, 48, 3), dtype=np.uint8)
        pixels[:, : 8 + 8 * k] = (255 - 60 * k, 40 * k, 0)
        path = folder / f"{name}.png"
        Image.fromarray(pixels).save(path)
        out.append(path)
    return out


def _unreadable(folder: Path) -> Path:
    bad = folder / "broken.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n but the rest is not a PNG at all" * 4)
    return bad


def _untimed(v):
    """A JSON value without the timings it records ("seconds")."""
    if isinstance(v, dict):
        return {k: _untimed(x) for k, x in v.items() if k != "seconds"}
    if isinstance(v, list):
        return [_untimed(x) for x in v]
    return v


def _value(v):
    if hasattr(v, "to_list"):
        return v.to_list()
    if hasattr(v, "to_dict"):
        return v.to_dict()
    if isinstance(v, str) and v.startswith("{"):
        return _untimed(json.loads(v))
    return v


def _describe(coll, offset: float = 0.0) -> dict:
    """Everything of a reconstruction's collection that a run decides, by object name; world
    matrices with the side-by-side shift (`offset` along world X) taken out."""
    import bpy
    out = {}
    for obj in sorted(coll.all_objects, key=lambda o: o.name):
        m = np.array(obj.matrix_world, np.float64)
        m[0, 3] -= offset
        d = {"type": obj.type, "parent": obj.parent.name if obj.parent else None, "matrix": m,
             "props": {k: _value(obj[k]) for k in obj.keys() if k.startswith("unik3d_") and k not in _VARYING}}
        data = obj.data
        if obj.type == 'MESH':
            co = np.empty(len(data.vertices) * 3, np.float32)
            data.vertices.foreach_get("co", co)
            d.update(co=co, faces=len(data.polygons), materials=[m.name for m in data.materials],
                     attributes=sorted(a.name for a in data.attributes),
                     modifiers=[(mod.type, mod.name) for mod in obj.modifiers])
        elif obj.type == 'POINTCLOUD':
            co = np.empty(len(data.points) * 3, np.float32)
            data.attributes["position"].data.foreach_get("vector", co)
            d.update(co=co, attributes=sorted(a.name for a in data.attributes))
        elif obj.type == 'CAMERA':
            d["camera"] = [data.type, data.lens, data.sensor_width, data.sensor_fit, data.shift_x, data.shift_y,
                           data.clip_start, data.clip_end, getattr(data, "panorama_type", None)]
            d["camera_props"] = {k: _value(data[k]) for k in data.keys() if k.startswith("unik3d_")}
        out[obj.name] = d
    assert isinstance(coll, bpy.types.Collection)
    return out


def _assert_same(a, b, where="") -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b), (where, sorted(a), sorted(b))
        for key in a:
            _assert_same(a[key], b[key], f"{where}/{key}")
    elif isinstance(a, np.ndarray) or (isinstance(a, list) and a and isinstance(a[0], float)):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=1e-6, atol=1e-5,
                                   err_msg=where)
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), (where, a, b)
        for k, (x, y) in enumerate(zip(a, b)):
            _assert_same(x, y, f"{where}[{k}]")
    elif isinstance(a, float):
        assert b == pytest.approx(a, rel=1e-6, abs=1e-6), (where, a, b)
    else:
        assert a == b, (where, a, b)


@pytest.fixture
def counted_loads(monkeypatch):
    """Every request sent to a worker, by command; a fresh worker to start with."""
    from unik3d_blender.worker import client as worker_client
    worker_client.shutdown_all()
    sent: list[str] = []
    submit = worker_client.Worker.submit

    def counting(self, cmd):
        sent.append(cmd.get("cmd"))
        return submit(self, cmd)
    monkeypatch.setattr(worker_client.Worker, "submit", counting)
    yield sent
    worker_client.shutdown_all()


def _use_fixture_model(prefs, fixture_checkpoint) -> None:
    """The fixture weights in this interpreter's worker, and no prediction kept from before."""
    from unik3d_blender.ui import job as jobs
    prefs.model_source, prefs.local_weights = 'LOCAL', str(fixture_checkpoint("vits"))
    prefs.python = sys.executable
    jobs.clear_cache()


def _single_runs(bpy, photos) -> dict:
    """Each photo alone, in a fresh file, through the same operator: {collection name: description}."""
    from unik3d_blender.ui import job as jobs
    out = {}
    for photo in photos:
        bpy.ops.wm.read_homefile(use_empty=True)
        jobs.clear_cache()      # the network runs again: no prediction kept from the batch
        assert bpy.ops.unik3d.reconstruct_image(filepath=str(photo), resolution_level=0) == {'FINISHED'}
        (coll,) = bpy.context.scene.collection.children
        out[coll.name] = _describe(coll)
    return out


def _extent_x(coll) -> tuple[float, float]:
    xs = []
    for obj in coll.all_objects:
        if obj.type in ('MESH', 'POINTCLOUD'):
            m = np.array(obj.matrix_world)
            n = len(obj.data.attributes["position"].data)
            co = np.empty(n * 3, np.float32)
            obj.data.attributes["position"].data.foreach_get("vector", co)
            xs.append(co.reshape(-1, 3) @ m[0, :3] + m[0, 3])
    x = np.concatenate(xs)
    return float(np.percentile(x, 2)), float(np.percentile(x, 98))


# -- the operator, several files: the file browser's `files` + `directory` -------------------------
def test_operator_makes_each_photo_as_alone_skips_the_unreadable_and_loads_once(
        addon, fixture_checkpoint, tmp_path, counted_loads, capfd) -> None:
    bpy, prefs = addon
    _use_fixture_model(prefs, fixture_checkpoint)
    folder = tmp_path / "set"
    alpha, beta = _photos(folder)
    bad = _unreadable(folder)
    files = [{"name": p.name} for p in (alpha, bad, beta)]
    assert bpy.ops.unik3d.reconstruct_image(directory=str(folder), files=files, resolution_level=0) == {'FINISHED'}
    printed = capfd.readouterr().out
    assert counted_loads.count("load") == 1, counted_loads
    assert counted_loads.count("predict") == 3      # the broken photo was tried, then left out
    colls = {c.name: c for c in bpy.context.scene.collection.children}
    assert sorted(colls) == ["alpha", "beta"]
    warned = [line for line in printed.splitlines() if line.startswith("Warning:")]
    assert len(warned) == 1 and "skipped" in warned[0] and str(bad) in warned[0], printed
    assert "built 2 of 3 photos" in printed

    # Side by side: the second rig moved along X only, clear of the first.
    rig_a, rig_b = (next(o for o in colls[n].objects if o.type == 'EMPTY') for n in ("alpha", "beta"))
    assert "unik3d_row_offset" not in rig_a and rig_b["unik3d_row_offset"] > 0
    assert _extent_x(colls["alpha"])[1] < _extent_x(colls["beta"])[0]
    batch = {"alpha": _describe(colls["alpha"]), "beta": _describe(colls["beta"], rig_b["unik3d_row_offset"])}

    alone = _single_runs(bpy, (alpha, beta))
    assert sorted(alone) == ["alpha", "beta"]
    _assert_same(batch, alone)


def test_redo_of_a_batch_rebuilds_from_the_kept_predictions(addon, fixture_checkpoint, tmp_path,
                                                            counted_loads) -> None:
    """"Adjust Last Operation" runs the operator again: the photos' predictions are kept, so no
    network runs, and each photo comes out as before."""
    bpy, prefs = addon
    _use_fixture_model(prefs, fixture_checkpoint)
    folder = tmp_path / "set"
    photos = _photos(folder)
    files = [{"name": p.name} for p in photos]
    assert bpy.ops.unik3d.reconstruct_image(directory=str(folder), files=files, resolution_level=0) == {'FINISHED'}
    first = {c.name: _describe(c) for c in bpy.context.scene.collection.children}
    predicted = counted_loads.count("predict")
    bpy.ops.wm.read_homefile(use_empty=True)
    assert bpy.ops.unik3d.reconstruct_image(directory=str(folder), files=files, resolution_level=0) == {'FINISHED'}
    assert counted_loads.count("predict") == predicted == 2
    _assert_same({c.name: _describe(c) for c in bpy.context.scene.collection.children}, first)


# -- the modal run: progress per photo, Esc keeps the finished ones --------------------------------
def _kwargs(bpy, path: Path) -> dict:
    from tests.test_operators import _choices
    from unik3d_blender.ui import job as jobs
    return jobs.job_kwargs(bpy.context, _choices(str(path), ("mesh", "points", "camera")), resolution_level=0)


def _tick(op, context, rec):
    return op.modal(context, _event('TIMER', rec.timer))


def test_modal_batch_says_which_photo_and_escape_keeps_the_finished_one(
        addon, fixture_checkpoint, tmp_path, counted_loads) -> None:
    bpy, prefs = addon
    from unik3d_blender.ui import operators
    _use_fixture_model(prefs, fixture_checkpoint)
    photos = _photos(tmp_path / "set", ("first", "second", "third"))
    op, context, rec = _modal_driver(bpy)
    assert op._start_modal(context, _kwargs(bpy, photos[0]), [str(p) for p in photos]) == {'RUNNING_MODAL'}
    batch = operators.running_job()
    assert batch is not None and batch.count == 3
    deadline = time.monotonic() + 240
    while batch.index < 1:                      # the first photo: predicted, then built
        assert _tick(op, context, rec) == {'PASS_THROUGH'}
        assert time.monotonic() < deadline, "the first photo never finished"
        time.sleep(0.02)
    assert [c.name for c in bpy.context.scene.collection.children] == ["first"]
    after_first = _snapshot(bpy)
    first = _describe(bpy.data.collections["first"])
    second = batch.current
    # Wait until the second photo is under way in the worker, with its head start built (the
    # photo, mesh faces, coloured points made while the network runs): Esc must remove those too.
    while second.prebuilt is None:
        assert second.state == "predicting" and _tick(op, context, rec) == {'PASS_THROUGH'}
        assert time.monotonic() < deadline, "the second photo's head start never came"
        time.sleep(0.01)
    assert len(bpy.data.images) > len(after_first["images"])    # something of it exists now
    statuses = [c[1] for c in rec.calls if c[0] == "status" and c[1]]
    assert any("photo 1 of 3 (first.png)" in s for s in statuses)
    assert "photo 2 of 3 (second.png)" in statuses[-1] and "Esc" in statuses[-1]
    worker = second.worker

    assert op.modal(context, _event('ESC')) == {'FINISHED'}    # one undo step holds the first photo
    assert not worker.alive() and operators.running_job() is None
    assert _snapshot(bpy) == after_first                          # nothing of the second
    _assert_same(_describe(bpy.data.collections["first"]), first)  # the first whole
    assert op.reports[-1] == ('WARNING', "UniK3D: stopped after 1 of 3 photos; kept 'first'")
    assert [c for c in rec.calls if c[0] == "status"][-1] == ("status", None)
    assert counted_loads.count("load") == 1


def test_modal_batch_runs_to_the_end_and_reports_each_skip(addon, fixture_checkpoint, tmp_path,
                                                          counted_loads) -> None:
    bpy, prefs = addon
    _use_fixture_model(prefs, fixture_checkpoint)
    folder = tmp_path / "set"
    alpha, beta = _photos(folder)
    bad = _unreadable(folder)
    missing = folder / "gone.jpg"
    op, context, rec = _modal_driver(bpy)
    context.view_layer, rec.windows = bpy.context.view_layer, []   # selecting, and no view to frame
    op._start_modal(context, _kwargs(bpy, alpha), [str(alpha), str(missing), str(bad), str(beta)])
    deadline = time.monotonic() + 240
    while (state := _tick(op, context, rec)) == {'PASS_THROUGH'}:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    assert state == {'FINISHED'}, op.reports
    assert sorted(c.name for c in bpy.context.scene.collection.children) == ["alpha", "beta"]
    warnings = [m for level, m in op.reports if level == 'WARNING']
    assert len(warnings) == 2
    assert any(str(missing) in m and "no such file" in m for m in warnings)
    assert any(str(bad) in m for m in warnings)
    assert op.reports[-1][0] == 'INFO' and "built 2 of 4 photos" in op.reports[-1][1]
    assert counted_loads.count("load") == 1
    # Selected and active: the new objects of both, the last photo's camera active.
    selected = {o.name for o in bpy.context.view_layer.objects if o.select_get()}
    assert {"alpha Camera", "beta Camera", "alpha Mesh", "beta Mesh"} <= selected
    assert bpy.context.view_layer.objects.active.name == "beta Camera"


def test_a_batch_whose_worker_cannot_start_builds_nothing(addon, tmp_path) -> None:
    bpy, prefs = addon
    prefs.runtime_mode = 'CUSTOM'
    prefs.python = str(tmp_path / "no" / "python")
    photos = _photos(tmp_path / "set")
    before = _snapshot(bpy)
    with pytest.raises(RuntimeError) as info:
        bpy.ops.unik3d.reconstruct_image(directory=str(photos[0].parent),
                                         files=[{"name": p.name} for p in photos])
    assert "Python interpreter not found" in str(info.value)
    assert _snapshot(bpy) == before


# -- dropped onto the 3D View ---------------------------------------------------------------------
def test_the_file_handler_takes_photos_dropped_on_the_3d_view_only(addon) -> None:
    from types import SimpleNamespace
    bpy, _ = addon
    from unik3d_blender.ui import job as jobs
    handler = bpy.types.UNIK3D_FH_reconstruct_image
    assert handler in bpy.types.FileHandler.__subclasses__()
    assert set(handler.bl_file_extensions.split(";")) == set(jobs.IMAGE_EXTENSIONS)
    movies = set(bpy.types.SEQUENCER_FH_movie_strip.bl_file_extensions.split(";"))
    assert not movies & set(jobs.IMAGE_EXTENSIONS)
    module, name = handler.bl_import_operator.split(".")
    assert getattr(getattr(bpy.ops, module), name).idname() == "UNIK3D_OT_reconstruct_image"
    for area, expected in (('VIEW_3D', True), ('SEQUENCE_EDITOR', False), ('IMAGE_EDITOR', False),
                           ('NODE_EDITOR', False), ('OUTLINER', False), (None, False)):
        context = SimpleNamespace(area=SimpleNamespace(type=area) if area else None)
        assert handler.poll_drop(context) is expected, area
    # Blender's own handlers for movies on the Sequencer are untouched.
    assert bpy.types.SEQUENCER_FH_movie_strip.poll_drop.__func__.__module__.startswith("bl_operators")


class _DropTarget:
    """The operator as Blender's drop fills it in (filepath = the first file, directory, files),
    with a window manager that records the dialog instead of drawing it."""

    def __init__(self, folder: Path, names: list[str]) -> None:
        from types import SimpleNamespace
        self.files = [SimpleNamespace(name=n) for n in names]
        self.directory, self.filepath = str(folder) + "/", str(folder / names[0])
        self.source = 'IMAGE'                   # remembered from an Image Editor run
        self.run_modal = False
        self.dialogs: list = []
        self.executed = False

    def execute(self, context):
        self.executed = True
        return {'FINISHED'}


def test_a_drop_opens_the_dialog_with_the_dropped_photos(addon, tmp_path, monkeypatch) -> None:
    from types import SimpleNamespace
    bpy, _ = addon
    from unik3d_blender.ui.operators import UNIK3D_OT_reconstruct_image as Op
    target = _DropTarget(tmp_path, ["a.jpg", "b.jpg", "c.jpg"])

    def dialog(op, **kwargs):
        target.dialogs.append(kwargs)
        return {'RUNNING_MODAL'}
    context = SimpleNamespace(window=object(), window_manager=SimpleNamespace(invoke_props_dialog=dialog))
    import unik3d_blender.ui.operators as operators
    # As in Blender with a window (the bpy module runs in the background, where invoking executes).
    with monkeypatch.context() as patch:
        patch.setattr(operators, "bpy", SimpleNamespace(app=SimpleNamespace(background=False)))
        assert Op.invoke(target, context, None) == {'RUNNING_MODAL'}
    assert target.dialogs == [{"title": "Reconstruct 3 Photos", "confirm_text": "Reconstruct"}]
    assert target.source == 'FILE' and target.run_modal and not target.executed
    assert Op._file_paths(target) == [str(tmp_path / n) for n in ("a.jpg", "b.jpg", "c.jpg")]


def test_the_dialog_offers_the_choices_of_the_last_run(addon) -> None:
    """A drop invokes the operator with only the files set; Blender fills in every other choice
    from its last run, except those marked SKIP_SAVE: only the photo itself may be."""
    bpy, _ = addon
    from unik3d_blender.ui.operators import RECONSTRUCT_PROPS
    props = bpy.ops.unik3d.reconstruct_image.get_rna_type().properties
    skipped = {p.identifier for p in props if p.is_skip_save}
    assert skipped == {"filepath", "image", "files", "directory", "run_modal"}
    assert set(RECONSTRUCT_PROPS) - skipped >= {"camera", "use_mesh", "use_points", "exact_rig", "align",
                                                "mesh_step"}


def test_dropped_files_reach_the_reconstruction(addon, fixture_checkpoint, tmp_path) -> None:
    """What the drop hands over (filepath, directory, files) is what gets built, in the bpy
    module where invoking runs the operator at once."""
    bpy, prefs = addon
    _use_fixture_model(prefs, fixture_checkpoint)
    folder = tmp_path / "dropped"
    photos = _photos(folder, ("left", "right"))
    assert bpy.ops.unik3d.reconstruct_image(
        'INVOKE_DEFAULT', filepath=str(photos[0]), directory=str(folder),
        files=[{"name": p.name} for p in photos], resolution_level=0, use_points=False) == {'FINISHED'}
    assert sorted(c.name for c in bpy.context.scene.collection.children) == ["left", "right"]
    assert not any(o.type == 'POINTCLOUD' or o.name.endswith("Points") for o in bpy.data.objects)


# -- the API ---------------------------------------------------------------------------------------
def test_reconstruct_images_returns_one_result_per_photo(bpy_fresh, fixture_checkpoint, tmp_path,
                                                         counted_loads) -> None:
    bpy = bpy_fresh
    import unik3d_blender as u
    from unik3d_blender.errors import AddonError
    from unik3d_blender.pipeline.build import Reconstruction
    folder = tmp_path / "set"
    photos = _photos(folder, ("one", "two", "three"))
    options = dict(weights=str(fixture_checkpoint("vits")), python=sys.executable, resolution_level=0,
                   outputs=("mesh", "camera"))
    # Bad input anywhere in the list: refused before any work, naming the photo.
    before = _snapshot(bpy)
    with pytest.raises(AddonError, match="gone.png: no such file"):
        u.reconstruct_images([photos[0], folder / "gone.png"], **options)
    assert _snapshot(bpy) == before and counted_loads == []

    seen: list = []
    result = u.reconstruct_images(folder, on_photo=lambda i, n, name: seen.append((i, n, name)), **options)
    assert seen == [(0, 3, "one.png"), (1, 3, "three.png"), (2, 3, "two.png")]   # the folder, by name
    assert [r["collection"].name for r in result] == ["one", "three", "two"]
    assert all(isinstance(r, Reconstruction) for r in result)
    assert counted_loads.count("load") == 1 and result.skipped == [] and result.stopped == ""
    xs = [r["rig"].matrix_world.translation.x for r in result]
    assert xs[0] == 0.0 and xs[0] < xs[1] < xs[2]
    assert all(r["rig"].matrix_world.translation.yz.length == 0.0 for r in result)

    # A photo the worker cannot read: without skip_unreadable the batch stops and takes back
    # everything it built; with it, that photo is None and named.
    bad = _unreadable(folder)
    before = _snapshot(bpy)
    with pytest.raises(AddonError, match="broken.png"):
        u.reconstruct_images([photos[0], bad, photos[1]], **options)
    assert _snapshot(bpy) == before
    result = u.reconstruct_images([photos[0], bad, photos[1]], skip_unreadable=True, **options)
    assert [r is None for r in result] == [False, True, False]
    assert [name for name, _ in result.skipped] == ["broken.png"] and str(bad) in result.skipped[0][1]


def test_reconstruct_images_keeps_floor_aligned_rigs_on_their_floor(bpy_fresh, tmp_path) -> None:
    """Built from given predictions (no worker): a rig standing on its floor is not moved aside."""
    from unik3d_blender.pipeline.batch import BatchJob
    from unik3d_blender.prediction import Prediction
    h, w, f = 24, 32, 20.0
    u_, v_ = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([(u_ - w / 2) / f, (v_ - h / 2) / f, np.ones_like(u_)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    # A floor 1.5 m below the camera and a wall 6 m ahead: each pixel sees the nearer one.
    to_floor = np.where(rays[..., 1] > 1e-3, 1.5 / np.maximum(rays[..., 1], 1e-3), np.inf)
    dist = np.minimum(to_floor, 6.0 / rays[..., 2]).astype(np.float32)
    image = np.full((h, w, 3), 128, np.uint8)
    preds = [Prediction.from_rays(rays, dist, image=image) for _ in range(3)]
    paths = []
    for k in range(3):     # the photos are only named (their predictions are given)
        path = tmp_path / f"shot{k}.png"
        path.write_bytes(b"\x89PNG")
        paths.append(str(path))
    made = BatchJob(paths, predictions=preds, align="floor", outputs=("mesh",)).run()
    assert all(r.align == "floor" for r in made)
    assert all(abs(r["rig"].matrix_world.translation.x) < 1e-9 for r in made)
    made = BatchJob(paths, predictions=preds, align="level", outputs=("mesh",)).run()
    xs = [r["rig"].matrix_world.translation.x for r in made]
    assert xs[0] == 0.0 and xs[0] < xs[1] < xs[2]


# -- which photos, and where they go (no Blender needed) --------------------------------------------
def test_folders_and_patterns_expand_to_photos_in_natural_order(tmp_path) -> None:
    from unik3d_blender.errors import AddonError
    from unik3d_blender.pipeline import photos
    for name in ("IMG_10.jpg", "IMG_2.JPG", "IMG_1.png", "notes.txt", "clip.mp4"):
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "IMG_3.jpg").write_bytes(b"x")
    names = lambda paths: [Path(p).name for p in paths]  # noqa: E731
    assert names(photos.expand([tmp_path])) == ["IMG_1.png", "IMG_2.JPG", "IMG_10.jpg"]
    assert names(photos.expand([str(tmp_path / "IMG_*")])) == ["IMG_1.png", "IMG_2.JPG", "IMG_10.jpg"]
    # Files as given, in the order given; a file named twice is taken once; others pass through.
    marker = object()
    assert photos.expand([tmp_path / "IMG_10.jpg", tmp_path, marker]) == [
        str(tmp_path / "IMG_10.jpg"), str(tmp_path / "IMG_1.png"), str(tmp_path / "IMG_2.JPG"), marker]
    assert names(photos.expand([str(tmp_path / "gone.jpg")])) == ["gone.jpg"]   # checked later, by name
    with pytest.raises(AddonError, match="no file matches"):
        photos.expand([str(tmp_path / "*.webp")])
    with pytest.raises(AddonError, match="no photos in this folder"):
        photos.expand([_empty_dir(tmp_path)])


def _empty_dir(tmp_path: Path) -> Path:
    folder = tmp_path / "nothing"
    folder.mkdir()
    (folder / "readme.txt").write_text("no photos here")
    return folder


def test_names_are_numbered_as_blender_numbers_them() -> None:
    from unik3d_blender.pipeline.photos import unique_names
    assert unique_names(["a", "b", "a", "a.001", "a"]) == ["a", "b", "a.001", "a.001.001", "a.002"]


def test_the_row_keeps_neighbours_apart() -> None:
    from unik3d_blender.layout import floor, row
    level = floor.level_matrix()
    # Points 1 m either side of the camera, 3 m ahead (camera-local Blender frame: looking down
    # -Z), the rig 2 m along X: world X from 1 to 3.
    x, y = np.meshgrid(np.linspace(-1, 1, 1001), np.linspace(-0.5, 0.5, 3))
    pts = np.stack([x, y, np.full_like(x, -3.0)], -1).reshape(-1, 3)
    moved = level.copy()
    moved[0, 3] = 2.0
    xs = row.world_x(pts, moved)
    assert xs.min() == pytest.approx(1.0) and xs.max() == pytest.approx(3.0)
    lo, hi = row.x_extent(xs, 2.0)
    assert lo == pytest.approx(1.04, abs=0.01) and hi == pytest.approx(2.96, abs=0.01)
    xs[0] = 500.0                        # one stray point does not widen it
    assert row.x_extent(xs, 2.0) == pytest.approx((lo, hi), abs=0.01)
    assert row.x_extent(xs, 10.0)[1] == 10.0                   # the camera is always inside
    assert row.x_extent(np.array([np.nan]), 1.5) == (1.5, 1.5)
    r = row.Row()
    assert r.shift((lo, hi)) == 0.0                       # the first stays where it is
    dx = r.shift((lo, hi))
    assert lo + dx == pytest.approx(hi + row.gap(hi - lo, hi - lo))
    assert row.gap(0.1, 0.2) == row.MIN_GAP and row.gap(20.0, 10.0) == pytest.approx(2.0)
    # One that stays on its floor still pushes the next one along.
    r = row.Row()
    r.occupy((-5.0, 5.0))
    assert r.shift((lo, hi)) == pytest.approx(5.0 + row.gap(10.0, hi - lo) - lo)


def test_the_scene_keeps_the_first_photos_camera_and_render_size(bpy_fresh, tmp_path) -> None:
    from unik3d_blender.pipeline.batch import BatchJob
    from unik3d_blender.prediction import Prediction
    preds, paths = [], []
    for k, (w, h) in enumerate(((32, 24), (20, 30), (40, 10))):
        u_, v_ = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        rays = np.stack([(u_ - w / 2) / 30.0, (v_ - h / 2) / 30.0, np.ones_like(u_)], -1)
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        preds.append(Prediction.from_rays(rays, np.full((h, w), 3.0, np.float32)))
        paths.append(tmp_path / f"size{k}.png")
        paths[-1].write_bytes(b"\x89PNG")
    made = BatchJob(paths, predictions=preds, outputs=("mesh", "camera")).run()
    scene = bpy_fresh.context.scene
    assert scene.camera == made[0]["camera"]
    assert (scene.render.resolution_x, scene.render.resolution_y) == (32, 24)


def test_image_headers_are_checked_without_decoding(tmp_path) -> None:
    """Each format the worker reads, as Pillow writes it, passes with its size; a file whose
    first bytes are not what its ending claims, or whose header is cut short, is refused by
    name; a format not checked here is left to the worker."""
    from PIL import Image

    from unik3d_blender.errors import AddonError
    from unik3d_blender.pipeline.image_header import UNKNOWN, check_header
    pixels = np.random.default_rng(3).integers(0, 255, (37, 53, 3), dtype=np.uint8)
    for name, kw in (("a.png", {}), ("a.jpg", {"exif": b"Exif\0\0" + b"x" * 30000}),
                     ("p.jpeg", {"progressive": True}), ("a.bmp", {}), ("a.webp", {}),
                     ("l.webp", {"lossless": True}), ("a.tga", {}), ("a.gif", {})):
        Image.fromarray(pixels).save(tmp_path / name, **kw)
        assert check_header(tmp_path / name) == (53, 37), name
    Image.fromarray(pixels).save(tmp_path / "a.tif")
    assert check_header(tmp_path / "a.tif") == UNKNOWN          # the size sits past the header
    whole = (tmp_path / "a.png").read_bytes()
    for name, data, needle in (("t.png", b"just text", "not a PNG image"),
                               ("cut.png", whole[:20], "broken PNG image"),
                               ("j.jpg", (tmp_path / "a.jpg").read_bytes()[:300], "broken JPEG image"),
                               ("w.jpg", whole[:20], "broken PNG image"),   # a PNG named .jpg is judged a PNG
                               ("z.png", whole[:16] + b"\0" * 8 + whole[24:], "the PNG header claims 0×0 pixels")):
        (tmp_path / name).write_bytes(data)
        with pytest.raises(AddonError, match=f"{name}: {needle}"):
            check_header(tmp_path / name)
    (tmp_path / "x.ppm").write_bytes(b"P6 2 2 255\n" + b"\0" * 12)
    assert check_header(tmp_path / "x.ppm") is None
