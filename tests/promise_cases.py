"""Bad inputs, unwritable outputs and Ctrl-C, tried against the promise every command line here
makes (README, *Exit status*): a refusal is one `error:` line on stderr and exit status 2, an
interrupt 130 and one line, an unexpected failure 1 and one line; never a traceback; nothing
written on a refusal or an interrupt, no existing file changed, no temporary file left beside
the outputs or in the system temp folder.

Each `Case` runs one command (`python -m unik3d_blender` for a photo, a video or `--combine`, or
`python -m model`) in a folder of its own, as its own process group, with TMPDIR pointing into
that folder; `check` then says what broke the promise, if anything. `tests/test_cli_promise.py`
runs one case per pattern and command line; `bench/bench_promise.py` runs all of them and
prints how many kept the promise.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
INTERRUPT_AT = ROOT / "tests" / "interrupt_at.py"
PROGRESS = ("unik3d [", "unik3d video: frame ", "unik3d video: ")
PATTERNS = ("output path", "input = output", "late refusal", "leftovers", "ctrl-c", "bounds", "message")
CLIS = ("image", "prediction", "video", "combine", "model", "batch")


@dataclass
class Case:
    name: str
    pattern: str  # one of PATTERNS
    cli: str  # one of CLIS: what it exercises (prediction: --from-prediction, batch: several photos)
    argv: list[str]  # {d}: the case's folder, {fx}: the shared fixtures
    expect: int = 2
    needle: str = ""  # in the one error line (expect ≠ 0)
    setup: Callable[[Path, Path], None] | None = None
    when: str | None = None  # Ctrl-C moment (tests/interrupt_at.py)
    kept: tuple[str, ...] = ()  # files (globs, in {d}) this run may add: a kept frame cache
    made: tuple[str, ...] = ()  # files a successful run makes (expect 0)
    quick: bool = False  # in tests/test_cli_promise.py as well as in the bench
    timeout: float = 300.0

    @property
    def module(self) -> str:
        return "model" if self.cli == "model" else "unik3d_blender"


# -- fixtures --------------------------------------------------------------------------------------
def _pinhole(w: int = 64, h: int = 48, f: float = 50.0, d: float = 3.0):
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([(u - w / 2) / f, (v - h / 2) / f, np.ones_like(u)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    # A floor 1.5 m below the camera and a wall 3 m ahead: something to stand on.
    with np.errstate(divide="ignore", invalid="ignore"):
        floor = np.where(rays[..., 1] > 1e-6, 1.5 / rays[..., 1], np.inf)
    return rays.astype(np.float32), np.minimum(d / rays[..., 2], floor).astype(np.float32)


def _pano(w: int = 64, h: int = 32):
    u, v = np.meshgrid((np.arange(w) + 0.5) / w, (np.arange(h) + 0.5) / h)
    lon, lat = (u - 0.5) * 2 * np.pi, (v - 0.5) * np.pi
    rays = np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], -1)
    return rays.astype(np.float32), np.full((h, w), 3.0, np.float32)


def make_fixtures(fx: Path, weights: Path | None = None) -> Path:
    """The shared inputs, made once into `fx`: a photo and its prediction, a panorama's, the
    fixture weights (copied from `weights`), a short clip and a finished two-chunk frame cache
    (made with the real video command line when weights are given)."""
    from PIL import Image

    fx.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for name, (rays, dist) in (("pin", _pinhole()), ("pano", _pano())):
        if (fx / f"{name}.npz").exists():
            continue
        h, w = dist.shape
        img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        Image.fromarray(img).save(fx / f"{name}.png")
        np.savez(fx / f"{name}.npz", rays=rays, distance=dist, image=img)
    (fx / "cam.json").write_text(json.dumps({"name": "Pinhole", "params": [50.0, 50.0, 32.0, 24.0]}))
    if not (fx / "plate.mkv").exists():
        from synth.tracked_shot import make_clip

        make_clip(fx / "plate.mkv", n=6)
    if weights is not None and not (fx / "w.safetensors").exists():
        shutil.copyfile(weights, fx / "w.safetensors")
    if weights is not None and not (fx / "cache" / "frames_000002-000002.json").exists():
        for frames, out in (("1", "a"), ("2", "b")):
            res = subprocess.run(
                [
                    PY,
                    "-m",
                    "unik3d_blender",
                    str(fx / "plate.mkv"),
                    "--frames",
                    frames,
                    "--weights",
                    str(fx / "w.safetensors"),
                    "--resolution-level",
                    "0",
                    "--cache",
                    str(fx / "cache"),
                    "-o",
                    str(fx / f"{out}.blend"),
                ],
                cwd=ROOT,
                env=_env(fx),
                capture_output=True,
                text=True,
                timeout=600,
            )
            if res.returncode:
                raise RuntimeError(f"making the frame cache failed: {res.stderr[-2000:]}")
    return fx


def _env(folder: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT), TMPDIR=str(folder / "tmp"))
    env.pop("UNIK3D_DEBUG", None)
    (folder / "tmp").mkdir(parents=True, exist_ok=True)
    return env


# -- running and judging ---------------------------------------------------------------------------
def _snapshot(folder: Path) -> dict[str, str]:
    out = {}
    for path in sorted(folder.rglob("*")):
        rel = path.relative_to(folder).as_posix()
        if rel == "tmp" or rel.startswith("tmp/"):
            continue
        if path.is_symlink() or not path.is_file():
            out[rel] = "dir" if path.is_dir() and not path.is_symlink() else "link"
        else:
            out[rel] = hashlib.sha1(path.read_bytes()).hexdigest()
    return out


@dataclass
class Result:
    case: Case
    returncode: int
    stderr: str
    broken: list[str] = field(default_factory=list)

    @property
    def kept(self) -> bool:
        return not self.broken


def run_case(case: Case, folder: Path, fx: Path) -> Result:
    """Run `case` in `folder` (emptied first) and judge it."""
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    if case.setup is not None:
        case.setup(folder, fx)
    env = _env(folder)
    before = _snapshot(folder)
    argv = [a.format(d=folder, fx=fx) for a in case.argv]
    cmd = [PY, "-m", case.module, *argv]
    if case.when:
        cmd = [PY, str(INTERRUPT_AT), case.when, "-m", case.module, *argv]
    try:
        proc = subprocess.run(
            cmd, cwd=folder, env=env, capture_output=True, text=True, timeout=case.timeout, start_new_session=True
        )
        code, err = proc.returncode, proc.stderr
    except subprocess.TimeoutExpired as exc:
        code, err = (
            -999,
            (exc.stderr or b"").decode("utf-8", "replace") if isinstance(exc.stderr, bytes) else (exc.stderr or ""),
        )
    result = Result(case, code, err)
    result.broken = judge(case, code, err, before, _snapshot(folder), folder)
    return result


def judge(case: Case, code: int, err: str, before: dict, after: dict, folder: Path) -> list[str]:
    import fnmatch

    broken = []
    if code != case.expect:
        broken.append(f"exit status {code}, expected {case.expect}")
    lines = [line for line in err.splitlines() if line.strip()]
    if "Traceback" in err or "Segmentation fault" in err:
        broken.append("a traceback")
    if case.expect != 0:
        others = [line for line in lines if not line.startswith(PROGRESS)]
        if len(others) != 1 or not others[0].startswith("error: "):
            broken.append(f"{len(others)} lines besides progress, expected one error line: {others[:3]}")
        elif case.needle and case.needle not in others[0]:
            broken.append(f"message {others[0]!r} lacks {case.needle!r}")
        if lines and not lines[-1].startswith("error: "):
            broken.append(f"the error is not the last line: {lines[-1]!r}")
    allowed = case.kept + case.made
    for rel, digest in before.items():
        if after.get(rel) != digest and not any(fnmatch.fnmatch(rel, g) for g in case.made):
            broken.append(f"{rel} changed" if rel in after else f"{rel} removed")
    new = [rel for rel in after if rel not in before and not any(fnmatch.fnmatch(rel, g) for g in allowed)]
    if new:
        broken.append(f"left {new[:4]}")
    for glob in case.made:
        if code == 0 and not any(fnmatch.fnmatch(rel, glob) for rel in after):
            broken.append(f"did not make {glob}")
    tmp = sorted(p.name for p in (folder / "tmp").iterdir()) if (folder / "tmp").is_dir() else []
    if tmp:
        broken.append(f"left in the temp folder: {tmp[:4]}")
    return broken


# -- setups ----------------------------------------------------------------------------------------
def _old(*names: str) -> Callable[[Path, Path], None]:
    """Existing outputs the run must leave byte-identical."""

    def setup(d: Path, fx: Path) -> None:
        for name in names:
            (d / name).parent.mkdir(parents=True, exist_ok=True)
            (d / name).write_bytes(b"the user's own " + name.encode())

    return setup


def _copy(*names: str, then: Callable[[Path, Path], None] | None = None) -> Callable[[Path, Path], None]:
    def setup(d: Path, fx: Path) -> None:
        for name in names:
            src = fx / name
            if src.is_dir():
                shutil.copytree(src, d / name)
            else:
                shutil.copyfile(src, d / name)
        if then is not None:
            then(d, fx)

    return setup


def _write(name: str, data: bytes | str) -> Callable[[Path, Path], None]:
    def setup(d: Path, fx: Path) -> None:
        (d / name).parent.mkdir(parents=True, exist_ok=True)
        (d / name).write_bytes(data.encode() if isinstance(data, str) else data)

    return setup


def _both(*setups) -> Callable[[Path, Path], None]:
    def setup(d: Path, fx: Path) -> None:
        for s in setups:
            s(d, fx)

    return setup


def _npz(name: str, **arrays) -> Callable[[Path, Path], None]:
    def setup(d: Path, fx: Path) -> None:
        with np.load(fx / "pin.npz") as base:
            data = {"rays": base["rays"], "distance": base["distance"]}
        for key, value in arrays.items():
            data[key] = value(data) if callable(value) else value
        np.savez(d / name, **{k: v for k, v in data.items() if v is not None})

    return setup


def _kept(*names: str, negative: str = "") -> Callable[[Path, Path], None]:
    """A --prediction folder of a batch made by `_set`: a.npz (pinhole), b.npz (panorama); the
    one named `negative` with its distances negated."""
    def setup(d: Path, fx: Path) -> None:
        (d / "preds").mkdir()
        for name in names:
            with np.load(fx / ("pin.npz" if name == "a" else "pano.npz")) as base:
                data = {k: base[k] for k in base.files}
            if name == negative:
                data["distance"] = -data["distance"]
            np.savez(d / "preds" / f"{name}.npz", **data)

    return setup


def _bomb(d: Path, fx: Path) -> None:
    """An .npz of a few hundred bytes whose arrays claim 100000×100000 pixels."""
    import io

    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False, "shape": (100000, 100000, 3)})
    with zipfile.ZipFile(d / "bomb.npz", "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("rays.npy", header.getvalue() + b"\0" * 64)
        z.writestr("distance.npy", header.getvalue() + b"\0" * 64)


def _cache_edit(edit: Callable[[Path], None]) -> Callable[[Path, Path], None]:
    def setup(d: Path, fx: Path) -> None:
        shutil.copytree(fx / "cache", d / "cache")
        edit(d / "cache")

    return setup


def _json_edit(name: str, change: Callable[[dict], object]) -> Callable[[Path], None]:
    def edit(cache: Path) -> None:
        path = cache / name
        path.write_text(json.dumps(change(json.loads(path.read_text()))))

    return edit


def _truncate(name: str, keep: int) -> Callable[[Path], None]:
    def edit(cache: Path) -> None:
        path = cache / name
        path.write_bytes(path.read_bytes()[:keep])

    return edit


def _nan_positions(cache: Path) -> None:
    for path in cache.glob("frames_*.pc2"):
        raw = bytearray(path.read_bytes())
        body = np.frombuffer(bytes(raw[32:]), "<f4").copy()
        body[:] = np.nan
        path.write_bytes(bytes(raw[:32]) + body.tobytes())


def _link(name: str, target: str, hard: bool = False) -> Callable[[Path, Path], None]:
    def setup(d: Path, fx: Path) -> None:
        src = d / target if (d / target).exists() else fx / target
        (os.link if hard else os.symlink)(src, d / name)

    return setup


# -- the cases -------------------------------------------------------------------------------------
W = ["--weights", "{fx}/w.safetensors", "--resolution-level", "0"]
IMG = ["{fx}/pin.png", *W]
PRED = ["{fx}/pin.png", "--from-prediction", "{fx}/pin.npz"]
PANO = ["{fx}/pano.png", "--from-prediction", "{fx}/pano.npz"]
VID = ["{fx}/plate.mkv", "--frames", "1-2", *W]
COMB = ["--combine", "{d}/cache"]
MODEL = ["--weights", "{fx}/w.safetensors", "--image", "{fx}/pin.png", "--resolution-level", "0"]
BATCH = ["{d}/set", *W]   # a folder of two photos (see _set)
UNWRITABLE = {"proc": "/proc", "sys": "/sys/kernel"}


def _set(d: Path, fx: Path) -> None:
    """The folder of a batch: two photos (the fixtures' pinhole and panorama pictures)."""
    (d / "set").mkdir()
    shutil.copyfile(fx / "pin.png", d / "set" / "a.png")
    shutil.copyfile(fx / "pano.png", d / "set" / "b.png")


def cases() -> list[Case]:
    out: list[Case] = []
    add = out.append

    # 1. Outputs that cannot be written: refused by name (the final path) before any work.
    image_outputs = [
        ("-o", "r.blend"),
        ("--ply", "r.ply"),
        ("--glb", "r.glb"),
        ("--preview", "r.png"),
        ("--turntable", "r.mp4"),
        ("--prediction", "r.npz"),
        ("--camera-json", "r.json"),
        ("--export-camera", "r.abc"),
        ("--passes", "r.exr"),
        ("--export-scene", "r.usda"),
    ]
    for where, folder in UNWRITABLE.items():
        for opt, name in image_outputs:
            for cli, base in (("image", IMG), ("prediction", PRED)):
                if cli == "prediction" and opt == "--prediction":
                    continue
                argv = [*base, "-o", "{d}/r.blend"] if opt != "-o" else [*base]
                argv += [opt, f"{folder}/{name}"]
                add(
                    Case(
                        f"{cli} {opt} under {folder}",
                        "output path",
                        cli,
                        argv,
                        needle=f"{folder}/{name}",
                        quick=(opt in ("-o", "--turntable") and where == "proc"),
                    )
                )
        add(
            Case(
                f"image --stmap {folder}",
                "output path",
                "prediction",
                [*PRED, "-o", "{d}/r.blend", "--stmap", folder],
                needle=folder,
            )
        )
        add(
            Case(
                f"video -o under {folder}",
                "output path",
                "video",
                [*VID, "-o", f"{folder}/v.blend"],
                needle=f"{folder}/v.blend",
                quick=where == "proc",
            )
        )
        add(
            Case(
                f"video --fuse-ply under {folder}",
                "output path",
                "video",
                [*VID, "--fuse", "1", "--fuse-ply", f"{folder}/f.ply", "-o", "{d}/v.blend"],
                needle=f"{folder}/f.ply",
            )
        )
        for opt, name in (("--passes", ""), ("--export-scene", "/s.usda")):
            add(
                Case(
                    f"video {opt} under {folder}",
                    "output path",
                    "video",
                    [*VID, opt, f"{folder}{name}", "-o", "{d}/v.blend"],
                    needle=folder,
                )
            )
        add(
            Case(
                f"combine -o under {folder}",
                "output path",
                "combine",
                [*COMB, "-o", f"{folder}/v.blend"],
                setup=_copy("cache"),
                needle=f"{folder}/v.blend",
                quick=where == "proc",
            )
        )
        add(
            Case(
                f"combine --fuse-ply under {folder}",
                "output path",
                "combine",
                [*COMB, "--fuse", "1", "--fuse-ply", f"{folder}/f.ply", "-o", "{d}/v.blend"],
                setup=_copy("cache"),
                needle=f"{folder}/f.ply",
            )
        )
        add(
            Case(
                f"model --out under {folder}",
                "output path",
                "model",
                [*MODEL, "--out", f"{folder}/p.npz"],
                needle=f"{folder}/p.npz",
                quick=where == "proc",
            )
        )
        add(
            Case(
                f"model --ply under {folder}",
                "output path",
                "model",
                [*MODEL, "--out", "{d}/p.npz", "--ply", f"{folder}/p.ply"],
                needle=f"{folder}/p.ply",
            )
        )
    for cli, base, out_opt, name in (
        ("image", PRED, "-o", "r.blend"),
        ("video", VID, "-o", "v.blend"),
        ("model", MODEL, "--out", "p.npz"),
    ):
        add(
            Case(
                f"{cli} {out_opt} in a missing folder",
                "output path",
                cli if cli != "image" else "prediction",
                [*base, out_opt, "{d}/no/such/" + name],
                needle="does not exist",
                quick=cli != "image",
            )
        )
        add(
            Case(
                f"{cli} {out_opt} is a folder",
                "output path",
                cli if cli != "image" else "prediction",
                [*base, out_opt, "{d}/" + name],
                setup=lambda d, fx, n=name: (d / n).mkdir(),
                needle="",
                quick=True,
            )
        )
        add(
            Case(
                f"{cli} {out_opt} is a device",
                "output path",
                cli if cli != "image" else "prediction",
                [*base, out_opt, "/dev/null"],
                needle="/dev/null",
            )
        )
    add(
        Case(
            "image --stmap is a file",
            "output path",
            "prediction",
            [*PRED, "-o", "{d}/r.blend", "--stmap", "{d}/maps"],
            setup=_write("maps", "x"),
            needle="is a file, not a folder",
            quick=True,
        )
    )
    add(
        Case(
            "image -o wrong ending",
            "output path",
            "prediction",
            [*PRED, "-o", "{d}/r.txt"],
            needle="must end in .blend",
        )
    )

    # 2. An output that is also an input, by name (also through a link), in every command line.
    add(
        Case(
            "image --preview over the photo",
            "input = output",
            "image",
            ["{d}/pin.png", *W, "-o", "{d}/r.blend", "--preview", "{d}/pin.png"],
            setup=_copy("pin.png"),
            needle="--preview would overwrite the input (the image)",
        )
    )
    add(
        Case(
            "prediction --prediction over --from-prediction",
            "input = output",
            "prediction",
            ["{fx}/pin.png", "--from-prediction", "{d}/p.npz", "-o", "{d}/r.blend", "--prediction", "{d}/p.npz"],
            setup=_copy("pin.npz", then=lambda d, fx: os.replace(d / "pin.npz", d / "p.npz")),
            needle="--prediction would overwrite the input (--from-prediction)",
            quick=True,
        )
    )
    add(
        Case(
            "prediction --camera-json over --camera",
            "input = output",
            "image",
            [*IMG, "--camera", "{d}/cam.json", "-o", "{d}/r.blend", "--camera-json", "{d}/cam.json"],
            setup=_copy("cam.json"),
            needle="--camera-json would overwrite the input (--camera)",
        )
    )
    add(
        Case(
            "prediction --prediction through a link to --from-prediction",
            "input = output",
            "prediction",
            [*PRED[:2], "{d}/p.npz", "-o", "{d}/r.blend", "--prediction", "{d}/link.npz"],
            setup=_both(
                _copy("pin.npz", then=lambda d, fx: os.replace(d / "pin.npz", d / "p.npz")), _link("link.npz", "p.npz")
            ),
            needle="would overwrite the input",
        )
    )
    add(
        Case(
            "prediction --prediction hard link of --from-prediction",
            "input = output",
            "prediction",
            [*PRED[:2], "{d}/p.npz", "-o", "{d}/r.blend", "--prediction", "{d}/hard.npz"],
            setup=_both(
                _copy("pin.npz", then=lambda d, fx: os.replace(d / "pin.npz", d / "p.npz")),
                _link("hard.npz", "p.npz", hard=True),
            ),
            needle="would overwrite the input",
        )
    )
    add(
        Case(
            "prediction --preview over the photo via ..",
            "input = output",
            "prediction",
            [
                "{d}/pin.png",
                "--from-prediction",
                "{fx}/pin.npz",
                "-o",
                "{d}/r.blend",
                "--preview",
                "{d}/sub/../pin.png",
            ],
            setup=_both(_copy("pin.png"), lambda d, fx: (d / "sub").mkdir()),
            needle="would overwrite the input",
        )
    )
    add(
        Case(
            "video -o over --open",
            "input = output",
            "video",
            [*VID, "--open", "{d}/t.blend", "-o", "{d}/t.blend"],
            setup=_copy("a.blend", then=lambda d, fx: os.replace(d / "a.blend", d / "t.blend")),
            needle="-o would overwrite the input (--open)",
            quick=True,
        )
    )
    add(
        Case(
            "combine -o over --open",
            "input = output",
            "combine",
            [*COMB, "--open", "{d}/t.blend", "-o", "{d}/t.blend"],
            setup=_copy("cache", then=_copy("a.blend", then=lambda d, fx: os.replace(d / "a.blend", d / "t.blend"))),
            needle="-o would overwrite the input (--open)",
            quick=True,
        )
    )
    add(
        Case(
            "model --out over the image",
            "input = output",
            "model",
            ["--image", "{d}/pin.npy", "--out", "{d}/pin.npy", *MODEL[:2]],
            setup=lambda d, fx: np.save(d / "pin.npy", np.zeros((8, 8, 3), np.uint8)),
            needle="--out would overwrite the input",
            quick=True,
        )
    )
    add(
        Case(
            "model --ply over the image",
            "input = output",
            "model",
            ["--image", "{d}/pin.png", "--out", "{d}/p.npz", "--ply", "{d}/pin.png", *MODEL[:2]],
            setup=_copy("pin.png"),
            needle="--ply would overwrite the input",
        )
    )
    add(
        Case(
            "model --out over --camera",
            "input = output",
            "model",
            [*MODEL, "--camera", "{d}/cam.json", "--out", "{d}/cam.json"],
            setup=_copy("cam.json"),
            needle="--out would overwrite the input (--camera)",
        )
    )
    add(
        Case(
            "model --out over --rays",
            "input = output",
            "model",
            [*MODEL, "--rays", "{d}/rays.npy", "--out", "{d}/rays.npy"],
            setup=lambda d, fx: np.save(d / "rays.npy", np.zeros((48, 64, 3), np.float32)),
            needle="--out would overwrite the input (--rays)",
        )
    )
    add(
        Case(
            "model --out over --weights",
            "input = output",
            "model",
            ["--image", "{fx}/pin.png", "--weights", "{d}/w.safetensors", "--out", "{d}/w.safetensors"],
            setup=_write("w.safetensors", b"weights"),
            needle="--out would overwrite the input (--weights)",
        )
    )
    add(
        Case(
            "model --out and --ply one file",
            "input = output",
            "model",
            [*MODEL, "--out", "{d}/p.npz", "--ply", "{d}/p.npz"],
            needle="name the same file",
        )
    )

    # 3. Refusals found late leave every existing output byte-identical (and write nothing).
    add(
        Case(
            "panorama with --stmap",
            "late refusal",
            "prediction",
            [*PANO, "-o", "{d}/r.blend", "--stmap", "{d}/maps", "--ply", "{d}/r.ply"],
            setup=_both(_old("r.blend", "r.ply"), lambda d, fx: (d / "maps").mkdir()),
            needle="no pinhole can show it",
            quick=True,
        )
    )
    add(
        Case(
            "mesh step larger than the photo, network",
            "late refusal",
            "image",
            [*IMG, "-o", "{d}/r.blend", "--mesh-step", "100000", "--glb", "{d}/r.glb"],
            setup=_old("r.blend", "r.glb"),
            needle="mesh step 100000 is too large",
            quick=True,
        )
    )
    add(
        Case(
            "floor asked where there is none",
            "late refusal",
            "prediction",
            ["{fx}/pin.png", "--from-prediction", "{d}/wall.npz", "--align", "floor", "-o", "{d}/r.blend"],
            setup=_both(
                _old("r.blend"), _npz("wall.npz", distance=lambda a: (3.0 / a["rays"][..., 2]).astype(np.float32))
            ),
            needle="no floor found",
        )
    )
    add(
        Case(
            "along a camera that is not in the file",
            "late refusal",
            "combine",
            [*COMB, "--open", "{fx}/a.blend", "--along-camera", "Nope", "-o", "{d}/shot.blend"],
            setup=_both(_old("shot.blend"), _copy("cache")),
            needle="Nope",
            quick=True,
        )
    )
    add(
        Case(
            "video fuse voxel too fine",
            "late refusal",
            "video",
            [*VID, "--fuse", "1", "--fuse-voxel", "1e-9", "-o", "{d}/v.blend"],
            setup=_old("v.blend"),
            needle="fuse: voxel size 1e-09 m must be between",
            quick=True,
        )
    )
    add(
        Case(
            "combine fuse voxel too fine",
            "late refusal",
            "combine",
            [*COMB, "--fuse", "1", "--fuse-voxel", "1e-9", "-o", "{d}/v.blend"],
            setup=_both(_old("v.blend"), _copy("cache")),
            needle="must be between",
        )
    )

    # 4. What a run leaves: nothing but its outputs (and a video's frame cache).
    add(
        Case(
            "exact rig leaves no .oso",
            "leftovers",
            "prediction",
            [*PRED, "--exact-rig", "always", "-o", "{d}/r.blend"],
            expect=0,
            made=("r.blend",),
            quick=True,
        )
    )
    add(
        Case(
            "exact rig on the network leaves no .oso",
            "leftovers",
            "image",
            [*IMG, "--exact-rig", "always", "-o", "{d}/r.blend", "--ply", "{d}/r.ply"],
            expect=0,
            made=("r.blend", "r.ply"),
        )
    )
    add(
        Case(
            "every image extra, nothing else",
            "leftovers",
            "prediction",
            [
                *PRED,
                "-o",
                "{d}/r.blend",
                "--ply",
                "{d}/r.ply",
                "--glb",
                "{d}/r.glb",
                "--camera-json",
                "{d}/c.json",
                "--stmap",
                "{d}/maps",
                "--prediction",
                "{d}/p.npz",
            ],
            setup=lambda d, fx: (d / "maps").mkdir(),
            expect=0,
            made=("r.blend", "r.ply", "r.glb", "c.json", "p.npz", "maps/*"),
        )
    )
    add(
        Case(
            "video leaves no .blend1",
            "leftovers",
            "video",
            [*VID, "-o", "{d}/v.blend"],
            expect=0,
            made=("v.blend", "plate_unik3d", "plate_unik3d/frames_*"),
            quick=True,
        )
    )
    add(
        Case(
            "combine leaves no .blend1",
            "leftovers",
            "combine",
            [*COMB, "-o", "{d}/shot.blend"],
            setup=_copy("cache"),
            expect=0,
            made=("shot.blend", "cache/shot.*"),
            quick=True,
        )
    )
    add(
        Case(
            "combine of a cut-short point cache",
            "leftovers",
            "combine",
            [*COMB, "-o", "{d}/shot.blend"],
            setup=_cache_edit(_truncate("frames_000002-000002.pc2", 200)),
            needle="cut short",
            quick=True,
        )
    )
    add(
        Case(
            "a cut-short movie",
            "leftovers",
            "video",
            ["{d}/short.mkv", "--frames", "1-5", *W, "-o", "{d}/v.blend"],
            setup=lambda d, fx: (d / "short.mkv").write_bytes((fx / "plate.mkv").read_bytes()[:700]),
            needle="",
            quick=True,
        )
    )
    add(
        Case(
            "fuse refused before any frame",
            "leftovers",
            "video",
            [*VID, "--fuse", "1", "--fuse-mesh-voxel", "1e-9", "-o", "{d}/v.blend"],
            needle="mesh voxel size",
        )
    )
    add(
        Case(
            "a movie that is not one",
            "leftovers",
            "video",
            ["{d}/junk.mp4", "--frames", "1-3", *W, "-o", "{d}/v.blend"],
            setup=_write("junk.mp4", "not a movie at all\n"),
            needle="not a readable video",
            quick=True,
        )
    )

    # 5. Ctrl-C: a real SIGINT to the process group at each stage.
    stages = [
        ("bpy import", "import:bl_operators"),
        ("Cycles registration", "import:cycles.properties"),
        ("build", "call:geometry/points.py:build_points_object"),
        ("save", "op:wm.save_as_mainfile"),
    ]
    for stage, when in stages:
        add(
            Case(
                f"Ctrl-C during {stage}",
                "ctrl-c",
                "prediction",
                [*PRED, "-o", "{d}/r.blend", "--ply", "{d}/r.ply"],
                setup=_old("r.blend"),
                when=when,
                expect=130,
                needle="interrupted; nothing written",
                quick=True,
            )
        )
    add(
        Case(
            "Ctrl-C just after wrote",
            "ctrl-c",
            "prediction",
            [*PRED, "-o", "{d}/r.blend"],
            when="stderr:wrote ",
            expect=130,
            needle="after every output had been written",
            made=("r.blend",),
            quick=True,
        )
    )
    for stage, when in [
        ("bpy import", "import:bl_operators"),
        ("Cycles registration", "import:cycles.properties"),
        ("worker start", "call:worker/client.py:ensure_loaded"),
        ("network", "stderr:network"),
        ("build", "call:pipeline/build.py:_rig"),
        ("save", "op:wm.save_as_mainfile"),
    ]:
        add(
            Case(
                f"Ctrl-C during {stage}",
                "ctrl-c",
                "image",
                [*IMG, "--exact-rig", "always", "-o", "{d}/r.blend"],
                setup=_old("r.blend"),
                when=when,
                expect=130,
                needle="interrupted; nothing written",
                quick=stage in ("network", "save"),
            )
        )
    for stage, when in [
        ("bpy import", "import:bl_operators"),
        ("Cycles registration", "import:cycles.properties"),
        ("the first frame", "stderr:frame 1 ("),
        ("save", "op:wm.save_as_mainfile"),
    ]:
        add(
            Case(
                f"Ctrl-C during {stage}",
                "ctrl-c",
                "video",
                [*VID, "-o", "{d}/v.blend"],
                setup=_old("v.blend"),
                when=when,
                expect=130,
                needle="interrupted",
                kept=("plate_unik3d", "plate_unik3d/frames_*"),
                quick=stage == "the first frame",
            )
        )
    add(
        Case(
            "Ctrl-C just after the summary",
            "ctrl-c",
            "video",
            [*VID, "-o", "{d}/v.blend"],
            when="stderr:frames →",
            expect=130,
            needle="after every output had been written",
            made=("v.blend", "plate_unik3d", "plate_unik3d/frames_*"),
        )
    )
    add(
        Case(
            "Ctrl-C just after wrote",
            "ctrl-c",
            "image",
            [*IMG, "-o", "{d}/r.blend"],
            when="stderr:wrote ",
            expect=130,
            needle="after every output had been written",
            made=("r.blend",),
        )
    )
    add(
        Case(
            "Ctrl-C mid-run says how to resume",
            "ctrl-c",
            "video",
            [*VID, "-o", "{d}/v.blend"],
            when="stderr:frame 1 (",
            expect=130,
            needle="run the same command again to resume",
            kept=("plate_unik3d", "plate_unik3d/frames_*"),
        )
    )
    for stage, when in [
        ("bpy import", "import:bl_operators"),
        ("save", "op:wm.save_as_mainfile"),
        ("after the summary", "stderr:combined "),
    ]:
        add(
            Case(
                f"Ctrl-C during {stage}",
                "ctrl-c",
                "combine",
                [*COMB, "-o", "{d}/shot.blend"],
                setup=_both(_old("shot.blend"), _copy("cache")),
                when=when,
                expect=130,
                needle="interrupted",
                kept=("cache/shot.*",) if stage == "after the summary" else (),
                made=("shot.blend",) if stage == "after the summary" else (),
                quick=stage == "save",
            )
        )
    for stage, when in [
        ("torch import", "import:torch"),
        ("network", "call:model/predictor.py:predict"),
        ("write", "call:model/runner.py:write_ply"),
    ]:
        add(
            Case(
                f"Ctrl-C during {stage}",
                "ctrl-c",
                "model",
                [*MODEL, "--out", "{d}/p.npz", "--ply", "{d}/p.ply"],
                setup=_old("p.npz"),
                when=when,
                expect=130,
                needle="interrupted; nothing written",
                quick=stage == "network",
            )
        )

    # 6. Bounds: values that would give a degenerate scene are refused in one line.
    for value in ("1e308", "1e-300", "0", "-1", "nan", "inf", "1e4", "abc"):
        add(
            Case(
                f"--scale {value}",
                "bounds",
                "prediction",
                [*PRED, "-o", "{d}/r.blend", "--scale", value],
                needle="scale",
                quick=value == "1e308",
            )
        )
    for opt in ("--points-step", "--mesh-step"):
        for value in ("100000", "0", "-3", "2.5"):
            add(
                Case(
                    f"{opt} {value}",
                    "bounds",
                    "prediction",
                    [*PRED, "-o", "{d}/r.blend", opt, value],
                    needle="step",
                    quick=value == "100000",
                )
            )
    for params, quick in (
        ([1e30, 1e30, 32, 24], True),
        ([0, 50, 32, 24], False),
        ([50, 50, 1e30, 24], False),
        ([-5, 50, 32, 24], False),
    ):
        add(
            Case(
                f"camera {params}",
                "bounds",
                "image",
                [*IMG, "--camera", "{d}/c.json", "-o", "{d}/r.blend"],
                setup=_write("c.json", json.dumps({"name": "Pinhole", "params": params})),
                needle="camera",
                quick=quick,
            )
        )
        add(
            Case(
                f"model camera {params}",
                "bounds",
                "model",
                [*MODEL, "--camera", "{d}/c.json", "--out", "{d}/p.npz"],
                setup=_write("c.json", json.dumps({"name": "Pinhole", "params": params})),
                needle="camera",
            )
        )
    for value in (1e38, 1e-30, 5e6):
        add(
            Case(
                f"distances of {value:g} m",
                "bounds",
                "prediction",
                ["{fx}/pin.png", "--from-prediction", "{d}/p.npz", "-o", "{d}/r.blend"],
                setup=_npz("p.npz", distance=lambda a, v=value: np.full_like(a["distance"], v)),
                needle="distances lie outside",
                quick=value == 1e38,
            )
        )
    for opt, value in (
        ("--fuse-voxel", "1e-9"),
        ("--fuse-voxel", "1e9"),
        ("--fuse-mesh-voxel", "1e-9"),
        ("--fuse-voxel", "nan"),
    ):
        extra = ["--fuse-mesh"] if opt == "--fuse-mesh-voxel" else []
        add(
            Case(
                f"video {opt} {value}",
                "bounds",
                "video",
                [*VID, "--fuse", "1", *extra, opt, value, "-o", "{d}/v.blend"],
                needle="voxel",
            )
        )
        add(
            Case(
                f"combine {opt} {value}",
                "bounds",
                "combine",
                [*COMB, "--fuse", "1", *extra, opt, value, "-o", "{d}/v.blend"],
                setup=_copy("cache"),
                needle="voxel",
            )
        )
    add(
        Case(
            "combined positions all NaN",
            "bounds",
            "combine",
            [*COMB, "-o", "{d}/shot.blend"],
            setup=_cache_edit(_nan_positions),
            needle="no finite position",
            quick=True,
        )
    )
    add(
        Case(
            "combined colours cut short",
            "bounds",
            "combine",
            [*COMB, "-o", "{d}/shot.blend"],
            setup=_cache_edit(_truncate("frames_000002-000002.attrs", 10)),
            needle="colours for 0 of 1 frames",
        )
    )
    for cli, base, target in (
        ("prediction", PRED, ["-o", "{d}/r.blend"]),
        ("video", VID[:3] + W[:2], ["-o", "{d}/v.blend"]),
        ("model", MODEL[:4], ["--out", "{d}/p.npz"]),
    ):
        for level in ("11", "-1", "x", "4.5"):
            add(
                Case(
                    f"{cli} resolution level {level}",
                    "bounds",
                    cli,
                    [*base, "--resolution-level", level, *target],
                    needle="0–9",
                    quick=level == "-1",
                )
            )
    for opt, value in (
        ("--step", "0"),
        ("--max-vertices", "0"),
        ("--lens-samples", "0"),
        ("--fuse", "0"),
        ("--frames", "0-3"),
        ("--frames", "5-2"),
        ("--frames", "1-400"),
    ):
        add(
            Case(
                f"video {opt} {value}",
                "bounds",
                "video",
                [*VID[:1], *W, *(["--frames", "1-2"] if opt != "--frames" else []), opt, value, "-o", "{d}/v.blend"],
                needle="",
            )
        )

    # 7. Messages and exit statuses for bad input: one line that names the thing.
    add(
        Case(
            ".npy renamed .npz",
            "message",
            "prediction",
            ["{fx}/pin.png", "--from-prediction", "{d}/p.npz", "-o", "{d}/r.blend"],
            setup=lambda d, fx: (np.save(d / "p.npy", np.zeros((4, 4))), os.replace(d / "p.npy", d / "p.npz")),
            needle="a .npy file",
            quick=True,
        )
    )
    add(
        Case(
            "declared-size bomb",
            "message",
            "prediction",
            ["{fx}/pin.png", "--from-prediction", "{d}/bomb.npz", "-o", "{d}/r.blend"],
            setup=_bomb,
            needle="declares shape 100000×100000×3",
            quick=True,
        )
    )
    add(
        Case(
            "prediction of pickled objects",
            "message",
            "prediction",
            ["{fx}/pin.png", "--from-prediction", "{d}/p.npz", "-o", "{d}/r.blend"],
            setup=lambda d, fx: np.savez(
                d / "p.npz", rays=np.array([{"a": 1}], dtype=object), distance=np.array([None], dtype=object)
            ),
            needle="not a readable prediction",
        )
    )
    add(
        Case(
            "empty prediction file",
            "message",
            "prediction",
            ["{fx}/pin.png", "--from-prediction", "{d}/p.npz", "-o", "{d}/r.blend"],
            setup=_write("p.npz", b""),
            needle="not a prediction .npz",
        )
    )
    add(
        Case(
            "prediction for another size",
            "message",
            "prediction",
            ["{fx}/pano.png", "--from-prediction", "{fx}/pin.npz", "-o", "{d}/r.blend"],
            needle="",
        )
    )
    add(
        Case(
            "rays that are not unit",
            "message",
            "prediction",
            ["{fx}/pin.png", "--from-prediction", "{d}/p.npz", "-o", "{d}/r.blend"],
            setup=_npz("p.npz", rays=lambda a: a["rays"] * 2),
            needle="unit vectors",
        )
    )
    add(
        Case(
            "--open of a file that is not a .blend",
            "message",
            "video",
            [*VID, "--open", "{d}/t.blend", "-o", "{d}/v.blend"],
            setup=_write("t.blend", "not a blend\n"),
            needle="not a .blend file",
            quick=True,
        )
    )
    add(
        Case(
            "--open of a missing file",
            "message",
            "combine",
            [*COMB, "--open", "{d}/none.blend", "-o", "{d}/v.blend"],
            setup=_copy("cache"),
            needle=".blend file not found",
        )
    )
    add(
        Case(
            "--open of a cut-short .blend",
            "message",
            "combine",
            [*COMB, "--open", "{d}/t.blend", "-o", "{d}/v.blend"],
            setup=_copy("cache", then=lambda d, fx: (d / "t.blend").write_bytes((fx / "a.blend").read_bytes()[:300])),
            needle="t.blend",
        )
    )
    add(
        Case(
            "video -o is a directory",
            "message",
            "video",
            [*VID, "-o", "{d}/v.blend"],
            setup=lambda d, fx: (d / "v.blend").mkdir(),
            needle="is a directory",
        )
    )
    add(
        Case(
            "video -o in a missing folder (like the image command)",
            "message",
            "video",
            [*VID, "-o", "{d}/new/v.blend"],
            needle="does not exist",
        )
    )
    for what, change in (
        ("a list", lambda m: [m]),
        ("a huge grid", lambda m: dict(m, grid=[100000, 100000, 1])),
        ("a grid of strings", lambda m: dict(m, grid=["a", "b", "c"])),
        ("no settings", lambda m: {k: v for k, v in m.items() if k != "settings"}),
        ("frames not numbers", lambda m: dict(m, settings=dict(m["settings"], video_frames="12"))),
        ("a step of 0", lambda m: dict(m, settings=dict(m["settings"], step=0))),
    ):
        add(
            Case(
                f"combine cache JSON with {what}",
                "message",
                "combine",
                [*COMB, "-o", "{d}/v.blend"],
                setup=_cache_edit(_json_edit("frames_000002-000002.json", change)),
                needle="not a UniK3D shot cache",
                quick=what == "a huge grid",
            )
        )
    add(
        Case(
            "combine of a folder without chunks",
            "message",
            "combine",
            [*COMB, "-o", "{d}/v.blend"],
            setup=lambda d, fx: (d / "cache").mkdir(),
            needle="no finished chunks",
        )
    )
    add(
        Case(
            "combine of a missing folder",
            "message",
            "combine",
            [*COMB, "-o", "{d}/v.blend"],
            needle="cache folder not found",
        )
    )
    add(
        Case(
            "combine with an unfinished chunk",
            "message",
            "combine",
            [*COMB, "-o", "{d}/v.blend"],
            setup=_cache_edit(_truncate("frames_000002-000002.frames.jsonl", 0)),
            needle="unfinished",
        )
    )
    add(
        Case(
            "an unreadable movie's frames",
            "message",
            "video",
            ["{d}/junk.mp4", "--frames", "1-3", *W, "-o", "{d}/v.blend"],
            setup=_write("junk.mp4", "junk"),
            needle="not a readable video",
        )
    )
    add(
        Case(
            "an unreadable movie, all frames",
            "message",
            "video",
            ["{d}/junk.mp4", *W, "-o", "{d}/v.blend"],
            setup=_write("junk.mp4", "junk"),
            needle="Blender cannot read this movie",
        )
    )
    add(
        Case(
            "video not found",
            "message",
            "video",
            ["{d}/none.mp4", "--frames", "1-3", "-o", "{d}/v.blend"],
            needle="video file not found",
        )
    )
    add(
        Case(
            "fuse mesh voxel message",
            "message",
            "video",
            [*VID, "--fuse", "1", "--fuse-mesh", "--fuse-mesh-voxel", "0.0001", "-o", "{d}/v.blend"],
            needle="0.0001 m",
        )
    )
    add(Case("image not found", "message", "image", ["{d}/none.png", *W, "-o", "{d}/r.blend"], needle="no such file"))
    add(
        Case(
            "image is text",
            "message",
            "image",
            ["{d}/t.png", *W, "-o", "{d}/r.blend"],
            setup=_write("t.png", "text"),
            needle="t.png",
        )
    )
    add(
        Case(
            "camera JSON invalid",
            "message",
            "image",
            [*IMG, "--camera", "{d}/c.json", "-o", "{d}/r.blend"],
            setup=_write("c.json", "{nope"),
            needle="not a camera JSON",
        )
    )
    add(
        Case(
            "model image is text",
            "message",
            "model",
            ["--image", "{d}/t.png", "--out", "{d}/p.npz", *MODEL[:2]],
            setup=_write("t.png", "text"),
            needle="t.png",
        )
    )
    add(
        Case(
            "model rays of another size",
            "message",
            "model",
            [*MODEL, "--rays", "{d}/r.npy", "--out", "{d}/p.npz"],
            setup=lambda d, fx: np.save(d / "r.npy", np.ones((4, 4, 3), np.float32)),
            needle="ray map shape",
        )
    )
    add(
        Case(
            "model weights missing",
            "message",
            "model",
            ["--image", "{fx}/pin.png", "--weights", "{d}/none.safetensors", "--out", "{d}/p.npz"],
            needle="none.safetensors",
        )
    )
    add(
        Case(
            "the demo model's note stays off a late refusal",
            "message",
            "image",
            ["{fx}/pin.png", "--resolution-level", "0", "--mesh-step", "100000", "-o", "{d}/r.blend"],
            needle="mesh step 100000 is too large",
        )
    )
    # 8. Several photos in one run: every pattern, the outputs per photo in a folder.
    add(Case("batch -o under /proc", "output path", "batch", [*BATCH, "-o", "/proc/r.blend"], setup=_set,
             needle="/proc/r.blend", quick=True))
    add(Case("batch --ply a file with two photos", "output path", "batch",
             [*BATCH, "-o", "{d}/r.blend", "--ply", "{d}/r.ply"], setup=_set, needle="names an existing folder",
             quick=True))
    add(Case("batch --ply a folder under /proc", "output path", "batch",
             [*BATCH, "-o", "{d}/r.blend", "--ply", "/proc"], setup=_set, needle="/proc"))
    add(Case("batch --preview into the photos' folder", "input = output", "batch",
             [*BATCH, "-o", "{d}/r.blend", "--preview", "{d}/set"], setup=_set,
             needle="--preview would overwrite the input (photo 1, a.png)", quick=True))
    add(Case("batch mesh step larger than the photos", "late refusal", "batch",
             [*BATCH, "-o", "{d}/r.blend", "--mesh-step", "100000", "--ply", "{d}/plys"],
             setup=_both(_set, _old("r.blend", "plys/a.ply")), needle="mesh step 100000 is too large",
             quick=True))
    add(Case("batch of two leaves its outputs only", "leftovers", "batch",
             [*BATCH, "--exact-rig", "always", "-o", "{d}/r.blend", "--ply", "{d}/plys", "--prediction", "{d}/plys"],
             setup=_both(_set, lambda d, fx: (d / "plys").mkdir()), expect=0,
             made=("r.blend", "plys/a.ply", "plys/b.ply", "plys/a.npz", "plys/b.npz"), quick=True))
    for stage, when in (("the second photo's network", "stderr:photo 2/2 b.png: network"),
                        ("save", "op:wm.save_as_mainfile")):
        add(Case(f"batch Ctrl-C during {stage}", "ctrl-c", "batch",
                 [*BATCH, "-o", "{d}/r.blend", "--ply", "{d}/plys"],
                 setup=_both(_set, _old("r.blend", "plys/a.ply")), when=when, expect=130,
                 needle="interrupted; nothing written", quick=stage != "save"))
    add(Case("batch --scale 1e308", "bounds", "batch", [*BATCH, "-o", "{d}/r.blend", "--scale", "1e308"],
             setup=_set, needle="scale", quick=True))
    add(Case("batch with a broken photo", "message", "batch", [*BATCH, "-o", "{d}/r.blend"],
             setup=_both(_set, _write("set/c.png", b"\x89PNG\r\n\x1a\n not the rest of one")),
             needle="c.png: broken PNG image", quick=True))
    add(Case("batch of an empty folder", "message", "batch", ["{d}/set", *W, "-o", "{d}/r.blend"],
             setup=lambda d, fx: (d / "set").mkdir(), needle="no photos in this folder"))
    # Built again from the folder --prediction kept (<photo name>.npz each), without the network.
    add(Case("batch --from-prediction folder without one photo's file", "message", "batch",
             ["{d}/set", "--from-prediction", "{d}/preds", "-o", "{d}/r.blend"],
             setup=_both(_set, _kept("a")), needle="b.npz: no prediction for photo 2, b.png", quick=True))
    add(Case("batch --prediction over its --from-prediction folder", "input = output", "batch",
             ["{d}/set", "--from-prediction", "{d}/preds", "--prediction", "{d}/preds", "-o", "{d}/r.blend"],
             setup=_both(_set, _kept("a", "b")),
             needle="--prediction would overwrite the input (--from-prediction, photo 1)", quick=True))
    add(Case("batch --from-prediction with a bad value in the second file", "late refusal", "batch",
             ["{d}/set", "--from-prediction", "{d}/preds", "-o", "{d}/r.blend", "--ply", "{d}/plys"],
             setup=_both(_set, _kept("a", "b", negative="b"), _old("r.blend", "plys/a.ply")),
             needle="b.npz: key 'distance' has"))
    return out


def run_all(base: Path, fx: Path, chosen: list[Case] | None = None, say=print, show: bool = False) -> list[Result]:
    results = []
    for k, case in enumerate(chosen if chosen is not None else cases()):
        result = run_case(case, base / f"case_{k:03d}", fx)
        results.append(result)
        say(
            f"{'kept  ' if result.kept else 'BROKEN'} [{case.pattern} / {case.cli}] {case.name}"
            + ("" if result.kept else f": {'; '.join(result.broken)}")
        )
        if show:
            lines = [line for line in result.stderr.splitlines() if line.strip()]
            say(f"        {result.returncode}: {lines[-1] if lines else ''}")
    return results
