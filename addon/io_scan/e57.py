"""E57 (ASTM E2807), the exchange format of terrestrial laser scanners, read through
pye57's libE57 binding: every scan of the file, cartesian or spherical, with its colours and
intensity, each scan's rigid pose applied so all points are in the file's own frame (z-up,
as E57 defines it).

The physical header is checked against the file's size before libE57 opens it; the points
are read a block of BLOCK_POINTS at a time into float64 buffers (libE57 converts and
scales), so memory follows the points the file really holds. Every libE57 error becomes
one ScanToCADError naming the file.

Nothing here imports bpy.
"""
from __future__ import annotations

import importlib.machinery
import importlib.util
import os
import struct
import sys

import numpy as np

from ..errors import ScanToCADError

#: The points are read this many at a time (per field, float64: 8 MB a block).
BLOCK_POINTS = 1 << 20
#: A scan may claim at most this many points per byte of the file (a bit-packed point with
#: three coordinates takes at least a few bits; more is a damaged count).
MAX_POINTS_PER_BYTE = 8
#: The up axis of an E57 file's frame (the standard's coordinate system is right-handed, z up).
E57_UP_AXIS = "+z"

_SIGNATURE = b"ASTM-E57"
_CARTESIAN = ("cartesianX", "cartesianY", "cartesianZ")
_SPHERICAL = ("sphericalRange", "sphericalAzimuth", "sphericalElevation")
_COLORS = ("colorRed", "colorGreen", "colorBlue")


def _libe57():
    """pye57's libE57 binding. Only the compiled module is used: where the package's Python
    side cannot load (it imports pyquaternion, which this reader does not need), the module
    is loaded from its file in the installed pye57 folder."""
    try:
        from pye57 import libe57
        return libe57
    except ImportError:
        loaded = sys.modules.get("pye57.libe57")
        if loaded is not None:
            return loaded
        try:
            spec = importlib.util.find_spec("pye57")  # finds the folder without running its __init__
        except (ImportError, ValueError):
            spec = None
        folders = list(spec.submodule_search_locations or []) if spec is not None else []
        for folder in folders:
            for fn in sorted(os.listdir(folder)):
                if fn.startswith("libe57.") and fn.endswith(tuple(importlib.machinery.EXTENSION_SUFFIXES)):
                    loader = importlib.machinery.ExtensionFileLoader("pye57.libe57", os.path.join(folder, fn))
                    module = importlib.util.module_from_spec(
                        importlib.util.spec_from_file_location("pye57.libe57", loader.path, loader=loader))
                    loader.exec_module(module)
                    sys.modules["pye57.libe57"] = module
                    return module
        raise


def _check_header(path: str, name: str) -> None:
    """The 48-byte physical header: signature, version 1.x, stated length = the file's."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        head = f.read(48)
    if head[:8] != _SIGNATURE:
        raise ScanToCADError(f"'{name}' is not an E57 file (it does not start with 'ASTM-E57').")
    if len(head) < 48:
        raise ScanToCADError(f"'{name}' is truncated: {len(head)} bytes, less than an E57 header (48).")
    major, _minor, length, xml_offset, xml_length, page = struct.unpack_from("<IIQQQQ", head, 8)
    if major != 1:
        raise ScanToCADError(f"'{name}': E57 version {major} is not 1.")
    if length != size:
        what = "truncated" if length > size else "longer than its header says"
        raise ScanToCADError(f"'{name}' is {what}: its E57 header says {length} bytes, the file has {size}.")
    if page == 0 or xml_offset + xml_length > size:
        raise ScanToCADError(f"'{name}': the E57 header puts its XML section outside the file.")


def _limits(node) -> tuple[float, float] | None:
    """(minimum, maximum) of a prototype's numeric field, in the values libE57 hands back (scaled)."""
    libe57 = _libe57()
    NodeType = libe57.NodeType

    kind = node.type()
    if kind == NodeType.E57_INTEGER:
        n = libe57.IntegerNode(node)
        return float(n.minimum()), float(n.maximum())
    if kind == NodeType.E57_SCALED_INTEGER:
        n = libe57.ScaledIntegerNode(node)
        return float(n.scaledMinimum()), float(n.scaledMaximum())
    if kind == NodeType.E57_FLOAT:
        n = libe57.FloatNode(node)
        return float(n.minimum()), float(n.maximum())
    return None


def _number(struct_node, path: str, default: float | None = None) -> float | None:
    """A numeric child (e.g. 'colorLimits/colorRedMaximum') of a structure, or `default`."""
    libe57 = _libe57()
    NodeType = libe57.NodeType

    if not struct_node.isDefined(path):
        return default
    node = struct_node.get(path)
    kind = node.type()
    if kind == NodeType.E57_INTEGER:
        return float(libe57.IntegerNode(node).value())
    if kind == NodeType.E57_SCALED_INTEGER:
        return float(libe57.ScaledIntegerNode(node).scaledValue())
    if kind == NodeType.E57_FLOAT:
        return float(libe57.FloatNode(node).value())
    return default


def _pose(scan) -> tuple[np.ndarray, np.ndarray]:
    """The scan's rigid pose (R (3, 3), t (3,)) into the file's frame; identity without one."""
    q = np.array([_number(scan, f"pose/rotation/{k}", d) for k, d in (("w", 1.0), ("x", 0.0), ("y", 0.0),
                                                                       ("z", 0.0))], dtype=np.float64)
    t = np.array([_number(scan, f"pose/translation/{k}", 0.0) for k in "xyz"], dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if not np.isfinite(q).all() or not np.isfinite(t).all() or norm < 1e-9:
        raise ScanToCADError("its scan pose is not a finite rotation and translation")
    w, x, y, z = q / norm
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    return R, t


def _read_fields(imf, points, fields: list[str], count: int) -> dict[str, np.ndarray]:
    """`fields` of a compressed vector of `count` records, as float64 arrays, BLOCK_POINTS at a time."""
    libe57 = _libe57()

    cap = max(1, min(count, BLOCK_POINTS))
    bufs = {f: np.empty(cap, dtype=np.float64) for f in fields}
    vec = libe57.VectorSourceDestBuffer()
    for f in fields:
        vec.append(libe57.SourceDestBuffer(imf, f, bufs[f], cap, True, True))
    out = {f: np.empty(count, dtype=np.float64) for f in fields}
    reader = points.reader(vec)
    got = 0
    try:
        while got < count:
            n = int(reader.read())
            if n <= 0:
                break
            n = min(n, count - got)
            for f in fields:
                out[f][got:got + n] = bufs[f][:n]
            got += n
    finally:
        reader.close()
    if got < count:
        raise ScanToCADError(f"its scan promises {count} points but holds only {got}")
    return out


def _read_one(imf, scan, size: int, budget: list[int]) -> dict:
    """One scan of data3D -> {"xyz", "colors"?, "intensity"?} in the file's frame; points flagged
    invalid (or with invalid colour) keep NaN coordinates so the caller counts them."""
    libe57 = _libe57()

    if not scan.isDefined("points"):
        raise ScanToCADError("a scan has no points")
    points = libe57.CompressedVectorNode(scan.get("points"))
    count = int(points.childCount())
    budget[0] += count
    if budget[0] > MAX_POINTS_PER_BYTE * size:
        raise ScanToCADError(f"its scans claim {budget[0]} points, more than its {size} bytes can hold")
    proto = libe57.StructureNode(points.prototype())
    names = {proto.get(i).elementName() for i in range(proto.childCount())}
    if set(_CARTESIAN) <= names:
        coords, state = list(_CARTESIAN), "cartesianInvalidState"
    elif set(_SPHERICAL) <= names:
        coords, state = list(_SPHERICAL), "sphericalInvalidState"
    else:
        raise ScanToCADError("a scan has neither cartesian (x, y, z) nor spherical coordinates")
    fields = coords + [f for f in (state, "intensity", *_COLORS, "isColorInvalid", "isIntensityInvalid")
                       if f in names]
    if count == 0:
        return {"xyz": np.empty((0, 3)), "n": 0}
    v = _read_fields(imf, points, fields, count)
    a, b, c = (v[k] for k in coords)
    if coords[0] == "sphericalRange":  # range, azimuth, elevation (radians) -> x, y, z
        xyz = np.column_stack([a * np.cos(c) * np.cos(b), a * np.cos(c) * np.sin(b), a * np.sin(c)])
    else:
        xyz = np.column_stack([a, b, c])
    if state in v:
        xyz[v[state] != 0] = np.nan  # 1: a direction without a range, 2: no point at all
    R, t = _pose(scan)
    xyz = xyz @ R.T + t
    out: dict = {"xyz": xyz, "n": count}
    if all(k in v for k in _COLORS):
        rgb = np.empty((count, 3), dtype=np.float32)
        for j, k in enumerate(_COLORS):
            lo, hi = _limits(proto.get(k)) or (0.0, 255.0)
            lo = _number(scan, f"colorLimits/{k}Minimum", lo)
            hi = _number(scan, f"colorLimits/{k}Maximum", hi)
            rgb[:, j] = (v[k] - lo) / (hi - lo) if hi > lo else 0.6
        if "isColorInvalid" in v:
            rgb[v["isColorInvalid"] != 0] = 0.6  # no colour measured: neutral grey
        out["colors"] = rgb
    if "intensity" in v:
        out["intensity"] = v["intensity"].astype(np.float32)
    return out


def _read_e57(path: str) -> tuple[dict, str]:
    """Every scan of an E57 file in its own frame, concatenated; colours / intensity when every
    scan has them."""
    name = os.path.basename(path)
    _check_header(path, name)
    try:
        libe57 = _libe57()  # heavy; only when an E57 file is read
    except ImportError as exc:  # pye57 is a requirement: a broken install
        raise ScanToCADError(f"'{name}' is an E57 file and pye57 cannot be loaded ({exc}).") from None

    imf = None
    try:
        imf = libe57.ImageFile(path, "r")
        root = imf.root()
        if not root.isDefined("data3D"):
            raise ScanToCADError("it holds no 3D scans (no data3D)")
        data3d = libe57.VectorNode(root.get("data3D"))
        if data3d.childCount() == 0:
            raise ScanToCADError("it holds no 3D scans")
        budget = [0]
        parts = [_read_one(imf, libe57.StructureNode(data3d.get(i)), os.path.getsize(path), budget)
                 for i in range(data3d.childCount())]
    except ScanToCADError as exc:
        raise ScanToCADError(f"'{name}': {exc}." if not str(exc).startswith(f"'{name}'") else str(exc)) from None
    except libe57.E57Exception as exc:
        raise ScanToCADError(
            f"'{name}' is not a valid or complete E57 file (libE57: {str(exc).splitlines()[0][:200]})."
        ) from None
    finally:
        if imf is not None:
            try:
                imf.close()
            except Exception:  # noqa: BLE001 - closing a damaged file; the first error is the one to tell
                pass
    parts = [p for p in parts if p["n"]]
    if not parts:
        raise ScanToCADError(f"'{name}' holds 0 points.")
    fields: dict = {"xyz": np.concatenate([p["xyz"] for p in parts])}
    for key in ("colors", "intensity"):
        if all(key in p for p in parts):
            fields[key] = np.concatenate([p[key] for p in parts])
    return fields, "e57"
