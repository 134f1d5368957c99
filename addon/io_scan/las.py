"""LAS / LAZ: the header checked against the file's size, then read by laspy (LAZ through its
lazrs backend, a requirement).

Nothing here imports bpy.
"""
from __future__ import annotations

import os
import struct

import numpy as np

from ..errors import ScanToCADError

#: A LAZ file's points may take at most this many times the file's compressed bytes.
LAZ_MAX_RATIO = 200
#: At most this many (extended) variable-length records in a LAS header.
MAX_LAS_VLRS = 10000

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
        table = _check_laz_chunk_table(path, name, size, point_offset, count)
        _check_laz_chunks(path, name, header_size, n_vlrs, point_offset, table, count)
    elif count * rec_len > body:
        raise ScanToCADError(
            f"'{name}' is truncated: the LAS header promises {count} points but the file holds only "
            f"{body // rec_len}."
        )


def _check_laz_chunk_table(path: str, name: str, size: int, point_offset: int, count: int) -> int:
    """The LAZ chunk table's place and chunk count against the file: lazrs allocates the table
    from its stated count before reading it, and a failed allocation aborts the process."""
    with open(path, "rb") as f:
        f.seek(point_offset)
        start = f.read(8)
        if len(start) < 8:
            raise ScanToCADError(f"'{name}' is truncated: the LAZ points end before their chunk table's offset.")
        table = struct.unpack("<q", start)[0]
        if table == -1:  # written at the end by a streaming writer: its offset is the file's last 8 bytes
            f.seek(max(0, size - 8))
            table = struct.unpack("<q", f.read(8).rjust(8, b"\0"))[0]
        if not point_offset + 8 <= table <= size - 8:
            raise ScanToCADError(
                f"'{name}': the LAZ chunk table is at byte {table}, outside the compressed points "
                f"({point_offset + 8} to {size - 8})."
            )
        f.seek(table)
        version, n_chunks = struct.unpack("<II", f.read(8))
    if n_chunks > max(count, 1) or n_chunks > table - point_offset:
        raise ScanToCADError(
            f"'{name}': the LAZ chunk table lists {n_chunks} chunks, more than the {count} points in "
            f"{table - point_offset} compressed bytes can make (version {version})."
        )
    return table


#: Layers per LASzip item of the layered (LAS 1.4) compressors: Point14, RGB14, RGBNIR14,
#: Wavepacket14; Byte14 has one per extra byte (its size).
_LAZ_LAYERS = {10: 9, 11: 1, 12: 2, 13: 1}


def _laszip_vlr(path: str, header_size: int, n_vlrs: int) -> bytes | None:
    """The payload of the LASzip VLR ('laszip encoded', 22204), or None."""
    with open(path, "rb") as f:
        pos = header_size
        for _ in range(n_vlrs):
            f.seek(pos)
            head = f.read(54)
            if len(head) < 54:
                return None
            user, record, length = head[2:18].rstrip(b"\0"), *struct.unpack_from("<HH", head, 18)
            if user == b"laszip encoded" and record == 22204:
                return f.read(length)
            pos += 54 + length
    return None


def _check_laz_chunks(path: str, name: str, header_size: int, n_vlrs: int, point_offset: int, table: int,
                      count: int) -> None:
    """The chunk table's entries against the compressed bytes (lazrs' parallel decoder reserves each
    chunk's stated bytes), and for LAS 1.4 point formats (layered compression) each chunk's layer
    sizes against its bytes (lazrs allocates each layer from its stated size): a failed allocation
    aborts the process."""
    vlr = _laszip_vlr(path, header_size, n_vlrs)
    if vlr is None or len(vlr) < 34:
        return  # laspy says what is missing
    n_items = struct.unpack_from("<H", vlr, 32)[0]
    if len(vlr) < 34 + 6 * n_items:
        raise ScanToCADError(f"'{name}': the LASzip record lists {n_items} items but holds fewer.")
    items = [struct.unpack_from("<HHH", vlr, 34 + 6 * i) for i in range(n_items)]
    chunk_size = struct.unpack_from("<I", vlr, 12)[0]  # points per chunk; 2^32 - 1: variable
    if chunk_size != 0xFFFFFFFF and chunk_size > max(count, 1 << 20):
        raise ScanToCADError(  # lazrs' parallel decoder makes room for a whole chunk of points at once
            f"'{name}': the LASzip record's chunk size is {chunk_size} points, more than the file's {count}."
        )
    import lazrs

    size = os.path.getsize(path)
    with open(path, "rb") as f:
        f.seek(point_offset)
        try:
            chunks = lazrs.read_chunk_table(f, lazrs.LazVlr(vlr)) or []
        except BaseException as exc:  # noqa: BLE001 - LazrsError, OSError, or a Rust panic (pyo3's PanicException)
            if isinstance(exc, (KeyboardInterrupt, SystemExit)):
                raise
            chunks = []  # laspy reads it again and says what is wrong
        body = table - point_offset - 8
        if sum(n for _, n in chunks) > body:
            raise ScanToCADError(
                f"'{name}': the LAZ chunk table's {len(chunks)} chunks claim {sum(n for _, n in chunks)} bytes; "
                f"the file has {body} compressed bytes."
            )
        if not items or any(t not in _LAZ_LAYERS and t != 14 for t, _, _ in items):
            return  # the point-by-point compressors of formats 0-5 state no layer sizes
        n_layers = sum(sz if t == 14 else _LAZ_LAYERS[t] for t, sz, _ in items)
        first = sum(sz for _, sz, _ in items)  # each chunk starts with its first point, raw
        pos = point_offset + 8
        for k, (_, n_bytes) in enumerate(chunks or [(0, size - pos)]):
            f.seek(pos + first)
            head = f.read(4 + 4 * n_layers)
            if len(head) < 4 + 4 * n_layers:
                break  # a short chunk: lazrs reports it as a read error
            stated = sum(struct.unpack_from(f"<{n_layers}I", head, 4))
            if first + len(head) + stated > min(n_bytes, size - pos):
                raise ScanToCADError(
                    f"'{name}': LAZ chunk {k + 1} states {stated} bytes of layers, more than its "
                    f"{min(n_bytes, size - pos)} bytes hold."
                )
            pos += n_bytes
            if pos >= size:
                break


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
    except Exception as exc:  # struct.error, OverflowError, ValueError, EOFError, LazrsError, ... from laspy
        if type(exc).__name__ == "LazrsError":  # lazrs' one error type: the compressed chunks are cut or damaged
            raise ScanToCADError(
                f"'{name}': its LAZ-compressed points could not be decoded; the file is truncated or damaged "
                f"({str(exc)[:200]})."
            ) from None
        raise ScanToCADError(
            f"'{name}' is not a valid or complete LAS file ({type(exc).__name__}: {str(exc)[:200]})."
        ) from None
    except BaseException as exc:  # a Rust panic in lazrs reaches Python as pyo3's PanicException (a BaseException)
        if type(exc).__name__ != "PanicException":
            raise
        raise ScanToCADError(
            f"'{name}': its LAZ-compressed points could not be decoded; the file is damaged (lazrs: {str(exc)[:200]})."
        ) from None
    return out, "laz" if path.lower().endswith(".laz") else "las"
