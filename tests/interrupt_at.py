"""Run a command line and send a real SIGINT to its whole process group at a chosen moment, as a
terminal's Ctrl-C does:

    python tests/interrupt_at.py WHEN[+SECONDS] -m MODULE ARGS...

WHEN is one of
    import:NAME          when the module NAME starts importing (`import:cycles.properties` is
                         Blender registering Cycles, inside `import bpy`)
    call:FILE:FUNCTION   when a Python function is called (FILE: the end of its file's path)
    op:MODULE.NAME       when Blender's operator (e.g. wm.save_as_mainfile) is entered
    stderr:TEXT          when the command writes TEXT to stderr (a progress line, "wrote ")
and `+SECONDS` sends it that long after instead (from a thread, so it lands wherever the command
then is, C code included). Run it in a process group of its own (`start_new_session=True`): the
signal goes to every process in the group (the command and its workers). Exits with the
command's status; prints nothing of its own.
"""
from __future__ import annotations

import os
import runpy
import signal
import sys
import threading
import time


def _fire(delay: float) -> None:
    def send() -> None:
        if delay:
            time.sleep(delay)
        os.killpg(os.getpgrp(), signal.SIGINT)
    if delay:
        threading.Thread(target=send, daemon=True).start()
    else:
        send()


class _Trigger:
    def __init__(self, when: str) -> None:
        when, _, delay = when.partition("+")
        self.kind, _, self.what = when.partition(":")
        self.delay = float(delay or 0.0)
        self.fired = False

    def fire(self) -> None:
        if not self.fired:
            self.fired = True
            sys.setprofile(None)
            _fire(self.delay)

    def install(self) -> None:
        if self.kind == "import":
            def audit(event: str, args) -> None:
                if event == "import" and args[0] == self.what and not self.fired:
                    self.fire()
            sys.addaudithook(audit)
        elif self.kind in ("call", "op"):
            sys.setprofile(self._profile)
        elif self.kind == "stderr":
            sys.stderr = _Watch(sys.stderr, self)
        else:
            raise SystemExit(f"interrupt_at: unknown moment {self.kind!r}")

    def _profile(self, frame, event: str, arg) -> None:
        if self.fired:
            return
        if self.kind == "call" and event == "call":
            file, _, func = self.what.rpartition(":")
            code = frame.f_code
            if code.co_name == func and code.co_filename.replace(os.sep, "/").endswith(file):
                self.fire()
        elif self.kind == "op" and event == "c_call" and frame.f_code.co_name == "__call__":
            op = frame.f_locals.get("self")
            name = f"{getattr(op, '_module', '')}.{getattr(op, '_func', '')}"
            if name == self.what:
                self.fire()


class _Watch:
    """sys.stderr that fires the trigger when the watched text is written."""

    def __init__(self, stream, trigger: _Trigger) -> None:
        self._stream, self._trigger = stream, trigger

    def write(self, text: str) -> int:
        n = self._stream.write(text)
        if self._trigger.what in text:
            self._stream.flush()
            self._trigger.fire()
        return n

    def __getattr__(self, name: str):
        return getattr(self._stream, name)


def main(argv: list[str]) -> None:
    if len(argv) < 3 or argv[1] != "-m":
        raise SystemExit(__doc__)
    when, module, args = argv[0], argv[2], argv[3:]
    _Trigger(when).install()
    sys.argv = [module, *args]
    runpy.run_module(module, run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main(sys.argv[1:])
