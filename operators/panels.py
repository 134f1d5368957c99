"""The "Scan to CAD" tab in the 3D view sidebar. Other modules add child panels
that derive from ``SidebarChild``."""
from __future__ import annotations

import bpy


class _InSidebar:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Scan to CAD"


class SidebarChild(_InSidebar):
    """A panel inside the Scan to CAD tab."""
    bl_parent_id = "SCAN2CAD_PT_sidebar"


class SCAN2CAD_PT_sidebar(_InSidebar, bpy.types.Panel):
    bl_idname = "SCAN2CAD_PT_sidebar"
    bl_label = "Scan to CAD"

    def draw(self, context):
        layout = self.layout
        layout.operator("scan_to_cad.import_scan", text="Import Scan", icon="IMPORT")
        obj = context.active_object
        if obj is not None and "s2c_point_count" in obj:
            col = layout.column(align=True)
            col.label(text=f"{obj.name}: {obj['s2c_point_count']:,} points")
            off = obj.get("s2c_offset")
            if off is not None and any(off):
                col.label(text="Offset: " + ", ".join(f"{v:.0f}" for v in off))


CLASSES = [SCAN2CAD_PT_sidebar]
