"""scripts/setup.sh fails loudly: a package pip cannot install stops setup with pip's own error."""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_setup_fails_with_the_pip_error_when_a_pin_cannot_be_installed(tmp_path):
    (tmp_path / "scripts").mkdir()
    shutil.copy2(ROOT / "scripts" / "setup.sh", tmp_path / "scripts" / "setup.sh")
    pins = tmp_path / "unik3d_blender" / "worker" / "runtime" / "requirements.txt"
    pins.parent.mkdir(parents=True)
    pins.write_text("unik3d-no-such-package-anywhere==0.0.1\n")
    (tmp_path / "scripts" / "requirements-dev.txt").write_text("")
    res = subprocess.run(["bash", "scripts/setup.sh"], cwd=tmp_path, capture_output=True, text=True,
                         timeout=600, env={"PATH": "/usr/bin:/bin", "PYTHON": sys.executable,
                                           "HOME": str(tmp_path)})
    assert res.returncode != 0
    assert "unik3d-no-such-package-anywhere" in res.stderr, res.stderr[-2000:]
    assert "setup ok" not in res.stdout
