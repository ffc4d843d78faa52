"""A large photo Blender would show differently from the model (an EXIF-rotated phone picture) is
packed as a JPEG of the pixels the model saw, not as a lossless copy that outweighs the geometry."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("bpy")
Image = pytest.importorskip("PIL.Image", reason="Pillow is not installed here (scripts/setup.sh installs it)")
pytest.importorskip("torch", reason="the worker needs torch (scripts/setup.sh installs it)")

from model.images import load_image  # noqa: E402
from tests.test_blender_cli import _shown_pixels  # noqa: E402
from unik3d_blender.pipeline import reconstruct  # noqa: E402
from unik3d_blender.worker import client as worker_client  # noqa: E402


@pytest.fixture
def rotated_photo(tmp_path):
    """1,800 × 1,200 pixels stored, shown 1,200 × 1,800: EXIF orientation 6 (rotate 90°)."""
    v, u = np.mgrid[0:1200, 0:1800].astype(np.float32)
    rgb = np.stack([u / 1800 * 255, v / 1200 * 255, 128 + 60 * np.sin(u / 40) * np.cos(v / 50)], -1)
    exif = Image.Exif()
    exif[0x0112] = 6
    path = tmp_path / "phone.jpg"
    Image.fromarray(rgb.astype(np.uint8)).save(path, "JPEG", quality=92, exif=exif)
    return path


def test_a_rotated_phone_photo_is_packed_as_a_jpeg_of_what_the_model_saw(bpy_fresh, rotated_photo,
                                                                          fixture_checkpoint):
    try:
        made = reconstruct.reconstruct_image(str(rotated_photo), weights=str(fixture_checkpoint("vits")),
                                             resolution_level=0, outputs=("mesh", "points"))
    finally:
        worker_client.shutdown_all()
    img = made["image"]
    assert img.size[:] == (1200, 1800)                       # shown upright, as the model saw it
    packed = bytes(img.packed_file.data)
    assert packed[:3] == b"\xff\xd8\xff"                       # a JPEG, not a 6 MB lossless PNG
    assert packed != rotated_photo.read_bytes()
    assert len(packed) < 1_500_000
    diff = np.abs(_shown_pixels(img) - load_image(rotated_photo).astype(np.float32))
    assert diff.mean() < 1.5 and np.percentile(diff, 99) < 6, (diff.mean(), np.percentile(diff, 99))
