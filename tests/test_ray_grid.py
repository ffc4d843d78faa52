"""The network-resolution ray map: `ray_grid.upsample_rays` is the official resize (torch's
bilinear, align_corners=False, to the padded size, cropped, renormalised), and the predictor
hands the add-on the map and paddings that give back its own full-size rays."""
from __future__ import annotations

import numpy as np
import pytest

from unik3d_blender.lens import ray_grid
from unik3d_blender.errors import AddonError
from unik3d_blender.prediction import Prediction

torch = pytest.importorskip("torch")
from model import preprocess  # noqa: E402

# (H, W) of the photo, (Hn, Wn) of the network map: plain, wide and tall (both padded), 2:1.
CASES = [((36, 48), (21, 28)), ((24, 80), (14, 35)), ((80, 30), (28, 14)), ((32, 64), (14, 28)),
         ((300, 400), (420, 560))]   # the last one is downsampled, as a small photo would be


def official(net: np.ndarray, hw: tuple[int, int]) -> tuple[np.ndarray, tuple[int, ...]]:
    """The full-size rays of model.preprocess.postprocess for a network map `net` (Hn, Wn, 3)."""
    h, w = hw
    pads, padded = preprocess.get_paddings(h, w)
    plan = preprocess.Plan((h, w), pads, padded, 1.0, net.shape[:2], (0.0, 1.0))
    t = torch.from_numpy(net).permute(2, 0, 1)[None].float()
    out = preprocess.postprocess({"points": t, "rays": t, "confidence": t[:, :1]}, plan)
    return out["rays"][0].permute(1, 2, 0).numpy(), pads


def angle_deg(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), (a * b).sum(-1)))


def random_field(hn: int, wn: int, seed: int = 0) -> np.ndarray:
    """A wide-angle field with a random wobble of up to ~10° per texel (no two neighbours so far
    apart that their blend nearly cancels, as in a real ray map)."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(-1.5, 1.5, wn), np.linspace(-1, 1, hn))
    net = np.stack([u, v, np.ones_like(u)], -1) + 0.1 * rng.normal(size=(hn, wn, 3))
    return (net / np.linalg.norm(net, axis=-1, keepdims=True)).astype(np.float32)


@pytest.mark.parametrize("hw,net_hw", CASES)
def test_upsample_is_the_official_resize(hw, net_hw):
    net = random_field(*net_hw)
    want, pads = official(net, hw)
    got = ray_grid.upsample_rays(net, pads, *hw)
    assert got.shape == want.shape == hw + (3,)
    assert angle_deg(got, want).max() < 5e-4      # float32 rounding on both sides


def test_upsample_keeps_unnormalised_blends_like_torch():
    """Known-camera rays arrive zero in the padding and not unit: the blend comes first."""
    net = random_field(14, 35, 1) * np.linspace(0.2, 3.0, 35, dtype=np.float32)[None, :, None]
    net[:3] = 0.0
    want, pads = official(net, (24, 80))
    got = ray_grid.upsample_rays(net, pads, 24, 80)
    ok = np.linalg.norm(want, axis=-1) > 0.5
    assert ok.mean() > 0.8 and angle_deg(got[ok], want[ok]).max() < 1e-4


def test_sampling_at_pixel_coordinates_matches_the_grid():
    net = random_field(14, 35, 2)
    full = ray_grid.upsample_rays(net, (0, 0, 4, 4), 24, 80)
    rows, cols = np.array([0.5, 11.5, 23.5]), np.array([0.5, 40.5, 79.5])
    some = ray_grid.upsample_rays(net, (0, 0, 4, 4), 24, 80, rows=rows, cols=cols)
    np.testing.assert_allclose(some, full[np.ix_([0, 11, 23], [0, 40, 79])], atol=1e-6)


@pytest.mark.parametrize("pads,words", [((1, 2, 3), "4 whole numbers"), ((0, -1, 0, 0), "≥ 0"),
                                        ((0.5, 0, 0, 0), "whole numbers")])
def test_bad_paddings_are_one_line(pads, words):
    with pytest.raises(AddonError, match=words):
        ray_grid.check_net_map(np.zeros((4, 4, 3)), pads, 8, 8)


def test_predictor_output_reproduces_its_rays_from_the_network_map(tmp_path):
    """The demo model on a wide (padded) photo: the .npz's net_rays + paddings give its rays."""
    import model
    from model import runner
    pred = model.load(None).predict(np.random.default_rng(0).integers(0, 255, (40, 120, 3), np.uint8),
                                    resolution_level=0)
    assert pred["net_rays"].shape == tuple(pred["net_hw"]) + (3,)
    assert tuple(pred["paddings"]) == preprocess.get_paddings(40, 120)[0] != (0, 0, 0, 0)
    again = ray_grid.upsample_rays(pred["net_rays"], pred["paddings"], 40, 120)
    assert angle_deg(again, pred["rays"]).max() < 1e-4
    runner.write_outputs({k: np.asarray(v) for k, v in pred.items()}, tmp_path / "p.npz")
    loaded = Prediction.load(tmp_path / "p.npz")
    assert loaded.paddings == tuple(int(p) for p in pred["paddings"])
    np.testing.assert_array_equal(loaded.net_rays, pred["net_rays"])


def test_old_npz_without_the_network_map_still_loads(tmp_path):
    rays = random_field(6, 8)
    Prediction.from_rays(rays, np.ones((6, 8))).save(tmp_path / "old.npz")
    with np.load(tmp_path / "old.npz") as d:
        assert "net_rays" not in d.files
    old = Prediction.load(tmp_path / "old.npz")
    assert old.net_rays is None and old.paddings is None


def test_half_a_network_map_is_refused():
    with pytest.raises(AddonError, match="net_rays and paddings come together"):
        Prediction.from_rays(random_field(6, 8), np.ones((6, 8)), net_rays=random_field(3, 4))
