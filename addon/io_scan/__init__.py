"""Scan readers: PLY, PCD, XYZ/PTS/TXT, LAS/LAZ and E57 files -> ScanData.

Why own readers for PLY and PCD: open3d's reader returns an empty cloud instead
of an error on a damaged file, drops intensity and other scalar fields, and
cannot say how many points were invalid. The binary bodies are read with
``numpy.frombuffer`` so a million points take milliseconds. LAS/LAZ go through
laspy, which does that format well, after its header has been checked here; E57
through pye57's libE57 (e57.py), after its physical header has been.

The promise to the caller (issue 32): a reader raises nothing but ScanToCADError,
with one message naming the file and the field at fault; it never hangs; it never
allocates more than the file can hold (every count in a header is checked against
the file's length before a buffer is made; text is parsed in blocks of
``TEXT_BLOCK_BYTES``, so it takes a small multiple of the points' own size, not of
the file's); and a scan it returns holds (N, 3) finite float64 points, N >= 2,
within ``MAX_COORDINATE`` metres before the offset and float32's range after it,
with attributes of length N (finite; colours in [0, 1]).

The package: this module (ScanData, read_scan, display_colors, the checks every scan
passes in _finish, check_output_path), one module per format (ply.py with write_ply,
pcd.py with the LZF decoder, text.py for XYZ/PTS/TXT, las.py) and common.py (header
and text-body helpers). Every name of the former single module io_scan.py is still
importable from here, and setting one here (as tests do with ``monkeypatch.setattr(
io_scan, "TEXT_BLOCK_BYTES", 7)`` or ``"open"``) sets it in the submodules that use it.

Nothing here imports bpy.
"""
from __future__ import annotations

import builtins
import os
import struct  # noqa: F401  (importable from here before the split)
import sys
import types
from dataclasses import dataclass, field
from typing import Callable  # noqa: F401  (importable from here before the split)

import numpy as np

from ..errors import Progress, ScanToCADError
from ..preprocess import bounds
from . import common, e57, las, pcd, ply, text
from .common import (  # noqa: F401  (re-exported: callers, tests and tools use them from here)
    MAX_HEADER_BYTES, MAX_LINE_BYTES, TEXT_BLOCK_BYTES, UnexpectedReaderError, _color_scale,
    _fields_from_columns, _finite_max, _header_int, _header_text, _INTENSITY_NAMES, _parse_numbers,
    _read_header, _remaining, _Rows, _text_blocks,
)
from .las import (  # noqa: F401
    LAZ_MAX_RATIO, MAX_LAS_VLRS, _check_las_header, _LAS_HEADER_SIZES, _LAS_POINT_SIZES, _read_las,
)
from .pcd import (  # noqa: F401
    LZF_MAX_RATIO, MAX_FIELD_COUNT, MAX_POINT_BYTES, _load_lzf_c, _LZF_C, _lzf_decompress_loop,
    _PCD_DATA, _pcd_header, _PCD_KEYS, _PCD_TYPES, _read_pcd, _unpack_rgb, lzf_decompress,
)
from .ply import _parse_ply_header, _PLY_FORMATS, _PLY_TYPES, _read_ply, write_ply  # noqa: F401
from .text import _read_text  # noqa: F401

SUPPORTED_EXTENSIONS = (".ply", ".pcd", ".xyz", ".pts", ".txt", ".las", ".laz", ".e57")

# Coordinates beyond this (metres) are shifted so float32 keeps millimetres:
# float32 spacing is 0.5 mm between 4096 and 8192. A scan with such an axis is in a
# survey frame, never a sensor's own: its other axes are centred too where all their
# points lie on one side of 0, so no height above the datum looks like a camera's depth.
OFFSET_THRESHOLD = 4096.0
#: The length units a scan file's coordinates can be in, as metres per unit.
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
#: The largest coordinate (metres, after the unit) a scan may hold: float64 still keeps
#: 0.1 mm there, and no survey frame on Earth comes near it (ECEF is 6.4e6 m).
MAX_COORDINATE = 1e12
_F32_MAX = float(np.finfo(np.float32).max)


@dataclass
class ScanData:
    """A scan as read from disk.

    points: (N, 3) float64, ``offset`` already subtracted (original = points + offset)
    colors: (N, 3) float32 in [0, 1], or None
    intensity: (N,) float32 (file units), or None
    normals: (N, 3) float32, or None
    offset: (3,) float64
    n_invalid: points dropped because a coordinate was NaN or infinite
    up_axis: the up axis the file's format defines ("+z" for E57), or "" where it says none
    """

    points: np.ndarray
    colors: np.ndarray | None = None
    intensity: np.ndarray | None = None
    normals: np.ndarray | None = None
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    n_invalid: int = 0
    source_format: str = ""
    path: str = ""
    up_axis: str = ""

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])


def read_scan(path: str, progress: Progress | None = None, unit: str = "m") -> ScanData:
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
    hook = None if progress is None else common.BLOCK_PROGRESS.set(
        lambda share: progress(0.8 * share, f"Reading {name}"))  # text bodies: after each block
    try:
        with np.errstate(all="ignore"):
            if ext == ".ply":
                fields, fmt = _read_ply(path)
            elif ext == ".pcd":
                fields, fmt = _read_pcd(path)
            elif ext in (".las", ".laz"):
                fields, fmt = _read_las(path)
            elif ext == ".e57":
                fields, fmt = e57._read_e57(path)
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
    finally:
        if hook is not None:
            common.BLOCK_PROGRESS.reset(hook)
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


def _report(progress: Progress | None, fraction: float, text: str) -> None:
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
    if np.isfinite(xyz.sum()):  # one pass: a NaN or infinity anywhere makes the sum non-finite
        valid, n_valid = None, n_total
    else:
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
    lo, hi = _bounds(xyz)
    reach = float(np.maximum(np.abs(lo), np.abs(hi)).max())
    if reach > MAX_COORDINATE:
        raise ScanToCADError(
            f"'{name}' has coordinates up to {reach:.3g} m, beyond the {MAX_COORDINATE:.0e} m a scan may "
            "reach (a damaged file, or the wrong unit)."
        )
    far = np.maximum(np.abs(lo), np.abs(hi)) > OFFSET_THRESHOLD
    if far.any():  # a survey frame: every axis whose points all lie off 0 (a height of 120 m) moves too
        far |= (lo > 0.0) | (hi < 0.0)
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
        up_axis=e57.E57_UP_AXIS if fmt == "e57" else "",
    )



def _bounds(a: np.ndarray, block: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """preprocess.bounds of finite (N, 3) points, the same values five times faster: the rows
    taken `block` at a time as one wide row, so numpy reduces along contiguous memory."""
    m = a.shape[0] // block * block
    if m == 0 or not a.flags.c_contiguous:
        return bounds(a)
    wide = a[:m].reshape(-1, 3 * block)
    lo = np.minimum.reduce(wide, axis=0).reshape(block, 3).min(axis=0)
    hi = np.maximum.reduce(wide, axis=0).reshape(block, 3).max(axis=0)
    if m < a.shape[0]:
        lo, hi = np.minimum(lo, a[m:].min(axis=0)), np.maximum(hi, a[m:].max(axis=0))
    return lo, hi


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


# ------------------------------------------------ one namespace, as before the split

_SUBMODULES = (common, ply, pcd, text, las, e57)
_MISSING = object()


class _Package(types.ModuleType):
    """Setting or deleting a name on the package does the same in each submodule that holds
    the same object under that name (a builtin such as ``open`` counts as held where no
    global shadows it), so patching ``io_scan.X`` reaches the code that reads X, as it
    did when io_scan was one module."""

    def _holders(self, name: str) -> list:
        old = self.__dict__.get(name, _MISSING)
        builtin = hasattr(builtins, name)
        return [m for m in _SUBMODULES if m.__dict__.get(name, _MISSING) is old and (old is not _MISSING or builtin)]

    def __setattr__(self, name: str, value) -> None:
        for m in self._holders(name):
            setattr(m, name, value)
        super().__setattr__(name, value)

    def __delattr__(self, name: str) -> None:
        for m in self._holders(name):
            if name in m.__dict__:
                delattr(m, name)
        super().__delattr__(name)


sys.modules[__name__].__class__ = _Package
