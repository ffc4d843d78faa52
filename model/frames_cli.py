"""`python -m model frames VIDEO --frames SPEC --out DIR`: video frames → per-frame predictions,
with no Blender: what a render farm's GPU node runs (an Infer task of a farm job).

The files are the ones the add-on's worker writes for a strip (the same `predict_frames` code,
asked for the same keys): `DIR/frame_NNNNNN.npz` per video frame N (1-based), each written
atomically with `points`, `intrinsics`, `image`, `confidence` and `frame`. Frames already in DIR
are skipped, so a task that was killed resumes when it is run again, and chunks of one shot run
into the same DIR at once (each task writes only its own frames). `DIR/predictions.json` records
the settings the frames were made with; a task with other settings (another resolution level,
other weights, another video) is refused before it writes anything, so one folder never mixes
two kinds of frame. With `--lock-lens`, `DIR/lens.npz` holds the lens every chunk conditions on;
`--lens-only` makes just that (a job's Lens step, run once before the chunks).

`--frames` takes what farm engines write (model/frame_spec.py): `1-44`, `3-3`, `1-33:2`,
`9,10,20-24`. `--chunk-start P --chunk-size C --frame-count N` picks C frames of `--frames` from
its P-th, for a job cut with a plain range-step instead of OpenJD's task chunking.

Exit status: 0 done, 2 bad input (one line, nothing written), 130 interrupted, 1 unexpected.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Sequence

from .errors import UniK3DError
from .runner import probe_folder

FORMAT = "unik3d-frame-predictions"
VERSION = 1
SIDECAR = "predictions.json"
KEYS = ("points", "intrinsics", "image", "confidence")   # what the add-on asks its worker for
PROG = "python -m model frames"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):
        sys.stderr.write(f"error: {message} (see {PROG} --help)\n")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="UniK3D on video frames without Blender: one .npz per frame "
                                       "into a folder that a shot is then built from.")
    p.add_argument("video", help="the movie file (frame N = its N-th frame, 1-based)")
    p.add_argument("--frames", required=True,
                   help="frames to predict: 1-44, 3-3, 1-33:2, 1..10 or comma lists of these")
    p.add_argument("--out", required=True, metavar="DIR", help="the folder for frame_NNNNNN.npz")
    p.add_argument("--weights", default=None, help="checkpoint file, snapshot folder or hub id "
                                                   "(default: the bundled model)")
    p.add_argument("--resolution-level", type=int, default=9, metavar="L", help="0-9 (default 9)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or mps (default cpu)")
    p.add_argument("--precision", default="exact", choices=("exact", "fast"))
    p.add_argument("--allow-network", action="store_true", help="allow downloading hub weights")
    p.add_argument("--lock-lens", action="store_true",
                   help="condition every frame on one lens estimated from frames of the shot")
    p.add_argument("--lens-frames", default=None, metavar="SPEC",
                   help="the shot's frames the locked lens is sampled from (default --frames; give "
                        "every chunk the whole shot)")
    p.add_argument("--lens-samples", type=int, default=5, metavar="N", help="frames sampled (default 5)")
    p.add_argument("--lens-only", action="store_true",
                   help="only estimate the locked lens into DIR/lens.npz (implies --lock-lens)")
    p.add_argument("--chunk-start", type=int, default=None, metavar="P",
                   help="with --chunk-size and --frame-count: from the P-th frame of --frames")
    p.add_argument("--chunk-size", type=int, default=None, metavar="C")
    p.add_argument("--frame-count", type=int, default=None, metavar="N",
                   help="how many frames --frames held when the job was cut (checked)")
    p.add_argument("-q", "--quiet", action="store_true", help="no per-frame lines on stderr")
    return p


def _say(args, text: str) -> None:
    if not args.quiet:
        sys.stderr.write(f"unik3d frames: {text}\n")
        sys.stderr.flush()


def _frames(args) -> tuple[list[int], list[int] | None]:
    from . import frame_spec
    frames = frame_spec.parse(args.frames)
    chunked = [args.chunk_start, args.chunk_size, args.frame_count]
    if any(v is not None for v in chunked):
        if any(v is None for v in chunked):
            raise UniK3DError("--chunk-start, --chunk-size and --frame-count go together")
        frames = frame_spec.chunk(frames, args.chunk_start, args.chunk_size, args.frame_count)
    lens_frames = None
    if args.lens_frames is not None:
        lens_frames = frame_spec.parse(args.lens_frames, "--lens-frames")
    if not (args.lock_lens or args.lens_only) and (args.lens_frames is not None or args.lens_samples != 5):
        raise UniK3DError("--lens-frames and --lens-samples need --lock-lens")
    if args.lens_samples < 1:
        raise UniK3DError(f"--lens-samples {args.lens_samples}: must be 1 or more")
    return frames, lens_frames


def _out_dir(path: str) -> Path:
    """The output folder, checked without creating it (nothing is written before the checks)."""
    out = Path(path).expanduser().absolute()
    if out.exists() and not out.is_dir():
        raise UniK3DError(f"{out}: --out is a file, expected a folder")
    probe = out
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise UniK3DError(f"{out}: cannot create this folder ({probe} is not a folder)")
    probe_folder(probe, f"{out}: --out")
    return out


def settings_of(args, info, lens_frames: list[int] | None) -> dict:
    """What a folder's frames must share (the model's identity is added once it is loaded)."""
    lock = bool(args.lock_lens or args.lens_only)
    return {"video": {"frames": info.n_frames, "width": info.width, "height": info.height},
            "resolution_level": int(args.resolution_level), "precision": args.precision,
            "lock_lens": lock,
            **({"lens_frames": lens_frames, "lens_samples": int(args.lens_samples)} if lock else {})}


def model_identity(predictor) -> dict:
    """The network by architecture, file name and size: paths differ from node to node."""
    source = Path(str(predictor.source))
    size = source.stat().st_size if source.is_file() else None
    return {"arch": predictor.arch.name, "weights": source.name, "bytes": size,
            "demo": bool(getattr(predictor, "demo", False))}


def read_sidecar(out: Path) -> dict | None:
    path = out / SIDECAR
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise UniK3DError(f"{path}: not a readable predictions record ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise UniK3DError(f"{path}: not a UniK3D predictions record; use another --out folder")
    return data


def _compare(out: Path, old: dict | None, new: dict, keys: Sequence[str]) -> None:
    if old is None:
        return
    for key in keys:
        if key in new and old.get(key) != new[key]:
            raise UniK3DError(f"{out}: holds frames made with another {key.replace('_', ' ')} "
                              f"({old.get(key)!r}, this run {new[key]!r}); use another --out folder")


def _write_sidecar(out: Path, record: dict) -> None:
    path = out / SIDECAR
    tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(record, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def run(args: argparse.Namespace) -> dict:
    from . import runner, video
    runner.check_level(args.resolution_level)
    frames, lens_frames = _frames(args)
    source = os.path.abspath(os.path.expanduser(args.video))
    info = video.probe(source)
    video.check_range(frames, info, source)
    if lens_frames is not None:
        video.check_range(lens_frames, info, source)
    out = _out_dir(args.out)
    old = read_sidecar(out)
    record = {"format": FORMAT, "version": VERSION, **settings_of(args, info, lens_frames or frames)}
    _compare(out, old, record, ("video", "resolution_level", "precision", "lock_lens", "lens_frames",
                                "lens_samples"))
    try:
        from . import predictor as _predictor
    except ImportError as exc:
        missing = getattr(exc, "name", None) or str(exc)
        raise UniK3DError(f"{missing} is not installed for {sys.executable}") from None
    t0 = time.perf_counter()
    pred = _predictor.load(args.weights, device=args.device, allow_network=args.allow_network,
                           precision=args.precision)
    record["model"] = model_identity(pred)
    _compare(out, old, record, ("model",))
    record["fps"] = info.fps
    load_s = time.perf_counter() - t0
    request = {"id": 1, "cmd": "predict_frames", "video": source, "frames": frames, "camera": None,
               "rays": None, "resolution_level": int(args.resolution_level), "out_dir": str(out),
               "lock_lens": record["lock_lens"], "lens_samples": int(args.lens_samples),
               "lens_frames": record.get("lens_frames") or frames, "keys": list(KEYS)}
    out.mkdir(parents=True, exist_ok=True)
    _write_sidecar(out, record)
    if args.lens_only:
        lens = video.estimate_lens(pred, source, video.sample_frames(request["lens_frames"],
                                                                     args.lens_samples),
                                   int(args.resolution_level), out)
        _say(args, f"locked lens hFoV {lens['report']['hfov_deg_median']:.2f}° from frames "
                   f"{lens['report']['sample_frames']} → {out / 'lens.npz'}")
        return {"lens": lens["report"], "load_s": load_s}

    def emit(event: dict) -> None:
        if event.get("event") == "frame":
            _say(args, f"frame {event['frame']} ({event['done']}/{event['total']}): network "
                       f"{event['infer_s']:.2f} s, decode {event['decode_s']:.2f} s")
        elif event.get("event") == "progress" and event.get("stage") == "lens":
            _say(args, f"lens {int(round(100 * event['fraction']))}%")

    reply = video.predict_frames(pred, request, emit)
    _say(args, f"{reply['computed']} frames predicted, {reply['skipped']} already there → {out} "
               f"({reply['seconds']:.1f} s, model load {load_s:.1f} s)")
    if pred.demo:
        _say(args, "note: used the bundled DEMO model (small, synthetic scenes only); pass --weights "
                   "with an official UniK3D checkpoint for real footage")
    reply["load_s"] = load_s
    return reply


def main(argv: Sequence[str]) -> int:
    from .exit_status import exit_status
    args = build_parser().parse_args(argv)
    return exit_status(lambda: run(args),
                       interrupted="interrupted (the frames written are kept; run again to resume)")
