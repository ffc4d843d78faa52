"""Official checkpoints from the Hugging Face Hub into a folder of the add-on's choosing.

Runs in the worker (the runtime has huggingface_hub; Blender's process does not need it). Files go
into `<dest>.part/` first, where huggingface_hub keeps partial downloads, so a download that was
interrupted (the worker killed on cancel, a dropped connection) resumes from where it stopped the
next time. Each file is checked against the size and, for large (LFS) files, the SHA-256 the Hub
reports; only then is the folder renamed to `<dest>`, so a folder under that name is always whole.
"""
from __future__ import annotations

import hashlib
import os
import re
import shutil
from pathlib import Path
from typing import Callable

from .errors import UniK3DError

_SHA256 = re.compile(r"^[0-9a-f]{64}$")


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _progress_bar(report: Callable[[int, int | None], None]):
    """A tqdm class for huggingface_hub that reports bytes instead of drawing a bar."""
    from tqdm.auto import tqdm

    class Reporter(tqdm):
        def __init__(self, *args, **kwargs):
            kwargs["disable"] = False
            kwargs["file"] = open(os.devnull, "w")  # noqa: SIM115 - closed with the bar
            super().__init__(*args, **kwargs)

        def update(self, n=1):
            shown = super().update(n)
            report(int(self.n), int(self.total) if self.total else None)
            return shown

        def close(self):
            handle = self.fp
            super().close()
            try:
                handle.close()
            except (OSError, AttributeError):
                pass

    return Reporter


def download(repo: str, dest: str | os.PathLike, files: list[str], revision: str | None = None,
             progress: Callable[[float, str], None] | None = None) -> dict:
    """Download `files` of `repo` into `dest`; returns {"path", "files", "bytes"}. UniK3DError on
    failure (the `.part` folder stays, for the next try to resume)."""
    try:
        from huggingface_hub import get_hf_file_metadata, hf_hub_download, hf_hub_url
        from huggingface_hub.errors import HfHubHTTPError
    except ImportError:
        raise UniK3DError("huggingface_hub is not installed in this runtime: Repair it") from None
    dest = Path(dest)
    part = dest.with_name(dest.name + ".part")
    part.mkdir(parents=True, exist_ok=True)
    metas = []
    try:
        for name in files:
            metas.append(get_hf_file_metadata(hf_hub_url(repo, name, revision=revision)))
    except HfHubHTTPError as exc:
        raise UniK3DError(f"cannot reach {repo} on the Hugging Face Hub: {_first_line(exc)}") from None
    except OSError as exc:
        raise UniK3DError(f"cannot reach the Hugging Face Hub for {repo}: {_first_line(exc)}") from None
    sizes = [m.size or 0 for m in metas]
    total = sum(sizes) or 1
    done_before = 0
    for name, meta, size in zip(files, metas, sizes):
        def report(n: int, _total: int | None, before=done_before, name=name) -> None:
            if progress is not None:
                progress(min((before + n) / total, 1.0), name)
        try:
            path = Path(hf_hub_download(repo, name, revision=revision, local_dir=str(part),
                                        tqdm_class=_progress_bar(report)))
        except HfHubHTTPError as exc:
            raise UniK3DError(f"download of {repo}/{name} failed: {_first_line(exc)}") from None
        except OSError as exc:
            raise UniK3DError(f"download of {repo}/{name} failed: {_first_line(exc)}") from None
        got = path.stat().st_size
        if meta.size is not None and got != meta.size:
            path.unlink(missing_ok=True)
            raise UniK3DError(f"{repo}/{name}: downloaded {got} bytes, the Hub says {meta.size}")
        etag = (meta.etag or "").lower()
        if _SHA256.match(etag) and _sha256(path) != etag:
            path.unlink(missing_ok=True)
            raise UniK3DError(f"{repo}/{name}: the download does not match the Hub's SHA-256 "
                              "(corrupted on the way): try again")
        done_before += size
        if progress is not None:
            progress(min(done_before / total, 1.0), name)
    # Complete and verified: huggingface_hub's bookkeeping goes, then the folder takes its name.
    shutil.rmtree(part / ".cache", ignore_errors=True)
    if dest.exists():
        shutil.rmtree(dest)
    part.rename(dest)
    return {"path": str(dest), "files": list(files), "bytes": int(sum(sizes))}


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return (text.splitlines()[0] if text else type(exc).__name__)[:300]
