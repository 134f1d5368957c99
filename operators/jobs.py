"""One function per job. The operators, the sidebar, the CLI, batch mode and the
tests all call these, so every entry point behaves the same."""
from __future__ import annotations

import os
from typing import Callable

import bpy

from ..addon import io_scan
from ..addon.errors import ScanToCADError
from . import bridge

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
