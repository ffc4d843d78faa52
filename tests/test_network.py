"""Network layout, preprocessing arithmetic (hand-computed) and the conditioning paths."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model import preprocess  # noqa: E402
from model.config import ARCHS, arch_from_shapes  # noqa: E402
from model.errors import UniK3DError  # noqa: E402
from model.network import expected_shapes  # noqa: E402


# -- state dict ----------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["vits", "vitb", "vitl"])
def test_state_dict_matches_official_manifest(official_dir, name):
    manifest = json.loads((official_dir / f"keys_{name}.json").read_text())
    shapes = expected_shapes(ARCHS[name])
    assert list(shapes) == list(manifest)                      # same names, same order
    assert shapes == {k: tuple(v) for k, v in manifest.items()}


@pytest.mark.parametrize("name,count", [("vits", 35_436_684), ("vitb", 117_233_804),
                                        ("vitl", 358_826_124)])
def test_parameter_counts(name, count):
    assert sum(math.prod(s) for s in expected_shapes(ARCHS[name]).values()) == count


# -- preprocessing arithmetic ----------------------------------------------------------------
def test_pixel_bounds_levels():
    assert preprocess.pixel_bounds(0) == (200_000.0, 240_000.0)
    assert preprocess.pixel_bounds(9) == (560_000.0, 600_000.0)
    assert preprocess.pixel_bounds(4) == (360_000.0, 400_000.0)
    assert preprocess.pixel_bounds(-1) == (200_000, 600_000)     # no level: the whole band
    for bad in (10, -2, 1.5, True, "9"):
        with pytest.raises(UniK3DError, match="resolution_level"):
            preprocess.pixel_bounds(bad)


@pytest.mark.parametrize("hw,pads,padded", [
    ((144, 192), (0, 0, 0, 0), (144, 192)),          # inside the bounds
    ((100, 1000), (0, 0, 150, 150), (400, 1000)),    # too wide: H' = 1000 / 2.5
    ((101, 1000), (0, 0, 149, 150), (400, 1000)),    # odd padding: the extra row at the bottom
    ((1000, 100), (200, 200, 0, 0), (1000, 500)),    # too tall: W' = 1000 * 0.5
    ((998, 100), (199, 200, 0, 0), (998, 499)),      # odd padding: the extra column at the right
    ((100, 250), (0, 0, 0, 0), (100, 250)),          # exactly 2.5: no padding
    ((200, 100), (0, 0, 0, 0), (200, 100)),          # exactly 0.5: no padding
    ((7, 1000), (0, 0, 196, 197), (400, 1000)),
])
def test_paddings(hw, pads, padded):
    assert preprocess.get_paddings(*hw) == (pads, padded)


@pytest.mark.parametrize("hw,level,net_hw", [
    ((144, 192), 0, (392, 518)),     # f = sqrt(200000/27648): 387.3 -> 387 -> 392, 516.4 -> 516 -> 518
    ((480, 640), 9, (658, 868)),     # f = sqrt(560000/307200): 648.07 -> 658, 864.1 -> 868
    ((480, 640), 0, (434, 574)),     # f = sqrt(240000/307200): 424.3 -> 434, 565.7 -> 574
    ((480, 640), 2, (490, 644)),     # inside [280k, 320k]: f = 1, only the ceil to 14
    ((480, 640), -1, (490, 644)),    # inside [200k, 600k]
    ((3000, 4000), 9, (672, 896)),   # f = sqrt(0.05): 670.8 -> 671 -> 672, 894.4 -> 894 -> 896
])
def test_network_size(hw, level, net_hw):
    plan = preprocess.make_plan(*hw, level)
    assert plan.net_hw == net_hw
    assert plan.net_hw[0] % 14 == 0 and plan.net_hw[1] % 14 == 0


def test_resize_factor_is_unrounded():
    plan = preprocess.make_plan(480, 640, 9)
    assert plan.resize_factor == pytest.approx(math.sqrt(560_000 / 307_200), rel=1e-15)
    plan = preprocess.make_plan(100, 1000, 0)       # padded to 400 x 1000
    assert plan.padded_hw == (400, 1000)
    # 400k px is above level 0's band [200k, 240k]: scaled down to 240k.
    assert plan.resize_factor == pytest.approx(math.sqrt(240_000 / 400_000), rel=1e-15)
    assert plan.net_hw == (322, 784)                # 309.8 -> 310 -> 322, 774.6 -> 775 -> 784


def test_every_level_lands_in_its_band():
    for level in range(10):
        plan = preprocess.make_plan(1080, 1920, level)
        lo, hi = plan.pixel_bounds
        h, w = plan.net_hw
        assert lo <= h * w < hi * 1.1          # ceil-to-14 may push above the band, never below


def test_normalised_image_is_padded_with_the_mean_colour():
    rgb = torch.full((1, 3, 10, 40), 255, dtype=torch.uint8)   # ratio 4: padded to 16 x 40
    plan = preprocess.make_plan(10, 40, 0)
    assert plan.paddings == (0, 0, 3, 3)
    x = preprocess._pad_resize(preprocess.normalize(rgb), preprocess.Plan(
        plan.input_hw, plan.paddings, plan.padded_hw, 1.0, plan.padded_hw, plan.pixel_bounds))
    assert torch.all(x[:, :, :3] == 0) and torch.all(x[:, :, -3:] == 0)   # zero = the mean colour
    white = (1 - torch.tensor(preprocess.IMAGENET_MEAN)) / torch.tensor(preprocess.IMAGENET_STD)
    torch.testing.assert_close(x[0, :, 5, 5], white)


def test_postprocess_crops_and_renormalises():
    plan = preprocess.make_plan(10, 40, 0)          # padded (16, 40), net (294, 714)
    h, w = plan.net_hw
    rays = torch.zeros(1, 3, h, w)
    rays[:, 2] = 2.0                                # not unit on purpose
    distance = torch.full((1, 1, h, w), 3.0)
    out = preprocess.postprocess({"points": rays * distance, "rays": rays,
                                  "confidence": torch.ones(1, 1, h, w)}, plan)
    assert out["points"].shape == (1, 3, 10, 40)
    torch.testing.assert_close(out["rays"][:, 2], torch.ones(1, 10, 40))
    torch.testing.assert_close(out["distance"][:, 0], torch.full((1, 10, 40), 6.0))
    torch.testing.assert_close(out["depth"], out["points"][:, 2:3])


# -- network and conditioning ---------------------------------------------------------------
@pytest.fixture(scope="module")
def predictor(fixture_checkpoint):
    from safetensors.torch import load_file
    from model.predictor import from_state_dict
    torch.set_num_threads(2)
    sd = load_file(str(fixture_checkpoint("vits")))
    return from_state_dict(sd, arch_from_shapes({k: v.shape for k, v in sd.items()}))


def _image(h: int, w: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_gt_rays_replace_the_prediction(predictor):
    x = torch.randn(1, 3, 56, 70)
    rays = torch.nn.functional.normalize(torch.randn(1, 3, 56, 70), dim=1)
    with torch.inference_mode():
        free = predictor.net.forward_net(x)
        cond = predictor.net.forward_net(x, rays)
    assert torch.equal(cond["rays"], rays)
    torch.testing.assert_close(cond["points"], rays * cond["distance"])
    assert not torch.allclose(free["distance"], cond["distance"])   # the rays condition depth
    torch.testing.assert_close(free["intrinsics"], cond["intrinsics"])  # K, S still predicted


def test_camera_rays_follow_crop_and_unrounded_resize():
    from model.cameras import Pinhole
    from model.predictor import _camera_rays
    cam = Pinhole([100.0, 110.0, 120.0, 24.0])
    plan = preprocess.make_plan(48, 240, 0)          # ratio 5: padded 96 x 240, top = 24
    assert plan.paddings == (0, 0, 24, 24)
    f = plan.resize_factor                            # sqrt(200000 / 23040)
    rays = _camera_rays(cam, plan)
    assert rays.shape == (3, *plan.net_hw)
    for v, u in [(0, 0), (147, 357), (293, 713), (10, 500)]:
        d = np.array([(u + 0.5 - 120.0 * f) / (100.0 * f), (v + 0.5 - 48.0 * f) / (110.0 * f), 1.0])
        np.testing.assert_allclose(rays[:, v, u].numpy(), d / np.linalg.norm(d), atol=1e-5)
    assert cam.params.tolist() == [100.0, 110.0, 120.0, 24.0]   # the caller's camera is untouched


def test_predict_with_camera(predictor):
    from model.cameras import Pinhole
    cam = Pinhole([100.0, 100.0, 120.0, 24.0])
    out = predictor.predict(_image(48, 240), camera=cam, resolution_level=0)
    assert cam.params.tolist() == [100.0, 100.0, 120.0, 24.0]
    assert out["points"].shape == (48, 240, 3)
    expected = cam.get_rays(48, 240).permute(1, 2, 0).numpy()
    # Only the 14-rounding of the network size separates the two (a few net pixels); a wrong
    # padding sign would move the rays by 48 px (~0.4 rad).
    assert np.abs(out["rays"] - expected).max() < 0.05
    np.testing.assert_allclose(out["distance"], np.linalg.norm(out["points"], axis=-1), rtol=1e-5)
    # The same camera as a {"name", "params"} dict gives the same result.
    again = predictor.predict(_image(48, 240), camera={"name": "Pinhole", "params": [100, 100, 120, 24]},
                              resolution_level=0)
    np.testing.assert_array_equal(again["points"], out["points"])


def test_predict_with_ray_map(predictor):
    from model.cameras import Pinhole
    rays = Pinhole([100.0, 100.0, 96.0, 72.0]).get_rays(144, 192).permute(1, 2, 0).numpy()
    out = predictor.predict(_image(144, 192), rays=rays, resolution_level=0)
    assert np.abs(out["rays"] - rays).max() < 1e-3
    with pytest.raises(UniK3DError, match="rays"):
        predictor.predict(_image(144, 192), rays=rays[:-1], resolution_level=0)


def test_predict_rejects_bad_level(predictor):
    with pytest.raises(UniK3DError, match="resolution_level"):
        predictor.predict(_image(20, 20), resolution_level=12)


def test_bad_device_is_one_line_error():
    from model.predictor import resolve_device
    with pytest.raises(UniK3DError, match="device"):
        resolve_device("tpu")


def test_load_through_the_weights_module(fixture_checkpoint):
    import model
    from safetensors.torch import load_file
    path = fixture_checkpoint("vits")
    pred = model.load(str(path))
    assert pred.arch.name == "vits" and pred.device.type == "cpu" and not pred.demo
    sd = load_file(str(path))
    ours = pred.net.state_dict()
    assert set(ours) == set(sd)          # (safetensors stores names sorted)
    for key in ("pixel_encoder.pos_embed", "pixel_decoder.radial_module.ups.2.convs.1.conv2.weight",
                "pixel_decoder.angular_module.out_deg3.proj2.bias"):
        assert torch.equal(ours[key], sd[key])
    assert not pred.net.training
