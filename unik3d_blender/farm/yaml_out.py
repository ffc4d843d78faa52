"""A small YAML writer for job bundles: Blender's Python has no PyYAML, and a template is only
maps, lists, strings and numbers.

Maps and lists of maps are written in block style, lists of scalars in flow style (a command's
arguments on one line). Every string is double-quoted with JSON's escapes, which YAML 1.2 reads
the same, so a path, a `{{Param.X}}` format string or a value like `yes` or `1-44` stays a string.
"""
from __future__ import annotations

import json
import re
from typing import Any

_PLAIN_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_.:-]*")


def _scalar(value: Any) -> str:
    if isinstance(value, (dict, list, tuple)):   # empty: _is_scalar lets only those through
        return "{}" if isinstance(value, dict) else "[]"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        if isinstance(value, float) and value != value:
            raise ValueError("NaN has no place in a job bundle")
        return repr(value)
    if value is None:
        return "null"
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    raise TypeError(f"cannot write {type(value).__name__} as YAML")


def _key(key: str) -> str:
    return key if _PLAIN_KEY.fullmatch(key) else json.dumps(key, ensure_ascii=False)


def _is_scalar(value: Any) -> bool:
    return not isinstance(value, (dict, list, tuple)) or len(value) == 0


def _lines(value: Any, indent: int) -> list[str]:
    pad = " " * indent
    out: list[str] = []
    if isinstance(value, dict):
        for key, item in value.items():
            if _is_scalar(item) or (isinstance(item, (list, tuple)) and all(map(_is_scalar, item))):
                out.append(f"{pad}{_key(key)}: {_inline(item)}")
            else:
                out.append(f"{pad}{_key(key)}:")
                out.extend(_lines(item, indent + 2))
        return out
    for item in value:   # a list holding maps or lists
        if _is_scalar(item):
            out.append(f"{pad}- {_scalar(item)}")
            continue
        body = _lines(item, indent + 2)
        out.append(f"{pad}- {body[0].lstrip()}")
        out.extend(body[1:])
    return out


def _inline(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_scalar(v) for v in value) + "]"
    return _scalar(value)


def dumps(document: dict, header: str = "") -> str:
    """The YAML text of `document`, after `header` as comment lines."""
    comments = "".join(f"# {line}".rstrip() + "\n" for line in header.splitlines())
    return comments + "\n".join(_lines(document, 0)) + "\n"
