"""Labelled training data from the templates themselves: object samples and synthetic rooms.

Never imports bpy: template meshes come from an `evaluate(class_name, params) -> (V, F)`
callable built by the caller's `evaluate_factory` (operators.templates.evaluate_factory on
the Blender side). Multi-process generation spawns workers that build their own evaluate
from it: a zero-argument callable, or its "module:attr" name, which a worker imports
itself (a worker that cannot is reported, where an unpicklable reference would make the
pool restart it for ever).
"""
from __future__ import annotations

import importlib
import io
import json
import multiprocessing as mp
import os
import sys
import zipfile
from contextlib import contextmanager, nullcontext
from typing import Callable, Sequence

import numpy as np

from . import scanner, variation as variation_mod
from .errors import Cancel, Cancelled, Progress, ScanToCADError
from .registry import Registry, TemplateClass, load_registry

Evaluate = Callable[[str, np.ndarray], tuple[np.ndarray, np.ndarray]]

MODES = ("as-scanned", "hpr", "full", "mixed", "fused")
COORDS = ("template", "camera")
FUSED_VOXEL = 0.015  # TSDF voxel (m) of the fused mode, as tools/bench_real fuses its real-world scans
MIXED_AS_SCANNED = 0.4  # the paper: 40% of the virtually generated clouds replaced by as-scanned ones
MAX_SENSORS = 3
_MIN_HITS = 64
_HPR_DENSE = 20000


def sample_seed(seed: int, class_index: int, sample_index: int) -> int:
    """The per-sample seed, a pure function of (seed, class index, sample index)."""
    ss = np.random.SeedSequence([int(seed), int(class_index), int(sample_index)])
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))  # fits int64


def make_object_sample(cls: TemplateClass, evaluate: Evaluate, seed: int, mode: str = "as-scanned",
                       n_points: int = 4096, sensor: str = "kinect", nthreads: int = 0, *,
                       variation: float = 0.0, realism: Sequence[str] = (), coords: str = "template") -> dict:
    """One labelled object cloud.

    `variation`: the share of chairs and tables varied beyond their template
    (variation.vary_piece: arms, upholstery, swivel bases, rails, things on them...), still
    labelled with the template's class and parameters. `realism`: scanner.REALISM effects of
    the as-scanned frames (scanner.scan_frames in place of scan_mesh). Mode "fused": 3 views
    integrated into a TSDF volume (scanner.fused_scan, Kinect-quantised), the mesh's vertices.
    `coords` "camera": a single frame (fused: the first view's frame) in the camera's own axes
    (x right, y down, z forward), sensor_poses[0] taking it back to template space.

    Returns {"points" (P,3) float32 template space (or camera, above), "class_name", "group",
    "params" (k,) float64 (registry order), "sensor_poses" (s,4,4) float64 camera-to-world
    (s = 0 for full surface samples), "seed", "as_scanned" bool, "n_hits" (points before
    resampling), "variation" (the changes vary_piece made, [] for the template itself)}.
    """
    if mode not in MODES:
        raise ScanToCADError(f"Unknown generation mode '{mode}'; choose one of {', '.join(MODES)}")
    rng = np.random.default_rng(seed)
    params = cls.sample(rng)
    V, F = evaluate(cls.name, params)
    varied: list[str] = []
    if variation > 0 and cls.group in ("chairs", "tables"):
        vrng = np.random.default_rng([int(seed), 1])  # a stream of its own: rng's draws stay as without it
        if vrng.random() < variation:
            V, F, varied = variation_mod.vary_piece(V, F, cls.group, vrng)
    if mode == "mixed":
        mode = "as-scanned" if rng.random() < MIXED_AS_SCANNED else "full"
    poses = np.empty((0, 4, 4))
    if mode == "full":
        pts = scanner.sample_surface(V, F, n_points, rng)
        n_hits = n_points
    else:
        lo, hi = scanner.mesh_bounds(V)
        center = 0.5 * (lo + hi)
        for _attempt in range(8):
            n_views = MAX_SENSORS if mode == "fused" else 1 if coords == "camera" else None
            poses = scanner.random_sensor_poses(rng, center, n=n_views)
            if mode == "fused":
                raw, info = scanner.fused_scan(V, F, poses, sensor, rng, voxel=FUSED_VOXEL,
                                               bounds=(lo - 0.05, hi + 0.05))
                n_hits = info["n_points"]
            elif mode == "as-scanned" and realism:
                raw, info = scanner.scan_frames(V, F, poses, sensor, rng, realism=realism, max_points=n_points,
                                                nthreads=nthreads)
                n_hits = info["n_hits"]
            elif mode == "as-scanned":
                raw, info = scanner.scan_mesh(V, F, poses, sensor, rng, max_points=n_points, nthreads=nthreads)
                n_hits = info["n_hits"]
            else:
                dense = scanner.sample_surface(V, F, _HPR_DENSE, rng)
                raw, info = scanner.hpr_scan(dense, poses[:, :3, 3], rng, sensor=sensor)
                n_hits = len(info["visible_indices"])
            if len(raw) >= _MIN_HITS:
                break
        else:
            raise ScanToCADError(f"{cls.name}: no sensor position saw the object (params {params})")
        pts, _ = scanner.resample(raw, n_points, rng)
        if coords == "camera":
            pts = scanner.to_camera(pts, poses[0])
    return {"points": pts.astype(np.float32), "class_name": cls.name, "group": cls.group,
            "params": params, "sensor_poses": poses, "seed": int(seed),
            "as_scanned": mode != "full", "n_hits": int(n_hits), "variation": varied}


# --------------------------------------------------------------------------- files

def write_npz(path: str, arrays: dict[str, np.ndarray]) -> None:
    """An .npz (np.load reads it) with fixed zip timestamps, so equal arrays give equal bytes.
    Written to a temporary name and renamed, so a shard is never half-written."""
    tmp = path + ".tmp"
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for key, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arr), allow_pickle=False)
            info = zipfile.ZipInfo(key + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue())
    os.replace(tmp, path)


def _resolve_factory(factory) -> Callable[[], Evaluate]:
    if callable(factory):
        return factory
    if isinstance(factory, str) and ":" in factory:
        mod_name, attr = factory.split(":", 1)
        try:
            return getattr(importlib.import_module(mod_name), attr)
        except (ImportError, AttributeError) as exc:
            raise ScanToCADError(f"Cannot import the template evaluator '{factory}': {exc}") from exc
    raise ScanToCADError(f"evaluate_factory must be a callable or 'module:attr', got {factory!r}")


def _shard_jobs(n_classes: int, count: int, shard_size: int) -> list[list[tuple[int, int]]]:
    """Sample order: sample index major, class minor (every shard mixes the classes)."""
    order = [(c, i) for i in range(count) for c in range(n_classes)]
    return [order[k:k + shard_size] for k in range(0, len(order), shard_size)]


def _build_shard(classes: Sequence[TemplateClass], jobs, settings: dict, evaluate: Evaluate,
                 cancel: Cancel | None = None) -> dict[str, np.ndarray]:
    m, P = len(jobs), settings["n_points"]
    K = max(len(c.params) for c in classes)
    out = {"points": np.empty((m, P, 3), np.float32), "class_index": np.empty(m, np.int16),
           "params": np.full((m, K), np.nan, np.float32), "as_scanned": np.empty(m, bool),
           "seed": np.empty(m, np.int64), "sensor_poses": np.full((m, MAX_SENSORS, 4, 4), np.nan, np.float32),
           "n_hits": np.empty(m, np.int32)}
    options = {k: settings[k] for k in ("variation", "realism", "coords") if k in settings}
    if "variation" in options:
        out["varied"] = np.zeros(m, bool)  # only in such sets: a default set's bytes stay as they were
    for j, (c, i) in enumerate(jobs):
        if cancel is not None and cancel():
            raise Cancelled()
        cls = classes[c]
        s = make_object_sample(cls, evaluate, sample_seed(settings["seed"], c, i), settings["mode"],
                               P, settings["sensor"], nthreads=settings.get("nthreads", 0), **options)
        out["points"][j] = s["points"]
        out["class_index"][j] = c
        out["params"][j, :len(s["params"])] = s["params"]
        out["as_scanned"][j] = s["as_scanned"]
        out["seed"][j] = s["seed"]
        out["sensor_poses"][j, :len(s["sensor_poses"])] = s["sensor_poses"]
        out["n_hits"][j] = s["n_hits"]
        if "varied" in out:
            out["varied"][j] = bool(s["variation"])
    return out


_WORKER: dict = {}


@contextmanager
def _spawnable_sys_path():
    """Spawned children start with the parent's sys.path. Once a process has imported the
    bpy module, Blender's scripts folders come first on it and their `bpy` package shadows
    the module itself, so a child could not import bpy ("No module named '_bpy'"). Hide
    those folders while the children start; the bpy a child imports adds them back itself."""
    bpy_mod = sys.modules.get("bpy")
    bpy_file = getattr(bpy_mod, "__file__", None) or ""
    parts = os.path.normpath(bpy_file).split(os.sep)
    if "scripts" not in parts:
        yield
        return
    scripts = os.sep.join(parts[:len(parts) - 1 - parts[::-1].index("scripts")])
    saved = list(sys.path)
    sys.path[:] = [p for p in saved if not os.path.normpath(os.path.abspath(p or ".")).startswith(scripts + os.sep)]
    try:
        yield
    finally:
        sys.path[:] = saved


def _worker_init(factory, registry_path: str) -> None:
    # An exception here would make the pool start a new worker, forever (the parent
    # would wait for ever): keep it and raise it from the first task instead.
    try:
        _WORKER["evaluate"] = _resolve_factory(factory)()
        _WORKER["registry"] = load_registry(registry_path)
    except Exception as exc:  # noqa: BLE001 - reported to the parent by _worker_shard
        _WORKER["error"] = f"A data generation worker could not start: {exc}"


def _worker_shard(task) -> tuple[int, int]:
    if "error" in _WORKER:
        raise ScanToCADError(_WORKER["error"])
    k, class_names, jobs, settings, path = task
    reg = _WORKER["registry"]
    classes = [reg.get(n) for n in class_names]
    write_npz(path, _build_shard(classes, jobs, settings, _WORKER["evaluate"]))
    return k, len(jobs)


def resolve_classes(spec: str | Sequence[str], registry: Registry | None = None) -> list[TemplateClass]:
    """"all", a model name ("furniture", "robot"), a group name, or comma-separated class names."""
    reg = registry or load_registry()
    if isinstance(spec, str):
        if spec == "all":
            return list(reg.classes)
        if spec in reg.groups:
            return [c for c in reg.classes if c.group == spec]
        try:
            return reg.subset(spec)
        except ScanToCADError:
            spec = [s.strip() for s in spec.split(",") if s.strip()]
    return [reg.get(n) for n in spec]


def dataset_files(out_dir: str) -> list[str]:
    """The files of a data set in out_dir (manifest.json, shards, shards half written)."""
    if not os.path.isdir(out_dir):
        return []
    return sorted(os.path.join(out_dir, f) for f in os.listdir(out_dir)
                  if f == "manifest.json" or (f.startswith("shard_") and (f.endswith(".npz")
                                                                           or f.endswith(".npz.tmp"))))


def remove_dataset(out_dir: str, strict: bool = True) -> None:
    """Delete the data set files in out_dir; a file that cannot be removed is an error
    (strict) or left (after a failed run, which must not hide its own error)."""
    for path in dataset_files(out_dir):
        try:
            os.remove(path)
        except OSError as exc:
            if strict:
                raise ScanToCADError(f"Cannot remove the old data set file '{path}': {exc.strerror or exc}.") from exc


def check_dataset_request(out_dir: str, classes, count: int, seed: int, mode: str, n_points: int,
                          workers: int, shard_size: int, sensor: str, overwrite: bool,
                          registry: Registry, variation: float = 0.0, realism: Sequence[str] = (),
                          coords: str = "template") -> tuple[list[TemplateClass], str]:
    """Every check of a data set request before anything is written (the arguments of
    operators.jobs.generate_training_data) -> (the classes, the absolute output folder).
    A folder that already holds a data set is refused unless `overwrite`."""
    for name, value, low in (("count", count, 1), ("points", n_points, 1), ("workers", workers, 1),
                             ("shard size", shard_size, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ScanToCADError(f"The {name} must be a whole number >= {low}, got {value!r}.")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ScanToCADError(f"The seed must be a whole number >= 0, got {seed!r}.")
    if mode not in MODES:
        raise ScanToCADError(f"Unknown generation mode '{mode}'; choose one of {', '.join(MODES)}.")
    check_options(mode, sensor, variation, realism, coords)
    selected = resolve_classes(classes, registry)
    names = [c.name for c in selected]
    if not names:
        raise ScanToCADError("No template classes selected.")
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ScanToCADError(f"Class(es) listed twice: {', '.join(dupes)}.")
    if not out_dir or not str(out_dir).strip():
        raise ScanToCADError("No output folder given.")
    out_dir = os.path.abspath(os.path.expanduser(str(out_dir)))
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise ScanToCADError(f"The output path '{out_dir}' is a file, not a folder.")
    if dataset_files(out_dir) and not overwrite:
        raise ScanToCADError(f"The folder '{out_dir}' already holds a data set; choose another folder "
                             "or allow overwriting it (--overwrite).")
    if os.path.isdir(out_dir) and not os.access(out_dir, os.W_OK):
        raise ScanToCADError(f"Cannot write to folder '{out_dir}'.")
    return selected, out_dir


def check_options(mode: str, sensor: str, variation: float = 0.0, realism: Sequence[str] = (),
                  coords: str = "template") -> None:
    """The realism options of a data set request (make_object_sample): a clear error for each."""
    if isinstance(variation, bool) or not isinstance(variation, (int, float)) or not 0.0 <= variation <= 1.0:
        raise ScanToCADError(f"The variation share must be a number from 0 to 1, got {variation!r}.")
    unknown = sorted(set(realism) - set(scanner.REALISM))
    if isinstance(realism, str) or unknown:
        raise ScanToCADError(f"Unknown sensor realism {realism if isinstance(realism, str) else ', '.join(unknown)}; "
                             f"choose from {', '.join(scanner.REALISM)}.")
    if coords not in COORDS:
        raise ScanToCADError(f"Unknown coordinates '{coords}'; choose one of {', '.join(COORDS)}.")
    pinhole = scanner.get_sensor(sensor).kind == "pinhole"
    if (realism or mode == "fused") and not pinhole:
        raise ScanToCADError(f"Sensor realism and the fused mode need a depth camera (kinect), not '{sensor}'.")
    if realism and mode not in ("as-scanned", "mixed"):
        raise ScanToCADError(f"Sensor realism applies to the as-scanned clouds (mode as-scanned or mixed), "
                             f"not to mode '{mode}'.")
    if coords == "camera" and mode not in ("as-scanned", "fused"):
        raise ScanToCADError(f"Camera coordinates need a scan from a camera (mode as-scanned or fused), "
                             f"not mode '{mode}'.")


def generate_dataset(classes: Sequence[TemplateClass] | str, count_per_class: int, out_dir: str,
                     seed: int = 0, mode: str = "mixed", n_points: int = 4096, workers: int = 2,
                     shard_size: int = 256, *, evaluate_factory, sensor: str = "kinect",
                     progress: Progress | None = None, cancel: Cancel | None = None,
                     registry: Registry | None = None, variation: float = 0.0,
                     realism: Sequence[str] = (), coords: str = "template", run_shards=None) -> dict:
    """Write shard_00000.npz ... + manifest.json (docs/DESIGN.md) into out_dir; returns the manifest.
    `variation`, `realism`, `coords`: make_object_sample's; off (the defaults) they leave the
    settings, the shards and so the bytes as they were without them.

    Every sample's seed derives from (seed, class index, sample index), and samples are
    ordered by (sample index, class index), so the bytes do not depend on `workers`.
    workers <= 1 runs in this process; more use "spawn" processes, each building its own
    evaluate from `evaluate_factory` once. `run_shards(tasks)`, when given, runs the pool's tasks
    elsewhere (batch.shards: Ray actors calling _worker_init and _worker_shard) and yields each
    task's (k, samples) as its shard stands."""
    reg = registry or load_registry()
    if isinstance(classes, str):
        classes = resolve_classes(classes, reg)
    classes = list(classes)
    if not classes:
        raise ScanToCADError("No template classes selected")
    if mode not in MODES:
        raise ScanToCADError(f"Unknown generation mode '{mode}'; choose one of {', '.join(MODES)}")
    if count_per_class < 1 or n_points < 1 or shard_size < 1:
        raise ScanToCADError("count, points and shard size must be positive")
    scanner.get_sensor(sensor)
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as exc:
        raise ScanToCADError(f"Cannot create the output folder {out_dir}: {exc}") from exc
    check_options(mode, sensor, variation, realism, coords)
    settings = {"seed": int(seed), "mode": mode, "n_points": int(n_points), "sensor": sensor,
                "count_per_class": int(count_per_class), "shard_size": int(shard_size)}
    if variation:
        settings["variation"] = float(variation)
    if realism:
        settings["realism"] = [r for r in scanner.REALISM if r in realism]  # canonical order
    if coords != "template":
        settings["coords"] = coords
    shards = _shard_jobs(len(classes), count_per_class, shard_size)
    names = [c.name for c in classes]
    paths = [os.path.join(out_dir, f"shard_{k:05d}.npz") for k in range(len(shards))]
    total, done = sum(len(s) for s in shards), 0
    if progress:
        progress(0.0, f"Generating {total} samples ({mode})")
    if workers <= 1 and run_shards is None:
        evaluate = _resolve_factory(evaluate_factory)()
        try:
            for k, jobs in enumerate(shards):
                write_npz(paths[k], _build_shard(classes, jobs, settings, evaluate, cancel))
                done += len(jobs)
                if progress:
                    progress(done / total, f"{done}/{total} samples")
        finally:
            close = getattr(evaluate, "close", None)
            if callable(close):
                close()
    else:
        wsettings = dict(settings, nthreads=1)  # one ray-casting thread per process: no oversubscription
        tasks = [(k, names, jobs, wsettings, paths[k]) for k, jobs in enumerate(shards)]
        pool = None
        if run_shards is None:
            ctx = mp.get_context("spawn")
            with _spawnable_sys_path():  # the workers start here
                pool = ctx.Pool(workers, initializer=_worker_init, initargs=(evaluate_factory, reg.path))
        with pool or nullcontext():
            for _k, m in run_shards(tasks) if pool is None else pool.imap_unordered(_worker_shard, tasks):
                done += m
                if progress:
                    progress(done / total, f"{done}/{total} samples")
                if cancel is not None and cancel():
                    if pool is not None:
                        pool.terminate()
                    raise Cancelled()
    return write_manifest(out_dir, classes, reg, settings,
                          [{"file": os.path.basename(p), "count": len(s)} for p, s in zip(paths, shards)])


def write_manifest(out_dir: str, classes: Sequence[TemplateClass], reg: Registry, settings: dict,
                   shards: list[dict]) -> dict:
    """Write a data set's manifest.json (docs/DESIGN.md): classes, their parameters and
    ranges, the registry fingerprint, the generation settings, the shards
    ([{"file", "count"}]); returns it."""
    names = [c.name for c in classes]
    manifest = {"format": "scan_to_cad.dataset/1", "classes": names,
                "groups": [c.group for c in classes],
                "params": {c.name: c.param_names for c in classes},
                "ranges": {c.name: [[p.min, p.max] for p in c.params] for c in classes},
                "registry_fingerprint": reg.fingerprint(names),
                "settings": settings, "shards": shards, "count": int(sum(s["count"] for s in shards))}
    with open(os.path.join(out_dir, "manifest.json"), "w", encoding="utf-8") as fh:
        json.dump(manifest, fh, indent=1, sort_keys=True)
    return manifest


def load_shard(path: str) -> dict[str, np.ndarray]:
    """All arrays of one shard."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise ScanToCADError(f"Cannot read data shard {path}: {exc}") from exc
