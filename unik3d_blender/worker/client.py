"""Client for the inference worker (`python -m model.worker`, protocol in docs/ARCHITECTURE.md).

Torch never enters Blender's process: inference runs in a child process started from an
interpreter that has torch. One JSON object per line each way; a reader thread turns the child's
stdout into a queue so that a modal operator can poll without blocking, while headless code just
calls `request`. Workers are kept in a registry, one per interpreter, and reused across runs.
"""
from __future__ import annotations

import atexit
import collections
import itertools
import json
import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable

from ..errors import AddonError
from .protocol import LoadSettings, check_ok, take_reply

# The folder that holds `model/` (and `unik3d_blender/`): the repository / extension root.
PROJECT_ROOT = Path(__file__).resolve().parents[2]

_EOF = object()  # queued by the reader thread when the child's stdout closes


def _is_blender_python(executable: str) -> bool:
    """True when `executable` is the Python bundled with a Blender binary (which has no torch).

    In the bpy module `bpy.app.binary_path` is empty and sys.executable is the venv's python."""
    try:
        import bpy  # noqa: PLC0415 - only to tell Blender proper from the bpy module
    except ImportError:
        return False
    binary = getattr(bpy.app, "binary_path", "") or ""
    if not binary:
        return False
    if os.path.realpath(executable) == os.path.realpath(binary):
        return True
    blender_dir = os.path.dirname(os.path.realpath(binary))
    return os.path.realpath(executable).startswith(blender_dir + os.sep)


def _torch_findable() -> bool:
    """Whether this process's own interpreter has torch, found without importing it."""
    import importlib.util  # noqa: PLC0415
    try:
        return importlib.util.find_spec("torch") is not None
    except (ImportError, ValueError):
        return False


def default_python(runtime_dir: str | os.PathLike | None = None) -> str:
    """The interpreter that runs the worker when none is given: $UNIK3D_PYTHON, else the managed
    runtime (in `runtime_dir`, default the add-on's user folder) when one is there, else this
    process's python when it has torch and is not Blender's bundled one (a developer's bpy
    module). AddonError in one line saying what to do otherwise, or when the managed runtime is
    incomplete or out of date."""
    env = os.environ.get("UNIK3D_PYTHON", "").strip()
    if env:
        return env
    from .runtime import environment  # noqa: PLC0415
    found = environment.status(runtime_dir)
    if found.ready:
        return str(found.python)
    if found.state != "missing":
        raise AddonError(found.message)
    exe = sys.executable or ""
    if exe and not _is_blender_python(exe) and _torch_findable():
        return exe
    raise AddonError(f"no UniK3D runtime installed: {environment.PREFERENCES_PATH} "
                     f"(or run {environment.HEADLESS_INSTALL}), or set a custom interpreter")


def is_managed(python: str | os.PathLike) -> bool:
    """Whether `python` is the interpreter of a managed runtime (its venv has our marker folder
    layout: <env>/bin/python or <env>/Scripts/python.exe beside <env>/unik3d-runtime.json; an
    unfinished one counts too, so that it is refused rather than used as a custom interpreter)."""
    from .runtime import environment  # noqa: PLC0415
    env = Path(python).parent.parent
    return (env / "pyvenv.cfg").is_file() and env.name == "env" and (
        (env / environment.MARKER).exists() or (env.parent / "logs").is_dir())


class Worker:
    """One worker process. Not thread-safe: use it from one thread (Blender's main thread)."""

    def __init__(self, python: str, root: str | os.PathLike | None = None,
                 isolated: bool | None = None, check_runtime: bool = True) -> None:
        self.python = str(python)
        self.root = Path(root) if root is not None else PROJECT_ROOT
        # A managed runtime runs apart from Blender's Python paths and the user's site-packages.
        self.isolated = is_managed(self.python) if isolated is None else bool(isolated)
        self.check_runtime = check_runtime   # off only for the installer's own first hello
        self.proc: subprocess.Popen | None = None
        self.hello: dict | None = None
        self.loaded: LoadSettings | None = None     # what was loaded last
        self.load_reply: dict | None = None
        self._loading: LoadSettings | None = None   # what the load request in flight asked for
        self._ids = itertools.count(1)
        self._queue: queue.Queue = queue.Queue()
        self._stderr: collections.deque[str] = collections.deque(maxlen=40)
        self._stderr_reader: threading.Thread | None = None
        self._in_flight: set[int] = set()     # requests sent whose reply has not been read
        self._dead = False

    # -- process ----------------------------------------------------------------------------
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None and not self._dead

    def launch(self) -> None:
        """Start the process without waiting for it (the hello comes through poll/request)."""
        if self.alive():
            return
        if self.isolated:
            if self.check_runtime:
                self._refuse_stale_runtime()
            env = {k: v for k, v in os.environ.items() if k not in ("PYTHONHOME", "PYTHONPATH", "VIRTUAL_ENV")}
            env["PYTHONPATH"] = str(self.root)
            env["PYTHONNOUSERSITE"] = "1"
        else:
            env = dict(os.environ)
            inherited = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
            env["PYTHONPATH"] = os.pathsep.join([str(self.root), *inherited])
        env["PYTHONUNBUFFERED"] = "1"
        try:
            self.proc = subprocess.Popen(
                [self.python, "-u", "-m", "model.worker"], cwd=str(self.root), env=env,
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                text=True, encoding="utf-8", errors="replace", bufsize=1)
        except FileNotFoundError:
            raise AddonError(f"Python interpreter not found: {self.python}") from None
        except PermissionError:
            raise AddonError(f"Python interpreter is not executable: {self.python}") from None
        except OSError as exc:
            raise AddonError(f"cannot start Python interpreter {self.python}: {exc.strerror or exc}") from None
        self._dead = False
        self._queue = queue.Queue()
        self._in_flight = set()
        self._stderr.clear()
        threading.Thread(target=self._read_stdout, args=(self.proc, self._queue), daemon=True).start()
        self._stderr_reader = threading.Thread(target=self._read_stderr, args=(self.proc,), daemon=True)
        self._stderr_reader.start()

    def accept_hello(self, reply: dict) -> dict:
        """Check a hello reply; on refusal (no torch, ...) kill the worker and raise AddonError
        naming the interpreter."""
        if not reply.get("ok"):
            error = reply.get("error") or "worker refused hello"
            self.kill()
            if self.python not in error:
                error = f"{self.python}: {error}"
            if self.isolated:
                from .runtime import environment  # noqa: PLC0415
                error += (f": the UniK3D runtime is broken, Repair it in "
                          f"{environment.PREFERENCES_PATH.rsplit(' > ', 1)[0]}")
            raise AddonError(error)
        self.hello = reply
        return reply

    def start(self, timeout: float = 120.0) -> dict:
        """Start the process and say hello; returns the hello reply.

        Raises AddonError naming the interpreter when it is missing, lacks torch, or crashes."""
        if self.alive() and self.hello is not None:
            return self.hello
        self.launch()
        return self.accept_hello(self.request({"cmd": "hello"}, timeout=timeout))

    def _refuse_stale_runtime(self) -> None:
        """A managed runtime that is unfinished or was built from other pins than this add-on's
        is not started: it would run with packages the add-on was not made for."""
        from .runtime import environment  # noqa: PLC0415
        found = environment.status(Path(self.python).parent.parent.parent)
        if not found.ready:
            raise AddonError(found.message)

    def kill(self) -> None:
        """Stop the process now (cancel, unload, quit). Safe to call twice."""
        proc, self.proc = self.proc, None
        self._dead = True
        self.loaded = None
        if proc is None or proc.poll() is not None:
            return
        try:
            proc.stdin.write(json.dumps({"id": 0, "cmd": "quit"}) + "\n")
            proc.stdin.flush()
        except (OSError, ValueError):
            pass
        try:
            proc.wait(timeout=0.5)
        except subprocess.TimeoutExpired:
            proc.kill()
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
        for stream in (proc.stdin, proc.stdout, proc.stderr):
            try:
                stream.close()
            except (OSError, ValueError):
                pass

    def _read_stdout(self, proc: subprocess.Popen, out: queue.Queue) -> None:
        try:
            for line in proc.stdout:
                line = line.strip()
                if not line:
                    continue
                try:
                    msg = json.loads(line)
                except ValueError:
                    # Something printed to stdout that is not protocol (a library's chatter):
                    # keep it as log so it shows up in error messages, never as a reply.
                    self._stderr.append(line)
                    continue
                if isinstance(msg, dict):
                    out.put(msg)
        except (OSError, ValueError):
            pass
        out.put(_EOF)

    def _read_stderr(self, proc: subprocess.Popen) -> None:
        try:
            for line in proc.stderr:
                line = line.rstrip()
                if line:
                    self._stderr.append(line)
        except (OSError, ValueError):
            pass

    def stderr_tail(self, lines: int = 40) -> list[str]:
        return list(self._stderr)[-lines:]

    def _death_message(self) -> str:
        """One line for a worker that went away: its last meaningful stderr line."""
        proc = self.proc
        code = None
        if proc is not None:
            try:
                code = proc.wait(timeout=2)
            except subprocess.TimeoutExpired:
                code = None
            else:  # the process is gone: let the reader take in its last stderr lines
                if self._stderr_reader is not None:
                    self._stderr_reader.join(timeout=1)
        tail = [line for line in self.stderr_tail() if line.strip()]
        last = tail[-1].strip() if tail else ""
        what = f"the UniK3D worker ({self.python}) stopped"
        if code is not None:
            what += f" with exit code {code}" if code >= 0 else f" (killed by signal {-code})"
        return f"{what}: {last}" if last else what

    # -- requests ---------------------------------------------------------------------------
    def submit(self, cmd: dict) -> int:
        """Send a request without waiting; returns its id. Replies and events come from poll()."""
        if not self.alive():
            raise AddonError(f"the UniK3D worker ({self.python}) is not running")
        msg = dict(cmd)
        msg["id"] = next(self._ids)
        try:
            self.proc.stdin.write(json.dumps(msg) + "\n")
            self.proc.stdin.flush()
        except (OSError, ValueError):
            message = self._death_message()
            self._dead = True
            raise AddonError(message) from None
        self._in_flight.add(msg["id"])
        return msg["id"]

    @property
    def busy(self) -> bool:
        """A request is still unanswered: another run is using this worker (it answers one
        request at a time, and each run reads every message, so two at once would lose replies)."""
        return self.alive() and bool(self._in_flight)

    def poll(self, wait: float | None = 0.0) -> list[dict]:
        """Messages received since the last call: at once (`wait` 0), or waiting up to `wait`
        seconds (None: for ever) for the first one. When the worker has died, the last item is
        `{"id": None, "ok": False, "error": ..., "dead": True}`."""
        messages: list[dict] = []
        block = wait is None or wait > 0
        while True:
            try:
                msg = self._queue.get(timeout=wait) if block and not messages else self._queue.get_nowait()
            except queue.Empty:
                break
            if msg is _EOF:
                self._dead = True
                messages.append({"id": None, "ok": False, "dead": True, "error": self._death_message()})
                break
            if "event" not in msg:
                self._in_flight.discard(msg.get("id"))
            messages.append(msg)
        return messages

    def request(self, cmd: dict, on_event: Callable[[dict], None] | None = None,
                timeout: float | None = None) -> dict:
        """Send a request and wait for its reply, passing events for it to `on_event`.

        Returns the reply dict (check "ok"). A worker that dies or hangs past `timeout` is killed
        and raises AddonError. When the wait is interrupted (Ctrl-C, or `on_event` raising to
        cancel) the worker is killed too: it would only go on computing a reply nobody reads."""
        rid = self.submit(cmd)
        deadline = None if timeout is None else time.monotonic() + timeout
        try:
            while True:
                wait = None if deadline is None else max(0.0, deadline - time.monotonic())
                messages = self.poll(wait=wait if wait is None or wait > 0 else 1e-3)
                if not messages and deadline is not None and time.monotonic() >= deadline:
                    raise AddonError(f"the UniK3D worker ({self.python}) did not answer "
                                     f"{cmd.get('cmd')!r} within {timeout:.0f} s")
                reply = take_reply(messages, rid, on_event)
                if reply is not None:
                    return reply
        except BaseException:
            self.kill()
            raise

    # -- loading weights: blocking (ensure_loaded) or not (submit_load, then loaded_with) --------
    def is_loaded(self, settings: LoadSettings) -> bool:
        """Whether exactly these weights are loaded already (no load request needed)."""
        return self.load_reply is not None and self.loaded == settings

    def submit_load(self, settings: LoadSettings) -> int:
        """Send a load request without waiting; pass its ok reply to `loaded_with`."""
        self._loading = settings
        return self.submit(settings.request())

    def loaded_with(self, reply: dict) -> None:
        """Record the ok reply of the last load request, so later runs skip loading."""
        self.loaded, self.load_reply = self._loading, reply

    def ensure_loaded(self, settings: LoadSettings | None = None,
                      on_event: Callable[[dict], None] | None = None) -> dict:
        """Load weights unless the same ones are loaded already; returns the load reply."""
        settings = settings or LoadSettings()
        if self.is_loaded(settings):
            return self.load_reply
        self._loading = settings
        reply = check_ok(self.request(settings.request(), on_event=on_event), "to load the weights")
        self.loaded_with(reply)
        return reply


def check_worker(python: str) -> dict:
    """Start a throwaway worker from `python` and return its hello (python, torch, devices).

    Raises AddonError saying exactly what is missing (no interpreter, no torch, no model package)."""
    if not python:
        raise AddonError("No Python interpreter is set: choose one with torch in the UniK3D preferences")
    worker = Worker(python)
    try:
        return worker.start()
    finally:
        worker.kill()


# -- registry -----------------------------------------------------------------------------------
_WORKERS: dict[tuple[str, str], Worker] = {}


def _key(python: str, root: str | os.PathLike | None) -> tuple[str, str]:
    return str(python), str(Path(root) if root is not None else PROJECT_ROOT)


def _refuse_busy(worker: Worker) -> None:
    if worker.busy:
        raise AddonError("the UniK3D worker is busy with another reconstruction: wait for it to "
                         "finish, or press Esc to cancel it")


def get_worker(python: str | None = None, root: str | os.PathLike | None = None) -> Worker:
    """The running worker for this interpreter, started (and said hello to) if needed;
    AddonError while another run is using it."""
    python = python or default_python()
    key = _key(python, root)
    worker = _WORKERS.get(key)
    if worker is not None:
        _refuse_busy(worker)
    if worker is None or not worker.alive():
        if worker is not None:
            worker.kill()
        worker = Worker(python, root)
        _WORKERS[key] = worker
        try:
            worker.start()
        except AddonError:
            _WORKERS.pop(key, None)
            raise
    return worker


def live_worker(python: str | None = None, root: str | os.PathLike | None = None) -> Worker | None:
    """The registered, running worker for this interpreter, or None (never starts one);
    AddonError while another run is using it."""
    worker = _WORKERS.get(_key(python or default_python(), root))
    if worker is None or not worker.alive() or worker.hello is None:
        return None
    _refuse_busy(worker)
    return worker


def adopt(worker: Worker) -> None:
    """Register a worker started by hand (non-blocking start) so later runs reuse it."""
    key = _key(worker.python, worker.root)
    old = _WORKERS.get(key)
    if old is not None and old is not worker:
        old.kill()
    _WORKERS[key] = worker


def forget(worker: Worker) -> None:
    """Kill a worker and drop it from the registry (cancel): the next run starts a fresh one."""
    worker.kill()
    for key, value in list(_WORKERS.items()):
        if value is worker:
            del _WORKERS[key]


def shutdown_all() -> None:
    """Stop every worker (add-on unregister, interpreter exit)."""
    while _WORKERS:
        _, worker = _WORKERS.popitem()
        worker.kill()


atexit.register(shutdown_all)
