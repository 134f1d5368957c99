"""The scene side of a reconstruction's results: the "<scan> CAD" collection of live
templates, the per-point attributes and deviation colours on the scan, the results
list, and the rollback of a failed or cancelled run (DataGuard)."""
from __future__ import annotations

import json
import math
import re
import time
from typing import TYPE_CHECKING

import bpy
import numpy as np

from ..addon import colormap
from ..addon.errors import ScanToCADError
from . import bridge
from .report import report_dict

if TYPE_CHECKING:
    from ..addon.reconstruct import ReconstructResult
    from .jobs import ReconstructJob

#: Per-point attributes written on the scan object by a reconstruction.
DEVIATION_ATTRIBUTE = "s2c_deviation"        # FLOAT, metres; -1.0 = point not in a fitted cluster
CLUSTER_ATTRIBUTE = "s2c_cluster"            # INT, row of the results list; -1 = no cluster
DEVIATION_COLOR_ATTRIBUTE = "s2c_deviation_color"  # FLOAT_COLOR, the colour map of s2c_deviation
NO_DEVIATION = -1.0
DEFAULT_DEVIATION_RANGE = 0.05  # metres shown as pure red


def is_scan(obj) -> bool:
    """A point object made by import_scan (a vertex-only mesh with s2c_point_count)."""
    return obj is not None and obj.type == "MESH" and "s2c_point_count" in obj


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


_COPY_SUFFIX = re.compile(r"^(S2C_.+)\.\d{3,}$")  # Blender's ".001" of a name appended twice


def _look(mat: bpy.types.Material) -> tuple:
    """What a template material shows: its viewport colour and Principled inputs, rounded."""
    out = [round(float(v), 5) for v in mat.diffuse_color] + [round(float(mat.metallic), 5),
                                                            round(float(mat.roughness), 5)]
    bsdf = next((n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED"), None) if mat.node_tree else None
    for name in ("Base Color", "Metallic", "Roughness", "Alpha"):
        if bsdf is not None and name in bsdf.inputs:
            v = bsdf.inputs[name].default_value
            out += [round(float(x), 5) for x in (v if hasattr(v, "__len__") else [v])]
    return tuple(out) + ((len(mat.node_tree.nodes), len(mat.node_tree.links)) if mat.node_tree else ())


def merge_template_materials() -> int:
    """One material per kind: every template .blend carries its own S2C_Wood, S2C_Metal...,
    appended as S2C_Wood.001, .002; each copy that looks the same as the first is remapped to
    it and removed (so the .blend and the .glb hold one of each). Returns how many were merged."""
    merged = 0
    for mat in [m for m in bpy.data.materials if m.library is None]:
        m = _COPY_SUFFIX.match(mat.name)
        base = bpy.data.materials.get(m.group(1)) if m else None
        if base is None or base.library is not None or _look(base) != _look(mat):
            continue
        mat.user_remap(base)
        bpy.data.materials.remove(mat)
        merged += 1
    return merged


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
    merge_template_materials()
    scene = context.scene
    parent = _parent_collection(obj, scene)
    old = cad_collection(obj)
    coll = bpy.data.collections.new(f"{obj.name} CAD")
    coll["s2c_scan"] = obj.name
    coll["s2c_offset"] = [float(v) for v in obj.get("s2c_offset", (0.0, 0.0, 0.0))]  # file = local + offset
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
