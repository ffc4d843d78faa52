"""What of a prediction travels from the worker to the build: only the pixels the build reads.

A 12 MP prediction is ~430 MB of full-size arrays, of which a build at the default density
reads under a fifth (~77 MB): the mesh's and the cloud's grids, the rays next to the cloud's
points (their radius), the camera fit's two sub-grids, the ray fan's rays, the network ray map
(the exact rig) and three numbers of the whole distance map (the camera's clipping, the fan's
length). So the job asks the worker
to keep its prediction (`predict` with "hold"), then for those pixels (`sample`): the values at
them are the prediction's own, so the build is the one the full-size file gives, and what is
sent grows with the objects built, not with the photo.

`sample_request` lists them, from the same functions the consumers read them through
(`mesh.grid_pixels`, `points.cloud_pixels`, `camera_fit.sample_grids`, `ray_fan.fan_pixels`,
`prediction.fov_grids`), so the two cannot drift apart: a value read but not sent is an
AddonError naming it, never a silent difference. Full-size arrays are still sent where a
consumer needs every pixel: the floor fit's points and confidence (`align` floor or auto), the
photo when the worker could not hand over its decoded pixels, a grid of every pixel (step 1),
and everything when some pixel is invalid (then the build is an ordinary full-size one).
"""
from __future__ import annotations

import numpy as np

from ..camera import ray_fan
from ..camera.rig import RAY_FAN_SAMPLES
from ..geometry import mesh, points
from ..lens import camera_fit
from ..prediction import Prediction, SampledPrediction, fov_grids
from .build import grid_steps
from .options import ReconstructOptions

# Everything, for a prediction with invalid pixels (their masks need every pixel).
EVERYTHING = ("points", "rays", "distance", "depth", "confidence", "image")


def sample_request(height: int, width: int, options: ReconstructOptions, out: str, *,
                   have_image: bool, valid: bool = True) -> dict:
    """The worker's `sample` request for a build of a height × width prediction with `options`,
    written to `out`. `have_image`: the add-on has the decoded photo (the worker's "image"
    event), so it is not sent again; `valid`: the worker found every pixel valid."""
    if not valid:
        return {"cmd": "sample", "out": out, "grids": [], "full": list(EVERYTHING), "median": False}
    grids: dict[tuple[bytes, bytes], tuple[np.ndarray, np.ndarray, list[str]]] = {}

    def add(rows: np.ndarray, cols: np.ndarray, keys) -> None:
        rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
        if not (rows.size and cols.size):
            return
        entry = grids.setdefault((rows.tobytes(), cols.tobytes()), (rows, cols, []))
        entry[2].extend(k for k in keys if k not in entry[2])

    outputs = options.outputs
    mesh_step, points_step = grid_steps(options, height, width)
    if "mesh" in outputs:
        add(*mesh.grid_pixels(height, width, mesh_step), mesh.GRID_KEYS)
    if "points" in outputs:
        for rows, cols, keys in points.cloud_pixels(height, width, points_step):
            add(rows, cols, keys)
    if "camera" in outputs:
        for rows, cols in camera_fit.sample_grids(height, width) + fov_grids(height, width):
            add(rows, cols, ("rays",))
    if "rays" in outputs:
        add(*ray_fan.fan_pixels(height, width, RAY_FAN_SAMPLES), ("rays",))
    full = ["points", "confidence"] if options.align != "level" else []
    # A grid of every pixel (step 1) travels as full-size arrays, which then serve every other
    # grid of those keys too.
    every = (np.arange(height, dtype=np.int64).tobytes(), np.arange(width, dtype=np.int64).tobytes())
    if every in grids:
        full += [k for k in grids.pop(every)[2] if k not in full]
    if not have_image:
        full.append("image")
    listed = [(r, c, [k for k in keys if k not in full]) for r, c, keys in grids.values()]
    return {"cmd": "sample", "out": out, "full": full, "median": "rays" in outputs,
            "grids": [{"rows": r.tolist(), "cols": c.tolist(), "keys": k} for r, c, k in listed if k]}


def load_sample(path: str, request: dict, *, image: np.ndarray | None = None,
                source: str = "") -> Prediction | SampledPrediction:
    """The prediction a `sample` reply wrote to `path` for `request`: a `SampledPrediction`,
    or, when everything was asked for (invalid pixels), an ordinary `Prediction`."""
    if set(request.get("full", ())) >= set(EVERYTHING):
        pred = Prediction.load(path)
        pred.source = source or pred.source
        return pred
    return SampledPrediction.load(path, image=image, source=source)
