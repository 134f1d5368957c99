"""Scan readers: PLY, PCD, XYZ/PTS/TXT and LAS/LAZ files -> ScanData.

Why own readers for PLY and PCD: open3d's reader returns an empty cloud instead
of an error on a damaged file, drops intensity and other scalar fields, and
cannot say how many points were invalid. The binary bodies are read with
``numpy.frombuffer`` so a million points take milliseconds. LAS/LAZ go through
laspy, which does that format well.

Nothing here imports bpy.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .errors import ScanToCADError
from .preprocess import bounds

Progress = Callable[[float, str], None] | None

SUPPORTED_EXTENSIONS = (".ply", ".pcd", ".xyz", ".pts", ".txt", ".las", ".laz")

# Coordinates beyond this (metres) are shifted so float32 keeps millimetres:
# float32 spacing is 0.5 mm between 4096 and 8192.
OFFSET_THRESHOLD = 4096.0
#: The length units a scan file's coordinates can be in, as metres per unit.
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}


@dataclass
class ScanData:
    """A scan as read from disk.

    points: (N, 3) float64, ``offset`` already subtracted (original = points + offset)
    colors: (N, 3) float32 in [0, 1], or None
    intensity: (N,) float32 (file units), or None
    normals: (N, 3) float32, or None
    offset: (3,) float64
    n_invalid: points dropped because a coordinate was NaN or infinite
    """

    points: np.ndarray
    colors: np.ndarray | None = None
    intensity: np.ndarray | None = None
    normals: np.ndarray | None = None
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    n_invalid: int = 0
    source_format: str = ""
    path: str = ""

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])


def read_scan(path: str, progress: Progress = None, unit: str = "m") -> ScanData:
    """Read a point-cloud file whose coordinates are in `unit` (UNITS) and return it in
    metres; raise ScanToCADError with one clear message on bad input."""
    if unit not in UNITS:
        raise ScanToCADError(f"Unknown scan unit '{unit}'; choose one of {', '.join(UNITS)}")
    path = os.fspath(path)
    name = os.path.basename(path) or path
    if not os.path.exists(path):
        raise ScanToCADError(f"Scan file not found: {path}")
    if os.path.isdir(path):
        raise ScanToCADError(f"'{name}' is a folder, not a scan file.")
    ext = os.path.splitext(path)[1].lower()
    if ext not in SUPPORTED_EXTENSIONS:
        raise ScanToCADError(
            f"Unsupported scan format '{ext or name}'. Supported: {', '.join(SUPPORTED_EXTENSIONS)}."
        )
    if not os.access(path, os.R_OK):
        raise ScanToCADError(f"Cannot read '{name}': permission denied.")
    if os.path.getsize(path) == 0:
        raise ScanToCADError(f"'{name}' is empty (0 bytes).")
    _report(progress, 0.0, f"Reading {name}")
    try:
        if ext == ".ply":
            fields, fmt = _read_ply(path)
        elif ext == ".pcd":
            fields, fmt = _read_pcd(path)
        elif ext in (".las", ".laz"):
            fields, fmt = _read_las(path)
        else:
            fields, fmt = _read_text(path, ext)
    except PermissionError as exc:
        raise ScanToCADError(f"Cannot read '{name}': permission denied.") from exc
    except OSError as exc:
        raise ScanToCADError(f"Cannot read '{name}': {exc.strerror or exc}.") from exc
    except MemoryError as exc:
        raise ScanToCADError(f"'{name}' is too large for the available memory.") from exc
    _report(progress, 0.8, "Checking points")
    scan = _finish(fields, fmt, path, UNITS[unit])
    _report(progress, 1.0, f"Read {scan.n_points} points")
    return scan


def display_colors(scan: ScanData) -> np.ndarray | None:
    """Colours to show: the file's, else grey levels from intensity, else None.

    Returns (N, 3) float32 in [0, 1]. Intensity is stretched between its 1st and
    99th percentiles because scanners use arbitrary ranges (8, 12 or 16 bit).
    """
    if scan.colors is not None:
        return scan.colors
    if scan.intensity is None:
        return None
    i = scan.intensity.astype(np.float32)
    lo, hi = np.percentile(i, [1.0, 99.0])
    grey = np.clip((i - lo) / (hi - lo), 0.0, 1.0) if hi > lo else np.full_like(i, 0.6)
    return np.repeat(grey[:, None], 3, axis=1).astype(np.float32)


def _report(progress: Progress, fraction: float, text: str) -> None:
    if progress is not None:
        progress(fraction, text)


def _finish(fields: dict, fmt: str, path: str, scale: float = 1.0) -> ScanData:
    """Drop non-finite points, scale to metres, compute the offset, package as ScanData."""
    name = os.path.basename(path)
    xyz = np.asarray(fields["xyz"], dtype=np.float64)
    n_total = xyz.shape[0]
    valid = np.isfinite(xyz).all(axis=1)
    n_valid = int(valid.sum())
    n_invalid = n_total - n_valid
    if n_valid < 2:
        extra = f" ({n_invalid} had NaN or infinite coordinates)" if n_invalid else ""
        raise ScanToCADError(
            f"'{name}' holds {n_valid} valid point{'s' if n_valid != 1 else ''}{extra}; "
            "a scan needs at least 2."
        )
    keep = None if n_invalid == 0 else valid

    def take(a, dtype):
        if a is None:
            return None
        a = np.asarray(a)
        a = a if keep is None else a[keep]
        return np.ascontiguousarray(a, dtype=dtype)

    xyz = xyz if keep is None else xyz[keep]
    if scale != 1.0:
        xyz = xyz * scale
    lo, hi = bounds(xyz)
    far = np.maximum(np.abs(lo), np.abs(hi)) > OFFSET_THRESHOLD
    offset = np.where(far, np.round((lo + hi) / 2.0), 0.0)
    if far.any():
        xyz = xyz - offset
    colors = take(fields.get("colors"), np.float32)
    if colors is not None:
        np.clip(colors, 0.0, 1.0, out=colors)
    return ScanData(
        points=np.ascontiguousarray(xyz, dtype=np.float64),
        colors=colors,
        intensity=take(fields.get("intensity"), np.float32),
        normals=take(fields.get("normals"), np.float32),
        offset=offset.astype(np.float64),
        n_invalid=n_invalid,
        source_format=fmt,
        path=os.path.abspath(path),
    )


# ---------------------------------------------------------------- helpers

def _parse_numbers(tokens: list, name: str) -> np.ndarray:
    """bytes tokens -> float64 array, naming the first bad token on failure."""
    try:
        return np.array(tokens, dtype=np.bytes_).astype(np.float64)
    except ValueError:
        for tok in tokens:
            try:
                float(tok)
            except ValueError:
                shown = tok[:20].decode("latin-1")
                raise ScanToCADError(
                    f"'{name}' has text where numbers belong: '{shown}'."
                ) from None
        raise ScanToCADError(f"'{name}' has values that are not numbers.") from None


def _color_scale(values: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """Colour channel(s) -> float32 in [0, 1] from their storage type."""
    dtype = np.dtype(dtype)
    if dtype.kind in "ui":
        return values.astype(np.float32) / np.float32(np.iinfo(dtype).max)
    values = values.astype(np.float32)
    if values.size and np.nanmax(values) > 1.0:  # float channels written as 0..255
        values /= 255.0
    return values


def _unpack_rgb(packed: np.ndarray) -> np.ndarray:
    """PCL's packed rgb/rgba (float32 or uint32 bits) -> (N, 3) float32 in [0, 1]."""
    bits = np.ascontiguousarray(packed).view(np.uint32)
    rgb = np.empty((bits.shape[0], 3), dtype=np.float32)
    rgb[:, 0] = (bits >> 16) & 0xFF
    rgb[:, 1] = (bits >> 8) & 0xFF
    rgb[:, 2] = bits & 0xFF
    rgb /= 255.0
    return rgb


_INTENSITY_NAMES = ("intensity", "scalar_intensity", "i", "reflectance")


def _fields_from_columns(get, names: set, dtypes: dict) -> dict:
    """Pick xyz / colours / normals / intensity from named columns."""
    out: dict = {"xyz": np.column_stack([get("x"), get("y"), get("z")]).astype(np.float64)}
    for trio in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")):
        if all(t in names for t in trio):
            out["colors"] = np.column_stack([_color_scale(get(t), dtypes[t]) for t in trio])
            break
    if all(n in names for n in ("nx", "ny", "nz")):
        out["normals"] = np.column_stack([get("nx"), get("ny"), get("nz")]).astype(np.float32)
    elif all(n in names for n in ("normal_x", "normal_y", "normal_z")):
        out["normals"] = np.column_stack([get("normal_x"), get("normal_y"), get("normal_z")]).astype(np.float32)
    lower = {n.lower(): n for n in names}
    for cand in _INTENSITY_NAMES:
        if cand in lower:
            out["intensity"] = get(lower[cand]).astype(np.float32)
            break
    return out


def _read_header(f, name: str, end_token: bytes, max_bytes: int = 65536) -> list[bytes]:
    """Read header lines up to and including the one starting with end_token."""
    lines = []
    read = 0
    while True:
        line = f.readline()
        if not line:
            raise ScanToCADError(f"'{name}' ends inside its header (no '{end_token.decode()}' line).")
        read += len(line)
        if read > max_bytes:
            raise ScanToCADError(f"'{name}' has no valid header (no '{end_token.decode()}' line).")
        stripped = line.strip()
        lines.append(stripped)
        if stripped.split(b" ")[0].lower() == end_token:
            return lines


# -------------------------------------------------------------------- PLY

_PLY_TYPES = {
    b"char": "i1", b"int8": "i1", b"uchar": "u1", b"uint8": "u1",
    b"short": "i2", b"int16": "i2", b"ushort": "u2", b"uint16": "u2",
    b"int": "i4", b"int32": "i4", b"uint": "u4", b"uint32": "u4",
    b"float": "f4", b"float32": "f4", b"double": "f8", b"float64": "f8",
}


def _read_ply(path: str) -> tuple[dict, str]:
    name = os.path.basename(path)
    with open(path, "rb") as f:
        magic = f.readline().strip()
        if magic != b"ply":
            raise ScanToCADError(f"'{name}' is not a PLY file (it does not start with 'ply').")
        header = _read_header(f, name, b"end_header")
        fmt = None
        elements: list[list] = []  # [name, count, [(prop, dtype)], has_list]
        for line in header:
            parts = line.split()
            if not parts or parts[0] in (b"comment", b"obj_info"):
                continue
            if parts[0] == b"format" and len(parts) >= 2:
                fmt = parts[1].decode("ascii", "replace")
            elif parts[0] == b"element" and len(parts) == 3:
                try:
                    count = int(parts[2])
                except ValueError:
                    raise ScanToCADError(f"'{name}': bad element count in the PLY header.") from None
                elements.append([parts[1].decode("ascii", "replace"), count, [], False])
            elif parts[0] == b"property" and elements:
                if len(parts) >= 2 and parts[1] == b"list":
                    elements[-1][3] = True
                    elements[-1][2].append((parts[-1].decode(), None))
                elif len(parts) == 3 and parts[1] in _PLY_TYPES:
                    elements[-1][2].append((parts[2].decode("ascii", "replace"), _PLY_TYPES[parts[1]]))
                else:
                    raise ScanToCADError(f"'{name}': unknown PLY property line '{line.decode(errors='replace')}'.")
        if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
            raise ScanToCADError(f"'{name}': unknown PLY format '{fmt}'.")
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
        if fmt == "ascii":
            body = f.read()
            lines = body.split(b"\n")
            skip = sum(e[1] for e in elements[:vi])
            rows = [ln for ln in lines[skip:skip + count]]
            if len(rows) < count or (rows and not rows[-1].strip()):
                n_have = sum(1 for r in rows if r.strip())
                raise ScanToCADError(
                    f"'{name}': the header promises {count} points but the file holds only {n_have}."
                )
            tokens = b" ".join(rows).split()
            if len(tokens) != count * len(props):
                raise ScanToCADError(
                    f"'{name}': rows have the wrong number of values (expected {len(props)} per point)."
                )
            table = _parse_numbers(tokens, name).reshape(count, len(props))
            dtypes = {p: np.dtype(t) for p, t in props}
            cols = {p: table[:, i] for i, (p, _) in enumerate(props)}
            return _fields_from_columns(cols.__getitem__, set(pnames), dtypes), "ply-ascii"
        order = "<" if fmt == "binary_little_endian" else ">"
        skip_bytes = sum(e[1] * np.dtype([(p, order + t) for p, t in e[2]]).itemsize for e in elements[:vi])
        dtype = np.dtype([(p, order + t) for p, t in props])
        if skip_bytes:
            f.seek(skip_bytes, os.SEEK_CUR)
        need = count * dtype.itemsize
        body = f.read(need)
    if len(body) < need:
        raise ScanToCADError(
            f"'{name}' is truncated: the header promises {count} points but the file holds only "
            f"{len(body) // dtype.itemsize}."
        )
    rec = np.frombuffer(body, dtype=dtype, count=count)
    dtypes = {p: np.dtype(t) for p, t in props}
    short = "ply-binary-le" if order == "<" else "ply-binary-be"
    return _fields_from_columns(lambda k: rec[k], set(pnames), dtypes), short


def check_output_path(path: str, ext: str, what: str) -> str:
    """Absolute path of an output file with extension `ext` whose folder exists (created)
    and is writable; ScanToCADError (naming `what`) otherwise."""
    if not path.lower().endswith(ext):
        raise ScanToCADError(f"The {what} must be a {ext} file, got '{path}'.")
    path = os.path.abspath(path)
    folder = os.path.dirname(path)
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as exc:
        raise ScanToCADError(f"Cannot create folder '{folder}': {exc.strerror or exc}.") from exc
    if not os.access(folder, os.W_OK):
        raise ScanToCADError(f"Cannot write to folder '{folder}'.")
    return path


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


# -------------------------------------------------------------------- PCD

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4",
              ("U", 8): "u8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8"}


def lzf_decompress(data: bytes, out_len: int) -> bytes:
    """Decompress an LZF block (the codec of PCD binary_compressed) of known output size."""
    out = bytearray(out_len)
    ip = op = 0
    n = len(data)
    while ip < n:
        ctrl = data[ip]
        ip += 1
        if ctrl < 32:
            length = ctrl + 1
            if ip + length > n or op + length > out_len:
                raise ValueError("LZF literal run past the end")
            out[op:op + length] = data[ip:ip + length]
            ip += length
            op += length
        else:
            length = ctrl >> 5
            if length == 7:
                if ip >= n:
                    raise ValueError("LZF stream truncated")
                length += data[ip]
                ip += 1
            if ip >= n:
                raise ValueError("LZF stream truncated")
            ref = op - ((ctrl & 0x1F) << 8) - data[ip] - 1
            ip += 1
            length += 2
            if ref < 0 or op + length > out_len:
                raise ValueError("LZF back-reference out of range")
            dist = op - ref
            if dist >= length:
                out[op:op + length] = out[ref:ref + length]
            else:  # overlapping copy repeats the last `dist` bytes
                pattern = bytes(out[ref:op])
                out[op:op + length] = (pattern * (length // dist + 1))[:length]
            op += length
    if op != out_len:
        raise ValueError(f"LZF output has {op} bytes, expected {out_len}")
    return bytes(out)


def _read_pcd(path: str) -> tuple[dict, str]:
    name = os.path.basename(path)
    with open(path, "rb") as f:
        header = _read_header(f, name, b"data")
        meta: dict[str, list[str]] = {}
        for line in header:
            if not line or line.startswith(b"#"):
                continue
            parts = line.decode("ascii", "replace").split()
            meta[parts[0].upper()] = parts[1:]
        fields_ = meta.get("FIELDS")
        if not fields_:
            raise ScanToCADError(f"'{name}' is not a PCD file (no FIELDS line).")
        try:
            sizes = [int(s) for s in meta.get("SIZE", [])]
            types = meta.get("TYPE", [])
            counts = [int(c) for c in meta.get("COUNT", ["1"] * len(fields_))]
            width = int(meta.get("WIDTH", ["0"])[0])
            height = int(meta.get("HEIGHT", ["1"])[0])
            n = int(meta.get("POINTS", [str(width * height)])[0])
        except ValueError:
            raise ScanToCADError(f"'{name}': the PCD header has a value that is not a number.") from None
        if not (len(sizes) == len(types) == len(counts) == len(fields_)):
            raise ScanToCADError(f"'{name}': FIELDS, SIZE, TYPE and COUNT in the PCD header disagree.")
        if not all(k in fields_ for k in ("x", "y", "z")):
            raise ScanToCADError(f"'{name}': the PCD file has no x, y, z fields.")
        try:
            tcodes = [_PCD_TYPES[(t.upper(), s)] for t, s in zip(types, sizes)]
        except KeyError:
            raise ScanToCADError(f"'{name}': unknown PCD field type in the header.") from None
        data_kind = meta["DATA"][0].lower() if meta.get("DATA") else ""
        if n == 0:
            raise ScanToCADError(f"'{name}' holds 0 points.")
        # '_' fields are padding; give them unique names.
        names = [fn if fn != "_" else f"_pad{i}" for i, fn in enumerate(fields_)]
        dtype = np.dtype([(fn, "<" + t, (c,)) if c > 1 else (fn, "<" + t)
                          for fn, t, c in zip(names, tcodes, counts)])
        body = f.read()
    if data_kind == "ascii":
        lines = [ln for ln in body.split(b"\n") if ln.strip()]
        if len(lines) < n:
            raise ScanToCADError(f"'{name}': the header promises {n} points but the file holds only {len(lines)}.")
        ncols = sum(counts)
        tokens = b" ".join(lines[:n]).split()
        if len(tokens) != n * ncols:
            raise ScanToCADError(f"'{name}': rows have the wrong number of values (expected {ncols} per point).")
        table = _parse_numbers(tokens, name).reshape(n, ncols)
        rec = np.empty(n, dtype=dtype)
        col = 0
        for fn, c in zip(names, counts):
            vals = table[:, col:col + c]
            if fn in ("rgb", "rgba"):  # ascii rgb is the float/uint whose bits hold the colour
                packed = vals[:, 0].astype(rec.dtype[fn])
                rec[fn] = packed
            else:
                rec[fn] = vals[:, 0] if c == 1 else vals
            col += c
        short = "pcd-ascii"
    elif data_kind == "binary":
        need = n * dtype.itemsize
        if len(body) < need:
            raise ScanToCADError(
                f"'{name}' is truncated: the header promises {n} points but the file holds only "
                f"{len(body) // dtype.itemsize}."
            )
        rec = np.frombuffer(body, dtype=dtype, count=n)
        short = "pcd-binary"
    elif data_kind == "binary_compressed":
        if len(body) < 8:
            raise ScanToCADError(f"'{name}' is truncated: the compressed body is missing.")
        csize, usize = np.frombuffer(body[:8], dtype="<u4")
        if usize != n * dtype.itemsize:
            raise ScanToCADError(
                f"'{name}': the compressed body holds {int(usize)} bytes but {n} points need {n * dtype.itemsize}."
            )
        if len(body) - 8 < csize:
            raise ScanToCADError(f"'{name}' is truncated: the compressed body is shorter than its header says.")
        try:
            raw = lzf_decompress(body[8:8 + int(csize)], int(usize))
        except ValueError as exc:
            raise ScanToCADError(f"'{name}': the compressed body is damaged ({exc}).") from None
        # binary_compressed stores each field's values contiguously (structure of arrays)
        rec = np.empty(n, dtype=dtype)
        pos = 0
        for fn, t, c in zip(names, tcodes, counts):
            nbytes = n * np.dtype(t).itemsize * c
            vals = np.frombuffer(raw, dtype="<" + t, count=n * c, offset=pos)
            rec[fn] = vals.reshape(n, c) if c > 1 else vals
            pos += nbytes
        short = "pcd-binary-compressed"
    else:
        raise ScanToCADError(f"'{name}': unknown PCD DATA kind '{data_kind}'.")

    present = set(names)
    dtypes = {fn: np.dtype(t) for fn, t in zip(names, tcodes)}
    out = _fields_from_columns(lambda k: rec[k], present, dtypes)
    for packed in ("rgb", "rgba"):
        if packed in present and "colors" not in out:
            out["colors"] = _unpack_rgb(np.ascontiguousarray(rec[packed]).astype(rec.dtype[packed]))
    return out, short


# ---------------------------------------------------------- XYZ/PTS/TXT

def _read_text(path: str, ext: str) -> tuple[dict, str]:
    """Whitespace- or comma-separated columns: x y z [r g b] [intensity].

    PTS (Leica) uses x y z intensity [r g b] and may start with a point count.
    """
    name = os.path.basename(path)
    with open(path, "rb") as f:
        body = f.read()
    body = body.replace(b",", b" ").replace(b";", b" ")
    lines = [ln for ln in (l.strip() for l in body.split(b"\n"))
             if ln and not ln.startswith(b"#") and not ln.startswith(b"//")]
    if not lines:
        raise ScanToCADError(f"'{name}' holds no points.")
    promised = None
    first = lines[0].split()
    if len(first) == 1:
        try:
            promised = int(first[0])
        except ValueError:
            raise ScanToCADError(f"'{name}' has text where numbers belong: '{first[0][:20].decode('latin-1')}'.") from None
        lines = lines[1:]
        if promised == 0 or not lines:
            raise ScanToCADError(f"'{name}' holds 0 points.")
        if len(lines) < promised:
            raise ScanToCADError(f"'{name}': the header promises {promised} points but the file holds only {len(lines)}.")
        lines = lines[:promised]
    ncols = len(lines[0].split())
    if ncols < 3:
        raise ScanToCADError(f"'{name}': each line needs at least x y z (found {ncols} values).")
    tokens = b" ".join(lines).split()
    if len(tokens) != len(lines) * ncols:
        bad = next(i for i, ln in enumerate(lines) if len(ln.split()) != ncols)
        raise ScanToCADError(
            f"'{name}': data line {bad + 1} has {len(lines[bad].split())} values; the first has {ncols}."
        )
    table = _parse_numbers(tokens, name).reshape(len(lines), ncols)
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
        out["colors"] = (rgb / 255.0 if np.nanmax(rgb) > 1.0 else rgb).astype(np.float32)
    return out, ext.lstrip(".")


# --------------------------------------------------------------- LAS/LAZ

def _read_las(path: str) -> tuple[dict, str]:
    name = os.path.basename(path)
    import laspy  # heavy; only when a LAS file is read
    from laspy.errors import LaspyException

    try:
        las = laspy.read(path)
    except LaspyException as exc:
        msg = str(exc)
        if "backend" in msg.lower() or "laz" in msg.lower():
            raise ScanToCADError(
                f"'{name}' is LAZ-compressed and no LAZ decoder is installed "
                "(install the 'lazrs' or 'laszip' Python package)."
            ) from None
        raise ScanToCADError(f"'{name}' is not a valid LAS file: {msg}") from None
    except (ValueError, EOFError) as exc:
        raise ScanToCADError(f"'{name}' is not a valid or complete LAS file: {exc}") from None
    if len(las.points) == 0:
        raise ScanToCADError(f"'{name}' holds 0 points.")
    out: dict = {"xyz": np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)])}
    dims = set(las.point_format.dimension_names)
    if {"red", "green", "blue"} <= dims:
        rgb = np.column_stack([np.asarray(las.red), np.asarray(las.green), np.asarray(las.blue)]).astype(np.float32)
        scale = 255.0 if rgb.size and rgb.max() <= 255 else 65535.0
        out["colors"] = rgb / scale
    if "intensity" in dims:
        out["intensity"] = np.asarray(las.intensity).astype(np.float32)
    return out, "laz" if path.lower().endswith(".laz") else "las"
