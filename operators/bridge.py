"""numpy <-> Blender objects, with foreach_get/foreach_set (never a loop over points).

A scan becomes a vertex-only Mesh (the user's points, untouched) carrying a
"Mesh to Points" geometry-nodes modifier. Why not a PointCloud datablock: in
Blender 5.0 its point count cannot be set from Python without operators, while
a mesh's can (``vertices.add``); the modifier turns the vertices into real
points so Workbench, EEVEE and Cycles all draw and render them, and every
vertex attribute (colour, later cluster id / deviation) flows through to the
points and to the material's Attribute node.
"""
from __future__ import annotations

from contextlib import contextmanager
from typing import Callable, Iterator, Sequence

import bpy
import numpy as np

from ..addon.errors import ScanToCADError

COLOR_ATTRIBUTE = "Col"
NODE_GROUP = "S2C_ScanPoints"
MODIFIER = "S2C Points"
NEUTRAL_GREY = (0.6, 0.6, 0.6)


def blender_text(text: str) -> str:
    """`text` as Blender can store it: a file name's undecodable bytes (surrogate escapes) become U+FFFD."""
    return text.encode("utf-8", "surrogateescape").decode("utf-8", "replace")


def points_to_object(
    name: str,
    points: np.ndarray,
    colors: np.ndarray | None = None,
    collection: bpy.types.Collection | None = None,
    offset: Sequence[float] = (0.0, 0.0, 0.0),
    source_path: str = "",
    radius: float = 0.005,
) -> bpy.types.Object:
    """Create one object holding all ``points`` with a per-point colour attribute.

    points: (N, 3) float32/float64 in scene units (offset already removed)
    colors: (N, 3) or (N, 4) float in [0, 1]; None -> neutral grey
    offset: (3,) added back to get the file's coordinates; stored as obj["s2c_offset"]
    """
    pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
    n = pts.shape[0]
    name = blender_text(name)
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(n)
    mesh.attributes["position"].data.foreach_set("vector", pts.ravel())  # 100x faster than vertices' "co"
    rgba = np.empty((n, 4), dtype=np.float32)
    if colors is None:
        rgba[:, :3] = NEUTRAL_GREY
    else:
        c = np.asarray(colors, dtype=np.float32)
        rgba[:, :3] = c[:, :3]
    rgba[:, 3] = 1.0
    attr = mesh.color_attributes.new(COLOR_ATTRIBUTE, "FLOAT_COLOR", "POINT")
    attr.data.foreach_set("color", rgba.ravel())
    mesh.color_attributes.active_color = attr
    mesh.color_attributes.render_color_index = mesh.color_attributes.active_color_index
    mesh.update()

    obj = bpy.data.objects.new(name, mesh)
    mean = rgba[:, :3].mean(axis=0) if n else np.asarray(NEUTRAL_GREY)
    material = _scan_material(name, mean)
    mesh.materials.append(material)
    mod = obj.modifiers.new(MODIFIER, "NODES")
    mod.node_group = _points_node_group()
    _set_modifier_input(mod, "Radius", float(radius))
    _set_modifier_input(mod, "Material", material)
    obj["s2c_offset"] = [float(v) for v in offset]
    obj["s2c_source"] = blender_text(source_path)
    obj["s2c_point_count"] = n
    (collection or bpy.context.scene.collection).objects.link(obj)
    return obj


def object_points(obj: bpy.types.Object) -> np.ndarray:
    """The object's stored points, (N, 3) float64, in object space (offset not added)."""
    mesh = obj.data
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.attributes["position"].data.foreach_get("vector", co)  # 10x faster than vertices' "co"
    return co.reshape(-1, 3).astype(np.float64)


def object_colors(obj: bpy.types.Object) -> np.ndarray:
    """The per-point colour attribute, (N, 4) float32."""
    attr = obj.data.color_attributes[COLOR_ATTRIBUTE]
    out = np.empty(len(attr.data) * 4, dtype=np.float32)
    attr.data.foreach_get("color", out)
    return out.reshape(-1, 4)


_ATTR_TYPES = {  # (per-point value count, dtype) -> (attribute type, foreach field)
    (1, "f"): ("FLOAT", "value"), (1, "i"): ("INT", "value"), (1, "b"): ("BOOLEAN", "value"),
    (3, "f"): ("FLOAT_VECTOR", "vector"), (4, "f"): ("FLOAT_COLOR", "color"),
}


def set_point_attribute(obj: bpy.types.Object, name: str, values: np.ndarray) -> bpy.types.Attribute:
    """Add or replace a per-point attribute (cluster id, deviation...) without touching positions.

    values: (N,) float/int/bool, (N, 3) float or (N, 4) float, N = number of points
    """
    mesh = obj.data
    values = np.asarray(values)
    n = len(mesh.vertices)
    width = 1 if values.ndim == 1 else values.shape[1]
    if values.shape[0] != n:
        raise ScanToCADError(f"Attribute '{name}' has {values.shape[0]} values for {n} points.")
    kind = "b" if values.dtype == bool else ("i" if values.dtype.kind in "iu" else "f")
    attr_type, field = _ATTR_TYPES[(width, kind)]
    old = mesh.attributes.get(name)
    if old is not None:
        mesh.attributes.remove(old)
    attr = mesh.attributes.new(name, attr_type, "POINT")
    np_type = {"b": bool, "i": np.int32, "f": np.float32}[kind]
    attr.data.foreach_set(field, np.ascontiguousarray(values, dtype=np_type).ravel())
    mesh.update()
    return attr


def _set_modifier_input(mod: bpy.types.Modifier, socket_name: str, value) -> None:
    for item in mod.node_group.interface.items_tree:
        if getattr(item, "in_out", None) == "INPUT" and item.name == socket_name:
            mod[item.identifier] = value
            return
    raise KeyError(socket_name)


def _points_node_group() -> bpy.types.NodeTree:
    """Geometry nodes: vertices -> points of a given radius, with a material. Built once per file."""
    group = bpy.data.node_groups.get(NODE_GROUP)
    if group is not None:
        return group
    group = bpy.data.node_groups.new(NODE_GROUP, "GeometryNodeTree")
    iface = group.interface
    iface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    radius = iface.new_socket("Radius", in_out="INPUT", socket_type="NodeSocketFloat")
    radius.default_value = 0.005
    radius.min_value = 0.0
    iface.new_socket("Material", in_out="INPUT", socket_type="NodeSocketMaterial")
    iface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nodes, links = group.nodes, group.links
    g_in = nodes.new("NodeGroupInput")
    g_out = nodes.new("NodeGroupOutput")
    to_points = nodes.new("GeometryNodeMeshToPoints")
    set_mat = nodes.new("GeometryNodeSetMaterial")
    g_in.location, to_points.location, set_mat.location, g_out.location = (-400, 0), (-150, 0), (100, 0), (350, 0)
    links.new(g_in.outputs["Geometry"], to_points.inputs["Mesh"])
    links.new(g_in.outputs["Radius"], to_points.inputs["Radius"])
    links.new(to_points.outputs["Points"], set_mat.inputs["Geometry"])
    links.new(g_in.outputs["Material"], set_mat.inputs["Material"])
    links.new(set_mat.outputs["Geometry"], g_out.inputs["Geometry"])
    return group


def _scan_material(name: str, mean_color) -> bpy.types.Material:
    """Material showing the "Col" attribute (lit base colour plus a little emission
    so points are readable in a scene without lights). Workbench does not read
    the attribute from geometry-node points, so its colour is the scan's mean."""
    mat = bpy.data.materials.new(f"S2C_Scan_{name}")
    if mat.node_tree is None:  # Blender 5.0 gives new materials a node tree already
        mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = next(n for n in nodes if n.type == "BSDF_PRINCIPLED")
    attr = nodes.new("ShaderNodeAttribute")
    attr.attribute_type = "GEOMETRY"
    attr.attribute_name = COLOR_ATTRIBUTE
    attr.location = (-400, 200)
    links.new(attr.outputs["Color"], bsdf.inputs["Base Color"])
    links.new(attr.outputs["Color"], bsdf.inputs["Emission Color"])
    bsdf.inputs["Emission Strength"].default_value = 0.5
    mat.diffuse_color = (*[float(v) for v in mean_color], 1.0)
    return mat


@contextmanager
def ui_progress(context, label: str = "") -> Iterator[Callable[[float, str], None]]:
    """Progress callback for a synchronous operator: the window's progress bar and
    status text while the block runs (nothing in background mode), cleared after."""
    wm = context.window_manager
    interactive = not bpy.app.background and context.window is not None

    def progress(fraction: float, text: str) -> None:
        if interactive:
            wm.progress_update(int(fraction * 100))
            context.workspace.status_text_set(f"{label}: {text}" if label else text)

    if interactive:
        wm.progress_begin(0, 100)
    try:
        yield progress
    finally:
        if interactive:
            wm.progress_end()
            context.workspace.status_text_set(None)
