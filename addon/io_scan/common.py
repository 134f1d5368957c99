"""Helpers the scan readers share: header lines and values, text bodies parsed in blocks,
and named columns -> xyz / colours / normals / intensity.

Nothing here imports bpy.
"""
from __future__ import annotations

import contextvars
import os

import numpy as np

from ..errors import ScanToCADError

#: Text formats are parsed this many bytes at a time (bounded memory).
TEXT_BLOCK_BYTES = 2 << 20
#: No text line (one point) may be longer than this.
MAX_LINE_BYTES = 1 << 20
#: No header (PLY, PCD) may be longer than this.
MAX_HEADER_BYTES = 65536


#: read_scan's hook for the text bodies: called with the share of the file read after each block
#: (a progress bar; it may raise Cancelled). Per thread: a worker's import sets its own.
BLOCK_PROGRESS: contextvars.ContextVar = contextvars.ContextVar("BLOCK_PROGRESS", default=None)


class UnexpectedReaderError(ScanToCADError):
    """An error a reader did not foresee (a bug), still given as one clear line."""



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
            hook = BLOCK_PROGRESS.get()
            if hook is not None:
                hook(f.tell() / max(_size(f), 1))


def _size(f) -> int:
    return os.fstat(f.fileno()).st_size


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


_INTENSITY_NAMES = ("intensity", "scalar_intensity", "i", "reflectance")


def _fields_from_columns(get, names: set, dtypes: dict) -> dict:
    """Pick xyz / colours / normals / intensity from named columns (each (N,))."""
    xyz = np.empty((len(get("x")), 3), dtype=np.float64)  # filled column by column: one copy, not two
    for j, k in enumerate("xyz"):
        xyz[:, j] = get(k)
    out: dict = {"xyz": xyz}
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
