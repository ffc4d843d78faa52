"""USD text (usda) for what a Blender USD exporter leaves out: a point cloud as `UsdGeomPoints`
(positions, widths, displayColor, confidence) placed by its object's matrix. Blender 4.2 LTS's
exporter writes no point clouds; its text output gets the prim inserted into its root prim. No
bpy: the prim is made from arrays."""
from __future__ import annotations

import io
import re

import numpy as np

_IDENT = re.compile(r"[^A-Za-z0-9_]")


def prim_name(name: str) -> str:
    """A valid USD prim name for a Blender name (as Blender's exporter spells them)."""
    out = _IDENT.sub("_", name) or "_"
    return "_" + out if out[0].isdigit() else out


def _array(values: np.ndarray, tuple_fmt: str | None) -> str:
    buf = io.StringIO()
    if tuple_fmt is None:
        np.savetxt(buf, np.asarray(values, np.float32).reshape(-1, 1), fmt="%.9g", newline=", ")
    else:
        np.savetxt(buf, np.asarray(values, np.float32), fmt=tuple_fmt, newline=", ")
    return "[" + buf.getvalue().rstrip(", ") + "]"


def _matrix(m: np.ndarray) -> str:
    # USD's matrix4d is row-major for row vectors (translation in the last row).
    rows = np.asarray(m, np.float64).T
    return "(" + ", ".join("(" + ", ".join(f"{v:.17g}" for v in row) + ")" for row in rows) + ")"


def points_prim(name: str, matrix: np.ndarray, positions: np.ndarray, widths: np.ndarray,
                colors: np.ndarray | None = None, primvars: dict[str, np.ndarray] | None = None,
                indent: str = "    ") -> str:
    """An Xform `name` (transform `matrix`, 4×4 column vectors) holding a Points prim of the
    same name; `colors` linear RGB, per point."""
    ident = prim_name(name)
    pts = _array(positions, "(%.9g, %.9g, %.9g)")
    lines = [f'def Xform "{ident}"', "{",
             f"    matrix4d xformOp:transform = {_matrix(matrix)}",
             '    uniform token[] xformOpOrder = ["xformOp:transform"]', "",
             f'    def Points "{ident}"', "    {",
             f"        point3f[] points = {pts}",
             f"        float[] widths = {_array(widths, None)} (", '            interpolation = "vertex"', "        )"]
    if colors is not None:
        lines += [f"        color3f[] primvars:displayColor = {_array(colors, '(%.9g, %.9g, %.9g)')} (",
                  '            interpolation = "vertex"', "        )"]
    for key, values in (primvars or {}).items():
        lines += [f"        float[] primvars:{prim_name(key)} = {_array(values, None)} (",
                  '            interpolation = "vertex"', "        )"]
    lines += ["    }", "}"]
    return "\n".join(indent + line if line else "" for line in lines) + "\n"


def insert_in_root(text: str, block: str) -> str:
    """`text` (a usda layer with one top-level prim, as Blender writes them) with `block` added
    as the last child of that prim."""
    tops = [m for m in re.finditer(r"^def ", text, re.MULTILINE)]
    end = text.rstrip().rfind("}")
    if len(tops) != 1 or end < 0:
        raise ValueError("not a usda layer with a single root prim")
    return text[:end] + "\n" + block + text[end:]
