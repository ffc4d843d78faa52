"""Headless video reconstruction (farm friendly), reached through `python -m unik3d_blender`.

    python -m unik3d_blender VIDEO --frames A-B [--step S] [--lock-lens] [--lens-frames A-B]
        [--weights W] [--resolution-level L] [--python P] [--cache DIR]
        [--open TRACKED.blend --along-camera NAME --scale-solve CLIP]
        [--stabilise off|scale|scale+lens]
        [--fuse EVERY [--fuse-voxel M] [--fuse-ply F.ply] [--fuse-mesh [--fuse-mesh-voxel M]]]
        [--passes DIR [--passes-half]] [--export-scene OUT.usd|.usda|.usdc|.abc] [--up-axis z|y]
        -o SHOT.blend
    python -m unik3d_blender VIDEO --from-predictions DIR [--frames SPEC] [shot options] -o SHOT.blend
    python -m unik3d_blender --farm-bundle DIR VIDEO [--frames SPEC] [--chunk-size N] [shot options]
        [--python P | --runtime-dir DIR] -o SHOT.blend          (cli/farm.py)
    python -m unik3d_blender --combine CACHE_DIR [--open TRACKED.blend --along-camera NAME]
        [--fuse EVERY ...] -o SHOT.blend

Frame N is the N-th frame of the video (1-based, as Blender numbers a strip placed at frame 1)
and the animation is keyed on the same frame numbers. The cache folder defaults to
`<folder of -o>/<video name>_unik3d`, so chunks of one shot rendered on different machines into
the same folder (e.g. `--frames 1-50 -o a.blend`, `--frames 51-100 -o b.blend`) sit side by side;
`--combine` joins them into one shot. Each chunk's .blend also plays on its own. With
`--lock-lens`, give every chunk the whole shot as `--lens-frames` so they lock the same lens.
Running the same command again resumes from the first missing frame. `--frames` takes what farm
engines write (farm/frames.py): `1-44`, `3-3`, `1-129:2`, and comma lists that join into one run
(`1-44,45-87`). `--from-predictions DIR` builds the shot from per-frame prediction files made
elsewhere (a farm's Infer tasks, another tool) instead of running the network (docs/FARM.md).
Bad input: one line on stderr, exit status 2, no output file. Ctrl-C (exit 130) writes no .blend
and keeps the frames done in the cache: the same command resumes from them.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from .. import choices
from ..errors import AddonError
from ..farm import frames as farm_frames
from ..video.options import SHOT_OUTPUTS, ShotOptions
from . import exits
from .common import Parser, number, save_blend, start_blender
from .extras import Staging, check_path, check_targets

MOVIE_EXTENSIONS = {".mp4", ".mov", ".mkv", ".avi", ".webm", ".m4v", ".mxf", ".mpg", ".mpeg",
                    ".ogv", ".flv", ".wmv", ".mts", ".m2ts", ".ts", ".dv", ".y4m"}


def wants_video(argv: list[str], image_parser: argparse.ArgumentParser | None = None) -> bool:
    """True when these arguments ask for the video pipeline: --frames or --combine, or an input
    (the first positional argument, wherever it stands) that is a movie file. Option values are
    skipped by what the image and video parsers know takes one, so `-o shot.blend clip.mp4` and
    `--turntable orbit.mp4 photo.jpg` go where their input says."""
    flags = ("--frames", "--combine", "--from-predictions", "--farm-bundle")
    if any(a in flags or a.startswith(tuple(f + "=" for f in flags)) for a in argv):
        return True
    parsers = [build_parser()] + ([image_parser] if image_parser is not None else [])
    # argparse has no public list of a parser's options; _actions is the long-standing one.
    takes_value = {opt for parser in parsers for action in parser._actions
                   if action.nargs != 0 for opt in action.option_strings}
    skip_next = False
    for arg in argv:
        if skip_next:
            skip_next = False
        elif arg.startswith("-") and arg != "-":
            skip_next = "=" not in arg and arg in takes_value
        else:
            return Path(arg).suffix.lower() in MOVIE_EXTENSIONS
    return False


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="python -m unik3d_blender", description="UniK3D: video → animated 3D shot")
    p.add_argument("video", nargs="?", help="movie file")
    p.add_argument("--frames", help="video frames (1-based; default all): A-B, A-B:STEP, or comma "
                                    "lists joining into one run (1-44,45-87)")
    p.add_argument("--step", type=number, default=None, help="every S-th frame (default 1, or the "
                                                             "step of --frames A-B:S)")
    p.add_argument("--lock-lens", action="store_true", help="one lens for the whole range")
    p.add_argument("--lens-frames", help="A-B: frames to estimate the locked lens from "
                                         "(default --frames; give the whole shot to every chunk)")
    p.add_argument("--lens-samples", type=number, default=5,
                   help="how many frames the locked lens is estimated from (default 5)")
    p.add_argument("--weights", help="checkpoint file or folder (default: the bundled one)")
    p.add_argument("--resolution-level", type=number, default=9, metavar="L",
                   help="network input size 0-9 (default 9)")
    p.add_argument("--python", help="interpreter with torch for the worker (default: the managed runtime)")
    p.add_argument("--runtime-dir", metavar="DIR",
                   help="the managed runtime's folder (default: the add-on's user folder)")
    p.add_argument("--device", default="cpu", help="cpu (default), cuda, cuda:N or mps")
    p.add_argument("--precision", default="exact", metavar="|".join(choices.values(choices.PRECISION)),
                   help="exact (fp32, default) or fast (bf16 / fp16 where the hardware has it)")
    p.add_argument("--from-predictions", metavar="DIR",
                   help="build the shot from this folder of per-frame predictions (frame_NNNNNN.npz: "
                        "the worker's points, or rays + distance; docs/FARM.md) instead of the network")
    p.add_argument("--outputs", default=",".join(SHOT_OUTPUTS), help=f"comma list of {', '.join(SHOT_OUTPUTS)}")
    p.add_argument("--max-vertices", type=number, default=None, help="grid size per frame")
    p.add_argument("--cache", help="cache folder (default <folder of -o>/<video name>_unik3d)")
    p.add_argument("--combine", metavar="CACHE_DIR", help="join finished chunks into one shot")
    p.add_argument("--open", metavar="BLEND", help="start from this .blend (e.g. the one with the "
                                               "tracked camera) instead of an empty file")
    p.add_argument("--along-camera", metavar="NAME",
                   help="follow this animated camera (in --open's file): geometry in world space")
    p.add_argument("--scale-solve", metavar="CLIP",
                   help="after reconstructing, scale this Movie Clip's camera solve (in --open's "
                        "file) to metres from the shot's distances")
    p.add_argument("--stabilise", default="off", metavar="|".join(choices.values(choices.STABILISE)),
                   help="scale: align each frame's distance scale to its neighbours; scale+lens: "
                        "also smooth the per-frame lens")
    p.add_argument("--fuse", type=int, metavar="EVERY", default=None,
                   help="then fuse every EVERY-th frame into one world-space cloud (Fuse Shot)")
    p.add_argument("--fuse-voxel", type=float, default=None, metavar="M",
                   help="the fused cloud's voxel in metres (default 0.02)")
    p.add_argument("--fuse-ply", metavar="PLY", help="also write the fused cloud here")
    p.add_argument("--fuse-mesh", action="store_true",
                   help="also a mesh of the fused surface (a static set)")
    p.add_argument("--fuse-mesh-voxel", type=float, default=None, metavar="M",
                   help="the mesh's voxel in metres (default: from the spacing of the rays)")
    p.add_argument("--passes", metavar="DIR", help="also write compositing passes: one EXR per frame "
                                                   "(NAME.####.exr, numbered as the plate) into DIR")
    p.add_argument("--passes-half", action="store_true", help="write the passes as half floats (default float32)")
    p.add_argument("--export-scene", metavar="PATH",
                   help="also write the shot as one scene: .usd/.usda/.usdc or .abc (animated camera, the "
                        "mesh baked per frame, the fused cloud and mesh)")
    p.add_argument("--up-axis", default=None, metavar="z|y",
                   help="the world up of --passes and --export-scene: z as in Blender (default), y for "
                        "Maya, Houdini and Nuke (Alembic is always y)")
    from . import farm
    farm.add_options(p)
    p.add_argument("-o", "--output", required=True, help="the .blend to write")
    return p


def check_fuse(args) -> None:
    """A fuse option that cannot work is refused before anything runs."""
    used = [name for name, value in (("--fuse-voxel", args.fuse_voxel), ("--fuse-ply", args.fuse_ply),
                                     ("--fuse-mesh", args.fuse_mesh or None),
                                     ("--fuse-mesh-voxel", args.fuse_mesh_voxel)) if value is not None]
    if args.fuse is None:
        if used:
            raise AddonError(f"{used[0]} needs --fuse EVERY")
        return
    from ..video import shot_cloud
    shot_cloud.check_options(args.fuse, args.fuse_voxel if args.fuse_voxel is not None
                             else shot_cloud.DEFAULT_VOXEL, args.fuse_mesh_voxel, args.fuse_ply)


def _fuse(args, meta_path, scene, ply_path: str | None) -> None:
    from ..video import shot_cloud
    out = shot_cloud.fuse_shot(meta_path, scene, every=args.fuse,
                               voxel=args.fuse_voxel or shot_cloud.DEFAULT_VOXEL,
                               ply_path=ply_path, mesh=args.fuse_mesh, mesh_voxel=args.fuse_mesh_voxel)
    mesh = (f", a mesh of {len(out['mesh'].data.polygons)} faces at {out['mesh_voxel']:.3f} m"
            if out["mesh"] is not None else "")
    say(f"fused {out['frames']} frames into {out['points']} points "
        f"({out['dropped']} voxels dropped as inconsistent){mesh}" + (f"; {args.fuse_ply}" if args.fuse_ply else ""))


def say(message: str) -> None:
    # One write per line: a Ctrl-C between a line and its newline would join the next one to it.
    sys.stderr.write(f"unik3d video: {message}\n")
    sys.stderr.flush()


def _progress(start: float):
    state = {"last": 0}

    def report(job) -> None:
        if job.done == state["last"]:
            return
        state["last"] = job.done
        elapsed = time.perf_counter() - start
        eta = job.eta_seconds(elapsed, job.done - state.setdefault("first", job.done - 1))
        left = f", {eta:.0f} s left" if eta is not None else ""
        say(f"frame {job.video_frames[job.done - 1]} ({job.done}/{job.total}){left}")

    return report


def _setup_scene(scene, objects: dict, first: int, last: int, width: int, height: int,
                 fps: float, video: str | None) -> None:
    """Timeline, render size, active camera, and the plate in the Sequencer (at frame 1)."""
    scene.frame_start, scene.frame_end = int(first), int(last)
    scene.frame_current = int(first)
    scene.render.resolution_x, scene.render.resolution_y = int(width), int(height)
    scene.render.resolution_percentage = 100
    if fps and fps > 0:
        scene.render.fps = max(1, int(round(fps)))
        scene.render.fps_base = scene.render.fps / fps
    if objects.get("camera") is not None:
        scene.camera = objects["camera"]
    if video:
        editor = scene.sequence_editor_create()
        coll = getattr(editor, "strips", None)
        if coll is None:  # Blender 4.2
            coll = editor.sequences
        strip = coll.new_movie(Path(video).stem, video, 1, 1)
        strip.mute = False


# The network's options: what a run from predictions has no use for (they were made already).
NETWORK_OPTIONS = ("--weights", "--resolution-level", "--python", "--runtime-dir", "--device", "--precision",
                   "--lock-lens", "--lens-frames", "--lens-samples")


def network_options_given(args) -> list[str]:
    """The network's options set to something else than their defaults."""
    parser = build_parser()
    return [flag for flag in NETWORK_OPTIONS
            if getattr(args, flag[2:].replace("-", "_")) != parser.get_default(flag[2:].replace("-", "_"))]


def shot_frames(args) -> tuple[list[int] | None, int]:
    """The frames `--frames` gives (None: the whole clip) and the shot's step."""
    if args.frames:
        return farm_frames.shot_frames(args.frames, args.step)
    return None, 1 if args.step is None else args.step


def _options(args, step: int) -> ShotOptions:
    options = ShotOptions(
        weights=args.weights, resolution_level=args.resolution_level, outputs=args.outputs,
        python=args.python, runtime_dir=args.runtime_dir, device=args.device, precision=args.precision,
        step=step, lock_lens=args.lock_lens, lens_samples=args.lens_samples,
        max_vertices=args.max_vertices, cache_dir=args.cache, along_camera=args.along_camera,
        stabilise=args.stabilise, passes_half=args.passes_half, up_axis=args.up_axis or "Z")
    if args.lens_frames:
        lens, _ = farm_frames.shot_frames(args.lens_frames, options.step, "--lens-frames")
        options = ShotOptions.make(options, lens_frames=lens)
    return options


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    inputs = [a for a in rest if not a.startswith("-")]
    if inputs and args.video:
        # Several inputs with --frames / --combine: argparse would only say "unrecognized".
        parser.error(f"the video command takes one movie or still; {args.video} and {inputs[0]} were given "
                     "(several photos are reconstructed without --frames or --combine)")
    if rest:
        parser.error(f"unrecognized arguments: {' '.join(rest)}")

    def cleanup() -> None:
        from ..worker import client
        client.shutdown_all()

    if args.farm_bundle:
        return exits.run(lambda: _farm_job(args, argv))
    return exits.run(lambda: _main(args), cleanup=cleanup)


def _handoff_targets(args) -> dict[str, str]:
    """The passes folder and the scene export, checked before anything runs."""
    from .. import validate
    out = {}
    if args.passes_half and not args.passes:
        raise AddonError("--passes-half needs --passes DIR")
    if args.passes:
        if args.combine:
            raise AddonError("--passes: write the passes with each chunk's run (the combined cache "
                             "keeps no full-resolution frames)")
        out["passes"] = validate.check_output_folder(args.passes, "passes")
    if args.export_scene:
        from ..handoff.scene import check_target
        out["export_scene"] = check_target(args.export_scene, args.up_axis)[0]
    return out


def _export_scene(args, staging: Staging, objects: dict, scene, first: int, last: int) -> None:
    if "export_scene" not in staging.tmp:
        return
    from ..handoff.scene import export_scene
    notes = export_scene(staging.tmp["export_scene"], objects["collection"], scene=scene,
                         up_axis=args.up_axis, frame_range=(first, last))
    say("scene exported" + "".join(f"; {n}" for n in notes))


def _farm_job(args, argv: list[str]) -> int:
    """--farm-bundle: the shot's options checked as for a run, then the job written."""
    from . import farm
    farm.check_args(args)
    _, step = shot_frames(args)
    options = _options(args, step)
    check_fuse(args)
    return farm.write_job(args, argv, options, say)


def _main(args) -> int:
    from .. import validate
    from . import farm
    farm.refuse_without_bundle(args)
    if args.from_predictions:
        given = network_options_given(args)
        if given:
            raise AddonError(f"{given[0]}: not used with --from-predictions (the predictions are made; "
                             "their settings come with them)")
        if args.combine:
            raise AddonError("--from-predictions and --combine: choose one")
    frames, step = shot_frames(args)
    out = check_path(args.output, "output", (".blend",), missing_folder=bool(args.from_predictions))
    options = _options(args, step)
    check_fuse(args)
    weights = options.weights if options.weights and os.path.isfile(options.weights) else None
    inputs = {"the video": args.video, "--open": args.open, "--weights": weights, "--python": args.python}
    main, names = {"output": out}, {}
    if args.fuse_ply:
        main["fuse_ply"] = check_path(args.fuse_ply, "fused cloud PLY", (".ply",))
        names["fuse_ply"] = "--fuse-ply"
    main.update(_handoff_targets(args))
    names.update({"passes": "--passes", "export_scene": "--export-scene"})
    targets = check_targets(args, (), (), inputs, main, names)
    if not args.combine and not args.video:
        raise AddonError("give a video file (or --combine CACHE_DIR)")
    if args.combine and not Path(args.combine).is_dir():
        raise AddonError(f"{args.combine}: cache folder not found")
    opened = validate.check_blend_file(args.open, "--open") if args.open else None
    start_blender(opened)
    if "export_scene" in targets:
        from ..handoff.scene import check_points
        check_points(targets["export_scene"], "points" in options.outputs or args.fuse is not None)
    staging = Staging(targets, folders={"passes"})
    if "passes" in staging.tmp:
        options = ShotOptions.make(options, passes=staging.tmp["passes"])
    try:
        code = _combine(args, options, staging) if args.combine else _run(args, options, staging, frames)
    finally:
        staging.discard()
    return code


def _from_predictions(args, options: ShotOptions, frames: list[int] | None, video: Path):
    """(options, runner, frames) for a shot built from a folder of per-frame predictions: every
    wanted file checked before anything is built (farm/predictions.py)."""
    from ..farm import predictions
    from ..video.reconstruct import movie_fps
    folder = Path(args.from_predictions).expanduser().absolute()
    if not folder.is_dir():
        raise AddonError(f"{folder}: predictions folder not found")
    if frames is None:
        present = predictions.available(folder)
        if not present:
            raise AddonError(f"{folder}: no frame_NNNNNN.npz files in this folder")
        frames, step = farm_frames.shot_frames(farm_frames.format_frames(present), None,
                                               f"the frames in {folder}")
        options = ShotOptions.make(options, step=step)
    found = predictions.scan(folder, frames)
    level = (found.record or {}).get("resolution_level")
    options = ShotOptions.make(options, lock_lens=found.lock_lens, model_key=found.model_key(),
                               **({"resolution_level": level} if isinstance(level, int) else {}))
    fps = found.fps or movie_fps(str(video))
    return options, predictions.runner(found, fps), frames


def _run(args, options: ShotOptions, staging: Staging, frames: list[int] | None) -> int:
    import bpy

    from ..video import reconstruct_video
    from ..video.shot import Cancelled

    video = Path(args.video).resolve()
    if not video.exists():
        raise AddonError(f"{args.video}: video file not found")
    if video.is_dir():
        raise AddonError(f"{args.video}: is a folder, not a video file")
    runner = None
    if args.from_predictions:
        options, runner, frames = _from_predictions(args, options, frames, video)
    out = Path(staging.targets["output"])
    if options.cache_dir is None:
        options = ShotOptions.make(options, cache_dir=str(out.parent / f"{video.stem}_unik3d"))
    cache_dir = Path(options.cache_dir)
    tidy = _CacheTidy(cache_dir)
    scene = bpy.context.scene
    clip = None
    if args.scale_solve:
        clip = bpy.data.movieclips.get(args.scale_solve)
        if clip is None:
            raise AddonError(f"--scale-solve {args.scale_solve!r}: no movie clip of that name")
    staging.make_folders()   # the farm's output folder, once everything is checked
    start = time.perf_counter()
    holder: dict = {}
    try:
        summary = reconstruct_video(str(video), frames, scene=scene, blend_dir=None, runner=runner,
                                    on_progress=_progress(start), job_out=holder, options=options)
    except (KeyboardInterrupt, Cancelled):
        job = holder.get("job")
        tidy.after_failure(job.done if job is not None else 0)
        raise _interrupted(job, cache_dir) from None
    except BaseException:
        job = holder.get("job")
        tidy.after_failure(job.done if job is not None else 0)
        raise
    tidy.after_failure(summary["done"])   # the worker's emptied work folder
    job = holder["job"]
    try:
        return _finish(args, job, summary, scene, clip, staging, video, out)
    except KeyboardInterrupt:
        if exits.interrupted_after_writing():
            raise
        raise _interrupted(job, cache_dir) from None


def _interrupted(job, cache_dir: Path) -> exits.Interrupted:
    """Ctrl-C during a shot: no .blend, and the frames done stay in the cache for a resume."""
    done = job.done if job is not None else 0
    total = f" of {job.total}" if job is not None else ""
    frames = f"{done}{total} frame" + ("" if (job.total if job is not None else done) == 1 else "s")
    kept = (f"; the frames done are kept in {cache_dir}: run the same command again to resume"
            if done else "")
    return exits.Interrupted(f"interrupted after {frames}; nothing written{kept}")


def _finish(args, job, summary: dict, scene, clip, staging: Staging, video: Path, out: Path) -> int:
    """The shot's scene (scale solve, fusion, timeline, plate), saved and put in place."""
    from ..video.shot import lens_note
    objects = summary["objects"]
    if not objects:
        raise AddonError("no frames were reconstructed")
    if clip is not None:
        from ..video.clip_scale import scale_solve
        say(scale_solve(clip, scene, summary["meta"])["message"])
    if args.fuse:
        _fuse(args, summary["meta"], scene, staging.tmp.get("fuse_ply"))
    fps = (job.last_reply or {}).get("video", {}).get("fps") or job.source.fps
    _setup_scene(scene, objects, job.timeline[0], job.timeline[-1], job.grid.width, job.grid.height,
                 fps, str(video))
    _export_scene(args, staging, objects, scene, job.timeline[0], job.timeline[-1])
    if summary.get("passes"):
        say(f"passes: {len(summary['passes'])} frames → {staging.targets['passes']}")
    save_blend(staging.tmp["output"], staging.targets["output"], relative=True, compress=False)
    staging.commit()
    say(f"{summary['done']}/{summary['total']} frames → {out} (cache {summary['cache']}){lens_note(summary)}")
    if (job.last_reply or {}).get("demo"):
        from ..pipeline.reconstruct import DEMO_NOTE
        say(f"NOTE: {DEMO_NOTE}")
    if (job.last_reply or {}).get("precision_note"):
        say(f"NOTE: {job.last_reply['precision_note']}")
    return exits.OK


class _CacheTidy:
    """What a run leaves in the frame cache: the frames done stay (a run resumes from them),
    but folders this run made and left empty go (the worker's `work_*` folder for the per-frame
    files; after a failure before any frame, the cache folder itself when it is new)."""

    def __init__(self, cache_dir: Path) -> None:
        self.cache_dir = cache_dir
        self.existed = cache_dir.exists()
        self.work_before = set(cache_dir.glob("work_*")) if self.existed else set()

    def after_failure(self, done: int) -> None:
        if not self.cache_dir.is_dir():
            return
        try:
            for work in self.cache_dir.glob("work_*"):
                if work not in self.work_before and work.is_dir() and not any(work.iterdir()):
                    work.rmdir()
            if not done and not self.existed and not any(self.cache_dir.iterdir()):
                self.cache_dir.rmdir()
        except OSError:   # another chunk writing into the same folder: its files stay
            pass


def _combine(args, options: ShotOptions, staging: Staging) -> int:
    import bpy

    from ..video.along import check_camera
    from ..video.shot import build_from_cache, combine, load_meta
    cache = Path(args.combine).resolve()
    if not cache.is_dir():
        raise AddonError(f"{args.combine}: cache folder not found")
    check_camera(bpy.context.scene, options.along_camera)  # before anything is written
    made_before = {p: p.stat().st_mtime_ns for p in cache.glob("shot.*")}
    try:
        meta_path = combine(cache)
        meta = load_meta(meta_path)
        scene = bpy.context.scene
        objects = build_from_cache(meta_path, scene, blend_dir=None, outputs=options.outputs,
                                   along_camera=options.along_camera)
        s = meta["settings"]
        w, h, _ = meta["grid"]
        video = s["video"] if isinstance(s["video"], str) else None
        if args.fuse:
            _fuse(args, meta_path, scene, staging.tmp.get("fuse_ply"))
        _setup_scene(scene, objects, s["timeline"][0], s["timeline"][-1], w, h, meta.get("fps") or 0.0,
                     video)
        _export_scene(args, staging, objects, scene, s["timeline"][0], s["timeline"][-1])
        save_blend(staging.tmp["output"], staging.targets["output"], relative=True, compress=False)
    except BaseException:
        # The combined files this run made for a shot it could not write go again.
        for path in cache.glob("shot.*"):
            if path not in made_before:
                path.unlink(missing_ok=True)
        raise
    staging.commit()
    say(f"combined {len(meta.get('chunks', []))} chunks, {len(meta['records'])} frames → "
        f"{staging.targets['output']}")
    return exits.OK


if __name__ == "__main__":  # pragma: no cover
    exits.exit_quietly(main())
