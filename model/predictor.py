"""`load(...)` -> `Predictor`; `Predictor.predict(image, camera, rays, resolution_level)` runs the
official `infer` pipeline and returns numpy arrays at the input size."""
from __future__ import annotations

import copy
from typing import Any, Callable, Mapping

import numpy as np
import torch

from . import precision as _precision
from . import preprocess
from .config import Arch
from .errors import UniK3DError
from .images import load_image
from .network import UniK3D


def resolve_device(device: str | torch.device) -> torch.device:
    """A torch device that exists here, or a one-line UniK3DError."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise UniK3DError(f"device {device!r} is not a torch device (use cpu, cuda or mps)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise UniK3DError(f"device {device!r}: CUDA is not available to this torch build")
    if dev.type == "mps" and not (getattr(torch.backends, "mps", None)
                                  and torch.backends.mps.is_available()):
        raise UniK3DError(f"device {device!r}: MPS is not available on this machine")
    if dev.type not in ("cpu", "cuda", "mps"):
        raise UniK3DError(f"device {device!r} is not supported (use cpu, cuda or mps)")
    return dev


def build_network(state_dict: Mapping[str, torch.Tensor], arch: Arch,
                  device: torch.device | str = "cpu", source: str = "checkpoint") -> UniK3D:
    """UniK3D with the given weights, in eval mode. Built on the meta device and filled with
    `assign=True`, so no random init runs and the weights are not copied twice."""
    with torch.device("meta"):
        net = UniK3D(arch)
    tensors = {k: (v.float() if v.is_floating_point() else v).contiguous()
               for k, v in state_dict.items()}
    try:
        net.load_state_dict(tensors, strict=True, assign=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()
        detail = " ".join(line.strip() for line in first[1:3]) if len(first) > 1 else first[0]
        raise UniK3DError(f"{source}: weights do not fit the {arch.name} network ({detail})") from None
    net.pixel_decoder.level_embeds.requires_grad_(False)
    net = net.to(resolve_device(device)).eval()
    # The decoder convolutions run on channels-last activations; storing their weights that way
    # too saves a weight reorder on every call (same values, same state-dict names and shapes).
    net.pixel_decoder.radial_module.to(memory_format=torch.channels_last)
    return net


def _camera_rays(camera: Any, plan: preprocess.Plan) -> torch.Tensor:
    """Rays (3, H, W) of a known camera at the network size, the official way: the camera is
    cropped by minus the paddings (principal point moves with the padding) and scaled by the
    *unrounded* resize factor, while the image went to the 14-rounded size. The caller's camera
    is never modified (the official code mutates it)."""
    if isinstance(camera, Mapping):
        from .cameras import camera_from_json
        cam = camera_from_json(dict(camera))
    else:
        cam = copy.deepcopy(camera)
    left, right, top, bottom = plan.paddings
    cam = cam.crop(-left, -top, -right, -bottom)
    cam = cam.resize(plan.resize_factor)
    height, width = plan.net_hw
    rays = cam.get_rays(height, width)
    rays = torch.as_tensor(rays)
    if tuple(rays.shape) != (3, height, width):
        raise UniK3DError(f"camera: get_rays gave shape {tuple(rays.shape)}, expected (3, {height}, {width})")
    return rays.float()


def _user_rays(rays: Any, hw: tuple[int, int]) -> torch.Tensor:
    arr = np.asarray(rays)
    if arr.shape != (hw[0], hw[1], 3):
        raise UniK3DError(f"rays: shape {arr.shape} does not match the image, expected ({hw[0]}, {hw[1]}, 3)")
    if not np.issubdtype(arr.dtype, np.floating) or not np.isfinite(arr).all():
        raise UniK3DError("rays: expected finite float values (use 0 for pixels without a ray, "
                          "as the official padding does)")
    return torch.from_numpy(np.ascontiguousarray(arr, dtype=np.float32)).permute(2, 0, 1)


class Predictor:
    """A loaded network on one device. `predict` is the public entry point."""

    def __init__(self, net: UniK3D, device: torch.device, source: str = "", demo: bool = False,
                 precision: str | _precision.Plan = "exact") -> None:
        self.net = net
        self.arch: Arch = net.arch
        self.device = device
        self.source = source
        self.demo = demo
        # exact: fp32 on every device. fast: model/precision.py (bf16 / fp16 autocast where the
        # hardware has it; `precision_plan.note` says why when it fell back to exact).
        self.precision_plan = (precision if isinstance(precision, _precision.Plan)
                               else _precision.plan(device, precision))

    @property
    def precision(self) -> str:
        """The precision that really runs: "exact" or "fast"."""
        return self.precision_plan.effective

    def _autocast(self):
        return self.precision_plan.autocast()

    def run(self, rgb: torch.Tensor, plan: preprocess.Plan, gt_rays: torch.Tensor | None = None,
            intermediates: bool = False) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """Tensors in, tensors out: rgb uint8-valued (1, 3, H0, W0); gt_rays (1, 3, H, W) at the
        network size. Returns (input-size outputs, network-resolution outputs)."""
        with torch.inference_mode(), self._autocast():
            x = preprocess.prepare_image(rgb.to(self.device), plan)
            if gt_rays is not None:
                gt_rays = gt_rays.to(self.device, torch.float32)
            net_out = self.net.forward_net(x, gt_rays, intermediates=intermediates)
            return preprocess.postprocess(net_out, plan), net_out

    def predict(self, image: Any, camera: Any = None, rays: Any = None,
                resolution_level: int = 9) -> dict[str, np.ndarray]:
        """Points (H,W,3, OpenCV frame), rays (H,W,3), depth, distance, confidence (H,W) at the
        input size, plus intrinsics (hFoV, vFoV, cx, cy at the network size), sh_coeffs (15,3),
        the loaded image, net_hw, the network-resolution rays net_rays (Hn,Wn,3) and the paddings
        (left, right, top, bottom) the input got before the resize. A camera or ray map replaces the predicted rays."""
        img = load_image(image)
        h0, w0 = img.shape[:2]
        plan = preprocess.make_plan(h0, w0, resolution_level, self.arch.pixels_bounds,
                                    self.arch.ratio_bounds, self.arch.patch_size)
        rgb = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).unsqueeze(0)
        gt = None
        # As in the official code, camera rays win when both a camera and rays are given.
        if camera is not None:
            gt = _camera_rays(camera, plan).unsqueeze(0)
        elif rays is not None:
            with torch.inference_mode():
                gt = preprocess.prepare_rays(_user_rays(rays, (h0, w0)).unsqueeze(0).to(self.device), plan)
        out, net_out = self.run(rgb, plan, gt)
        return to_numpy(out, net_out, img, plan)


def to_numpy(out: Mapping[str, torch.Tensor], net_out: Mapping[str, torch.Tensor],
             img: np.ndarray, plan: preprocess.Plan) -> dict[str, np.ndarray]:
    def hwc(t: torch.Tensor) -> np.ndarray:
        return np.ascontiguousarray(t[0].permute(1, 2, 0).float().cpu().numpy())

    def hw(t: torch.Tensor) -> np.ndarray:
        return np.ascontiguousarray(t[0, 0].float().cpu().numpy())

    return {
        "points": hwc(out["points"]),
        "rays": hwc(out["rays"]),
        "depth": hw(out["depth"]),
        "distance": hw(out["distance"]),
        "confidence": hw(out["confidence"]),
        "intrinsics": net_out["intrinsics"][0].float().cpu().numpy(),
        "sh_coeffs": net_out["sh_coeffs"][0].float().cpu().numpy(),
        "image": img,
        "net_hw": np.array(plan.net_hw, dtype=np.int64),
        # The rays on the network grid and the paddings: with them the add-on reproduces the
        # full-size rays above exactly (bilinear, cropped, renormalised) from ~0.6 MP instead of
        # storing the photo's size (unik3d_blender/ray_grid.py).
        "net_rays": hwc(net_out["rays"]),
        "paddings": np.array(plan.paddings, dtype=np.int64),
    }


def from_state_dict(state_dict: Mapping[str, torch.Tensor], arch: Arch, device: str = "cpu",
                    source: str = "checkpoint", demo: bool = False,
                    precision: str = "exact") -> Predictor:
    dev = resolve_device(device)
    plan = _precision.plan(dev, precision)
    return Predictor(build_network(state_dict, arch, dev, source), dev, source, demo, plan)


def load(weights: Any = None, device: str = "cpu", allow_network: bool = False,
         progress: Callable | None = None, precision: str = "exact") -> Predictor:
    """Load a checkpoint (see model.weights) and return a Predictor on `device`.

    precision: "exact" (fp32, the default) or "fast" (model/precision.py); when the hardware
    cannot run fast, a one-line note goes to stderr and the predictor runs exact."""
    dev = resolve_device(device)
    plan = _precision.plan(dev, precision)   # checked before the weights are read
    from .weights import load_checkpoint
    ckpt = load_checkpoint(weights, allow_network=allow_network, progress=progress)
    _precision.report(plan.note)
    return Predictor(build_network(ckpt.state_dict, ckpt.arch, dev, ckpt.source), dev,
                     ckpt.source, bool(ckpt.demo), plan)
