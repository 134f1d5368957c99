""""Generate Training Data": the sidebar panel and the operator that writes a labelled
object data set (jobs.generate_training_data) from the template library.

Run from the UI (invoke) the operator is modal: the samples are made in a background
thread while Blender stays responsive, with a progress bar and status text; Esc cancels.
bpy is not thread-safe, so the thread never calls it: every template evaluation it
needs is queued and run on the main thread by the modal timer (GenerationRunner.pump,
the main-thread queue of operators/worker.py that Reconstruct Scene uses too).
Called as ``bpy.ops.scan_to_cad.generate_training_data(...)`` (EXEC) it runs
synchronously in this process, which is what scripts and the tests use.
"""
from __future__ import annotations

import os
import time

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty

from ..addon.errors import Cancelled, ScanToCADError
from . import bridge, jobs, worker
from .panels import SidebarChild

MODE_ITEMS = [
    ("mixed", "Mixed", "40% as-scanned, 60% whole-surface clouds (the paper's training mix)"),
    ("as-scanned", "As Scanned", "Ray-cast virtual depth sensors: occlusion, range noise, outliers"),
    ("hpr", "Hidden Point Removal", "The paper's as-scanned variant: hidden point removal from 1-3 cameras"),
    ("full", "Full Surface", "Uniform samples of the whole template surface"),
    ("fused", "Fused Mesh", "Three Kinect views integrated in a TSDF volume, the fused mesh's vertices"),
]
REALISM_ITEMS = [
    ("quantise", "Depth Steps", "Kinect v1 disparity steps: depth quantised, coarser with range"),
    ("flying", "Flying Pixels", "Mixed depths beside depth edges, between the object and what is behind"),
    ("dropout", "Dark/Glossy Dropouts", "Hits lost on dark parts (more with range) and glossy ones"),
]
COORDS_ITEMS = [
    ("template", "Template", "Clouds in template space (z up, floor at z = 0)"),
    ("camera", "Camera", "Single frames in the camera's own axes (x right, y down, z forward)"),
]
SENSOR_ITEMS = [
    ("kinect", "Kinect", "640x480 depth camera, 57 degrees, noise 1.5 mm at 1 m to 10 mm at 3 m"),
    ("laser", "Laser Scanner", "Terrestrial laser scanner, 0.1 degree steps, ~2.5 mm noise"),
]


def _class_items() -> list[tuple[str, str, str]]:
    """all / the models / the groups / each class, from the template registry."""
    items = [("all", "All Classes", "Every class of the template library")]
    try:
        from ..addon.registry import load_registry

        reg = load_registry()
    except ScanToCADError:
        return items
    for model in ("furniture", "robot"):
        try:
            n = len(reg.subset(model))
        except ScanToCADError:
            continue
        items.append((model, model.capitalize(), f"The {n} classes of the {model} model"))
    for group in reg.groups:
        if group not in ("furniture", "robot"):
            n = sum(c.group == group for c in reg.classes)
            items.append((group, group.capitalize(), f"The {n} classes of group {group}"))
    for c in reg.classes:
        if c.name not in {i[0] for i in items}:
            items.append((c.name, c.name.replace("_", " "), f"Only {c.name} ({c.group})"))
    return items


CLASS_ITEMS = _class_items()


class _DatagenSettings:
    """The settings, shared by the operator and the panel's property group."""

    classes: EnumProperty(name="Classes", description="Template classes to generate samples of",
                          items=CLASS_ITEMS, default="all")
    count: IntProperty(name="Count per Class", description="Samples per class", default=100, min=1,
                       soft_max=100000)
    mode: EnumProperty(name="Mode", description="How the clouds are sampled", items=MODE_ITEMS,
                       default="mixed")
    points: IntProperty(name="Points", description="Points per sample", default=4096, min=64, max=1 << 20,
                        soft_max=65536)
    sensor: EnumProperty(name="Sensor", description="Virtual sensor for as-scanned samples",
                         items=SENSOR_ITEMS, default="kinect")
    directory: StringProperty(name="Output Folder",
                              description="Folder for shard_*.npz and manifest.json "
                                          "('//' = next to the .blend file)",
                              default="//training_data", subtype="DIR_PATH",
                              options={"PATH_SUPPORTS_BLEND_RELATIVE"})
    seed: IntProperty(name="Seed", description="Same seed and settings give the same files", default=0,
                      min=0)
    shard_size: IntProperty(name="Shard Size", description="Samples per shard file", default=256, min=1)
    overwrite: BoolProperty(name="Overwrite", description="Replace a data set already in the folder",
                            default=False)
    variation: FloatProperty(name="Variation", description="Share of chairs and tables varied beyond their "
                             "template (arms, upholstery, swivel bases, rails, things on them), labelled "
                             "as the template", default=0.0, min=0.0, max=1.0, subtype="FACTOR")
    realism: EnumProperty(name="Sensor Realism", description="Kinect v1 effects of the as-scanned frames",
                          items=REALISM_ITEMS, options={"ENUM_FLAG"}, default=set())
    coords: EnumProperty(name="Coordinates", description="Where the clouds are expressed", items=COORDS_ITEMS,
                         default="template")


SETTING_NAMES = tuple(_DatagenSettings.__annotations__)  # in their declaration order


def output_folder(directory: str) -> str:
    """The absolute output folder for a (possibly blend-relative '//') path."""
    directory = (directory or "").strip()
    if not directory:
        raise ScanToCADError("Choose an output folder.")
    if directory.startswith("//") and not bpy.data.filepath:
        raise ScanToCADError("Save the .blend file first, or choose an absolute output folder "
                             f"(the folder '{directory}' is relative to the .blend file).")
    return os.path.abspath(bpy.path.abspath(directory))


def job_arguments(settings) -> dict:
    """jobs.generate_training_data keyword arguments from the operator's or panel's settings."""
    return {"out_dir": output_folder(settings.directory), "classes": settings.classes,
            "count": int(settings.count), "seed": int(settings.seed), "mode": settings.mode,
            "n_points": int(settings.points), "sensor": settings.sensor,
            "shard_size": int(settings.shard_size), "overwrite": bool(settings.overwrite),
            "variation": float(settings.variation), "realism": tuple(sorted(settings.realism)),
            "coords": settings.coords}


class GenerationRunner(worker.Worker):
    """jobs.generate_training_data in a background thread (worker.Worker); bpy work stays
    on the main thread.

    start() launches the thread; the main thread calls pump() repeatedly (the modal
    operator's timer does), which runs the template evaluations the thread asks for with
    this runner's own Evaluator. `fraction`/`text` follow the job's progress; `finished`
    turns True when the thread has ended, then `manifest` or `error` (a ScanToCADError,
    Cancelled included) is set. close() must be called on the main thread at the end
    (frees the evaluator's objects).
    """

    name = "scan2cad-datagen"

    def __init__(self, **job_kwargs):
        super().__init__()
        self.job_kwargs = dict(job_kwargs, workers=1)
        self.manifest = None
        self.evaluator = None
        self.total = 0

    def run(self) -> None:
        self.manifest = jobs.generate_training_data(
            progress=self._progress, cancel=self.cancelled.is_set,
            evaluate_factory=lambda: self.evaluate, **self.job_kwargs)

    def start(self):
        from .templates import Evaluator

        from ..addon.datagen import resolve_classes

        try:
            self.total = len(resolve_classes(self.job_kwargs.get("classes", "all"))) * int(self.job_kwargs["count"])
        except (ScanToCADError, KeyError, TypeError, ValueError):
            self.total = 0  # the job itself reports the problem
        self.evaluator = Evaluator()
        return super().start()

    @property
    def finished(self) -> bool:
        return self.done

    @property
    def served(self) -> int:
        """Template evaluations run = samples started (one each)."""
        return self.evaluate.served

    def pump(self, budget_s: float = 0.03, limit: int | None = None) -> int:
        """Run queued template evaluations for up to budget_s seconds (at most `limit`
        of them); returns how many."""
        return super().pump(self.evaluator, budget_s, limit)

    @property
    def status(self) -> tuple[float, str]:
        """(fraction, text) for a progress bar: per sample, finer than the job's per-shard steps."""
        if self.total and not self.finished:
            done = max(self.served - 1, 0)  # the last one asked for is still being scanned
            return max(self.fraction, done / self.total), f"{done}/{self.total} samples"
        return self.fraction, self.text

    def wait(self, timeout: float = 30.0) -> None:
        """Pump until the thread has ended (after cancel(), or to finish synchronously)."""
        end = time.perf_counter() + timeout
        while not self.finished and time.perf_counter() < end:
            self.pump(0.05)
        if self.thread is not None:
            self.thread.join(max(0.0, end - time.perf_counter()))

    def close(self) -> None:
        if self.thread is not None and self.thread.is_alive():
            self.cancel()
            self.wait()
        if self.evaluator is not None:
            self.evaluator.close()
            self.evaluator = None


def summary(manifest: dict, out_dir: str, seconds: float) -> str:
    n = manifest["count"]
    rate = f" ({n / seconds:.1f} samples/s)" if seconds > 0 else ""
    return (f"Wrote {n} {manifest['settings']['mode']} samples of {len(manifest['classes'])} classes "
            f"in {len(manifest['shards'])} shards to {out_dir} in {seconds:.1f} s{rate}")


class SCAN2CAD_OT_generate_training_data(_DatagenSettings, bpy.types.Operator):
    """Write labelled point clouds of the templates (random parameters, virtual scans) as a training data set"""

    bl_idname = "scan_to_cad.generate_training_data"
    bl_label = "Generate Training Data"
    bl_options = {"REGISTER"}

    _runner = None  # GenerationRunner while modal
    _timer = None

    def execute(self, context):
        """Synchronous, in this process (scripts, batch mode, tests)."""
        t0 = time.perf_counter()
        try:
            kwargs = job_arguments(self)
            with bridge.ui_progress(context, "Generate Training Data") as progress:
                manifest = jobs.generate_training_data(workers=1, progress=progress, **kwargs)
        except ScanToCADError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, summary(manifest, kwargs["out_dir"], time.perf_counter() - t0))
        return {"FINISHED"}

    def invoke(self, context, event):
        """From the UI: modal, in a background thread, with a progress bar; Esc cancels."""
        if context.window is None or bpy.app.background:
            return self.execute(context)
        try:
            kwargs = job_arguments(self)
        except ScanToCADError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self._runner = GenerationRunner(**kwargs)
        self._runner.start()
        wm = context.window_manager
        wm.progress_begin(0, 100)
        context.workspace.status_text_set("Generate Training Data: starting (Esc to cancel)")
        self._timer = wm.event_timer_add(0.02, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        runner = self._runner
        if event.type == "ESC" and event.value == "PRESS":
            runner.cancel()
            context.workspace.status_text_set("Generate Training Data: cancelling")
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        runner.pump(0.03)
        fraction, text = runner.status
        context.window_manager.progress_update(int(fraction * 100))
        if not runner.cancelled.is_set():
            context.workspace.status_text_set(f"Generate Training Data: {text} (Esc to cancel)")
        if not runner.finished:
            return {"RUNNING_MODAL"}
        return self._finish(context)

    def _finish(self, context):
        runner = self._runner
        self._cleanup(context)
        if runner.error is not None:
            if isinstance(runner.error, Cancelled):
                self.report({"WARNING"}, "Training data generation cancelled; no data set was written.")
            elif isinstance(runner.error, ScanToCADError):
                self.report({"ERROR"}, str(runner.error))
            else:
                self.report({"ERROR"}, f"Training data generation failed: {runner.error!r}")
            return {"CANCELLED"}
        self.report({"INFO"}, summary(runner.manifest, runner.job_kwargs["out_dir"], runner.seconds))
        return {"FINISHED"}

    def _cleanup(self, context):
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        if self._runner is not None:
            self._runner.close()
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)

    def cancel(self, context):
        """Blender ends the modal operator (file loaded, window closed): stop the thread."""
        if self._runner is not None:
            self._runner.cancel()
        self._cleanup(context)


class SCAN2CAD_PG_datagen(_DatagenSettings, bpy.types.PropertyGroup):
    """The sidebar's training data settings (Scene.scan2cad_datagen)."""


class SCAN2CAD_PT_datagen(SidebarChild, bpy.types.Panel):
    bl_idname = "SCAN2CAD_PT_datagen"
    bl_label = "Training Data"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        settings = getattr(context.scene, "scan2cad_datagen", None)
        if settings is None:
            return
        layout.use_property_split = True
        layout.use_property_decorate = False
        col = layout.column()
        col.prop(settings, "classes")
        col.prop(settings, "count")
        col.prop(settings, "mode")
        sub = col.column()
        sub.active = settings.mode != "full"
        sub.prop(settings, "sensor")
        col.prop(settings, "points")
        col.prop(settings, "variation")
        sub = col.column()
        sub.active = settings.mode in ("as-scanned", "mixed") and settings.sensor == "kinect"
        sub.prop(settings, "realism")
        col.prop(settings, "coords")
        col.prop(settings, "seed")
        col.prop(settings, "directory")
        col.prop(settings, "overwrite")
        op = layout.operator(SCAN2CAD_OT_generate_training_data.bl_idname, icon="POINTCLOUD_DATA")
        for name in SETTING_NAMES:
            setattr(op, name, getattr(settings, name))


def register_extra() -> None:
    bpy.types.Scene.scan2cad_datagen = bpy.props.PointerProperty(type=SCAN2CAD_PG_datagen)


def unregister_extra() -> None:
    del bpy.types.Scene.scan2cad_datagen


CLASSES = [SCAN2CAD_PG_datagen, SCAN2CAD_OT_generate_training_data, SCAN2CAD_PT_datagen]
