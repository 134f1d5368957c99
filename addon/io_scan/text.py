"""XYZ / PTS / TXT: whitespace- or comma-separated columns, parsed in blocks.

Nothing here imports bpy.
"""
from __future__ import annotations

import os

import numpy as np

from ..errors import ScanToCADError
from .common import _finite_max, _Rows, _text_blocks


def _read_text(path: str, ext: str) -> tuple[dict, str]:
    """Whitespace- or comma-separated columns: x y z [r g b] [intensity].

    PTS (Leica) uses x y z intensity [r g b] and may start with a point count.
    Parsed TEXT_BLOCK_BYTES at a time: memory is the table of numbers plus one block.
    """
    name = os.path.basename(path)
    rows = None
    promised = None
    first_seen = False
    with open(path, "rb") as f:
        for block in _text_blocks(f, name):
            block = block.replace(b",", b" ").replace(b";", b" ")
            lines = [ln for ln in (l.strip() for l in block.split(b"\n"))
                     if ln and not ln.startswith(b"#") and not ln.startswith(b"//")]
            if rows is None:
                if not lines:
                    continue
                if not first_seen:
                    first_seen = True
                    first = lines[0].split()
                    if len(first) == 1:
                        try:
                            promised = int(first[0])
                        except ValueError:
                            raise ScanToCADError(
                                f"'{name}' has text where numbers belong: '{first[0][:20].decode('latin-1')}'."
                            ) from None
                        if promised < 0:
                            raise ScanToCADError(f"'{name}': the point count on its first line is {promised}.")
                        if promised == 0:
                            raise ScanToCADError(f"'{name}' holds 0 points.")
                        lines = lines[1:]
                        if not lines:
                            continue
                ncols = len(lines[0].split())
                if ncols < 3:
                    raise ScanToCADError(f"'{name}': each line needs at least x y z (found {ncols} values).")
                rows = _Rows(name, ncols, promised)
            rows.add(lines)
            if rows.full:
                break
    if rows is None:
        raise ScanToCADError(f"'{name}' holds {'0' if promised else 'no'} points.")
    if promised is not None and rows.n < promised:
        raise ScanToCADError(f"'{name}': the header promises {promised} points but the file holds only {rows.n}.")
    table = rows.table()
    ncols = rows.ncols
    out: dict = {"xyz": table[:, :3]}
    rgb = None
    if ext == ".pts" and ncols in (4, 7):
        out["intensity"] = table[:, 3]
        if ncols == 7:
            rgb = table[:, 4:7]
    elif ncols == 4:
        out["intensity"] = table[:, 3]
    elif ncols in (6, 7):
        rgb = table[:, 3:6]
        if ncols == 7:
            out["intensity"] = table[:, 6]
    if rgb is not None:
        out["colors"] = (rgb / 255.0 if _finite_max(rgb) > 1.0 else rgb).astype(np.float32)
    return out, ext.lstrip(".")
