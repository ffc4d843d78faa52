"""Shared by the farm tests: the real `openjd` command and the bundles they write."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def openjd() -> str:
    """The openjd-cli command (scripts/requirements-dev.txt installs it beside this Python)."""
    found = shutil.which("openjd", path=str(Path(sys.executable).parent)) or shutil.which("openjd")
    if not found:
        pytest.skip("openjd-cli is not installed (pip install -r scripts/requirements-dev.txt)")
    return found


def run_openjd(*args: str, timeout: float = 600, **popen) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)   # the job environment sets it to the bundle's extension copy
    return subprocess.run([openjd(), *map(str, args)], capture_output=True, text=True, timeout=timeout,
                          env=env, **popen)


def values_arg(bundle: Path) -> list[str]:
    return ["-p", f"file://{bundle / 'openjd_parameters.yaml'}"]


def kill_tree(pid: int) -> None:
    """SIGKILL a process and everything it started, as a crashed or preempted node loses them
    (openjd runs each action in a session of its own, so its process group is not enough)."""
    import signal
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    tree, todo = [], [pid]
    while todo:
        p = todo.pop()
        tree.append(p)
        todo += children.get(p, [])
    for p in tree:
        try:
            os.kill(p, signal.SIGKILL)
        except ProcessLookupError:
            pass
