"""A clone works whatever its folder is called.

git names a clone of `unik3d-blender` after the repository, and pytest sees the repository root
(the extension, with its `__init__.py`) as a package named after that folder, which is not a valid
Python name. A small part of the suite, the parity tests among them, must pass there with nothing
beside the clone (no ../shared).
"""
from __future__ import annotations

import os
import subprocess
import sys

from tests.packaging import tracked_copy


def test_suite_runs_in_a_hyphenated_folder(tmp_path):
    clone = tracked_copy(tmp_path / "unik3d-blender")
    assert not (clone.parent / "shared").exists()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTEST", "UNIK3D_"))}
    res = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rs",
         "tests/test_cameras.py", "tests/test_parity.py", "tests/test_public_api.py"],
        cwd=clone, env=env, capture_output=True, text=True, timeout=600)
    summary = res.stdout.strip().splitlines()[-1] if res.stdout.strip() else ""
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-2000:]
    assert " passed" in summary and "skipped" not in summary and "error" not in summary, summary
