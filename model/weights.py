"""Find, read and strictly validate UniK3D checkpoints; write our own in the official HF layout.

Accepted `weights`:
- a `.safetensors` file;
- a Hugging Face snapshot folder (`config.json` + `model.safetensors`, or `pytorch_model.bin`);
- a `.bin` / `.pth` / `.pt` state dict, read only with `torch.load(weights_only=True)` so that a
  pickle can never run code (a `{"model": sd}` / `{"state_dict": sd}` wrapper is unwrapped);
- a hub id such as `lpiccinelli/unik3d-vits` (from the HF cache, or downloaded when allowed);
- `None`: the bundled default (`default_weights()`).

Everything is checked before a tensor is used: every expected tensor present with its shape, no
unexpected tensor, floating point dtypes only. safetensors headers are parsed here (not trusted to
the library) so that a hostile header size or offset table gives one clear line.
"""
from __future__ import annotations

import json
import os
import re
import struct
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

import torch

from .config import Arch, arch_from_config, arch_from_shapes
from .errors import UniK3DError

Progress = Callable[[str, float], None]

# Only the three official checkpoints are published; smaller ARCHS entries are ours (demo/training).
HUB_IDS = {f"lpiccinelli/unik3d-{name}": name for name in ("vits", "vitb", "vitl")}
DEMO_DIR = Path(__file__).resolve().parent / "weights_demo"
TORCH_SUFFIXES = {".bin", ".pth", ".pt", ".ckpt"}
WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin")

# safetensors dtype tag -> bytes per element; only the floating ones are accepted for a model.
_ST_SIZES = {"F64": 8, "F32": 4, "F16": 2, "BF16": 2, "F8_E4M3": 1, "F8_E5M2": 1,
             "I64": 8, "I32": 4, "I16": 2, "I8": 1, "U64": 8, "U32": 4, "U16": 2, "U8": 1,
             "BOOL": 1}
_ST_FLOATS = {"F64", "F32", "F16", "BF16"}
_TORCH_FLOATS = {torch.float64, torch.float32, torch.float16, torch.bfloat16}
_MAX_HEADER = 100 * 1024 * 1024  # the safetensors format's own limit
_HUB_RE = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")


@dataclass
class Checkpoint:
    state_dict: dict[str, torch.Tensor]
    arch: Arch
    source: str          # the file the tensors came from (resolved path)
    demo: bool           # True for the bundled demo model (not the official weights)


def default_weights() -> Path:
    """The weights used when none are given: the bundled demo model folder, if shipped."""
    if (DEMO_DIR / "model.safetensors").is_file():
        return DEMO_DIR
    raise UniK3DError("no weights configured: pass a .safetensors file, a Hugging Face snapshot "
                      "folder or a hub id such as lpiccinelli/unik3d-vits (with network allowed)")


def load_checkpoint(weights: str | os.PathLike | None, allow_network: bool = False,
                    progress: Progress | None = None) -> Checkpoint:
    """Locate, read and validate a checkpoint; raise UniK3DError with one line on any problem."""
    demo = False
    if weights is None:
        path = default_weights()
        demo = True
    else:
        path = _locate(weights, allow_network, progress)
    file, config = _weights_file(path)
    if config is not None and config.get("demo") is True:
        demo = True
    if progress:
        progress("weights", 0.0)
    if file.suffix == ".safetensors" or (file.suffix not in TORCH_SUFFIXES and _looks_safetensors(file)):
        shapes, dtypes = read_safetensors_header(file)
        arch = _arch(shapes, config, file)
        _check_dtypes(dtypes, file)
        validate_shapes(shapes, expected_shapes(arch), file)
        state_dict = _load_safetensors(file)
    else:
        state_dict = _load_torch(file)
        shapes = {k: tuple(v.shape) for k, v in state_dict.items()}
        arch = _arch(shapes, config, file)
        _check_dtypes({k: v.dtype for k, v in state_dict.items()}, file)
        validate_shapes(shapes, expected_shapes(arch), file)
    if progress:
        progress("weights", 1.0)
    return Checkpoint(state_dict, arch, str(file.resolve()), demo)


def expected_shapes(arch: Arch) -> dict[str, tuple[int, ...]]:
    """{name: shape} of the network's state dict for `arch` (built on the meta device)."""
    try:
        from .network import expected_shapes as network_shapes
    except ImportError as exc:  # only while the network module is missing from an install
        raise UniK3DError(f"cannot validate weights: the network module is unavailable ({exc})") from None
    return {k: tuple(int(d) for d in v) for k, v in network_shapes(arch).items()}


def validate_shapes(shapes: Mapping[str, Sequence[int]], expected: Mapping[str, Sequence[int]],
                    source: str | os.PathLike) -> None:
    """Strict check: the same tensor names with the same shapes, reported one problem per line."""
    got = {k: tuple(v) for k, v in shapes.items()}
    want = {k: tuple(v) for k, v in expected.items()}
    missing = [k for k in want if k not in got]
    extra = [k for k in got if k not in want]
    wrong = [k for k in want if k in got and got[k] != want[k]]
    more = lambda n: f" (and {n} more)" if n else ""  # noqa: E731
    if wrong:
        k = wrong[0]
        raise UniK3DError(f"{source}: tensor {k} has shape {list(got[k])}, expected "
                          f"{list(want[k])}{more(len(wrong) - 1 + len(missing) + len(extra))}")
    if missing:
        k = missing[0]
        raise UniK3DError(f"{source}: tensor {k} is missing (expected shape {list(want[k])})"
                          f"{more(len(missing) - 1 + len(extra))}")
    if extra:
        k = extra[0]
        raise UniK3DError(f"{source}: unexpected tensor {k} with shape {list(got[k])}"
                          f"{more(len(extra) - 1)}")


def read_safetensors_header(file: Path) -> tuple[dict[str, tuple[int, ...]], dict[str, str]]:
    """Parse and sanity-check a safetensors header without reading the tensor data."""
    size = _file_size(file)
    if size == 0:
        raise UniK3DError(f"{file}: empty file")
    if size < 8:
        raise UniK3DError(f"{file}: truncated (only {size} bytes)")
    with open(file, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        if n == 0 or n > _MAX_HEADER:
            raise UniK3DError(f"{file}: not a valid safetensors file (header size {n})")
        if 8 + n > size:
            raise UniK3DError(f"{file}: truncated (header needs {8 + n} bytes, file has {size})")
        raw = f.read(n)
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        raise UniK3DError(f"{file}: corrupt safetensors header (not JSON)") from None
    if not isinstance(header, dict):
        raise UniK3DError(f"{file}: corrupt safetensors header (not a table of tensors)")
    data_len = size - 8 - n
    shapes: dict[str, tuple[int, ...]] = {}
    dtypes: dict[str, str] = {}
    end_max = 0
    for name, info in header.items():
        if name == "__metadata__":
            continue
        try:
            dtype, shape, (begin, end) = info["dtype"], info["shape"], info["data_offsets"]
            ok = (dtype in _ST_SIZES and isinstance(shape, list)
                  and all(type(d) is int and d >= 0 for d in shape)
                  and type(begin) is int and type(end) is int and 0 <= begin <= end)
        except (TypeError, KeyError, ValueError):
            ok = False
        if not ok:
            raise UniK3DError(f"{file}: corrupt safetensors header (entry {name!r})")
        numel = 1
        for d in shape:
            numel *= d
        if end - begin != numel * _ST_SIZES[dtype]:
            raise UniK3DError(f"{file}: corrupt safetensors header (tensor {name} size does not "
                              f"match its shape {shape})")
        end_max = max(end_max, end)
        shapes[name] = tuple(shape)
        dtypes[name] = dtype
    if end_max > data_len:
        raise UniK3DError(f"{file}: truncated ({data_len} bytes of tensor data, header needs {end_max})")
    if not shapes:
        raise UniK3DError(f"{file}: not a checkpoint (no tensors)")
    return shapes, dtypes


def write_checkpoint(state_dict: Mapping[str, torch.Tensor], folder: str | os.PathLike, arch: Arch,
                     config: Mapping | None = None) -> Path:
    """Write `folder/config.json` + `folder/model.safetensors` (the official HF layout)."""
    from safetensors.torch import save_file
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cfg = dict(config) if config is not None else config_for(arch)
    tensors = {k: v.detach().to("cpu").contiguous() for k, v in state_dict.items()}
    # Temp files in the same folder + rename, so that a crash never leaves a half-written model.
    fd, tmp = tempfile.mkstemp(prefix=".model.", suffix=".tmp", dir=folder)
    os.close(fd)
    try:
        save_file(tensors, tmp, metadata={"format": "pt"})
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; a checkpoint is meant to be shared and shipped
        os.replace(tmp, folder / "model.safetensors")
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    _write_text(folder / "config.json", json.dumps(cfg, indent=2))
    return folder


def config_for(arch: Arch) -> dict:
    """A config.json in the official layout holding what the state dict does not pin down."""
    names = {384: "dinov2_vits14", 768: "dinov2_vitb14", 1024: "dinov2_vitl14"}
    encoder = {"name": names.get(arch.embed_dim, arch.name), "embed_dim": arch.embed_dim,
               "output_idx": list(arch.output_idx), "use_norm": arch.use_norm,
               "num_heads": arch.num_heads, "patch_size": arch.patch_size}
    return {
        "model": {"name": "UniK3D", "num_heads": arch.decoder_heads, "expansion": arch.expansion,
                  "pixel_encoder": encoder, "pixel_decoder": {"hidden_dim": arch.hidden_dim}},
        "data": {"shape_constraints": {"ratio_bounds": list(arch.ratio_bounds),
                                       "pixels_min": arch.pixels_bounds[0],
                                       "pixels_max": arch.pixels_bounds[1], "shape_mult": 14}},
        "eps": arch.eps,
    }


# --------------------------------------------------------------------------------- locating

def _locate(weights: str | os.PathLike, allow_network: bool, progress: Progress | None) -> Path:
    if not isinstance(weights, (str, os.PathLike)):
        raise UniK3DError(f"weights: expected a path or hub id, got {type(weights).__name__}")
    text = os.fspath(weights)
    if not isinstance(text, str) or not text.strip():
        raise UniK3DError("weights: empty path")
    path = Path(text).expanduser()
    if path.exists():
        return path
    if _HUB_RE.match(text) and not text.startswith((".", "/", "~")):
        return _from_hub(text, allow_network, progress)
    raise UniK3DError(f"{text}: no such file or folder")


def _from_hub(repo_id: str, allow_network: bool, progress: Progress | None) -> Path:
    try:
        import huggingface_hub as hub
        from huggingface_hub import errors as hub_errors
    except ImportError:
        raise UniK3DError(f"{repo_id}: is not a local file, and huggingface_hub (needed for hub "
                          "ids) is not installed") from None
    # The standard HF cache first, with no network: a model downloaded once works offline.
    cached = _hub_cached(hub, repo_id)
    if cached is not None:
        return cached
    if not allow_network:
        raise UniK3DError(f"{repo_id}: not a local file and not in the Hugging Face cache; allow "
                          "network access (--allow-network / allow_network=True, or the add-on's "
                          "'Allow Online Access') to download it")
    tqdm_class = _tqdm_forwarding(progress) if progress else None
    try:
        config = hub.hf_hub_download(repo_id, "config.json", tqdm_class=tqdm_class)
        for name in WEIGHT_FILES:
            try:
                hub.hf_hub_download(repo_id, name, tqdm_class=tqdm_class)
                break
            except hub_errors.EntryNotFoundError:
                continue
        else:
            raise UniK3DError(f"{repo_id}: the hub repository has no model.safetensors or "
                              "pytorch_model.bin")
    except UniK3DError:
        raise
    except (hub_errors.RepositoryNotFoundError, hub_errors.GatedRepoError):
        raise UniK3DError(f"{repo_id}: no such (public) Hugging Face repository") from None
    except Exception as exc:  # network, proxy, disk: all become one line
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UniK3DError(f"{repo_id}: download failed ({msg})") from None
    return Path(config).parent


def _hub_cached(hub, repo_id: str) -> Path | None:
    try:
        config = Path(hub.hf_hub_download(repo_id, "config.json", local_files_only=True))
    except Exception:
        return None
    for name in WEIGHT_FILES:
        if (config.parent / name).is_file():
            return config.parent
        try:
            hub.hf_hub_download(repo_id, name, local_files_only=True)
            return config.parent
        except Exception:
            continue
    return None


def _tqdm_forwarding(progress: Progress):
    """A tqdm class that shows the usual bar and also reports the fraction to `progress`."""
    from tqdm.auto import tqdm

    class Forwarding(tqdm):
        # Own count: a disabled bar (HF_HUB_DISABLE_PROGRESS_BARS, no tty) does not track `n`.
        def update(self, n=1):
            self._forwarded = getattr(self, "_forwarded", 0) + (n or 0)
            if self.total:
                progress("download", min(1.0, self._forwarded / self.total))
            return super().update(n)

    return Forwarding


def _weights_file(path: Path) -> tuple[Path, dict | None]:
    """The tensor file for a path (file or snapshot folder) and the folder's config.json, if any."""
    if path.is_dir():
        file = next((path / n for n in WEIGHT_FILES if (path / n).is_file()), None)
        if file is None:
            found = sorted(p.name for p in path.glob("*.safetensors")) + sorted(
                p.name for p in path.iterdir() if p.suffix in TORCH_SUFFIXES)
            if len(found) == 1:
                file = path / found[0]
            else:
                what = f" (found {', '.join(found)}; name one)" if found else ""
                raise UniK3DError(f"{path}: folder has no model.safetensors or pytorch_model.bin{what}")
        config_path = path / "config.json"
    elif path.is_file():
        file = path
        config_path = path.parent / "config.json"
        # A config beside a bare file only counts in the official layout (same folder, std name).
        if file.name not in WEIGHT_FILES:
            config_path = None
    else:
        raise UniK3DError(f"{path}: not a file or folder")
    config = _read_config(config_path) if config_path is not None and config_path.is_file() else None
    return file, config


def _read_config(path: Path) -> dict:
    try:
        text = path.read_text(encoding="utf-8")
        config = json.loads(text)
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise UniK3DError(f"{path}: not a readable JSON config ({type(exc).__name__})") from None
    if not isinstance(config, dict):
        raise UniK3DError(f"{path}: not a model config (expected a JSON object)")
    return config


def _arch(shapes: Mapping[str, Sequence[int]], config: dict | None, file: Path) -> Arch:
    if config is not None:
        try:
            return arch_from_config(config, shapes, source=str(file))
        except (AttributeError, TypeError, ValueError) as exc:
            raise UniK3DError(f"{file.parent / 'config.json'}: malformed model config ({exc})") from None
    return arch_from_shapes(shapes, source=str(file))


# ---------------------------------------------------------------------------------- reading

def _file_size(file: Path) -> int:
    try:
        return file.stat().st_size
    except OSError as exc:
        raise UniK3DError(f"{file}: cannot read ({exc.strerror or exc})") from None


def _looks_safetensors(file: Path) -> bool:
    """Sniff a file with an unusual suffix: 8-byte length then a JSON object."""
    try:
        with open(file, "rb") as f:
            head = f.read(9)
    except OSError:
        return False
    return len(head) == 9 and head[8:9] == b"{"


def _load_safetensors(file: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file
    try:
        return load_file(str(file), device="cpu")
    except Exception as exc:  # header already checked, so this is data corruption or I/O
        raise UniK3DError(f"{file}: corrupt safetensors file ({_first_line(exc)})") from None


def _load_torch(file: Path) -> dict[str, torch.Tensor]:
    import pickle
    size = _file_size(file)
    if size == 0:
        raise UniK3DError(f"{file}: empty file")
    with open(file, "rb") as f:
        magic = f.read(2)
    # torch.save writes a zip (new) or a protocol-2 pickle (legacy); anything else is not ours,
    # and must not reach the unpickler, whose opcode errors would read like a hostile pickle.
    if magic != b"PK" and magic[:1] != b"\x80":
        hint = "" if file.suffix in TORCH_SUFFIXES else "; expected .safetensors, .bin, .pth or .pt"
        raise UniK3DError(f"{file}: not a checkpoint (neither safetensors nor a PyTorch zip/pickle{hint})")
    try:
        with warnings.catch_warnings():  # e.g. "pickle protocol 4": noise on a one-line CLI
            warnings.simplefilter("ignore")
            obj = torch.load(file, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        text = str(exc)
        if "Weights only load failed" in text or "WeightsUnpickler" in text:
            raise UniK3DError(f"{file}: refusing to unpickle: it is not a plain tensor state dict "
                              f"({_unpickler_reason(text)}); only weights_only loading is allowed") from None
        raise UniK3DError(f"{file}: not a PyTorch checkpoint ({_first_line(exc)})") from None
    except (RuntimeError, EOFError, OSError, ValueError, struct.error) as exc:
        text = _first_line(exc)
        kind = "truncated or corrupt" if re.search(r"zip|central directory|EOF|ran out", text, re.I) \
            else "not a PyTorch checkpoint"
        raise UniK3DError(f"{file}: {kind} ({text})") from None
    except Exception:  # the unpickler raises KeyError/IndexError/... on arbitrary bytes
        raise UniK3DError(f"{file}: not a PyTorch checkpoint (not a pickle or zip file)") from None
    if isinstance(obj, dict):
        for key in ("model", "state_dict"):
            inner = obj.get(key)
            if isinstance(inner, dict) and inner and all(isinstance(v, torch.Tensor) for v in inner.values()):
                obj = inner
                break
    if not isinstance(obj, dict) or not obj:
        raise UniK3DError(f"{file}: not a checkpoint (expected a dict of tensors, found "
                          f"{type(obj).__name__})")
    bad = next((k for k, v in obj.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)), None)
    if bad is not None:
        raise UniK3DError(f"{file}: not a checkpoint (entry {bad!r} is a {type(obj[bad]).__name__}, "
                          "not a tensor)")
    return dict(obj)


def _check_dtypes(dtypes: Mapping[str, object], file: Path) -> None:
    for name, dtype in dtypes.items():
        ok = dtype in _ST_FLOATS if isinstance(dtype, str) else dtype in _TORCH_FLOATS
        if not ok:
            shown = dtype if isinstance(dtype, str) else str(dtype).replace("torch.", "")
            raise UniK3DError(f"{file}: tensor {name} has dtype {shown}, expected floating point")


def _unpickler_reason(text: str) -> str:
    """The useful part of torch's weights_only error: the blocked global, or the bad opcode."""
    found = re.search(r"GLOBAL ([\w.]+)", text)
    if found:
        return f"it calls {found.group(1)}"
    found = re.search(r"Unsupported operand \d+", text)
    return found.group(0) if found else "unsupported content"


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    if not text:
        return type(exc).__name__
    return text.splitlines()[0].split(". ")[0][:200]


def _write_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
