"""The files a command line writes beside its .blend, as a table: each `Extra` names its option,
what it is, the endings it takes, the outputs it needs and how it is written. The table gives the
parser its options, the early checks their rules, and the run its writers, so an extra output is
declared in one place.

Every target is checked before any work (its ending, its folder, that it is not an input and
not another output's path), written under a temporary name beside it, and renamed into place only
when everything succeeded (`Staging`), so a refusal or a failure leaves the user's files as
they were.
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Sequence

from .. import validate
from ..errors import AddonError
from . import exits

# Writers: (what the run made, the temporary path to write) → a progress line or None.
Writer = Callable[[Any, str], "str | None"]


@dataclass(frozen=True)
class Extra:
    option: str                                  # "--ply"
    help: str
    what: str                                    # "PLY" (messages: "the PLY ...")
    suffixes: tuple[str, ...] = ()               # a file target must end in one of these
    kind: str = "file"                           # "file" | "folder" | "flag" (no path)
    needs: tuple[tuple[str, ...], ...] = ()      # per group, at least one of these outputs
    metavar: str | None = None
    write: Writer | None = None                  # None: the run writes it itself

    @property
    def dest(self) -> str:
        return self.option.lstrip("-").replace("-", "_")


def add_options(parser: argparse.ArgumentParser, extras: Sequence[Extra]) -> None:
    for extra in extras:
        if extra.kind == "flag":
            parser.add_argument(extra.option, action="store_true", help=extra.help)
        else:
            parser.add_argument(extra.option, default=None, metavar=extra.metavar, help=extra.help)


def _needs_message(extra: Extra, group: tuple[str, ...]) -> str:
    if len(group) == 1:
        return f"{extra.option} needs the {group[0]} output (add {group[0]} to --outputs)"
    return f"{extra.option} needs the {' or '.join(group)} output"


def check_path(path: str, what: str, suffixes: Sequence[str] = (), missing_folder: bool = False) -> str:
    """An output file's absolute path, refused in one line when it cannot be one
    (`validate.check_output_file`: also a folder nothing can really be written to). `missing_folder`: a folder still to
    be made is fine when the nearest one that exists is writable (a farm task's output folder;
    `Staging.make_folders` makes it once every check has passed)."""
    full = os.path.abspath(os.path.expanduser(path))
    folder = os.path.dirname(full)
    if not missing_folder or os.path.isdir(folder):
        return validate.check_output_file(path, what, suffixes)
    if suffixes and not full.lower().endswith(tuple(suffixes)):
        raise AddonError(f"{full}: the {what} must end in {' or '.join(suffixes)}")
    while not os.path.exists(folder):
        folder = os.path.dirname(folder)
    if not os.path.isdir(folder):
        raise AddonError(f"{full}: folder {folder} for the {what} cannot be made (not a writable folder)")
    validate.probe_folder(folder, f"{full}: the folder for the {what}")
    return full


def check_folder(path: str, what: str) -> str:
    """An existing output folder that can really be written: its absolute path."""
    return validate.check_output_folder(path, what)


def same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether two paths name one file (through links, `..`, or hard links)."""
    a, b = os.path.abspath(os.path.expanduser(os.fspath(a))), os.path.abspath(os.path.expanduser(os.fspath(b)))
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_not_inputs(targets: dict[str, str], names: dict[str, str], inputs: dict[str, Any]) -> None:
    """Refuse, by name, an output that is also an input or another output's path.
    `targets`: {key: path}; `names`: {key: its option, e.g. "-o"}; `inputs`: {option: path or
    None} ("the image" for a positional one)."""
    seen: dict[str, str] = {}
    for key, path in targets.items():
        for other, other_path in seen.items():
            if same_file(path, other_path):
                raise AddonError(f"{path}: {names.get(other, other)} and {names.get(key, key)} "
                                 "name the same file")
        seen[key] = path
        for label, source in inputs.items():
            if source and os.path.exists(os.fspath(source)) and same_file(path, source):
                raise AddonError(f"{path}: {names.get(key, key)} would overwrite the input "
                                 f"({label}); choose another path")


def requested(args: argparse.Namespace, extras: Sequence[Extra]) -> list[Extra]:
    return [e for e in extras if getattr(args, e.dest, None)]


def check_targets(args: argparse.Namespace, extras: Sequence[Extra], outputs: Iterable[str],
                  inputs: dict[str, Any], main: dict[str, str],
                  main_names: dict[str, str] | None = None) -> dict[str, str]:
    """{dest: absolute target} for every extra asked for, after every rule: endings, folders, the
    outputs it needs, no output on an input, no two outputs on one path. `main` holds the
    command's own targets already checked ({"output": OUT.blend}), `main_names` their options
    (default "-o" for "output"); `inputs` {option: path or None} the files it reads."""
    outputs = set(outputs)
    targets = dict(main)
    names = {"output": "-o", **(main_names or {})}
    for extra in requested(args, extras):
        for group in extra.needs:
            if not outputs & set(group):
                raise AddonError(_needs_message(extra, group))
        value = getattr(args, extra.dest)
        names[extra.dest] = extra.option
        if extra.kind == "file":
            targets[extra.dest] = check_path(value, extra.what, extra.suffixes)
        elif extra.kind == "folder":
            targets[extra.dest] = check_folder(value, extra.what)
    check_not_inputs(targets, names, inputs)
    return targets


class Staging:
    """Temporary names beside each target; `commit` renames them into place, `discard` removes
    whatever is left (also Blender's `.blend1` backups of a temporary .blend)."""

    def __init__(self, targets: dict[str, str], folders: Iterable[str] = ()) -> None:
        self.targets = dict(targets)
        self.folders = set(folders)
        self.made: list[str] = []   # folders make_folders made, outermost first
        self.tmp: dict[str, str] = {}
        for key, path in self.targets.items():
            if key in self.folders:
                self.tmp[key] = tempfile.mkdtemp(prefix=".unik3d_part", dir=path)
            else:
                stem, ext = os.path.splitext(path)
                self.tmp[key] = f"{path}.part{os.getpid()}{ext}"

    def make_folders(self) -> None:
        """Make the missing folders of file targets (removed again by `discard` if nothing was
        committed into them)."""
        for key, path in self.targets.items():
            folder = os.path.dirname(path)
            if key in self.folders or os.path.isdir(folder):
                continue
            missing = []
            while not os.path.exists(folder):
                missing.append(folder)
                folder = os.path.dirname(folder)
            os.makedirs(os.path.dirname(path))
            self.made.extend(reversed(missing))

    def commit(self) -> None:
        """Every output into place, Ctrl-C held meanwhile (all of them or, before, none)."""
        with exits.shielded():
            self.made = []
            for key, tmp in self.tmp.items():
                target = self.targets[key]
                if key in self.folders:
                    for name in sorted(os.listdir(tmp)):
                        os.replace(os.path.join(tmp, name), os.path.join(target, name))
                    os.rmdir(tmp)
                else:
                    os.replace(tmp, target)
                    _remove(tmp + "1")   # Blender's backup when the temporary .blend was saved twice
            self.tmp = {}
            exits.mark_written()

    def discard(self) -> None:
        for key, tmp in self.tmp.items():
            if key in self.folders:
                shutil.rmtree(tmp, ignore_errors=True)
                continue
            for leftover in (tmp, tmp + "1"):
                _remove(leftover)
        self.tmp = {}
        for folder in reversed(self.made):   # innermost first; only if still empty
            try:
                os.rmdir(folder)
            except OSError:
                pass
        self.made = []


def _remove(path: str) -> None:
    if os.path.exists(path):
        try:
            os.remove(path)
        except OSError:
            pass


def write_all(run: Any, extras: Sequence[Extra], args: argparse.Namespace, staging: Staging,
              say: Callable[[str], None]) -> None:
    """Run the writer of every extra asked for (each gets `run`, what it writes from), in table
    order, into its temporary name; a failure names the final target, not the temporary."""
    for extra in requested(args, extras):
        if extra.write is None:
            continue
        target = staging.targets.get(extra.dest, extra.option)
        try:
            line = extra.write(run, staging.tmp.get(extra.dest, ""))
        except (OSError, RuntimeError) as exc:
            raise AddonError(f"{target}: cannot write the {extra.what} ({' '.join(str(exc).split())[:200]})") from None
        if line:
            say(line)
