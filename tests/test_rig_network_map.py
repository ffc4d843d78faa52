"""The exact rig stores its rays at the network's resolution and the OSL shader repeats the
official resize: rendered, every full-size pixel gets its predicted ray (non-square, padded both
ways, panoramic); the .blend carries the small map; a file made with the earlier full-size map
and shader still renders the same, before and after the shader is upgraded."""
from __future__ import annotations

import os

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
torch = pytest.importorskip("torch")

from model import preprocess  # noqa: E402
from unik3d_blender import compat  # noqa: E402
from unik3d_blender.camera import osl_rig  # noqa: E402
from unik3d_blender.pipeline import reconstruct  # noqa: E402
from synth.ray_render import render_rays  # noqa: E402
from unik3d_blender.camera.rays import camera_rays  # noqa: E402
from unik3d_blender.prediction import Prediction  # noqa: E402

pytestmark = pytest.mark.skipif(not compat.HAS_CUSTOM_CAMERA, reason="CUSTOM cameras need Blender 4.5+")

# The shader as it was before network maps (one texel per pixel, nearest): what older files hold.
OLD_SHADER = """#include "stdcycles.h"
shader unik3d_ray_map(
    string ray_map = "",
    output point position = point(0.0, 0.0, 0.0),
    output vector direction = vector(0.0, 0.0, 1.0),
    output color throughput = color(1.0, 1.0, 1.0))
{
    point sensor = camera_shader_raster_position();
    float s = sensor[0];
    float t = 1.0 - sensor[1];
    float alpha = 0.0;
    color ray = texture(ray_map, s, t, "interp", "closest", "width", 0.0, "wrap", "black",
                        "alpha", alpha);
    vector d = vector(ray[0], -ray[1], ray[2]);
    if (alpha < 0.5 || length(d) < 0.5) {
        throughput = color(0.0);
        return;
    }
    direction = normalize(d);
}
"""


def angle_deg(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), (a * b).sum(-1)))


def warped_net(hn: int, wn: int, pano: bool = False) -> np.ndarray:
    """A lopsided wide-angle field on the network grid that no Blender lens reproduces; `pano`: a
    wobbly 360° × 180° sphere."""
    u, v = np.meshgrid((np.arange(wn) + 0.5) / wn, (np.arange(hn) + 0.5) / hn)
    if pano:
        lon = (u - 0.5) * 2 * np.pi + 0.1 * np.sin(5 * v)
        lat = (v - 0.5) * np.pi * 0.98
        rays = np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], -1)
    else:
        x, y = (u - 0.5) * 2.0, (v - 0.5) * 1.4
        rays = np.stack([x * (1 + 0.6 * (x * x + y * y) + 0.3 * x), y, np.ones_like(x)], -1)
    return (rays / np.linalg.norm(rays, axis=-1, keepdims=True)).astype(np.float32)


def official_prediction(net: np.ndarray, h: int, w: int) -> Prediction:
    """What the predictor returns for a photo of h × w whose network rays are `net`: the full-size
    rays from model.preprocess.postprocess itself, plus the network map and paddings."""
    pads, padded = preprocess.get_paddings(h, w)
    plan = preprocess.Plan((h, w), pads, padded, 1.0, net.shape[:2], (0.0, 1.0))
    t = torch.from_numpy(net).permute(2, 0, 1)[None]
    rays = preprocess.postprocess({"points": t, "rays": t, "confidence": t[:, :1]}, plan)["rays"]
    rays = rays[0].permute(1, 2, 0).numpy()
    assert rays.shape == (h, w, 3)
    dist = 2.0 + 0.01 * np.arange(w)[None, :] * np.ones((h, 1))
    return Prediction.from_rays(rays, dist, net_rays=net, paddings=pads)


# (photo H, W), (network Hn, Wn), panorama: non-square, wide (top/bottom padding), tall
# (left/right padding), 2:1 panorama.
CASES = {
    "non_square": ((30, 40), (14, 21), False),
    "wide_padded": ((18, 60), (14, 35), False),
    "tall_padded": ((56, 21), (28, 14), False),
    "panorama": ((24, 48), (14, 28), True),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_network_map_renders_every_full_size_ray(bpy_fresh, tmp_path, case):
    (h, w), (hn, wn), pano = CASES[case]
    pred = official_prediction(warped_net(hn, wn, pano), h, w)
    made = reconstruct.build_from_prediction(pred, case, ("camera",), exact_rig="always",
                                             ray_map_dir=tmp_path)
    cam = made["camera"].data
    assert cam.type == "CUSTOM" and cam["unik3d_ray_map_layout"] == "NETWORK"
    image = bpy.data.images[cam["unik3d_ray_map_image"]]
    assert tuple(image.size) == (wn, hn) and image.packed_file is not None
    rendered = render_rays(cam, w, h)
    assert np.isfinite(rendered).all()
    err = angle_deg(rendered, pred.rays)
    assert err.max() < 0.01, f"{case}: worst rendered ray {err.max():.4f}° off"
    # camera_rays reads the same rays back without rendering.
    assert angle_deg(camera_rays(cam, w, h), pred.rays).max() < 1e-3


def test_network_map_survives_save_and_reload(bpy_fresh, tmp_path):
    (h, w), (hn, wn), _ = CASES["wide_padded"]
    pred = official_prediction(warped_net(hn, wn), h, w)
    made = reconstruct.build_from_prediction(pred, "shot", ("camera",), exact_rig="always",
                                             ray_map_dir=tmp_path / "build")
    os.makedirs(tmp_path / "shot")
    blend = tmp_path / "shot" / "shot.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    os.remove(made["camera"].data.cycles_custom["ray_map"])
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    osl_rig.refresh_rigs()
    cam = bpy.data.cameras["shot Camera"]
    assert os.path.isfile(cam.cycles_custom["ray_map"])
    assert angle_deg(render_rays(cam, w, h), pred.rays).max() < 0.01


def test_a_file_with_the_old_full_size_map_renders_the_same(bpy_fresh, tmp_path):
    """An earlier file: full-size map, the old shader's text and parameters. Reopened it renders
    its rays; switching it to the exact rig again (the new shader) still renders them."""
    from cycles import osl
    (h, w), (hn, wn), _ = CASES["non_square"]
    old_pred = official_prediction(warped_net(hn, wn), h, w)
    old_pred.net_rays = old_pred.paddings = None      # what an older worker's .npz gave
    made = reconstruct.build_from_prediction(old_pred, "old", ("camera",), exact_rig="always",
                                             ray_map_dir=tmp_path)
    cam = made["camera"].data
    assert "unik3d_ray_map_layout" not in cam
    image = bpy.data.images[cam["unik3d_ray_map_image"]]
    assert tuple(image.size) == (w, h)
    # Turn it into what the earlier add-on wrote: its shader text, compiled, only `ray_map` set.
    path = cam.cycles_custom["ray_map"]
    text = cam.custom_shader
    text.clear()
    text.write(OLD_SHADER)
    osl.update_custom_camera_shader(cam, lambda kind, message: None)
    assert set(cam.cycles_custom.keys()) == {"ray_map"}
    cam.cycles_custom["ray_map"] = path
    blend = tmp_path / "old.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    cam = bpy.data.cameras["old Camera"]
    before = render_rays(cam, w, h)
    assert angle_deg(before, old_pred.rays).max() < 0.01
    osl_rig.use_exact(cam)                              # today's shader, same file
    assert "bilinear" in cam.custom_shader.as_string() and cam.cycles_custom["bilinear"] == 0
    after = render_rays(cam, w, h)
    assert angle_deg(after, before).max() < 1e-4


def test_the_blend_carries_the_network_map_not_the_photo_size(bpy_fresh, tmp_path):
    """A 4:3 photo 12× the network's pixels: the packed map is the network's size."""
    h, w = 420, 560
    net = warped_net(42, 56)
    small = official_prediction(net, h, w)
    full = Prediction.from_rays(small.rays, small.distance)
    sizes = {}
    for name, pred in (("net", small), ("full", full)):
        bpy.ops.wm.read_homefile(use_empty=True)
        reconstruct.build_from_prediction(pred, name, ("camera",), exact_rig="always",
                                          ray_map_dir=tmp_path / name)
        bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / f"{name}.blend"))
        sizes[name] = os.path.getsize(tmp_path / f"{name}.blend")
    # 560 × 420 float RGBA (3.8 MB raw, ~2.4 MB as a ZIP EXR) vs 56 × 42 (38 kB raw).
    assert sizes["full"] > 1_500_000 and sizes["net"] * 10 < sizes["full"], sizes
