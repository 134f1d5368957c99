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


def register_extra() -> None:
    if get().asset_library:
        add_asset_library()


def unregister_extra() -> None:
    remove_asset_library()


CLASSES = [SCAN2CAD_AP_preferences]
