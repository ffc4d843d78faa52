"""`python -m unik3d_blender IMAGE -o OUT.blend [...]`: one photo → a .blend with the camera rig,
mesh and point cloud (plus optional PLY, glTF, a two-view Cycles preview and a turntable movie).

Runs with the bpy module; inference happens in the worker (`model/`), started from --python
(default: this interpreter). Progress goes to stderr. Exit status, as for every command line of
this project: 0 success; 2 bad input or usage (one line `error: ...` on stderr and no output
file: everything is written to temporary names and renamed only once all of it succeeded); 130
interrupted; 1 an unexpected failure (UNIK3D_DEBUG=1 shows its traceback). A video input,
wherever it stands among the options, or --frames, goes to the video command.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from typing import Sequence



class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line instead of argparse's usage block
        sys.stderr.write(f"error: {message} (see python -m unik3d_blender --help)\n")
        raise SystemExit(2)


def _number(text: str) -> int | float | str:
    """A number as typed; the options' own checks then say what is wrong with it (one message
    for the command line and the Python API alike)."""
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m unik3d_blender",
                description="Reconstruct one image with UniK3D into a .blend: camera rig, mesh, point cloud.")
    p.add_argument("image", help="the photo (any format the worker's Pillow reads, EXIF orientation applied)")
    p.add_argument("-o", "--output", required=True, help="the .blend to write")
    p.add_argument("--weights", default=None, help="weights file/folder or hub id (default: the bundled model)")
    p.add_argument("--camera", default=None, help='known camera as JSON {"name": ..., "params": [...]}')
    p.add_argument("--resolution-level", default="9", help="0..9, network resolution band (default 9)")
    p.add_argument("--outputs", default="mesh,points,camera",
                   help="comma list of mesh, points, camera, rays (rays: a ray-fan wire object)")
    p.add_argument("--exact-rig", default="auto", metavar="auto|always|never",
                   help="the exact OSL camera (Cycles, Blender ≥ 4.5) that reproduces every predicted "
                        "ray: auto uses it when no parametric camera matches (default auto)")
    p.add_argument("--camera-json", default=None, metavar="OUT.json",
                   help="also write the fitted camera as official UniK3D camera JSON")
    p.add_argument("--python", default=None,
                   help="interpreter with torch for the worker (default: the managed runtime)")
    p.add_argument("--runtime-dir", default=None, metavar="DIR",
                   help="the managed runtime's folder (default: the add-on's user folder)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or mps")
    p.add_argument("--precision", default="exact", metavar="exact|fast",
                   help="exact (fp32, default) or fast: bf16 on CPUs with AMX / AVX-512-BF16, fp16 "
                        "on CUDA and MPS; runs exact, with a note, where the hardware lacks it")
    p.add_argument("--allow-network", action="store_true", help="allow downloading hub weights")
    p.add_argument("--mesh-step", type=_number, default=None,
                   help="mesh vertex every N pixels (default: the finest step under 0.6 M vertices)")
    p.add_argument("--points-step", type=_number, default=None,
                   help="one point every N pixels (default: the finest step under 1.1 M points)")
    p.add_argument("--max-stretch", type=_number, default=None, help="depth-jump threshold (default 10)")
    p.add_argument("--ply", default=None, help="also write a PLY (points if made, else the mesh; world frame)")
    p.add_argument("--glb", default=None, help="also write a binary glTF (camera-local, Y up)")
    p.add_argument("--preview", default=None, metavar="PNG",
                   help="also render a small Cycles preview PNG: the photo's view beside a view from "
                        "a camera orbited round the reconstruction, which shows its depth")
    p.add_argument("--turntable", default=None, metavar="MP4",
                   help="also render a short orbit (48 frames, 320 pixels, Cycles) to an MP4 movie")
    p.add_argument("--prediction", default=None, help="also keep the raw prediction .npz here")
    p.add_argument("--from-prediction", default=None, metavar="P.npz",
                   help="build from this prediction file instead of running the network (keys: rays "
                        "H×W×3 unit OpenCV, distance H×W metres; optional confidence, image)")
    p.add_argument("--align", default="level", metavar="auto|floor|level",
                   help="floor: stand the rig on the floor found in the prediction (world Z = 0, camera "
                        "at its height); auto: floor when one is found, else level (default level)")
    p.add_argument("--scale", type=_number, default=None, help="rescale the rig about the camera by this factor")
    p.add_argument("--export-camera", default=None, metavar="PATH",
                   help="also export the rig camera: .fbx, .abc or .usd/.usda/.usdc (Blender's exporters)")
    p.add_argument("--movie-clip", action="store_true",
                   help="also make a Movie Clip of the photo whose tracking camera carries the lens (the "
                        "best of Blender's Polynomial, Divisions, Nuke and Brown models)")
    p.add_argument("--stmap", default=None, metavar="DIR",
                   help="also write undistort/redistort ST-maps (EXR) to the fitted pinhole in DIR")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    return p


def _is_video_call(argv: Sequence[str]) -> bool:
    # The video CLI owns its own rules (movie extensions, --frames, --combine); its module is light.
    from .video_cli import wants_video
    return wants_video(list(argv), build_parser())


def _check_target(path: str, what: str, ext: str | None = None) -> str:
    from .errors import AddonError
    path = os.path.abspath(os.path.expanduser(path))
    if ext and not path.lower().endswith(ext):
        raise AddonError(f"{path}: the {what} must end in {ext}")
    if os.path.isdir(path):
        raise AddonError(f"{path}: the {what} is a directory")
    folder = os.path.dirname(path)
    if not os.path.isdir(folder):
        raise AddonError(f"{path}: folder {folder} for the {what} does not exist")
    if not os.access(folder, os.W_OK):
        raise AddonError(f"{path}: folder {folder} for the {what} is not writable")
    return path


class _Progress:
    """Stage changes and every 10 % on stderr.

    Lines are held back until the worker reports progress on the prediction itself (it has
    decoded the image by then), so that a bad image or missing weights still gives exactly one
    line on stderr: the error."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.last: tuple[str, int] | None = None
        self.t0 = time.perf_counter()
        self.held: list[str] | None = []

    def __call__(self, stage: str, fraction: float) -> None:
        # "network" comes once the worker has decoded the image and checked the camera.
        if self.held is not None and stage in ("network", "write", "build"):
            self.release()
        step = int(fraction * 10)
        if self.quiet or (stage, step) == self.last:
            return
        self.last = (stage, step)
        self.say(f"{stage} {int(round(fraction * 100))}%")

    def say(self, text: str) -> None:
        if self.quiet:
            return
        line = f"unik3d [{time.perf_counter() - self.t0:6.1f}s] {text}\n"
        if self.held is not None:
            self.held.append(line)
            return
        sys.stderr.write(line)
        sys.stderr.flush()

    def release(self) -> None:
        held, self.held = self.held or [], None
        if held and not self.quiet:
            sys.stderr.write("".join(held))
            sys.stderr.flush()


def run(args: argparse.Namespace) -> dict[str, str]:
    from . import validate
    from .errors import AddonError
    from .options import ReconstructOptions
    # Every cheap check before bpy, the worker or the scene.
    image = validate.check_image_path(args.image)
    camera = validate.load_camera_json(args.camera) if args.camera else None
    options = ReconstructOptions(
        weights=args.weights, resolution_level=args.resolution_level, outputs=args.outputs,
        python=args.python, device=args.device, precision=args.precision,
        allow_network=args.allow_network, mesh_step=args.mesh_step, points_step=args.points_step,
        max_stretch=args.max_stretch, exact_rig=args.exact_rig, runtime_dir=args.runtime_dir,
        align=args.align, scale=args.scale)
    outputs = options.outputs
    from_prediction = None
    if args.from_prediction:
        from .prediction_file import load_prediction_file
        from_prediction = load_prediction_file(args.from_prediction)
    targets = {"blend": _check_target(args.output, "output", ".blend")}
    for key, ext in (("ply", ".ply"), ("glb", ".glb"), ("preview", ".png"), ("prediction", ".npz"),
                     ("camera_json", ".json"), ("turntable", ".mp4")):
        if getattr(args, key):
            targets[key] = _check_target(getattr(args, key), f"{key} output", ext)
    if args.export_camera:
        from .camera_export import export_format
        export_format(args.export_camera)
        targets["export_camera"] = _check_target(args.export_camera, "camera export")
        if "camera" not in outputs:
            raise AddonError("--export-camera needs the camera output (add camera to --outputs)")
    stmap_dir = None
    if args.stmap:
        from .stmap import check_stmap_dir
        stmap_dir = check_stmap_dir(args.stmap)
        if "camera" not in outputs:
            raise AddonError("--stmap needs the camera output (add camera to --outputs)")
    if args.ply and not {"mesh", "points"} & set(outputs):
        raise AddonError("--ply needs the mesh or points output")
    for key in ("preview", "turntable"):
        if getattr(args, key) and "camera" not in outputs:
            raise AddonError(f"--{key} needs the camera output (add camera to --outputs)")
        if getattr(args, key) and not {"mesh", "points"} & set(outputs):
            raise AddonError(f"--{key} needs the mesh or points output")
    if args.camera_json and "camera" not in outputs:
        raise AddonError("--camera-json needs the camera output (add camera to --outputs)")
    if len(set(targets.values())) != len(targets):
        raise AddonError("two outputs have the same path")
    if image in targets.values():
        raise AddonError(f"{image}: an output would overwrite the input image")
    progress = _Progress(args.quiet)

    import bpy
    from . import export, preview, reconstruct, worker_client
    if "turntable" in targets and not bpy.app.build_options.codec_ffmpeg:
        raise AddonError("--turntable: this Blender was built without FFmpeg, so it cannot write movies")
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    python = options.python or worker_client.default_python(options.runtime_dir)
    tmp = {key: f"{path}.part{os.getpid()}{os.path.splitext(path)[1]}" for key, path in targets.items()}
    # The exact rig's ray map: a folder of this run's own (no clash with another run's map of the
    # same name), packed into the .blend; opening the file writes it next to the .blend again
    # (the add-on's load_post handler).
    ray_map_dir = tempfile.mkdtemp(prefix="unik3d_rays_")
    try:
        if from_prediction is not None:
            from .prediction_file import attach_image
            attach_image(from_prediction, image)
            if "prediction" in tmp:
                from_prediction.save(tmp["prediction"])
        made = reconstruct.reconstruct_image(
            image, camera=camera, scene=scene, progress=progress, prediction=from_prediction,
            options=ReconstructOptions.make(options, python=python, ray_map_dir=ray_map_dir,
                                            keep_prediction=tmp.get("prediction")
                                            if from_prediction is None else None))
        progress.release()
        progress.say(f"align: {made['rig'].get('unik3d_align_note', 'level rig')}")
        note = reconstruct.demo_note(made)
        if note:  # shown even with --quiet: the result is not what a real checkpoint gives
            sys.stderr.write(f"unik3d: NOTE: {note}\n")
        if made.get("rig") is not None and made["rig"].get("unik3d_precision_note"):
            sys.stderr.write(f"unik3d: NOTE: {made['rig']['unik3d_precision_note']}\n")
        summary = []
        if "mesh" in made:
            summary.append(f"mesh {len(made['mesh'].data.vertices):,} vertices")
        if "points" in made:
            cloud = made["points"]
            count = len(cloud.data.points if cloud.type == "POINTCLOUD" else cloud.data.vertices)
            summary.append(f"points {count:,}")
        if "camera" in made:
            summary.append(f"camera {made['camera']['unik3d_fit_kind']} "
                           f"(fit residual {made['camera']['unik3d_fit_residual_deg']:.3f}°"
                           + (", exact OSL rig" if made['camera'].get('unik3d_exact_rig') else "") + ")")
        if "rays" in made:
            summary.append("ray fan")
        progress.say("built " + ", ".join(summary))
        if "ply" in tmp:
            src = made.get("points") or made.get("mesh")
            if src is None:
                raise AddonError("--ply needs the mesh or points output")
            export.write_ply(tmp["ply"], src)
        if "glb" in tmp:
            export.write_glb(tmp["glb"], made)
        if "camera_json" in tmp:
            from .rig import write_camera_json
            err = write_camera_json(made["camera"], tmp["camera_json"])
            progress.say(f"camera JSON exported (worst error {err:.3f}°)")
        if args.movie_clip:
            if "camera" not in made:
                raise AddonError("--movie-clip needs the camera output (add camera to --outputs)")
            from .lens_distortion import clip_for_camera
            progress.say("movie clip: " + clip_for_camera(made["camera"], image))
        if "export_camera" in tmp:
            from .camera_export import export_camera
            export_camera(made["camera"], tmp["export_camera"], scene=scene,
                          fmt=os.path.splitext(targets["export_camera"])[1])
            progress.say("camera exported")
        if "preview" in tmp:
            progress.say("rendering preview")
            preview.render_views(tmp["preview"], made, scene=scene)
        if "turntable" in tmp:
            from . import turntable
            progress.say("rendering turntable")
            turntable.render_turntable(tmp["turntable"], made, scene=scene)
        progress.say("saving")
        bpy.ops.wm.save_as_mainfile(filepath=tmp["blend"], check_existing=False)
        for key, path in tmp.items():
            os.replace(path, targets[key])
        if stmap_dir is not None:   # last: its two files are renamed into place together
            from .stmap import write_stmaps
            written = write_stmaps(made["camera"], stmap_dir)
            progress.say(f"ST-maps written: {', '.join(os.path.basename(w) for w in written)}")
    finally:
        shutil.rmtree(ray_map_dir, ignore_errors=True)
        for path in tmp.values():
            for leftover in (path, path + "1"):       # Blender's .blend1 backup too
                if os.path.exists(leftover):
                    try:
                        os.remove(leftover)
                    except OSError:
                        pass
    for path in targets.values():
        progress.say(f"wrote {path}")
    return targets


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0] if text else type(exc).__name__


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--install-runtime" in argv:
        from .runtime import cli  # the installer needs neither bpy nor the reconstruction code
        return cli.main(argv)
    if _is_video_call(argv):
        from . import video_cli  # another command; imported only when asked for
        return int(video_cli.main(argv) or 0)
    args = build_parser().parse_args(argv)
    from .errors import AddonError
    try:
        run(args)
    except AddonError as exc:
        sys.stderr.write(f"error: {_one_line(exc)}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("error: interrupted\n")
        return 130
    except MemoryError:
        sys.stderr.write("error: out of memory (try a lower --resolution-level or a larger --mesh-step)\n")
        return 2
    except Exception as exc:  # a bug or an environment failure: still one line unless debugging
        if os.environ.get("UNIK3D_DEBUG"):
            raise
        sys.stderr.write(f"error: unexpected {type(exc).__name__}: {_one_line(exc)} "
                         "(set UNIK3D_DEBUG=1 for details)\n")
        return 1
    finally:
        try:
            from . import worker_client
            worker_client.shutdown_all()
        except Exception:  # noqa: BLE001 - never mask the real outcome
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
