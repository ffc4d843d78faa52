"""The shared bounds (validate.py) that keep a scene from degenerating, the output checks every
command line uses (cli/extras.py: a real write probe, links followed, an input never written),
and the Ctrl-C shield (cli/exits.py). No Blender needed."""
from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from unik3d_blender import validate
from unik3d_blender.cli import exits, extras
from unik3d_blender.errors import AddonError


@pytest.mark.parametrize("value, ok", [(1.0, True), (1e-3, True), (1e3, True), (0.5, True), (1e308, False),
                                       (1e-300, False), (0.0, False), (-1.0, False), (float("nan"), False),
                                       (float("inf"), False), (True, False)])
def test_scale_bounds(value, ok):
    if ok:
        assert validate.check_scale(value) == value
    else:
        with pytest.raises(AddonError, match="scale must be"):
            validate.check_scale(value)


def test_a_real_distance_takes_metres_to_kilometres():
    assert validate.check_scale(5000.0, "distance", validate.DISTANCE_RANGE) == 5000.0
    with pytest.raises(AddonError, match="between 0.0001 and 1e"):
        validate.check_scale(1e9, "distance", validate.DISTANCE_RANGE)


def test_a_step_must_leave_a_row_inside_the_border():
    validate.check_step_fits(None, 48, 64, "mesh step")
    validate.check_step_fits(1, 2, 3, "mesh step")        # a tiny image at full density
    validate.check_step_fits(23, 48, 64, "mesh step")
    with pytest.raises(AddonError, match=r"mesh step 24 is too large for a 64×48 image: at most 23"):
        validate.check_step_fits(24, 48, 64, "mesh step")
    with pytest.raises(AddonError, match="point step 100000"):
        validate.check_step_fits(100000, 3000, 4000, "point step")


def test_distances_outside_what_a_camera_sees_are_counted():
    d = np.full((4, 5), 3.0, np.float32)
    d[0, 0] = np.nan                                      # no surface: fine
    validate.check_distances(d, "p.npz")
    d[1, :2] = 1e38
    with pytest.raises(AddonError, match=r"p.npz: 2 distances lie outside 0.0001–1e\+06 m \(from 3 to 1e\+38 m\)"):
        validate.check_distances(d, "p.npz")
    with pytest.raises(AddonError, match="1 distances"):
        validate.check_distances(np.array([[1e-30, 2.0]]), "x")


@pytest.mark.parametrize("value, message", [(1e-9, "must be between 0.001 and 100 m"), (1e9, "must be between"),
                                            (0.0, "must be more than 0 m"), (float("nan"), "must be more than 0 m")])
def test_voxel_bounds(value, message):
    assert validate.check_voxel(0.02) == 0.02 and validate.check_voxel(None) is None
    with pytest.raises(AddonError, match=message):
        validate.check_voxel(value, "fuse: voxel size")


@pytest.mark.parametrize("params, ok", [([50, 50, 32, 24], True), ([1e30, 1e30, 32, 24], False),
                                        ([0, 50, 32, 24], False), ([50, 50, 1e30, 24], False),
                                        ([-5, 50, 32, 24], False)])
def test_known_camera_bounds(params, ok):
    camera = {"name": "Pinhole", "params": params}
    if ok:
        assert validate.load_camera_json(camera)["params"] == [float(p) for p in params]
    else:
        with pytest.raises(AddonError, match="focal lengths must be in"):
            validate.load_camera_json(camera)
    # Spherical's first four are unused; OPENCV's 15-parameter form has one focal length.
    validate.load_camera_json({"name": "Spherical", "params": [0, 0, 0, 0, 64, 32, 3.14, 1.57]})
    validate.load_camera_json({"name": "OPENCV", "params": [50.0, 0.0, 24.0] + [0.0] * 12})


def test_the_model_refuses_the_same_camera():
    cameras = pytest.importorskip("model.cameras")
    from model.errors import UniK3DError
    with pytest.raises(UniK3DError, match="within 1e\\+06 pixels"):
        cameras.camera_from_json({"name": "Pinhole", "params": [1e30, 1e30, 32, 24]})


def test_a_blend_is_known_by_its_first_bytes(tmp_path):
    (tmp_path / "a.blend").write_bytes(b"BLENDER-v405RENDH")
    (tmp_path / "z.blend").write_bytes(b"\x28\xb5\x2f\xfd rest")
    (tmp_path / "t.blend").write_text("not a blend")
    assert validate.check_blend_file(tmp_path / "a.blend", "--open") == str(tmp_path / "a.blend")
    validate.check_blend_file(tmp_path / "z.blend", "--open")
    with pytest.raises(AddonError, match="--open .*t.blend: not a .blend file"):
        validate.check_blend_file(tmp_path / "t.blend", "--open")
    with pytest.raises(AddonError, match=".blend file not found"):
        validate.check_blend_file(tmp_path / "none.blend", "--open")


@pytest.mark.parametrize("folder", ["/proc", "/sys/kernel"])
def test_a_folder_nothing_can_be_written_to_is_refused_by_the_final_path(folder):
    if not os.path.isdir(folder):
        pytest.skip(f"no {folder} here")
    with pytest.raises(AddonError, match=f"^{folder}/r.ply: the PLY cannot be written in {folder} "):
        extras.check_path(f"{folder}/r.ply", "PLY", (".ply",))
    with pytest.raises(AddonError, match="the ST-map folder cannot be written"):
        extras.check_folder(folder, "ST-map")


def test_a_read_only_folder_is_refused(tmp_path):
    if os.geteuid() == 0:
        pytest.skip("root writes into read-only folders (the /proc and /sys tests cover root)")
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        with pytest.raises(AddonError, match="permission denied"):
            extras.check_path(str(folder / "r.blend"), "output", (".blend",))
    finally:
        folder.chmod(0o755)


def test_the_probe_leaves_nothing(tmp_path):
    extras.check_path(str(tmp_path / "r.blend"), "output", (".blend",))
    assert list(tmp_path.iterdir()) == []


def test_a_device_is_not_an_output():
    with pytest.raises(AddonError, match="exists and is not a plain file"):
        extras.check_path("/dev/null", "PLY")


def test_a_link_is_followed_to_the_file_it_names(tmp_path):
    (tmp_path / "real").mkdir()
    os.symlink(tmp_path / "real" / "r.blend", tmp_path / "link.blend")
    assert extras.check_path(str(tmp_path / "link.blend"), "output", (".blend",)) == str(tmp_path / "real" / "r.blend")


def test_an_output_on_an_input_is_refused_by_name_through_links(tmp_path):
    (tmp_path / "p.npz").write_bytes(b"x")
    os.symlink(tmp_path / "p.npz", tmp_path / "sym.npz")
    os.link(tmp_path / "p.npz", tmp_path / "hard.npz")
    names = {"output": "-o", "prediction": "--prediction"}
    for out in ("p.npz", "sym.npz", "hard.npz", "sub/../p.npz"):
        targets = {"output": str(tmp_path / "r.blend"), "prediction": str(tmp_path / out)}
        with pytest.raises(AddonError, match=r"--prediction would overwrite the input \(--from-prediction\)"):
            extras.check_not_inputs(targets, names, {"--from-prediction": str(tmp_path / "p.npz")})
    with pytest.raises(AddonError, match="-o and --prediction name the same file"):
        extras.check_not_inputs({"output": str(tmp_path / "a"), "prediction": str(tmp_path / "a")}, names, {})


def test_ctrl_c_is_held_in_a_shield_and_raised_right_after():
    seen = []

    def body():
        with exits.shielded():
            os.kill(os.getpid(), signal.SIGINT)
            seen.append("the block finished")
        seen.append("not reached")

    assert exits.run(body) == exits.INTERRUPTED
    assert seen == ["the block finished"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler   # put back


def test_an_error_made_of_an_interrupt_still_ends_as_interrupted(capsys):
    def body():
        try:
            os.kill(os.getpid(), signal.SIGINT)
        except KeyboardInterrupt:
            raise AddonError("Cycles' OSL tools are not available") from None   # a swallowed interrupt

    assert exits.run(body) == exits.INTERRUPTED
    assert capsys.readouterr().err == "error: interrupted; nothing written\n"


def test_an_interrupt_after_the_outputs_says_they_are_complete(capsys):
    def body():
        exits.mark_written()
        os.kill(os.getpid(), signal.SIGINT)

    assert exits.run(body) == exits.INTERRUPTED
    assert "after every output had been written" in capsys.readouterr().err
