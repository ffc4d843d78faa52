"""A shot: frames of a source → a PC2 cache (+ metadata) on disk and animated objects in Blender.

Cache folder layout (next to the .blend, or chosen):
    <tag>.pc2      positions of every finished frame, sample i = i-th requested frame
    <tag>.json     settings, grid, footage mapping, lens report
    <tag>.frames.jsonl  one line per finished frame (timeline/video frame, fitted lens), appended
    work_<key>/    the worker's per-frame npz (deleted once a frame is in the PC2)
with <tag> = "frames_<first>-<last>" in source frame numbers. A run that stops (ESC, kill, crash)
leaves a PC2 and JSON that agree on the frames done; running again with the same settings
continues from the first missing frame. Chunks of one shot (different ranges, same folder) are
joined by `combine`.

`run(job, runner)` drives one run: `runner(request, on_event) -> reply` sends the worker's
`predict_frames` request (docs/ARCHITECTURE.md; `worker_runner` uses the real worker, tests pass
`model.video.predict_frames` bound to a predictor). Frames are ingested as their events arrive,
so memory stays flat and the objects play back the frames done so far.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import bpy
import numpy as np

from ..errors import AddonError
from ..geometry.sampling import CV_TO_LOCAL
from ..lens.camera_fit import fit_pinhole
from ..worker.protocol import LoadSettings
from . import along, attrs, build, cache_check, pc2
from .grid import DEFAULT_MAX_VERTICES, Grid, auto_stride
from .strip import Source

META_VERSION = 1
Runner = Callable[[dict, Callable[[dict], None]], dict]


class Cancelled(Exception):
    """Raised (by an on_event hook or a runner) to stop a run; the frames done stay valid."""


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(data, fh, indent=1)
    os.replace(tmp, path)


def _read_json(path: Path) -> dict | None:
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except (OSError, ValueError):
        return None


def _read_records(path: Path) -> list[dict]:
    """Per-frame records; a line cut short by a kill (and anything after it) is dropped."""
    records: list[dict] = []
    try:
        with open(path, encoding="utf-8") as fh:
            for line in fh:
                try:
                    records.append(json.loads(line))
                except ValueError:
                    break
    except OSError:
        pass
    return records


def _write_records(path: Path, records: list[dict]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        for rec in records:
            fh.write(json.dumps(rec) + "\n")
    os.replace(tmp, path)


def records_path(meta_path: Path) -> Path:
    return meta_path.with_name(meta_path.stem + ".frames.jsonl")


def load_meta(meta_path: str | os.PathLike) -> dict | None:
    """A cache's JSON with its per-frame records, or None."""
    meta_path = Path(meta_path)
    meta = _read_json(meta_path)
    if isinstance(meta, dict):
        meta["records"] = _read_records(records_path(meta_path))
    return meta


def range_tag(video_frames: list[int]) -> str:
    return f"frames_{video_frames[0]:06d}-{video_frames[-1]:06d}"


@dataclass
class ShotJob:
    source: Source
    timeline: list[int]
    video_frames: list[int]
    cache_dir: Path
    name: str = ""
    step: int = 1
    resolution_level: int = 9
    lock_lens: bool = False
    lens_frames: list[int] | None = None
    lens_samples: int = 5
    max_vertices: int = DEFAULT_MAX_VERTICES
    outputs: tuple[str, ...] = ("mesh", "points", "camera")
    keep_npz: bool = False
    model_key: str = ""            # which weights (part of the settings a resume must match)
    build_objects: bool = True
    scene: object = None
    blend_dir: str | None = None
    along_camera: object = None    # an animated camera the rig follows (checked by along.py)
    stabilise: str = "off"         # "off" | "scale" | "scale+lens" (shot_stabilise.py)
    # -- state --
    meta: dict = field(default_factory=dict)
    objects: dict | None = None
    grid: Grid | None = None
    writer: pc2.Writer | None = None
    created: list = field(default_factory=list)
    started: float = 0.0
    frame_seconds: list[float] = field(default_factory=list)
    last_reply: dict | None = None

    def __post_init__(self) -> None:
        self.cache_dir = Path(self.cache_dir)
        if len(self.timeline) != len(self.video_frames) or not self.timeline:
            raise AddonError("shot: no frames to reconstruct")
        self.name = self.name or Path(str(self.source.name)).stem
        self.tag = range_tag(self.video_frames)
        self.pc2_path = self.cache_dir / f"{self.tag}.pc2"
        self.meta_path = self.cache_dir / f"{self.tag}.json"
        self.records_path = records_path(self.meta_path)
        self.attrs_path = attrs.path_for(self.pc2_path)
        # Worker outputs are only reused for the same network, resolution and lens mode.
        digest = hashlib.sha1(self.model_key.encode("utf-8")).hexdigest()[:8]
        key = f"r{self.resolution_level}" + ("_lock" if self.lock_lens else "") + f"_{digest}"
        self.npz_dir = self.cache_dir / f"work_{key}"

    # -- settings that must match for a resume ------------------------------------------------
    def settings(self) -> dict:
        return {"video": self.source.video if isinstance(self.source.video, str) else list(self.source.video),
                "video_frames": self.video_frames, "timeline": self.timeline, "step": self.step,
                "resolution_level": self.resolution_level, "lock_lens": self.lock_lens,
                "lens_frames": self.lens_frames, "max_vertices": self.max_vertices,
                "model": self.model_key,
                # Only when on, so that caches made before the option still resume.
                **({"stabilise": self.stabilise} if self.stabilise != "off" else {})}

    @property
    def total(self) -> int:
        return len(self.video_frames)

    @property
    def done(self) -> int:
        return len(self.meta.get("records", []))

    def prepare(self) -> list[int]:
        """Read an earlier run's cache (resume) or start fresh; returns the frames still to do."""
        try:
            self.cache_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise AddonError(f"{self.cache_dir}: cannot create the cache folder ({exc.strerror})") from None
        old = load_meta(self.meta_path)
        if old and old.get("version") == META_VERSION and old.get("settings") == self.settings() \
                and self.pc2_path.exists():
            samples = pc2.read_header(self.pc2_path)["samples"]
            old["records"] = old["records"][:samples]
            _write_records(self.records_path, old["records"])  # drop a line cut by a kill
            self.meta = old
            self.grid = Grid(*old["grid"]) if old.get("grid") else None
        else:
            # Other settings for this range: start over. Only this range's files go (a chunk of
            # the same shot may be running into the same folder).
            stale = [self.pc2_path, self.meta_path, self.records_path, self.attrs_path]
            stale += [self.npz_dir / f"frame_{n:06d}.npz" for n in self.video_frames]
            for path in stale:
                if path.exists():
                    path.unlink()
            self.meta = {"version": META_VERSION, "settings": self.settings(), "name": self.name,
                         "texture": self.source.texture, "grid": None, "records": [],
                         "lens": None, "fps": self.source.fps}
        if self.build_objects and self.done:
            self._ensure_objects(resume=True)
        return self.video_frames[self.done:]

    def request(self) -> dict:
        todo = self.video_frames[self.done:]
        return {"cmd": "predict_frames", "video": self.source.video, "frames": todo,
                "camera": None, "rays": None, "resolution_level": int(self.resolution_level),
                "out_dir": str(self.npz_dir), "lock_lens": bool(self.lock_lens),
                "lens_samples": int(self.lens_samples),
                "lens_frames": list(self.lens_frames or self.video_frames),
                "keys": ["points", "intrinsics", "image", "confidence"]}

    # -- ingest --------------------------------------------------------------------------------
    def on_event(self, msg: dict) -> None:
        if msg.get("event") == "frame":
            self.ingest_ready()

    def ingest_ready(self) -> int:
        """Move every consecutive finished frame from npz into the cache; returns how many."""
        count = 0
        while self.done < self.total:
            n = self.video_frames[self.done]
            path = self.npz_dir / f"frame_{n:06d}.npz"
            if not path.exists():
                break
            self._ingest(path, n)
            count += 1
        return count

    def _ingest(self, path: Path, n: int) -> None:
        t0 = time.perf_counter()
        try:
            with np.load(path) as data:
                if "frame" in data.files and int(data["frame"]) != n:
                    raise AddonError(f"{path}: holds frame {int(data['frame'])}, expected {n}")
                points = data["points"]
                image = data["image"] if "image" in data.files else None
                confidence = data["confidence"] if "confidence" in data.files else None
        except (OSError, ValueError, KeyError) as exc:
            raise AddonError(f"{path}: not a readable frame ({exc})") from None
        h, w = points.shape[:2]
        if self.grid is None:
            self.grid = Grid(w, h, auto_stride(h, w, self.max_vertices))
            self.meta["grid"] = [self.grid.width, self.grid.height, self.grid.stride]
        elif (self.grid.width, self.grid.height) != (w, h):
            raise AddonError(f"{path}: frame is {w}x{h}, the shot is {self.grid.width}x{self.grid.height}")
        positions = self.grid.positions(points)
        if self.writer is None:
            self.writer = pc2.Writer(self.pc2_path, self.grid.n_vertices, self.timeline[0], self.step)
            if self.writer.samples > self.done:
                self.writer.truncate(self.done)
        self.writer.append(positions)
        attrs.append(self.attrs_path, self.grid, image, confidence, self.done)
        try:
            lens = fit_pinhole(points)  # the points' directions are the rays
        except AddonError:  # no forward-looking rays this frame: leave the lens unkeyed
            lens = None
        t = self.timeline[self.done]
        record = {"t": t, "v": n, "lens": lens}
        if not self.meta["records"]:
            self._write_meta()
        with open(self.records_path, "a", encoding="utf-8") as fh:
            fh.write(json.dumps(record) + "\n")
        self.meta["records"].append(record)
        if self.build_objects:
            if self.objects is None:
                self._ensure_objects(resume=False, positions=positions)
            self._key_camera(self.meta["records"][-1], len(self.meta["records"]) == 1)
            mesh = self.objects.get("mesh")
            if mesh is not None:
                mesh.update_tag()
        if not self.keep_npz:
            try:
                path.unlink()
            except OSError:
                pass
        self.frame_seconds.append(time.perf_counter() - t0)

    def _write_meta(self) -> None:
        _write_json(self.meta_path, {k: v for k, v in self.meta.items() if k != "records"})

    # -- objects -------------------------------------------------------------------------------
    def cache_path_for_blend(self) -> str:
        return build.relative_path(str(self.pc2_path), self.blend_dir)

    def _ensure_objects(self, resume: bool, positions: np.ndarray | None = None) -> None:
        cache = self.cache_path_for_blend()
        found = build.find_objects(str(self.pc2_path))
        if found is not None and len(found["mesh"].data.vertices) == self.grid.n_vertices:
            # The same objects continue; the timing follows this run's settings, and a fresh
            # start (settings changed) drops the old lens keys.
            self.objects = found
            build.attach_cache(found["mesh"], cache, self.timeline[0], self.step)
            if not resume and found.get("camera") is not None:
                build.clear_lens_keys(found["camera"].data)
            along.attach(found["rig"], self.along_camera)
            return
        if positions is None:
            # Resuming into a file without the objects: rebuild them from the cache.
            _, data = pc2.read(self.pc2_path)
            positions = np.array(data[0])
        # From the positions (not the full-resolution rays) so that a shot rebuilt from its
        # cache alone (resume in a new file, combined chunks) is identical.
        footprint = _footprint_from_positions(self.grid, positions)
        scene = self.scene or bpy.context.scene
        texture = dict(self.meta.get("texture") or self.source.texture)
        self.objects = build.build_objects(
            self.name, self.grid, positions, footprint, texture, cache, self.timeline[0],
            self.step, scene, outputs=self.outputs, created=self.created)
        along.attach(self.objects["rig"], self.along_camera)
        cam = self.objects.get("camera")
        if cam is not None:
            records = self.meta.get("records", [])
            for i, rec in enumerate(records):
                self._key_camera(rec, i == 0)

    def _key_camera(self, record: dict, first: bool) -> None:
        cam = self.objects.get("camera") if self.objects else None
        if cam is None or record.get("lens") is None:
            return
        if self.lock_lens:
            # Every frame was conditioned on the same rays: one static lens.
            if first:
                build.apply_lens(cam.data, record["lens"], None)
                cam.data["unik3d_lens_locked"] = True
        else:
            build.apply_lens(cam.data, record["lens"], record["t"])
        cam.data["unik3d_hfov_deg"] = float(record["lens"]["hfov_deg"])

    # -- finish --------------------------------------------------------------------------------
    def finish(self, reply: dict | None) -> dict:
        self.last_reply = reply
        self.ingest_ready()
        if reply and reply.get("lens"):
            self.meta["lens"] = reply["lens"]
        if reply and (reply.get("video") or {}).get("fps"):
            self.meta["fps"] = float(reply["video"]["fps"])
        if reply and self.meta.get("records"):
            self._write_meta()
        self.close()
        self._stabilise()
        return self.summary()

    def _stabilise(self) -> None:
        """Once the shot is complete (and only once), scale its frames in place."""
        if self.stabilise == "off" or self.done < self.total or self.meta.get("stabilise"):
            return
        from .shot_stabilise import stabilise_cache
        lens = self.stabilise == "scale+lens" and not self.lock_lens  # a locked lens is steady
        factors = stabilise_cache(self.pc2_path, self.grid, self.meta["records"],
                                  (self.objects or {}).get("rig"), self.scene, lens=lens)
        self.meta["stabilise"] = {"mode": self.stabilise, "scales": factors}
        if lens:
            _write_records(self.records_path, self.meta["records"])
            for i, rec in enumerate(self.meta["records"]):
                self._key_camera(rec, i == 0)
        self._write_meta()
        if self.objects:
            self.objects["collection"]["unik3d_scale_factors"] = factors
            self.objects["mesh"].update_tag()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        if self.meta.get("records"):
            self._write_meta()
        if self.objects:
            self._store_report()

    def _store_report(self) -> None:
        coll = self.objects.get("collection")
        if coll is None:
            return
        coll["unik3d_frames_done"] = self.done
        coll["unik3d_frames_total"] = self.total
        lens = self.meta.get("lens")
        cam = self.objects.get("camera")
        if lens and cam is not None:
            cam.data["unik3d_lens_hfov_std_deg"] = float(lens.get("hfov_deg_std", 0.0))
            cam.data["unik3d_lens_ray_deviation_deg"] = float(lens.get("ray_deviation_deg_mean", 0.0))

    def summary(self) -> dict:
        out = {"done": self.done, "total": self.total, "cache": str(self.pc2_path),
               "meta": str(self.meta_path), "objects": self.objects or {}}
        if self.meta.get("lens"):
            out["lens"] = self.meta["lens"]
        if self.meta.get("stabilise"):
            out["scales"] = list(self.meta["stabilise"]["scales"])
        if not self.lock_lens:
            fovs = [r["lens"]["hfov_deg"] for r in self.meta.get("records", []) if r.get("lens")]
            if fovs:
                out["hfov_deg_std"] = float(np.std(fovs))
                out["hfov_deg_range"] = float(np.ptp(fovs))
        return out

    def eta_seconds(self, elapsed: float, done_this_run: int) -> float | None:
        if done_this_run <= 0:
            return None
        remaining = self.total - self.done
        return elapsed / done_this_run * remaining


def lens_note(summary: dict) -> str:
    """How steady the lens was, appended to the end-of-run message ("" when nothing is known)."""
    lens = summary.get("lens")
    if lens:
        return (f"; locked lens hFoV {lens['hfov_deg_median']:.2f}°, per-frame estimates varied "
                f"±{lens['hfov_deg_std']:.2f}° (rays {lens['ray_deviation_deg_mean']:.2f}° mean)")
    if "hfov_deg_std" in summary:
        return f"; per-frame hFoV varied ±{summary['hfov_deg_std']:.2f}°"
    return ""


def _footprint_from_positions(grid: Grid, positions: np.ndarray) -> np.ndarray:
    """Footprint from cached positions (when the rays are gone): their directions are the rays."""
    gh, gw = grid.shape
    p = positions.reshape(gh, gw, 3) * CV_TO_LOCAL
    norm = np.linalg.norm(p, axis=-1, keepdims=True)
    rays = np.where(norm > 0, p / np.maximum(norm, 1e-12), 0.0)
    # Neighbours on the grid are already `stride` pixels apart.
    return Grid(gw, gh, 1).footprint(rays)


def run(job: ShotJob, runner: Runner, on_progress: Callable[[ShotJob], None] | None = None) -> dict:
    """One synchronous run: resume, request the missing frames, stream them in, finish.

    Bad input reported by the worker raises AddonError before anything is built. A `Cancelled`
    (or any error) after some frames leaves those frames valid and playable, then re-raises.
    """
    todo = job.prepare()
    job.started = time.perf_counter()
    if not todo:
        return job.finish(None)

    def on_event(msg: dict) -> None:
        job.on_event(msg)
        if on_progress is not None:
            on_progress(job)

    try:
        reply = runner(job.request(), on_event)
    except BaseException:
        job.ingest_ready()
        job.close()
        raise
    if not reply.get("ok"):
        job.ingest_ready()
        job.close()
        raise AddonError(reply.get("error") or "the worker failed on the video")
    return job.finish(reply)


def worker_runner(python: str, load: LoadSettings) -> Runner:
    """A runner that uses the add-on's worker process from `python` (started and loaded as
    needed)."""
    from ..worker import client as worker_client

    def runner(request: dict, on_event: Callable[[dict], None]) -> dict:
        worker = worker_client.get_worker(python)
        worker.ensure_loaded(load)
        try:
            reply = worker.request(request, on_event=on_event)
            # Carried along so the end-of-run message can say when the demo model was used.
            reply.setdefault("demo", bool((worker.load_reply or {}).get("demo")))
            if (worker.load_reply or {}).get("note"):   # fast precision fell back to exact
                reply.setdefault("precision_note", worker.load_reply["note"])
            return reply
        except BaseException:
            # A cancelled or failed run must not leave the worker busy on the rest of the frames.
            worker_client.forget(worker)
            raise

    return runner


# -- chunks -----------------------------------------------------------------------------------
def combine(cache_dir: str | os.PathLike, out_tag: str = "shot") -> Path:
    """Join the finished chunks in a cache folder into `<out_tag>.pc2` / `.json` (one shot).

    Chunks (`frames_<first>-<last>.json`, the ranges farm engines cut: 1-44, 45-87, 88-130, or
    single frames) are taken in numeric order of their frames, must share settings apart from
    their range and follow each other without gap or overlap (each starts one step after the
    previous one ends); a gap or an overlap is refused naming its frames and chunks. A chunk
    task run again (retried) resumes its own files, so combining again gives the same shot.
    Returns the new JSON path.
    """
    cache_dir = Path(cache_dir)
    metas = []
    for path in sorted(cache_dir.glob("frames_*.json")):
        meta = load_meta(path)
        if meta is None:
            continue
        if cache_check.check_meta(meta, path).get("version") != META_VERSION:
            continue
        metas.append((path, meta))
    if not metas:
        raise AddonError(f"{cache_dir}: no finished chunks to combine")
    metas.sort(key=lambda pm: (pm[1]["settings"]["video_frames"][0], pm[1]["settings"]["video_frames"][-1]))
    base = metas[0][1]
    keys = ("video", "step", "resolution_level", "lock_lens", "max_vertices", "model")
    records, timeline, frames, parts = [], [], [], []
    for path, meta in metas:
        s = meta["settings"]
        for k in keys:
            if s.get(k) != base["settings"].get(k):
                raise AddonError(f"{path.name}: chunk differs from {metas[0][0].name} in {k}")
        if meta.get("grid") != base.get("grid"):
            raise AddonError(f"{path.name}: chunk grid differs from {metas[0][0].name}")
        if len(meta["records"]) != len(s["video_frames"]):
            raise AddonError(f"{path.name}: chunk is unfinished ({len(meta['records'])} of "
                             f"{len(s['video_frames'])} frames); run it again to finish it")
        if frames:
            _check_follows(parts[-1].with_suffix(".json").name, frames[-1], path.name,
                           s["video_frames"], s["step"])
        cache_check.check_pc2(path.with_suffix(".pc2"), Grid(*meta["grid"]).n_vertices, len(meta["records"]))
        cache_check.check_attrs(attrs.path_for(path.with_suffix(".pc2")), Grid(*meta["grid"]).n_vertices,
                                len(meta["records"]))
        frames += s["video_frames"]
        timeline += s["timeline"]
        records += meta["records"]
        parts.append(path.with_suffix(".pc2"))
    out_pc2 = cache_dir / f"{out_tag}.pc2"
    pc2.concatenate(parts, out_pc2, timeline[0], base["settings"]["step"])
    # Colours and confidence too: fusing or stabilising the combined shot needs them.
    attrs.concatenate(parts, out_pc2, Grid(*base["grid"]).n_vertices,
                      [len(m["records"]) for _, m in metas])
    settings = dict(base["settings"], video_frames=frames, timeline=timeline)
    lenses = [m.get("lens") for _, m in metas if m.get("lens")]
    meta = dict(base, settings=settings, lens=lenses[0] if lenses else None,
                chunks=[p.name for p in parts])
    meta.pop("records", None)
    out_json = cache_dir / f"{out_tag}.json"
    _write_json(out_json, meta)
    _write_records(records_path(out_json), records)
    return out_json


def _check_follows(before: str, last: int, name: str, chunk: list[int], step: int) -> None:
    """A chunk must start one step after the one before it ends: else name the frames."""
    first = chunk[0]
    if first <= last:
        shared = [n for n in chunk if n <= last]
        which = f"frame {shared[0]}" if len(shared) == 1 else f"frames {shared[0]}-{shared[-1]}"
        raise AddonError(f"{name} and {before} overlap on {which}; remove one of them, or the "
                         "chunk that was run with another range")
    if first != last + step:
        gap = list(range(last + step, first, step))
        which = f"frame {gap[0]} is" if len(gap) == 1 else f"frames {gap[0]}-{gap[-1]} are"
        every = f":{step}" if step > 1 else ""
        raise AddonError(f"{which} missing between {before} and {name}; run that chunk "
                         f"(--frames {gap[0]}-{gap[-1]}{every}) into this cache")


def build_from_cache(meta_path: str | os.PathLike, scene=None, blend_dir: str | None = None,
                     outputs: tuple[str, ...] = ("mesh", "points", "camera"),
                     along_camera: str | None = None) -> dict:
    """Objects for a cache made earlier (a combined shot, or a finished chunk); no worker.
    `along_camera`: the animated camera (its name in `scene`) the rig follows, as when the
    chunks were reconstructed along it."""
    scene = scene or bpy.context.scene
    camera = along.check_camera(scene, along_camera)
    meta_path = Path(meta_path)
    meta = load_meta(meta_path)
    if not meta or not meta.get("grid") or not meta.get("records"):
        raise AddonError(f"{meta_path}: not a UniK3D shot cache (or it has no frames yet)")
    cache_check.check_meta(meta, meta_path)
    s = meta["settings"]
    grid = Grid(*meta["grid"])
    pc2_path = meta_path.with_suffix(".pc2")
    cache_check.check_pc2(pc2_path, grid.n_vertices, min(len(meta["records"]), pc2.read_header(pc2_path)["samples"]))
    head, data = pc2.read(pc2_path)
    if head["points"] != grid.n_vertices:
        raise AddonError(f"{pc2_path}: point count {head['points']} does not match the grid")
    positions = np.array(data[0])
    texture = meta["texture"]
    cache = build.relative_path(str(pc2_path), blend_dir)
    objects = build.build_objects(meta.get("name") or meta_path.stem, grid, positions,
                                  _footprint_from_positions(grid, positions), texture, cache,
                                  s["timeline"][0], s["step"], scene, outputs=outputs)
    along.attach(objects["rig"], camera)
    cam = objects.get("camera")
    if cam is not None:
        for i, rec in enumerate(meta["records"][: head["samples"]]):
            if rec.get("lens") is None:
                continue
            if s["lock_lens"]:
                if i == 0:
                    build.apply_lens(cam.data, rec["lens"], None)
            else:
                build.apply_lens(cam.data, rec["lens"], rec["t"])
    objects["collection"]["unik3d_frames_done"] = head["samples"]
    return objects
