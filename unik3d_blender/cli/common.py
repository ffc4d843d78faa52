"""What the command lines share: an argument parser whose errors are one line, numbers taken as
typed (so the options' own checks word the message), and progress on stderr."""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from contextlib import contextmanager
from typing import Iterator


class Parser(argparse.ArgumentParser):
    """argparse with one `error: ...` line (exit 2) instead of its usage block."""

    def error(self, message: str):
        sys.stderr.write(f"error: {message} (see {self.prog} --help)\n")
        raise SystemExit(2)


def number(text: str) -> int | float | str:
    """A number as typed; the options' own checks then say what is wrong with it (one message
    for the command line and the Python API alike)."""
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


class Progress:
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



@contextmanager
def blender_output(into: list[str]) -> Iterator[None]:
    """Blender's own lines on stdout and stderr (file descriptors 1 and 2: "Info: Saved as ...",
    "Error: Cannot open file ...") kept out of the terminal while the block runs and appended
    to `into` instead, so that a command line can turn a failure into its one line."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    with tempfile.TemporaryFile() as sink:
        try:
            os.dup2(sink.fileno(), 1)
            os.dup2(sink.fileno(), 2)
            yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)
            sink.seek(0)
            into.extend(line for line in sink.read().decode("utf-8", "replace").splitlines() if line.strip())


def _blender_says(lines: list[str], exc: BaseException) -> str:
    """The most telling line of what Blender printed (its error), else the exception's."""
    errors = [line for line in lines if line.lower().startswith("error")]
    text = (errors or [str(exc)])[-1]
    text = " ".join(text.split())
    return text[len("Error:"):].strip() if text.lower().startswith("error:") else text


def start_blender(open_path: str | None = None):
    """Import bpy and start from an empty file, or from the .blend `open_path`, with Ctrl-C
    held throughout (see `exits`: Blender registers its add-ons, Cycles included, while it is
    imported, and runs Python of its own while a file loads). Returns the bpy module."""
    from ..errors import AddonError
    from . import exits
    with exits.shielded():
        try:
            import bpy
        except ImportError:
            raise AddonError("bpy is not available: run with Blender's Python or install the bpy module") from None
        if open_path is None:
            bpy.ops.wm.read_homefile(use_empty=True)
            return bpy
        said: list[str] = []
        try:
            with blender_output(said):
                bpy.ops.wm.open_mainfile(filepath=open_path)
        except RuntimeError as exc:
            raise AddonError(f"{open_path}: Blender cannot open this file ({_blender_says(said, exc)})") from None
    return bpy


def save_blend(path: str, final: str, *, relative: bool = False, compress: bool | None = None) -> None:
    """Save the open file as `path` (the temporary name of the output `final`), Ctrl-C held;
    `relative`: then store every path (footage, caches) relative to it and save again (paths
    stay absolute until the file has a location to be relative to). A failure is one line
    naming `final`."""
    import bpy

    from ..errors import AddonError
    from . import exits
    options = {} if compress is None else {"compress": compress}
    said: list[str] = []
    with exits.shielded():
        try:
            with blender_output(said):
                bpy.ops.wm.save_as_mainfile(filepath=path, check_existing=False, **options)
                if relative:
                    bpy.ops.file.make_paths_relative()
                    bpy.ops.wm.save_mainfile(filepath=path, check_existing=False, **options)
        except RuntimeError as exc:
            raise AddonError(f"{final}: cannot write the .blend ({_blender_says(said, exc)})") from None
