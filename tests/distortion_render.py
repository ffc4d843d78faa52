"""A rendered check of the fitted tracking-camera lens, in any Blender 4.2–5.0 (also run as a
script: `python tests/distortion_render.py ROOT` prints `RESULT {json}`).

A grid of small glowing balls is rendered with Cycles through a real distorted lens (Blender's
polynomial fisheye set up as an equidistant lens of ~95° across), whose rays come from
`camera_rays`. Each Blender tracking model is fitted to those rays, written into a Movie
Clip of the plate, and the plate is undistorted by the compositor's Movie Distortion node; the
balls' centroids are compared with a render of the same scene through the fitted pinhole."""
from __future__ import annotations

import json
import math
import os
import sys
import tempfile

import numpy as np

W, H = 240, 180
F_PX, CX, CY = 150.0, 125.0, 88.0      # the plate's equidistant lens (top-left pixel frame)


def _blobs(gray: np.ndarray, thr: float = 0.25) -> np.ndarray:
    """Intensity-weighted centroids (x, y; top-left, pixel centre at +0.5) of 4-connected blobs."""
    mask = gray > thr
    h, w = mask.shape
    label = np.where(mask, np.arange(h * w).reshape(h, w), h * w).astype(np.int64)
    big = h * w
    while True:   # propagate the smallest index through each blob
        prev = label
        pad = np.pad(label, 1, constant_values=big)
        nb = np.minimum.reduce([pad[1:-1, 1:-1], pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]])
        label = np.where(mask, nb, big)
        if np.array_equal(label, prev):
            break
    ys, xs = np.nonzero(mask)
    ids = label[ys, xs]
    out = []
    for i in np.unique(ids):
        m = ids == i
        if m.sum() < 3:
            continue
        wgt = gray[ys[m], xs[m]]
        out.append((np.average(xs[m] + 0.5, weights=wgt), np.average(ys[m] + 0.5, weights=wgt)))
    return np.array(out)


def _render(bpy, scene, path: str) -> np.ndarray:
    scene.render.filepath = path
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(path, check_existing=False)
    buf = np.empty(W * H * 4, np.float32)
    img.pixels.foreach_get(buf)
    bpy.data.images.remove(img)
    return buf.reshape(H, W, 4)[::-1, :, :3].mean(-1)


def _compositor(bpy, scene):
    """(tree, image node, movie distortion node) wired image → distortion → output."""
    if hasattr(scene, "compositing_node_group"):          # 5.0: a node group
        tree = bpy.data.node_groups.new("unik3d_check", "CompositorNodeTree")
        scene.compositing_node_group = tree
        out = tree.nodes.new("NodeGroupOutput")
        tree.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
    else:                                                   # 4.2: the scene's own tree
        scene.use_nodes = True
        tree = scene.node_tree
        for node in list(tree.nodes):
            tree.nodes.remove(node)
        out = tree.nodes.new("CompositorNodeComposite")
    image = tree.nodes.new("CompositorNodeImage")
    dist = tree.nodes.new("CompositorNodeMovieDistortion")
    tree.links.new(image.outputs[0], dist.inputs[0])
    tree.links.new(dist.outputs[0], out.inputs[0])
    if hasattr(dist, "distortion_type"):
        dist.distortion_type = "UNDISTORT"
    else:
        dist.inputs["Type"].default_value = "Undistort"
    return tree, image, dist


def run(root: str) -> dict:
    if root not in sys.path:
        sys.path.insert(0, root)
    import bpy
    from unik3d_blender.camera import movie_clip
    from unik3d_blender.lens.distortion import fit_lens
    from unik3d_blender.camera.rays import camera_rays
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.samples = 16
    scene.cycles.use_denoising = False
    scene.cycles.pixel_filter_type = "BOX"
    scene.cycles.filter_width = 1.0
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = W, H, 100
    scene.view_settings.view_transform = "Standard"
    world = bpy.data.worlds.new("black")
    scene.world = world
    world.color = (0, 0, 0)
    # A new world has a node tree in 5.0 (use_nodes is deprecated there), none before it.
    if world.node_tree is not None and "Background" in world.node_tree.nodes:
        world.node_tree.nodes["Background"].inputs["Color"].default_value = (0, 0, 0, 1)
    mat = bpy.data.materials.new("glow")
    if bpy.app.version < (5, 0, 0):       # new materials need nodes switched on before 5.0
        mat.use_nodes = True
    nodes = mat.node_tree.nodes
    for n in list(nodes):
        nodes.remove(n)
    emit = nodes.new("ShaderNodeEmission")
    emit.inputs["Strength"].default_value = 3.0
    out = nodes.new("ShaderNodeOutputMaterial")
    mat.node_tree.links.new(emit.outputs[0], out.inputs[0])
    # Balls on a plane 2 m in front of the camera (a Blender camera looks down −Z).
    for gx in np.linspace(-1.9, 1.9, 12):
        for gy in np.linspace(-1.4, 1.4, 9):
            bpy.ops.mesh.primitive_uv_sphere_add(radius=0.035, segments=12, ring_count=8,
                                                 location=(float(gx), float(gy), -2.0))
            bpy.context.active_object.data.materials.append(mat)
    sensor = 36.0
    plate_data = bpy.data.cameras.new("plate")
    plate_data.type = "PANO"
    if hasattr(plate_data, "panorama_type"):
        plate_data.panorama_type = "FISHEYE_LENS_POLYNOMIAL"
    else:
        plate_data.cycles.panorama_type = "FISHEYE_LENS_POLYNOMIAL"
    plate_data.sensor_fit = "HORIZONTAL"
    plate_data.sensor_width = sensor
    mm_per_px = sensor / W
    # θ = −k1·r (r in mm from the centre; Blender's sign): an equidistant lens, F_PX px per radian.
    for name, value in (("fisheye_polynomial_k0", 0.0), ("fisheye_polynomial_k1", -1.0 / (F_PX * mm_per_px)),
                        ("fisheye_polynomial_k2", 0.0), ("fisheye_polynomial_k3", 0.0),
                        ("fisheye_polynomial_k4", 0.0)):
        target = plate_data if hasattr(plate_data, name) else plate_data.cycles
        setattr(target, name, value)
    plate_data.fisheye_fov = math.pi
    plate_data.shift_x = (W / 2 - CX) / W
    plate_data.shift_y = (CY - H / 2) / W
    cam = bpy.data.objects.new("cam", plate_data)
    scene.collection.objects.link(cam)
    scene.camera = cam
    tmp = tempfile.mkdtemp(prefix="unik3d_lens_")
    plate_path = os.path.join(tmp, "plate.png")
    plate = _render(bpy, scene, plate_path)
    rays = camera_rays(plate_data, W, H)
    best, fits = fit_lens(rays)
    clip, _, _ = movie_clip.make_movie_clip(plate_path, rays)
    tree, image_node, dist = _compositor(bpy, scene)
    image_node.image = bpy.data.images.load(plate_path)
    dist.clip = clip
    result = {"version": bpy.app.version_string, "best": best.model, "models": {}}
    plate_blobs = _blobs(plate)
    for fit in fits:
        movie_clip.apply_to_clip(clip, fit)
        # The same scene through the fitted pinhole, rendered.
        pin = bpy.data.cameras.new("pin")
        pin.type, pin.sensor_fit, pin.sensor_width = "PERSP", "HORIZONTAL", sensor
        pin.lens = fit.focal_px * sensor / W
        pin.shift_x = (W / 2 - fit.cx) / W
        pin.shift_y = (fit.cy - H / 2) / W
        cam.data = pin
        if hasattr(scene, "compositing_node_group"):
            scene.compositing_node_group = None
        else:
            scene.use_nodes = False
        pinhole = _render(bpy, scene, os.path.join(tmp, f"pin_{fit.model}.png"))
        if hasattr(scene, "compositing_node_group"):
            scene.compositing_node_group = tree
        else:
            scene.use_nodes = True
        undist = _render(bpy, scene, os.path.join(tmp, f"und_{fit.model}.png"))
        a, b = _blobs(undist), _blobs(pinhole)
        near = np.array([b[np.argmin(np.linalg.norm(b - p, axis=1))] - p for p in a])
        inner = (a[:, 0] > 4) & (a[:, 0] < W - 4) & (a[:, 1] > 4) & (a[:, 1] < H - 4)
        d = near[inner]
        shift = np.round(d.mean(0))
        result["models"][fit.model] = {
            "fit_rms_px": fit.rms_px, "count": int(inner.sum()), "plate_count": int(len(plate_blobs)),
            "rms_px": float(np.sqrt(np.mean(np.sum(d ** 2, 1)))),
            "shift_px": shift.tolist(),
            "rms_after_shift_px": float(np.sqrt(np.mean(np.sum((d - shift) ** 2, 1)))),
        }
        cam.data = plate_data
    return result


if __name__ == "__main__":
    print("RESULT " + json.dumps(run(sys.argv[1])))
