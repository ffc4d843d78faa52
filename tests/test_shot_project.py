"""Projecting world points into a frame through its own rays (video/project.py): for any lens the
pixel found for a ray's direction is the pixel that ray belongs to, and directions no ray comes
close to do not project."""
from __future__ import annotations

import numpy as np
import pytest

from unik3d_blender.lens import rays as lens
from unik3d_blender.geometry.sampling import CV_TO_LOCAL
from unik3d_blender.video.grid import Grid
from unik3d_blender.video.project import frame_projector

FISHEYE = {"type": "PANO", "panorama_type": "FISHEYE_EQUIDISTANT", "sensor_fit": "AUTO",
           "sensor_width": 36.0, "sensor_height": 24.0, "fisheye_fov": np.radians(200.0),
           "fisheye_lens": 10.5, "shift_x": 0.0, "shift_y": 0.0}
PANORAMA = {**FISHEYE, "panorama_type": "EQUIRECTANGULAR", "latitude_min": -np.pi / 2,
            "latitude_max": np.pi / 2, "longitude_min": -np.pi, "longitude_max": np.pi}
PINHOLE = {"type": "PERSP", "lens": 30.0, "sensor_fit": "HORIZONTAL", "sensor_width": 36.0,
           "sensor_height": 24.0, "shift_x": 0.05, "shift_y": -0.02}


def _frame(props, w, h, stride=1):
    rays = lens.rays_from_props(props, w, h).astype(np.float64)
    grid = Grid(w, h, stride)
    dist = 2.0 + np.sin(np.arange(w * h)).reshape(h, w) * 0.5  # any positive distances
    points = np.where(np.isfinite(rays), rays * dist[..., None], 0.0)
    return rays, grid, grid.positions(points.astype(np.float32))


@pytest.mark.parametrize("props,w,h", [(FISHEYE, 96, 64), (PANORAMA, 128, 64), (PINHOLE, 96, 64)],
                         ids=["fisheye 200°", "equirectangular", "pinhole"])
def test_a_ray_projects_to_its_own_pixel(props, w, h):
    rays, grid, local = _frame(props, w, h, stride=2)
    project = frame_projector(local, grid.rows, grid.cols)
    rng = np.random.default_rng(0)
    # Continuous pixel positions inside the grid, and the rays the lens gives there.
    x = rng.uniform(grid.cols[0] + 0.5, grid.cols[-1] + 0.5, 400)
    y = rng.uniform(grid.rows[0] + 0.5, grid.rows[-1] + 0.5, 400)
    want = lens.rays_from_props(props, w, h, u=x, v=y)
    # Inside the part of the grid the lens covers (all four neighbouring samples have a ray):
    # beyond a fisheye's outermost samples nothing interpolates.
    gr = np.isfinite(rays[np.ix_(grid.rows, grid.cols)]).all(axis=2)
    c = np.clip(np.searchsorted(grid.cols + 0.5, x) - 1, 0, len(grid.cols) - 2)
    r = np.clip(np.searchsorted(grid.rows + 0.5, y) - 1, 0, len(grid.rows) - 2)
    keep = np.isfinite(want).all(axis=1) & gr[r, c] & gr[r + 1, c] & gr[r, c + 1] & gr[r + 1, c + 1]
    if props["type"] == "PANO" and props["panorama_type"] == "EQUIRECTANGULAR":
        keep &= np.abs(want[:, 1]) < 0.95  # near the poles a grid cell spans every longitude
    got_x, got_y, ok = project(want[keep] * 3.0)  # any distance along the ray
    assert ok.mean() > 0.99
    err = np.hypot(got_x - x[keep], got_y - y[keep])[ok]
    assert np.percentile(err, 99) < 0.1, np.percentile(err, [50, 99, 100])


def test_directions_outside_the_lens_do_not_project():
    _, grid, local = _frame(FISHEYE, 96, 64)
    project = frame_projector(local, grid.rows, grid.cols)
    back = np.array([[0.0, 0.0, -1.0], [0.1, 0.0, -1.0]])  # behind a 200° fisheye
    _, _, ok = project(back)
    assert not ok.any()
    _, grid, local = _frame(PINHOLE, 96, 64)
    _, _, ok = frame_projector(local, grid.rows, grid.cols)(back)
    assert not ok.any()


def test_grid_points_are_blender_camera_local():
    # The projector reads the grid in Blender camera axes and projects OpenCV directions.
    rays, grid, local = _frame(PINHOLE, 32, 24)
    p = local.reshape(24, 32, 3)[12, 16].astype(np.float64)
    np.testing.assert_allclose(p * CV_TO_LOCAL / np.linalg.norm(p), rays[12, 16], atol=1e-6)
