"""How every command line of this project ends, in one place: the exit status and one line on
stderr, never a traceback (unless UNIK3D_DEBUG=1).

    0    success
    1    an unexpected failure (a bug, or the environment): "error: unexpected <Kind>: ..."
    2    bad input or usage, or an output that cannot be written: "error: <what is wrong>"
    130  interrupted (Ctrl-C): "error: interrupted; ..." saying what was written (plus how to
         resume, where a run can)

Ctrl-C (SIGINT, also sent to the whole process group by a terminal) is turned into Python's
KeyboardInterrupt, except inside `shielded()` blocks: there it is held and raised as soon as the
block ends. Blender runs Python of its own while its module is imported (the add-on loader that
registers Cycles), while a file is read or saved, and in handlers; an exception raised in there is
printed and swallowed by Blender, or leaves it half initialised (a later crash), so those windows
are shielded. Renaming finished outputs into place is shielded too, so that it happens for all of
them or none. Whatever a run then reports, a Ctrl-C that arrived at any point ends it as 130:
a worker killed by the same Ctrl-C, or an error a library made of the interrupt, is not mistaken
for bad input.
"""
from __future__ import annotations

import os
import signal
import sys
import threading
from contextlib import contextmanager
from typing import Callable, Iterator

from ..errors import AddonError

OK, FAILED, BAD_INPUT, INTERRUPTED = 0, 1, 2, 130


def one_line(exc: BaseException | str) -> str:
    """The first line of a message (an exception's text, or its kind when it has none)."""
    text = str(exc).strip()
    if not text and isinstance(exc, BaseException):
        text = type(exc).__name__
    return text.splitlines()[0] if text else "error"


def say_error(message: BaseException | str) -> None:
    sys.stderr.write(f"error: {one_line(message)}\n")
    sys.stderr.flush()


class Interrupted(Exception):
    """A run stopped by Ctrl-C that has more to say than "interrupted" (how to resume)."""


class _Sigint:
    """What the SIGINT handler knows: whether one arrived, whether it is being held, and whether
    the run's outputs were already in place when it came."""

    def __init__(self) -> None:
        self.received = False
        self.pending = False
        self.depth = 0
        self.written = False
        self.early = False      # installed by `hold_from_start`, before any run

    def handler(self, signum, frame) -> None:
        self.received = True
        if self.depth:
            self.pending = True
            return
        raise KeyboardInterrupt


_STATE = _Sigint()


@contextmanager
def shielded() -> Iterator[None]:
    """Hold Ctrl-C while the block runs (see the module's docstring); raise it right after."""
    _STATE.depth += 1
    try:
        yield
    finally:
        _STATE.depth -= 1
    if not _STATE.depth and _STATE.pending:
        _STATE.pending = False
        raise KeyboardInterrupt


def interrupted() -> bool:
    """Whether Ctrl-C arrived during this run (held or not)."""
    return _STATE.received


def interrupted_after_writing() -> bool:
    """Whether the run's outputs were in place when Ctrl-C came (or none has come yet)."""
    return _STATE.written


def mark_written() -> None:
    """The run's outputs are all in place (an interrupt from here on says so)."""
    _STATE.written = True


def _interrupted_line(exc: BaseException | None) -> str:
    if isinstance(exc, Interrupted):
        return one_line(exc)
    if _STATE.written:
        return "interrupted after every output had been written (they are complete)"
    return "interrupted; nothing written"


def hold_from_start() -> None:
    """First thing in `python -m unik3d_blender`: a Ctrl-C while the command line's modules load
    and its arguments are read is held, and the run then ends as interrupted before it starts
    (instead of a KeyboardInterrupt traceback from an import)."""
    if threading.current_thread() is threading.main_thread():
        _STATE.depth, _STATE.early = 1, True
        signal.signal(signal.SIGINT, _STATE.handler)


def _install() -> Callable[[], None]:
    """Install the handler for this run; returns how to put the previous one back."""
    global _STATE
    early = _STATE.received and _STATE.early
    _STATE = _Sigint()
    _STATE.received = early
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, _STATE.handler)
    return lambda: signal.signal(signal.SIGINT, previous)


def run(body: Callable[[], int | None], *, cleanup: Callable[[], None] | None = None) -> int:
    """Run a command's body and turn how it ended into the exit status and one stderr line.
    `cleanup` runs last whatever happened (stopping worker processes, say), shielded from
    Ctrl-C, and may fail quietly."""
    restore = _install()
    try:
        if _STATE.received:    # held since the start
            say_error(_interrupted_line(None))
            return INTERRUPTED
        try:
            code, message = _outcome(body)
        finally:
            if cleanup is not None:
                try:
                    with shielded():
                        cleanup()
                except BaseException:  # noqa: BLE001 - never mask the real outcome
                    pass
        if _STATE.received and code != INTERRUPTED:
            code, message = INTERRUPTED, _interrupted_line(None)
        if message is not None:
            say_error(message)
        return code
    finally:
        restore()


def exit_quietly(code: int) -> None:
    """`sys.exit(code)` for a command line's `__main__`, with Ctrl-C ignored from here on: the
    run has ended and said how, and an interrupt while the interpreter (and Blender) shut down
    would only add a traceback."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.exit(code)


def _outcome(body: Callable[[], int | None]) -> tuple[int, str | None]:
    """(exit status, the error line or None)."""
    try:
        return int(body() or OK), None
    except SystemExit:
        raise
    except (Interrupted, KeyboardInterrupt) as exc:
        return INTERRUPTED, _interrupted_line(exc)
    except BaseException as exc:
        if _STATE.received:   # whatever the interrupt became on its way out
            return INTERRUPTED, _interrupted_line(None)
        if isinstance(exc, AddonError):
            return BAD_INPUT, one_line(exc)
        if isinstance(exc, MemoryError):
            return BAD_INPUT, "out of memory (try a lower --resolution-level or a larger --mesh-step)"
        if not isinstance(exc, Exception):
            raise
        if os.environ.get("UNIK3D_DEBUG"):
            raise
        return FAILED, (f"unexpected {type(exc).__name__}: {' '.join(one_line(exc).split())[:500]} "
                        "(set UNIK3D_DEBUG=1 for details)")
