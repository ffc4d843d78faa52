"""`python -m unik3d_blender --farm-bundle DIR VIDEO [shot options] -o OUT.blend`: write the shot as
a render-farm job instead of running it — an Open Job Description bundle (farm/bundle.py) that
AWS Deadline Cloud submits and `openjd run` runs: Infer tasks (`python -m model frames`, no
Blender) into the predictions folder, then a Build task (`--from-predictions`) making OUT.blend.

The options are the shot's own (checked as for a run, before anything is written), plus:
    --chunk-size N            frames per Infer task (default 10; Deadline's largest is 150)
    --no-task-chunking        a plain INT range-step instead of OpenJD's TASK_CHUNKING extension
    --python P / --runtime-dir DIR   the interpreter with torch on the Infer nodes (default: the one
                              this machine's runs use)
    --farm-blender EXE        Blender on the Build node
    --farm-blender-python PY  or a Python with the bpy module there (default: what runs this
                              command: Blender's executable, or this Python with bpy)
    --farm-extension-dir DIR  a shared installation of the extension (default: a copy in DIR)
    --cache DIR               the predictions folder (default <folder of -o>/<video name>_unik3d/predictions)
"""
from __future__ import annotations

import argparse
import os
import shlex
import sys
from pathlib import Path

from ..errors import AddonError
from ..farm import bundle
from ..farm import frames as farm_frames
from .common import number

FARM_ONLY = (("chunk_size", "--chunk-size"), ("no_task_chunking", "--no-task-chunking"),
             ("farm_blender", "--farm-blender"), ("farm_blender_python", "--farm-blender-python"),
             ("farm_extension_dir", "--farm-extension-dir"))


def add_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--farm-bundle", metavar="DIR",
                   help="write the shot as a render-farm job (an Open Job Description bundle: "
                        "deadline bundle submit DIR, or openjd run) instead of running it")
    p.add_argument("--chunk-size", type=number, default=None, metavar="N",
                   help="with --farm-bundle: frames per Infer task (default 10, at most 150)")
    p.add_argument("--no-task-chunking", action="store_true",
                   help="with --farm-bundle: cut the Infer tasks with a plain range-step instead of "
                        "OpenJD's TASK_CHUNKING extension")
    p.add_argument("--farm-blender", metavar="EXE",
                   help="with --farm-bundle: Blender on the Build node (default: this Blender, or this "
                        "Python with bpy)")
    p.add_argument("--farm-blender-python", metavar="PY",
                   help="with --farm-bundle: a Python with the bpy module on the Build node (default: this one)")
    p.add_argument("--farm-extension-dir", metavar="DIR",
                   help="with --farm-bundle: a shared installation of this extension for the nodes "
                        "(default: a copy inside the bundle)")


def refuse_without_bundle(args) -> None:
    """A farm option on a run that writes no farm job does nothing: say so instead."""
    for key, flag in FARM_ONLY:
        if getattr(args, key) not in (None, False):
            raise AddonError(f"{flag} needs --farm-bundle DIR")


def _runtime_python(args) -> str:
    if args.python:
        return args.python
    if args.runtime_dir:
        from ..worker.runtime import environment
        return str(environment.env_python(args.runtime_dir))
    from ..worker import client
    return client.default_python(None)


def _check_scene(args, options) -> None:
    """The tracked .blend, its camera and its clip, as the Build step will need them."""
    if args.open is None:
        if args.along_camera or args.scale_solve:
            raise AddonError(f"{'--along-camera' if args.along_camera else '--scale-solve'} needs "
                             "--open TRACKED.blend (the file that has it)")
        return
    if not os.path.isfile(args.open):
        raise AddonError(f"--open {args.open}: .blend file not found")
    import bpy

    from ..video.along import check_camera
    bpy.ops.wm.open_mainfile(filepath=os.path.abspath(args.open))
    check_camera(bpy.context.scene, options.along_camera)
    if args.scale_solve and bpy.data.movieclips.get(args.scale_solve) is None:
        raise AddonError(f"--scale-solve {args.scale_solve!r}: no movie clip of that name in {args.open}")


def _frames(args, video: str, step: int) -> tuple[list[int], int]:
    from ..video.reconstruct import movie_frames
    count = movie_frames(video)
    if args.frames:
        frames, step = farm_frames.shot_frames(args.frames, args.step)
    elif count:
        frames = list(range(1, count + 1, step))
    else:
        raise AddonError(f"{video}: cannot tell the clip's length; give the frames (--frames A-B)")
    if count and frames[-1] > count:
        raise AddonError(f"{video}: frames {frames[0]}-{frames[-1]} are outside the clip (it has "
                         f"{count} frames, 1-{count})")
    return frames, step


def check_args(args) -> None:
    """What --farm-bundle cannot go with, and the files it needs."""
    if args.from_predictions or args.combine:
        raise AddonError(f"--farm-bundle writes a job that predicts the frames; not with "
                         f"{'--from-predictions' if args.from_predictions else '--combine'}")
    handoff = [flag for flag, value in (("--passes", args.passes), ("--export-scene", args.export_scene))
               if value]
    if handoff:
        raise AddonError(f"{handoff[0]}: a farm job does not write it; once the job is done, run "
                         f"python -m unik3d_blender VIDEO --from-predictions <its predictions folder> "
                         f"{handoff[0]} ... -o OUT.blend")
    if not args.video:
        raise AddonError("--farm-bundle needs the video file")
    if not os.path.isfile(args.video):
        raise AddonError(f"{args.video}: video file not found")
    if not os.path.abspath(args.output).lower().endswith(".blend"):
        raise AddonError(f"{os.path.abspath(args.output)}: the output must end in .blend")
    size = args.chunk_size
    if size is not None and (isinstance(size, bool) or not isinstance(size, int)):
        raise AddonError(f"--chunk-size {size!r}: expected a whole number of frames")


def write_job(args, argv: list[str], options, say) -> int:
    """Write the bundle for these (checked) shot options; `say` prints a progress line."""
    video = os.path.abspath(args.video)
    out = os.path.abspath(os.path.expanduser(args.output))
    folder = bundle.check_folder(args.farm_bundle)
    try:
        import bpy  # Blender's movie reader counts the frames; the tracked file is opened
    except ImportError:
        raise AddonError("bpy is not available: run with Blender's Python or install the bpy module") from None
    _check_scene(args, options)
    frames, step = _frames(args, video, options.step)
    if args.farm_blender and args.farm_blender_python:
        raise AddonError("--farm-blender and --farm-blender-python: choose one")
    # By default the Build runs as this process does: in Blender's executable when this is
    # Blender, else in this Python with the bpy module.
    blender = args.farm_blender or (None if args.farm_blender_python else (bpy.app.binary_path or None))
    cache = args.cache or str(Path(out).parent / f"{Path(video).stem}_unik3d" / "predictions")
    shot = bundle.FarmShot(
        video=video, frames=frames, step=step, output=out, cache_dir=os.path.abspath(cache),
        runtime_python=_runtime_python(args),
        chunk_size=10 if args.chunk_size is None else args.chunk_size,
        weights=(os.path.abspath(options.weights) if options.weights and os.path.exists(options.weights)
                 else options.weights),
        allow_network=options.allow_network, resolution_level=options.resolution_level,
        precision=options.precision, device=options.device, lock_lens=options.lock_lens,
        lens_samples=options.lens_samples,
        blender=blender, blender_python=None if blender else (args.farm_blender_python or sys.executable),
        extension_dir=args.farm_extension_dir, task_chunking=not args.no_task_chunking,
        stabilise=options.stabilise, outputs=options.outputs,
        max_vertices=options.max_vertices if args.max_vertices is not None else None,
        open_blend=os.path.abspath(args.open) if args.open else None, along_camera=options.along_camera,
        scale_solve=args.scale_solve, fuse=args.fuse, fuse_voxel=args.fuse_voxel,
        fuse_ply=os.path.abspath(args.fuse_ply) if args.fuse_ply else None, fuse_mesh=args.fuse_mesh,
        fuse_mesh_voxel=args.fuse_mesh_voxel,
        command=shlex.join(["python", "-m", "unik3d_blender", *argv]))
    template = bundle.write_bundle(folder, shot)
    tasks = -(-len(frames) // shot.chunk_size)
    say(f"farm job for {len(frames)} frames ({farm_frames.format_shot(frames, step)}) → {folder}: "
        f"{'a Lens task, ' if shot.lock_lens else ''}{tasks} Infer task{'s' * (tasks != 1)} of up to "
        f"{shot.chunk_size} frames, then Build → {out}")
    say(f"submit: deadline bundle submit {shlex.quote(str(folder))}; run here: openjd run "
        f"{shlex.quote(str(template))} -p {shlex.quote('file://' + str(folder / 'openjd_parameters.yaml'))} "
        "--step Build --run-dependencies")
    return 0
