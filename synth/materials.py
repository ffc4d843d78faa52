"""Procedural materials and the world shader, built once per Blender session and reused.

Every material reads its two colours, texture scale and roughness from custom properties of the
object (Attribute node, type OBJECT), so a new scene only sets numbers on objects and Cycles never
recompiles a shader. Every shader, the world's included, also writes the primary ray direction
(−Incoming, world space) into the "ray" AOV: that is where sky pixels get their ground-truth ray.
"""
from __future__ import annotations

import bpy

from unik3d_blender import compat

RAY_AOV = "ray"
TEXTURES = ("checker", "brick", "noise", "wave", "voronoi", "magic", "stripes", "plain")
# Object custom properties read by the shaders.
PROP_A, PROP_B, PROP_SCALE, PROP_ROUGH = "syn_a", "syn_b", "syn_scale", "syn_rough"


def _attr(nodes, name: str):
    node = nodes.new("ShaderNodeAttribute")
    node.attribute_type = "OBJECT"
    node.attribute_name = name
    return node


def _ray_aov(tree) -> None:
    """AOV "ray" = −Incoming = the direction of the camera ray that hit this point."""
    geo = tree.nodes.new("ShaderNodeNewGeometry")
    neg = tree.nodes.new("ShaderNodeVectorMath")
    neg.operation = "SCALE"
    neg.inputs["Scale"].default_value = -1.0
    aov = tree.nodes.new("ShaderNodeOutputAOV")
    aov.aov_name = RAY_AOV
    tree.links.new(geo.outputs["Incoming"], neg.inputs[0])
    tree.links.new(neg.outputs["Vector"], aov.inputs["Color"])


# Texture kinds built from one node: (node type, input defaults, the output that mixes colours).
_SIMPLE_TEXTURES = {
    "checker": ("ShaderNodeTexChecker", {"Scale": 1.0, "Color1": (1, 1, 1, 1), "Color2": (0, 0, 0, 1)},
                "Color"),
    "brick": ("ShaderNodeTexBrick", {"Scale": 1.0, "Color1": (1, 1, 1, 1), "Color2": (0.7, 0.7, 0.7, 1),
                                     "Mortar": (0, 0, 0, 1)}, "Color"),
    "noise": ("ShaderNodeTexNoise", {"Scale": 1.5, "Detail": 4.0}, "Fac"),
    "wave": ("ShaderNodeTexWave", {"Scale": 0.5, "Distortion": 2.0}, "Fac"),
    "voronoi": ("ShaderNodeTexVoronoi", {"Scale": 1.0}, "Distance"),
    "magic": ("ShaderNodeTexMagic", {"Scale": 0.5}, "Fac"),
}


def _texture(tree, kind: str, vector):
    """A texture node whose factor output mixes the object's two colours."""
    nodes, links = tree.nodes, tree.links
    if kind in _SIMPLE_TEXTURES:
        node_type, defaults, output = _SIMPLE_TEXTURES[kind]
        tex = nodes.new(node_type)
        for name, value in defaults.items():
            tex.inputs[name].default_value = value
        links.new(vector, tex.inputs["Vector"])
        return tex.outputs[output]
    if kind == "stripes":
        # Sharp straight stripes along x: the straight lines a lens bends.
        sep = nodes.new("ShaderNodeSeparateXYZ")
        links.new(vector, sep.inputs["Vector"])
        frac = nodes.new("ShaderNodeMath")
        frac.operation = "PINGPONG"
        frac.inputs[1].default_value = 0.5
        links.new(sep.outputs["X"], frac.inputs[0])
        step = nodes.new("ShaderNodeMath")
        step.operation = "GREATER_THAN"
        step.inputs[1].default_value = 0.25
        links.new(frac.outputs["Value"], step.inputs[0])
        return step.outputs["Value"]
    return None


def _material(kind: str):
    mat = bpy.data.materials.new(f"syn_{kind}")
    compat.enable_nodes(mat)
    tree = mat.node_tree
    nodes, links = tree.nodes, tree.links
    for node in list(nodes):
        nodes.remove(node)
    out = nodes.new("ShaderNodeOutputMaterial")
    bsdf = nodes.new("ShaderNodeBsdfPrincipled")
    links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    col_a, col_b = _attr(nodes, PROP_A), _attr(nodes, PROP_B)
    rough = _attr(nodes, PROP_ROUGH)
    links.new(rough.outputs["Fac"], bsdf.inputs["Roughness"])
    coords = nodes.new("ShaderNodeTexCoord")
    scale = _attr(nodes, PROP_SCALE)
    scaled = nodes.new("ShaderNodeVectorMath")
    scaled.operation = "SCALE"
    links.new(coords.outputs["Object"], scaled.inputs[0])
    links.new(scale.outputs["Fac"], scaled.inputs["Scale"])
    fac = _texture(tree, kind, scaled.outputs["Vector"])
    if fac is None:
        links.new(col_a.outputs["Color"], bsdf.inputs["Base Color"])
    else:
        mix = nodes.new("ShaderNodeMix")
        mix.data_type = "RGBA"
        links.new(fac, mix.inputs["Factor"])
        links.new(col_a.outputs["Color"], mix.inputs["A"])
        links.new(col_b.outputs["Color"], mix.inputs["B"])
        links.new(mix.outputs["Result"], bsdf.inputs["Base Color"])
    _ray_aov(tree)
    return mat


def _world():
    world = bpy.data.worlds.new("syn_world")
    # No importance map: it is rebuilt at 1024² shader evaluations on every render, the sky is a
    # smooth gradient and rooms never see it (the sun lamp carries the direct light outdoors).
    world.cycles.sampling_method = "NONE"
    compat.enable_nodes(world)
    tree = world.node_tree
    nodes, links = tree.nodes, tree.links
    for node in list(nodes):
        nodes.remove(node)
    out = nodes.new("ShaderNodeOutputWorld")
    bg = nodes.new("ShaderNodeBackground")
    links.new(bg.outputs["Background"], out.inputs["Surface"])
    # Sky: horizon→zenith gradient on the view direction's z, colours set per scene.
    coords = nodes.new("ShaderNodeTexCoord")
    sep = nodes.new("ShaderNodeSeparateXYZ")
    links.new(coords.outputs["Generated"], sep.inputs["Vector"])
    up = nodes.new("ShaderNodeMath")
    up.operation = "POWER"
    up.use_clamp = True
    up.inputs[1].default_value = 0.6
    links.new(sep.outputs["Z"], up.inputs[0])
    mix = nodes.new("ShaderNodeMix")
    mix.data_type = "RGBA"
    mix.name = "sky"
    links.new(up.outputs["Value"], mix.inputs["Factor"])
    links.new(mix.outputs["Result"], bg.inputs["Color"])
    bg.name = "background"
    _ray_aov(tree)
    return world


def library() -> dict:
    """{"materials": {kind: Material}, "world": World}, created in the current file."""
    return {"materials": {kind: _material(kind) for kind in TEXTURES}, "world": _world()}


def set_sky(world, horizon, zenith, strength: float) -> None:
    mix = world.node_tree.nodes["sky"]
    mix.inputs["A"].default_value = (*horizon, 1.0)
    mix.inputs["B"].default_value = (*zenith, 1.0)
    world.node_tree.nodes["background"].inputs["Strength"].default_value = strength
