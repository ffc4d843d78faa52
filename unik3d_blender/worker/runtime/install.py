"""The installer: a venv from Blender's own Python, then the pinned set through that venv's pip.

Why pip and not uv: pip honours the user's pip configuration as it stands (pip.conf, PIP_* variables,
index, extra indexes, find-links, proxy, certificates), which is how studios and locked-down
machines point Python at their mirrors; uv reads none of it. On this project's machine torch's CPU
build comes from local wheels named only in pip's configuration; uv would fetch a ~3 GB CUDA build
instead. pip also comes with every Python (ensurepip), so nothing has to be downloaded to start.

`InstallJob` runs the steps in a background thread, each step a subprocess whose output goes to
the log file and is parsed for progress; `poll()` never blocks, `cancel()` kills the running
process tree. A runtime is only marked complete (environment.write_marker) after its interpreter
imported every pinned package and the worker said hello; on failure or cancel the environment is
removed, and the one-line message names the log.
"""
from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable

from ...errors import AddonError
from . import environment, torch_build
from . import pins as pinset

# Import names of the pinned distributions, for the check after installing.
IMPORT_NAMES = {"torch": "torch", "numpy": "numpy", "pillow": "PIL", "safetensors": "safetensors",
                "huggingface-hub": "huggingface_hub", "av": "av"}

# Overall progress: (start, end) of each phase.
_SPAN = {"venv": (0.0, 0.05), "resolving": (0.05, 0.3), "downloading": (0.05, 0.6),
         "installing": (0.6, 0.9), "verifying": (0.9, 1.0)}
# Distributions a full install collects (the pins and their dependencies), for the progress bar.
_EXPECTED_PACKAGES = 26

_NO_MATCH = re.compile(r"No matching distribution found for torch|Could not find a version that "
                       r"satisfies the requirement torch", re.IGNORECASE)


def _clean_env() -> dict[str, str]:
    """The environment for the installer and the runtime: the user's own, including every PIP_*
    setting, minus what would make the new interpreter load Blender's Python libraries or the
    user's ~/.local packages instead of its own."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONHOME", "PYTHONPATH", "PYTHONSTARTUP",
                                                            "VIRTUAL_ENV", "PYTHONEXECUTABLE")}
    env["PYTHONNOUSERSITE"] = "1"
    env["PYTHONUNBUFFERED"] = "1"
    env["PIP_NO_INPUT"] = "1"
    return env


def _kill_tree(proc: subprocess.Popen) -> None:
    """Stop a process and everything it started (pip's build subprocesses)."""
    if proc.poll() is not None:
        return
    try:
        if sys.platform == "win32":
            subprocess.run(["taskkill", "/F", "/T", "/PID", str(proc.pid)], capture_output=True, timeout=30)
        else:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=3)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
    except (OSError, subprocess.SubprocessError):
        try:
            proc.kill()
        except OSError:
            pass
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        pass


class _Cancelled(Exception):
    pass


class InstallJob:
    """Install (or rebuild: Update and Repair are the same clean build) a managed runtime.

    `start()` checks consent and inputs and returns at once; `poll()` returns "running", "done",
    "failed" or "cancelled"; `cancel()` at any time. While running, `phase`, `package`, `fraction`
    and `status_line()` say how far it is. Afterwards `error` (one line naming the log file),
    `log_path`, `build` (the torch build) and `hello` (the worker's answer) are set."""

    def __init__(self, runtime_dir: str | os.PathLike | None = None, *, torch: str = "auto",
                 online: bool = False, requirements: str | os.PathLike | None = None,
                 base_python: str | None = None, mirror: str | None = None,
                 build: torch_build.TorchBuild | None = None) -> None:
        if torch not in torch_build.CHOICES:
            raise AddonError(f"--torch {torch!r}: choose auto, cpu or cuda")
        self.runtime_dir = environment.resolve_dir(runtime_dir)
        self.choice = torch
        self.online = bool(online)
        self.requirements = Path(requirements) if requirements else pinset.requirements_path()
        self.base_python = base_python or sys.executable
        self.mirror = mirror
        self.build = build
        self.log_path = environment.log_path(self.runtime_dir)
        self.state = "new"
        self.phase, self.package, self._fraction = "", "", 0.0
        self._installing_since: float | None = None
        self.error: str | None = None
        self.hello: dict | None = None
        self.marker: dict | None = None
        self.seconds = 0.0
        self._collected: list[str] = []
        self._cancel = threading.Event()
        self._proc: subprocess.Popen | None = None
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._log = None
        self._tail: list[str] = []

    # -- public --------------------------------------------------------------------------------
    def start(self) -> None:
        if not self.online:
            raise AddonError("Online access is off (Preferences > System > Network): not installing the "
                             "UniK3D runtime; allow it, or set a custom interpreter")
        self.pins = pinset.read_pins(self.requirements)
        if self.build is None:
            self.build = torch_build.detect(self.choice, pinset.torch_version(self.pins), self.mirror)
        if not self.base_python or not os.path.exists(self.base_python):
            raise AddonError(f"cannot make the UniK3D runtime: Blender's Python {self.base_python!r} not found")
        self.state = "running"
        self._t0 = time.perf_counter()
        self._thread = threading.Thread(target=self._run, name="unik3d-runtime-install", daemon=True)
        self._thread.start()

    def poll(self) -> str:
        return self.state

    @property
    def fraction(self) -> float:
        """Overall progress 0–1. pip says nothing while it unpacks (torch alone takes most of a
        minute), so during that phase the bar creeps on with time, never reaching its end."""
        if self.phase == "installing" and self._installing_since is not None and self.state == "running":
            lo, hi = _SPAN["installing"]
            crept = lo + (hi - lo) * 0.95 * (1.0 - math.exp(-(time.monotonic() - self._installing_since) / 30.0))
            return max(self._fraction, crept)
        return self._fraction

    def cancel(self) -> None:
        """Stop the installer now; the half-built environment is removed."""
        self._cancel.set()
        with self._lock:
            proc = self._proc
        if proc is not None:
            _kill_tree(proc)

    def wait(self, on_progress: Callable[["InstallJob"], None] | None = None, interval: float = 0.5) -> str:
        """Block until finished (headless use), calling `on_progress` every `interval` s."""
        while self.state in ("new", "running"):
            if on_progress is not None:
                on_progress(self)
            time.sleep(interval)
        if self._thread is not None:
            self._thread.join()
        return self.state

    def status_line(self) -> str:
        words = {"venv": "creating the environment", "resolving": "finding packages",
                 "downloading": "downloading", "installing": "installing packages",
                 "verifying": "checking torch"}.get(self.phase, "preparing")
        what = f" {self.package}" if self.package and self.phase in ("downloading", "resolving") else ""
        return f"UniK3D runtime: {words}{what} ({self.fraction:.0%})"

    # -- the steps (background thread) ----------------------------------------------------------
    def _run(self) -> None:
        try:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            self._log = open(self.log_path, "w", encoding="utf-8", errors="replace")
            self._say(f"UniK3D runtime install into {self.runtime_dir}\n"
                      f"base Python: {self.base_python}\npins: {self.requirements}\n"
                      f"torch build: {self.build.requirement} ({self.build.label})"
                      + (f" from {self.build.index_url}" if self.build.index_url else "")
                      + (f"; {self.build.note}" if self.build.note else "") + "\n")
            self._steps()
            self.seconds = time.perf_counter() - self._t0
            self._say(f"done in {self.seconds:.1f} s\n")
            self.state = "done"
        except _Cancelled:
            self._abandon()
            self.error = f"UniK3D runtime install cancelled; nothing was kept (log: {self.log_path})"
            self.state = "cancelled"
        except Exception as exc:  # noqa: BLE001 - every failure ends as one line and a clean folder
            reason = str(exc) if isinstance(exc, AddonError) else f"{type(exc).__name__}: {exc}"
            self._say(f"FAILED: {reason}\n")
            self._abandon()
            self.error = f"UniK3D runtime install failed: {reason} (full log: {self.log_path})"
            self.state = "failed"
        finally:
            if self._log is not None:
                self._log.close()
                self._log = None

    def _abandon(self) -> None:
        try:
            environment.remove_env(self.runtime_dir)
        except AddonError as exc:   # left unmarked: never used, removed by the next Install
            self._say(f"{exc}\n")

    def _steps(self) -> None:
        env = environment.env_dir(self.runtime_dir)
        python = str(environment.env_python(self.runtime_dir))
        # Update and Repair rebuild from scratch: an environment is either exactly the pins or gone.
        self._set("venv", "", 0.0)
        environment.remove_env(self.runtime_dir)
        self._call([self.base_python, "-m", "venv", str(env)], "creating the environment")
        self._set("venv", "", 1.0)
        others = [str(p) for p in self.pins if p.key != "torch"]
        base = [python, "-m", "pip", "install", "--disable-pip-version-check", "--no-input"]
        if self._pip_has_raw_progress(python):
            base += ["--progress-bar", "raw"]
        extra = ["--extra-index-url", self.build.index_url] if self.build.index_url else []
        self._set("resolving", "", 0.0)
        code, text = self._call(base + extra + [self.build.requirement, *others], "installing packages",
                                check=False)
        if code != 0 and self.build.fallback_index_url and _NO_MATCH.search(text):
            # The user's own configuration has no such torch build: ask PyTorch's index as well.
            self._say(f"torch not found with pip's configuration; retrying with "
                      f"{self.build.fallback_index_url}\n")
            self._collected.clear()
            code, text = self._call(base + ["--extra-index-url", self.build.fallback_index_url,
                                            self.build.requirement, *others], "installing packages",
                                    check=False)
        if code != 0:
            raise AddonError(f"pip could not install the packages ({self._pip_reason(text)})")
        self._verify(python)

    def _verify(self, python: str) -> None:
        self._set("verifying", "", 0.0)
        names = [IMPORT_NAMES.get(p.key, p.name) for p in self.pins]
        self._call([python, "-c", "import " + ", ".join(names)], "importing the packages")
        self._set("verifying", "", 0.5)
        from .. import client as worker_client
        worker = worker_client.Worker(python, isolated=True, check_runtime=False)
        try:
            self.hello = worker.start(timeout=300)
        finally:
            worker.kill()
        self._say(f"worker hello: {self.hello}\n")
        self._check_cancel()
        size = environment.disk_size(environment.env_dir(self.runtime_dir))  # once, for the UI
        self.marker = environment.write_marker(self.runtime_dir, {
            "size_bytes": size,
            "extension_version": pinset.extension_version(),
            "pin_hash": pinset.pin_hash(self.pins),
            "pins": [str(p) for p in self.pins],
            "torch_build": self.build.label,
            "torch_requirement": self.build.requirement,
            "torch": self.hello.get("torch"),
            "devices": self.hello.get("devices"),
            "python": self.hello.get("python"),
            "base_python": self.base_python,
        })
        self._set("verifying", "", 1.0)

    # -- subprocesses ----------------------------------------------------------------------------
    def _pip_has_raw_progress(self, python: str) -> bool:
        """pip 24.1+ prints "Progress N of M" lines with --progress-bar raw."""
        try:
            out = subprocess.run([python, "-m", "pip", "--version"], capture_output=True, text=True,
                                 timeout=60, env=_clean_env())
        except (OSError, subprocess.SubprocessError):
            return False
        match = re.search(r"pip (\d+)\.(\d+)", out.stdout)
        return bool(match) and (int(match.group(1)), int(match.group(2))) >= (24, 1)

    def _call(self, cmd: list[str], what: str, check: bool = True) -> tuple[int, str]:
        self._check_cancel()
        self._say(f"\n$ {' '.join(cmd)}\n")
        kwargs = {"start_new_session": True} if sys.platform != "win32" else {
            "creationflags": getattr(subprocess, "CREATE_NEW_PROCESS_GROUP", 0)}
        try:
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT, text=True, encoding="utf-8",
                                    errors="replace", bufsize=1, env=_clean_env(), **kwargs)
        except OSError as exc:
            raise AddonError(f"{what}: cannot run {cmd[0]} ({exc.strerror or exc})") from None
        with self._lock:
            self._proc = proc
        if self._cancel.is_set():
            _kill_tree(proc)
        lines: list[str] = []
        for line in proc.stdout:
            lines.append(line)
            self._say(line)
            self._parse(line.rstrip())
        code = proc.wait()
        with self._lock:
            self._proc = None
        self._check_cancel()
        text = "".join(lines)
        if check and code != 0:
            raise AddonError(f"{what} failed ({self._pip_reason(text)})")
        return code, text

    def _check_cancel(self) -> None:
        if self._cancel.is_set():
            raise _Cancelled()

    # -- progress ---------------------------------------------------------------------------------
    def _set(self, phase: str, package: str, within: float) -> None:
        lo, hi = _SPAN.get(phase, (self._fraction, self._fraction))
        if phase == "installing" and self.phase != "installing":
            self._installing_since = time.monotonic()
        self.phase, self.package = phase, package or self.package
        self._fraction = max(self._fraction, lo + (hi - lo) * min(max(within, 0.0), 1.0))

    def _parse(self, line: str) -> None:
        """pip's output → phase, package and fraction (pip's wording, stable for years)."""
        text = line.strip()
        match = re.match(r"(?:Collecting|Processing|Requirement already satisfied:)\s+(\S+)", text)
        if match:
            name = re.split(r"[=<>!~\[;]|-\d", os.path.basename(match.group(1)))[0]
            if name not in self._collected:
                self._collected.append(name)
            self._set("downloading", name, len(self._collected) / _EXPECTED_PACKAGES)
            return
        match = re.match(r"Downloading\s+(\S+)", text)
        if match:
            name = re.split(r"-\d", os.path.basename(match.group(1)))[0]
            self._set("downloading", name, len(self._collected) / _EXPECTED_PACKAGES)
            return
        match = re.match(r"Progress (\d+) of (\d+)", text)
        if match and int(match.group(2)) > 0:
            # Within one download: move between this package's share and the next one's.
            share = (len(self._collected) - 1 + int(match.group(1)) / int(match.group(2))) / _EXPECTED_PACKAGES
            self._set("downloading", self.package, share)
            return
        if text.startswith("Installing collected packages"):
            self._set("installing", "", 0.0)
            return
        if text.startswith("Successfully installed"):
            self._set("installing", "", 1.0)

    @staticmethod
    def _pip_reason(text: str) -> str:
        """The line of pip's output that says what went wrong."""
        lines = [row.strip() for row in text.splitlines() if row.strip()]
        for line in reversed(lines):
            if line.startswith("ERROR:") and "No matching distribution" in line:
                return line.removeprefix("ERROR:").strip()
        for line in reversed(lines):
            if line.startswith("ERROR:"):
                return line.removeprefix("ERROR:").strip()
        return lines[-1][:300] if lines else "no output"

    def _say(self, text: str) -> None:
        if self._log is not None:
            self._log.write(text)
            self._log.flush()


def install_runtime(runtime_dir: str | os.PathLike | None = None, *, torch: str = "auto",
                    online: bool = False, requirements: str | os.PathLike | None = None,
                    on_progress: Callable[[InstallJob], None] | None = None) -> InstallJob:
    """Install and wait (scripts); AddonError with the one-line message when it did not work."""
    job = InstallJob(runtime_dir, torch=torch, online=online, requirements=requirements)
    job.start()
    if job.wait(on_progress) != "done":
        raise AddonError(job.error or f"UniK3D runtime install {job.state}")
    return job
