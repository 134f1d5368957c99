"""Scan readers: PLY, PCD, XYZ/PTS/TXT and LAS/LAZ files -> ScanData.

Why own readers for PLY and PCD: open3d's reader returns an empty cloud instead
of an error on a damaged file, drops intensity and other scalar fields, and
cannot say how many points were invalid. The binary bodies are read with
``numpy.frombuffer`` so a million points take milliseconds. LAS/LAZ go through
laspy, which does that format well, after its header has been checked here.

The promise to the caller (issue 32): a reader raises nothing but ScanToCADError,
with one message naming the file and the field at fault; it never hangs; it never
allocates more than the file can hold (every count in a header is checked against
the file's length before a buffer is made; text is parsed in blocks of
``TEXT_BLOCK_BYTES``, so it takes a small multiple of the points' own size, not of
the file's); and a scan it returns holds (N, 3) finite float64 points, N >= 2,
within ``MAX_COORDINATE`` metres before the offset and float32's range after it,
with attributes of length N (finite; colours in [0, 1]).

Nothing here imports bpy.
"""
from __future__ import annotations

import os
import struct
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
#: The largest coordinate (metres, after the unit) a scan may hold: float64 still keeps
#: 0.1 mm there, and no survey frame on Earth comes near it (ECEF is 6.4e6 m).
MAX_COORDINATE = 1e12
_F32_MAX = float(np.finfo(np.float32).max)
#: Text formats are parsed this many bytes at a time (bounded memory).
TEXT_BLOCK_BYTES = 2 << 20
#: No text line (one point) may be longer than this.
MAX_LINE_BYTES = 1 << 20
#: No header (PLY, PCD) may be longer than this.
MAX_HEADER_BYTES = 65536
#: One PCD point may take at most this many bytes (PCL's largest descriptor, SHOT1344,
#: takes 5.4 KB), and one field at most MAX_FIELD_COUNT values.
MAX_POINT_BYTES = 1 << 20
MAX_FIELD_COUNT = 1 << 18
#: LZF turns one input byte into at most 88 output bytes (a 3-byte back-reference of 264).
LZF_MAX_RATIO = 88
#: A LAZ file's points may take at most this many times the file's compressed bytes.
LAZ_MAX_RATIO = 200
#: At most this many (extended) variable-length records in a LAS header.
MAX_LAS_VLRS = 10000


class UnexpectedReaderError(ScanToCADError):
    """An error a reader did not foresee (a bug), still given as one clear line."""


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
        with np.errstate(all="ignore"):
            if ext == ".ply":
                fields, fmt = _read_ply(path)
            elif ext == ".pcd":
                fields, fmt = _read_pcd(path)
            elif ext in (".las", ".laz"):
                fields, fmt = _read_las(path)
            else:
                fields, fmt = _read_text(path, ext)
            _report(progress, 0.8, "Checking points")
            scan = _finish(fields, fmt, path, UNITS[unit])
    except ScanToCADError:
        raise
    except PermissionError as exc:
        raise ScanToCADError(f"Cannot read '{name}': permission denied.") from exc
    except OSError as exc:
        raise ScanToCADError(f"Cannot read '{name}': {exc.strerror or exc}.") from exc
    except MemoryError as exc:
        raise ScanToCADError(f"'{name}' is too large for the available memory.") from exc
    except Exception as exc:  # a case no check above foresaw: still one clear line
        raise UnexpectedReaderError(
            f"'{name}' could not be read ({type(exc).__name__}: {str(exc)[:200]})."
        ) from exc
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
    """Drop non-finite points, scale to metres, compute the offset, package as ScanData.

    Enforces the invariants every reader promises (see the module's docstring)."""
    name = os.path.basename(path)
    xyz = np.asarray(fields["xyz"], dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise UnexpectedReaderError(f"'{name}': the reader produced points of shape {xyz.shape}, not (N, 3).")
    n_total = xyz.shape[0]
    for key, width in (("colors", 3), ("normals", 3), ("intensity", None)):
        a = fields.get(key)
        if a is not None:
            want = (n_total,) if width is None else (n_total, width)
            if np.shape(a) != want:
                raise UnexpectedReaderError(
                    f"'{name}': the reader produced {key} of shape {np.shape(a)} for {n_total} points."
                )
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

    def take(a, dtype, lo=None, hi=None):
        """An attribute of the kept points as `dtype`, finite (NaN -> 0, beyond float32 -> its
        limit) and, where lo/hi are given, clipped to them."""
        if a is None:
            return None
        a = np.asarray(a)
        a = a if keep is None else a[keep]
        a = np.ascontiguousarray(a, dtype=dtype)  # float64 beyond float32's range becomes inf here
        if not a.flags.writeable:
            a = a.copy()
        if not np.isfinite(a.sum()):  # one pass, no temporary; a sum that overflows only costs the fix-up
            np.nan_to_num(a, copy=False, nan=0.0, posinf=_F32_MAX if hi is None else hi,
                          neginf=-_F32_MAX if lo is None else lo)
        if lo is not None:
            np.clip(a, lo, hi, out=a)
        return a

    xyz = xyz if keep is None else xyz[keep]
    if scale != 1.0:
        xyz = xyz * scale
    lo, hi = bounds(xyz)
    reach = float(np.maximum(np.abs(lo), np.abs(hi)).max())
    if reach > MAX_COORDINATE:
        raise ScanToCADError(
            f"'{name}' has coordinates up to {reach:.3g} m, beyond the {MAX_COORDINATE:.0e} m a scan may "
            "reach (a damaged file, or the wrong unit)."
        )
    far = np.maximum(np.abs(lo), np.abs(hi)) > OFFSET_THRESHOLD
    offset = np.where(far, np.round(lo / 2.0 + hi / 2.0), 0.0)
    if far.any():
        xyz = xyz - offset
    if max(np.abs(lo - offset).max(), np.abs(hi - offset).max()) > _F32_MAX:  # never within MAX_COORDINATE
        raise ScanToCADError(f"'{name}': the points span more than float32 can hold.")
    colors = take(fields.get("colors"), np.float32, 0.0, 1.0)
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
        return np.fromiter(map(float, tokens), dtype=np.float64, count=len(tokens))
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


def _text_blocks(f, name: str):
    """Yield a text body about TEXT_BLOCK_BYTES at a time, each block cut at a line break
    (the break itself dropped); the last block is what follows the last break."""
    rest = b""
    while True:
        block = f.read(TEXT_BLOCK_BYTES)
        if not block:
            if rest:
                yield rest
            return
        block = rest + block if rest else block
        cut = block.rfind(b"\n")
        rest = block if cut < 0 else block[cut + 1:]
        if len(rest) > MAX_LINE_BYTES:
            raise ScanToCADError(
                f"'{name}' has a line longer than {MAX_LINE_BYTES // 1024} KB; "
                "it is not a point-cloud text file."
            )
        if cut >= 0:
            yield block[:cut]


class _Rows:
    """Text rows parsed into float64 blocks as they come, up to `limit` rows."""

    def __init__(self, name: str, ncols: int, limit: int | None, what: str = "data line"):
        self.name, self.ncols, self.limit, self.what = name, ncols, limit, what
        self.blocks: list[np.ndarray] = []
        self.n = 0

    @property
    def full(self) -> bool:
        return self.limit is not None and self.n >= self.limit

    def add(self, rows: list) -> None:
        if self.limit is not None:
            rows = rows[: self.limit - self.n]
        if not rows:
            return
        tokens = b" ".join(rows).split()
        if len(tokens) != len(rows) * self.ncols:
            for i, row in enumerate(rows):
                k = len(row.split())
                if k != self.ncols:
                    raise ScanToCADError(
                        f"'{self.name}': {self.what} {self.n + i + 1} has {k} values; "
                        f"expected {self.ncols} per point."
                    )
        self.blocks.append(_parse_numbers(tokens, self.name).reshape(len(rows), self.ncols))
        self.n += len(rows)

    def table(self) -> np.ndarray:
        if not self.blocks:
            return np.empty((0, self.ncols))
        return self.blocks[0] if len(self.blocks) == 1 else np.concatenate(self.blocks)


def _color_scale(values: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """Colour channel(s) -> float32 in [0, 1] from their storage type."""
    dtype = np.dtype(dtype)
    if dtype.kind in "ui":
        return values.astype(np.float32) / np.float32(np.iinfo(dtype).max)
    values = values.astype(np.float32)
    if _finite_max(values) > 1.0:  # float channels written as 0..255
        values /= 255.0
    return values


def _finite_max(values: np.ndarray) -> float:
    """The largest finite value, or 0 when there is none."""
    m = np.max(values) if values.size else 0.0
    if np.isfinite(m):
        return float(m)
    finite = values[np.isfinite(values)]
    return float(finite.max()) if finite.size else 0.0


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
    """Pick xyz / colours / normals / intensity from named columns (each (N,))."""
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


def _read_header(f, name: str, end_token: bytes, max_bytes: int = MAX_HEADER_BYTES) -> list[bytes]:
    """Read header lines up to and including the one starting with end_token."""
    lines = []
    read = 0
    while True:
        line = f.readline(max_bytes - read + 1)
        if not line:
            raise ScanToCADError(f"'{name}' ends inside its header (no '{end_token.decode()}' line).")
        read += len(line)
        if read > max_bytes:
            raise ScanToCADError(
                f"'{name}' has no valid header (no '{end_token.decode()}' line in its first "
                f"{max_bytes // 1024} KB)."
            )
        stripped = line.strip()
        lines.append(stripped)
        if stripped.split(b" ")[0].lower() == end_token:
            return lines


def _header_text(line: bytes, name: str, what: str) -> str:
    """A header line as text; a byte that is not UTF-8 is one clear error."""
    try:
        return line.decode("utf-8")
    except UnicodeDecodeError as exc:
        shown = line[:60].decode("latin-1")
        raise ScanToCADError(
            f"'{name}': the {what} header line '{shown}' holds a byte (0x{line[exc.start]:02x}) "
            "that is not text (UTF-8)."
        ) from None


def _header_int(text: str, name: str, what: str, lo: int = 0, hi: int | None = None) -> int:
    """An integer header value within [lo, hi], or one clear error naming `what`."""
    try:
        value = int(text)
    except ValueError:
        raise ScanToCADError(f"'{name}': {what} is '{text[:20]}', not a whole number.") from None
    if value < lo:
        raise ScanToCADError(f"'{name}': {what} is {value}; it must be at least {lo}.")
    if hi is not None and value > hi:
        raise ScanToCADError(f"'{name}': {what} is {value}, more than the {hi} it may be.")
    return value


def _remaining(f) -> int:
    """Bytes from the current position to the end of the file."""
    here = f.tell()
    return max(0, os.fstat(f.fileno()).st_size - here)


# -------------------------------------------------------------------- PLY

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


def _load_lzf_c():
    """The C decoder of the optional package python-neo-lzf (module `lzf`; wheels on PyPI for
    Linux x86_64, Windows amd64 and macOS universal2, cp311 and cp313), or None. A module of
    that name that does not decode a known stream is not used."""
    try:
        import lzf
    except Exception:  # noqa: BLE001 - absent, or a broken install: the loop does the work
        return None
    try:
        ok = lzf.decompress(bytes([0x02]) + b"abc" + bytes([0x20, 0x02]), 6) == b"abcabc"
    except Exception:  # noqa: BLE001 - another package named lzf
        ok = False
    return lzf if ok else None


_LZF_C = _load_lzf_c()


def lzf_decompress(data: bytes, out_len: int) -> bytes:
    """Decompress an LZF block (the codec of PCD binary_compressed) of known output size;
    ValueError on a damaged stream. With python-neo-lzf installed (optional) its C decoder
    does the work (1.1M points in milliseconds), else the loop below (seconds)."""
    if _LZF_C is not None and out_len > 0:
        try:
            out = _LZF_C.decompress(data, out_len)
        except ValueError:
            raise ValueError("LZF stream damaged") from None
        except Exception:  # noqa: BLE001 - anything else: the loop's answer is the reference
            return _lzf_decompress_loop(data, out_len)
        if out is None:
            raise ValueError(f"LZF output longer than {out_len} bytes")
        if len(out) != out_len:
            raise ValueError(f"LZF output has {len(out)} bytes, expected {out_len}")
        return bytes(out)
    return _lzf_decompress_loop(data, out_len)


def _lzf_decompress_loop(data: bytes, out_len: int) -> bytes:
    """LZF decoding in pure Python, one token at a time (the reference)."""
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


def _pcd_header(header: list[bytes], name: str) -> dict:
    """PCD header lines -> {KEY: [values]}; each known key at most once, as text."""
    meta: dict[str, list[str]] = {}
    for raw in header:
        if not raw or raw.startswith(b"#"):
            continue
        parts = _header_text(raw, name, "PCD").split()
        key = parts[0].upper()
        if key in _PCD_KEYS and key in meta:
            raise ScanToCADError(f"'{name}': the PCD header has two {key} lines.")
        meta[key] = parts[1:]
    return meta


_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_PCD_DATA = ("ascii", "binary", "binary_compressed")


def _read_pcd(path: str) -> tuple[dict, str]:
    name = os.path.basename(path)
    with open(path, "rb") as f:
        meta = _pcd_header(_read_header(f, name, b"data"), name)
        fields_ = meta.get("FIELDS")
        if not fields_:
            raise ScanToCADError(f"'{name}' is not a PCD file (no FIELDS line).")
        nf = len(fields_)
        for key in ("SIZE", "TYPE", "COUNT"):
            got = len(meta.get(key, ["1"] * nf if key == "COUNT" else []))
            if got != nf:
                raise ScanToCADError(
                    f"'{name}': FIELDS, SIZE, TYPE and COUNT in the PCD header disagree "
                    f"(FIELDS names {nf} fields, {key} has {got} values)."
                )
        for key in ("WIDTH", "HEIGHT", "POINTS", "DATA"):
            if key in meta and len(meta[key]) != 1:
                raise ScanToCADError(
                    f"'{name}': the PCD header's {key} line has {len(meta[key])} values; it needs one."
                )
        seen: set = set()
        for fn in fields_:
            if fn != "_" and fn in seen:
                raise ScanToCADError(f"'{name}': field '{fn}' is named twice in the PCD header's FIELDS.")
            seen.add(fn)
        if not all(k in seen for k in ("x", "y", "z")):
            raise ScanToCADError(f"'{name}': the PCD file has no x, y, z fields.")
        sizes = [_header_int(s, name, f"the SIZE of field '{fn}'", 1, 8) for s, fn in zip(meta["SIZE"], fields_)]
        counts = [_header_int(c, name, f"the COUNT of field '{fn}'", 1, MAX_FIELD_COUNT)
                  for c, fn in zip(meta.get("COUNT", ["1"] * nf), fields_)]
        tcodes = []
        for fn, t, s in zip(fields_, meta["TYPE"], sizes):
            code = _PCD_TYPES.get((t.upper(), s))
            if code is None:
                raise ScanToCADError(f"'{name}': unknown PCD field type '{t[:8]}' of size {s} for field '{fn}'.")
            tcodes.append(code)
        for fn, s, c in zip(fields_, sizes, counts):
            if fn in ("x", "y", "z") and c != 1:
                raise ScanToCADError(f"'{name}': field '{fn}' has COUNT {c}; x, y and z must have COUNT 1.")
            if fn in ("rgb", "rgba") and (c != 1 or s != 4):
                raise ScanToCADError(
                    f"'{name}': field '{fn}' has COUNT {c} and SIZE {s}; a packed colour needs COUNT 1 and SIZE 4."
                )
        point_bytes = sum(s * c for s, c in zip(sizes, counts))
        if point_bytes > MAX_POINT_BYTES:
            raise ScanToCADError(
                f"'{name}': the PCD header makes each point {point_bytes} bytes, more than the "
                f"{MAX_POINT_BYTES} a point may take."
            )
        width = _header_int(meta.get("WIDTH", ["0"])[0], name, "WIDTH")
        height = _header_int(meta.get("HEIGHT", ["1"])[0], name, "HEIGHT")
        n = _header_int(meta.get("POINTS", [str(width * height)])[0], name, "POINTS")
        data_kind = meta["DATA"][0].lower() if meta.get("DATA") else ""
        if data_kind not in _PCD_DATA:
            raise ScanToCADError(f"'{name}': unknown PCD DATA kind '{data_kind[:30]}'.")
        if n == 0:
            raise ScanToCADError(f"'{name}' holds 0 points.")
        # '_' fields are padding; give them unique names no real field can have (a space).
        names = [fn if fn != "_" else f"_ {i}" for i, fn in enumerate(fields_)]
        dtype = np.dtype([(fn, "<" + t, (c,)) if c > 1 else (fn, "<" + t)
                          for fn, t, c in zip(names, tcodes, counts)])
        left = _remaining(f)
        if data_kind == "ascii":
            if n > left:  # a row takes at least 2 bytes
                raise ScanToCADError(
                    f"'{name}': the header promises {n} points but the file holds only {left} bytes "
                    "after its header."
                )
            ncols = sum(counts)
            rows = _Rows(name, ncols, n, what="point line")
            for block in _text_blocks(f, name):
                rows.add([ln for ln in block.split(b"\n") if ln.strip()])
                if rows.full:
                    break
            if rows.n < n:
                raise ScanToCADError(f"'{name}': the header promises {n} points but the file holds only {rows.n}.")
            table = rows.table()
            rec = np.empty(n, dtype=dtype)
            col = 0
            for fn, c in zip(names, counts):
                vals = table[:, col:col + c]
                if fn in ("rgb", "rgba"):  # ascii rgb is the float/uint whose bits hold the colour
                    rec[fn] = vals[:, 0].astype(rec.dtype[fn])
                else:
                    rec[fn] = vals[:, 0] if c == 1 else vals
                col += c
            short = "pcd-ascii"
        elif data_kind == "binary":
            need = n * dtype.itemsize
            if need > left:
                raise ScanToCADError(
                    f"'{name}' is truncated: the header promises {n} points but the file holds only "
                    f"{left // dtype.itemsize}."
                )
            body = f.read(need)
            if len(body) < need:
                raise ScanToCADError(f"'{name}' is truncated: it ended while its points were read.")
            rec = np.frombuffer(body, dtype=dtype, count=n)
            short = "pcd-binary"
        else:
            sizes_ = f.read(8)
            if len(sizes_) < 8:
                raise ScanToCADError(f"'{name}' is truncated: the compressed body is missing.")
            csize, usize = struct.unpack("<II", sizes_)
            if usize != n * dtype.itemsize:
                raise ScanToCADError(
                    f"'{name}': the compressed body holds {usize} bytes but {n} points need {n * dtype.itemsize}."
                )
            if csize > left - 8:
                raise ScanToCADError(
                    f"'{name}' is truncated: the compressed body is shorter than its header says "
                    f"({left - 8} of {csize} bytes)."
                )
            if usize > LZF_MAX_RATIO * csize:
                raise ScanToCADError(
                    f"'{name}': the compressed body claims {usize} bytes uncompressed, more than its "
                    f"{csize} compressed bytes can hold."
                )
            packed = f.read(csize)
            try:
                raw = lzf_decompress(packed, usize)
            except ValueError as exc:
                raise ScanToCADError(f"'{name}': the compressed body is damaged ({exc}).") from None
            # binary_compressed stores each field's values contiguously (structure of arrays)
            rec = np.empty(n, dtype=dtype)
            pos = 0
            for fn, t, c in zip(names, tcodes, counts):
                vals = np.frombuffer(raw, dtype="<" + t, count=n * c, offset=pos)
                rec[fn] = vals.reshape(n, c) if c > 1 else vals
                pos += n * np.dtype(t).itemsize * c
            short = "pcd-binary-compressed"

    single = {fn for fn, c in zip(names, counts) if c == 1}  # only these can be a point's attribute
    dtypes = {fn: np.dtype(t) for fn, t in zip(names, tcodes)}
    out = _fields_from_columns(lambda k: rec[k], single, dtypes)
    for packed_name in ("rgb", "rgba"):
        if packed_name in single and "colors" not in out:
            out["colors"] = _unpack_rgb(np.ascontiguousarray(rec[packed_name]).astype(rec.dtype[packed_name]))
    return out, short


# ---------------------------------------------------------- XYZ/PTS/TXT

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


# --------------------------------------------------------------- LAS/LAZ

#: The least header size of LAS 1.<minor>, and the size of each point format's record.
_LAS_HEADER_SIZES = {0: 227, 1: 227, 2: 227, 3: 235, 4: 375}
_LAS_POINT_SIZES = {0: 20, 1: 28, 2: 26, 3: 34, 4: 57, 5: 63, 6: 30, 7: 36, 8: 38, 9: 59, 10: 67}


def _check_las_header(path: str, name: str) -> None:
    """Every count and offset of a LAS/LAZ header against the file's size, before laspy
    reads anything (laspy trusts them: a VLR count of 2^31 reads past the end forever)."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        head = f.read(375)
    if head[:4] != b"LASF":
        raise ScanToCADError(f"'{name}' is not a LAS file (it does not start with 'LASF').")
    if len(head) < 227:
        raise ScanToCADError(f"'{name}' is truncated: {len(head)} bytes, less than a LAS header (227).")
    major, minor = head[24], head[25]
    if major != 1 or minor not in _LAS_HEADER_SIZES:
        raise ScanToCADError(f"'{name}': LAS version {major}.{minor} is not one of 1.0 to 1.4.")
    header_size, point_offset, n_vlrs = struct.unpack_from("<HII", head, 94)
    fmt_id, rec_len, count = struct.unpack_from("<BHI", head, 104)
    least = _LAS_HEADER_SIZES[minor]
    if header_size < least:
        raise ScanToCADError(
            f"'{name}': the LAS header size is {header_size} bytes; LAS 1.{minor} needs at least {least}."
        )
    if len(head) < least or header_size > size:
        raise ScanToCADError(f"'{name}' is truncated: the file ends inside its LAS header.")
    if not header_size <= point_offset <= size:
        raise ScanToCADError(
            f"'{name}': the LAS header puts the points at byte {point_offset}, outside the file's "
            f"{header_size} to {size}."
        )
    room = point_offset - header_size
    if n_vlrs > MAX_LAS_VLRS or n_vlrs * 54 > room:
        raise ScanToCADError(
            f"'{name}': the LAS header lists {n_vlrs} variable-length records, but only {room} bytes "
            "lie between the header and the points (each record takes at least 54)."
        )
    base = fmt_id & 0x3F
    compressed = bool(fmt_id & 0xC0) or name.lower().endswith(".laz")
    if base not in _LAS_POINT_SIZES:
        raise ScanToCADError(f"'{name}': LAS point format {base} is not one of 0 to 10.")
    if rec_len < _LAS_POINT_SIZES[base]:
        raise ScanToCADError(
            f"'{name}': the LAS point record length is {rec_len} bytes; point format {base} needs "
            f"{_LAS_POINT_SIZES[base]}."
        )
    if minor >= 4:
        start_evlr, n_evlrs, count = struct.unpack_from("<QIQ", head, 235)
        if n_evlrs and (n_evlrs > MAX_LAS_VLRS or start_evlr < point_offset
                        or start_evlr + 60 * n_evlrs > size):
            raise ScanToCADError(
                f"'{name}': the LAS header lists {n_evlrs} extended records at byte {start_evlr}, "
                f"which the file's {size} bytes cannot hold."
            )
        # laspy reads each extended record's payload with one read() of its stated length
        pos = start_evlr
        with open(path, "rb") as f:
            for k in range(n_evlrs):
                f.seek(pos)
                rec = f.read(60)
                length = struct.unpack_from("<Q", rec, 20)[0] if len(rec) == 60 else size
                if pos + 60 + length > size:
                    raise ScanToCADError(
                        f"'{name}': extended record {k + 1} of the LAS file claims {length} bytes, "
                        "past the end of the file."
                    )
                pos += 60 + length
    body = size - point_offset
    if compressed:
        if count * rec_len > LAZ_MAX_RATIO * body:
            raise ScanToCADError(
                f"'{name}': the LAS header promises {count} points, more than {body} compressed bytes can hold."
            )
    elif count * rec_len > body:
        raise ScanToCADError(
            f"'{name}' is truncated: the LAS header promises {count} points but the file holds only "
            f"{body // rec_len}."
        )


def _read_las(path: str) -> tuple[dict, str]:
    name = os.path.basename(path)
    _check_las_header(path, name)
    import laspy  # heavy; only when a LAS file is read
    from laspy.errors import LaspyException

    try:
        las = laspy.read(path)
        n = len(las.points)
        if n == 0:
            raise ScanToCADError(f"'{name}' holds 0 points.")
        out: dict = {"xyz": np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)])}
        dims = set(las.point_format.dimension_names)
        if {"red", "green", "blue"} <= dims:
            rgb = np.column_stack([np.asarray(las.red), np.asarray(las.green),
                                   np.asarray(las.blue)]).astype(np.float32)
            scale = 255.0 if rgb.size and rgb.max() <= 255 else 65535.0
            out["colors"] = rgb / scale
        if "intensity" in dims:
            out["intensity"] = np.asarray(las.intensity).astype(np.float32)
    except (ScanToCADError, MemoryError, PermissionError):
        raise
    except LaspyException as exc:
        msg = str(exc)
        if "backend" in msg.lower() or "laz" in msg.lower():
            raise ScanToCADError(
                f"'{name}' is LAZ-compressed and no LAZ decoder is installed "
                "(install the 'lazrs' or 'laszip' Python package)."
            ) from None
        raise ScanToCADError(f"'{name}' is not a valid LAS file: {msg[:200]}") from None
    except Exception as exc:  # struct.error, OverflowError, ValueError, EOFError, ... from laspy
        raise ScanToCADError(
            f"'{name}' is not a valid or complete LAS file ({type(exc).__name__}: {str(exc)[:200]})."
        ) from None
    return out, "laz" if path.lower().endswith(".laz") else "las"
