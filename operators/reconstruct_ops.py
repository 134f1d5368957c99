"""Reconstruct Scene in Blender: the operator (modal with a worker thread when run from
the UI, synchronous from scripts and in background mode), the sidebar panels (settings,
results list, deviation colour map). The properties they show are operators/properties.py.

Both paths call the job in operators/jobs.py: ``execute`` runs
``jobs.reconstruct_scene``; ``invoke`` runs the same three phases
(prepare -> compute in a thread -> apply), with the template evaluations the
core asks for answered on the main thread from the modal timer.
"""
from __future__ import annotations

import bpy
from bpy.props import BoolProperty, FloatProperty, StringProperty

from ..addon.errors import Cancelled, ScanToCADError
from . import jobs, preferences
from .panels import SidebarChild
from .properties import (SETTING_NAMES, build_settings, ensure_properties,  # noqa: F401 (re-exported)
                         remove_properties, settings_properties)


def panel_scan(context):
    """The scan the sidebar works on: the active scan, or the scan of the active fitted object."""
    obj = context.active_object
    if jobs.is_scan(obj):
        return obj
    if obj is not None and "s2c_scan" in obj:
        scan = bpy.data.objects.get(obj["s2c_scan"])
        if jobs.is_scan(scan):
            return scan
    return None


def operator_scan(name: str, context):
    """The object named `name` (an operator's hidden scan argument), or the sidebar's scan when empty."""
    if name:
        obj = bpy.data.objects.get(name)
        if obj is None:
            raise ScanToCADError(f"There is no object '{name}'.")
        return obj
    return panel_scan(context)


def report_run(report, job) -> None:
    """The run's summary and each of its messages (what the CLI prints as notes) as reports."""
    report({"INFO"}, jobs.summary(job))
    for message in job.result.messages:
        report({"WARNING"}, message)


# ---------------------------------------------------------------- operators
class SCAN2CAD_OT_reconstruct(bpy.types.Operator):
    """Segment the selected scan, identify the objects, fit parametric templates and colour the deviations"""

    bl_idname = "scan_to_cad.reconstruct"
    bl_label = "Reconstruct Scene"
    bl_options = {"REGISTER", "UNDO"}

    __annotations__ = {
        **settings_properties(),
        "scan": StringProperty(name="Scan", default="", options={"SKIP_SAVE"},
                               description="Scan object name (default: the active scan)"),
    }

    _running = False  # one modal run at a time

    @classmethod
    def poll(cls, context):
        if cls._running:
            cls.poll_message_set("A reconstruction is already running")
            return False
        if panel_scan(context) is None:
            cls.poll_message_set("Select a scan imported with Scan to CAD")
            return False
        return True

    def _scan(self, context):
        return operator_scan(self.scan, context) or context.active_object

    def _prepare(self, context):
        return jobs.prepare_reconstruction(self._scan(context), build_settings(self),
                                           model_paths=preferences.model_paths(self.model_file, context),
                                           deviation_range=self.deviation_range)

    # Synchronous path: scripts, background mode, redo panel.
    def execute(self, context):
        preferences.take_reconstruct_defaults(self, context)  # for the options a script did not set
        try:
            scan = self._scan(context)
            job = jobs.reconstruct_scene(scan, build_settings(self), context=context,
                                         model_paths=preferences.model_paths(self.model_file, context),
                                         deviation_range=self.deviation_range)
        except ScanToCADError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        report_run(self.report, job)
        return {"FINISHED"}

    # Interactive path: worker thread + modal timer (ModalRun does the work).
    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        preferences.take_reconstruct_defaults(self, context)
        try:
            job = self._prepare(context)
        except ScanToCADError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self._run = ModalRun(job, self.report).start(context)
        type(self)._running = True
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "Z" and (event.ctrl or event.oskey):
            return {"RUNNING_MODAL"}  # no undo while running: it would free the data the run uses
        if event.type == "ESC" and event.value == "PRESS":
            self._run.cancel(context)
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}  # the UI stays usable while the worker runs
        state = self._run.step(context)
        if state == "RUNNING":
            return {"PASS_THROUGH"}
        type(self)._running = False
        return {state}

    def cancel(self, context):  # Blender closes the window / loads a file while running
        self._run.abort(context)
        type(self)._running = False


class ModalRun:
    """One interactive reconstruction: the core in a worker thread, the template
    evaluations it asks for answered on the main thread at each timer step, the
    progress bar and status text, Esc; then apply (or roll back) on the main thread.

    The modal operator feeds it its events; tests drive the same object with step()."""

    def __init__(self, job, report=None):
        self.job, self.report = job, report or (lambda kind, text: None)
        self.guard = self.evaluator = self.worker = self.timer = None
        self.state = "NEW"

    def start(self, context, interval: float = 0.02):
        from .templates import Evaluator

        self.guard = jobs.DataGuard(jobs.DataGuard.TEMPLATE_KINDS)
        self.evaluator = Evaluator(self.job.registry)
        self.worker = jobs.ReconstructWorker(self.job).start()
        wm = context.window_manager
        if context.window is not None:
            self.timer = wm.event_timer_add(interval, window=context.window)
        wm.progress_begin(0, 100)
        self._status(context, "Starting")
        self.state = "RUNNING"
        return self

    def _status(self, context, text):
        if context.workspace is not None:
            context.workspace.status_text_set(f"Scan to CAD: {text}  (Esc to cancel)" if text else None)

    def cancel(self, context):
        """Esc: ask the worker to stop; the next steps finish the run with nothing made."""
        self.worker.cancel()
        self._status(context, "Cancelling")

    def step(self, context, budget_s: float = 0.03) -> str:
        """One timer tick: answer evaluations for up to budget_s, update the progress;
        returns "RUNNING", "FINISHED" or "CANCELLED"."""
        if self.state != "RUNNING":
            return self.state
        self.worker.pump(self.evaluator, budget_s)
        context.window_manager.progress_update(int(100 * self.worker.fraction))
        self._status(context, self.worker.text)
        if not self.worker.done:
            return "RUNNING"
        return self._finish(context)

    def _end(self, context):
        wm = context.window_manager
        if self.timer is not None:
            wm.event_timer_remove(self.timer)
            self.timer = None
        wm.progress_end()
        self._status(context, None)
        self.evaluator.close()

    def _finish(self, context) -> str:
        self._end(context)
        error = self.worker.error
        if error is None:
            try:
                jobs.apply_reconstruction(self.job, context)
            except Exception as exc:  # never leave half a result behind
                error = exc
        if error is not None:
            self.guard.rollback()
            if isinstance(error, Cancelled):
                self.report({"INFO"}, str(error))
            elif isinstance(error, ScanToCADError):
                self.report({"ERROR"}, str(error))
            else:
                self.report({"ERROR"}, f"Reconstruction failed: {error!r}")
            self.state = "CANCELLED"
        else:
            report_run(self.report, self.job)
            self.state = "FINISHED"
        return self.state

    def abort(self, context) -> None:
        """Blender ended the operator: stop the worker, drop everything it made."""
        if self.state != "RUNNING":
            return
        self.worker.cancel()
        while not self.worker.done:  # it may be waiting for an evaluation: answer until it stops
            self.worker.pump(self.evaluator, 0.05)
        self._end(context)
        self.guard.rollback()
        self.state = "CANCELLED"


class SCAN2CAD_OT_deviation_colors(bpy.types.Operator):
    """Show the scan coloured by deviation (blue = on the fitted surface, red = far) or in its own colours"""

    bl_idname = "scan_to_cad.deviation_colors"
    bl_label = "Deviation Colours"
    bl_options = {"REGISTER", "UNDO"}

    show: BoolProperty(name="Show Deviations", default=True)
    deviation_range: FloatProperty(name="Colour Range", default=jobs.DEFAULT_DEVIATION_RANGE, min=0.0005,
                                   unit="LENGTH", precision=3)

    @classmethod
    def poll(cls, context):
        scan = panel_scan(context)
        return scan is not None and jobs.DEVIATION_ATTRIBUTE in scan.data.attributes

    def execute(self, context):
        try:
            jobs.apply_deviation_colors(panel_scan(context), self.deviation_range, show=self.show)
        except ScanToCADError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        return {"FINISHED"}


# ---------------------------------------------------------------- UI
class SCAN2CAD_UL_results(bpy.types.UIList):
    """Class, confidence and mean deviation of each fitted object; unidentified clusters greyed."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        row = layout.row(align=True)
        if item.identified:  # an approximate fit: real furniture with parts no template has
            row.label(text=item.class_name, icon="MESH_DATA" if item.reason != "approximate" else "MOD_SMOOTH")
            row.label(text=f"{item.confidence:.2f}")
            row.label(text=f"{item.mean_dev * 100:.1f} cm")
        else:
            row.active = False
            guess = f" ({item.class_name}?)" if item.class_name else ""
            row.label(text=f"unidentified{guess}", icon="QUESTION")
            row.label(text=f"{item.confidence:.2f}")
            row.label(text=f"{item.n_points} pts")


class SCAN2CAD_PT_reconstruct(SidebarChild, bpy.types.Panel):
    bl_idname = "SCAN2CAD_PT_reconstruct"
    bl_label = "Reconstruct"

    def draw(self, context):
        layout = self.layout
        s = context.scene.s2c_reconstruct
        col = layout.column()
        col.use_property_split = True
        col.use_property_decorate = False
        for name in SETTING_NAMES:
            col.prop(s, name)
        preferences.draw_settings_buttons(layout)  # Reset to Defaults, Save as Defaults
        op = layout.operator(SCAN2CAD_OT_reconstruct.bl_idname, icon="MOD_BUILD")
        for name in SETTING_NAMES:
            setattr(op, name, getattr(s, name))
        scan = panel_scan(context)
        if scan is not None:
            op.scan = scan.name


class _ScanChild(SidebarChild):
    """A sidebar panel about the scan's results, shown when the scan has them."""

    @staticmethod
    def shows(scan) -> bool:
        raise NotImplementedError

    @classmethod
    def poll(cls, context):
        scan = panel_scan(context)
        return scan is not None and cls.shows(scan)


class SCAN2CAD_PT_results(_ScanChild, bpy.types.Panel):
    bl_idname = "SCAN2CAD_PT_results"
    bl_label = "Results"

    @staticmethod
    def shows(scan) -> bool:
        return len(scan.s2c_results) > 0

    def draw(self, context):
        layout = self.layout
        scan = panel_scan(context)
        fitted = sum(1 for it in scan.s2c_results if it.identified)
        layout.label(text=f"{fitted} fitted, {len(scan.s2c_results) - fitted} unidentified")
        layout.template_list("SCAN2CAD_UL_results", "", scan, "s2c_results", scan, "s2c_results_index", rows=5)
        idx = scan.s2c_results_index
        if 0 <= idx < len(scan.s2c_results):
            it = scan.s2c_results[idx]
            col = layout.column(align=True)
            if it.identified and it.object is not None:
                o = it.object
                col.label(text=o.name)
                col.label(text=f"RMSE {o.get('s2c_rmse', 0) * 100:.2f} cm, "
                               f"max {o.get('s2c_max_dev', 0) * 100:.1f} cm")
                col.label(text=f"{it.n_points:,} points, model {o.get('s2c_model', '')}")
                if o.get("s2c_fit") == "approximate":
                    col.label(text=f"Approximate: {o.get('s2c_fit_share', 0) * 100:.0f}% of the points "
                                   "within 5 cm", icon="INFO")
                named = o.get("s2c_network_class", it.class_name)
                if named != it.class_name:
                    col.label(text=f"Chosen by its fit; the network said {named}", icon="INFO")
                if not o.get("s2c_touches_floor", True):
                    col.label(text="Lower part unseen: placed standing on the floor", icon="INFO")
            else:
                col.label(text=f"{it.n_points:,} points, best guess {it.class_name or '-'} "
                               f"at {it.confidence:.2f}")
                if it.reason:
                    col.label(text=f"Not fitted: {it.reason}", icon="INFO")


class SCAN2CAD_PT_deviations(_ScanChild, bpy.types.Panel):
    bl_idname = "SCAN2CAD_PT_deviations"
    bl_label = "Deviations"

    @staticmethod
    def shows(scan) -> bool:
        return jobs.DEVIATION_ATTRIBUTE in scan.data.attributes

    def draw(self, context):
        layout = self.layout
        scan = panel_scan(context)
        vmax = float(scan.get("s2c_deviation_range", jobs.DEFAULT_DEVIATION_RANGE))
        col = layout.column(align=True)
        col.label(text=f"Range: 0 cm (blue) to {vmax * 100:.1f} cm (red)")
        col.label(text="blue - cyan - green - yellow - red; grey = not fitted")
        s = context.scene.s2c_reconstruct
        row = layout.row(align=True)
        row.prop(s, "deviation_range", text="Range")
        showing = bool(scan.get("s2c_show_deviations", False))
        op = row.operator(SCAN2CAD_OT_deviation_colors.bl_idname, text="Apply", icon="FILE_REFRESH")
        op.show, op.deviation_range = True, s.deviation_range
        op = layout.operator(SCAN2CAD_OT_deviation_colors.bl_idname,
                             text="Show Scan Colours" if showing else "Show Deviations",
                             icon="COLOR")
        op.show, op.deviation_range = not showing, vmax


def register_extra() -> None:
    ensure_properties()


def unregister_extra() -> None:
    remove_properties()


CLASSES = [SCAN2CAD_OT_reconstruct, SCAN2CAD_OT_deviation_colors, SCAN2CAD_UL_results,
           SCAN2CAD_PT_reconstruct, SCAN2CAD_PT_results, SCAN2CAD_PT_deviations]
