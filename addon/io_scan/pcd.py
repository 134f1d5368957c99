"""PCD (PCL): the reader (ascii, binary, binary_compressed) and the LZF decoder.

Nothing here imports bpy.
"""
from __future__ import annotations

import os
import struct
from typing import NamedTuple

import numpy as np

from ..errors import ScanToCADError
from .common import _fields_from_columns, _header_int, _header_text, _read_header, _remaining, _Rows, _text_blocks

#: One PCD point may take at most this many bytes (PCL's largest descriptor, SHOT1344,
#: takes 5.4 KB), and one field at most MAX_FIELD_COUNT values.
MAX_POINT_BYTES = 1 << 20
MAX_FIELD_COUNT = 1 << 18
#: LZF turns one input byte into at most 88 output bytes (a 3-byte back-reference of 264).
LZF_MAX_RATIO = 88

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


class _PcdLayout(NamedTuple):
    """What a checked PCD header says about the body."""

    names: list  # field names ('_' padding fields made unique: '_ <i>')
    tcodes: list  # numpy type codes without byte order ('f4', 'u1', ...)
    counts: list  # values per field
    dtype: np.dtype  # one point's record (little endian)
    n: int  # points
    data_kind: str  # one of _PCD_DATA


def _pcd_layout(meta: dict, name: str) -> _PcdLayout:
    """Check a PCD header's FIELDS, SIZE, TYPE, COUNT, WIDTH, HEIGHT, POINTS and DATA against
    each other and the limits; one clear error on the first fault."""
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
    return _PcdLayout(names, tcodes, counts, dtype, n, data_kind)


def _pcd_ascii(f, name: str, lay: _PcdLayout, left: int) -> np.ndarray:
    """The points of an ascii body, as records of lay.dtype."""
    n = lay.n
    if n > left:  # a row takes at least 2 bytes
        raise ScanToCADError(
            f"'{name}': the header promises {n} points but the file holds only {left} bytes "
            "after its header."
        )
    ncols = sum(lay.counts)
    rows = _Rows(name, ncols, n, what="point line")
    for block in _text_blocks(f, name):
        rows.add([ln for ln in block.split(b"\n") if ln.strip()])
        if rows.full:
            break
    if rows.n < n:
        raise ScanToCADError(f"'{name}': the header promises {n} points but the file holds only {rows.n}.")
    table = rows.table()
    rec = np.empty(n, dtype=lay.dtype)
    col = 0
    for fn, c in zip(lay.names, lay.counts):
        vals = table[:, col:col + c]
        if fn in ("rgb", "rgba"):  # ascii rgb is the float/uint whose bits hold the colour
            rec[fn] = vals[:, 0].astype(rec.dtype[fn])
        else:
            rec[fn] = vals[:, 0] if c == 1 else vals
        col += c
    return rec


def _pcd_binary(f, name: str, lay: _PcdLayout, left: int) -> np.ndarray:
    """The points of a binary body (an array of records)."""
    n, dtype = lay.n, lay.dtype
    need = n * dtype.itemsize
    if need > left:
        raise ScanToCADError(
            f"'{name}' is truncated: the header promises {n} points but the file holds only "
            f"{left // dtype.itemsize}."
        )
    body = f.read(need)
    if len(body) < need:
        raise ScanToCADError(f"'{name}' is truncated: it ended while its points were read.")
    return np.frombuffer(body, dtype=dtype, count=n)


def _pcd_compressed(f, name: str, lay: _PcdLayout, left: int) -> dict:
    """The points of a binary_compressed body (sizes, then LZF of each field's values in turn),
    as {field: its values} (views of the decoded bytes, no copy)."""
    n, dtype = lay.n, lay.dtype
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
    cols = {}
    pos = 0
    for fn, t, c in zip(lay.names, lay.tcodes, lay.counts):
        vals = np.frombuffer(raw, dtype="<" + t, count=n * c, offset=pos)
        cols[fn] = vals.reshape(n, c) if c > 1 else vals
        pos += n * np.dtype(t).itemsize * c
    return cols


_PCD_BODIES = {"ascii": (_pcd_ascii, "pcd-ascii"), "binary": (_pcd_binary, "pcd-binary"),
               "binary_compressed": (_pcd_compressed, "pcd-binary-compressed")}


def _read_pcd(path: str) -> tuple[dict, str]:
    name = os.path.basename(path)
    with open(path, "rb") as f:
        lay = _pcd_layout(_pcd_header(_read_header(f, name, b"data"), name), name)
        left = _remaining(f)
        decode, short = _PCD_BODIES[lay.data_kind]
        rec = decode(f, name, lay, left)

    single = {fn for fn, c in zip(lay.names, lay.counts) if c == 1}  # only these can be a point's attribute
    dtypes = {fn: np.dtype(t) for fn, t in zip(lay.names, lay.tcodes)}
    out = _fields_from_columns(lambda k: rec[k], single, dtypes)
    for packed_name in ("rgb", "rgba"):
        if packed_name in single and "colors" not in out:
            out["colors"] = _unpack_rgb(np.ascontiguousarray(rec[packed_name]))
    return out, short


def _unpack_rgb(packed: np.ndarray) -> np.ndarray:
    """PCL's packed rgb/rgba (float32 or uint32 bits) -> (N, 3) float32 in [0, 1]."""
    bits = np.ascontiguousarray(packed).view(np.uint32).astype("<u4", copy=False)
    rgb = bits.view(np.uint8).reshape(-1, 4)[:, 2::-1].astype(np.float32)  # little-endian bytes: b, g, r, a
    rgb /= 255.0
    return rgb
