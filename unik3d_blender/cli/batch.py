"""`python -m unik3d_blender a.jpg b.jpg shots/ 'set/*.jpg' -o set.blend [...]`: several photos
→ one .blend with one collection per photo, each exactly as a run of that photo alone makes it
with the same options; the worker and its model are loaded once (`pipeline/batch.py`).

A batch is asked for by what is typed: more than one photo, a folder (its photos, not its
subfolders) or a glob pattern (quoted, so that the shell leaves it alone), in natural order; a
photo named twice is taken once (a note says so). One photo file goes to `image.py` as before.

The extra outputs of the image command (its `EXTRAS` table), with several photos:

* a file per photo (--ply, --glb, --preview, --turntable, --camera-json, --passes,
  --prediction) names an existing folder, and each photo writes `<folder>/<collection
  name><ending>` there (photos that share a name are numbered .001, ... as their collections
  are); a file name is refused, and so is a folder that does not exist (as the image command
  refuses a missing output folder). A batch of one photo (a folder holding one) takes either.
* --stmap names a folder already: every camera's maps go there, named by the camera.
* --export-camera and --export-scene take their format from the file's ending, so they name
  one file: refused with several photos. --movie-clip makes one clip per photo.
* --from-prediction names the folder the photos' predictions are in, one `<photo
  name>.npz` each, as --prediction FOLDER keeps them: the batch is then built again without
  the network (every file checked before any work, each loaded again when its photo's turn
  comes, so that no more than two are in memory). A file is refused with several photos.
  --camera is the known camera of every photo.

Every photo is checked before any work: it exists, and its header is what its ending or its
first bytes claim (`pipeline/image_header.py`); a photo whose pixels turn out broken later stops
the run, which then writes nothing. Progress names the photo (`photo 2/3 b.jpg: network 40%`),
the last lines each collection built. The .blend and every extra output are staged and renamed
only at the end (`extras.Staging`), so a refusal, a failure or Ctrl-C leaves no file.
"""
from __future__ import annotations

import argparse
import functools
import os
import shutil
import sys
import tempfile
from contextlib import contextmanager
from typing import Any, Iterator, Sequence

from ..errors import AddonError
from ..pipeline import photos
from ..pipeline.prediction_file import attach_image, load_prediction_file
from . import exits, image
from .common import Progress
from .extras import Staging, check_folder, check_needs, check_not_inputs, check_path, requested, write_all

# Rows of image.EXTRAS whose format is chosen by the file's ending: one file, so one photo.
ONE_FILE = ("export_camera", "export_scene")
_MOVIES = (".mp4", ".mov", ".mkv", ".avi", ".webm", ".m4v", ".mxf", ".mpg", ".mpeg")


def wanted(items: Sequence[str]) -> bool:
    """Whether the image command's inputs ask for a batch: several, a folder, or a pattern that
    names no file itself."""
    if len(items) != 1:
        return True
    path = os.path.expanduser(items[0])
    return os.path.isdir(path) or (not os.path.exists(path) and photos.has_pattern(path))


def _photo_paths(items: Sequence[str], say) -> list[str]:
    """The photos, checked (exists, readable, a sound header), as absolute paths."""
    from .. import validate
    from ..pipeline.image_header import check_header
    repeats: list[str] = []
    paths = photos.expand(items, repeats)
    out = []
    for path in paths:
        if os.path.splitext(path)[1].lower() in _MOVIES:
            raise AddonError(f"{os.path.abspath(path)}: a movie among photos (a video is reconstructed "
                             "on its own: python -m unik3d_blender MOVIE -o OUT.blend)")
        checked = validate.check_image_path(path)
        check_header(checked)
        out.append(checked)
    for path in dict.fromkeys(os.path.abspath(p) for p in repeats):
        say(f"{path} named more than once: taken once")
    return out


def _kept_predictions(value: str | None, paths: list[str], names: list[str]) -> list[str] | None:
    """With --from-prediction FOLDER, each photo's `<FOLDER>/<photo name>.npz`, each file's
    header checked (None without a folder: no option, or one photo's file)."""
    if not value:
        return None
    folder = os.path.abspath(os.path.expanduser(value))
    if not os.path.isdir(folder):
        if len(paths) > 1:
            raise AddonError(f"{folder}: --from-prediction with {len(paths)} photos names the folder "
                             "their predictions are in (<folder>/<photo name>.npz, as --prediction "
                             "FOLDER keeps them), not a file")
        return None
    files = []
    for i, (photo, name) in enumerate(zip(paths, names)):
        path = os.path.join(folder, name + ".npz")
        if not os.path.isfile(path):
            raise AddonError(f"{path}: no prediction for photo {i + 1}, {os.path.basename(photo)} "
                             f"(--from-prediction FOLDER holds <photo name>.npz for each photo)")
        files.append(path)
    return files


def _with_photo(pred, photo: str, keep: str | None):
    """A kept prediction given its photo's pixels, and staged for --prediction when asked."""
    attach_image(pred, photo)
    if keep is not None:
        pred.save(keep)
    return pred


def _load_kept(path: str, photo: str, keep: str | None):
    """One photo's kept prediction, loaded when its turn comes (`_with_photo`)."""
    return _with_photo(load_prediction_file(path), photo, keep)


def _targets(args: argparse.Namespace, options, paths: list[str], names: list[str],
             kept: list[str] | None = None) -> tuple[dict, dict]:
    """({key: absolute target}, {key: the option that names it}): "output" for the .blend, the
    folder extras by their dest, a per-photo file `<dest>:<index>`."""
    count = len(paths)
    targets = {"output": check_path(args.output, "output", (".blend",))}
    labels = {"output": "-o"}
    for extra in requested(args, image.EXTRAS):
        check_needs(extra, set(options.outputs))
        value = getattr(args, extra.dest)
        if extra.kind == "flag":
            continue
        labels[extra.dest] = extra.option
        if extra.kind == "folder":
            targets[extra.dest] = check_folder(value, extra.what)
            continue
        is_folder = os.path.isdir(os.path.expanduser(value))
        if extra.dest in ONE_FILE and (count > 1 or is_folder):
            raise AddonError(f"{extra.option}: the file's ending picks the format, so it names one file; "
                             f"with {count} photos export each from a run of its own")
        if not is_folder and count > 1:
            raise AddonError(f"{os.path.abspath(os.path.expanduser(value))}: {extra.option} with {count} "
                             f"photos names an existing folder (each photo writes <folder>/<photo name>"
                             f"{extra.suffixes[0]} there), not a file")
        for i, name in enumerate(names):
            key = f"{extra.dest}:{i}"
            labels[key] = extra.option
            if is_folder:
                folder = check_folder(value, extra.what)
                targets[key] = check_path(os.path.join(folder, name + extra.suffixes[0]), extra.what,
                                          extra.suffixes)
            else:
                targets[key] = check_path(value, extra.what, extra.suffixes)
    inputs: dict[str, Any] = {f"photo {i + 1}, {os.path.basename(p)}": p for i, p in enumerate(paths)}
    weights = options.weights if options.weights and os.path.isfile(options.weights) else None
    inputs.update({"--camera": args.camera, "--weights": weights, "--python": args.python})
    if kept is not None:
        inputs.update({f"--from-prediction, photo {i + 1}": p for i, p in enumerate(kept)})
    elif args.from_prediction:
        inputs["--from-prediction"] = os.path.abspath(os.path.expanduser(args.from_prediction))
    check_not_inputs(targets, labels, inputs)
    return targets, labels


@contextmanager
def _alone(made, scene, others: list) -> Iterator[None]:
    """One photo's outputs written as in a run of its own (it is not yet moved along the row):
    the other photos' collections left out of renders, and the scene camera put back after
    (a preview renders through the photo's camera)."""
    camera, hidden = scene.camera, {c.name: c.hide_render for c in others}
    try:
        for coll in others:
            coll.hide_render = True
        yield
    finally:
        for coll in others:
            coll.hide_render = hidden[coll.name]
        scene.camera = camera


def _say(progress: Progress, prefix: str, text: str) -> None:
    progress.say(prefix + text)


def run(args: argparse.Namespace) -> dict[str, str]:
    from .. import validate
    from ..pipeline.options import ReconstructOptions
    progress = Progress(args.quiet)
    # Every cheap check before bpy, the worker or the scene.
    paths = _photo_paths(args.image, progress.say)
    count = len(paths)
    names = photos.unique_names(photos.photo_stem(p) for p in paths)
    kept = _kept_predictions(args.from_prediction, paths, names)
    camera = validate.load_camera_json(args.camera) if args.camera else None
    options = image.make_options(args)
    if args.passes_half and not args.passes:
        raise AddonError("--passes-half needs --passes OUT.exr")
    targets, _ = _targets(args, options, paths, names, kept)
    for path in kept or ():
        # Each file read whole now, one at a time and let go, so that a bad value anywhere is
        # refused before any work; it is read again when its photo's turn comes.
        image.load_checked_prediction(path, options)
    from_prediction = image.late_input_checks(args, options, targets.get("export_scene:0"),
                                              None if kept is not None else paths[0])

    bpy = image.start_checked_blender(args, options, targets.get("export_scene:0"))
    from ..pipeline.batch import BatchJob
    from ..worker import client
    scene = bpy.context.scene
    rebuild = from_prediction is not None or kept is not None
    python = options.python or (None if rebuild else client.default_python(options.runtime_dir))
    staging = Staging(targets, folders={e.dest for e in image.EXTRAS if e.kind == "folder"})
    labels = [f"photo {i + 1}/{count} {os.path.basename(p)}: " for i, p in enumerate(paths)]
    ray_map_dir = tempfile.mkdtemp(prefix="unik3d_rays_")   # as image.py: this run's own, packed
    try:
        if from_prediction is not None:
            _with_photo(from_prediction, paths[0], staging.tmp.get("prediction:0"))
        per_photo = [{"passes": staging.tmp.get(f"passes:{i}"),
                      "keep_prediction": None if rebuild else staging.tmp.get(f"prediction:{i}")}
                     for i in range(count)]
        predictions = None
        if from_prediction is not None:
            predictions = [from_prediction]
        elif kept is not None:
            predictions = [functools.partial(_load_kept, kept[i], paths[i], staging.tmp.get(f"prediction:{i}"))
                           for i in range(count)]
        built: list = []

        def write_photo(i: int, one) -> None:
            progress.release()
            say = functools.partial(_say, progress, labels[i])
            say(f"collection {one['collection'].name!r}: {image.summary(one)[len('built '):]}; "
                f"align: {one.align_note or 'level rig'}")
            keys = {e.dest: f"{e.dest}:{i}" if f"{e.dest}:{i}" in targets else e.dest
                    for e in requested(args, image.EXTRAS) if e.dest in targets or f"{e.dest}:{i}" in targets}
            with _alone(one, scene, [m["collection"] for m in built]):
                write_all(image.Run(one, scene, paths[i], say, args.up_axis), image.EXTRAS, args,
                          staging.part(keys), say)
            built.append(one)

        batch = BatchJob(paths, camera=camera, scene=scene, photo_options=per_photo,
                         predictions=predictions,
                         check=image.prediction_checks(args, options), on_built=write_photo,
                         photo_progress=lambda i, stage, fraction: progress(stage, fraction, labels[i]),
                         options=ReconstructOptions.make(options, python=python, ray_map_dir=ray_map_dir))
        made = batch.run()
        collections = [m["collection"] for m in made]
        progress.say(f"built {count} photos: {', '.join(repr(c.name) for c in collections)}")
        image.save_all(progress, staging, targets)
    finally:
        shutil.rmtree(ray_map_dir, ignore_errors=True)
        staging.discard()
    image.report(progress, targets, made)
    return targets


def main(argv: Sequence[str] | None = None) -> int:
    """The image command: one photo (`image.run`) or several (`run`)."""
    args = image.build_parser().parse_intermixed_args(list(sys.argv[1:] if argv is None else argv))
    if not wanted(args.image):
        args.image = args.image[0]
        return exits.run(lambda: image.run(args) and None, cleanup=image.stop_workers)
    return exits.run(lambda: run(args) and None, cleanup=image.stop_workers)
