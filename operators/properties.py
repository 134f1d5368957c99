"""The add-on's Blender properties: the sidebar settings of Reconstruct Scene (derived
from the knobs of addon/reconstruct/settings.py, plus the Blender-side ones) and the
results list on each scan. ensure_properties() registers them where the add-on itself
is not registered (batch mode: the results list is saved in the .blend)."""
from __future__ import annotations

import bpy
from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty, IntProperty,
                       PointerProperty, StringProperty)

from .scene import DEFAULT_DEVIATION_RANGE


def _settings():
    # The settings' declaration alone (the stages, and open3d, load when a run starts).
    from ..addon.reconstruct import settings

    return settings


def _property(f):
    """The Blender property of a ReconstructSettings field, from its metadata."""
    m = f.metadata
    common = dict(name=m["label"], description=m["doc"], default=f.default)
    if m["options"]:
        return EnumProperty(items=[tuple(o) for o in m["options"]], **common)
    if m["kind"] is bool:
        return BoolProperty(**common)
    limits = {k: v for k, v in (("min", m["lo"]), ("max", m["hi"])) if v is not None}
    if m["soft"]:
        limits["soft_min"], limits["soft_max"] = m["soft"]
    if m["kind"] is int:
        return IntProperty(**common, **limits)
    if m["unit"] == "m":
        limits.update(unit="LENGTH", precision=3)
    elif m["unit"] == "share":
        limits["subtype"] = "FACTOR"
    return FloatProperty(**common, **limits)


def settings_properties() -> dict:
    """The settings a user can change (the fields of ReconstructSettings marked for the
    sidebar, with its defaults, then the Blender-side ones), in the sidebar's order;
    shared by the scene's sidebar settings and the operator."""
    st = _settings()
    props = {f.name: _property(f) for f in st.user_knobs()}
    props.update({
        "deviation_range": FloatProperty(name="Colour Range", default=DEFAULT_DEVIATION_RANGE, min=0.0005,
                                         soft_max=0.5, unit="LENGTH", precision=3,
                                         description="Deviation shown as red (blue = on the surface)"),
        "model_file": StringProperty(name="Model File", subtype="FILE_PATH", default="",
                                     description="Optional .onnx model (with its .json) instead of the "
                                                 "installed ones"),
        "advanced": StringProperty(name="Advanced", default="",
                                   description="JSON object overriding any other pipeline setting, "
                                               f"e.g. {st.example_override()}"),
    })
    return props


SETTING_NAMES = list(settings_properties())


def build_settings(props):
    """ReconstructSettings from an object holding the properties above."""
    st = _settings()
    s = st.ReconstructSettings()
    for f in st.user_knobs():
        setattr(s, f.name, f.metadata["kind"](getattr(props, f.name)))
    return st.override_settings(s, st.parse_overrides(props.advanced))


class SCAN2CAD_PG_settings(bpy.types.PropertyGroup):
    """Sidebar settings of Reconstruct Scene (per scene)."""
    __annotations__ = settings_properties()


def _select_result(self, context):
    """Selecting a row selects (and activates) its object."""
    idx = self.s2c_results_index
    if not 0 <= idx < len(self.s2c_results):
        return
    target = self.s2c_results[idx].object
    view_layer = context.view_layer
    if target is None or view_layer is None or view_layer.objects.get(target.name) is None:
        return
    for o in view_layer.objects.selected:
        o.select_set(False, view_layer=view_layer)
    target.select_set(True, view_layer=view_layer)
    view_layer.objects.active = target


class SCAN2CAD_PG_result(bpy.types.PropertyGroup):
    """One row of the results list: a fitted object or an unidentified cluster."""
    class_name: StringProperty(name="Class")
    confidence: FloatProperty(name="Confidence", subtype="FACTOR")
    mean_dev: FloatProperty(name="Mean Deviation", unit="LENGTH", precision=4)
    max_dev: FloatProperty(name="Max Deviation", unit="LENGTH", precision=4)
    n_points: IntProperty(name="Points")
    identified: BoolProperty(name="Identified")
    reason: StringProperty(name="Reason", description="How close a fitted object's template comes "
                                                      "(close / approximate); why an unidentified cluster was not fitted")
    object: PointerProperty(name="Object", type=bpy.types.Object)


_PROPERTY_CLASSES = (SCAN2CAD_PG_settings, SCAN2CAD_PG_result)
_owns_properties = False


def ensure_properties() -> None:
    """Register the property groups and the scene/object properties once (also used by
    batch mode, where the add-on itself is not registered)."""
    global _owns_properties
    if "s2c_results" in bpy.types.Object.bl_rna.properties:
        return
    for cls in _PROPERTY_CLASSES:
        if not getattr(cls, "is_registered", False):
            bpy.utils.register_class(cls)
    bpy.types.Scene.s2c_reconstruct = PointerProperty(type=SCAN2CAD_PG_settings)
    bpy.types.Object.s2c_results = CollectionProperty(type=SCAN2CAD_PG_result)
    bpy.types.Object.s2c_results_index = IntProperty(name="Result", default=-1, update=_select_result)
    _owns_properties = True


def remove_properties() -> None:
    global _owns_properties
    if not _owns_properties:
        return
    for holder, name in ((bpy.types.Object, "s2c_results_index"), (bpy.types.Object, "s2c_results"),
                         (bpy.types.Scene, "s2c_reconstruct")):
        if hasattr(holder, name):
            delattr(holder, name)
    for cls in reversed(_PROPERTY_CLASSES):
        if getattr(cls, "is_registered", False):
            bpy.utils.unregister_class(cls)
    _owns_properties = False
