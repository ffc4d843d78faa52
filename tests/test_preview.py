"""The two-view preview, the turntable and what the artist sees after Reconstruct Image, on the
bpy module with predictions made from known rays and distances (no network):

* the side panel shows depth the photo panel cannot: a box in front of a wall and the same photo
  on a flat wall look alike through the rig camera, and differ from the side;
* both panels show the reconstruction (not just the backdrop) for a pinhole, a fisheye and a
  panorama, and the side camera is the kind of view each lens calls for;
* the saved .blend holds no preview camera, world or image, and the user's scene camera and
  render settings are as they were;
* the new objects end up selected and active, and framed in the 3D Views there are.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from unik3d_blender.render import bitmap_font, orbit, preview  # noqa: E402
from unik3d_blender.pipeline import reconstruct  # noqa: E402
from unik3d_blender.prediction import Prediction  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
H, W = 48, 64
SIZE = 64        # rendered long side, pixels
SAMPLES = 2


def pattern(h: int, w: int) -> np.ndarray:
    """A colourful checker (so every panel has something that is not the backdrop)."""
    v, u = np.mgrid[0:h, 0:w]
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = 80 + (u * 170 // max(w - 1, 1))
    img[..., 1] = 80 + (v * 170 // max(h - 1, 1))
    img[..., 2] = np.where(((u // 8) + (v // 8)) % 2 == 0, 230, 40)
    return img


def pinhole_rays(h: int = H, w: int = W, f: float = 50.0) -> np.ndarray:
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    return np.stack([(u - w / 2) / f, (v - h / 2) / f, np.ones_like(u)], -1)


def box_mask(h: int = H, w: int = W) -> np.ndarray:
    mask = np.zeros((h, w), bool)
    mask[h // 4: 3 * h // 4, w // 3: 2 * w // 3] = True
    return mask


def wall_prediction(with_box: bool) -> Prediction:
    """A wall 4 m away (depth), and optionally a box whose front is 2 m away; the same photo."""
    rays = pinhole_rays()
    depth = np.full((H, W), 4.0)
    img = pattern(H, W)
    img[box_mask()] = (230, 40, 40)
    if with_box:
        depth[box_mask()] = 2.0
    unit = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    return Prediction.from_rays(rays, depth / unit[..., 2], image=img)


def room_distance(rays: np.ndarray, half=(3.0, 1.5, 4.0)) -> np.ndarray:
    """Distance along unit OpenCV rays to the inside of a box room around the camera."""
    with np.errstate(divide="ignore"):
        t = np.asarray(half) / np.abs(rays)
    return np.min(t, axis=-1)


def fisheye_prediction() -> Prediction:
    """An equidistant fisheye with a 180° horizontal field, inside a box room."""
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    x, y = u - W / 2, v - H / 2
    r = np.hypot(x, y)
    theta = r * (math.pi / 2) / (W / 2)
    phi = np.arctan2(y, x)
    rays = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    return Prediction.from_rays(rays, room_distance(rays), image=pattern(H, W))


def panorama_prediction() -> Prediction:
    """A 360° × 180° equirectangular panorama inside a box room."""
    h, w = 32, 64
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    lon = (u / w - 0.5) * 2 * math.pi
    lat = (0.5 - v / h) * math.pi
    rays = np.stack([np.cos(lat) * np.sin(lon), -np.sin(lat), np.cos(lat) * np.cos(lon)], -1)
    return Prediction.from_rays(rays, room_distance(rays), image=pattern(h, w))


def panels(path: str, info: dict) -> list[np.ndarray]:
    img = preview.read_png(path)
    return [img[y0:y1, x0:x1] for x0, y0, x1, y1 in info["panels"]]


def shown_fraction(panel: np.ndarray) -> float:
    """Share of the panel's pixels that are not the plain backdrop."""
    return float(np.mean(np.abs(panel - np.asarray(preview.BACKGROUND)).max(axis=-1) > 0.06))


def test_the_side_view_shows_depth_the_photo_view_cannot(bpy_fresh, tmp_path):
    got = {}
    for with_box in (False, True):
        bpy.ops.wm.read_homefile(use_empty=True)
        made = reconstruct.build_from_prediction(wall_prediction(with_box), "wall", ("mesh", "camera"))
        out = str(tmp_path / f"box{with_box}.png")
        info = preview.render_views(out, made, max_size=SIZE, samples=SAMPLES)
        assert info["view"].kind == "pinhole"
        assert info["view"].lens_mm == pytest.approx(made["camera"].data.lens)   # the same lens
        got[with_box] = panels(out, info)
    flat, box = got[False], got[True]
    assert flat[0].shape == box[0].shape == flat[1].shape == (48, 64, 3)
    photo_diff = np.abs(flat[0] - box[0]).max(axis=-1)
    side_diff = np.abs(flat[1] - box[1]).max(axis=-1)
    # Through the rig camera both look like the photo (but for the thin seam where the mesh is
    # cut at the box's edge); from the side, the box stands out of the wall: it moves against
    # the wall behind it and uncovers the hole it leaves there.
    assert np.mean(photo_diff > 0.15) < 0.06
    assert np.mean(side_diff > 0.15) > max(0.12, 3 * np.mean(photo_diff > 0.15))
    # and the side view is not the photo view
    assert np.mean(np.abs(box[0] - box[1]).max(axis=-1) > 0.15) > 0.2


@pytest.mark.parametrize("lens", ["pinhole", "fisheye", "panorama"])
def test_both_panels_show_the_reconstruction_for_every_lens(bpy_fresh, tmp_path, lens):
    pred = {"pinhole": lambda: wall_prediction(True), "fisheye": fisheye_prediction,
            "panorama": panorama_prediction}[lens]()
    made = reconstruct.build_from_prediction(pred, lens, ("mesh", "points", "camera"), exact_rig="NEVER")
    assert orbit.lens_kind(made["camera"]) == lens
    out = str(tmp_path / "p.png")
    info = preview.render_views(out, made, max_size=SIZE, samples=SAMPLES)
    view = info["view"]
    assert view.kind == lens
    cam = np.array(made["camera"].matrix_world)[:3, 3]
    # The side camera is away from the capture point: round the orbit for a pinhole, pulled out
    # behind or above it for the wide lenses.
    away = np.linalg.norm(view.location - cam) / view.median_distance
    assert away > (0.4 if lens == "pinhole" else 1.0)
    if lens == "panorama":
        assert view.location[2] > cam[2] + view.median_distance   # looking down from above
    photo, side = panels(out, info)
    assert shown_fraction(photo) > 0.5, lens
    assert shown_fraction(side) > 0.3, lens
    canvas = preview.read_png(out)
    assert canvas.shape[0] > photo.shape[0]                    # the caption bar below the panels
    bar = canvas[photo.shape[0]:]
    assert np.mean(bar.max(axis=-1) > 0.5) > 0.02              # with writing in it


def _user_scene():
    cam = bpy.data.objects.new("UserCam", bpy.data.cameras.new("UserCam"))
    bpy.context.scene.collection.objects.link(cam)
    scene = bpy.context.scene
    scene.camera = cam
    world = bpy.data.worlds.new("UserWorld")
    scene.world = world
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.render.filepath = "//renders/user_"
    scene.cycles.samples = 77
    scene.view_settings.view_transform = "AgX" if "AgX" in [
        i.identifier for i in scene.view_settings.bl_rna.properties["view_transform"].enum_items] else "Filmic"
    scene.frame_start, scene.frame_end = 5, 9
    return cam


def _settings(scene) -> tuple:
    r = scene.render
    return (scene.camera.name if scene.camera else None, scene.world.name if scene.world else None,
            r.engine, r.filepath, r.resolution_x, r.resolution_y, r.resolution_percentage,
            r.image_settings.file_format, scene.cycles.samples, scene.view_settings.view_transform,
            scene.frame_start, scene.frame_end, scene.frame_current)


def _data() -> dict:
    return {attr: sorted(i.name for i in getattr(bpy.data, attr))
            for attr in ("objects", "cameras", "worlds", "images", "actions", "meshes", "materials")}


def test_the_preview_leaves_no_trace_in_the_saved_file(bpy_fresh, tmp_path):
    _user_scene()
    made = reconstruct.build_from_prediction(wall_prediction(True), "wall", ("mesh", "points", "camera"))
    before_settings, before_data = _settings(bpy.context.scene), _data()
    preview.render_views(str(tmp_path / "p.png"), made, max_size=SIZE, samples=SAMPLES)
    assert _settings(bpy.context.scene) == before_settings
    assert _data() == before_data
    blend = tmp_path / "saved.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend), check_existing=False)
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    scene = bpy.context.scene
    assert scene.camera.name == "UserCam" and scene.world.name == "UserWorld"
    assert not [o for o in bpy.data.objects if "Orbit" in o.name]
    assert not [w for w in bpy.data.worlds if "Preview" in w.name]
    assert sorted(o.name for o in bpy.data.objects) == before_data["objects"]


def test_turntable_orbits_and_restores_the_scene(bpy_fresh, tmp_path):
    av = pytest.importorskip("av")
    from unik3d_blender.render import turntable
    _user_scene()
    made = reconstruct.build_from_prediction(wall_prediction(True), "wall", ("mesh", "camera"))
    before_settings, before_data = _settings(bpy.context.scene), _data()
    out = tmp_path / "spin.mp4"
    turntable.render_turntable(str(out), made, frames=4, max_size=SIZE, samples=SAMPLES)
    assert _settings(bpy.context.scene) == before_settings
    assert _data() == before_data
    with av.open(str(out)) as movie:
        frames = [f.to_ndarray(format="rgb24").astype(int) for f in movie.decode(video=0)]
    assert len(frames) == 4 and frames[0].shape == (48, 64, 3)
    # the camera moves: frame 2 (35° to the right) is not frame 1 (the photo's own viewpoint)
    assert np.mean(np.abs(frames[0] - frames[1]).max(axis=-1) > 30) > 0.05
    assert sorted(os.listdir(tmp_path)) == ["spin.mp4"]


def test_turntable_refuses_a_wrong_extension(bpy_fresh, tmp_path):
    from unik3d_blender.render import turntable
    from unik3d_blender.errors import AddonError
    made = reconstruct.build_from_prediction(wall_prediction(True), "wall", ("mesh", "camera"))
    with pytest.raises(AddonError, match=r"\.mp4"):
        turntable.render_turntable(str(tmp_path / "spin.gif"), made, frames=4)
    assert os.listdir(tmp_path) == []


def test_new_objects_are_selected_active_and_framed(bpy_fresh):
    from unik3d_blender.ui import show_result
    mesh = bpy.data.meshes.new("UserMesh")
    user = bpy.data.objects.new("UserObject", mesh)
    bpy.context.scene.collection.objects.link(user)
    user.select_set(True)
    bpy.context.view_layer.objects.active = user
    made = reconstruct.build_from_prediction(wall_prediction(True), "wall", ("mesh", "points", "camera"))
    views = [a.spaces.active.region_3d for w in bpy.context.window_manager.windows
             for a in w.screen.areas if a.type == 'VIEW_3D']
    before = [tuple(r.view_location) for r in views]
    hint = show_result.show_result(made, bpy.context)
    selected = sorted(o.name for o in bpy.context.view_layer.objects if o.select_get())
    assert selected == sorted(o.name for o in made["collection"].objects)
    assert bpy.context.view_layer.objects.active == made["camera"]
    # Every 3D View of the file (the bpy module's home file keeps one) now looks at the new
    # objects, which span y = 0 (the rig at the capture point) to 4 m (the wall).
    for r3d, old in zip(views, before):
        assert 0.5 < r3d.view_location[1] < 3.5 and abs(r3d.view_location[0]) < 0.5, (old, tuple(r3d.view_location))
    # the built camera became the scene camera (the file had none): Numpad 0 looks through it
    assert bpy.context.scene.camera == made["camera"] and "Numpad 0" in hint
    other = reconstruct.build_from_prediction(wall_prediction(False), "wall", ("mesh", "camera"))
    assert "Ctrl+Numpad 0" in show_result.show_result(other, bpy.context)
    assert bpy.context.view_layer.objects.active == other["camera"]
    assert not made["mesh"].select_get()


def test_captions_are_ink_in_the_image():
    mask = bitmap_font.text_mask("DEMO 30°", scale=2)
    assert mask.shape == (14, 2 * 6 * 8)
    assert mask.any() and not mask[:, -2:].any()            # the gap after the last glyph
    np.testing.assert_array_equal(bitmap_font.text_mask("e"), bitmap_font.text_mask("E"))
    assert not np.array_equal(bitmap_font.glyph("O"), bitmap_font.glyph("0"))
    canvas = np.zeros((10, 20, 3), np.float32)
    bitmap_font.draw_text(canvas, "WIDE TEXT", -3, 5)      # clipped, not an error
    assert canvas.any() and canvas[:5].max() == 0


@pytest.mark.parametrize("args, message", [
    (["--turntable", "spin.gif"], "must end in .mp4"),
    (["--preview", "p.png", "--outputs", "camera"], "--preview needs the mesh or points output"),
    (["--turntable", "t.mp4", "--outputs", "mesh"], "--turntable needs the camera output"),
])
def test_cli_refuses_bad_preview_options(tmp_path, args, message):
    photo = ROOT / "samples" / "room.jpg"
    proc = subprocess.run([sys.executable, "-m", "unik3d_blender", str(photo), "-o", str(tmp_path / "r.blend"),
                           *[str(tmp_path / a) if a.endswith((".gif", ".png", ".mp4")) else a for a in args]],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr
    assert os.listdir(tmp_path) == []


def test_frame_selected_without_any_window_is_a_no_op():
    from types import SimpleNamespace

    from unik3d_blender.ui import show_result
    assert show_result.frame_selected(SimpleNamespace()) == 0
    assert show_result.frame_selected(SimpleNamespace(window_manager=SimpleNamespace(windows=[]))) == 0


@pytest.fixture
def addon_on_fake_worker(bpy_fresh, monkeypatch, tmp_path):
    """The add-on enabled, its worker the fake one of tests/fake_worker (no torch, no network)."""
    import addon_utils

    from unik3d_blender.worker import client as worker_client
    monkeypatch.setenv("UNIK3D_WEIGHTS_DIR", str(tmp_path / "weights"))
    monkeypatch.setattr(worker_client, "PROJECT_ROOT", Path(__file__).resolve().parent / "fake_worker")
    addon_utils.enable("unik3d_blender", default_set=True, handle_error=None)
    from unik3d_blender.ui import settings as addon_settings
    addon_settings.addon_preferences().python = sys.executable
    yield bpy_fresh
    worker_client.shutdown_all()
    addon_utils.disable("unik3d_blender", default_set=True)


def test_reconstruct_image_operator_selects_what_it_built(addon_on_fake_worker, tmp_path):
    photo = tmp_path / "kitchen.png"
    photo.write_bytes(b"the fake worker makes up an 8x6 image")
    user = bpy.data.objects.new("UserObject", bpy.data.meshes.new("UserMesh"))
    bpy.context.scene.collection.objects.link(user)
    user.select_set(True)
    assert bpy.ops.unik3d.reconstruct_image(filepath=str(photo), use_points=False) == {'FINISHED'}
    coll = bpy.data.collections["kitchen"]
    selected = sorted(o.name for o in bpy.context.view_layer.objects if o.select_get())
    assert selected == sorted(o.name for o in coll.objects)
    assert bpy.context.view_layer.objects.active.type == "CAMERA"


def test_cli_writes_the_two_view_preview_and_a_turntable(tmp_path):
    """`python -m unik3d_blender IMAGE --preview P --turntable T` with the bundled demo model."""
    pytest.importorskip("torch")
    from PIL import Image
    if not (ROOT / "model" / "weights_demo" / "model.safetensors").exists():
        pytest.skip("no bundled demo model")
    u, v = np.meshgrid(np.arange(64), np.arange(48))
    photo = tmp_path / "photo.png"
    Image.fromarray(np.stack([u * 4, v * 5, (u * v) % 256], -1).astype(np.uint8)).save(photo)
    out = tmp_path / "out"
    out.mkdir()
    proc = subprocess.run([sys.executable, "-m", "unik3d_blender", str(photo), "--resolution-level", "0",
                           "-o", str(out / "r.blend"), "--preview", str(out / "p.png"),
                           "--turntable", str(out / "t.mp4")],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert sorted(os.listdir(out)) == ["p.png", "r.blend", "t.mp4"]
    shown = np.asarray(Image.open(out / "p.png").convert("RGB"))
    assert shown.shape[1] > 2 * 64 and shown.shape[0] > 48          # two panels over captions
    av = pytest.importorskip("av")
    with av.open(str(out / "t.mp4")) as movie:
        assert sum(1 for _ in movie.decode(video=0)) == 48
    bpy.ops.wm.open_mainfile(filepath=str(out / "r.blend"))
    assert not [o for o in bpy.data.objects if "Orbit" in o.name]
    assert bpy.context.scene.camera.name == "photo Camera"
    rig = next(o for o in bpy.data.collections["photo"].objects if o.type == "EMPTY")
    assert rig["unik3d_demo_weights"]                               # what the caption named
    assert preview.model_label(rig).startswith("MODEL: BUNDLED DEMO")


def test_captions_name_the_views_and_the_model(bpy_fresh):
    left = np.full((40, 200, 3), 0.5, np.float32)
    right = np.full((40, 200, 3), 0.3, np.float32)
    canvas, boxes = preview.compose_panels(left, right, ("PHOTO VIEW", "SIDE VIEW"), "MODEL: DEMO")
    assert boxes == [(0, 0, 200, 40), (204, 0, 404, 40)]
    np.testing.assert_array_equal(canvas[:40, :200], left)
    np.testing.assert_array_equal(canvas[:40, 204:], right)
    for text, x, y in (("PHOTO VIEW", 3, 42), ("SIDE VIEW", 207, 42), ("MODEL: DEMO", 3, 53)):
        mask = bitmap_font.text_mask(text)
        ink = canvas[y:y + mask.shape[0], x:x + mask.shape[1]].min(axis=-1) > 0.3
        np.testing.assert_array_equal(ink, mask, err_msg=text)
    rig = bpy.data.objects.new("Rig", None)
    assert "NOT RECORDED" in preview.model_label(rig)
    rig["unik3d_demo_weights"], rig["unik3d_arch"] = True, "vits"
    assert preview.model_label(rig).startswith("MODEL: BUNDLED DEMO")
    rig["unik3d_demo_weights"], rig["unik3d_arch"] = False, "vitl"
    rig["unik3d_weights"] = "/models/unik3d-vitl/"
    assert preview.model_label(rig) == "MODEL: OFFICIAL UNIK3D VITL CHECKPOINT unik3d-vitl"


_PREVIEW_42 = r"""
import json, os, sys
sys.path.insert(0, sys.argv[1])
import numpy as np
import bpy
bpy.ops.wm.read_homefile(use_empty=True)
from unik3d_blender.pipeline import reconstruct
from unik3d_blender.render import preview, turntable
from unik3d_blender.prediction import Prediction
from unik3d_blender.ui import show_result
made = reconstruct.build_from_prediction(Prediction.load(sys.argv[3]), "wall", ("mesh", "points", "camera"))
out = os.path.join(sys.argv[2], "p.png")
info = preview.render_views(out, made, max_size=64, samples=2)
img = preview.read_png(out)
filled = [float(np.mean(np.abs(img[y0:y1, x0:x1] - np.asarray(preview.BACKGROUND)).max(axis=-1) > 0.06))
          for x0, y0, x1, y1 in info["panels"]]
movie = os.path.join(sys.argv[2], "t.mp4")
turntable.render_turntable(movie, made, frames=3, max_size=64, samples=2)
show_result.show_result(made, bpy.context)
r = {"version": list(bpy.app.version), "filled": filled, "kind": info["view"].kind,
     "movie": os.path.getsize(movie), "objects": sorted(o.name for o in bpy.data.objects),
     "worlds": [w.name for w in bpy.data.worlds], "active": bpy.context.view_layer.objects.active.name}
print("RESULT " + json.dumps(r))
"""


def test_preview_and_turntable_on_blender_42(run42, tmp_path):
    pred = wall_prediction(True)
    npz = tmp_path / "wall.npz"
    np.savez(npz, points=pred.points, rays=pred.rays, distance=pred.distance, depth=pred.depth,
             confidence=pred.confidence, image=pred.image)
    r = run42(_PREVIEW_42, str(tmp_path), str(npz))
    assert r["version"][:2] == [4, 2] and r["kind"] == "pinhole"
    assert min(r["filled"]) > 0.3
    assert r["movie"] > 0
    assert r["objects"] == ["wall Camera", "wall Mesh", "wall Points", "wall Rig"]
    assert r["worlds"] == [] and r["active"] == "wall Camera"
