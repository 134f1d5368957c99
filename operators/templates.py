"""Template node groups in Blender: load them once, instantiate them, evaluate them to numpy.

The registry (addon.registry) says which node group of which .blend each class
is; this module is the only place that turns a class name + parameter values
into Blender data.
"""
from __future__ import annotations

import math
import os
from typing import Mapping, Sequence

import bpy
import numpy as np

from ..addon.errors import ScanToCADError
from ..addon.registry import Registry, TemplateClass, load_registry

_SOURCE_KEY = "s2c_source"  # custom property: which .blend a loaded group came from
_EVAL_SCENE = ".S2C_evaluate"


def _registry(registry: Registry | None) -> Registry:
    return registry or load_registry()


def load_node_group(class_name: str, registry: Registry | None = None) -> bpy.types.NodeTree:
    """The class's node group, appended from its .blend on first use and reused afterwards
    (no ".001" copies). Appending never runs scripts from the file."""
    reg = _registry(registry)
    cls = reg.get(class_name)
    path = os.path.abspath(reg.blend_path(cls))
    for ng in bpy.data.node_groups:
        if ng.get(_SOURCE_KEY) == path and ng.get("s2c_class") == cls.name:
            return ng
    if not os.path.isfile(path):
        raise ScanToCADError(f"Template file for {cls.name} not found: {path}")
    before = set(bpy.data.node_groups)
    try:
        with bpy.data.libraries.load(path, link=False) as (src, dst):
            if cls.node_group not in src.node_groups:
                raise ScanToCADError(f"{path} has no node group '{cls.node_group}' for {cls.name}")
            dst.node_groups = [cls.node_group]
    except OSError as exc:
        raise ScanToCADError(f"Cannot read template file {path}: {exc}") from exc
    ng = dst.node_groups[0]
    ng[_SOURCE_KEY] = path
    ng["s2c_class"] = cls.name
    # Groups appended alongside (none today) are left as they are; only ours is tracked.
    del before
    return ng


def _input_values(cls: TemplateClass, params) -> dict[str, float]:
    """Registry units (m, deg) -> socket values (m, rad), clipped to the ranges."""
    vec = cls.clip(params)
    return {p.name: (math.radians(v) if p.kind == "angle" else float(v)) for p, v in zip(cls.params, vec)}


def _set_modifier_inputs(mod: bpy.types.NodesModifier, cls: TemplateClass, params) -> None:
    values = _input_values(cls, params)
    for item in mod.node_group.interface.items_tree:
        if item.item_type == "SOCKET" and item.in_out == "INPUT" and item.name in values:
            mod[item.identifier] = values[item.name]


def read_modifier_params(obj: bpy.types.Object, class_name: str, registry: Registry | None = None) -> dict[str, float]:
    """Current parameter values (m, deg) of an instantiated template, as the user left them."""
    cls = _registry(registry).get(class_name)
    mod = next((m for m in obj.modifiers if m.type == "NODES" and m.node_group
                and m.node_group.get("s2c_class") == cls.name), None)
    if mod is None:
        raise ScanToCADError(f"{obj.name} carries no {cls.name} template modifier")
    out = {}
    for item in mod.node_group.interface.items_tree:
        if item.item_type == "SOCKET" and item.in_out == "INPUT" and item.name in cls.param_names:
            v = float(mod[item.identifier])
            p = cls.params[cls.param_names.index(item.name)]
            out[item.name] = math.degrees(v) if p.kind == "angle" else v
    return out


def instantiate(class_name: str, params, collection: bpy.types.Collection, name: str | None = None,
                registry: Registry | None = None) -> bpy.types.Object:
    """A new object carrying the template as a live geometry-nodes modifier with `params`
    (mapping by name or sequence in registry order, metres / degrees) in `collection`."""
    reg = _registry(registry)
    cls = reg.get(class_name)
    ng = load_node_group(class_name, reg)
    mesh = bpy.data.meshes.new(name or cls.name)
    obj = bpy.data.objects.new(name or cls.name, mesh)
    mod = obj.modifiers.new("Scan to CAD template", "NODES")
    mod.node_group = ng
    _set_modifier_inputs(mod, cls, params)
    obj["s2c_class"] = cls.name
    obj["s2c_group"] = cls.group
    collection.objects.link(obj)
    return obj


class Evaluator:
    """Evaluates templates to meshes through a private scene that no user scene sees.

    One hidden object per class is kept while the evaluator lives, so repeated calls
    (fitting, data generation) cost one depsgraph update each; `close()` removes it all.
    """

    def __init__(self, registry: Registry | None = None):
        self.registry = _registry(registry)
        self.scene = None
        self.objects: dict[str, bpy.types.Object] = {}

    def _object(self, cls: TemplateClass) -> bpy.types.Object:
        if self.scene is None or self.scene.name not in bpy.data.scenes:
            self.scene = bpy.data.scenes.new(_EVAL_SCENE)
            self.objects = {}
        obj = self.objects.get(cls.name)
        if obj is None or obj.name not in bpy.data.objects:
            mesh = bpy.data.meshes.new(".S2C_eval_" + cls.name)
            obj = bpy.data.objects.new(".S2C_eval_" + cls.name, mesh)
            mod = obj.modifiers.new("template", "NODES")
            mod.node_group = load_node_group(cls.name, self.registry)
            self.scene.collection.objects.link(obj)
            self.objects[cls.name] = obj
        return obj

    def __call__(self, class_name: str, params) -> tuple[np.ndarray, np.ndarray]:
        """-> V (n,3) float64 template space, F (m,3) int32 triangles."""
        cls = self.registry.get(class_name)
        obj = self._object(cls)
        _set_modifier_inputs(obj.modifiers[0], cls, params)
        obj.update_tag()
        depsgraph = self.scene.view_layers[0].depsgraph
        if depsgraph is None:
            # A scene's depsgraph exists once something asked for it in a context.
            with bpy.context.temp_override(scene=self.scene, view_layer=self.scene.view_layers[0]):
                depsgraph = bpy.context.evaluated_depsgraph_get()
        depsgraph.update()
        ev = obj.evaluated_get(depsgraph)
        mesh = ev.to_mesh()
        try:
            n = len(mesh.vertices)
            V = np.empty(n * 3, dtype=np.float32)
            mesh.vertices.foreach_get("co", V)
            mesh.calc_loop_triangles()
            m = len(mesh.loop_triangles)
            F = np.empty(m * 3, dtype=np.int32)
            mesh.loop_triangles.foreach_get("vertices", F)
        finally:
            ev.to_mesh_clear()
        if n == 0 or m == 0:
            raise ScanToCADError(f"{cls.name} evaluated to an empty mesh for {cls.as_dict(params)}")
        return V.reshape(-1, 3).astype(np.float64), F.reshape(-1, 3)

    def close(self) -> None:
        for obj in self.objects.values():
            if obj.name in bpy.data.objects:
                mesh = obj.data
                bpy.data.objects.remove(obj)
                if mesh is not None and mesh.users == 0:
                    bpy.data.meshes.remove(mesh)
        self.objects = {}
        if self.scene is not None and self.scene.name in bpy.data.scenes:
            bpy.data.scenes.remove(self.scene)
        self.scene = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def evaluate(class_name: str, params, registry: Registry | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Evaluate one template to (V (n,3) float64, F (m,3) int32) leaving nothing behind.

    For many calls use `Evaluator` (same result, no set-up per call)."""
    with Evaluator(registry) as ev:
        return ev(class_name, params)


def evaluate_factory(workers: int = 1):
    """The `evaluate_factory` that the bpy-free generators (addon.datagen.generate_dataset,
    addon.rooms.generate_rooms) build their evaluate from: in this process the Evaluator
    class itself; for spawned workers (workers > 1) its "module:attr" import name under the
    package name this add-on was loaded as, which each worker imports itself, so one that
    cannot is reported as an error (a pickled reference would fail while the worker starts,
    and the pool would start it again for ever)."""
    return Evaluator if workers <= 1 else f"{__name__}:{Evaluator.__name__}"
