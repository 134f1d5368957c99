"""File > Import, drag and drop, and the operator behind the sidebar button."""
from __future__ import annotations

import os

import bpy
from bpy.props import EnumProperty, FloatProperty, StringProperty
from bpy_extras.io_utils import ImportHelper

from ..addon.errors import ScanToCADError
from ..addon.io_scan import SUPPORTED_EXTENSIONS, UNITS
from . import bridge, jobs

FILTER_GLOB = ";".join(f"*{ext}" for ext in SUPPORTED_EXTENSIONS)
MENU_LABEL = "Point Cloud Scan (.ply/.pcd/.xyz/.pts/.txt/.las/.laz/.e57)"


class SCAN2CAD_OT_import_scan(bpy.types.Operator, ImportHelper):
    """Import a scanned point cloud as one coloured point object"""

    bl_idname = "scan_to_cad.import_scan"
    bl_label = "Import Scan"
    bl_options = {"REGISTER", "UNDO", "PRESET"}

    filter_glob: StringProperty(default=FILTER_GLOB, options={"HIDDEN"})
    directory: StringProperty(subtype="DIR_PATH", options={"HIDDEN", "SKIP_SAVE"})
    point_radius: FloatProperty(
        name="Point Radius", description="Display and render radius of each point",
        default=0.005, min=0.0001, soft_max=0.1, unit="LENGTH",
    )

    unit: EnumProperty(
        name="Unit", description="Length unit of the file's coordinates; the scan is scaled to metres",
        items=[(u, u, f"The file's coordinates are in {u}") for u in UNITS], default="m",
    )

    def invoke(self, context, event):
        if self.filepath:  # drag and drop: the FileHandler already set the path
            return self.execute(context)
        return ImportHelper.invoke(self, context, event)

    def execute(self, context):
        try:
            with bridge.ui_progress(context) as progress:
                obj = jobs.import_scan(self.filepath, context=context, progress=progress,
                                       radius=self.point_radius, unit=self.unit)
        except ScanToCADError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        n = len(obj.data.vertices)
        dropped = obj.get("s2c_invalid_dropped", 0)
        msg = f"Imported {n} points from {os.path.basename(self.filepath)}"
        if dropped:
            msg += f"; dropped {dropped} points with NaN/infinite coordinates"
        self.report({"INFO"}, msg)
        return {"FINISHED"}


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
