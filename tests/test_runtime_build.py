"""Which torch build the managed runtime installs, decided without torch: the decision table
(drivers, no driver, macOS, Windows, ARM, user choice, mirrors), the driver read from nvidia-smi,
and the one pin file everything installs from."""
from __future__ import annotations

import os
import stat
import sys
from pathlib import Path

import pytest

from unik3d_blender.errors import AddonError
from unik3d_blender.worker.runtime import pins, torch_build
from unik3d_blender.worker.runtime.torch_build import decide

PT = "https://download.pytorch.org/whl"
V = "2.13.0"

# (system, machine, driver, choice) → (requirement, index, fallback index)
TABLE = [
    # No NVIDIA driver: the CPU build, from the user's own pip configuration first.
    (("Linux", "x86_64", None, "auto"), (f"torch=={V}+cpu", None, f"{PT}/cpu")),
    (("Windows", "AMD64", None, "auto"), (f"torch=={V}+cpu", None, f"{PT}/cpu")),
    # Drivers: the newest CUDA build the driver runs.
    (("Linux", "x86_64", "580.95.05", "auto"), (f"torch=={V}+cu130", f"{PT}/cu130", None)),
    (("Linux", "x86_64", "580.65.06", "auto"), (f"torch=={V}+cu130", f"{PT}/cu130", None)),
    (("Linux", "x86_64", "580.65.05", "auto"), (f"torch=={V}+cu128", f"{PT}/cu128", None)),
    (("Linux", "x86_64", "575.57.08", "auto"), (f"torch=={V}+cu128", f"{PT}/cu128", None)),
    (("Linux", "x86_64", "570.26", "auto"), (f"torch=={V}+cu128", f"{PT}/cu128", None)),
    (("Linux", "x86_64", "570.25.99", "auto"), (f"torch=={V}+cu126", f"{PT}/cu126", None)),
    (("Linux", "x86_64", "560.35.03", "auto"), (f"torch=={V}+cu126", f"{PT}/cu126", None)),
    (("Linux", "x86_64", "590.44.01", "auto"), (f"torch=={V}+cu130", f"{PT}/cu130", None)),
    (("Windows", "AMD64", "581.57", "auto"), (f"torch=={V}+cu130", f"{PT}/cu130", None)),
    (("Windows", "AMD64", "580.70", "auto"), (f"torch=={V}+cu128", f"{PT}/cu128", None)),
    (("Windows", "AMD64", "572.16", "auto"), (f"torch=={V}+cu128", f"{PT}/cu128", None)),
    (("Windows", "AMD64", "566.36", "auto"), (f"torch=={V}+cu126", f"{PT}/cu126", None)),
    # A driver too old for every CUDA build: the CPU build (with a note saying why).
    (("Linux", "x86_64", "535.183.01", "auto"), (f"torch=={V}+cpu", None, f"{PT}/cpu")),
    (("Windows", "AMD64", "560.70", "auto"), (f"torch=={V}+cpu", None, f"{PT}/cpu")),
    # The user's choice wins over the driver.
    (("Linux", "x86_64", "580.95.05", "cpu"), (f"torch=={V}+cpu", None, f"{PT}/cpu")),
    (("Linux", "x86_64", None, "cuda"), (f"torch=={V}+cu130", f"{PT}/cu130", None)),
    (("Windows", "AMD64", "570.65", "cuda"), (f"torch=={V}+cu128", f"{PT}/cu128", None)),
    # macOS on Apple silicon: PyPI's own build (CPU and Metal), whatever the choice.
    (("Darwin", "arm64", None, "auto"), (f"torch=={V}", None, None)),
    (("Darwin", "arm64", None, "cpu"), (f"torch=={V}", None, None)),
    # Linux ARM: PyPI's wheel is the CPU build there.
    (("Linux", "aarch64", None, "auto"), (f"torch=={V}", None, None)),
    (("Linux", "aarch64", "570.124.06", "auto"), (f"torch=={V}", None, None)),
]


@pytest.mark.parametrize("facts,expected", TABLE, ids=[" ".join(str(x) for x in f) for f, _ in TABLE])
def test_decision_table(facts, expected) -> None:
    build = decide(*facts, torch_version=V)
    assert (build.requirement, build.index_url, build.fallback_index_url) == expected


def test_notes_say_why_the_cpu_build_was_chosen_over_a_gpu() -> None:
    old = decide("Linux", "x86_64", "535.183.01", "auto", torch_version=V)
    assert old.label == "CPU" and "535.183.01" in old.note and "560.28.03" in old.note
    assert decide("Linux", "x86_64", None, "auto", torch_version=V).note == ""
    assert "no NVIDIA driver" in decide("Linux", "x86_64", None, "cuda", torch_version=V).note
    assert decide("Linux", "x86_64", "575.57.08", "auto", torch_version=V).label == "CUDA (cu128)"


@pytest.mark.parametrize("facts,message", [
    (("Darwin", "x86_64", None, "auto"), "no build for Intel Macs"),
    (("Darwin", "arm64", None, "cuda"), "CUDA builds of torch do not exist for macOS"),
    (("Linux", "x86_64", "535.183.01", "cuda"), "NVIDIA driver 535.183.01 is too old"),
    (("Linux", "x86_64", None, "rocm"), "choose auto, cpu or cuda"),
    (("FreeBSD", "amd64", None, "auto"), "no torch build is known for FreeBSD"),
    (("Linux", "aarch64", None, "cuda"), "no CUDA torch for Linux ARM"),
])
def test_machines_without_a_build_are_refused_in_one_line(facts, message) -> None:
    with pytest.raises(AddonError) as info:
        decide(*facts, torch_version=V)
    assert message in str(info.value) and len(str(info.value).splitlines()) == 1


def test_a_mirror_replaces_the_pytorch_index() -> None:
    build = decide("Linux", "x86_64", "570.124.06", "auto", torch_version=V,
                   mirror="https://mirror.studio.example/pytorch/whl/")
    assert build.index_url == "https://mirror.studio.example/pytorch/whl/cu128"
    cpu = decide("Windows", "AMD64", None, "auto", torch_version=V, mirror="http://m/whl")
    assert cpu.fallback_index_url == "http://m/whl/cpu"


@pytest.mark.parametrize("text,version", [
    ("570.124.06", (570, 124, 6)), ("581.57\n", (581, 57)), ("", None), (None, None),
    ("NVRM version: NVIDIA UNIX x86_64 Kernel Module  550.54.14  Thu Feb 22 01:44:30 UTC 2024",
     (550, 54, 14)), ("No devices were found", None),
])
def test_driver_versions_parse(text, version) -> None:
    assert torch_build.parse_driver_version(text) == version


def _fake_smi(folder: Path, body: str) -> None:
    smi = folder / "nvidia-smi"
    smi.write_text(f"#!/bin/sh\n{body}\n")
    smi.chmod(smi.stat().st_mode | stat.S_IEXEC)


@pytest.mark.skipif(sys.platform == "win32", reason="a shell-script nvidia-smi")
def test_the_driver_comes_from_nvidia_smi_without_torch(tmp_path, monkeypatch) -> None:
    import platform
    _fake_smi(tmp_path, 'echo "575.57.08"')
    monkeypatch.setenv("PATH", f"{tmp_path}{os.pathsep}{os.environ['PATH']}")
    assert torch_build.nvidia_driver_version() == "575.57.08"
    if platform.system() == "Linux" and platform.machine() == "x86_64":
        assert torch_build.detect("auto", V).requirement == f"torch=={V}+cu128"
        assert torch_build.detect("cpu", V).requirement == f"torch=={V}+cpu"
    # An nvidia-smi that fails (driver not loaded) counts as no driver, unless the kernel says so.
    _fake_smi(tmp_path, 'echo "NVIDIA-SMI has failed" >&2; exit 9')
    if not Path("/proc/driver/nvidia/version").exists():
        assert torch_build.nvidia_driver_version() is None
        if platform.system() == "Linux" and platform.machine() == "x86_64":
            assert torch_build.detect("auto", V).requirement == f"torch=={V}+cpu"


def test_the_mirror_comes_from_the_environment(monkeypatch) -> None:
    monkeypatch.setenv("UNIK3D_TORCH_INDEX", "https://mirror.example/whl")
    assert torch_build.mirror_index() == "https://mirror.example/whl"
    monkeypatch.setenv("UNIK3D_TORCH_INDEX", " ")
    assert torch_build.mirror_index() is None


# -- the pin file ---------------------------------------------------------------------------------
def test_one_pin_file_with_exact_pins_of_what_the_worker_needs() -> None:
    found = {p.key: p.version for p in pins.read_pins()}
    assert found == {"torch": "2.13.0", "numpy": "1.26.4", "pillow": "13.0.0", "safetensors": "0.8.0",
                     "huggingface-hub": "2.7.0", "av": "18.1.1", "llvmlite": "0.50.0"}
    assert pins.torch_version(pins.read_pins()) == "2.13.0"
    # The same file ships inside the add-on package (the extension zip) that installs from it.
    assert pins.REQUIREMENTS.parent == Path(pins.__file__).parent


def test_pin_sets_are_fingerprinted_and_only_exact_pins_are_accepted(tmp_path) -> None:
    a = tmp_path / "a.txt"
    a.write_text("# comment\ntorch==2.13.0\nhuggingface_hub==2.7.0  # hub\n")
    b = tmp_path / "b.txt"
    b.write_text("huggingface-hub==2.7.0\ntorch==2.13.0\n")
    assert pins.pin_hash(pins.read_pins(a)) == pins.pin_hash(pins.read_pins(b))
    b.write_text("huggingface-hub==2.7.1\ntorch==2.13.0\n")
    assert pins.pin_hash(pins.read_pins(a)) != pins.pin_hash(pins.read_pins(b))
    b.write_text("torch==2.13.0\nnumpy>=1.26\n")
    with pytest.raises(AddonError, match=r"b\.txt, line 2: 'numpy>=1.26' is not an exact pin"):
        pins.read_pins(b)
    b.write_text("numpy==1.26.4\n")
    with pytest.raises(AddonError, match="no torch pin"):
        pins.read_pins(b)
