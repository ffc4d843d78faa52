"""The exit status every command line of this project shares (python -m model, python -m model
frames): 0 success; 2 bad input (one line `error: ...` on stderr, nothing written); 130
interrupted; 1 an unexpected failure (a bug or the environment; UNIK3D_DEBUG=1 shows its
traceback)."""
from __future__ import annotations

import os
import signal
import sys
import threading
from typing import Callable

from .errors import UniK3DError


class _Sigint:
    """Ctrl-C as KeyboardInterrupt, remembered: whatever the interrupt turns into on its way out
    (torch's import can make an ImportError of it, a library an error of its own), the run ends
    as interrupted, not as bad input."""
    received = False

    @classmethod
    def handler(cls, signum, frame) -> None:
        cls.received = True
        raise KeyboardInterrupt


def exit_status(work: Callable[[], object], interrupted: str | Callable[[], str] = "interrupted") -> int:
    """Run a command's work and map its outcome to this project's exit status, with one line on
    stderr for each failure: 2 bad input (UniK3DError, out of memory), 130 interrupted (the line
    `interrupted`, or what it returns when it is callable), 1 an unexpected failure (its
    traceback with UNIK3D_DEBUG=1); 0 when it succeeds."""
    def stopped() -> int:
        sys.stderr.write(f"error: {interrupted() if callable(interrupted) else interrupted}\n")
        return 130

    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, _Sigint.handler) if main else None
    _Sigint.received = False
    try:
        work()
    except KeyboardInterrupt:
        return stopped()
    except BaseException as exc:
        if _Sigint.received:
            return stopped()
        if isinstance(exc, UniK3DError):
            sys.stderr.write(f"error: {one_line(exc)}\n")
            return 2
        if isinstance(exc, MemoryError):
            sys.stderr.write("error: out of memory (try a lower --resolution-level)\n")
            return 2
        if not isinstance(exc, Exception) or os.environ.get("UNIK3D_DEBUG"):
            raise
        # a bug or an environment failure: still one line unless debugging
        sys.stderr.write(f"error: unexpected {type(exc).__name__}: {one_line(exc)} "
                         "(set UNIK3D_DEBUG=1 for a traceback)\n")
        return 1
    finally:
        if main:
            signal.signal(signal.SIGINT, previous)
    return 0


def one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text[:500] if text else type(exc).__name__
