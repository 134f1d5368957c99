"""One function per job. The operators, the sidebar, the CLI, batch mode and the
tests all call these, so every entry point behaves the same.

The Blender side of a reconstruction's results is operators/scene.py, its JSON report
operators/report.py, the worker thread of the modal operators operators/worker.py; the
names callers use are importable from here too."""
from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import bpy
import numpy as np
from mathutils import Matrix

from ..addon import io_scan
from ..addon.errors import Cancel, Progress, ScanToCADError
from ..addon.models import MODEL_NAMES, find_models  # noqa: F401 (bpy-free; re-exported)
from ..addon.registry import Registry, load_registry
from . import bridge
from .report import report_dict  # noqa: F401 (re-exported)
from .scene import (CLUSTER_ATTRIBUTE, DEFAULT_DEVIATION_RANGE, DEVIATION_ATTRIBUTE,  # noqa: F401
                    DEVIATION_COLOR_ATTRIBUTE, NO_DEVIATION, DataGuard, apply_deviation_colors,
                    apply_reconstruction, cad_collection, is_scan, show_deviation_colors)
from .worker import MainThreadEvaluate, ReconstructWorker  # noqa: F401 (re-exported)

if TYPE_CHECKING:  # the core (open3d, onnxruntime) is imported when a reconstruction runs
    from ..addon.reconstruct import ReconstructResult, ReconstructSettings


def import_scan(
    path: str,
    collection: bpy.types.Collection | None = None,
    context: bpy.types.Context | None = None,
    progress: Progress | None = None,
    radius: float = 0.005,
    unit: str = "m",
    up_axis: str = "auto",
    voxel_size: float = 0.0,
) -> bpy.types.Object:
    """Read a scan file whose coordinates are in `unit` (m, cm, mm) and add it to the scene,
    in metres, as one coloured point object.

    The file is read and checked completely before anything is created, so a
    bad file raises ScanToCADError and leaves the scene as it was. `up_axis` (import_options.UP_AXES)
    other than auto turns the object so it points to +Z (the points stay in the file's axes) and
    is the reconstruction's; `voxel_size` > 0 keeps one point per voxel (import_options.decimate).
    """
    scan, n_read = read_scan_file(path, progress, unit, up_axis, voxel_size)
    return add_scan_object(scan, n_read, path, collection, context, progress, radius, up_axis, voxel_size)


def read_scan_file(path: str, progress: Progress | None = None, unit: str = "m", up_axis: str = "auto",
                   voxel_size: float = 0.0) -> tuple[io_scan.ScanData, int]:
    """import_scan's first half, bpy-free (safe in a worker thread): the options checked, the
    file read and decimated; returns the scan and the points the file held."""
    from ..addon import import_options

    import_options.check_up_axis(up_axis)
    if voxel_size:
        import_options.voxel_indices(np.zeros((0, 3)), voxel_size)  # its checks, before the read
    scan = io_scan.read_scan(path, progress=progress, unit=unit)
    n_read = scan.n_points
    if voxel_size and progress is not None:  # seconds for millions of points (and a worker's cancel check)
        progress(1.0, f"Keeping one point per {voxel_size * 1000:g} mm voxel of {n_read:,}")
    return import_options.decimate(scan, voxel_size), n_read


def add_scan_object(scan: io_scan.ScanData, n_read: int, path: str, collection=None, context=None,
                    progress: Progress | None = None, radius: float = 0.005, up_axis: str = "auto",
                    voxel_size: float = 0.0) -> bpy.types.Object:
    """import_scan's second half (main thread): the scan read by read_scan_file as a point object."""
    from ..addon import import_options

    context = context or bpy.context
    if collection is None:
        collection = context.scene.collection
    name = os.path.splitext(os.path.basename(path))[0] or "Scan"
    try:
        obj = bridge.points_to_object(
            name,
            scan.points,
            io_scan.display_colors(scan),
            collection=collection,
            offset=scan.offset,
            source_path=scan.path,
            radius=radius,
        )
    except MemoryError as exc:
        raise ScanToCADError(f"Not enough memory to create {scan.n_points} points in Blender.") from exc
    obj["s2c_invalid_dropped"] = scan.n_invalid
    obj["s2c_format"] = scan.source_format
    if scan.up_axis:  # the format defines its up axis (E57: +z); reconstruct's "auto" takes it
        obj["s2c_up_axis"] = scan.up_axis
    if up_axis != "auto":  # the user's: stood upright, and reconstruct's "auto" takes it
        obj["s2c_up_axis"] = up_axis
        R = np.eye(4)
        R[:3, :3] = import_options.up_to_z(up_axis)
        obj.matrix_world = Matrix(R.tolist()) @ obj.matrix_world
    if scan.n_points != n_read:
        obj["s2c_decimation"] = [float(voxel_size), int(n_read)]  # voxel (m), points in the file
    if scan.normals is not None:
        bridge.set_point_attribute(obj, "s2c_normal", scan.normals)
    if scan.intensity is not None:
        bridge.set_point_attribute(obj, "s2c_intensity", scan.intensity)
    view_layer = context.view_layer
    if view_layer is not None:
        view_layer.update()  # so the new object is part of the view layer
        for other in view_layer.objects.selected:
            other.select_set(False, view_layer=view_layer)
        if view_layer.objects.get(obj.name) is not None:
            obj.select_set(True, view_layer=view_layer)
            view_layer.objects.active = obj
    if progress is not None:
        progress(1.0, f"Imported {scan.n_points} points"
                      + (f" ({scan.n_invalid} invalid dropped)" if scan.n_invalid else ""))
    return obj


# ---------------------------------------------------------------- reconstruct
# The job is split into three phases so the modal operator can run the heavy
# middle one in a worker thread; `reconstruct_scene` runs all three in a row
# and is what the synchronous operator path, the CLI and the tests call.
#   prepare_reconstruction  (main thread)  check the scan, read its points, load models
#   compute_reconstruction  (any thread)   the bpy-free core, evaluate() passed in
#   apply_reconstruction    (main thread)  collection, objects, attributes, results list


def __getattr__(name: str):
    # The settings' text parsing lives beside the settings (addon/reconstruct/settings.py);
    # these names stay importable from here.
    if name in ("setting_items", "override_settings", "parse_overrides"):
        from ..addon.reconstruct import settings

        return getattr(settings, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@dataclass
class ReconstructJob:
    """State of one reconstruction, handed from phase to phase."""
    scan_name: str
    points: np.ndarray                      # (N, 3) float64, scan object space (never changed)
    settings: ReconstructSettings
    models: dict
    registry: Registry
    deviation_range: float = DEFAULT_DEVIATION_RANGE
    result: ReconstructResult | None = None
    collection: object = None               # bpy.types.Collection after apply
    objects: list = field(default_factory=list)  # fitted bpy objects, in result order
    timings: dict = field(default_factory=dict)  # Blender-side seconds: read, apply


def prepare_reconstruction(obj, settings: ReconstructSettings | None = None, models=None,
                           model_paths=None, deviation_range: float = DEFAULT_DEVIATION_RANGE,
                           registry: Registry | None = None) -> ReconstructJob:
    """Check everything that can be checked before the long run; changes nothing."""
    from ..addon.reconstruct import ReconstructSettings

    t0 = time.perf_counter()
    settings = settings or ReconstructSettings()
    if settings.up_axis == "auto" and obj is not None and obj.get("s2c_up_axis") in ("+x", "-x", "+y", "-y", "+z", "-z"):
        settings = dataclasses.replace(settings, up_axis=obj["s2c_up_axis"])  # the file's own (E57: z-up)
    settings.validate()
    if not (isinstance(deviation_range, (int, float)) and math.isfinite(deviation_range)
            and deviation_range > 0):
        raise ScanToCADError(f"The deviation colour range must be a positive distance, got {deviation_range!r}.")
    if obj is None:
        raise ScanToCADError("Select a scan (a point object imported with Scan to CAD) first.")
    if not is_scan(obj):
        raise ScanToCADError(f"'{obj.name}' is not a scan imported with Scan to CAD; import one with Import Scan.")
    registry = registry or load_registry()
    if models is None:
        from .preferences import get as preferences  # the add-on's Model Threads (2 unless set)

        models = find_models(settings.model, model_paths, registry, threads=int(preferences().threads))
    points = bridge.object_points(obj)
    if len(points) < 100:
        raise ScanToCADError(f"The scan '{obj.name}' has {len(points)} points; at least 100 are needed.")
    job = ReconstructJob(obj.name, points, settings, models, registry, float(deviation_range))
    job.timings["read"] = time.perf_counter() - t0
    return job


def compute_reconstruction(job: ReconstructJob, evaluate, progress: Progress | None = None,
                           cancel: Cancel | None = None) -> ReconstructResult:
    """The core (no bpy unless `evaluate` uses it); safe to run in a worker thread."""
    from ..addon.reconstruct import reconstruct

    job.result = reconstruct(job.points, job.models, evaluate, job.settings,
                             progress=progress, cancel=cancel, registry=job.registry)
    return job.result


def reconstruct_scene(obj, settings: ReconstructSettings | None = None, models=None,
                      progress: Progress | None = None, cancel: Cancel | None = None, context=None, model_paths=None,
                      deviation_range: float = DEFAULT_DEVIATION_RANGE) -> ReconstructJob:
    """Reconstruct the scan object `obj` into a "<scan> CAD" collection (synchronously).

    models: {name: Model} (default: find_models(settings.model, model_paths)).
    Returns the job (.result, .collection, .objects). On any failure or cancel
    (ScanToCADError / Cancelled) the file is left exactly as it was."""
    from .templates import Evaluator

    job = prepare_reconstruction(obj, settings, models, model_paths, deviation_range)
    guard = DataGuard()
    try:
        with Evaluator(job.registry) as ev:
            compute_reconstruction(job, ev, progress, cancel)
        apply_reconstruction(job, context)
    except BaseException:
        guard.rollback()
        raise
    if progress is not None:
        progress(1.0, summary(job))
    return job


def summary(job: ReconstructJob) -> str:
    r = job.result
    t = r.timings.get("total", 0.0)
    return (f"Reconstructed {len(r.objects)} object(s), {len(r.unidentified)} unidentified cluster(s) "
            f"in {t:.1f} s")


def workers_can_start() -> bool:
    """Spawned workers import this package by its name in a plain Python with the bpy
    module: impossible for an installed extension (bl_ext.* exists only inside the
    Blender that set it up) and inside the Blender program (its Python has no bpy module)."""
    return __name__.split(".")[0] != "bl_ext" and not bpy.app.binary_path


def generate_training_data(
    out_dir: str,
    classes="all",
    count: int = 100,
    seed: int = 0,
    mode: str = "mixed",
    n_points: int = 4096,
    sensor: str = "kinect",
    workers: int = 1,
    shard_size: int = 256,
    overwrite: bool = False,
    progress: Progress | None = None,
    cancel: Cancel | None = None,
    evaluate_factory=None,
    variation: float = 0.0,
    realism=(),
    coords: str = "template",
) -> dict:
    """Write a labelled object data set (docs/DESIGN.md, "Data set files") into out_dir;
    returns its manifest. `variation`, `realism`, `coords`: datagen.make_object_sample's.

    `classes`: "all", a model ("furniture", "robot"), a group ("chairs"), comma-separated
    class names, or a list of names; `count` samples per class. Everything is checked
    before anything is written. A folder that already holds a data set is refused unless
    `overwrite` (then its old shards and manifest are deleted first). On failure or cancel
    the shards written so far are deleted, so a folder never holds half a data set.
    workers <= 1 evaluates the templates in this process (with `evaluate_factory()`, by
    default templates.evaluate_factory(workers)); more workers are spawned processes that load the
    templates themselves (where they cannot start, see workers_can_start, it runs in
    this process and says so through `progress`). Does not touch the user's scenes.
    """
    from ..addon import datagen
    from . import templates

    reg = load_registry()
    selected, out_dir = datagen.check_dataset_request(out_dir, classes, count, seed, mode, n_points, workers,
                                                      shard_size, sensor, overwrite, reg, variation=variation,
                                                      realism=tuple(realism), coords=coords)
    datagen.remove_dataset(out_dir)
    if workers > 1 and evaluate_factory is None and not workers_can_start():
        workers = 1
        if progress is not None:
            progress(0.0, "Worker processes need the scan_to_cad package outside Blender "
                          "(python -m scan_to_cad from the repository); running in this process")
    if evaluate_factory is None:
        evaluate_factory = templates.evaluate_factory(workers)
    try:
        return datagen.generate_dataset(selected, count, out_dir, seed=seed, mode=mode, n_points=n_points,
                                        workers=workers, shard_size=shard_size,
                                        evaluate_factory=evaluate_factory, sensor=sensor,
                                        progress=progress, cancel=cancel, registry=reg, variation=variation,
                                        realism=tuple(realism), coords=coords)
    except BaseException:
        datagen.remove_dataset(out_dir, strict=False)  # no half data set left behind
        raise
