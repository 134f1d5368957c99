"""Room files: a room as JSON, save_room / load_room (PLY + labels + JSON), and
generate_rooms (a numbered set of rooms and their manifest)."""
from __future__ import annotations

import json
import os

import numpy as np

from ..errors import Cancel, Cancelled, Progress, ScanToCADError
from ..registry import Registry, load_registry
from .common import FORMAT, MANIFEST_FORMAT, ROOM_SEED_MIN, Instance, Room
from .placement import check_room_args


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    return obj


def room_to_json(room: Room, labels_file: str, registry: Registry | None = None) -> dict:
    reg = registry or load_registry()
    insts = []
    for inst in room.instances:
        names = reg.get(inst.class_name).param_names if inst.class_name in reg.by_name else \
            [f"p{k}" for k in range(len(inst.params))]
        insts.append({"class": inst.class_name, "group": inst.group,
                      "params": {n: float(v) for n, v in zip(names, inst.params)},
                      "position": [float(v) for v in inst.position], "yaw_deg": float(inst.yaw_deg),
                      "n_points": int(inst.n_points)})
    return {"format": FORMAT, "seed": int(room.seed), "classes": room.classes, "n_points": room.n_points,
            "instances": insts, "labels_file": labels_file,
            "sensor_poses": _jsonable(np.asarray(room.sensor_poses, np.float64)),
            "info": _jsonable(room.info)}


def save_room(room: Room, path_without_ext: str, registry: Registry | None = None) -> tuple[str, str]:
    """Write <path>.ply (binary LE, x y z float + red green blue uchar), <path>.labels.npy
    (int32 per point, PLY order) and <path>.json (ground truth) -> (ply_path, json_path)."""
    from ..io_scan import write_ply
    base = os.fspath(path_without_ext)
    if base.lower().endswith((".ply", ".json")):
        base = os.path.splitext(base)[0]
    folder = os.path.dirname(os.path.abspath(base))
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as exc:
        raise ScanToCADError(f"Cannot create the output folder {folder}: {exc}") from exc
    ply, js, lab = base + ".ply", base + ".json", base + ".labels.npy"
    try:
        write_ply(ply, np.asarray(room.points, np.float32), np.asarray(room.colors, np.float64) / 255.0)
        with open(lab, "wb") as fh:
            np.save(fh, np.ascontiguousarray(room.labels, dtype="<i4"), allow_pickle=False)
        with open(js, "w", encoding="utf-8") as fh:
            json.dump(room_to_json(room, os.path.basename(lab), registry), fh, indent=1)
            fh.write("\n")
    except OSError as exc:
        raise ScanToCADError(f"Cannot write the room files {base}.*: {exc}") from exc
    return ply, js


def _inside(folder: str, name, json_path: str) -> str:
    """A file a room file names, resolved (links followed) only inside the room's folder."""
    if not isinstance(name, str) or not name or "\x00" in name:
        raise ScanToCADError(f"{json_path}: labels_file must be the name of a file beside it, got {name!r}"[:300])
    root = os.path.realpath(folder or ".")
    path = os.path.realpath(os.path.join(root, name))
    if os.path.commonpath([root, path]) != root or path == root:
        raise ScanToCADError(f"{json_path}: labels_file {name!r} lies outside the room's folder {root}; "
                             f"a room file may only name files beside it"[:400])
    return path


def load_room(json_path: str, registry: Registry | None = None) -> Room:
    """Read a room written by save_room (JSON + PLY + labels) back."""
    from ..io_scan import read_scan
    json_path = os.fspath(json_path)
    try:
        with open(json_path, encoding="utf-8") as fh:
            meta = json.load(fh)
    except (OSError, json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise ScanToCADError(f"Cannot read the room file {json_path}: {exc}") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise ScanToCADError(f"{json_path} is not a room file (format {got!r}, expected {FORMAT})")
    folder = os.path.dirname(json_path)
    base = os.path.splitext(json_path)[0]
    scan = read_scan(base + ".ply")
    try:
        labels = np.load(_inside(folder, meta.get("labels_file"), json_path), allow_pickle=False).astype(np.int32)
    except (OSError, ValueError, KeyError) as exc:
        raise ScanToCADError(f"Cannot read the labels of {json_path}: {exc}") from exc
    if len(labels) != scan.n_points:
        raise ScanToCADError(f"{json_path}: {len(labels)} labels for {scan.n_points} points")
    reg = registry
    if reg is None:
        try:
            reg = load_registry()
        except ScanToCADError:
            reg = None
    instances = []
    for d in meta["instances"]:
        if reg is not None and d["class"] in reg.by_name:
            params = reg.get(d["class"]).as_vector(d["params"])
        else:
            params = np.array(list(d["params"].values()), dtype=np.float64)
        instances.append(Instance(d["class"], d["group"], params, np.array(d["position"], np.float64),
                                  float(d["yaw_deg"]), int(d["n_points"])))
    colors = np.zeros((scan.n_points, 3), np.uint8) if scan.colors is None else \
        np.round(scan.colors * 255.0).astype(np.uint8)
    points = (scan.points + scan.offset).astype(np.float32)
    info = dict(meta.get("info", {}))
    info.setdefault("classes", meta.get("classes", []))
    return Room(points, colors, labels, instances, np.array(meta.get("sensor_poses", np.empty((0, 4, 4))), np.float64),
                int(meta["seed"]), info)


def _resolve_factory(factory):
    from ..datagen import _resolve_factory as rf
    return rf(factory)


def generate_rooms(count: int, out_dir: str, seed: int = ROOM_SEED_MIN, *, evaluate_factory,
                   progress: Progress | None = None, cancel: Cancel | None = None,
                   **make_room_kwargs) -> list[str]:
    """`count` rooms with seeds seed, seed+1, ... as out_dir/room_<seed>.{ply,json,labels.npy},
    plus out_dir/rooms.json listing them -> the JSON paths. `evaluate_factory()` (or its
    "module:attr" name) gives the evaluate the rooms are built with (the caller's: the CLI
    passes operators.templates.Evaluator)."""
    from . import make_room  # the package's: it imports this module
    count = int(count)
    if count < 1:
        raise ScanToCADError(f"count must be at least 1, not {count}")
    if int(seed) < 0:
        raise ScanToCADError(f"seed must be non-negative, not {seed}")
    kw = {k: make_room_kwargs.get(k) for k in ("n_instances", "n_sensors", "max_points")}
    check_room_args(make_room_kwargs.get("classes", "furniture"), sensor=make_room_kwargs.get("sensor", "kinect"),
                    registry=make_room_kwargs.get("registry"), **kw)
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as exc:
        raise ScanToCADError(f"Cannot create the output folder {out_dir}: {exc}") from exc
    evaluate = _resolve_factory(evaluate_factory)()
    paths = []
    try:
        for k in range(count):
            if cancel is not None and cancel():
                raise Cancelled()
            s = int(seed) + k
            if progress:
                progress(k / count, f"Room {k + 1}/{count} (seed {s})")
            room = make_room(s, evaluate, **make_room_kwargs)
            _ply, js = save_room(room, os.path.join(out_dir, f"room_{s}"), make_room_kwargs.get("registry"))
            paths.append(js)
    finally:
        close = getattr(evaluate, "close", None)
        if callable(close):
            close()
    settings = {k: v for k, v in make_room_kwargs.items() if k != "registry"}
    with open(os.path.join(out_dir, "rooms.json"), "w", encoding="utf-8") as fh:
        json.dump({"format": MANIFEST_FORMAT, "seed": int(seed), "count": count, "settings": _jsonable(settings),
                   "rooms": [os.path.basename(p) for p in paths]}, fh, indent=1)
    if progress:
        progress(1.0, f"{count} room(s) written to {out_dir}")
    return paths
