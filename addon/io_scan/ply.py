"""PLY: the reader (ascii, binary little and big endian; other elements skipped) and write_ply.

Nothing here imports bpy.
"""
from __future__ import annotations

import os

import numpy as np

from ..errors import ScanToCADError
from .common import _fields_from_columns, _header_text, _read_header, _remaining, _Rows, _text_blocks

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_PLY_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")


def _parse_ply_header(header: list[bytes], name: str) -> tuple[str, list[list]]:
    """PLY header lines -> (format, [[element name, count, [(property, dtype or None)], has_list]])."""
    fmt = None
    elements: list[list] = []
    for raw in header:
        first = raw.split(maxsplit=1)[0] if raw else b""
        if first in (b"", b"comment", b"obj_info", b"end_header"):
            continue
        parts = _header_text(raw, name, "PLY").split()
        key = parts[0]
        if key == "format":
            if fmt is not None:
                raise ScanToCADError(f"'{name}': the PLY header has two 'format' lines.")
            if len(parts) not in (2, 3) or parts[1] not in _PLY_FORMATS:
                raise ScanToCADError(f"'{name}': unknown PLY format '{' '.join(parts[1:])[:40]}'.")
            fmt = parts[1]
        elif key == "element":
            if len(parts) != 3:
                raise ScanToCADError(f"'{name}': bad PLY element line '{raw[:60].decode('latin-1')}' "
                                     "(expected 'element <name> <count>').")
            if any(e[0] == parts[1] for e in elements):
                raise ScanToCADError(f"'{name}': the PLY header declares element '{parts[1]}' twice.")
            try:
                count = int(parts[2])
            except ValueError:
                raise ScanToCADError(
                    f"'{name}': bad element count '{parts[2][:20]}' for '{parts[1]}' in the PLY header."
                ) from None
            if count < 0:
                raise ScanToCADError(f"'{name}': element '{parts[1]}' has a negative count ({count}).")
            elements.append([parts[1], count, [], False])
        elif key == "property":
            if not elements:
                raise ScanToCADError(f"'{name}': a PLY property comes before any element.")
            el = elements[-1]
            if len(parts) >= 2 and parts[1] == "list":
                if len(parts) != 5 or parts[2] not in _PLY_TYPES or parts[3] not in _PLY_TYPES \
                        or _PLY_TYPES[parts[2]][0] not in "iu":
                    raise ScanToCADError(f"'{name}': bad PLY list property line '{raw[:60].decode('latin-1')}'.")
                pname, ptype = parts[4], None
                el[3] = True
            elif len(parts) == 3 and parts[1] in _PLY_TYPES:
                pname, ptype = parts[2], _PLY_TYPES[parts[1]]
            else:
                raise ScanToCADError(f"'{name}': unknown PLY property line '{raw[:60].decode('latin-1')}'.")
            if any(p == pname for p, _ in el[2]):
                raise ScanToCADError(
                    f"'{name}': property '{pname}' of element '{el[0]}' is declared twice in the PLY header."
                )
            el[2].append((pname, ptype))
        # other keywords are not in the PLY specification; ignored as before
    if fmt is None:
        raise ScanToCADError(f"'{name}': unknown PLY format 'None' (no 'format' line).")
    return fmt, elements


def _read_ply(path: str) -> tuple[dict, str]:
    name = os.path.basename(path)
    with open(path, "rb") as f:
        magic = f.readline(16).strip()
        if magic != b"ply":
            raise ScanToCADError(f"'{name}' is not a PLY file (it does not start with 'ply').")
        header = _read_header(f, name, b"end_header")
        fmt, elements = _parse_ply_header(header, name)
        vi = next((i for i, e in enumerate(elements) if e[0] == "vertex"), None)
        if vi is None:
            raise ScanToCADError(f"'{name}' has no vertex element: it holds no points.")
        _, count, props, has_list = elements[vi]
        pnames = [p for p, _ in props]
        if not all(a in pnames for a in ("x", "y", "z")):
            raise ScanToCADError(f"'{name}': the vertex element has no x, y, z properties.")
        if has_list:
            raise ScanToCADError(f"'{name}': list properties on vertices are not supported.")
        if count == 0:
            raise ScanToCADError(f"'{name}' holds 0 points.")
        if any(e[3] for e in elements[:vi]):
            raise ScanToCADError(f"'{name}': elements with lists before the vertices are not supported.")
        left = _remaining(f)
        dtypes = {p: np.dtype(t) for p, t in props}
        if fmt == "ascii":
            # every row takes at least 2 bytes ("0\n"), so no count may pass the body's length
            for e in elements[: vi + 1]:
                if e[1] > left:
                    raise ScanToCADError(
                        f"'{name}': the header promises {e[1]} '{e[0]}' rows but the file holds only "
                        f"{left} bytes after its header."
                    )
            skip = sum(e[1] for e in elements[:vi])
            rows = _Rows(name, len(props), count, what="vertex line")
            for block in _text_blocks(f, name):
                lines = block.split(b"\n")
                if skip:
                    dropped = min(skip, len(lines))
                    lines = lines[dropped:]
                    skip -= dropped
                rows.add(lines)
                if rows.full:
                    break
            if rows.n < count:
                raise ScanToCADError(
                    f"'{name}': the header promises {count} points but the file holds only {rows.n}."
                )
            table = rows.table()
            cols = {p: table[:, i] for i, (p, _) in enumerate(props)}
            return _fields_from_columns(cols.__getitem__, set(pnames), dtypes), "ply-ascii"
        order = "<" if fmt == "binary_little_endian" else ">"
        skip_bytes = 0
        for e in elements[:vi]:
            size = np.dtype([(p, order + t) for p, t in e[2]]).itemsize
            skip_bytes += e[1] * size
            if skip_bytes > left:
                raise ScanToCADError(
                    f"'{name}' is truncated: the header promises {e[1]} '{e[0]}' rows of {size} bytes "
                    f"before the points, but the file holds only {left} bytes after its header."
                )
        dtype = np.dtype([(p, order + t) for p, t in props])
        need = count * dtype.itemsize
        if skip_bytes + need > left:
            have = (left - skip_bytes) // dtype.itemsize
            raise ScanToCADError(
                f"'{name}' is truncated: the header promises {count} points but the file holds only {have}."
            )
        if skip_bytes:
            f.seek(skip_bytes, os.SEEK_CUR)
        body = f.read(need)
    if len(body) < need:
        raise ScanToCADError(
            f"'{name}' is truncated: the header promises {count} points but the file holds only "
            f"{len(body) // dtype.itemsize}."
        )
    rec = np.frombuffer(body, dtype=dtype, count=count)
    short = "ply-binary-le" if order == "<" else "ply-binary-be"
    return _fields_from_columns(lambda k: rec[k], set(pnames), dtypes), short


def write_ply(
    path: str,
    points: np.ndarray,
    colors: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    intensity: np.ndarray | None = None,
    binary: bool = True,
    big_endian: bool = False,
    coord_type: str = "float",
    color_type: str = "uchar",
) -> None:
    """Write a point-cloud PLY.

    points: (N, 3); colors: (N, 3) in [0, 1]; normals: (N, 3); intensity: (N,)
    coord_type: "float" or "double"; color_type: "uchar", "ushort" or "float".
    """
    points = np.asarray(points)
    n = points.shape[0]
    ptype = {"float": "f4", "double": "f8"}[coord_type]
    cols: list[tuple[str, str, np.ndarray]] = [(a, ptype, points[:, i]) for i, a in enumerate("xyz")]
    if normals is not None:
        cols += [(a, "f4", np.asarray(normals)[:, i]) for i, a in enumerate(("nx", "ny", "nz"))]
    if colors is not None:
        c = np.asarray(colors, dtype=np.float64)
        ctype = {"uchar": "u1", "ushort": "u2", "float": "f4"}[color_type]
        if ctype == "f4":
            cv = c
        else:
            cv = np.round(np.clip(c, 0, 1) * np.iinfo(ctype).max)
        cols += [(a, ctype, cv[:, i]) for i, a in enumerate(("red", "green", "blue"))]
    if intensity is not None:
        cols.append(("intensity", "f4", np.asarray(intensity)))
    names = {"f4": "float", "f8": "double", "u1": "uchar", "u2": "ushort"}
    fmt = "ascii" if not binary else ("binary_big_endian" if big_endian else "binary_little_endian")
    header = ["ply", f"format {fmt} 1.0", "comment written by scan_to_cad", f"element vertex {n}"]
    header += [f"property {names[t]} {a}" for a, t, _ in cols]
    header.append("end_header")
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        if binary:
            order = ">" if big_endian else "<"
            rec = np.empty(n, dtype=[(a, order + t) for a, t, _ in cols])
            for a, _, v in cols:
                rec[a] = v
            f.write(rec.tobytes())
        else:
            table = np.column_stack([v.astype(np.float64) for _, _, v in cols])
            fmts = ["%d" if t in ("u1", "u2") else "%.9g" for _, t, _ in cols]
            np.savetxt(f, table, fmt=fmts)
