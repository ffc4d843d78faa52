"""The source image as a packed datablock, and the materials that show it on the mesh (UVs) and
on the point cloud (its `Color` attribute).

Both materials mix an Emission shader (the photo exactly as shot, what a render through the
fitted camera should reproduce) with a Principled BSDF (to relight the scan); the "Relight"
value picks between them, 0 = photo.
"""
from __future__ import annotations

import bpy
import numpy as np

from .. import compat
from ..errors import AddonError


def srgb_to_linear(rgb_u8: np.ndarray) -> np.ndarray:
    """uint8 sRGB → linear float32 (what FLOAT_COLOR attributes hold)."""
    lut = np.arange(256, dtype=np.float64) / 255.0
    lut = np.where(lut <= 0.04045, lut / 12.92, ((lut + 0.055) / 1.055) ** 2.4).astype(np.float32)
    return lut[rgb_u8]


def linear_to_srgb(linear: np.ndarray) -> np.ndarray:
    """Linear float → sRGB-encoded float in 0–1 (clipped first): the inverse of srgb_to_linear."""
    c = np.clip(linear, 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * np.power(c, 1 / 2.4) - 0.055)


def linear_to_srgb_u8(linear: np.ndarray) -> np.ndarray:
    """Linear float → uint8 sRGB, rounded."""
    return np.clip(np.rint(linear_to_srgb(linear) * 255.0), 0, 255).astype(np.uint8)


def image_pixels_u8(img: bpy.types.Image) -> np.ndarray:
    """An image datablock's pixels as H×W×3 uint8 sRGB, top row first."""
    w, h = img.size
    if w == 0 or h == 0:
        raise AddonError(f"image {img.name!r} has no pixels (missing file or unsupported format)")
    ch = img.channels
    buf = np.empty(w * h * ch, np.float32)
    img.pixels.foreach_get(buf)
    px = buf.reshape(h, w, ch)[::-1]
    rgb = px[..., :3] if ch >= 3 else np.repeat(px[..., :1], 3, axis=2)
    if img.is_float and img.colorspace_settings.name not in ("Non-Color", "sRGB"):
        # Float buffers are scene-linear: back to sRGB as a photo would be.
        return np.ascontiguousarray(linear_to_srgb_u8(rgb))
    return np.ascontiguousarray(np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8))


def new_image(name: str, rgb: np.ndarray, pack: bool = True) -> bpy.types.Image:
    """A byte image holding `rgb` (H,W,3 uint8, top row first), packed into the .blend."""
    h, w = rgb.shape[:2]
    img = bpy.data.images.new(name, width=w, height=h, alpha=False)
    rgba = np.empty((h, w, 4), np.float32)
    rgba[..., :3] = rgb[::-1] * np.float32(1.0 / 255.0)   # Blender stores the bottom row first
    rgba[..., 3] = 1.0
    img.pixels.foreach_set(rgba.ravel())
    img.update()
    if pack:
        img.pack()
    return img


def file_image(name: str, path: str, size: tuple[int, int]) -> bpy.types.Image | None:
    """The photo file itself, packed with its original bytes (no re-encoding, and a JPEG stays a
    JPEG in the .blend), when Blender reads it at `size` (width, height); else None."""
    try:
        img = bpy.data.images.load(path, check_existing=False)
    except RuntimeError:   # gone or unreadable since the worker decoded it
        return None
    img.name = name
    if tuple(img.size) != tuple(size):
        bpy.data.images.remove(img)
        return None
    img.pack()
    return img


def _photo_shader(mat: bpy.types.Material, color_socket_factory) -> None:
    compat.enable_nodes(mat)
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    nodes.clear()
    out = nodes.new("ShaderNodeOutputMaterial")
    out.location = (600, 0)
    color = color_socket_factory(nodes, links)
    emission = nodes.new("ShaderNodeEmission")
    emission.location = (100, 150)
    bsdf = nodes.new("ShaderNodeBsdfPrincipled")
    bsdf.location = (100, -150)
    bsdf.inputs["Roughness"].default_value = 0.8
    relight = nodes.new("ShaderNodeValue")
    relight.name = relight.label = "Relight"
    relight.outputs[0].default_value = 0.0
    relight.location = (100, 350)
    mix = nodes.new("ShaderNodeMixShader")
    mix.location = (380, 0)
    links.new(color, emission.inputs["Color"])
    links.new(color, bsdf.inputs["Base Color"])
    links.new(relight.outputs[0], mix.inputs["Fac"])
    links.new(emission.outputs["Emission"], mix.inputs[1])
    links.new(bsdf.outputs["BSDF"], mix.inputs[2])
    links.new(mix.outputs["Shader"], out.inputs["Surface"])


def image_material(name: str, image: bpy.types.Image | None) -> bpy.types.Material:
    """Material for the mesh: the source image through the UV map."""
    mat = bpy.data.materials.new(name)

    def color(nodes, links):
        if image is None:
            rgb = nodes.new("ShaderNodeRGB")
            rgb.outputs[0].default_value = (0.6, 0.6, 0.6, 1.0)
            return rgb.outputs[0]
        uv = nodes.new("ShaderNodeUVMap")
        uv.uv_map = "UVMap"
        uv.location = (-500, 0)
        tex = nodes.new("ShaderNodeTexImage")
        tex.image = image
        tex.interpolation = "Linear"
        tex.extension = "EXTEND"
        tex.location = (-300, 0)
        links.new(uv.outputs["UV"], tex.inputs["Vector"])
        return tex.outputs["Color"]

    _photo_shader(mat, color)
    return mat


def attribute_material(name: str, attribute: str = "Color",
                       mean_rgb: tuple[float, float, float] = (0.6, 0.6, 0.6)) -> bpy.types.Material:
    """Material for the point cloud: its per-point colour attribute (Cycles and EEVEE); the
    solid viewport shows `mean_rgb`, the image's average colour."""
    mat = bpy.data.materials.new(name)

    def color(nodes, links):
        attr = nodes.new("ShaderNodeAttribute")
        attr.attribute_type = "GEOMETRY"
        attr.attribute_name = attribute
        attr.location = (-300, 0)
        return attr.outputs["Color"]

    _photo_shader(mat, color)
    mat.diffuse_color = (*mean_rgb, 1.0)
    return mat
