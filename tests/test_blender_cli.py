"""`python -m unik3d_blender` end to end with the real worker (model/) and fixture weights: bad
input → one stderr line, non-zero exit, no output; a good run → .blend/PLY/glTF/preview whose
objects agree with `python -m model` on the same image; odd but valid images all build."""
from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def run_cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env.pop("UNIK3D_DEBUG", None)
    return subprocess.run([PY, "-m", "unik3d_blender", *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def error_lines(proc: subprocess.CompletedProcess) -> list[str]:
    return [line for line in proc.stderr.splitlines() if line.strip()]


def png_bytes(width: int, height: int, rows: bytes | None = None) -> bytes:
    """A minimal RGB PNG; `rows` may be left out to claim a size without the pixels."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    idat = zlib.compress(rows) if rows is not None else zlib.compress(b"\0" * 64)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


@pytest.fixture(scope="module")
def weights(fixture_checkpoint):
    pytest.importorskip("torch")
    return fixture_checkpoint("vits")


@pytest.fixture
def small_photo(tmp_path) -> Path:
    from PIL import Image
    u, v = np.meshgrid(np.arange(64), np.arange(48))
    rgb = np.stack([u * 4, v * 5, (u + v) % 256], -1).astype(np.uint8)
    path = tmp_path / "photo.png"
    Image.fromarray(rgb).save(path)
    return path


def _assert_refused(proc, out_dir: Path, before: set, what: str) -> None:
    lines = error_lines(proc)
    assert proc.returncode == 2, (what, proc.returncode)   # bad input: 2, like every CLI here
    assert len(lines) == 1, f"{what}: {proc.stderr!r}"
    assert lines[0].startswith("error: ") and "Traceback" not in proc.stderr
    assert set(os.listdir(out_dir)) == before, f"{what}: left files behind"


@pytest.mark.parametrize("case", ["missing", "directory", "empty", "missing-weights", "bad-outputs",
                                  "bad-level", "bad-camera", "out-folder-missing", "bad-step",
                                  "ply-without-geometry"])
def test_cheap_refusals(tmp_path, small_photo, case):
    """Refused before any worker starts (no weights needed)."""
    out = tmp_path / "out"
    out.mkdir()
    args = [small_photo, "-o", out / "r.blend"]
    if case == "missing":
        args[0] = tmp_path / "nope.jpg"
    elif case == "directory":
        args[0] = tmp_path
    elif case == "empty":
        args[0] = tmp_path / "empty.png"
        args[0].write_bytes(b"")
    elif case == "missing-weights":
        args += ["--weights", tmp_path / "nothing.safetensors"]
    elif case == "bad-outputs":
        args += ["--outputs", "mesh,voxels"]
    elif case == "bad-level":
        args += ["--resolution-level", "11"]
    elif case == "bad-camera":
        (tmp_path / "cam.json").write_text('{"name": "Pinhole"}')
        args += ["--camera", tmp_path / "cam.json"]
    elif case == "out-folder-missing":
        args[2] = tmp_path / "no" / "such" / "r.blend"
    elif case == "bad-step":
        args += ["--mesh-step", "0"]
    elif case == "ply-without-geometry":
        args += ["--outputs", "camera", "--ply", out / "r.ply"]
    _assert_refused(run_cli(*args), out, set(), case)


@pytest.mark.parametrize("case", ["not-an-image", "broken-png", "decompression-bomb", "no-torch"])
def test_worker_refusals(tmp_path, weights, case):
    out = tmp_path / "out"
    out.mkdir()
    image = tmp_path / "input.png"
    args = ["--weights", weights, "-o", out / "r.blend", "--resolution-level", "0"]
    if case == "not-an-image":
        image.write_text("these are not the pixels you are looking for\n")
    elif case == "broken-png":
        image.write_bytes(png_bytes(64, 48, b"\0" * (1 + 64 * 3) * 48)[:60])
    elif case == "decompression-bomb":
        image.write_bytes(png_bytes(100_000, 100_000))
    elif case == "no-torch":
        image.write_bytes(png_bytes(4, 4, b"\0" * 13 * 4))
        plain = "/usr/bin/python3"
        if not os.path.exists(plain) or subprocess.run([plain, "-c", "import torch"],
                                                       capture_output=True).returncode == 0:
            pytest.skip("no interpreter without torch here")
        args += ["--python", plain]
    proc = run_cli(image, *args)
    _assert_refused(proc, out, set(), case)
    if case == "no-torch":
        assert "torch is not installed" in proc.stderr and "/usr/bin/python3" in proc.stderr


def test_cli_objects_agree_with_python_m_model(tmp_path, weights, small_photo):
    out = tmp_path / "out"
    out.mkdir()
    proc = run_cli(small_photo, "--weights", weights, "--resolution-level", "0", "-o", out / "r.blend",
                   "--ply", out / "r.ply", "--glb", out / "r.glb", "--preview", out / "r.png")
    assert proc.returncode == 0, proc.stderr
    assert "network" in proc.stderr                       # progress on stderr
    assert sorted(os.listdir(out)) == ["r.blend", "r.glb", "r.ply", "r.png"]
    ref = tmp_path / "ref.npz"
    model_proc = subprocess.run([PY, "-m", "model", "--weights", str(weights), "--image", str(small_photo),
                                 "--resolution-level", "0", "--out", str(ref)],
                                cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert model_proc.returncode == 0, model_proc.stderr
    with np.load(ref) as data:
        pts_cv = data["points"].reshape(-1, 3)
        image = data["image"].reshape(-1, 3)
    expected_world = np.stack([pts_cv[:, 0], pts_cv[:, 2], -pts_cv[:, 1]], 1)   # (x, z, −y)

    import bpy
    bpy.ops.wm.open_mainfile(filepath=str(out / "r.blend"))
    coll = bpy.data.collections["photo"]
    cloud = next(o for o in coll.objects if o.type == "POINTCLOUD")
    n = len(cloud.data.points)
    assert n == 64 * 48
    pos = np.empty(n * 3, np.float32)
    cloud.data.attributes["position"].data.foreach_get("vector", pos)
    m = np.array(cloud.matrix_world)
    world = pos.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]
    # one point per pixel, in pixel order here since the fixture points are all finite
    np.testing.assert_allclose(world, expected_world, rtol=1e-4, atol=1e-4)
    col = np.empty(n * 4, np.float32)
    cloud.data.attributes["Color"].data.foreach_get("color", col)
    from unik3d_blender.geometry.materials import srgb_to_linear
    np.testing.assert_allclose(col.reshape(-1, 4)[:, :3], srgb_to_linear(image), atol=1e-6)
    mesh = next(o for o in coll.objects if o.type == "MESH")
    assert len(mesh.data.vertices) == 64 * 48
    cam = next(o for o in coll.objects if o.type == "CAMERA")
    assert bpy.context.scene.camera == cam
    assert (bpy.context.scene.render.resolution_x, bpy.context.scene.render.resolution_y) == (64, 48)
    # the PLY holds the same points (world frame)
    raw = (out / "r.ply").read_bytes()
    header_end = raw.index(b"end_header\n") + len(b"end_header\n")
    assert b"element vertex 3072" in raw[:header_end]
    rec = np.frombuffer(raw[header_end:], dtype=[("p", "<f4", 3), ("c", "u1", 3), ("q", "<f4")])
    np.testing.assert_allclose(rec["p"], expected_world, rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(rec["c"], image)
    # the glb parses and holds the camera-local points
    glb = (out / "r.glb").read_bytes()
    assert glb[:4] == b"glTF"
    jlen = struct.unpack("<I", glb[12:16])[0]
    doc = json.loads(glb[20:20 + jlen])
    prims = {p["mode"]: p for mesh_ in doc["meshes"] for p in mesh_["primitives"]}
    assert set(prims) == {0, 4}                          # points and triangles
    assert doc["accessors"][prims[0]["attributes"]["POSITION"]]["count"] == 64 * 48
    assert doc["images"][0]["mimeType"] == "image/png"


def _odd_images(folder: Path) -> dict[str, Path]:
    from PIL import Image
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 255, (30, 40, 3), dtype=np.uint8)
    paths = {}

    def save(name, im, **kw):
        paths[name] = folder / name
        im.save(paths[name], **kw)

    save("gray.png", Image.fromarray(rgb[..., 0]))
    save("rgba.png", Image.fromarray(np.dstack([rgb, np.full((30, 40), 128, np.uint8)])))
    save("palette.png", Image.fromarray(rgb).convert("P"))
    save("sixteen.png", Image.fromarray((rgb[..., 0].astype(np.uint16) * 257)))
    save("cmyk.jpg", Image.fromarray(rgb).convert("CMYK"))
    save("tiny.png", Image.fromarray(rgb[:2, :3]))
    save("wide.png", Image.fromarray(np.tile(rgb[:8, :8], (1, 25, 1))))       # 200×8, 25:1
    exif = Image.Exif()
    exif[0x0112] = 6                                                        # rotate 90° CW on display
    save("rotated.jpg", Image.fromarray(rgb), exif=exif.tobytes())
    save("plain.jpg", Image.fromarray(rgb), quality=95)
    save("plain.png", Image.fromarray(rgb))
    return paths


def _shown_pixels(img) -> np.ndarray:
    """An image datablock's pixels as H×W×3 0..255, top row first."""
    w, h = img.size
    px = np.empty(w * h * img.channels, np.float32)
    img.pixels.foreach_get(px)
    return px.reshape(h, w, img.channels)[::-1, :, :3] * 255.0


def test_odd_but_valid_images_build(tmp_path, weights, bpy_fresh):
    from unik3d_blender.pipeline import reconstruct
    from unik3d_blender.worker import client as worker_client
    expected = {"gray.png": (40, 30), "rgba.png": (40, 30), "palette.png": (40, 30),
                "sixteen.png": (40, 30), "cmyk.jpg": (40, 30), "tiny.png": (3, 2), "wide.png": (200, 8),
                "rotated.jpg": (30, 40), "plain.jpg": (40, 30), "plain.png": (40, 30)}
    from model.images import load_image
    try:
        for name, path in _odd_images(tmp_path).items():
            made = reconstruct.reconstruct_image(str(path), weights=str(weights), resolution_level=0,
                                                 outputs=("mesh", "points"))
            w, h = made["rig"]["unik3d_size"]
            assert (w, h) == expected[name], name
            assert len(made["points"].data.points) == w * h, name
            assert made["image"].size[:] == (w, h)
            # The photo shown (materials, camera background) is what the model saw ...
            seen = load_image(path).astype(np.float32)
            tol = 3.0 if name == "plain.jpg" else 0.51   # two JPEG decoders may differ slightly
            assert np.abs(_shown_pixels(made["image"]) - seen).max() <= tol, name
            # ... and a plain 8-bit RGB JPEG/PNG is packed as it is (the original bytes), any
            # other file (rotated, alpha, 16-bit, CMYK, ...) from the decoded pixels.
            packed = bytes(made["image"].packed_file.data)
            as_stored = name in ("plain.jpg", "plain.png", "tiny.png", "wide.png")
            assert (packed == path.read_bytes()) == as_stored, name
    finally:
        worker_client.shutdown_all()


@pytest.mark.parametrize("argv", [["clip.mp4", "-o", "v.blend"], ["CLIP.MOV", "-o", "v.blend"],
                                  ["frames_dir", "--frames", "1-10", "-o", "v.blend"]])
def test_videos_and_frames_go_to_the_video_command(monkeypatch, argv):
    import unik3d_blender.cli as cli
    import unik3d_blender.cli.video as video_cli
    seen = []
    monkeypatch.setattr(video_cli, "main", lambda a: seen.append(list(a)) or 0)
    assert cli.main(argv) == 0
    assert seen == [argv]


def test_output_over_the_input_is_refused(tmp_path, small_photo):
    proc = run_cli(small_photo, "-o", tmp_path / "r.blend", "--preview", small_photo)
    assert proc.returncode != 0 and len(error_lines(proc)) == 1
    assert "overwrite the input" in proc.stderr
