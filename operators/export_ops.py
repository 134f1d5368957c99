"""File > Export and the sidebar's Export panel: the fitted objects of a reconstruction as
.glb (export.export_glb, the function the CLI calls) and the scan's points with their
deviations for CloudCompare (a PLY with the scalar fields ``scalar_deviation`` and
``scalar_cluster``, or ASCII .csv / .txt "x y z r g b deviation cluster"), both in the scan
file's own coordinates (metres, the scan's s2c_offset added back, in float64).

Every file is written to a temporary file in the target folder and renamed over the
target at the end, so a failed or cancelled export never leaves a half-written file.
"""
from __future__ import annotations

import os
from contextlib import contextmanager
from typing import Iterator

import bpy
import numpy as np
from bpy.props import EnumProperty, StringProperty
from bpy_extras.io_utils import ExportHelper

from ..addon.errors import ScanToCADError
from ..addon.outputs import OutputSet
from . import bridge, export, preferences
from .panels import SidebarChild
from .reconstruct_ops import operator_scan, panel_scan  # the scan the sidebar shows
from .scene import CLUSTER_ATTRIBUTE, DEVIATION_ATTRIBUTE, cad_collection, is_scan

#: extension -> (label, column separator; None = binary PLY)
DEVIATION_FORMATS = {".ply": ("PLY with scalar fields", None), ".csv": ("CSV", ","), ".txt": ("ASCII text", " ")}
DEVIATION_COLUMNS = ("x", "y", "z", "r", "g", "b", "deviation", "cluster")


# ---------------------------------------------------------------- files
@contextmanager
def atomic_output(path: str, ext: str, what: str) -> Iterator[str]:
    """Yield a temporary path beside `path` (same extension); renamed to `path` when the block
    ends without an error, removed otherwise: a one-file addon.outputs.OutputSet, which checks
    the final path first."""
    with OutputSet() as out:
        final = out.add(path, ext, what)
        try:
            yield out.temp(final)
        except OSError as exc:
            raise ScanToCADError(f"Cannot write the {what} '{final}': {exc.strerror or exc}.") from exc
        out.commit()


def write_deviations(path: str, xyz: np.ndarray, rgb: np.ndarray, deviation: np.ndarray,
                     cluster: np.ndarray) -> None:
    """Write points with their deviation and cluster to `path`, its format from the extension.

    xyz: (N, 3) float64; rgb: (N, 3) uint8; deviation: (N,) float32, NaN = not in a fitted
    cluster; cluster: (N,) int32, -1 = in no cluster. PLY: binary little endian, double
    x y z, uchar red green blue, float scalar_deviation, int scalar_cluster (CloudCompare
    shows the scalar_ properties as scalar fields). CSV / TXT: a header line, then
    DEVIATION_COLUMNS ("nan" where no deviation)."""
    ext = os.path.splitext(path)[1].lower()
    if ext not in DEVIATION_FORMATS:
        raise ScanToCADError(f"The deviations file must be one of {', '.join(DEVIATION_FORMATS)}, got '{path}'.")
    n = len(xyz)
    sep = DEVIATION_FORMATS[ext][1]
    if sep is None:
        rec = np.empty(n, dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("red", "u1"), ("green", "u1"),
                                 ("blue", "u1"), ("scalar_deviation", "<f4"), ("scalar_cluster", "<i4")])
        for i, a in enumerate("xyz"):
            rec[a] = xyz[:, i]
        for i, a in enumerate(("red", "green", "blue")):
            rec[a] = rgb[:, i]
        rec["scalar_deviation"], rec["scalar_cluster"] = deviation, cluster
        types = {"<f8": "double", "|u1": "uchar", "<f4": "float", "<i4": "int"}
        header = ["ply", "format binary_little_endian 1.0", "comment written by scan_to_cad (deviations in metres)",
                  f"element vertex {n}"]
        header += [f"property {types[rec.dtype[name].str]} {name}" for name in rec.dtype.names]
        with open(path, "wb") as f:
            f.write(("\n".join(header) + "\nend_header\n").encode("ascii"))
            f.write(rec.tobytes())
        return
    head = sep.join(DEVIATION_COLUMNS) if sep == "," else "//" + sep.join(c.upper() for c in DEVIATION_COLUMNS)
    table = np.column_stack([xyz, rgb, deviation, cluster]).astype(np.float64)
    fmt = sep.join(["%.6f"] * 3 + ["%d"] * 3 + ["%.6f", "%d"])
    np.savetxt(path, table, fmt=fmt, header=head, comments="")


def deviation_table(scan) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(xyz (N, 3) float64 in the file's coordinates, rgb (N, 3) uint8, deviation (N,) float32
    with NaN where none, cluster (N,) int32) of a reconstructed scan object."""
    if not is_scan(scan):
        raise ScanToCADError("Select a scan imported with Scan to CAD first.")
    attrs = scan.data.attributes
    if DEVIATION_ATTRIBUTE not in attrs:
        raise ScanToCADError(f"'{scan.name}' has no deviations yet; run Reconstruct Scene first.")
    n = len(scan.data.vertices)
    offset = np.array([float(v) for v in scan.get("s2c_offset", (0.0, 0.0, 0.0))], dtype=np.float64)
    xyz = bridge.object_points(scan) + offset
    if bridge.COLOR_ATTRIBUTE in scan.data.color_attributes:
        rgb = np.round(np.clip(bridge.object_colors(scan)[:, :3], 0.0, 1.0) * 255).astype(np.uint8)
    else:
        rgb = np.full((n, 3), 153, dtype=np.uint8)
    dev = np.empty(n, dtype=np.float32)
    attrs[DEVIATION_ATTRIBUTE].data.foreach_get("value", dev)
    dev[dev < 0] = np.nan
    cluster = np.full(n, -1, dtype=np.int32)
    if CLUSTER_ATTRIBUTE in attrs:
        attrs[CLUSTER_ATTRIBUTE].data.foreach_get("value", cluster)
    return xyz, rgb, dev, cluster


def export_deviations(path: str, scan) -> str:
    """Write the scan's points with their deviations (write_deviations) to `path`, atomically."""
    ext = os.path.splitext(path)[1].lower()
    if ext not in DEVIATION_FORMATS:
        raise ScanToCADError(f"The deviations file must be one of {', '.join(DEVIATION_FORMATS)}, got '{path}'.")
    table = deviation_table(scan)
    with atomic_output(path, ext, "deviations file") as tmp:
        write_deviations(tmp, *table)
    return os.path.abspath(path)


def fitted_objects(scan) -> list:
    """The live template objects of the scan's last reconstruction, in results order."""
    coll = cad_collection(scan)
    if coll is None:
        return []
    objs = [o for o in coll.objects if "s2c_class" in o and o.get("s2c_scan") == scan.name]
    return sorted(objs, key=lambda o: int(o.get("s2c_index", 0)))


def export_reconstruction_glb(path: str, scan, context=None) -> str:
    """The scan's fitted objects as a .glb in the file's coordinates (export.export_glb), atomically."""
    if not is_scan(scan):
        raise ScanToCADError("Select a scan imported with Scan to CAD first.")
    objects = fitted_objects(scan)
    if not objects:
        raise ScanToCADError(f"'{scan.name}' has no fitted objects; run Reconstruct Scene first.")
    with atomic_output(path, ".glb", "glTF output") as tmp:
        export.export_glb(tmp, objects, scan, context=context)
    return os.path.abspath(path)


# ---------------------------------------------------------------- operators
class _ExportScan(ExportHelper):
    scan: StringProperty(name="Scan", default="", options={"HIDDEN", "SKIP_SAVE"},
                         description="Scan object name (default: the active scan)")

    def _scan(self, context):
        return operator_scan(self.scan, context)

    def invoke(self, context, event):
        scan = self._scan(context)
        if scan is not None and not self.filepath:
            folder = os.path.dirname(bpy.path.abspath(scan.get("s2c_source", ""))) or os.getcwd()
            self.filepath = os.path.join(folder, scan.name + self.extension())
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def extension(self) -> str:
        return self.filename_ext

    def execute(self, context):
        try:
            path = self.write(context, self._scan(context))
        except ScanToCADError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Wrote {path}")
        return {"FINISHED"}


class SCAN2CAD_OT_export_glb(bpy.types.Operator, _ExportScan):
    """Export the fitted objects of the scan's reconstruction as binary glTF, in the scan file's coordinates"""

    bl_idname = "scan_to_cad.export_glb"
    bl_label = "Export Reconstruction (.glb)"
    bl_options = {"PRESET"}

    filename_ext = ".glb"
    filter_glob: StringProperty(default="*.glb", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        scan = panel_scan(context)
        if scan is None or not fitted_objects(scan):
            cls.poll_message_set("Select a reconstructed scan (Reconstruct Scene fitted objects)")
            return False
        return True

    def write(self, context, scan) -> str:
        return export_reconstruction_glb(self.filepath, scan, context)


class SCAN2CAD_OT_export_deviations(bpy.types.Operator, _ExportScan):
    """Export the scan's points with their deviation from the fitted objects (PLY scalar fields or ASCII) for CloudCompare"""

    bl_idname = "scan_to_cad.export_deviations"
    bl_label = "Export Deviations"
    bl_options = {"PRESET"}

    filename_ext = ".ply"
    filter_glob: StringProperty(default=";".join(f"*{e}" for e in DEVIATION_FORMATS), options={"HIDDEN"})
    file_format: EnumProperty(
        name="Format", default=".ply",
        items=[(e, label, f"Write a {e} file") for e, (label, _) in DEVIATION_FORMATS.items()],
        description="PLY with the scalar fields scalar_deviation and scalar_cluster, or ASCII columns "
                    "x y z r g b deviation cluster")

    @classmethod
    def poll(cls, context):
        scan = panel_scan(context)
        if scan is None or DEVIATION_ATTRIBUTE not in scan.data.attributes:
            cls.poll_message_set("Select a reconstructed scan (run Reconstruct Scene first)")
            return False
        return True

    def extension(self) -> str:
        return self.file_format

    def invoke(self, context, event):
        if not self.properties.is_property_set("file_format"):
            self.file_format = preferences.get(context).deviations_format
        return super().invoke(context, event)

    def check(self, context):
        """The file name's extension follows the chosen format (the file browser redraws on True)."""
        base, ext = os.path.splitext(self.filepath)
        if not os.path.basename(base) or ext.lower() == self.file_format:
            return False
        self.filepath = (base if ext.lower() in DEVIATION_FORMATS else self.filepath) + self.file_format
        return True

    def write(self, context, scan) -> str:
        path = self.filepath
        if os.path.splitext(path)[1].lower() not in DEVIATION_FORMATS:
            path += self.file_format
        return export_deviations(path, scan)


class SCAN2CAD_PT_export(SidebarChild, bpy.types.Panel):
    bl_idname = "SCAN2CAD_PT_export"
    bl_label = "Export"

    @classmethod
    def poll(cls, context):
        scan = panel_scan(context)
        return scan is not None and DEVIATION_ATTRIBUTE in scan.data.attributes

    def draw(self, context):
        col = self.layout.column(align=True)
        col.operator(SCAN2CAD_OT_export_glb.bl_idname, text="Objects (.glb)", icon="EXPORT")
        col.operator(SCAN2CAD_OT_export_deviations.bl_idname, text="Deviations (PLY / CSV)", icon="EXPORT")


def _menu_export(self, context):
    self.layout.operator(SCAN2CAD_OT_export_glb.bl_idname, text="Scan to CAD Reconstruction (.glb)")
    self.layout.operator(SCAN2CAD_OT_export_deviations.bl_idname, text="Scan to CAD Deviations (.ply/.csv/.txt)")


def register_extra() -> None:
    bpy.types.TOPBAR_MT_file_export.append(_menu_export)


def unregister_extra() -> None:
    bpy.types.TOPBAR_MT_file_export.remove(_menu_export)


CLASSES = [SCAN2CAD_OT_export_glb, SCAN2CAD_OT_export_deviations, SCAN2CAD_PT_export]
