"""File > Import, drag and drop, and the operator behind the sidebar button: one or several
files, with their unit, up axis and an optional voxel decimation (addon.import_options).

From the UI, files of MODAL_MIN_BYTES or more (together) are imported by ImportRun: each file
read in a worker thread (operators/worker.py), its object made on the main thread, with the
progress bar and status text, Esc cancelling (nothing added). Smaller files, scripts and
background mode import synchronously in execute()."""
from __future__ import annotations

import os

import bpy
from bpy.props import BoolProperty, CollectionProperty, EnumProperty, FloatProperty, StringProperty
from bpy_extras.io_utils import ImportHelper

from ..addon.errors import Cancelled, ScanToCADError
from ..addon.import_options import UP_AXES
from ..addon.io_scan import SUPPORTED_EXTENSIONS, UNITS
from . import bridge, jobs, preferences
from .worker import Worker

FILTER_GLOB = ";".join(f"*{ext}" for ext in SUPPORTED_EXTENSIONS)
MENU_LABEL = "Point Cloud Scan (.ply/.pcd/.xyz/.pts/.txt/.las/.laz/.e57)"
#: From the UI, files this big (together) are read in a worker thread: about 1M binary points,
#: 0.5M text ones, which take a second or more to read.
MODAL_MIN_BYTES = 16 << 20
#: What one imported file makes (its object, mesh, material, the shared node group): Esc removes them.
_IMPORT_KINDS = ("objects", "meshes", "materials", "node_groups")


class SCAN2CAD_OT_import_scan(bpy.types.Operator, ImportHelper):
    """Import a scanned point cloud as one coloured point object"""

    bl_idname = "scan_to_cad.import_scan"
    bl_label = "Import Scan"
    bl_options = {"REGISTER", "UNDO", "PRESET"}

    filter_glob: StringProperty(default=FILTER_GLOB, options={"HIDDEN"})
    directory: StringProperty(subtype="DIR_PATH", options={"HIDDEN", "SKIP_SAVE"})
    files: CollectionProperty(type=bpy.types.OperatorFileListElement, options={"HIDDEN", "SKIP_SAVE"})
    point_radius: FloatProperty(
        name="Point Radius", description="Display and render radius of each point",
        default=0.005, min=0.0001, soft_max=0.1, unit="LENGTH",
    )

    unit: EnumProperty(
        name="Unit", description="Length unit of the file's coordinates; the scan is scaled to metres",
        items=[(u, u, f"The file's coordinates are in {u}") for u in UNITS], default="m",
    )
    up_axis: EnumProperty(
        name="Up Axis", default="auto",
        items=[(a, a.upper() if a != "auto" else "Auto",
                "The file's own up axis where its format has one (E57), else the reconstruction's guess"
                if a == "auto" else f"The file's {a} axis points up: the scan is turned to stand on Blender's floor")
               for a in UP_AXES],
        description="Which of the file's axes points up")
    voxel_size: FloatProperty(
        name="Decimate (Voxel)", default=0.0, min=0.0, soft_max=0.05, unit="LENGTH", precision=3,
        description="Keep one point per cube of this size, for big clouds (0: every point)")
    in_background: BoolProperty(  # set by invoke: the file browser's execute may read in a worker thread
        name="In Background", default=False, options={"HIDDEN", "SKIP_SAVE"},
        description="Read big files in a worker thread with a progress bar (Esc cancels)")

    def _take_defaults(self, context) -> None:
        """The preferences' defaults for the options the caller did not set (invoke: shown in
        the file browser; execute: scripts and background mode, where invoke is not called)."""
        prefs = preferences.get(context)
        for option, pref in preferences.IMPORT_DEFAULTS.items():
            if not self.properties.is_property_set(option):
                setattr(self, option, getattr(prefs, pref))

    def invoke(self, context, event):
        self._take_defaults(context)
        self.in_background = not bpy.app.background and context.window is not None
        if self.filepath or (self.directory and len(self.files)):  # drag and drop: the paths are set
            return self.execute(context)
        return ImportHelper.invoke(self, context, event)

    def paths(self) -> list[str]:
        """The chosen files (the file browser's `files` in `directory`), else `filepath`."""
        names = [f.name for f in self.files if f.name]
        if names and self.directory:
            return [os.path.join(self.directory, n) for n in names]
        return [self.filepath] if self.filepath else []

    def options(self) -> dict:
        """The read options of jobs.read_scan_file."""
        return {"unit": self.unit, "up_axis": self.up_axis, "voxel_size": self.voxel_size}

    def execute(self, context):
        self._take_defaults(context)
        paths = self.paths()
        if not paths:
            self.report({"ERROR"}, "No scan file chosen.")
            return {"CANCELLED"}
        modal = self.in_background and context.window is not None and not bpy.app.background
        self.in_background = False  # the redo panel runs execute again: synchronously
        if modal and wants_worker(paths):
            self._run = ImportRun(paths, self.options(), self.point_radius, self.report).start(context)
            context.window_manager.modal_handler_add(self)
            return {"RUNNING_MODAL"}
        done, errors = 0, []
        for path in paths:  # a bad file leaves no trace; the others are imported
            try:
                with bridge.ui_progress(context, os.path.basename(path)) as progress:
                    obj = jobs.import_scan(path, context=context, progress=progress, radius=self.point_radius,
                                           unit=self.unit, up_axis=self.up_axis, voxel_size=self.voxel_size)
            except ScanToCADError as exc:
                errors.append(str(exc))
                continue
            done += 1
            self.report({"INFO"}, import_message(obj, path))
        for e in errors:  # an error once some were imported is a warning: the import did happen
            self.report({"WARNING"} if done else {"ERROR"}, e)
        return {"FINISHED"} if done else {"CANCELLED"}

    def modal(self, context, event):
        if event.type == "Z" and (event.ctrl or event.oskey):
            return {"RUNNING_MODAL"}  # no undo while running: it would free the objects made so far
        if event.type == "ESC" and event.value == "PRESS":
            self._run.cancel(context)
        elif event.type != "TIMER":
            return {"PASS_THROUGH"}  # the UI stays usable while the worker reads
        state = self._run.step(context)
        return {"PASS_THROUGH"} if state == "RUNNING" else {state}

    def cancel(self, context):  # Blender closes the window / loads a file while running
        self._run.abort(context)


def wants_worker(paths) -> bool:
    """Whether files this big are read in a worker thread (from the UI)."""
    return sum(os.path.getsize(p) for p in paths if os.path.isfile(p)) >= MODAL_MIN_BYTES


class ImportWorker(Worker):
    """jobs.read_scan_file (bpy-free) in a thread; Esc is honoured at the reader's next
    progress call (each block of a text body, between the read, its checks and the decimation)."""

    name = "scan_to_cad import"

    def __init__(self, path: str, options: dict):
        super().__init__()
        self.path, self.options = path, options
        self.text = f"Reading {os.path.basename(path)}"
        self.result = None  # (ScanData, points in the file) once done without error

    def _checked(self, fraction: float, text: str) -> None:
        if self.cancelled.is_set():
            raise Cancelled()
        self._progress(fraction, text)

    def run(self) -> None:
        self.result = jobs.read_scan_file(self.path, self._checked, **self.options)


class ImportRun:
    """One interactive import of one or several files: each read in an ImportWorker, its object
    made on the main thread at the next timer step; the progress bar and status text; Esc
    removes what this run made. The reports are the synchronous execute()'s.

    The modal operator feeds it its events; tests drive the same object with step()."""

    READ_SHARE = 0.9  # of each file's progress bar: the read; the rest: making the object

    def __init__(self, paths, options: dict, radius: float = 0.005, report=None):
        self.paths, self.options, self.radius = list(paths), dict(options), radius
        self.report = report or (lambda kind, text: None)
        self.index, self.worker, self.timer = 0, None, None
        self.made: set = set()   # pointers of the data-blocks this run added, for Esc
        self.objects: list = []  # the scan objects, in file order
        self.errors: list[str] = []
        self.announced = False   # the status says "Making the object" before the step that blocks
        self.state = "NEW"

    def start(self, context, interval: float = 0.05):
        wm = context.window_manager
        if context.window is not None:
            self.timer = wm.event_timer_add(interval, window=context.window)
        wm.progress_begin(0, 100)
        self.worker = ImportWorker(self.paths[0], self.options).start()
        self.state = "RUNNING"
        self._show(context)
        return self

    @property
    def fraction(self) -> float:
        """The whole run's progress, 0..1."""
        share = self.READ_SHARE * self.worker.fraction if self.worker is not None else 0.0
        return min(1.0, (self.index + share) / len(self.paths))

    def _show(self, context, text: str | None = None) -> None:
        context.window_manager.progress_update(int(100 * self.fraction))
        if context.workspace is not None:
            many = f" (file {self.index + 1} of {len(self.paths)})" if len(self.paths) > 1 else ""
            text = text or f"{self.worker.text}, {self.worker.seconds:.0f} s"  # moves where the bar cannot (LAS, E57)
            context.workspace.status_text_set(f"Scan to CAD: {text}{many}  (Esc to cancel)")

    def cancel(self, context) -> None:
        """Esc: the run ends at its next step with nothing added; the worker stops at its next check."""
        self.worker.cancel()

    def step(self, context) -> str:
        """One timer tick: progress, or the read file's object made and the next file started;
        returns "RUNNING", "FINISHED" or "CANCELLED"."""
        if self.state != "RUNNING":
            return self.state
        w = self.worker
        if w.cancelled.is_set():
            return self._stop(context, "Import cancelled; nothing was added.")
        if not w.done:
            self._show(context)
            return "RUNNING"
        if w.error is None and not self.announced:  # shown before the (blocking) step that makes it
            self.announced = True
            self._show(context, f"Making the object of {w.result[0].n_points:,} points")
            return "RUNNING"
        self._add(context, w)
        self.index += 1
        if self.index < len(self.paths):
            self.worker, self.announced = ImportWorker(self.paths[self.index], self.options).start(), False
            self._show(context)
            return "RUNNING"
        self._end(context)
        for e in self.errors:  # as execute(): a warning once some file was imported
            self.report({"WARNING"} if self.objects else {"ERROR"}, e)
        self.state = "FINISHED" if self.objects else "CANCELLED"
        return self.state

    def _add(self, context, worker) -> None:
        error = worker.error
        if error is None:
            guard = jobs.DataGuard(_IMPORT_KINDS)
            try:
                obj = jobs.add_scan_object(*worker.result, worker.path, context=context, radius=self.radius,
                                           up_axis=self.options["up_axis"], voxel_size=self.options["voxel_size"])
            except Exception as exc:  # noqa: BLE001 - never half an object left behind
                guard.rollback()
                error = exc
            else:
                self.made |= {i.as_pointer() for i in guard.new_ids()}
                self.objects.append(obj)
                self.report({"INFO"}, import_message(obj, worker.path))
        worker.result = None  # the points are in Blender now; free the copy
        if error is not None:
            self.errors.append(str(error) if isinstance(error, ScanToCADError)
                               else f"'{os.path.basename(worker.path)}' could not be imported: {error!r}")

    def _end(self, context) -> None:
        wm = context.window_manager
        if self.timer is not None:
            wm.event_timer_remove(self.timer)
            self.timer = None
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)

    def _stop(self, context, message: str | None) -> str:
        """Cancelled: what this run made is removed; the worker, told to stop, ends by itself."""
        self._end(context)
        for kinds in (_IMPORT_KINDS[:-1], _IMPORT_KINDS[-1:]):  # the node group last, where nothing else uses it
            doomed = [i for k in kinds for i in getattr(bpy.data, k)  # looked up: the user may have deleted some
                      if i.as_pointer() in self.made and (k != "node_groups" or i.users == 0)]
            if doomed:
                bpy.data.batch_remove(doomed)
        self.made, self.objects = set(), []
        if message:
            self.report({"INFO"}, message)
        self.state = "CANCELLED"
        return self.state

    def abort(self, context) -> None:
        """Blender ended the operator (window closed, file loaded): stop, remove what was made."""
        if self.state == "RUNNING":
            self.worker.cancel()
            self._stop(context, None)


def import_message(obj, path: str) -> str:
    n = len(obj.data.vertices)
    msg = f"Imported {n} points from {os.path.basename(path)}"
    if "s2c_decimation" in obj:
        voxel, total = obj["s2c_decimation"]
        msg += f" (one per {voxel * 1000:g} mm voxel of {int(total)})"
    dropped = obj.get("s2c_invalid_dropped", 0)
    if dropped:
        msg += f"; dropped {dropped} points with NaN/infinite coordinates"
    return msg


class SCAN2CAD_FH_scan(bpy.types.FileHandler):
    """Drop a scan file on the 3D viewport to import it."""

    bl_idname = "SCAN2CAD_FH_scan"
    bl_label = "Scan to CAD scan"
    bl_import_operator = "scan_to_cad.import_scan"
    bl_file_extensions = ";".join(SUPPORTED_EXTENSIONS)

    @classmethod
    def poll_drop(cls, context):
        return context.area is not None and context.area.type == "VIEW_3D"


def _menu_import(self, context):
    self.layout.operator(SCAN2CAD_OT_import_scan.bl_idname, text=MENU_LABEL)


def register_extra() -> None:
    bpy.types.TOPBAR_MT_file_import.append(_menu_import)


def unregister_extra() -> None:
    bpy.types.TOPBAR_MT_file_import.remove(_menu_import)


CLASSES = [SCAN2CAD_OT_import_scan, SCAN2CAD_FH_scan]
