"""Procedural scenes: closed rooms with furniture-like primitives and clutter, and outdoor layouts
with ground, buildings, props and sky.

Geometry is made in numpy and written with foreach_set (no bpy.ops), each object's vertices in
world coordinates with an identity transform, so the shaders' Object texture coordinates are
metric and a wall's pixels are exactly its plane. Every object gets a unique `pass_index` ≥ 1
(0 = sky in the object-index pass).
"""
from __future__ import annotations

import colorsys
import math

import bpy
import numpy as np

from . import materials as mats

_BOX_FACES = np.array([[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4],
                       [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]], np.int32)


def box(lo, hi, yaw: float = 0.0) -> tuple[np.ndarray, list]:
    """Axis-aligned box lo..hi, turned by `yaw` about its vertical centre line → (verts, faces)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array([[lo[0], lo[1], lo[2]], [hi[0], lo[1], lo[2]], [hi[0], hi[1], lo[2]],
                        [lo[0], hi[1], lo[2]], [lo[0], lo[1], hi[2]], [hi[0], lo[1], hi[2]],
                        [hi[0], hi[1], hi[2]], [lo[0], hi[1], hi[2]]])
    if yaw:
        centre = 0.5 * (lo + hi)
        c, s = math.cos(yaw), math.sin(yaw)
        rel = corners[:, :2] - centre[:2]
        corners[:, :2] = centre[:2] + rel @ np.array([[c, s], [-s, c]])
    return corners, list(_BOX_FACES)


def cylinder(base, radius: float, height: float, sides: int = 16) -> tuple[np.ndarray, list]:
    ang = np.linspace(0.0, 2 * math.pi, sides, endpoint=False)
    ring = np.stack([np.cos(ang) * radius, np.sin(ang) * radius, np.zeros(sides)], 1)
    verts = np.concatenate([ring, ring + [0, 0, height]]) + np.asarray(base, float)
    i = np.arange(sides)
    j = (i + 1) % sides
    faces = list(np.stack([i, j, j + sides, i + sides], 1))
    faces += [i[::-1].copy(), i + sides]
    return verts, faces, [True] * sides + [False, False]


def sphere(centre, radius: float, steps: int = 4) -> tuple[np.ndarray, list]:
    """Quad sphere: a subdivided cube pushed onto the sphere."""
    t = np.linspace(-1.0, 1.0, steps + 1)
    u, v = np.meshgrid(t, t, indexing="ij")
    verts, faces = [], []
    grid = np.arange((steps + 1) ** 2).reshape(steps + 1, steps + 1)
    quads = np.stack([grid[:-1, :-1], grid[1:, :-1], grid[1:, 1:], grid[:-1, 1:]], -1).reshape(-1, 4)
    for axis in range(3):
        for sign in (-1.0, 1.0):
            p = np.zeros((steps + 1, steps + 1, 3))
            p[..., axis] = sign
            p[..., (axis + 1) % 3] = u
            p[..., (axis + 2) % 3] = v
            q = quads if sign > 0 else quads[:, ::-1]
            faces += list(q + sum(len(x) for x in verts))
            verts.append(p.reshape(-1, 3))
    pts = np.concatenate(verts)
    pts = pts / np.linalg.norm(pts, axis=1, keepdims=True) * radius + np.asarray(centre, float)
    return pts, faces, [True] * len(faces)


def _merge(parts) -> tuple[np.ndarray, list, list]:
    """Concatenate (verts, faces[, smooth flags]) parts; flags default to flat shading."""
    verts, faces, smooth, base = [], [], [], 0
    for part in parts:
        v, f = part[0], part[1]
        verts.append(v)
        faces += [np.asarray(face) + base for face in f]
        smooth += list(part[2]) if len(part) > 2 else [False] * len(f)
        base += len(v)
    return np.concatenate(verts), faces, smooth


def _mesh(name: str, verts: np.ndarray, faces: list, smooth: list):
    me = bpy.data.meshes.new(name)
    sizes = np.array([len(f) for f in faces], np.int32)
    me.vertices.add(len(verts))
    me.vertices.foreach_set("co", verts.astype(np.float32).ravel())
    me.loops.add(int(sizes.sum()))
    me.loops.foreach_set("vertex_index", np.concatenate(faces).astype(np.int32))
    me.polygons.add(len(faces))
    me.polygons.foreach_set("loop_start", np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int32))
    # Smooth shading on curved faces only changes the shading normals: the GT positions are the
    # faceted surface either way.
    me.polygons.foreach_set("use_smooth", np.asarray(smooth, bool))
    me.update(calc_edges=True)
    return me


def random_colour(rng: np.random.Generator, sat=(0.1, 0.7), val=(0.15, 0.9)) -> tuple:
    return colorsys.hsv_to_rgb(rng.random(), rng.uniform(*sat), rng.uniform(*val))


class Builder:
    """Adds objects to one collection; `clear()` removes everything it made."""

    def __init__(self, collection, library: dict, rng: np.random.Generator):
        self.collection = collection
        self.materials = library["materials"]
        self.rng = rng
        self.objects: list[dict] = []

    def add(self, name: str, parts, kinds=mats.TEXTURES, scale=(0.5, 3.0)) -> None:
        rng = self.rng
        obj = bpy.data.objects.new(name, _mesh(name, *_merge(parts)))
        kind = kinds[int(rng.integers(len(kinds)))]
        obj.data.materials.append(self.materials[kind])
        obj[mats.PROP_A] = random_colour(rng)
        obj[mats.PROP_B] = random_colour(rng)
        obj[mats.PROP_SCALE] = float(rng.uniform(*scale))
        obj[mats.PROP_ROUGH] = float(rng.uniform(0.3, 1.0))
        obj.pass_index = len(self.objects) + 1
        self.collection.objects.link(obj)
        self.objects.append({"index": obj.pass_index, "name": name, "material": kind})

    def light(self, kind: str, location, energy: float, **settings) -> None:
        rotation = settings.pop("rotation", None)
        data = bpy.data.lights.new(f"syn_{kind.lower()}", kind)
        data.energy = energy
        for key, value in settings.items():
            setattr(data, key, value)
        obj = bpy.data.objects.new(data.name, data)
        obj.location = location
        # A lamp seen directly would be a pixel with neither a surface nor a sky ray.
        obj.visible_camera = False
        self.collection.objects.link(obj)
        if rotation is not None:
            obj.rotation_euler = rotation


def clear(collection) -> None:
    """Remove every object of `collection` and its mesh/light data."""
    for obj in list(collection.objects):
        data = obj.data
        bpy.data.objects.remove(obj, do_unlink=True)
        if isinstance(data, bpy.types.Mesh):
            bpy.data.meshes.remove(data)
        elif isinstance(data, bpy.types.Light):
            bpy.data.lights.remove(data)


def _free(rng, lo, hi, keep_out, radius: float, tries: int = 20):
    """A random xy in [lo, hi] at least `radius` from every (x, y, r) in keep_out, or None."""
    for _ in range(tries):
        p = rng.uniform(lo, hi)
        if all(math.hypot(p[0] - x, p[1] - y) > radius + r for x, y, r in keep_out):
            return p
    return None


def room(b: Builder, camera_height=(1.0, 1.9)) -> dict:
    """A closed room with floor at z=0; returns the camera position and scene facts."""
    rng = b.rng
    w, d, h = rng.uniform(3.0, 8.0), rng.uniform(3.0, 8.0), rng.uniform(2.4, 3.4)
    t = 0.1
    x0, x1, y0, y1 = -w / 2, w / 2, -d / 2, d / 2
    flat = ("checker", "brick", "noise", "plain", "stripes", "wave")
    b.add("floor", [box((x0 - t, y0 - t, -t), (x1 + t, y1 + t, 0))], kinds=flat, scale=(0.8, 3.0))
    b.add("ceiling", [box((x0 - t, y0 - t, h), (x1 + t, y1 + t, h + t))], kinds=flat, scale=(0.3, 2.0))
    # The x walls run past the corners so that the room is closed (no light leaks at the seams).
    b.add("wall_x0", [box((x0 - t, y0 - t, 0), (x0, y1 + t, h))], kinds=flat)
    b.add("wall_x1", [box((x1, y0 - t, 0), (x1 + t, y1 + t, h))], kinds=flat)
    b.add("wall_y0", [box((x0, y0 - t, 0), (x1, y0, h))], kinds=flat)
    b.add("wall_y1", [box((x0, y1, 0), (x1, y1 + t, h))], kinds=flat)
    margin = 0.5
    cam_xy = rng.uniform((x0 + margin, y0 + margin), (x1 - margin, y1 - margin))
    cam = np.array([cam_xy[0], cam_xy[1], rng.uniform(*camera_height)])
    keep_out = [(cam[0], cam[1], 0.5)]
    lo, hi = np.array([x0 + 0.3, y0 + 0.3]), np.array([x1 - 0.3, y1 - 0.3])
    tops = []
    for i in range(int(rng.integers(3, 9))):
        kind = rng.choice(["table", "cabinet", "column", "ball", "stool"])
        size = rng.uniform(0.3, 0.8)
        p = _free(rng, lo, hi, keep_out, size)
        if p is None:
            continue
        keep_out.append((p[0], p[1], size))
        yaw = rng.uniform(0, math.pi)
        if kind == "table":
            top_z = rng.uniform(0.6, 0.9)
            parts = [box((p[0] - size, p[1] - size * 0.7, top_z - 0.05), (p[0] + size, p[1] + size * 0.7, top_z), yaw)]
            for sx in (-1, 1):
                for sy in (-1, 1):
                    c, s = math.cos(yaw), math.sin(yaw)
                    lx, ly = sx * (size - 0.08), sy * (size * 0.7 - 0.08)
                    q = p + np.array([lx * c - ly * s, lx * s + ly * c])
                    parts.append(box((q[0] - 0.03, q[1] - 0.03, 0), (q[0] + 0.03, q[1] + 0.03, top_z - 0.05)))
            b.add(f"table_{i}", parts)
            tops.append((p, size * 0.6, top_z))
        elif kind == "cabinet":
            top_z = rng.uniform(0.5, 2.0)
            b.add(f"cabinet_{i}", [box((p[0] - size, p[1] - size * 0.5, 0),
                                       (p[0] + size, p[1] + size * 0.5, top_z), yaw)])
            tops.append((p, size * 0.4, top_z))
        elif kind == "column":
            b.add(f"column_{i}", [cylinder((p[0], p[1], 0), size * 0.4, h)])
        elif kind == "ball":
            b.add(f"ball_{i}", [sphere((p[0], p[1], size * 0.6), size * 0.6)])
        else:
            top_z = rng.uniform(0.4, 0.7)
            b.add(f"stool_{i}", [cylinder((p[0], p[1], 0), size * 0.35, top_z)])
            tops.append((p, size * 0.2, top_z))
    for i in range(int(rng.integers(4, 14))):
        s = rng.uniform(0.05, 0.25)
        if tops and rng.random() < 0.6:
            p, r, z = tops[int(rng.integers(len(tops)))]
            p = p + rng.uniform(-r, r, 2)
        else:
            p, z = _free(rng, lo, hi, keep_out, s), 0.0
            if p is None:
                continue
        if rng.random() < 0.5:
            b.add(f"clutter_{i}", [box((p[0] - s, p[1] - s * 0.7, z), (p[0] + s, p[1] + s * 0.7, z + s * 1.5),
                                       rng.uniform(0, 3))])
        else:
            b.add(f"clutter_{i}", [sphere((p[0], p[1], z + s), s, steps=3)])
    for _ in range(int(rng.integers(1, 3))):
        q = rng.uniform((x0 + 0.5, y0 + 0.5), (x1 - 0.5, y1 - 0.5))
        b.light("POINT", (q[0], q[1], h - 0.3), float(rng.uniform(60, 150) * w * d / 10),
                shadow_soft_size=float(rng.uniform(0.1, 0.6)), color=random_colour(rng, (0.0, 0.2), (0.9, 1.0)))
    # Look roughly towards the middle of the room rather than into the nearest wall.
    look = rng.uniform((x0 / 2, y0 / 2), (x1 / 2, y1 / 2)) - cam[:2]
    return {"camera": cam, "look": look, "layout": "room", "room": [w, d, h]}


def outdoor(b: Builder, camera_height=(1.4, 6.0)) -> dict:
    """Ground at z=0 with buildings, trees and props around the origin; open sky."""
    rng = b.rng
    b.add("ground", [box((-300, -300, -1), (300, 300, 0))],
          kinds=("checker", "brick", "noise", "voronoi", "stripes"), scale=(0.2, 1.5))
    cam = np.array([0.0, 0.0, rng.uniform(*camera_height)])
    keep_out = [(0.0, 0.0, 4.0)]
    for i in range(int(rng.integers(6, 18))):
        fw, fd = rng.uniform(4, 16, 2)
        r, a = rng.uniform(10, 70), rng.uniform(0, 2 * math.pi)
        p = np.array([r * math.cos(a), r * math.sin(a)])
        if any(math.hypot(p[0] - x, p[1] - y) < rr + max(fw, fd) / 2 for x, y, rr in keep_out):
            continue
        keep_out.append((p[0], p[1], max(fw, fd) / 2))
        height = rng.uniform(4, 35)
        b.add(f"building_{i}", [box((p[0] - fw / 2, p[1] - fd / 2, 0), (p[0] + fw / 2, p[1] + fd / 2, height),
                                    rng.uniform(0, math.pi))],
              kinds=("brick", "checker", "stripes", "wave", "plain", "noise"), scale=(0.2, 1.0))
    for i in range(int(rng.integers(3, 12))):
        r, a = rng.uniform(4, 35), rng.uniform(0, 2 * math.pi)
        p = np.array([r * math.cos(a), r * math.sin(a)])
        kind = rng.choice(["tree", "pole", "block", "ball"])
        if kind == "tree":
            th = rng.uniform(1.5, 4.0)
            b.add(f"tree_{i}", [cylinder((p[0], p[1], 0), 0.15, th, 8),
                                sphere((p[0], p[1], th + 0.8), rng.uniform(0.8, 2.0))],
                  kinds=("noise", "voronoi", "magic"))
        elif kind == "pole":
            b.add(f"pole_{i}", [cylinder((p[0], p[1], 0), 0.08, rng.uniform(3, 7), 8)])
        elif kind == "block":
            s = rng.uniform(0.5, 2.0, 3)
            b.add(f"block_{i}", [box((p[0] - s[0], p[1] - s[1], 0), (p[0] + s[0], p[1] + s[1], s[2]),
                                     rng.uniform(0, 3))])
        else:
            s = rng.uniform(0.3, 1.5)
            b.add(f"ball_{i}", [sphere((p[0], p[1], s), s)])
    elev, azim = rng.uniform(0.3, 1.3), rng.uniform(0, 2 * math.pi)
    b.light("SUN", (0, 0, 10), float(rng.uniform(2.5, 5.0)), angle=float(rng.uniform(0.01, 0.1)),
            rotation=(math.pi / 2 - elev, 0.0, azim))
    return {"camera": cam, "layout": "outdoor"}
