"""The add-on's preferences (Edit > Preferences > Add-ons > Scan to CAD) and the asset
library that shows the templates (templates_blend/, marked as assets in their catalogs)
in the Asset Browser: added on register where no library points there yet, removed on
unregister only where it is the one this add-on names."""
from __future__ import annotations

import os

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty

from ..addon.errors import ScanToCADError
from ..addon.import_options import UP_AXES
from ..addon.io_scan import UNITS
from ..addon.models import MODEL_NAMES
from . import properties

#: The add-on's module: "scan_to_cad" from the repository, "bl_ext.<repo>.scan_to_cad" installed.
ADDON = __package__.rpartition(".")[0]
TEMPLATES_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "templates_blend")
ASSET_LIBRARY = "Scan to CAD Templates"
DEVIATIONS_FORMATS = [(".ply", "PLY", "PLY with the scalar fields scalar_deviation and scalar_cluster"),
                      (".csv", "CSV", "x,y,z,r,g,b,deviation,cluster"),
                      (".txt", "ASCII text", "x y z r g b deviation cluster (CloudCompare's ASCII cloud)")]


def _asset_library_changed(self, context):
    if self.asset_library:
        add_asset_library()
    else:
        remove_asset_library()


#: Reconstruct Scene's setting -> the preference that gives its default: every sidebar setting
#: (properties.settings_properties, from ReconstructSettings' declaration) but the model file.
RECONSTRUCT_DEFAULTS = {name: f"reconstruct_{name}" for name in properties.SETTING_NAMES if name != "model_file"}


def _reconstruct_properties() -> dict:
    """The preferences' Reconstruct defaults: the sidebar's own properties, renamed."""
    props = properties.settings_properties()
    return {pref: props[name] for name, pref in RECONSTRUCT_DEFAULTS.items()}


class SCAN2CAD_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = ADDON

    model_folder: StringProperty(
        name="Model Folder", subtype="DIR_PATH", default="",
        description="Folder with your own furniture.onnx / robot.onnx (each with its .json), used instead "
                    "of the installed models when Reconstruct Scene names no model file")
    deviations_format: EnumProperty(name="Deviations Format", items=DEVIATIONS_FORMATS, default=".ply",
                                    description="File format Export Deviations offers first")
    asset_library: BoolProperty(
        name="Templates in the Asset Browser", default=True, update=_asset_library_changed,
        description=f"Register the asset library '{ASSET_LIBRARY}' pointing at the add-on's template files")
    threads: IntProperty(
        name="Model Threads", default=2, min=1, max=64,
        description="Threads each identification model (onnxruntime) uses; the fit loop keeps one")
    # Defaults of Import Scan (each can be changed in the import's own options).
    import_unit: EnumProperty(name="Unit", items=[(u, u, f"Coordinates in {u}") for u in UNITS], default="m",
                              description="Length unit Import Scan offers first")
    import_up_axis: EnumProperty(name="Up Axis", items=[(a, a, "") for a in UP_AXES], default="auto",
                                 description="Up axis Import Scan offers first")
    import_voxel_size: FloatProperty(name="Decimate (Voxel)", default=0.0, min=0.0, soft_max=0.05,
                                     unit="LENGTH", precision=3,
                                     description="Decimation voxel Import Scan offers first (0: every point)")
    point_radius: FloatProperty(name="Point Radius", default=0.005, min=0.0001, soft_max=0.1, unit="LENGTH",
                                description="Point radius Import Scan offers first")
    # Defaults of Reconstruct Scene's settings (new scenes and the operator's unset options take them).
    __annotations__.update(_reconstruct_properties())

    def draw(self, context):
        col = self.layout.column()
        col.use_property_split = True
        col.prop(self, "model_folder")
        col.prop(self, "threads")
        col.prop(self, "deviations_format")
        col.prop(self, "asset_library")
        col = self.layout.column(heading="Import Scan")
        col.use_property_split = True
        for name in IMPORT_DEFAULTS.values():
            col.prop(self, name)
        box = self.layout.box()
        box.label(text="Reconstruct Scene: defaults of new scenes and of scripts' runs")
        col = box.column()
        col.use_property_split = True
        for name in RECONSTRUCT_DEFAULTS.values():
            col.prop(self, name)
        box.operator(SCAN2CAD_OT_reset_default_settings.bl_idname, icon="LOOP_BACK")


#: Import Scan's option -> the preference that gives its default.
IMPORT_DEFAULTS = {"unit": "import_unit", "up_axis": "import_up_axis", "voxel_size": "import_voxel_size",
                   "point_radius": "point_radius"}


class _Defaults:
    """The preferences' defaults where the add-on is registered but not enabled (scripts, tests)."""
    model_folder = ""
    deviations_format = ".ply"
    asset_library = True
    threads = 2
    import_unit = "m"
    import_up_axis = "auto"
    import_voxel_size = 0.0
    point_radius = 0.005


for _pref, _prop in _reconstruct_properties().items():  # the declared defaults (ReconstructSettings')
    setattr(_Defaults, _pref, _prop.keywords["default"])


def get(context=None):
    """The add-on's preferences, or their defaults."""
    context = context or bpy.context
    addon = context.preferences.addons.get(ADDON)
    return addon.preferences if addon is not None and addon.preferences is not None else _Defaults()


def model_paths(model_file: str = "", context=None) -> list[str] | None:
    """The model files a reconstruction uses: `model_file`, else the models in the preferences'
    model folder, else None (the installed ones)."""
    if model_file:
        return [bpy.path.abspath(model_file)]
    folder = bpy.path.abspath(get(context).model_folder) if get(context).model_folder else ""
    if not folder:
        return None
    paths = [os.path.join(folder, f"{name}.onnx") for name in MODEL_NAMES]
    paths = [p for p in paths if os.path.isfile(p)]
    if not paths:
        raise ScanToCADError(f"The model folder of the preferences, '{folder}', holds no "
                             f"{' or '.join(n + '.onnx' for n in MODEL_NAMES)}.")
    return paths


# ---------------------------------------------------------------- Reconstruct defaults
def reconstruct_defaults(context=None) -> dict:
    """{setting: the preferences' default} for Reconstruct Scene (RECONSTRUCT_DEFAULTS)."""
    prefs = get(context)
    return {name: getattr(prefs, pref) for name, pref in RECONSTRUCT_DEFAULTS.items()}


def take_reconstruct_defaults(op, context=None) -> None:
    """The preferences' defaults for the settings an operator's caller did not set (the sidebar
    sets all of them from the scene; a script may set none)."""
    for name, value in reconstruct_defaults(context).items():
        if not op.properties.is_property_set(name):
            setattr(op, name, value)


def fill_scene_settings(scene, context=None, reset: bool = False) -> int:
    """Give a scene's Reconstruct settings that were never set (a new scene; every one with
    `reset`) the preferences' defaults; returns how many were set."""
    settings = getattr(scene, "s2c_reconstruct", None)
    if settings is None:
        return 0
    n = 0
    for name, value in reconstruct_defaults(context).items():
        if reset or not settings.is_property_set(name):
            setattr(settings, name, value)
            n += 1
    return n


def _fill_all() -> None:
    """Every scene's unset settings (a file loaded, the add-on registered)."""
    try:
        scenes = list(bpy.data.scenes)
    except AttributeError:  # bpy.data is restricted while add-ons register at start-up
        return
    for scene in scenes:
        fill_scene_settings(scene)


@bpy.app.handlers.persistent
def _on_load(*_args) -> None:
    _fill_all()


@bpy.app.handlers.persistent
def _on_update(scene, _depsgraph=None) -> None:
    """A new scene (Scene > New) is evaluated once it is shown: its settings are filled then."""
    settings = getattr(scene, "s2c_reconstruct", None)
    if settings is not None and not all(settings.is_property_set(n) for n in RECONSTRUCT_DEFAULTS):
        fill_scene_settings(scene)


class SCAN2CAD_OT_reset_settings(bpy.types.Operator):
    """Set this scene's Reconstruct settings to the defaults of the add-on's preferences"""

    bl_idname = "scan_to_cad.reset_settings"
    bl_label = "Reset to Defaults"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        fill_scene_settings(context.scene, context, reset=True)
        return {"FINISHED"}


class SCAN2CAD_OT_save_default_settings(bpy.types.Operator):
    """Make this scene's Reconstruct settings the defaults of new scenes (the add-on's preferences)"""

    bl_idname = "scan_to_cad.save_default_settings"
    bl_label = "Save as Defaults"

    def execute(self, context):
        prefs = get(context)
        if isinstance(prefs, _Defaults):
            self.report({"ERROR"}, "Enable the Scan to CAD add-on to keep default settings.")
            return {"CANCELLED"}
        settings = context.scene.s2c_reconstruct
        for name, pref in RECONSTRUCT_DEFAULTS.items():
            setattr(prefs, pref, getattr(settings, name))
        context.preferences.is_dirty = True  # kept by auto-save or Save Preferences
        return {"FINISHED"}


class SCAN2CAD_OT_reset_default_settings(bpy.types.Operator):
    """Set the default Reconstruct settings back to the add-on's own (ReconstructSettings')"""

    bl_idname = "scan_to_cad.reset_default_settings"
    bl_label = "Reset to the Add-on's Defaults"

    def execute(self, context):
        prefs = get(context)
        if not isinstance(prefs, _Defaults):
            for pref in RECONSTRUCT_DEFAULTS.values():
                prefs.property_unset(pref)
            context.preferences.is_dirty = True
        return {"FINISHED"}


def draw_settings_buttons(layout) -> None:
    """The sidebar's row under the Reconstruct settings."""
    row = layout.row(align=True)
    row.operator(SCAN2CAD_OT_reset_settings.bl_idname, icon="LOOP_BACK")
    row.operator(SCAN2CAD_OT_save_default_settings.bl_idname, icon="PREFERENCES")


# ---------------------------------------------------------------- asset library
def _libraries():
    return bpy.context.preferences.filepaths.asset_libraries


def _same_dir(a: str, b: str) -> bool:
    return os.path.normcase(os.path.realpath(bpy.path.abspath(a))) == os.path.normcase(os.path.realpath(b))


def find_asset_library():
    """The library that shows the templates (any name), or None."""
    return next((lib for lib in _libraries() if _same_dir(lib.path, TEMPLATES_DIR)), None)


def add_asset_library():
    """Point an asset library named ASSET_LIBRARY at the templates unless one points there."""
    lib = find_asset_library()
    if lib is None and os.path.isdir(TEMPLATES_DIR):
        lib = _libraries().new(name=ASSET_LIBRARY, directory=TEMPLATES_DIR)
    return lib


def remove_asset_library() -> None:
    """Remove the library this add-on adds (its name and the templates' folder), nothing else."""
    for lib in list(_libraries()):
        if lib.name == ASSET_LIBRARY and _same_dir(lib.path, TEMPLATES_DIR):
            _libraries().remove(lib)


_HANDLERS = ((bpy.app.handlers.load_post, _on_load), (bpy.app.handlers.depsgraph_update_post, _on_update))


def register_extra() -> None:
    if get().asset_library:
        add_asset_library()
    for handlers, fn in _HANDLERS:
        if fn not in handlers:
            handlers.append(fn)
    if not bpy.app.background:  # the open file's scenes, once the add-on's scene settings exist
        bpy.app.timers.register(_fill_all, first_interval=0.0)


def unregister_extra() -> None:
    for handlers, fn in _HANDLERS:
        if fn in handlers:
            handlers.remove(fn)
    remove_asset_library()


CLASSES = [SCAN2CAD_AP_preferences, SCAN2CAD_OT_reset_settings, SCAN2CAD_OT_save_default_settings,
           SCAN2CAD_OT_reset_default_settings]
