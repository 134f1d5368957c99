"""Room files: a room as JSON, save_room / load_room (PLY + labels + JSON), and
generate_rooms (a numbered set of rooms and their manifest)."""
from __future__ import annotations

import json
import os

import numpy as np

from ..errors import Cancel, Cancelled, Progress, ScanToCADError
from ..registry import Registry, load_registry
from .common import FORMAT, MANIFEST_FORMAT, MARGIN, MAX_POINTS, ROOM_SEED_MIN, Instance, Room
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
    (int32 per point, PLY order) and <path>.json (ground truth) -> (ply_path, json_path).
    Each is written under a temporary name and the three renamed together (addon.outputs), the
    JSON last: no half file stands at a final name."""
    from ..io_scan import write_ply
    from ..outputs import OutputSet
    base = os.fspath(path_without_ext)
    if base.lower().endswith((".ply", ".json")):
        base = os.path.splitext(base)[0]
    ply, js, lab = base + ".ply", base + ".json", base + ".labels.npy"
    with OutputSet() as out:
        f_ply, f_lab, f_js = out.add(ply, ".ply", "room scan"), out.add(lab, ".npy", "room labels"), \
            out.add(js, ".json", "room file")
        try:
            write_ply(out.temp(f_ply), np.asarray(room.points, np.float32), np.asarray(room.colors, np.float64) / 255.0)
            with open(out.temp(f_lab), "wb") as fh:
                np.save(fh, np.ascontiguousarray(room.labels, dtype="<i4"), allow_pickle=False)
            out.write_text(f_js, json.dumps(room_to_json(room, os.path.basename(lab), registry), indent=1) + "\n")
        except OSError as exc:
            raise ScanToCADError(f"Cannot write the room files {base}.*: {exc}") from exc
        out.commit()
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


def room_base(out_dir: str, seed: int) -> str:
    """out_dir/room_<seed>: the room's files without their extensions."""
    return os.path.join(out_dir, f"room_{int(seed)}")


def write_room(seed: int, out_dir: str, evaluate, **make_room_kwargs) -> str:
    """The unit of work of generate_rooms (in this process, a worker or a Ray actor): room `seed`
    made and saved as out_dir/room_<seed>.* -> its JSON path."""
    from . import make_room  # the package's: it imports this module
    room = make_room(int(seed), evaluate, **make_room_kwargs)
    return save_room(room, room_base(out_dir, seed), make_room_kwargs.get("registry"))[1]


def _ply_complete(path: str, n_points: int) -> bool:
    """A binary PLY of x y z float + 3 uchar (save_room's) whose size is its header's promise."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(4096)
        end = head.index(b"end_header\n") + len(b"end_header\n")
        return os.path.getsize(path) == end + 15 * n_points and f"element vertex {n_points}\n".encode() in head[:end]
    except (OSError, ValueError):
        return False


def room_done(out_dir: str, seed: int, **make_room_kwargs) -> bool:
    """--resume's test: room `seed`'s three files stand whole in out_dir, made with these
    make_room arguments (its JSON's info.settings) and the labels and PLY of its point count."""
    from ..scanner import get_sensor
    base = room_base(out_dir, seed)
    try:
        with open(base + ".json", encoding="utf-8") as fh:
            meta = json.load(fh)
        got = meta["info"]["settings"]
        n = int(meta["n_points"])
        labels = np.load(base + ".labels.npy", mmap_mode="r", allow_pickle=False)
        classes = make_room_kwargs.get("classes", "furniture")
        want = {"classes": classes if isinstance(classes, str) else ",".join(classes),
                "n_instances": make_room_kwargs.get("n_instances"), "n_sensors": make_room_kwargs.get("n_sensors"),
                "sensor": get_sensor(make_room_kwargs.get("sensor", "kinect")).name,
                "max_points": int(make_room_kwargs.get("max_points") or MAX_POINTS),
                "margin": float(make_room_kwargs.get("margin", MARGIN))}
    except (OSError, ValueError, KeyError, TypeError, json.JSONDecodeError, UnicodeDecodeError):
        return False
    return (meta.get("format") == FORMAT and meta.get("seed") == int(seed) and labels.shape == (n,)
            and all(got.get(k) == v for k, v in want.items()) and _ply_complete(base + ".ply", n))


def generate_rooms(count: int, out_dir: str, seed: int = ROOM_SEED_MIN, *, evaluate_factory,
                   progress: Progress | None = None, cancel: Cancel | None = None, resume: bool = False,
                   run_seeds=None, **make_room_kwargs) -> list[str]:
    """`count` rooms with seeds seed, seed+1, ... as out_dir/room_<seed>.{ply,json,labels.npy},
    plus out_dir/rooms.json listing them -> the JSON paths. `evaluate_factory()` (or its
    "module:attr" name) gives the evaluate the rooms are built with (the caller's: the CLI
    passes operators.templates.Evaluator). `resume`: a room that stands whole with the same
    arguments (room_done) is kept, not made again. `run_seeds(seeds)`, when given, makes the rooms
    elsewhere (batch.shards: Ray actors calling write_room) and yields each seed as its files
    stand; the bytes are those of this process's rooms."""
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
    seeds = [int(seed) + k for k in range(count)]
    todo = [s for s in seeds if not (resume and room_done(out_dir, s, **make_room_kwargs))]
    if progress and len(todo) < count:
        progress(0.0, f"Resuming: {count - len(todo)} room(s) kept, {len(todo)} to make")
    done = count - len(todo)
    if run_seeds is not None and todo:
        for s in run_seeds(todo):
            done += 1
            if progress:
                progress(done / count, f"Room {done}/{count} (seed {s}) written")
            if cancel is not None and cancel():
                raise Cancelled()
    elif todo:
        evaluate = _resolve_factory(evaluate_factory)()
        try:
            for s in todo:
                if cancel is not None and cancel():
                    raise Cancelled()
                if progress:
                    progress(done / count, f"Room {done + 1}/{count} (seed {s})")
                write_room(s, out_dir, evaluate, **make_room_kwargs)
                done += 1
        finally:
            close = getattr(evaluate, "close", None)
            if callable(close):
                close()
    paths = [room_base(out_dir, s) + ".json" for s in seeds]
    settings = {k: v for k, v in make_room_kwargs.items() if k != "registry"}
    from ..outputs import OutputSet
    with OutputSet() as out:
        manifest = out.add(os.path.join(out_dir, "rooms.json"), ".json", "rooms manifest")
        out.write_text(manifest, json.dumps({"format": MANIFEST_FORMAT, "seed": int(seed), "count": count,
                                             "settings": _jsonable(settings),
                                             "rooms": [os.path.basename(p) for p in paths]}, indent=1))
        out.commit()
    if progress:
        progress(1.0, f"{count} room(s) written to {out_dir}")
    return paths
