"""One function per job. The operators, the sidebar, the CLI, batch mode and the
tests all call these, so every entry point behaves the same."""
from __future__ import annotations

import json
import math
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import bpy
import numpy as np

from ..addon import colormap, io_scan
from ..addon.errors import Cancelled, ScanToCADError
from ..addon.models import MODEL_NAMES, find_models  # noqa: F401 (bpy-free; re-exported)
from ..addon.registry import Registry, load_registry
from . import bridge

if TYPE_CHECKING:  # the core (open3d, onnxruntime) is imported when a reconstruction runs
    from ..addon.reconstruct import ReconstructResult, ReconstructSettings

Progress = Callable[[float, str], None] | None


def import_scan(
    path: str,
    collection: bpy.types.Collection | None = None,
    context: bpy.types.Context | None = None,
    progress: Progress = None,
    radius: float = 0.005,
) -> bpy.types.Object:
    """Read a scan file and add it to the scene as one coloured point object.

    The file is read and checked completely before anything is created, so a
    bad file raises ScanToCADError and leaves the scene as it was.
    """
    scan = io_scan.read_scan(path, progress=progress)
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


#: Per-point attributes written on the scan object by a reconstruction.
DEVIATION_ATTRIBUTE = "s2c_deviation"        # FLOAT, metres; -1.0 = point not in a fitted cluster
CLUSTER_ATTRIBUTE = "s2c_cluster"            # INT, row of the results list; -1 = no cluster
DEVIATION_COLOR_ATTRIBUTE = "s2c_deviation_color"  # FLOAT_COLOR, the colour map of s2c_deviation
NO_DEVIATION = -1.0
DEFAULT_DEVIATION_RANGE = 0.05  # metres shown as pure red


def is_scan(obj) -> bool:
    """A point object made by import_scan (a vertex-only mesh with s2c_point_count)."""
    return obj is not None and obj.type == "MESH" and "s2c_point_count" in obj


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
        models = find_models(settings.model, model_paths, registry)
    points = bridge.object_points(obj)
    if len(points) < 100:
        raise ScanToCADError(f"The scan '{obj.name}' has {len(points)} points; at least 100 are needed.")
    job = ReconstructJob(obj.name, points, settings, models, registry, float(deviation_range))
    job.timings["read"] = time.perf_counter() - t0
    return job


def compute_reconstruction(job: ReconstructJob, evaluate, progress: Progress = None, cancel=None) -> ReconstructResult:
    """The core (no bpy unless `evaluate` uses it); safe to run in a worker thread."""
    from ..addon.reconstruct import reconstruct

    job.result = reconstruct(job.points, job.models, evaluate, job.settings,
                             progress=progress, cancel=cancel, registry=job.registry)
    return job.result


class DataGuard:
    """Remembers which data-blocks exist; `rollback()` removes every one made since,
    so a failed or cancelled run leaves the file as it was."""
    KINDS = ("objects", "meshes", "materials", "node_groups", "collections", "images",
             "textures", "scenes", "cameras", "lights", "worlds")
    #: What appending templates brings in; the modal run guards only these, because the
    #: user may add objects of their own while it runs (the run removes its own objects).
    TEMPLATE_KINDS = ("materials", "node_groups", "images", "textures")

    def __init__(self, kinds: tuple[str, ...] = KINDS):
        self.kinds = kinds
        self.before = {k: {i.as_pointer() for i in getattr(bpy.data, k)} for k in kinds}

    def new_ids(self) -> list:
        return [i for k in self.kinds for i in getattr(bpy.data, k) if i.as_pointer() not in self.before[k]]

    def rollback(self) -> None:
        new = self.new_ids()
        if new:
            bpy.data.batch_remove(new)


def cad_collection(obj):
    """The collection holding obj's previous reconstruction, or None."""
    coll = obj.get("s2c_cad_collection") if obj is not None else None
    if isinstance(coll, bpy.types.Collection) and coll.name in bpy.data.collections:
        return coll
    return None


def _remove_cad_collection(coll, keep_in) -> None:
    """Remove a previous result collection with the objects and meshes it made; objects
    the user put there themselves are moved to `keep_in`."""
    doomed, meshes = [], []
    for o in list(coll.objects):
        if "s2c_class" in o and "s2c_scan" in o and len(o.users_collection) == 1:
            doomed.append(o)
            if o.data is not None:
                meshes.append(o.data)
        else:
            if keep_in is not None and o.name not in keep_in.objects:
                keep_in.objects.link(o)
            coll.objects.unlink(o)
    for o in doomed:
        bpy.data.objects.remove(o)
    for m in meshes:
        if m.users == 0:
            bpy.data.meshes.remove(m)
    for child in list(coll.children):  # collections the user nested there stay in the scene
        if keep_in is not None and child.name not in keep_in.children:
            keep_in.children.link(child)
    bpy.data.collections.remove(coll)


def _parent_collection(obj, scene):
    in_scene = set(scene.collection.children_recursive)
    for c in obj.users_collection:
        if c == scene.collection or c in in_scene:
            return c
    return scene.collection


def apply_deviation_colors(obj, vmax: float, show: bool | None = None) -> None:
    """(Re)colour the scan's s2c_deviation_color from s2c_deviation with range [0, vmax];
    show=True/False switches the scan material between the colour map and the
    original colours (the "Col" attribute is never changed)."""
    attr = obj.data.attributes.get(DEVIATION_ATTRIBUTE)
    if attr is None:
        raise ScanToCADError(f"'{obj.name}' has no deviations yet; run Reconstruct Scene first.")
    d = np.empty(len(attr.data), dtype=np.float32)
    attr.data.foreach_get("value", d)
    d = np.where(d < 0, np.nan, d)
    rgba = np.ones((len(d), 4), dtype=np.float32)
    rgba[:, :3] = colormap.deviation_colors(d, vmax)
    bridge.set_point_attribute(obj, DEVIATION_COLOR_ATTRIBUTE, rgba)
    cols = obj.data.color_attributes
    if bridge.COLOR_ATTRIBUTE in cols:  # keep the original colours the active / render ones
        cols.active_color = cols[bridge.COLOR_ATTRIBUTE]
        cols.render_color_index = cols.active_color_index
    obj["s2c_deviation_range"] = float(vmax)
    if show is not None:
        show_deviation_colors(obj, show)


def show_deviation_colors(obj, show: bool) -> None:
    """Switch the scan material's Attribute node between colour map and original colours."""
    name = DEVIATION_COLOR_ATTRIBUTE if show else bridge.COLOR_ATTRIBUTE
    for mat in obj.data.materials:
        if mat is None or mat.node_tree is None:
            continue
        for node in mat.node_tree.nodes:
            if node.type == "ATTRIBUTE" and node.attribute_name in (bridge.COLOR_ATTRIBUTE, DEVIATION_COLOR_ATTRIBUTE):
                node.attribute_name = name
    obj["s2c_show_deviations"] = bool(show)


def _object_name(scan_name: str, class_name: str, i: int) -> str:
    return f"{class_name} {i + 1:02d} ({scan_name})"


def apply_reconstruction(job: ReconstructJob, context=None) -> object:
    """Turn job.result into Blender data: a collection "<scan> CAD" (replacing the
    previous one) with one live template object per fitted piece, the deviation and
    cluster attributes and colour map on the scan, and the results list."""
    t0 = time.perf_counter()
    context = context or bpy.context
    result = job.result
    obj = bpy.data.objects.get(job.scan_name)
    if result is None:
        raise ScanToCADError("The reconstruction has not run.")
    if obj is None or not is_scan(obj):
        raise ScanToCADError(f"The scan '{job.scan_name}' was removed or renamed while it was reconstructed.")
    if len(obj.data.vertices) != len(job.points):
        raise ScanToCADError(f"The scan '{obj.name}' changed while it was reconstructed; run it again.")
    from . import templates

    for fo in result.objects:  # may raise (missing template file) before anything changes
        templates.load_node_group(fo.class_name, job.registry)
    scene = context.scene
    parent = _parent_collection(obj, scene)
    old = cad_collection(obj)
    coll = bpy.data.collections.new(f"{obj.name} CAD")
    coll["s2c_scan"] = obj.name
    made = []
    try:
        for i, fo in enumerate(result.objects):
            o = templates.instantiate(fo.class_name, fo.params, coll, _object_name(obj.name, fo.class_name, i),
                                      registry=job.registry)
            made.append(o)
            o.matrix_world = obj.matrix_world @ _matrix(fo.matrix)
            o["s2c_scan"] = obj.name
            o["s2c_confidence"] = float(fo.confidence)
            o["s2c_params"] = json.dumps({k: round(float(v), 6) for k, v in fo.params.items()})
            o["s2c_network_params"] = json.dumps({k: round(float(v), 6) for k, v in fo.network_params.items()})
            o["s2c_rmse"] = _finite(fo.rmse)  # -1: no point within the inlier distance
            o["s2c_fitness"] = _finite(fo.fitness)
            o["s2c_mean_dev"] = _finite(fo.mean_dev)
            o["s2c_max_dev"] = _finite(fo.max_dev)
            o["s2c_std_dev"] = _finite(fo.std_dev)
            o["s2c_mean_dev_before_refine"] = _finite(fo.mean_dev_before_refine)
            o["s2c_n_points"] = int(fo.n_points)
            o["s2c_model"] = fo.model
            o["s2c_network_class"] = fo.network_class or fo.class_name  # differs: chosen by its fit
            o["s2c_touches_floor"] = bool(fo.touches_floor)  # False: fitted to a floating cluster
            o["s2c_fit"] = fo.fit  # "close" or "approximate" (furniture no template fits closely)
            o["s2c_fit_share"] = _finite(fo.fit_share)
            o["s2c_index"] = i
        # Per-point results on the scan.
        dev = result.point_deviations()
        dev = np.where(np.isfinite(dev), dev, NO_DEVIATION).astype(np.float32)
        bridge.set_point_attribute(obj, DEVIATION_ATTRIBUTE, dev)
        bridge.set_point_attribute(obj, CLUSTER_ATTRIBUTE, result.point_labels(rows=True))
        apply_deviation_colors(obj, job.deviation_range, show=True)
    except Exception:
        for o in made:
            mesh = o.data
            bpy.data.objects.remove(o)
            if mesh is not None and mesh.users == 0:
                bpy.data.meshes.remove(mesh)
        bpy.data.collections.remove(coll)
        raise
    if old is not None:
        _remove_cad_collection(old, parent)
        coll.name = f"{obj.name} CAD"
        for i, (o, fo) in enumerate(zip(made, result.objects)):  # names freed by the old objects
            o.name = o.data.name = _object_name(obj.name, fo.class_name, i)
    parent.children.link(coll)
    job.collection, job.objects = coll, made
    obj["s2c_cad_collection"] = coll
    obj["s2c_up_rotation"] = [float(v) for v in np.asarray(result.up_rotation).ravel()]
    obj["s2c_up_translation"] = [float(v) for v in np.asarray(result.up_translation).ravel()]
    obj["s2c_report"] = json.dumps(report_dict(job, obj))
    _fill_results_list(obj, result, made)
    view_layer = context.view_layer
    if view_layer is not None:
        view_layer.update()
    job.timings["apply"] = time.perf_counter() - t0
    return coll


def _finite(v, missing: float = -1.0) -> float:
    """Custom properties travel into glTF extras (strict JSON): no inf/NaN."""
    v = float(v)
    return v if math.isfinite(v) else missing


def _json_safe(x):
    """Replace inf/NaN by None all through a report (strict JSON)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    return x


def _matrix(m):
    from mathutils import Matrix

    return Matrix([[float(v) for v in row] for row in np.asarray(m)])


def _fill_results_list(obj, result: ReconstructResult, made) -> None:
    """The sidebar's results list (only when the add-on's properties are registered)."""
    if "s2c_results" not in bpy.types.Object.bl_rna.properties:
        return
    items = obj.s2c_results
    items.clear()
    for fo, o in zip(result.objects, made):
        it = items.add()
        it.name = o.name
        it.class_name = fo.class_name
        it.confidence = fo.confidence
        it.mean_dev = fo.mean_dev
        it.max_dev = fo.max_dev
        it.n_points = fo.n_points
        it.identified = True
        it.reason = fo.fit
        it.object = o
    for c in result.unidentified:
        it = items.add()
        it.name = "unidentified"
        it.class_name = c.best_class or ""
        it.confidence = c.best_confidence
        it.mean_dev = it.max_dev = -1.0
        it.n_points = c.n_points
        it.reason = c.reason
        it.identified = False
    obj.s2c_results_index = -1


def report_dict(job: ReconstructJob, obj=None) -> dict:
    """The batch report (schema in docs/report.md): the core's report plus the scan."""
    rep = job.result.to_report_dict()
    offset = [0.0, 0.0, 0.0]
    scan = {"name": job.scan_name, "n_points": int(len(job.points))}
    if obj is not None:
        offset = [float(v) for v in obj.get("s2c_offset", offset)]
        scan["path"] = obj.get("s2c_source", "")
        scan["format"] = obj.get("s2c_format", "")
    scan["offset"] = offset
    for o, fo in zip(rep["objects"], job.result.objects):
        o["position_file"] = [round(float(a + b), 5) for a, b in zip(fo.position, offset)]
        m = np.array(fo.matrix, dtype=np.float64)
        m[:3, 3] += offset
        o["matrix_file"] = np.round(m, 6).tolist()
    for c, cl in zip(rep["unidentified"], job.result.unidentified):
        c["center_file"] = [round(float(a + b), 5) for a, b in zip(cl.center, offset)]
    for i, o in enumerate(job.objects or []):
        if i < len(rep["objects"]):
            rep["objects"][i]["blender_object"] = o.name
    rep["timings_s"].update({f"blender_{k}": round(v, 4) for k, v in job.timings.items()})
    return _json_safe({"format": "scan_to_cad.report/1", "scan": scan,
                       "collection": job.collection.name if job.collection is not None else f"{job.scan_name} CAD",
                       **rep})


def reconstruct_scene(obj, settings: ReconstructSettings | None = None, models=None,
                      progress: Progress = None, cancel=None, context=None, model_paths=None,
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


class MainThreadEvaluate:
    """evaluate() for a worker thread: each call is queued and answered by `pump()`
    on the main thread (templates are evaluated with bpy, which is main-thread only)."""

    def __init__(self, cancelled: threading.Event):
        self.requests: queue.Queue = queue.Queue()
        self.cancelled = cancelled

    def __call__(self, class_name, params):
        box: dict = {}
        done = threading.Event()
        self.requests.put((class_name, np.array(params, dtype=np.float64), box, done))
        while not done.wait(0.05):
            if self.cancelled.is_set():
                raise Cancelled()
        if "error" in box:
            raise box["error"]
        return box["value"]

    def pump(self, evaluator, budget_s: float = 0.03) -> int:
        """Answer queued requests for up to budget_s seconds (main thread); returns how many."""
        t_end = time.perf_counter() + budget_s
        n = 0
        while True:
            left = t_end - time.perf_counter()
            if left <= 0:
                return n
            try:
                class_name, params, box, done = self.requests.get(timeout=left)
            except queue.Empty:
                return n
            try:
                box["value"] = evaluator(class_name, params)
            except BaseException as exc:  # handed to the worker, which raises it
                box["error"] = exc
            done.set()
            n += 1


class ReconstructWorker:
    """Runs compute_reconstruction in a thread; the caller pumps evaluations on the
    main thread and reads progress. Used by the modal operator (and its test)."""

    def __init__(self, job: ReconstructJob):
        self.job = job
        self.cancelled = threading.Event()
        self.evaluate = MainThreadEvaluate(self.cancelled)
        self.fraction, self.text = 0.0, "Starting"
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="scan_to_cad reconstruct", daemon=True)

    def _progress(self, fraction, text):
        self.fraction, self.text = fraction, text

    def _run(self):
        try:
            compute_reconstruction(self.job, self.evaluate, self._progress, self.cancelled.is_set)
        except BaseException as exc:
            self.error = exc

    def start(self):
        self.thread.start()
        return self

    def cancel(self):
        self.cancelled.set()

    @property
    def done(self) -> bool:
        return not self.thread.is_alive()

    def pump(self, evaluator, budget_s: float = 0.03) -> int:
        return self.evaluate.pump(evaluator, budget_s)

    def wait(self, evaluator, timeout: float | None = None) -> None:
        """Pump until the worker ends (for scripts and tests without an event loop)."""
        t_end = None if timeout is None else time.perf_counter() + timeout
        while not self.done:
            self.pump(evaluator, 0.05)
            if t_end is not None and time.perf_counter() > t_end:
                raise ScanToCADError("The reconstruction did not finish in time.")
        self.thread.join()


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
    progress: Progress = None,
    cancel: Callable[[], bool] | None = None,
    evaluate_factory=None,
) -> dict:
    """Write a labelled object data set (docs/DESIGN.md, "Data set files") into out_dir;
    returns its manifest.

    `classes`: "all", a model ("furniture", "robot"), a group ("chairs"), comma-separated
    class names, or a list of names; `count` samples per class. Everything is checked
    before anything is written. A folder that already holds a data set is refused unless
    `overwrite` (then its old shards and manifest are deleted first). On failure or cancel
    the shards written so far are deleted, so a folder never holds half a data set.
    workers <= 1 evaluates the templates in this process (with `evaluate_factory()`, by
    default a templates.Evaluator); more workers are spawned processes that load the
    templates themselves (where they cannot start, see workers_can_start, it runs in
    this process and says so through `progress`). Does not touch the user's scenes.
    """
    from ..addon import datagen, scanner
    from ..addon.registry import load_registry
    from . import templates

    reg = load_registry()
    for name, value, low in (("count", count, 1), ("points", n_points, 1), ("workers", workers, 1),
                             ("shard size", shard_size, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ScanToCADError(f"The {name} must be a whole number >= {low}, got {value!r}.")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ScanToCADError(f"The seed must be a whole number >= 0, got {seed!r}.")
    if mode not in datagen.MODES:
        raise ScanToCADError(f"Unknown generation mode '{mode}'; choose one of {', '.join(datagen.MODES)}.")
    scanner.get_sensor(sensor)
    selected = datagen.resolve_classes(classes, reg)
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

    def old_files() -> list[str]:
        if not os.path.isdir(out_dir):
            return []
        return sorted(os.path.join(out_dir, f) for f in os.listdir(out_dir)
                      if f == "manifest.json" or (f.startswith("shard_") and (f.endswith(".npz")
                                                                               or f.endswith(".npz.tmp"))))

    existing = old_files()
    if existing and not overwrite:
        raise ScanToCADError(f"The folder '{out_dir}' already holds a data set; choose another folder "
                             "or allow overwriting it (--overwrite).")
    if os.path.isdir(out_dir) and not os.access(out_dir, os.W_OK):
        raise ScanToCADError(f"Cannot write to folder '{out_dir}'.")
    for path in existing:
        try:
            os.remove(path)
        except OSError as exc:
            raise ScanToCADError(f"Cannot remove the old data set file '{path}': {exc.strerror or exc}.") from exc
    if workers > 1 and evaluate_factory is None and not workers_can_start():
        workers = 1
        if progress is not None:
            progress(0.0, "Worker processes need the scan_to_cad package outside Blender "
                          "(python -m scan_to_cad from the repository); running in this process")
    if evaluate_factory is None:
        # In-process: the class itself. Spawned workers: its import name (works under the
        # package name this add-on was loaded as).
        evaluate_factory = templates.Evaluator if workers <= 1 else f"{templates.__name__}:Evaluator"
    try:
        return datagen.generate_dataset(selected, count, out_dir, seed=seed, mode=mode, n_points=n_points,
                                        workers=workers, shard_size=shard_size,
                                        evaluate_factory=evaluate_factory, sensor=sensor,
                                        progress=progress, cancel=cancel, registry=reg)
    except BaseException:
        for path in old_files():  # no half data set left behind
            try:
                os.remove(path)
            except OSError:
                pass
        raise
