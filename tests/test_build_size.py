"""What a build stores and in which words: the cloud keeps only attributes something reads, the
point footprint at the sampled pixels is the full-field one, the default density stays under
its limits, the exact rig speaks AUTO/ALWAYS/NEVER everywhere, and there is one
`write_camera_json`."""
from __future__ import annotations

import inspect
import json

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from unik3d_blender.lens import camera_json  # noqa: E402
from unik3d_blender import compat  # noqa: E402
from unik3d_blender.geometry import mesh, points  # noqa: E402
from unik3d_blender.camera import osl_rig, rig  # noqa: E402
from unik3d_blender.pipeline import reconstruct  # noqa: E402
from unik3d_blender.errors import AddonError  # noqa: E402
from unik3d_blender.prediction import Prediction  # noqa: E402


def pinhole(h: int, w: int) -> Prediction:
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([(u - w / 2) / w, (v - h / 2) / w, np.ones_like(u)], -1)
    return Prediction.from_rays(rays, 2.0 + 0.01 * u)


def test_the_cloud_stores_no_attribute_nobody_reads(bpy_fresh):
    made = reconstruct.build_from_prediction(pinhole(12, 16), "p", ("points",))
    names = {a.name for a in made["points"].data.attributes if not a.name.startswith(".")}
    assert names == {"position", "radius", "confidence", points.COLOR_ATTRIBUTE}
    # The material reads the colour, the renderer the radius; confidence is documented for users.
    mat = made["points_material"]
    used = {n.attribute_name for n in mat.node_tree.nodes if n.type == "ATTRIBUTE"}
    assert points.COLOR_ATTRIBUTE in used


@pytest.mark.parametrize("step", [2, 3, 4, 9])
def test_point_footprint_at_the_samples_is_the_full_field_one(step):
    rng = np.random.default_rng(step)
    rays = rng.normal(size=(41, 57, 3)).astype(np.float32)
    rays[5, 7] = np.nan                   # pixels without a ray, one and a whole row
    rays[16] = np.nan
    rows, cols = mesh.sample_indices(41, step), mesh.sample_indices(57, step)
    want = points.pixel_angle(rays)[rows][:, cols]
    np.testing.assert_array_equal(points.pixel_angle_at(rays, rows, cols), want)


@pytest.mark.parametrize("hw", [(866, 1155), (3000, 4000), (1080, 1920), (4000, 3000), (100, 5000)])
def test_default_density_is_the_finest_step_under_the_limits(hw):
    h, w = hw
    for step_fn, limit in ((mesh.auto_step, mesh.MAX_AUTO_VERTICES),
                           (points.auto_step, points.MAX_AUTO_POINTS)):
        step = step_fn(h, w)
        n = len(mesh.sample_indices(h, step)) * len(mesh.sample_indices(w, step))
        assert n <= limit
        if step > 1:
            finer = len(mesh.sample_indices(h, step - 1)) * len(mesh.sample_indices(w, step - 1))
            assert finer > limit


def test_one_vocabulary_for_the_exact_rig(bpy_fresh):
    from unik3d_blender import choices, validate
    ui_items = choices.enum_items(choices.EXACT_RIG)
    assert tuple(item[0] for item in ui_items) == osl_rig.EXACT_MODES == ("AUTO", "ALWAYS", "NEVER")
    for word in ("auto", "Always", "NEVER"):
        assert validate.check_exact_rig(word) == word.upper()
    for old in ("exact", "parametric", "EXACT", "PARAMETRIC"):
        with pytest.raises(AddonError, match="auto, always or never"):
            validate.check_exact_rig(old)
    cam = bpy.data.cameras.new("c")
    rays = pinhole(8, 10).rays
    with pytest.raises(AddonError, match="AUTO, ALWAYS, NEVER"):
        osl_rig.setup_camera(cam, rays, exact="PARAMETRIC")
    fit, used = osl_rig.setup_camera(cam, rays, exact="NEVER")
    assert not used and cam.type == "PERSP"
    if compat.HAS_CUSTOM_CAMERA:
        import tempfile
        fit, used = osl_rig.setup_camera(cam, rays, fit, exact="ALWAYS", directory=tempfile.mkdtemp())
        assert used and cam.type == "CUSTOM"


def test_one_write_camera_json(bpy_fresh, tmp_path):
    assert rig.write_camera_json is camera_json.write_camera_json
    assert list(inspect.signature(camera_json.write_camera_json).parameters) == [
        "source", "path", "width", "height"]
    made = reconstruct.build_from_prediction(pinhole(12, 16), "p", ("camera",))
    obj = made["camera"]
    # A UniK3D camera object: its photo's size by default; a fit or a plain camera: as given.
    err = camera_json.write_camera_json(obj, tmp_path / "obj.json")
    fit = json.loads(obj.data["unik3d_parametric"])
    assert fit["resolution"] == [16, 12] and err == 0.0
    from unik3d_blender.lens.camera_fit import CameraFit
    camera_json.write_camera_json(CameraFit.from_dict(fit), tmp_path / "fit.json")
    assert (json.loads((tmp_path / "obj.json").read_text())
            == json.loads((tmp_path / "fit.json").read_text()))
    user = bpy.data.objects.new("User", bpy.data.cameras.new("User"))
    with pytest.raises(AddonError, match="not a UniK3D camera"):
        camera_json.write_camera_json(user, tmp_path / "user.json")
    camera_json.write_camera_json(user, tmp_path / "user.json", 64, 48)
    assert json.loads((tmp_path / "user.json").read_text())["name"] == "Pinhole"
    with pytest.raises(AddonError, match="does not exist"):
        camera_json.write_camera_json(obj, tmp_path / "nope" / "x.json")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fit.json", "obj.json", "user.json"]
