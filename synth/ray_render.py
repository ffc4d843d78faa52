"""Cycles as the referee: the rays a Blender camera really renders (tests and benchmarks only).

A world whose colour is the view direction turns a render into a ray map, so `camera_rays`,
`fit_camera` and the OSL rig can be checked against what Cycles does, not against our own maths.
"""
from __future__ import annotations

from typing import Any

import numpy as np


def render_rays(camera_data: Any, width: int, height: int, *, samples: int = 1,
                keep_scene: bool = False) -> np.ndarray:
    """(H, W, 3) OpenCV rays as Cycles actually renders them (CPU, tiny box filter, EXR).

    A temporary scene holds only a copy-free link to `camera_data` at the origin and a world
    whose emission encodes the view direction (0.5 + 0.5·d), so each pixel's colour is its ray.
    Used to verify `camera_rays`/`fit_camera` and to read back a CUSTOM (OSL) camera. Pixels
    Cycles renders no ray for (black) come back NaN.
    """
    import os
    import tempfile

    import bpy

    from unik3d_blender import compat

    scene = bpy.data.scenes.new("unik3d_ray_render")
    cam_obj = bpy.data.objects.new("unik3d_ray_render_cam", camera_data)
    world = bpy.data.worlds.new("unik3d_ray_render_world")
    tmpdir = tempfile.mkdtemp(prefix="unik3d_rays_")
    path = os.path.join(tmpdir, "rays.exr")
    image = None
    try:
        scene.collection.objects.link(cam_obj)
        scene.camera = cam_obj
        scene.world = world
        compat.enable_nodes(world)
        nodes, links = world.node_tree.nodes, world.node_tree.links
        nodes.clear()
        geo = nodes.new("ShaderNodeNewGeometry")
        # Incoming points back towards the camera: direction = −incoming, encoded 0.5 + 0.5·d.
        enc = nodes.new("ShaderNodeVectorMath")
        enc.operation = "MULTIPLY_ADD"
        enc.inputs[1].default_value = (-0.5, -0.5, -0.5)
        enc.inputs[2].default_value = (0.5, 0.5, 0.5)
        bg = nodes.new("ShaderNodeBackground")
        out = nodes.new("ShaderNodeOutputWorld")
        links.new(geo.outputs["Incoming"], enc.inputs[0])
        links.new(enc.outputs[0], bg.inputs["Color"])
        links.new(bg.outputs["Background"], out.inputs["Surface"])

        r = scene.render
        r.engine = "CYCLES"
        r.resolution_x, r.resolution_y = int(width), int(height)
        r.resolution_percentage = 100
        r.pixel_aspect_x = r.pixel_aspect_y = 1.0
        r.film_transparent = False
        r.image_settings.file_format = "OPEN_EXR"
        r.image_settings.color_depth = "32"
        r.image_settings.color_mode = "RGBA"
        r.filepath = path
        scene.view_settings.view_transform = "Standard"
        scene.view_settings.look = "None"
        scene.view_settings.exposure = 0.0
        scene.view_settings.gamma = 1.0
        c = scene.cycles
        c.device = "CPU"
        c.samples = int(samples)
        c.use_adaptive_sampling = False
        c.use_denoising = False
        c.pixel_filter_type = "BOX"
        c.filter_width = 0.01
        c.seed = 0
        c.max_bounces = 0
        if hasattr(c, "use_light_tree"):
            c.use_light_tree = False
        bpy.ops.render.render(write_still=True, scene=scene.name)
        image = bpy.data.images.load(path, check_existing=False)
        image.colorspace_settings.name = "Non-Color"
        px = np.empty(width * height * 4, dtype=np.float32)
        image.pixels.foreach_get(px)
        px = px.reshape(height, width, 4)[::-1].astype(np.float64)  # Blender rows: bottom first
        d = px[..., :3] * 2.0 - 1.0
        # Cameras map directions to Blender camera-local (x, y, z) = OpenCV (x, −y, −z).
        rays = np.stack([d[..., 0], -d[..., 1], -d[..., 2]], axis=-1)
        norm = np.linalg.norm(rays, axis=-1, keepdims=True)
        rays = rays / np.maximum(norm, 1e-12)
        # A pixel without a ray stays black, which decodes to a vector of length √3, not 1.
        rays[np.abs(norm[..., 0] - 1.0) > 0.05] = np.nan
        return rays
    finally:
        if image is not None:
            bpy.data.images.remove(image)
        if not keep_scene:
            bpy.data.objects.remove(cam_obj)
            bpy.data.scenes.remove(scene)
            bpy.data.worlds.remove(world)
        try:
            os.remove(path)
            os.rmdir(tmpdir)
        except OSError:
            pass
