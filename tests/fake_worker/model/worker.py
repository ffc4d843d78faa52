"""Fake `python -m model.worker` for tests: the real protocol, a synthetic prediction.

Behaviour is steered by the request contents (and FAKE_NO_TORCH in the environment):
image path containing "crash" → the process dies mid-request ("late-crash": after the "image"
event); "slow" → predict takes 60 s (after the "image" event);
"bad" → a one-line error reply; weights "missing" → load error. Every request is appended as
JSON to $FAKE_LOG when set. The prediction: pinhole rays (or the given rays .npy), distance
2 + col/W, the image from a .npy (else an 8×6 gradient). With "hold" it is kept for `sample`,
which writes the asked grids and full-size arrays as the real worker does (model/runner.py).
"""
import json
import os
import sys
import time

import numpy as np


def reply(msg):
    sys.stdout.write(json.dumps(msg) + "\n")
    sys.stdout.flush()


def predict(req):
    image = req["image"]
    if "crash" in image and "late-crash" not in image:
        sys.stderr.write("fake worker: Segmentation fault in the network\n")
        sys.stderr.flush()
        os._exit(139)
    if "bad" in image:
        return {"ok": False, "error": f"{image}: cannot identify image file"}
    if image.endswith(".npy"):
        img = np.load(image)
    else:
        u, v = np.meshgrid(np.arange(8), np.arange(6))
        img = np.stack([u * 30, v * 40, np.zeros_like(u)], -1).astype(np.uint8)
    h, w = img.shape[:2]
    if req.get("decoded"):
        np.save(req["decoded"], img)
        reply({"id": req["id"], "event": "image", "path": req["decoded"], "size": [w, h]})
    if "late-crash" in image:
        sys.stderr.write("fake worker: Segmentation fault in the network\n")
        sys.stderr.flush()
        os._exit(139)
    if "slow" in image:
        time.sleep(60)
    reply({"id": req["id"], "event": "progress", "stage": "network", "fraction": 0.5})
    if req.get("rays"):
        rays = np.load(req["rays"]).astype(np.float32)
        if rays.shape != (h, w, 3):
            return {"ok": False, "error": f"rays {rays.shape} do not match the image {(h, w)}"}
    else:
        uu, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        rays = np.stack([(uu - w / 2) / w, (vv - h / 2) / w, np.ones_like(uu)], -1)
    rays = (rays / np.linalg.norm(rays, axis=-1, keepdims=True)).astype(np.float32)
    dist = (2.0 + np.arange(w)[None, :] / w + 0 * np.arange(h)[:, None]).astype(np.float32)
    points = rays * dist[..., None]
    arrays = dict(points=points, rays=rays, depth=points[..., 2], distance=dist,
                  confidence=np.full((h, w), 0.25, np.float32),
                  intrinsics=np.array([1.0, 0.8, w / 2, h / 2], np.float32),
                  sh_coeffs=np.zeros((15, 3), np.float32), image=img, net_hw=np.array([h, w]))
    if req.get("out"):
        np.savez(req["out"], **arrays)
    reply({"id": req["id"], "event": "progress", "stage": "network", "fraction": 1.0})
    out = {"ok": True, "out": req.get("out"), "seconds": 0.01}
    if req.get("hold"):
        HELD[:] = [arrays]
        out.update(held=True, size=[w, h], valid=bool(np.isfinite(rays).all() and (dist > 0).all()))
    return out


HELD: list = []


def sample(req):
    if not HELD:
        return {"ok": False, "error": "sample: no prediction held"}
    arrays = HELD.pop()
    h, w = arrays["distance"].shape
    out = {"size": np.array([h, w]), "intrinsics": arrays["intrinsics"], "sh_coeffs": arrays["sh_coeffs"],
           "net_hw": arrays["net_hw"]}
    for k, grid in enumerate(req["grids"]):
        rows, cols = np.array(grid["rows"], np.int64), np.array(grid["cols"], np.int64)
        out[f"grid{k}_rows"], out[f"grid{k}_cols"] = rows, cols
        for key in grid["keys"]:
            out[f"grid{k}_{key}"] = arrays[key][rows[:, None], cols[None, :]]
    for key in req.get("full", []):
        out[key] = arrays[key]
    d = arrays["distance"]
    out["distance_stats"] = np.array([d.min(), d.max(), np.median(d) if req.get("median") else np.nan], np.float32)
    np.savez(req["out"], **out)
    return {"ok": True, "out": req["out"], "seconds": 0.01}


def main():
    log = os.environ.get("FAKE_LOG")
    loaded = False
    for line in sys.stdin:
        req = json.loads(line)
        if log:
            with open(log, "a") as f:
                f.write(json.dumps(req) + "\n")
        cmd = req.get("cmd")
        if cmd == "quit":
            return
        if cmd == "hello":
            if os.environ.get("FAKE_NO_TORCH"):
                out = {"ok": False, "error": f"torch is not installed for {sys.executable}"}
            else:
                out = {"ok": True, "python": sys.version.split()[0], "torch": "fake", "devices": ["cpu"],
                       "pid": os.getpid()}
        elif cmd == "load":
            if req.get("weights") and "missing" in req["weights"]:
                out = {"ok": False, "error": f"{req['weights']}: weights not found"}
            else:
                loaded = True
                out = {"ok": True, "arch": "vits", "weights": req.get("weights") or "/fake/default.safetensors",
                       "demo": False}
        elif cmd == "predict":
            out = predict(req) if loaded else {"ok": False, "error": "no weights loaded"}
        elif cmd == "sample":
            out = sample(req)
        else:
            out = {"ok": False, "error": f"unknown command {cmd!r}"}
        out["id"] = req.get("id")
        reply(out)


if __name__ == "__main__":
    main()
