"""File > Import, drag and drop, and the operator behind the sidebar button: one or several
files, with their unit, up axis and an optional voxel decimation (addon.import_options)."""
from __future__ import annotations

import os

import bpy
from bpy.props import CollectionProperty, EnumProperty, FloatProperty, StringProperty
from bpy_extras.io_utils import ImportHelper

from ..addon.errors import ScanToCADError
from ..addon.import_options import UP_AXES
from ..addon.io_scan import SUPPORTED_EXTENSIONS, UNITS
from . import bridge, jobs, preferences

FILTER_GLOB = ";".join(f"*{ext}" for ext in SUPPORTED_EXTENSIONS)
MENU_LABEL = "Point Cloud Scan (.ply/.pcd/.xyz/.pts/.txt/.las/.laz/.e57)"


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

    def _take_defaults(self, context) -> None:
        """The preferences' defaults for the options the caller did not set (invoke: shown in
        the file browser; execute: scripts and background mode, where invoke is not called)."""
        prefs = preferences.get(context)
        for option, pref in preferences.IMPORT_DEFAULTS.items():
            if not self.properties.is_property_set(option):
                setattr(self, option, getattr(prefs, pref))

    def invoke(self, context, event):
        self._take_defaults(context)
        if self.filepath or (self.directory and len(self.files)):  # drag and drop: the paths are set
            return self.execute(context)
        return ImportHelper.invoke(self, context, event)

    def paths(self) -> list[str]:
        """The chosen files (the file browser's `files` in `directory`), else `filepath`."""
        names = [f.name for f in self.files if f.name]
        if names and self.directory:
            return [os.path.join(self.directory, n) for n in names]
        return [self.filepath] if self.filepath else []

    def execute(self, context):
        self._take_defaults(context)
        paths = self.paths()
        if not paths:
            self.report({"ERROR"}, "No scan file chosen.")
            return {"CANCELLED"}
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
