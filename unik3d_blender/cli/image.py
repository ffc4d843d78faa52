"""`python -m unik3d_blender IMAGE -o OUT.blend [...]`: one photo → a .blend with the camera rig,
mesh and point cloud (plus the extra outputs of `EXTRAS`: PLY, glTF, compositing passes, the
scene as USD or Alembic, camera JSON and exports, ST-maps, a two-view Cycles preview, a
turntable movie, the raw prediction).

Runs with the bpy module; inference happens in the worker (`model/`), started from --python
(default: the managed runtime). Progress goes to stderr. Exit status as for every command line
of this project (`exits.py`): nothing is written on a refusal, since everything goes to
temporary names renamed only once all of it succeeded. A video input, wherever it stands among
the options, or --frames, goes to the video command (`video.py`); --install-runtime to
`runtime.py`.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass
from typing import Any, Callable, Sequence

from .. import choices
from ..camera.export import FORMATS
from ..errors import AddonError
from ..handoff.scene import FORMATS as SCENE_FORMATS
from . import exits
from .common import Parser, Progress, number, save_blend, start_blender
from .extras import Extra, Staging, add_options, check_path, check_targets, write_all


@dataclass
class Run:
    """What the extra outputs' writers get: the reconstruction, its scene and photo, and the
    progress line."""
    made: Any
    scene: Any
    image: str
    say: Callable[[str], None]
    up_axis: str | None = None


def _write_ply(run: Run, path: str) -> None:
    from ..geometry import export
    export.write_ply(path, run.made.get("points") or run.made.get("mesh"))


def _write_glb(run: Run, path: str) -> None:
    from ..geometry import export
    export.write_glb(path, run.made)


def _write_camera_json(run: Run, path: str) -> str:
    from ..camera.rig import write_camera_json
    return f"camera JSON exported (worst error {write_camera_json(run.made['camera'], path):.3f}°)"


def _write_movie_clip(run: Run, path: str) -> str:
    from ..camera.movie_clip import clip_for_camera
    return "movie clip: " + clip_for_camera(run.made["camera"], run.image)


def _write_export_camera(run: Run, path: str) -> str:
    from ..camera.export import export_camera
    export_camera(run.made["camera"], path, scene=run.scene, fmt=os.path.splitext(path)[1])
    return "camera exported"


def _write_stmaps(run: Run, folder: str) -> str:
    from ..camera.stmap_files import write_stmaps
    written = write_stmaps(run.made["camera"], folder)
    return f"ST-maps written: {', '.join(os.path.basename(w) for w in written)}"


def _write_scene(run: Run, path: str) -> str:
    from ..handoff.scene import export_scene
    notes = export_scene(path, run.made["collection"], scene=run.scene, up_axis=run.up_axis)
    return "scene exported" + "".join(f"; {n}" for n in notes)


def _render_preview(run: Run, path: str) -> None:
    from ..render import preview
    run.say("rendering preview")
    preview.render_views(path, run.made, scene=run.scene)


def _render_turntable(run: Run, path: str) -> None:
    from ..render import turntable
    run.say("rendering turntable")
    turntable.render_turntable(path, run.made, scene=run.scene)


_CAMERA, _GEOMETRY = ("camera",), ("mesh", "points")
# In the order they are written: everything that changes the scene (a Movie Clip, the ST-map
# pinhole on the camera) comes before the .blend is saved, so the file records it.
EXTRAS: tuple[Extra, ...] = (
    Extra("--camera-json", "also write the fitted camera as official UniK3D camera JSON", "camera JSON",
          (".json",), needs=(_CAMERA,), metavar="OUT.json", write=_write_camera_json),
    Extra("--movie-clip", "also make a Movie Clip of the photo whose tracking camera carries the lens "
                          "(the best of Blender's Polynomial, Divisions, Nuke and Brown models)",
          "Movie Clip", kind="flag", needs=(_CAMERA,), write=_write_movie_clip),
    Extra("--export-camera", "also export the rig camera: .fbx, .abc or .usd/.usda/.usdc (Blender's exporters)",
          "camera export", tuple(FORMATS), needs=(_CAMERA,), metavar="PATH", write=_write_export_camera),
    Extra("--stmap", "also write undistort/redistort ST-maps (EXR) to the fitted pinhole in DIR", "ST-map",
          kind="folder", needs=(_CAMERA,), metavar="DIR", write=_write_stmaps),
    Extra("--ply", "also write a PLY (points if made, else the mesh; world frame)", "PLY", (".ply",),
          needs=(_GEOMETRY,), write=_write_ply),
    Extra("--glb", "also write a binary glTF (camera-local, Y up)", "glTF", (".glb",), write=_write_glb),
    Extra("--passes", "also write compositing passes: one multi-channel EXR at the photo's size (RGBA, Z, "
                      "distance, P, N, confidence; worldToCamera / worldToNDC in the header)", "passes file",
          (".exr",), metavar="OUT.exr"),
    Extra("--export-scene", "also write the reconstruction as one scene: .usd/.usda/.usdc (camera, mesh with "
                            "the photo as texture, points) or .abc", "scene export", tuple(SCENE_FORMATS),
          metavar="PATH", write=_write_scene),
    Extra("--preview", "also render a small Cycles preview PNG: the photo's view beside a view from a camera "
                       "orbited round the reconstruction, which shows its depth", "preview", (".png",),
          needs=(_CAMERA, _GEOMETRY), metavar="PNG", write=_render_preview),
    Extra("--turntable", "also render a short orbit (48 frames, 320 pixels, Cycles) to an MP4 movie",
          "turntable", (".mp4",), needs=(_CAMERA, _GEOMETRY), metavar="MP4", write=_render_turntable),
    Extra("--prediction", "also keep the raw prediction .npz here", "prediction", (".npz",)),
)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="python -m unik3d_blender",
               description="Reconstruct one image with UniK3D into a .blend: camera rig, mesh, point cloud.")
    p.add_argument("image", nargs="+",
                   help="the photo (any format the worker's Pillow reads, EXIF orientation applied); "
                        "several photos, a folder or a quoted glob pattern make one collection per "
                        "photo (per-photo outputs such as --ply then name an existing folder)")
    p.add_argument("-o", "--output", required=True, help="the .blend to write")
    p.add_argument("--weights", default=None, help="weights file/folder or hub id (default: the bundled model)")
    p.add_argument("--camera", default=None, help='known camera as JSON {"name": ..., "params": [...]}')
    p.add_argument("--resolution-level", default="9", help="0..9, network resolution band (default 9)")
    p.add_argument("--outputs", default=",".join(choices.DEFAULT_OUTPUTS),
                   help=f"comma list of {', '.join(choices.values(choices.OUTPUTS))} (rays: a ray-fan wire object)")
    p.add_argument("--exact-rig", default="auto",
                   metavar="|".join(v.lower() for v in choices.values(choices.EXACT_RIG)),
                   help="the exact OSL camera (Cycles, Blender ≥ 4.5) that reproduces every predicted "
                        "ray: auto uses it when no parametric camera matches (default auto)")
    p.add_argument("--python", default=None,
                   help="interpreter with torch for the worker (default: the managed runtime)")
    p.add_argument("--runtime-dir", default=None, metavar="DIR",
                   help="the managed runtime's folder (default: the add-on's user folder)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or mps")
    p.add_argument("--precision", default="exact", metavar="|".join(choices.values(choices.PRECISION)),
                   help="exact (fp32, default) or fast: bf16 on CPUs with AMX / AVX-512-BF16, fp16 "
                        "on CUDA and MPS; runs exact, with a note, where the hardware lacks it")
    p.add_argument("--allow-network", action="store_true", help="allow downloading hub weights")
    p.add_argument("--mesh-step", type=number, default=None,
                   help="mesh vertex every N pixels (default: the finest step under 0.6 M vertices)")
    p.add_argument("--points-step", type=number, default=None,
                   help="one point every N pixels (default: the finest step under 1.1 M points)")
    p.add_argument("--max-stretch", type=number, default=None, help="depth-jump threshold (default 10)")
    p.add_argument("--from-prediction", default=None, metavar="P.npz|FOLDER",
                   help="build from this prediction file instead of running the network (keys: rays "
                        "H×W×3 unit OpenCV, distance H×W metres; optional confidence, image); a "
                        "folder holds <photo name>.npz for each photo, as --prediction FOLDER keeps them")
    p.add_argument("--align", default="level", metavar="|".join(choices.values(choices.ALIGN)),
                   help="floor: stand the rig on the floor found in the prediction (world Z = 0, camera "
                        "at its height); auto: floor when one is found, else level (default level)")
    p.add_argument("--scale", type=number, default=None, help="rescale the rig about the camera by this factor")
    add_options(p, EXTRAS)
    p.add_argument("--passes-half", action="store_true", help="write the passes as half floats (default float32)")
    p.add_argument("--up-axis", default=None, metavar="|".join(v.lower() for v in choices.values(choices.UP_AXIS)),
                   help="the world up of --passes and --export-scene: z as in Blender (default), y for "
                        "Maya, Houdini and Nuke (Alembic is always y)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    return p


def summary(made) -> str:
    parts = []
    if "mesh" in made:
        parts.append(f"mesh {len(made['mesh'].data.vertices):,} vertices")
    if "points" in made:
        cloud = made["points"]
        count = len(cloud.data.points if cloud.type == "POINTCLOUD" else cloud.data.vertices)
        parts.append(f"points {count:,}")
    if "camera" in made:
        cam = made["camera"]
        parts.append(f"camera {cam['unik3d_fit_kind']} (fit residual {cam['unik3d_fit_residual_deg']:.3f}°"
                     + (", exact OSL rig" if cam.get("unik3d_exact_rig") else "") + ")")
    if "rays" in made:
        parts.append("ray fan")
    return "built " + ", ".join(parts)


def _inputs(args: argparse.Namespace, image: str, options) -> dict[str, str | None]:
    """Every file this run reads, by the option that names it (no output may be one of them)."""
    weights = options.weights if options.weights and os.path.isfile(options.weights) else None
    return {"the image": image, "--from-prediction": prediction_path(args, image), "--camera": args.camera,
            "--weights": weights, "--python": args.python}


def prediction_path(args: argparse.Namespace, image: str) -> str | None:
    """The --from-prediction file: as given, or, for a folder (where a batch's --prediction
    FOLDER kept its files), the photo's own `<folder>/<photo name>.npz`."""
    if not args.from_prediction:
        return None
    path = os.path.abspath(os.path.expanduser(args.from_prediction))
    if os.path.isdir(path):
        from ..pipeline.photos import photo_stem
        path = os.path.join(path, photo_stem(image) + ".npz")
    return path


def prediction_checks(args: argparse.Namespace, options) -> Callable[[Any], None]:
    """The refusals that need the prediction (its size, its lens), run on it before the build:
    at once for --from-prediction, else when the network is done."""
    def check(pred) -> None:
        options.check_image_size(pred.height, pred.width)
        if args.stmap:
            from ..camera.stmap_files import check_prediction
            check_prediction(pred, options.exact_rig)
        if args.export_camera:
            from ..camera import export
            export.check_prediction(pred, options.exact_rig)

    return check


def make_options(args: argparse.Namespace):
    """The run's `ReconstructOptions`, checked (one line for a bad value)."""
    from ..pipeline.options import ReconstructOptions
    return ReconstructOptions(
        weights=args.weights, resolution_level=args.resolution_level, outputs=args.outputs,
        python=args.python, device=args.device, precision=args.precision,
        allow_network=args.allow_network, mesh_step=args.mesh_step, points_step=args.points_step,
        max_stretch=args.max_stretch, exact_rig=args.exact_rig, runtime_dir=args.runtime_dir,
        align=args.align, scale=args.scale, passes_half=args.passes_half,
        up_axis=args.up_axis or "Z")


def late_input_checks(args: argparse.Namespace, options, scene_target: str | None, photo: str | None):
    """The checks after the targets' and before Blender's: the scene export's target (its
    format and up axis), `photo`'s --from-prediction file (returned, loaded, or None; None
    for no `photo`: a batch from a folder loads each photo's own when its turn comes)."""
    if scene_target is not None:
        from ..handoff.scene import check_target as check_scene
        check_scene(scene_target, args.up_axis)
    if not args.from_prediction or photo is None:
        return None
    return load_checked_prediction(prediction_path(args, photo), options)


def load_checked_prediction(path: str, options):
    """A kept prediction file, read whole and checked (its values, and its size against the
    run's options): every refusal it can give, before any work."""
    from ..pipeline.prediction_file import load_prediction_file
    pred = load_prediction_file(path)
    options.check_image_size(pred.height, pred.width)
    return pred


def start_checked_blender(args: argparse.Namespace, options, scene_target: str | None):
    """Blender, and the refusals that need it (a movie without FFmpeg, a scene export of the
    points where this Blender cannot write them); returns the bpy module."""
    bpy = start_blender()
    if args.turntable and not bpy.app.build_options.codec_ffmpeg:
        raise AddonError("--turntable: this Blender was built without FFmpeg, so it cannot write movies")
    if scene_target is not None:
        from ..handoff.scene import check_points
        check_points(scene_target, "points" in options.outputs)
    return bpy


def run(args: argparse.Namespace) -> dict[str, str]:
    """One photo (`args.image`, a path)."""
    from .. import validate
    from ..pipeline.options import ReconstructOptions
    # Every cheap check before bpy, the worker or the scene.
    image = validate.check_image_path(args.image)
    camera = validate.load_camera_json(args.camera) if args.camera else None
    options = make_options(args)
    if args.passes_half and not args.passes:
        raise AddonError("--passes-half needs --passes OUT.exr")
    targets = check_targets(args, EXTRAS, options.outputs, _inputs(args, image, options),
                            {"output": check_path(args.output, "output", (".blend",))})
    from_prediction = late_input_checks(args, options, targets.get("export_scene"), image)
    progress = Progress(args.quiet)

    bpy = start_checked_blender(args, options, targets.get("export_scene"))
    from ..pipeline import reconstruct
    from ..worker import client
    scene = bpy.context.scene
    python = options.python or (None if from_prediction is not None else client.default_python(options.runtime_dir))
    staging = Staging(targets, folders={e.dest for e in EXTRAS if e.kind == "folder"})
    # The exact rig's ray map: a folder of this run's own (no clash with another run's map of the
    # same name), packed into the .blend; opening the file writes it next to the .blend again
    # (the add-on's load_post handler).
    ray_map_dir = tempfile.mkdtemp(prefix="unik3d_rays_")
    try:
        if from_prediction is not None:
            from ..pipeline.prediction_file import attach_image
            attach_image(from_prediction, image)
            if "prediction" in staging.tmp:
                from_prediction.save(staging.tmp["prediction"])
        made = reconstruct.reconstruct_image(
            image, camera=camera, scene=scene, progress=progress, prediction=from_prediction,
            check=prediction_checks(args, options),
            options=ReconstructOptions.make(options, python=python, ray_map_dir=ray_map_dir,
                                            keep_prediction=staging.tmp.get("prediction")
                                            if from_prediction is None else None,
                                            passes=staging.tmp.get("passes")))
        progress.release()
        progress.say(f"align: {made.align_note or 'level rig'}")
        progress.say(summary(made))
        write_all(Run(made, scene, image, progress.say, args.up_axis), EXTRAS, args, staging, progress.say)
        save_all(progress, staging, targets)
    finally:
        shutil.rmtree(ray_map_dir, ignore_errors=True)
        staging.discard()
    report(progress, targets, [made])
    return targets


def save_all(progress: Progress, staging: Staging, targets: dict[str, str]) -> None:
    """The .blend under its temporary name, then every output renamed into place."""
    progress.say("saving")
    save_blend(staging.tmp["output"], targets["output"])
    staging.commit()


def report(progress: Progress, targets: dict[str, str], made: Sequence[Any]) -> None:
    """The last lines of a run that succeeded: what it wrote, then the notes on what it ran."""
    from ..pipeline.reconstruct import demo_note
    for path in targets.values():
        progress.say(f"wrote {path}")
    # Notes after success only, so that a refusal stays one line; shown even with --quiet: the
    # result is not what a real checkpoint (or the precision asked for) gives.
    for note in dict.fromkeys(n for one in made for n in (demo_note(one), one.precision_note) if n):
        sys.stderr.write(f"unik3d: NOTE: {note}\n")


def main(argv: Sequence[str] | None = None) -> int:
    """The image command for one photo (`python -m unik3d_blender` sends several photos to
    batch.py, videos and the install elsewhere)."""
    parser = build_parser()
    args = parser.parse_intermixed_args(list(sys.argv[1:] if argv is None else argv))
    if len(args.image) > 1:
        parser.error("one photo here: several go through python -m unik3d_blender")
    args.image = args.image[0]
    return exits.run(lambda: run(args) and None, cleanup=stop_workers)


def stop_workers() -> None:
    from ..worker import client
    client.shutdown_all()


if __name__ == "__main__":
    exits.exit_quietly(main())
