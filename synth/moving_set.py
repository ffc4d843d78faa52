"""An analytic set seen by a moving pinhole camera, with exact ground truth (numpy), and a Cycles
render of it (`render_clip`, bpy) so that a network can be run on the same shot.

The set is the inside of a room with two solid boxes standing on its floor. Everything is
ray-cast in closed form, so a frame's "prediction" (per-pixel points along the pixel rays, as the
worker writes them) is exact, and so are the projections of points on the set (tracks).

Conventions: world space is Blender's (Z up); the camera looks down its local −Z with +Y up
(a Blender camera); predictions are in the OpenCV camera frame (x right, y down, z forward) at
pixel centres (col + 0.5, row + 0.5), as `model.video.predict_frames` writes them.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

ROOM = (np.array([-4.0, -1.0, -1.5]), np.array([4.0, 9.0, 2.5]))
BOXES = ((np.array([-1.6, 3.0, -1.5]), np.array([-0.4, 4.0, 0.1])),
         (np.array([0.7, 4.6, -1.5]), np.array([1.9, 5.6, 0.7])))
CV_TO_LOCAL = np.array([1.0, -1.0, -1.0])
# Camera local axes in world space when looking along world +Y: x → +X, y (up) → +Z, z → −Y.
LOOK_Y = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _slabs(origin: np.ndarray, dirs: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        t1 = (lo - origin) * inv
        t2 = (hi - origin) * inv
    near = np.nanmax(np.minimum(t1, t2), axis=-1)
    far = np.nanmin(np.maximum(t1, t2), axis=-1)
    return near, far


def ray_distance(origin: np.ndarray, dirs: np.ndarray, boxes=BOXES) -> np.ndarray:
    """Distance along unit world directions `dirs` (..., 3) from `origin` to the first surface."""
    origin = np.asarray(origin, np.float64)
    dirs = np.asarray(dirs, np.float64)
    _, best = _slabs(origin, dirs, *ROOM)  # inside the room: where the ray leaves it
    for lo, hi in boxes:
        near, far = _slabs(origin, dirs, lo, hi)
        hit = (near <= far) & (near > 1e-9)
        best = np.where(hit & (near < best), near, best)
    return best


def colour(world: np.ndarray) -> np.ndarray:
    """sRGB uint8 of the set's surface at world points: a 0.5 m checker of two colours."""
    parity = (np.floor(np.asarray(world) * 2.0).astype(np.int64).sum(-1) % 2).astype(bool)
    return np.where(parity[..., None], np.uint8([200, 80, 40]), np.uint8([40, 120, 200]))


@dataclass
class Truth:
    """A moving camera in the set: `n` frames of `width`×`height`, focal `f_px` pixels."""
    n: int = 12
    width: int = 64
    height: int = 48
    f_px: float = 56.0
    yaw_deg: float = 2.0           # per frame, so the view turns as it travels
    step: tuple = (0.12, 0.05, 0.02)
    start: tuple = (-0.7, 0.0, 0.0)
    # A box that moves through the set (lo, hi, displacement per frame), or None: static set.
    mover: tuple | None = None

    def boxes(self, frame: int) -> tuple:
        if self.mover is None:
            return BOXES
        lo, hi, step = (np.asarray(a, np.float64) for a in self.mover)
        return BOXES + ((lo + (frame - 1) * step, hi + (frame - 1) * step),)

    def camera_matrix(self, frame: int) -> np.ndarray:
        """Camera-to-world 4×4 (Blender camera axes) at 1-based `frame`."""
        i = frame - 1
        m = np.eye(4)
        m[:3, :3] = _rot_z(np.radians(self.yaw_deg * i - 6.0)) @ LOOK_Y
        m[:3, 3] = np.array(self.start) + i * np.array(self.step)
        return m

    def rays_cv(self) -> np.ndarray:
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        d = np.stack([(u - self.width / 2) / self.f_px, (v - self.height / 2) / self.f_px,
                      np.ones_like(u)], -1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def prediction(self, frame: int) -> dict:
        """What an exact network would predict for `frame`: points (H, W, 3) and rays."""
        rays = self.rays_cv()
        m = self.camera_matrix(frame)
        world = (rays * CV_TO_LOCAL) @ m[:3, :3].T
        dist = ray_distance(m[:3, 3], world, self.boxes(frame))
        hit = m[:3, 3] + world * dist[..., None]
        return {"points": (rays * dist[..., None]).astype(np.float32),
                "rays": rays.astype(np.float32), "image": colour(hit),
                "confidence": np.zeros(dist.shape, np.float32)}

    def world_points(self, frame: int) -> np.ndarray:
        """The set's surface points seen at every pixel of `frame`, in world space (H·W, 3)."""
        m = self.camera_matrix(frame)
        p = self.prediction(frame)["points"].reshape(-1, 3).astype(np.float64) * CV_TO_LOCAL
        return p @ m[:3, :3].T + m[:3, 3]

    def project(self, frame: int, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(pixel xy (N, 2) with y down from the top edge, visible (N,)) of world points."""
        m = self.camera_matrix(frame)
        local = (np.asarray(points) - m[:3, 3]) @ m[:3, :3]
        z = -local[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = self.width / 2 + self.f_px * local[:, 0] / z
            y = self.height / 2 - self.f_px * local[:, 1] / z
        inside = (z > 0.05) & (x > 1) & (x < self.width - 1) & (y > 1) & (y < self.height - 1)
        dirs = np.asarray(points) - m[:3, 3]
        dist = np.linalg.norm(dirs, axis=1)
        seen = ray_distance(m[:3, 3], dirs / dist[:, None], self.boxes(frame))
        return np.stack([x, y], 1), inside & (np.abs(seen - dist) < 1e-6 * np.maximum(dist, 1))

    def track_points(self, count: int = 40, seed: int = 0) -> np.ndarray:
        """Points on the set, picked at random pixels of the first and middle frames."""
        rng = np.random.default_rng(seed)
        out = []
        for frame in (1, (self.n + 1) // 2):
            world = self.world_points(frame)
            out.append(world[rng.choice(len(world), count // 2, replace=False)])
        return np.concatenate(out)


def truth_runner(truth: Truth, scale=1.0, emit_confidence: bool = False):
    """A `runner(request, on_event)` writing the exact prediction of every requested frame (times
    `scale`, or `scale(frame)`: a network wrong by a constant or a per-frame factor)."""

    def runner(request: dict, on_event) -> dict:
        os.makedirs(request["out_dir"], exist_ok=True)
        for i, v in enumerate(request["frames"]):
            pred = truth.prediction(int(v))
            k = scale(int(v)) if callable(scale) else scale
            arrays = {"points": pred["points"] * np.float32(k), "rays": pred["rays"],
                      "image": pred["image"], "frame": np.int64(v)}
            if emit_confidence:
                arrays["confidence"] = pred["confidence"]
            path = os.path.join(request["out_dir"], f"frame_{int(v):06d}.npz")
            np.savez(path + ".tmp.npz", **arrays)
            os.replace(path + ".tmp.npz", path)
            on_event({"event": "frame", "frame": int(v), "done": i + 1,
                      "total": len(request["frames"])})
        return {"ok": True}

    return runner


def surface_distance(points: np.ndarray, boxes=BOXES) -> np.ndarray:
    """Distance from points inside the room to the nearest surface of the set (walls, boxes)."""
    p = np.asarray(points, np.float64)
    lo, hi = ROOM
    best = np.min(np.concatenate([p - lo, hi - p], axis=1), axis=1)
    best = np.abs(best)
    for blo, bhi in boxes:
        outside = np.linalg.norm(np.maximum(np.maximum(blo - p, p - bhi), 0.0), axis=1)
        inside = np.min(np.concatenate([p - blo, bhi - p], axis=1), axis=1)
        best = np.minimum(best, np.where(outside > 0, outside, np.abs(inside)))
    return best


def _box_mesh(name: str, lo: np.ndarray, hi: np.ndarray):
    import bpy
    corners = [(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([tuple(float(v) for v in c) for c in corners], [], faces)
    return mesh


def _checker_material():
    """Emission of a world-space 0.5 m checker in the two colours of `colour` (Blender's
    checker picks its first colour where the cell indices sum to an odd number, as `colour`)."""
    import bpy
    mat = bpy.data.materials.new("Set")
    mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    nodes.clear()
    geo = nodes.new("ShaderNodeNewGeometry")
    checker = nodes.new("ShaderNodeTexChecker")
    checker.inputs["Scale"].default_value = 2.0
    for socket, rgb in (("Color1", (200, 80, 40)), ("Color2", (40, 120, 200))):
        lin = [((c / 255) / 12.92) if c / 255 <= 0.04045 else ((c / 255 + 0.055) / 1.055) ** 2.4
               for c in rgb]
        checker.inputs[socket].default_value = (*lin, 1.0)
    emit = nodes.new("ShaderNodeEmission")
    out = nodes.new("ShaderNodeOutputMaterial")
    links.new(geo.outputs["Position"], checker.inputs["Vector"])
    links.new(checker.outputs["Color"], emit.inputs["Color"])
    links.new(emit.outputs["Emission"], out.inputs["Surface"])
    return mat


def render_clip(truth: Truth, path: str, samples: int = 8) -> str:
    """Render the set along the truth's camera path with Cycles into a lossless movie at `path`
    (FFV1 .mkv through PyAV), frame v = the truth's frame v. Uses (and empties) the current
    file's scene; returns the path."""
    import tempfile

    import av
    import bpy
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    mat = _checker_material()
    for i, (lo, hi) in enumerate((ROOM, *truth.boxes(1))):
        obj = bpy.data.objects.new(f"Set {i}", _box_mesh(f"Set {i}", lo, hi))
        obj.data.materials.append(mat)
        scene.collection.objects.link(obj)
    if truth.mover is not None:
        raise ValueError("render_clip renders the static set only")
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(cam)
    cam.data.sensor_fit = "HORIZONTAL"
    cam.data.sensor_width = 36.0
    cam.data.lens = truth.f_px * 36.0 / truth.width
    cam.data.clip_start = 0.01
    scene.camera = cam
    scene.render.engine = "CYCLES"
    scene.cycles.samples = int(samples)
    scene.cycles.use_denoising = False
    scene.render.resolution_x, scene.render.resolution_y = truth.width, truth.height
    scene.render.resolution_percentage = 100
    scene.view_settings.view_transform = "Standard"
    scene.render.image_settings.file_format = "PNG"
    container = av.open(str(path), "w")
    stream = container.add_stream("ffv1", rate=24)
    stream.width, stream.height, stream.pix_fmt = truth.width, truth.height, "bgr0"
    with tempfile.TemporaryDirectory() as tmp:
        for v in range(1, truth.n + 1):
            from mathutils import Matrix
            cam.matrix_world = Matrix(truth.camera_matrix(v).tolist())
            scene.render.filepath = os.path.join(tmp, f"f{v:04d}.png")
            bpy.ops.render.render(write_still=True)
            img = bpy.data.images.load(scene.render.filepath)
            px = np.array(img.pixels[:], np.float32).reshape(truth.height, truth.width, 4)
            bpy.data.images.remove(img)
            rgb = np.clip(np.rint(px[::-1, :, :3] * 255), 0, 255).astype(np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(rgb, format="rgb24")):
                container.mux(packet)
    for packet in stream.encode():
        container.mux(packet)
    container.close()
    return str(path)
