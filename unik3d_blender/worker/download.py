"""Official UniK3D weights from Hugging Face, through a worker of their own (the download needs
huggingface_hub, which lives in the runtime, not in Blender): resumable, checked against the
Hub's size and SHA-256, and only a complete download gets its final folder name."""
from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Callable

from .. import choices
from ..errors import AddonError
from . import client
from .protocol import take_reply

HUB_FILES = ("config.json", "model.safetensors")
WEIGHTS_LICENCE = (
    "The official UniK3D weights are licensed CC BY-NC-SA 4.0:",
    "non-commercial use only, share-alike, with attribution to the authors.",
    "This add-on's own code is GPL-3.0-or-later; that does not change the weights' licence.",
)
WEIGHTS_LICENCE_URL = "https://creativecommons.org/licenses/by-nc-sa/4.0/"


def hub_repo(variant: str) -> str:
    """The Hugging Face repository of an official variant (vits, vitb, vitl)."""
    return f"lpiccinelli/unik3d-{variant}"



def download_hub_weights(variant: str, dest: str | os.PathLike,
                         progress: Callable[[float], None] | None = None,
                         cancelled: Callable[[], bool] | None = None, *,
                         online: bool | None = None, python: str | None = None) -> Path:
    """Download an official variant into `dest/unik3d-<variant>/`; AddonError on failure.

    The download runs in a worker of its own (huggingface_hub in the runtime: a broken transfer
    resumes where it stopped, every file is checked against the Hub's size and SHA-256);
    `cancelled` returning True kills that worker and removes its partial files. `online`
    defaults to Blender's "Allow Online Access"; without it nothing is fetched. Only a
    complete, verified download gets the final folder name, so a failed or cancelled one never
    looks like usable weights."""
    if variant not in choices.values(choices.HUB_VARIANT):
        raise AddonError(f"Unknown UniK3D variant '{variant}': use vits, vitb or vitl")
    if online is None:
        import bpy  # Blender's own "Allow Online Access", only when the caller did not say
        online = bool(bpy.app.online_access)
    if not online:
        raise AddonError("Online access is off (Preferences > System > Network): not downloading weights")
    python = python or client.default_python()
    final = Path(dest) / f"unik3d-{variant}"
    repo = hub_repo(variant)
    os.makedirs(dest, exist_ok=True)

    def on_event(msg: dict) -> None:
        if msg.get("event") == "progress" and progress is not None:
            progress(float(msg.get("fraction", 0.0)))

    # A worker of its own: cancelling the download must not stop a reconstruction's worker.
    worker = client.Worker(python)
    try:
        worker.launch()
        rid = worker.submit({"cmd": "download", "repo": repo, "dest": str(final), "files": list(HUB_FILES)})
        reply = None
        while reply is None:
            if cancelled is not None and cancelled():
                raise AddonError("Download cancelled")
            reply = take_reply(worker.poll(wait=0.05), rid, on_event)
    except BaseException:
        worker.kill()
        # huggingface_hub downloads to per-process temporary files, which a new worker would not
        # reuse: nothing of a cancelled or failed download is worth keeping.
        shutil.rmtree(final.with_name(final.name + ".part"), ignore_errors=True)
        raise
    worker.kill()
    if not reply.get("ok"):
        shutil.rmtree(final.with_name(final.name + ".part"), ignore_errors=True)
        raise AddonError(f"Could not download {repo}: {reply.get('error') or 'the worker failed'}")
    (final / "LICENSE-WEIGHTS.txt").write_text(
        f"{repo}: {' '.join(WEIGHTS_LICENCE[:2])}\n{WEIGHTS_LICENCE_URL}\n",
        encoding="utf-8")
    return final
