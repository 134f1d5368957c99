"""The schema of the model files, checked before any loader reads a field (issue 32).

A model is `<name>.onnx` with its metadata `<name>.json`, and optionally its pair stage
`<name>.detail.json`, its furniture gate `<name>.gate.json` and its parameter stage
`<name>.params.npz` (docs/DESIGN.md "Models"). Each file is read here with a bound on its
size and nesting depth, and checked for the types and lengths of every field its loader
reads; an .npz's arrays are checked by their headers (shape, dtype, size) before one of
them is read, so a zip bomb is never expanded. A malformed file raises one
ScanToCADError naming the file and the field. The model's sha256, recorded in its
metadata and in each stage file, is computed once per file version (`model_sha256`).
numpy only.
"""
from __future__ import annotations

import functools
import hashlib
import itertools
import json
import lzma
import math
import os
import re
import zipfile
import zlib

import numpy as np

from .errors import ScanToCADError

#: Largest JSON model file read (the shipped detail file is 1.3 MB).
MAX_JSON_BYTES = 64 * 2 ** 20
#: Deepest nesting of arrays and objects in a JSON model file (the shipped files reach 6).
MAX_DEPTH = 32
#: Largest .npz file, number of arrays in it, and their total size once read (the shipped
#: parameter stage: 4 MB, 91 arrays, 10 MB).
MAX_NPZ_BYTES = 256 * 2 ** 20
MAX_NPZ_MEMBERS = 4096
MAX_NPZ_ARRAY_BYTES = 128 * 2 ** 20
#: Largest .onnx file (protobuf's own limit is 2 GB; the shipped models are 2.4 MB).
MAX_ONNX_BYTES = 1024 * 2 ** 20
#: Longest list in a model file (a tree's nodes, a stage's trees, a model's classes).
MAX_LIST = 1_000_000
#: Most cells (trees x the largest tree's nodes) of one set of trees: detail.Trees packs them
#: into arrays of that size (the shipped sets have at most 29,000).
MAX_TREE_CELLS = 2 ** 21
_SHA256 = re.compile(r"[0-9a-f]{64}")
_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"')
_NOT_BRACKETS = bytes(b for b in range(256) if b not in b"[]{}")


# ------------------------------------------------------------------ reading

def _fail(kind: str, source: str, field: str, what: str) -> None:
    raise ScanToCADError(f"{kind} file {source}: {field} {what}")


def json_depth(raw: bytes) -> int:
    """Deepest nesting of [ ] and { } in JSON text, brackets inside strings aside (numpy, no recursion)."""
    a = np.frombuffer(_STRING.sub(b'""', raw).translate(None, _NOT_BRACKETS), np.uint8)
    return int(np.cumsum(np.where((a == 91) | (a == 123), 1, -1)).max(initial=0))


def read_json(path: str, kind: str) -> dict:
    """A JSON model file's top-level object, read with its size and depth bounded."""
    try:
        size = os.stat(path).st_size
        if size > MAX_JSON_BYTES:
            raise ScanToCADError(f"{kind} file {path} is unreadable: {size} bytes, over the "
                                 f"{MAX_JSON_BYTES} bytes a model file may have")
        with open(path, "rb") as fh:
            raw = fh.read(MAX_JSON_BYTES + 1)
    except OSError as exc:
        raise ScanToCADError(f"{kind} file {path} is unreadable: {exc}") from None
    return parse_json(raw, path, kind)


def parse_json(raw: bytes, source: str, kind: str) -> dict:
    """JSON text (bytes) -> its top-level object; too deep, not UTF-8 or not JSON is refused."""
    if len(raw) > MAX_JSON_BYTES:
        raise ScanToCADError(f"{kind} file {source} is unreadable: over {MAX_JSON_BYTES // 2 ** 20} MB")
    depth = json_depth(raw)
    if depth > MAX_DEPTH:
        raise ScanToCADError(f"{kind} file {source} is unreadable: nested {depth} levels deep "
                             f"(at most {MAX_DEPTH})")
    try:
        meta = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ScanToCADError(f"{kind} file {source} is unreadable: not UTF-8 text ({exc.reason} at byte "
                             f"{exc.start})") from None
    except (json.JSONDecodeError, RecursionError, ValueError) as exc:  # ValueError: int of 4300+ digits
        raise ScanToCADError(f"{kind} file {source} is unreadable: {str(exc).splitlines()[0][:200]}") from None
    if not isinstance(meta, dict):
        raise ScanToCADError(f"{kind} file {source} is not a JSON object")
    return meta


def _npy_header(fh) -> tuple[tuple, bool, np.dtype]:
    """(shape, fortran order, dtype) from an .npy header, its data not read."""
    version = np.lib.format.read_magic(fh)
    if version == (1, 0):
        return np.lib.format.read_array_header_1_0(fh)
    if version == (2, 0):
        return np.lib.format.read_array_header_2_0(fh)
    raise ValueError(f"unsupported .npy version {version}")


def read_npz(path: str, kind: str) -> dict[str, np.ndarray]:
    """Every array of an .npz, each header (shape, dtype, size) checked before its data is
    read: numbers, booleans or text only (no pickle), at most MAX_NPZ_ARRAY_BYTES in all."""
    try:
        size = os.stat(path).st_size
    except OSError as exc:
        raise ScanToCADError(f"{kind} file {path} is unreadable: {exc}") from None
    if size > MAX_NPZ_BYTES:
        raise ScanToCADError(f"{kind} file {path} is unreadable: {size} bytes, over the "
                             f"{MAX_NPZ_BYTES} bytes a model file may have")
    arrays: dict[str, np.ndarray] = {}
    total = 0
    member = None
    try:
        with zipfile.ZipFile(path) as z:
            infos = z.infolist()
            if len(infos) > MAX_NPZ_MEMBERS:
                raise ScanToCADError(f"{kind} file {path} is unreadable: {len(infos)} arrays "
                                     f"(at most {MAX_NPZ_MEMBERS})")
            for info in infos:
                member = info.filename
                if not member.endswith(".npy"):
                    raise ScanToCADError(f"{kind} file {path}: member {member!r} is not an .npy array")
                with z.open(info) as fh:
                    shape, fortran, dtype = _npy_header(fh)
                    if dtype.hasobject or dtype.kind not in "biufU" or dtype.fields is not None:
                        raise ScanToCADError(f"{kind} file {path}: array {member!r} has dtype {dtype}; "
                                             f"only numbers, booleans and text are read")
                    if len(shape) > 4 or any(not 0 <= d <= 2 ** 40 for d in shape):
                        raise ScanToCADError(f"{kind} file {path}: array {member!r} has shape {shape}")
                    nbytes = math.prod(shape) * dtype.itemsize
                    total += nbytes
                    if total > MAX_NPZ_ARRAY_BYTES:
                        raise ScanToCADError(
                            f"{kind} file {path}: array {member!r} of shape {shape} ({dtype}) takes the file's "
                            f"arrays over {MAX_NPZ_ARRAY_BYTES // 2 ** 20} MB; it is not a model file")
                    data = fh.read(nbytes)
                    if len(data) != nbytes:
                        raise ValueError(f"array {member!r} is truncated")
                a = np.frombuffer(data, dtype=dtype)
                a = a.reshape(shape[::-1]).T if fortran else a.reshape(shape)
                arrays[member[:-4]] = a
    except ScanToCADError:
        raise
    # read_array_header_*: ValueError / SyntaxError; zipfile: BadZipFile, NotImplementedError (a
    # compression it lacks), RuntimeError (encrypted); the decompressors: zlib.error, LZMAError, OSError.
    except (OSError, ValueError, EOFError, SyntaxError, UnicodeDecodeError, OverflowError, zipfile.BadZipFile,
            NotImplementedError, RuntimeError, zlib.error, lzma.LZMAError) as exc:
        text = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
        at = "" if member is None else f" (array {member!r})"
        raise ScanToCADError(f"{kind} file {path} is unreadable{at}: {text}") from None
    return arrays


def file_sha256(path: str) -> str | None:
    """SHA-256 of a file (hex), or None when it cannot be read. Remembered per (path, inode,
    modification and change times, size), so a model and the stages beside it hash it once."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return _file_sha256(os.path.abspath(path), (st.st_ino, st.st_mtime_ns, st.st_ctime_ns), st.st_size)


@functools.lru_cache(maxsize=8)
def _file_sha256(path: str, _version: tuple, _size: int) -> str | None:
    try:
        return sha256_of(path)
    except OSError:
        return None


def sha256_of(path: str) -> str:
    """SHA-256 of a file (hex), read now in 1 MB blocks (what an exporter records)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(2 ** 20), b""):
            h.update(block)
    return h.hexdigest()


# ------------------------------------------------------------------ schema

class _Spec:
    """One field's type; `check(value, field, where)` raises via where(field, what)."""
    def check(self, v, field: str, where) -> None:  # pragma: no cover - abstract
        raise NotImplementedError


def _kind_of(v) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, (int, float)):
        return f"the number {v!r}"[:60]
    if isinstance(v, str):
        return f"the string {v[:40]!r}"
    if isinstance(v, list):
        return f"a list of {len(v)}"
    return "an object" if isinstance(v, dict) else type(v).__name__


class Str(_Spec):
    def __init__(self, max_len: int = 256, choices=None, pattern=None):
        self.max_len, self.choices, self.pattern = max_len, choices, pattern

    def check(self, v, field, where):
        if not isinstance(v, str):
            where(field, f"must be a string, got {_kind_of(v)}")
        if len(v) > self.max_len:
            where(field, f"is a string of {len(v)} characters (at most {self.max_len})")
        if self.choices is not None and v not in self.choices:
            where(field, f"must be one of {list(self.choices)}, got {v[:40]!r}")
        if self.pattern is not None and not self.pattern.fullmatch(v):
            where(field, f"is not of the expected form, got {v[:70]!r}")


class Num(_Spec):
    """A finite number (not a boolean), optionally whole, within [lo, hi]."""
    def __init__(self, lo: float = -math.inf, hi: float = math.inf, whole: bool = False):
        self.lo, self.hi, self.whole = lo, hi, whole

    def check(self, v, field, where):
        ok = isinstance(v, int) if self.whole else isinstance(v, (int, float))
        if isinstance(v, bool) or not ok:
            where(field, f"must be {'a whole number' if self.whole else 'a number'}, got {_kind_of(v)}")
        if not (math.isfinite(v) and self.lo <= v <= self.hi):
            where(field, f"must lie in [{self.lo}, {self.hi}], got {v!r}"[:200])


def Int(lo: float = -2 ** 62, hi: float = 2 ** 62) -> Num:
    return Num(lo, hi, whole=True)


class Bool(_Spec):
    def check(self, v, field, where):
        if not isinstance(v, bool):
            where(field, f"must be true or false, got {_kind_of(v)}")


class List(_Spec):
    def __init__(self, item: _Spec, min_len: int = 0, max_len: int = MAX_LIST, length: int | None = None,
                 unique: bool = False):
        self.item, self.min_len, self.max_len, self.length, self.unique = item, min_len, max_len, length, unique

    def check(self, v, field, where):
        if not isinstance(v, list):
            where(field, f"must be a list, got {_kind_of(v)}")
        if self.length is not None and len(v) != self.length:
            where(field, f"must have {self.length} entries, has {len(v)}")
        if not self.min_len <= len(v) <= self.max_len:
            where(field, f"must have {self.min_len} to {self.max_len} entries, has {len(v)}")
        for i, x in enumerate(v):
            self.item.check(x, f"{field}[{i}]", where)
        if self.unique and len(set(map(str, v))) != len(v):
            where(field, "has an entry twice")


class Numbers(_Spec):
    """A flat list of numbers (whole ones with `whole`; "bool01": 0 / 1 / false / true), checked
    in C loops (type set, numpy.fromiter): the trees' node lists hold tens of thousands."""
    def __init__(self, whole: bool | str = False, max_len: int = MAX_LIST):
        self.whole, self.max_len = whole, max_len

    def check(self, v, field, where):
        if not isinstance(v, list):
            where(field, f"must be a list of numbers, got {_kind_of(v)}")
        if len(v) > self.max_len:
            where(field, f"must have at most {self.max_len} entries, has {len(v)}")
        allowed = {int, bool} if self.whole else {int, bool, float}
        kind = "whole numbers" if self.whole else "numbers"
        if not set(map(type, v)) <= allowed:
            bad = next(x for x in v if type(x) not in allowed)
            where(field, f"must be a list of {kind}, one entry is {_kind_of(bad)}")
        try:
            a = np.fromiter(v, np.int64 if self.whole else np.float64, len(v))
        except OverflowError:
            where(field, f"must be a list of {kind}, one entry is beyond 64 bits")
        if not self.whole and not np.isfinite(a).all():
            where(field, "holds a number that is not finite")
        if self.whole == "bool01" and not ((a == 0) | (a == 1)).all():
            where(field, "must hold only 0 / 1 (false / true)")


class Map(_Spec):
    """An object with arbitrary string keys, each value of one type."""
    def __init__(self, value: _Spec, max_len: int = 100_000):
        self.value, self.max_len = value, max_len

    def check(self, v, field, where):
        if not isinstance(v, dict):
            where(field, f"must be an object, got {_kind_of(v)}")
        if len(v) > self.max_len:
            where(field, f"has {len(v)} entries (at most {self.max_len})")
        for k, x in v.items():
            self.value.check(x, f"{field}.{k[:40]}", where)


class Obj(_Spec):
    """An object with known fields (others are left alone); `required` ones must be there.
    None as a field's spec means it is only required to exist."""
    def __init__(self, fields: dict, required=(), nullable: bool = False):
        self.fields, self.required, self.nullable = fields, tuple(required), nullable

    def check(self, v, field, where):
        if v is None and self.nullable:
            return
        if not isinstance(v, dict):
            where(field, f"must be an object, got {_kind_of(v)}")
        for k in self.required:
            if k not in v:
                where(f"{field}.{k}" if field else k, "is missing (the file is incomplete)")
        for k, spec in self.fields.items():
            if k in v and spec is not None:
                spec.check(v[k], f"{field}.{k}" if field else k, where)


def check(meta: dict, spec: _Spec, kind: str, source: str) -> None:
    """Raise ScanToCADError "<kind> file <source>: <field> <what>" where `meta` breaks `spec`."""
    def where(field: str, what: str) -> None:
        _fail(kind, source, field or "the file", what)
    spec.check(meta, "", where)


# ------------------------------------------------------------------ the files

NAME = Str(128)
SHA256 = Str(64, pattern=_SHA256)
PREPROCESS = Obj({"grid": Int(4, 128), "canonical_yaw": Bool(), "channels": List(Str(32), 1, 16),
                  "min_points": Int(1, 10 ** 7), "z_reference": Str(16), "outlier_neighbors": Int(0, 1024),
                  "outlier_std_ratio": Num(0.0, 1e6)}, nullable=True)
#: The metadata beside an .onnx (written by training/export.py): the fields inference reads.
METADATA = Obj({
    "format": Int(0, 1000),
    "classes": List(NAME, 1, 10_000, unique=True),
    "param_slices": Map(List(Int(0, 10 ** 6), length=2)),
    "param_names": Map(List(NAME, 0, 10_000)),
    "registry_fingerprint": SHA256,
    "model_sha256": SHA256,
    "input": Str(16, choices=("voxels", "points")),
    "n_points": Int(1, 10 ** 6),
    "groups": Map(NAME),
    "ranges": Map(List(List(Num(), length=2), 0, 10_000)),
    "units": Map(List(Str(16), 0, 10_000)),
    "preprocess": PREPROCESS,
    "training": Obj({"augment": Obj({"flip": Num(0.0, 1.0)}, nullable=True)}, nullable=True),
}, required=("classes", "param_slices", "param_names", "registry_fingerprint"))

TREE = Obj({"feature": Numbers(True), "threshold": Numbers(), "missing_left": Numbers("bool01"),
            "left": Numbers(True), "right": Numbers(True), "is_leaf": Numbers("bool01"), "value": Numbers()},
           required=("feature", "threshold", "missing_left", "left", "right", "is_leaf", "value"))


class TreeList(_Spec):
    """A list of trees (TREE), each node list as long as the tree's others; checked key by key
    over all trees at once (a stage has hundreds), and tree by tree only to name a bad field."""
    def __init__(self, max_len: int = 100_000):
        self.max_len = max_len

    def check(self, v, field, where):
        if not isinstance(v, list):
            where(field, f"must be a list, got {_kind_of(v)}")
        if len(v) > self.max_len:
            where(field, f"must have at most {self.max_len} entries, has {len(v)}")
        keys = TREE.required
        for i, t in enumerate(v):
            if not isinstance(t, dict) or not all(isinstance(t.get(k), list) for k in keys):
                TREE.check(t, f"{field}[{i}]", where)  # names the missing or mistyped field
            lengths = {k: len(t[k]) for k in keys}
            if len(set(lengths.values())) > 1:
                where(f"{field}[{i}]", f"has node lists of different lengths {lengths}")
        cells = len(v) * max((len(t["is_leaf"]) for t in v), default=0)
        if cells > MAX_TREE_CELLS:
            where(field, f"has {len(v)} trees of up to {cells // max(len(v), 1)} nodes, over the "
                         f"{MAX_TREE_CELLS} cells a set of trees may have")
        for k in keys:
            flat = list(itertools.chain.from_iterable(t[k] for t in v))
            try:
                TREE.fields[k].check(flat, f"{field}[*].{k}", where)
            except ScanToCADError:
                for i, t in enumerate(v):
                    TREE.fields[k].check(t[k], f"{field}[{i}].{k}", where)
                raise


TREES = TreeList()
FEATURES = List(Str(64), 0, 100_000)
STAGE = Obj({"pair": List(NAME, length=2), "features": FEATURES, "uses_logit_difference": Bool(),
             "baseline": Num(), "trees": TREES}, required=("pair", "features", "baseline", "trees"))
#: A pair-stage file: one stage at the top level, or {"format", "model_sha256", "stages": [...]}.
DETAIL_ONE = Obj(dict(STAGE.fields, format=Str(64), model_sha256=SHA256), required=STAGE.required + ("format",))
DETAIL_MANY = Obj({"format": Str(64), "model_sha256": SHA256, "stages": List(STAGE, 1, 1000)},
                  required=("format", "stages"))
GATE = Obj({"format": Str(64), "model_sha256": SHA256, "features": FEATURES, "baseline": Num(), "trees": TREES,
            "threshold": Num(0.0, 1.0), "group": Obj({"baseline": Num(), "trees": TREES},
                                                     required=("baseline", "trees"), nullable=True)},
           required=("format", "features", "baseline", "trees"))
PARAMS = Obj({"format": Str(64), "model_sha256": SHA256, "features": FEATURES,
              "classes": Map(Int(0, 10 ** 6), 10_000)}, required=("format", "features", "classes"))


def check_metadata_file(meta: dict, source: str) -> None:
    check(meta, METADATA, "Model metadata", source)


def check_detail_file(meta: dict, source: str) -> None:
    check(meta, DETAIL_MANY if "stages" in meta else DETAIL_ONE, "Detail-stage", source)


def check_gate_file(meta: dict, source: str) -> None:
    check(meta, GATE, "Furniture-gate", source)


#: Per class of a parameter stage: its arrays' names, dtype kinds and number of dimensions.
PARAM_ARRAYS = {"feature": ("iu", 2), "threshold": ("iuf", 2), "missing_left": ("biu", 2), "left": ("iu", 2),
                "right": ("iu", 2), "is_leaf": ("biu", 2), "value": ("iuf", 2), "output": ("iu", 1),
                "baseline": ("iuf", 1)}


def read_params_file(path: str) -> tuple[dict, dict[str, np.ndarray]]:
    """A parameter-stage .npz -> (its JSON "meta" checked against PARAMS, its arrays checked
    per class: names, dtypes, dimensions, finite values)."""
    kind = "Parameter-stage"
    arrays = read_npz(path, kind)
    raw = arrays.pop("meta", None)
    if raw is None or raw.dtype.kind != "U" or raw.shape != ():
        _fail(kind, path, "meta", "must be one JSON string")
    meta = parse_json(str(raw).encode("utf-8"), path, kind)
    check(meta, PARAMS, kind, path)
    for name in meta["classes"]:
        for key, (kinds, ndim) in PARAM_ARRAYS.items():
            a = arrays.get(f"{name}/{key}")
            if a is None:
                _fail(kind, path, f"array {name}/{key}", f"is missing (classes names {name})")
            if a.dtype.kind not in kinds or a.ndim != ndim:
                _fail(kind, path, f"array {name}/{key}", f"must be {ndim}-D of kind {kinds!r}, "
                                                         f"has dtype {a.dtype} and shape {a.shape}")
            if a.dtype.kind == "f" and not np.isfinite(a).all():
                _fail(kind, path, f"array {name}/{key}", "holds a number that is not finite")
            if a.size > MAX_TREE_CELLS:
                _fail(kind, path, f"array {name}/{key}", f"has {a.size} cells, over the {MAX_TREE_CELLS} "
                                                         f"a set of trees may have")
    return meta, arrays
