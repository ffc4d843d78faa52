"""Headless video reconstruction (farm friendly), reached through `python -m unik3d_blender`.

    python -m unik3d_blender VIDEO --frames A-B [--step S] [--lock-lens] [--lens-frames A-B]
        [--weights W] [--resolution-level L] [--python P] [--cache DIR]
        [--open TRACKED.blend --along-camera NAME --scale-solve CLIP]
        [--stabilise off|scale|scale+lens]
        [--fuse EVERY [--fuse-voxel M] [--fuse-ply F.ply] [--fuse-mesh [--fuse-mesh-voxel M]]]
        -o SHOT.blend
    python -m unik3d_blender --combine CACHE_DIR [--open TRACKED.blend --along-camera NAME]
        [--fuse EVERY ...] -o SHOT.blend

Frame N is the N-th frame of the video (1-based, as Blender numbers a strip placed at frame 1)
and the animation is keyed on the same frame numbers. The cache folder defaults to
`<folder of -o>/<video name>_unik3d`, so chunks of one shot rendered on different machines into
the same folder (e.g. `--frames 1-50 -o a.blend`, `--frames 51-100 -o b.blend`) sit side by side;
`--combine` joins them into one shot. Each chunk's .blend also plays on its own. With
`--lock-lens`, give every chunk the whole shot as `--lens-frames` so they lock the same lens.
Running the same command again resumes from the first missing frame.
Bad input: one line on stderr, exit status 2, no output file. Ctrl-C keeps the frames done.
"""
from __future__ import annotations

import argparse
import os
import re
import sys
import time
from pathlib import Path

from .errors import AddonError

MOVIE_EXTENSIONS = {".mp4", ".mov", ".mkv", ".avi", ".webm", ".m4v", ".mxf", ".mpg", ".mpeg",
                    ".ogv", ".flv", ".wmv", ".mts", ".m2ts", ".ts", ".dv", ".y4m"}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, like every other bad input
        print(f"unik3d video: {message}", file=sys.stderr)
        raise SystemExit(2)


def wants_video(argv: list[str], image_parser: argparse.ArgumentParser | None = None) -> bool:
    """True when these arguments ask for the video pipeline: --frames or --combine, or an input
    (the first positional argument, wherever it stands) that is a movie file. Option values are
    skipped by what the image and video parsers know takes one, so `-o shot.blend clip.mp4` and
    `--turntable orbit.mp4 photo.jpg` go where their input says."""
    if any(a in ("--frames", "--combine") or a.startswith(("--frames=", "--combine=")) for a in argv):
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


def parse_range(text: str, what: str = "--frames") -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", text or "")
    if not m:
        raise AddonError(f"{what} {text!r}: expected A-B (1-based frame numbers), e.g. 1-100")
    a = int(m.group(1))
    b = int(m.group(2)) if m.group(2) else a
    if a < 1 or b < a:
        raise AddonError(f"{what} {text!r}: expected 1 <= A <= B")
    return a, b


def _runtime_python(runtime_dir: str | None) -> str | None:
    """The managed runtime's interpreter when a folder is named; otherwise the worker client's
    usual choice (the runtime in the add-on's user folder first)."""
    if not runtime_dir:
        return None
    from . import worker_client
    return worker_client.default_python(runtime_dir)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m unik3d_blender", description="UniK3D: video → animated 3D shot")
    p.add_argument("video", nargs="?", help="movie file")
    p.add_argument("--frames", help="A-B: video frames to reconstruct (1-based; default all)")
    p.add_argument("--step", type=int, default=1, help="every S-th frame (default 1)")
    p.add_argument("--lock-lens", action="store_true", help="one lens for the whole range")
    p.add_argument("--lens-frames", help="A-B: frames to estimate the locked lens from "
                                         "(default --frames; give the whole shot to every chunk)")
    p.add_argument("--lens-samples", type=int, default=5)
    p.add_argument("--weights", help="checkpoint file or folder (default: the bundled one)")
    p.add_argument("--resolution-level", type=int, default=9, choices=range(0, 10),
                   metavar="L", help="network input size 0-9 (default 9)")
    p.add_argument("--python", help="interpreter with torch for the worker (default: the managed runtime)")
    p.add_argument("--runtime-dir", metavar="DIR",
                   help="the managed runtime's folder (default: the add-on's user folder)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", default="exact", choices=("exact", "fast"),
                   help="exact (fp32, default) or fast (bf16 / fp16 where the hardware has it)")
    p.add_argument("--outputs", default="mesh,points,camera")
    p.add_argument("--max-vertices", type=int, default=None, help="grid size per frame")
    p.add_argument("--cache", help="cache folder (default <folder of -o>/<video name>_unik3d)")
    p.add_argument("--combine", metavar="CACHE_DIR", help="join finished chunks into one shot")
    p.add_argument("--open", metavar="BLEND", help="start from this .blend (e.g. the one with the "
                                               "tracked camera) instead of an empty file")
    p.add_argument("--along-camera", metavar="NAME",
                   help="follow this animated camera (in --open's file): geometry in world space")
    p.add_argument("--scale-solve", metavar="CLIP",
                   help="after reconstructing, scale this Movie Clip's camera solve (in --open's "
                        "file) to metres from the shot's distances")
    p.add_argument("--stabilise", default="off", choices=("off", "scale", "scale+lens"),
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
    p.add_argument("-o", "--output", required=True, help="the .blend to write")
    return p


def _check_fuse(args) -> str | None:
    """What is wrong with the fuse options (before anything runs), or None."""
    used = [name for name, value in (("--fuse-voxel", args.fuse_voxel), ("--fuse-ply", args.fuse_ply),
                                     ("--fuse-mesh", args.fuse_mesh or None),
                                     ("--fuse-mesh-voxel", args.fuse_mesh_voxel)) if value is not None]
    if args.fuse is None:
        return f"{used[0]} needs --fuse EVERY" if used else None
    from .video import shot_cloud
    try:
        shot_cloud.check_options(args.fuse, args.fuse_voxel if args.fuse_voxel is not None
                                 else shot_cloud.DEFAULT_VOXEL, args.fuse_mesh_voxel, args.fuse_ply)
    except AddonError as exc:
        return str(exc)
    return None


def _fuse(args, meta_path, scene) -> None:
    from .video import shot_cloud
    out = shot_cloud.fuse_shot(meta_path, scene, every=args.fuse,
                               voxel=args.fuse_voxel or shot_cloud.DEFAULT_VOXEL,
                               ply_path=args.fuse_ply, mesh=args.fuse_mesh,
                               mesh_voxel=args.fuse_mesh_voxel)
    mesh = (f", a mesh of {len(out['mesh'].data.polygons)} faces at {out['mesh_voxel']:.3f} m"
            if out["mesh"] is not None else "")
    print(f"unik3d video: fused {out['frames']} frames into {out['points']} points "
          f"({out['dropped']} voxels dropped as inconsistent){mesh}"
          + (f"; {out['ply']}" if out["ply"] else ""), file=sys.stderr)


def _fail(message: str) -> int:
    print(f"unik3d video: {message}", file=sys.stderr)
    return 2


def _progress(start: float):
    state = {"last": 0}

    def report(job) -> None:
        if job.done == state["last"]:
            return
        state["last"] = job.done
        elapsed = time.perf_counter() - start
        eta = job.eta_seconds(elapsed, job.done - state.setdefault("first", job.done - 1))
        left = f", {eta:.0f} s left" if eta is not None else ""
        print(f"unik3d video: frame {job.video_frames[job.done - 1]} ({job.done}/{job.total}){left}",
              file=sys.stderr, flush=True)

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


def _save(path: Path) -> None:
    """Save, then store every path (footage, caches) relative to the .blend so the shot folder
    can move as a whole (paths stay absolute until the file has a location to be relative to)."""
    import bpy
    path.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(path), check_existing=False, compress=False)
    bpy.ops.file.make_paths_relative()
    bpy.ops.wm.save_mainfile(filepath=str(path), check_existing=False, compress=False)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    out = Path(args.output).resolve()
    if out.suffix.lower() != ".blend":
        return _fail(f"{args.output}: the output must be a .blend file")
    outputs = tuple(o.strip() for o in args.outputs.split(",") if o.strip())
    bad = [o for o in outputs if o not in ("mesh", "points", "camera")]
    if bad or not outputs:
        return _fail(f"--outputs {args.outputs!r}: choose from mesh, points, camera")
    if args.step < 1:
        return _fail(f"--step {args.step}: must be 1 or more")
    try:
        import bpy
    except ImportError:
        return _fail("bpy is not available: run with Blender's Python or install the bpy module")
    problem = _check_fuse(args)
    if problem:
        return _fail(problem)
    try:
        if args.open:
            if not os.path.isfile(args.open):
                return _fail(f"--open {args.open}: .blend file not found")
            bpy.ops.wm.open_mainfile(filepath=os.path.abspath(args.open))
        else:
            bpy.ops.wm.read_homefile(use_empty=True)
        if args.combine:
            return _combine(args, out, outputs)
        if not args.video:
            return _fail("give a video file (or --combine CACHE_DIR)")
        return _run(args, out, outputs)
    except AddonError as exc:
        return _fail(str(exc))
    except Exception as exc:  # a bug or an environment failure: still one line unless debugging
        if os.environ.get("UNIK3D_DEBUG"):
            raise
        text = " ".join(str(exc).split())[:500]
        print(f"unik3d video: unexpected {type(exc).__name__}: {text} (set UNIK3D_DEBUG=1 for "
              "details)", file=sys.stderr)
        return 1


def _run(args, out: Path, outputs: tuple[str, ...]) -> int:
    import bpy
    from .video import reconstruct_video
    from .video.grid import DEFAULT_MAX_VERTICES
    from .video.shot import Cancelled, lens_note

    video = Path(args.video).resolve()
    if not video.exists():
        return _fail(f"{args.video}: video file not found")
    if video.is_dir():
        return _fail(f"{args.video}: is a folder, not a video file")
    frames = None
    if args.frames:
        a, b = parse_range(args.frames)
        frames = list(range(a, b + 1, args.step))
    lens_frames = None
    if args.lens_frames:
        a, b = parse_range(args.lens_frames, "--lens-frames")
        lens_frames = list(range(a, b + 1, args.step))
    cache = Path(args.cache).resolve() if args.cache else out.parent / f"{video.stem}_unik3d"
    scene = bpy.context.scene
    clip = None
    if args.scale_solve:
        clip = bpy.data.movieclips.get(args.scale_solve)
        if clip is None:
            return _fail(f"--scale-solve {args.scale_solve!r}: no movie clip of that name")
    start = time.perf_counter()
    interrupted = False
    try:
        summary = reconstruct_video(
            str(video), frames, step=args.step, cache_dir=cache, lens_frames=lens_frames,
            python=args.python or _runtime_python(args.runtime_dir), weights=args.weights,
            device=args.device, scene=scene, precision=args.precision,
            blend_dir=None, on_progress=_progress(start), resolution_level=args.resolution_level,
            lock_lens=args.lock_lens, lens_samples=args.lens_samples, outputs=outputs,
            max_vertices=args.max_vertices or DEFAULT_MAX_VERTICES, along_camera=args.along_camera,
            stabilise=args.stabilise, job_out=(holder := {}))
    except (KeyboardInterrupt, Cancelled):
        interrupted = True
        summary = holder["job"].summary() if holder.get("job") else None
        if not summary or not summary["done"]:
            return _fail("interrupted before the first frame; nothing written")
    job = holder["job"]
    objects = summary["objects"]
    if not objects:
        return _fail("no frames were reconstructed")
    if clip is not None and not interrupted:
        from .video.clip_scale import scale_solve
        print(f"unik3d video: {scale_solve(clip, scene, summary['meta'])['message']}",
              file=sys.stderr)
    if args.fuse and not interrupted:
        _fuse(args, summary["meta"], scene)
    fps = (job.last_reply or {}).get("video", {}).get("fps") or job.source.fps
    _setup_scene(scene, objects, job.timeline[0], job.timeline[-1], job.grid.width, job.grid.height,
                 fps, str(video))
    _save(out)
    print(f"unik3d video: {summary['done']}/{summary['total']} frames → {out} "
          f"(cache {summary['cache']}){lens_note(summary)}", file=sys.stderr)
    if (job.last_reply or {}).get("demo"):
        from .reconstruct import DEMO_NOTE
        print(f"unik3d video: NOTE: {DEMO_NOTE}", file=sys.stderr)
    if (job.last_reply or {}).get("precision_note"):
        print(f"unik3d video: NOTE: {job.last_reply['precision_note']}", file=sys.stderr)
    if interrupted:
        print("unik3d video: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    return 0


def _combine(args, out: Path, outputs: tuple[str, ...]) -> int:
    import bpy
    from .video.shot import build_from_cache, combine, load_meta
    from .video.along import check_camera
    cache = Path(args.combine).resolve()
    if not cache.is_dir():
        return _fail(f"{args.combine}: cache folder not found")
    check_camera(bpy.context.scene, args.along_camera)  # before anything is written
    meta_path = combine(cache)
    meta = load_meta(meta_path)
    scene = bpy.context.scene
    objects = build_from_cache(meta_path, scene, blend_dir=None, outputs=outputs,
                               along_camera=args.along_camera)
    s = meta["settings"]
    w, h, _ = meta["grid"]
    video = s["video"] if isinstance(s["video"], str) else None
    if args.fuse:
        _fuse(args, meta_path, scene)
    _setup_scene(scene, objects, s["timeline"][0], s["timeline"][-1], w, h, meta.get("fps") or 0.0,
                 video)
    _save(out)
    print(f"unik3d video: combined {len(meta.get('chunks', []))} chunks, {len(meta['records'])} "
          f"frames → {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
