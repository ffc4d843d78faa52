"""Parity with the official UniK3D on CPU fp32 (tests/data/official/case_v_compact.npz).

The final outputs are held to the README tolerances; the intermediates, of which the reference
keeps a fixed sample of values and the peak, are checked one by one so that a regression names
the layer that broke.
"""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model import preprocess  # noqa: E402
from model.config import arch_from_shapes  # noqa: E402
from model.predictor import from_state_dict  # noqa: E402


@pytest.fixture(scope="module")
def ref(official_dir):
    return dict(np.load(official_dir / "case_v_compact.npz"))


@pytest.fixture(scope="module")
def predictor(fixture_checkpoint):
    from safetensors.torch import load_file
    torch.set_num_threads(2)
    sd = load_file(str(fixture_checkpoint("vits")))
    return from_state_dict(sd, arch_from_shapes({k: v.shape for k, v in sd.items()}))


@pytest.fixture(scope="module")
def net_out(predictor, ref):
    """The network on the reference's own network input, with every intermediate."""
    with torch.inference_mode():
        out = predictor.net.forward_net(_net_input(ref), intermediates=True)
    return {k: v.numpy() for k, v in out.items()}


@pytest.fixture(scope="module")
def final(predictor, ref):
    return predictor.predict(ref["input_image"], resolution_level=int(ref["resolution_level"]))


def _net_input(ref: dict) -> torch.Tensor:
    """The network input made by our preprocessing (checked against the reference's below)."""
    h0, w0 = ref["input_image"].shape[:2]
    plan = preprocess.make_plan(h0, w0, int(ref["resolution_level"]))
    return preprocess.prepare_image(torch.from_numpy(ref["input_image"]).permute(2, 0, 1)[None], plan)


def rel_to_peak(a: np.ndarray, b: np.ndarray) -> float:
    """Largest error relative to the largest reference magnitude (robust to near-zero entries)."""
    return float(np.abs(a - b).max() / np.abs(b).max())


def sampled(ref: dict, key: str, ours: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(our values, the reference's, the reference peak) at the values the reference kept."""
    if key in ref:
        return ours, ref[key], float(np.abs(ref[key]).max())
    assert ours.shape == tuple(ref[f"{key}.shape"]), f"{key}: shape {ours.shape}"
    return ours.reshape(-1)[ref[f"{key}.index"]], ref[f"{key}.values"], float(ref[f"{key}.peak"])


# (our key, reference key, max error relative to the reference peak)
INTERMEDIATES = [
    *[(f"enc_features_{i}", f"enc_features_{i}", 1e-5) for i in range(4)],
    *[(f"enc_cls_{i}", f"enc_cls_{i}", 1e-5) for i in range(4)],
    ("rays_embedding", "rays_embedding", 2e-3),      # sin of up to 18*pi*angle: amplifies fp32 noise
    *[(f"conditioned_features_{i}", f"conditioned_features_{i}", 1e-4) for i in range(4)],
    ("ups_out_0", "ups_out_0", 1e-4),
    ("lowres_features", "lowres_features", 1e-4),
    ("radial_logdepth", "radial_logdepth", 1e-4),
    ("radial_logconf", "radial_logconf", 1e-4),
    ("intrinsics", "net_K", 1e-5),
    ("sh_coeffs", "pred_sh_coeffs", 1e-5),
    ("rays", "net_rays", 1e-4),
    ("distance", "net_distance", 1e-4),
    ("confidence", "net_confidence", 1e-4),
    ("points", "net_points", 1e-4),
]


@pytest.mark.parametrize("ours,theirs,tol", INTERMEDIATES, ids=[t[0] for t in INTERMEDIATES])
def test_intermediate(net_out, ref, ours, theirs, tol):
    mine, official, peak = sampled(ref, theirs, net_out[ours])
    assert mine.shape == official.shape
    err = float(np.abs(mine - official).max() / peak)
    assert err < tol, f"{ours}: error {err:.2e} of the peak (tolerance {tol:.0e})"


def test_preprocessing_matches_reference(ref):
    h0, w0 = ref["input_image"].shape[:2]
    plan = preprocess.make_plan(h0, w0, int(ref["resolution_level"]))
    assert plan.paddings == tuple(int(p) for p in ref["paddings_lrtb"])
    assert plan.padded_hw == tuple(int(p) for p in ref["padded_hw"])
    assert plan.net_hw == tuple(int(p) for p in ref["net_hw"])
    assert plan.pixel_bounds == tuple(float(p) for p in ref["pixel_bounds"])
    assert plan.resize_factor == pytest.approx(float(ref["resize_factor"]), rel=1e-12)
    mine, official, _ = sampled(ref, "net_input", _net_input(ref).numpy())
    np.testing.assert_allclose(mine, official, rtol=0, atol=1e-5)


def _hwc(a: np.ndarray) -> np.ndarray:
    return a[0].transpose(1, 2, 0)


def test_final_rays(final, ref):
    assert final["rays"].shape == _hwc(ref["rays"]).shape
    assert np.abs(final["rays"] - _hwc(ref["rays"])).max() < 5e-4


def test_final_points(final, ref):
    theirs = _hwc(ref["points"])
    err = np.linalg.norm(final["points"] - theirs, axis=-1) / np.linalg.norm(theirs, axis=-1)
    assert err.max() < 1e-3


@pytest.mark.parametrize("key", ["distance", "confidence"])
def test_final_positive_maps(final, ref, key):
    theirs = ref[key][0, 0]
    assert final[key].shape == theirs.shape
    assert (np.abs(final[key] - theirs) / theirs).max() < 1e-3


def test_final_depth(final, ref):
    # depth = z can cross zero: measure its error relative to the point's distance.
    err = np.abs(final["depth"] - ref["depth"][0, 0]) / ref["distance"][0, 0]
    assert err.max() < 1e-3


@pytest.mark.parametrize("ours,theirs", [("intrinsics", "pred_intrinsics"), ("sh_coeffs", "pred_sh_coeffs")])
def test_final_camera(final, ref, ours, theirs):
    assert final[ours].shape == ref[theirs].shape[1:]
    assert rel_to_peak(final[ours], ref[theirs][0]) < 1e-4


def test_final_layout(final, ref):
    h0, w0 = ref["input_image"].shape[:2]
    assert final["points"].shape == (h0, w0, 3) and final["points"].dtype == np.float32
    assert final["depth"].shape == (h0, w0)
    assert np.array_equal(final["image"], ref["input_image"])
    assert tuple(final["net_hw"]) == tuple(ref["net_hw"])
    np.testing.assert_allclose(final["depth"], final["points"][..., 2])
    np.testing.assert_allclose(np.linalg.norm(final["rays"], axis=-1), 1.0, atol=1e-5)
