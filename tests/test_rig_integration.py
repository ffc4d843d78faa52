"""The camera rig as users reach it: `build_from_prediction` / `reconstruct_image` pick
the exact OSL rig when no parametric Blender camera reproduces the predicted rays, the ray fan
shows the predicted rays in world space, the operators switch and export the camera, and a saved
file finds its packed ray map again when opened."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from unik3d_blender import compat  # noqa: E402
from unik3d_blender import validate  # noqa: E402
from unik3d_blender.pipeline import reconstruct  # noqa: E402
from unik3d_blender.camera import rig  # noqa: E402
from unik3d_blender.errors import AddonError  # noqa: E402
from unik3d_blender.camera.rays import camera_rays  # noqa: E402
from unik3d_blender.prediction import Prediction  # noqa: E402

H, W = 24, 32
needs_custom = pytest.mark.skipif(not compat.HAS_CUSTOM_CAMERA, reason="CUSTOM cameras need Blender 4.5+")


def _grid() -> tuple[np.ndarray, np.ndarray]:
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    return (u - W / 2) / 25.0, (v - H / 2) / 25.0


def warped_rays() -> np.ndarray:
    """A strong, lopsided warp (radial + a term in x only): no Blender lens model renders it."""
    x, y = _grid()
    rays = np.stack([x * (1 + 0.8 * (x * x + y * y) + 0.5 * x), y, np.ones_like(x)], -1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def pinhole_rays() -> np.ndarray:
    x, y = _grid()
    rays = np.stack([x, y, np.ones_like(x)], -1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def prediction(rays: np.ndarray) -> Prediction:
    u = np.arange(W)[None, :] * np.ones((H, 1))
    return Prediction.from_rays(rays, 2.0 + 0.05 * u)


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between directions; atan2 stays accurate for nearly parallel ones (arccos does not)."""
    a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    return np.degrees(np.arctan2(cross, (a * b).sum(-1)))


def snapshot() -> dict:
    data = {attr: sorted(i.name for i in getattr(bpy.data, attr))
            for attr in ("objects", "meshes", "cameras", "images", "collections", "materials")}
    s = bpy.context.scene
    data["scene"] = (s.camera.name if s.camera else None, s.render.resolution_x, s.render.resolution_y)
    return data


# -- build -------------------------------------------------------------------------------------------
@needs_custom
def test_a_field_no_blender_lens_reproduces_gets_the_exact_rig(bpy_fresh, tmp_path):
    rays = warped_rays()
    made = reconstruct.build_from_prediction(prediction(rays), "warp", ("camera",), ray_map_dir=tmp_path)
    cam = made["camera"]
    assert cam.data.type == "CUSTOM" and cam["unik3d_exact_rig"] and cam.data["unik3d_exact_rig"]
    assert cam["unik3d_fit_residual_deg"] > 0.5          # the best parametric camera is far off
    assert angle_deg(camera_rays(cam.data, W, H), rays).max() < 1e-3
    assert os.path.dirname(cam.data.cycles_custom["ray_map"]) == str(tmp_path)
    img = bpy.data.images[cam.data["unik3d_ray_map_image"]]
    assert img.packed_file is not None


def test_a_pinhole_prediction_stays_a_plain_perspective_camera(bpy_fresh, tmp_path):
    made = reconstruct.build_from_prediction(prediction(pinhole_rays()), "pin", ("camera",),
                                             ray_map_dir=tmp_path)
    cam = made["camera"]
    assert cam.data.type == "PERSP" and not cam["unik3d_exact_rig"]
    assert not list(tmp_path.iterdir()) and not bpy.data.images


@pytest.mark.parametrize("never", ["never", "NEVER", " Never "])
def test_never_keeps_the_parametric_camera(bpy_fresh, tmp_path, never):
    made = reconstruct.build_from_prediction(prediction(warped_rays()), "warp", ("camera",),
                                             exact_rig=never, ray_map_dir=tmp_path)
    cam = made["camera"]
    assert cam.data.type != "CUSTOM" and not cam["unik3d_exact_rig"]
    assert not list(tmp_path.iterdir())


@needs_custom
def test_always_makes_the_rig_even_for_a_pinhole(bpy_fresh, tmp_path):
    made = reconstruct.build_from_prediction(prediction(pinhole_rays()), "pin", ("camera",),
                                             exact_rig="always", ray_map_dir=tmp_path)
    assert made["camera"].data.type == "CUSTOM" and made["camera"]["unik3d_exact_rig"]


def test_older_blender_auto_stays_parametric_and_always_is_refused_up_front(bpy_fresh, tmp_path,
                                                                             monkeypatch):
    monkeypatch.setattr(compat, "HAS_CUSTOM_CAMERA", False)
    made = reconstruct.build_from_prediction(prediction(warped_rays()), "warp", ("camera",),
                                             ray_map_dir=tmp_path)
    assert made["camera"].data.type != "CUSTOM" and not made["camera"]["unik3d_exact_rig"]
    before = snapshot()
    with pytest.raises(AddonError, match="Blender 4.5") as err:
        reconstruct.build_from_prediction(prediction(warped_rays()), "warp2", ("camera",),
                                          exact_rig="always", ray_map_dir=tmp_path)
    assert len(str(err.value).splitlines()) == 1
    assert snapshot() == before


@pytest.mark.parametrize("bad", ["sometimes", "", None, 1, True])
def test_bad_exact_rig_is_one_line_and_leaves_the_scene_untouched(bpy_fresh, tmp_path, bad):
    bpy.context.scene.render.resolution_x = 777
    before = snapshot()
    pred = prediction(warped_rays())
    for call in (lambda: reconstruct.build_from_prediction(pred, "warp", exact_rig=bad),
                 lambda: reconstruct.reconstruct_image(str(tmp_path / "nothing.png"), prediction=pred,
                                                       exact_rig=bad),
                 lambda: reconstruct.ReconstructJob(str(tmp_path / "nothing.png"), prediction=pred,
                                                    exact_rig=bad)):
        with pytest.raises(AddonError) as err:
            call()
        assert len(str(err.value).splitlines()) == 1
        assert "exact rig" in str(err.value) or "no such file" in str(err.value)
    # Validated before the image path: the rig value is named even when the file is missing too.
    with pytest.raises(AddonError, match="exact rig"):
        reconstruct.ReconstructJob(str(tmp_path / "nothing.png"), prediction=pred, exact_rig=bad)
    assert snapshot() == before
    assert not list(tmp_path.iterdir())


def test_rays_is_an_output_but_not_a_default():
    assert "rays" not in reconstruct.OUTPUTS
    assert validate.check_outputs("camera,rays") == ("camera", "rays")
    with pytest.raises(AddonError, match="rays"):
        validate.check_outputs("ray")


# -- ray fan -----------------------------------------------------------------------------------------
def test_ray_fan_edges_follow_the_predicted_rays_in_world_space(bpy_fresh, tmp_path):
    rays = warped_rays()
    pred = prediction(rays)
    made = reconstruct.build_from_prediction(pred, "warp", ("camera", "rays"), ray_map_dir=tmp_path)
    fan = made["rays"]
    assert fan.parent is made["rig"] and fan.name in made["collection"].objects
    bpy.context.view_layer.update()
    m = np.array(fan.matrix_world)
    verts = np.empty(len(fan.data.vertices) * 3, np.float32)
    fan.data.vertices.foreach_get("co", verts)
    world = verts.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]
    centre = world[0]
    cam_world = np.array(made["camera"].matrix_world)[:3, 3]
    np.testing.assert_allclose(centre, cam_world, atol=1e-6)      # the fan starts at the camera
    edges = np.empty(len(fan.data.edges) * 2, np.int32)
    fan.data.edges.foreach_get("vertices", edges)
    edges = edges.reshape(-1, 2)
    spokes = edges[(edges == 0).any(axis=1)].max(axis=1)
    assert len(spokes) >= 9
    d_world = world[spokes] - centre
    # Back from world (x_cv, z_cv, −y_cv) to the OpenCV camera frame.
    d_cv = np.stack([d_world[:, 0], -d_world[:, 2], d_world[:, 1]], -1)
    median = float(np.median(pred.distance))
    np.testing.assert_allclose(np.linalg.norm(d_cv, axis=1), median, rtol=1e-5)
    # Each spoke is exactly the predicted ray of one pixel, and the four corners are among them.
    flat = rays.reshape(-1, 3)
    err = angle_deg(d_cv[:, None, :], flat[None, :, :])
    best = err.argmin(axis=1)
    assert err.min(axis=1).max() < 1e-3
    corners = {0, W - 1, (H - 1) * W, H * W - 1}
    assert corners <= set(best.tolist())
    assert fan.hide_render


def test_ray_fan_alone_builds_without_a_camera(bpy_fresh):
    made = reconstruct.build_from_prediction(prediction(pinhole_rays()), "fan", ("rays",))
    assert "camera" not in made and made["rays"].type == "MESH"


# -- switching and export ------------------------------------------------------------------------------
@needs_custom
def test_switching_and_camera_json(bpy_fresh, tmp_path):
    torch = pytest.importorskip("torch")
    from model.cameras import camera_from_json
    from unik3d_blender.lens.camera_fit import CameraFit
    made = reconstruct.build_from_prediction(prediction(warped_rays()), "warp", ("camera",),
                                             ray_map_dir=tmp_path)
    cam = made["camera"]
    rig.set_exact_rig(cam, False)
    assert cam.data.type != "CUSTOM" and cam["unik3d_exact_rig"] is False
    rig.set_exact_rig(cam, True)
    assert cam.data.type == "CUSTOM" and cam["unik3d_exact_rig"]
    out = tmp_path / "cam.json"
    err = rig.write_camera_json(cam, out)
    doc = json.loads(out.read_text())
    official = camera_from_json(doc)
    fit = CameraFit.from_dict(json.loads(cam.data["unik3d_parametric"]))
    got = official.get_rays(H, W).permute(1, 2, 0).double().numpy()
    want = fit.rays()
    ok = np.isfinite(want).all(-1)
    assert angle_deg(got[ok], want[ok]).max() <= err + 1e-3
    assert [p.name for p in tmp_path.iterdir() if p.suffix == ".json"] == ["cam.json"]   # no temp left
    del torch


def test_switching_a_camera_built_without_the_rig_is_refused(bpy_fresh, tmp_path):
    made = reconstruct.build_from_prediction(prediction(warped_rays()), "warp", ("camera",),
                                             exact_rig="never")
    with pytest.raises(AddonError, match="without the exact rig|4.5"):
        rig.set_exact_rig(made["camera"], True)
    user = bpy.data.objects.new("UserCam", bpy.data.cameras.new("UserCam"))
    with pytest.raises(AddonError, match="not a UniK3D camera"):
        rig.set_exact_rig(user, False)
    with pytest.raises(AddonError, match="not a UniK3D camera"):
        rig.write_camera_json(user, tmp_path / "x.json")
    with pytest.raises(AddonError, match="does not exist"):
        rig.write_camera_json(made["camera"], tmp_path / "missing" / "x.json")
    assert not list(tmp_path.iterdir())


def test_pinhole_camera_json_is_the_fitted_pinhole(bpy_fresh, tmp_path):
    pytest.importorskip("torch")
    from model.cameras import camera_from_json
    made = reconstruct.build_from_prediction(prediction(pinhole_rays()), "pin", ("camera",))
    assert rig.write_camera_json(made["camera"], tmp_path / "pin.json") == 0.0
    doc = json.loads((tmp_path / "pin.json").read_text())
    assert doc["name"] == "Pinhole"
    got = camera_from_json(doc).get_rays(H, W).permute(1, 2, 0).double().numpy()
    assert angle_deg(got, pinhole_rays()).max() < 1e-3


# -- the add-on: operators, panel, load handler -----------------------------------------------------------
@pytest.fixture
def addon(bpy_fresh, monkeypatch, tmp_path):
    import addon_utils
    monkeypatch.setenv("UNIK3D_WEIGHTS_DIR", str(tmp_path / "weights"))
    addon_utils.enable("unik3d_blender", default_set=True, handle_error=None)
    yield bpy_fresh
    addon_utils.disable("unik3d_blender", default_set=True)


def _handlers() -> list[str]:
    return [getattr(h, "__name__", "") for h in bpy.app.handlers.load_post]


def test_load_handler_is_registered_once_and_removed():
    import addon_utils
    base = _handlers().count("refresh_rigs_on_load")
    addon_utils.enable("unik3d_blender", default_set=True, handle_error=None)
    try:
        assert _handlers().count("refresh_rigs_on_load") == base + 1
    finally:
        addon_utils.disable("unik3d_blender", default_set=True)
    assert _handlers().count("refresh_rigs_on_load") == base


@needs_custom
def test_operators_switch_export_and_the_panel_shows(addon, tmp_path):
    made = reconstruct.build_from_prediction(prediction(warped_rays()), "warp", ("camera",),
                                             ray_map_dir=tmp_path)
    cam = made["camera"]
    bpy.context.view_layer.objects.active = cam
    from unik3d_blender.ui.panels import UNIK3D_PT_camera_rig
    assert UNIK3D_PT_camera_rig.poll(bpy.context)
    assert bpy.ops.unik3d.camera_use_parametric() == {'FINISHED'}
    assert cam.data.type != "CUSTOM" and not cam["unik3d_exact_rig"]
    assert bpy.ops.unik3d.camera_use_exact() == {'FINISHED'}
    assert cam.data.type == "CUSTOM" and cam["unik3d_exact_rig"]
    out = tmp_path / "exported.json"
    assert bpy.ops.unik3d.export_camera_json(filepath=str(out)) == {'FINISHED'}
    assert set(json.loads(out.read_text())) == {"name", "params"}
    # a bad target: one line, no file, the camera unchanged
    with pytest.raises(RuntimeError) as err:
        bpy.ops.unik3d.export_camera_json(filepath=str(tmp_path / "no" / "x.json"))
    assert "does not exist" in str(err.value) and len(str(err.value).strip().splitlines()) == 1
    assert cam.data.type == "CUSTOM"
    # not a UniK3D camera: the operators are not offered
    user = bpy.data.objects.new("UserCam", bpy.data.cameras.new("UserCam"))
    bpy.context.scene.collection.objects.link(user)
    bpy.context.view_layer.objects.active = user
    assert not UNIK3D_PT_camera_rig.poll(bpy.context)
    assert not bpy.ops.unik3d.camera_use_exact.poll()
    assert not bpy.ops.unik3d.export_camera_json.poll()


@needs_custom
def test_opening_a_moved_file_restores_the_packed_ray_map(addon, tmp_path):
    rays = warped_rays()
    made = reconstruct.build_from_prediction(prediction(rays), "warp", ("camera",),
                                             ray_map_dir=tmp_path / "build")
    first = made["camera"].data.cycles_custom["ray_map"]
    (tmp_path / "shot").mkdir()
    blend = tmp_path / "shot" / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    os.remove(first)                                    # the temporary map is gone
    bpy.ops.wm.open_mainfile(filepath=str(blend))       # load_post → osl_rig.refresh_rigs()
    cam = bpy.data.cameras["warp Camera"]
    path = cam.cycles_custom["ray_map"]
    assert os.path.dirname(path) == str(tmp_path / "shot") and os.path.isfile(path)
    assert angle_deg(camera_rays(cam, W, H), rays).max() < 1e-3


def test_reconstruct_operator_passes_exact_rig_and_ray_fan(addon, tmp_path, monkeypatch):
    """Through the operator (a kept prediction stands in for the worker)."""
    from unik3d_blender.ui import job as jobs
    from unik3d_blender.ui import operators
    npz = tmp_path / "pred.npz"
    prediction(warped_rays()).save(npz)
    monkeypatch.setattr(jobs, "cached_prediction", lambda kwargs: str(npz))
    photo = tmp_path / "photo.png"
    photo.write_bytes(b"not read: the kept prediction is used")
    assert "exact_rig" in operators.UNIK3D_OT_reconstruct_image.__annotations__
    assert bpy.ops.unik3d.reconstruct_image(filepath=str(photo), use_mesh=False, use_points=False,
                                            use_rays=True, exact_rig='NEVER') == {'FINISHED'}
    coll = bpy.data.collections["photo"]
    cams = [o for o in coll.objects if o.type == "CAMERA"]
    fans = [o for o in coll.objects if o.type == "MESH"]
    assert len(cams) == 1 and cams[0].data.type != "CUSTOM" and not cams[0]["unik3d_exact_rig"]
    assert len(fans) == 1 and fans[0].name.endswith("Ray Fan")
    # invalid enum → Blender refuses it in one line, nothing built
    before = snapshot()
    with pytest.raises(TypeError):
        bpy.ops.unik3d.reconstruct_image(filepath=str(photo), exact_rig='SOMETIMES')
    assert snapshot() == before


# -- the CLI (real worker, fixture weights) ---------------------------------------------------------
def _run_cli(*args):
    import subprocess
    import sys
    from pathlib import Path
    env = dict(os.environ)
    env.pop("UNIK3D_DEBUG", None)
    return subprocess.run([sys.executable, "-m", "unik3d_blender", *map(str, args)],
                          cwd=Path(__file__).resolve().parents[1], env=env, capture_output=True,
                          text=True, timeout=600)


@pytest.fixture
def photo(tmp_path):
    from PIL import Image
    u, v = np.meshgrid(np.arange(64), np.arange(48))
    path = tmp_path / "photo.png"
    Image.fromarray(np.stack([u * 4, v * 5, (u + v) % 256], -1).astype(np.uint8)).save(path)
    return path


@pytest.mark.parametrize("extra, words", [
    (["--exact-rig", "sometimes"], "exact rig must be auto, always or never"),
    (["--outputs", "mesh", "--camera-json", "{out}/c.json"], "--camera-json needs the camera output"),
    (["--camera-json", "{out}/c.txt"], "must end in .json"),
    (["--outputs", "camera,fan"], "unknown output 'fan'"),
])
def test_cli_refuses_bad_rig_options_in_one_line(tmp_path, photo, extra, words):
    out = tmp_path / "out"
    out.mkdir()
    proc = _run_cli(photo, "-o", out / "r.blend", *[a.format(out=out) for a in extra])
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and words in lines[0], proc.stderr
    assert not list(out.iterdir())


@needs_custom
def test_cli_exact_rig_ray_fan_and_camera_json(tmp_path, photo, fixture_checkpoint):
    pytest.importorskip("torch")
    from model.cameras import camera_from_json
    from unik3d_blender.camera import osl_rig
    from unik3d_blender.lens.camera_fit import CameraFit
    from unik3d_blender.lens.camera_json import export_camera_json
    out = tmp_path / "out"
    out.mkdir()
    # Conditioned on a known pinhole, so the predicted rays (hence the fit) are that camera's: the
    # fixture weights' own rays are noise that no official camera model describes.
    known = {"name": "Pinhole", "params": [52.0, 52.0, 30.5, 25.0]}
    (tmp_path / "known.json").write_text(json.dumps(known))
    proc = _run_cli(photo, "-o", out / "r.blend", "--weights", fixture_checkpoint("vits"),
                    "--resolution-level", "0", "--outputs", "camera,rays", "--exact-rig", "always",
                    "--camera", tmp_path / "known.json", "--camera-json", out / "r.json", "-q")
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in out.iterdir()) == ["r.blend", "r.json"]   # nothing half-written
    bpy.ops.wm.open_mainfile(filepath=str(out / "r.blend"))
    coll = bpy.data.collections["photo"]
    cam = next(o for o in coll.objects if o.type == "CAMERA")
    fan = next(o for o in coll.objects if o.type == "MESH")
    assert cam.data.type == "CUSTOM" and cam["unik3d_exact_rig"] and fan.parent is cam.parent
    # The run's temporary ray map is gone; the packed copy comes back next to the .blend.
    assert osl_rig.refresh_rigs() == 1
    assert os.path.dirname(cam.data.cycles_custom["ray_map"]) == str(out)
    fit = CameraFit.from_dict(json.loads(cam.data["unik3d_parametric"]))
    assert fit.resolution == (64, 48)
    doc = json.loads((out / "r.json").read_text())
    expected, err = export_camera_json(fit)
    assert doc["name"] == expected["name"]
    np.testing.assert_allclose(doc["params"], expected["params"], rtol=1e-9)
    got = camera_from_json(doc).get_rays(48, 64).permute(1, 2, 0).double().numpy()
    want = fit.rays()
    ok = np.isfinite(want).all(-1)
    assert ok.mean() > 0.5 and angle_deg(got[ok], want[ok]).max() <= err + 1e-3
    # … and the round trip gives back the camera the model was conditioned on (to a fraction of a
    # pixel: the worker's rays pass through the network's lower resolution and back).
    assert doc["name"] == "Pinhole"
    np.testing.assert_allclose(doc["params"], known["params"], atol=0.6)


@needs_custom
def test_ray_map_goes_next_to_the_saved_file_else_to_a_folder_of_the_session(bpy_fresh, tmp_path):
    from unik3d_blender.camera import osl_rig
    made = reconstruct.build_from_prediction(prediction(warped_rays()), "warp", ("camera",))
    unsaved = os.path.dirname(made["camera"].data.cycles_custom["ray_map"])
    # Not the folder every unsaved session shares (maps of the same name would overwrite).
    assert unsaved != osl_rig._default_directory() and os.path.basename(unsaved).startswith("unik3d_rays_")
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "shot.blend"))
    made = reconstruct.build_from_prediction(prediction(warped_rays()), "warp", ("camera",))
    assert os.path.dirname(made["camera"].data.cycles_custom["ray_map"]) == str(tmp_path)


class _Recorder:
    """Just enough UILayout to record what a panel shows."""

    def __init__(self, shown: list) -> None:
        self.shown, self.enabled = shown, True

    def _sub(self, *args, **kwargs):
        return _Recorder(self.shown)

    row = column = box = _sub

    def label(self, text="", **kwargs):
        self.shown.append(("label", text))

    def operator(self, idname, **kwargs):
        module, name = idname.split(".")
        getattr(getattr(bpy.ops, module), name).get_rna_type()   # KeyError if not registered
        self.shown.append(("operator", idname, self.enabled))


@needs_custom
def test_camera_rig_panel_offers_the_other_mode_and_the_export(addon, tmp_path):
    from types import SimpleNamespace
    from unik3d_blender.ui.panels import UNIK3D_PT_camera_rig
    cam = reconstruct.build_from_prediction(prediction(warped_rays()), "warp", ("camera",),
                                            ray_map_dir=tmp_path)["camera"]
    for exact in (True, False):
        rig.set_exact_rig(cam, exact)
        shown: list = []
        UNIK3D_PT_camera_rig.draw(SimpleNamespace(layout=_Recorder(shown)),
                                  SimpleNamespace(active_object=cam))
        assert ("operator", "unik3d.camera_use_exact", not exact) in shown
        assert ("operator", "unik3d.camera_use_parametric", exact) in shown
        assert ("operator", "unik3d.export_camera_json", True) in shown
        assert any(k == "label" and ("Exact rig" if exact else "Parametric") in t for k, t, *_ in shown)


# -- Blender 4.2 (no CUSTOM cameras): auto quietly parametric, always refused up front ------------------
_RIG42 = r'''
import json, sys
sys.path.insert(0, sys.argv[1])
import numpy as np
import bpy
bpy.ops.wm.read_homefile(use_empty=True)
import unik3d_blender
unik3d_blender.register()
from unik3d_blender.pipeline import reconstruct
from unik3d_blender.errors import AddonError
from unik3d_blender.prediction import Prediction
h, w = 24, 32
u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
x, y = (u - w / 2) / 25.0, (v - h / 2) / 25.0
rays = np.stack([x * (1 + 0.8 * (x * x + y * y) + 0.5 * x), y, np.ones_like(x)], -1)
pred = Prediction.from_rays(rays, np.full((h, w), 2.0))
r = {"version": list(bpy.app.version), "ops": sorted(dir(bpy.ops.unik3d))}
made = reconstruct.build_from_prediction(pred, "warp", ("camera", "rays"))
r["type"], r["exact"] = made["camera"].data.type, bool(made["camera"]["unik3d_exact_rig"])
r["fan"] = made["rays"].type
before = (len(bpy.data.objects), len(bpy.data.cameras), len(bpy.data.collections), len(bpy.data.images))
try:
    reconstruct.build_from_prediction(pred, "warp2", ("camera",), exact_rig="always")
    r["error"] = None
except AddonError as exc:
    r["error"] = str(exc)
r["unchanged"] = before == (len(bpy.data.objects), len(bpy.data.cameras), len(bpy.data.collections),
                            len(bpy.data.images))
unik3d_blender.unregister()
print("RESULT " + json.dumps(r))
'''


def test_blender_42_stays_parametric_and_refuses_always(run42):
    r = run42(_RIG42)
    assert r["version"][:2] == [4, 2]
    assert {"camera_use_exact", "camera_use_parametric", "export_camera_json"} <= set(r["ops"])
    assert r["type"] != "CUSTOM" and not r["exact"] and r["fan"] == "MESH"
    assert r["error"] and "4.5" in r["error"] and len(r["error"].splitlines()) == 1
    assert r["unchanged"]


def test_headless_api_names():
    import unik3d_blender
    assert unik3d_blender.set_exact_rig is rig.set_exact_rig
    assert unik3d_blender.write_camera_json is rig.write_camera_json
