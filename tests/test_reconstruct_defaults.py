"""Default Reconstruct settings in the add-on's preferences (operators/preferences.py): declared
from ReconstructSettings through the sidebar's properties, taken by new scenes, loaded files and
the operator's unset options, with Reset to Defaults / Save as Defaults; the real add-on enabled
through addon_utils, as Blender's Preferences do."""
from __future__ import annotations

import json

import bpy
import numpy as np
import pytest

from scan_to_cad.addon import io_scan
from scan_to_cad.addon.reconstruct import settings as st
from scan_to_cad.addon.registry import load_registry
from scan_to_cad.operators import jobs, preferences, properties

from helpers import metadata, write_tiny_model

ADDON = preferences.ADDON


@pytest.fixture
def enabled_addon():
    """The add-on enabled as the Preferences' checkbox does; its real preferences."""
    import addon_utils

    def fail(exc):
        raise exc

    addon_utils.enable(ADDON, default_set=True, handle_error=fail)
    try:
        yield bpy.context.preferences.addons[ADDON].preferences
    finally:
        addon_utils.disable(ADDON, default_set=True)


@pytest.fixture(scope="module")
def floor(tmp_path_factory):
    """A floor-only scan (a quick run: nothing to fit) and the tiny model."""
    d = tmp_path_factory.mktemp("defaults")
    write_tiny_model(str(d / "tiny.onnx"))
    (d / "tiny.json").write_text(json.dumps(metadata([c.name for c in load_registry().subset("furniture")])))
    rng = np.random.default_rng(3)
    fl = rng.uniform(-2.0, 2.0, (8000, 2))
    io_scan.write_ply(str(d / "floor.ply"), np.column_stack([fl, rng.normal(0, 0.002, len(fl))]))
    return {"scan": str(d / "floor.ply"), "model": str(d / "tiny.onnx")}


def _same_property(a, b) -> None:
    assert (a.type, a.name, a.description, a.subtype, a.unit) == (b.type, b.name, b.description, b.subtype, b.unit)
    if a.type == "ENUM":
        assert [i.identifier for i in a.enum_items] == [i.identifier for i in b.enum_items]
        assert a.default == b.default
    elif a.type in ("INT", "FLOAT"):
        assert (a.hard_min, a.hard_max, a.soft_min, a.soft_max) == (b.hard_min, b.hard_max, b.soft_min, b.soft_max)
        assert a.default == b.default
    else:
        assert a.default == b.default


def test_each_sidebar_setting_has_its_default_in_the_preferences(registered_addon):
    """One declaration: the preference of each sidebar setting is the sidebar's property (its
    type, range, unit, items, default: ReconstructSettings'), and the unenabled add-on answers those."""
    prefs_rna = preferences.SCAN2CAD_AP_preferences.bl_rna.properties
    scene_rna = properties.SCAN2CAD_PG_settings.bl_rna.properties
    assert set(preferences.RECONSTRUCT_DEFAULTS) == set(properties.SETTING_NAMES) - {"model_file"}
    assert {f.name for f in st.user_knobs()} <= set(preferences.RECONSTRUCT_DEFAULTS)
    for name, pref in preferences.RECONSTRUCT_DEFAULTS.items():
        _same_property(prefs_rna[pref], scene_rna[name])
    declared = {f.name: f.default for f in st.user_knobs()}
    got = preferences.reconstruct_defaults()  # registered, not enabled: the declared defaults
    assert {k: got[k] for k in declared} == pytest.approx(declared)
    assert got["advanced"] == "" and got["deviation_range"] == pytest.approx(jobs.DEFAULT_DEVIATION_RANGE)


def test_new_scenes_and_loaded_files_take_the_defaults_a_users_value_stays(enabled_addon, tmp_path):
    prefs = enabled_addon
    prefs.reconstruct_voxel_size = 0.03
    prefs.reconstruct_approximate_fits = False
    prefs.reconstruct_up_axis = "+z"
    prefs.reconstruct_advanced = '{"refine_evaluations": 10}'
    # a file with one setting the user chose and the others never set
    s = bpy.context.scene.s2c_reconstruct
    for name in preferences.RECONSTRUCT_DEFAULTS:
        s.property_unset(name)
    s.cluster_eps = 0.12
    path = str(tmp_path / "room.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)  # load_post
    s = bpy.context.scene.s2c_reconstruct
    assert s.cluster_eps == pytest.approx(0.12)  # the user's own
    assert s.voxel_size == pytest.approx(0.03) and not s.approximate_fits and s.up_axis == "+z"
    assert s.advanced == '{"refine_evaluations": 10}' and s.min_cluster_points == 120
    # a new scene is filled at its first update (a scan imported into it)
    bpy.ops.scene.new(type="NEW")
    new = bpy.context.scene
    assert not new.s2c_reconstruct.is_property_set("voxel_size")
    jobs.import_scan(io_scan_file(tmp_path))
    assert new.s2c_reconstruct.is_property_set("voxel_size") and new.s2c_reconstruct.voxel_size == pytest.approx(0.03)
    # Reset to Defaults: every setting of this scene back to the preferences'
    new.s2c_reconstruct.voxel_size, new.s2c_reconstruct.cluster_eps = 0.05, 0.2
    assert bpy.ops.scan_to_cad.reset_settings() == {"FINISHED"}
    assert new.s2c_reconstruct.voxel_size == pytest.approx(0.03)
    assert new.s2c_reconstruct.cluster_eps == pytest.approx(st.ReconstructSettings().cluster_eps)
    # Save as Defaults, then the add-on's own defaults back
    new.s2c_reconstruct.cluster_eps = 0.11
    assert bpy.ops.scan_to_cad.save_default_settings() == {"FINISHED"}
    assert prefs.reconstruct_cluster_eps == pytest.approx(0.11) and prefs.reconstruct_voxel_size == pytest.approx(0.03)
    assert bpy.ops.scan_to_cad.reset_default_settings() == {"FINISHED"}
    declared = st.ReconstructSettings()
    assert prefs.reconstruct_voxel_size == pytest.approx(declared.voxel_size)
    assert prefs.reconstruct_cluster_eps == pytest.approx(declared.cluster_eps) and prefs.reconstruct_advanced == ""


def io_scan_file(folder) -> str:
    path = str(folder / "few.ply")
    io_scan.write_ply(path, np.random.default_rng(0).uniform(0, 1, (300, 3)))
    return path


def test_the_operator_takes_the_defaults_for_the_options_its_caller_did_not_set(enabled_addon, floor):
    prefs = enabled_addon
    scan = jobs.import_scan(floor["scan"])
    prefs.reconstruct_deviation_range = 0.123
    assert bpy.ops.scan_to_cad.reconstruct(scan=scan.name, model_file=floor["model"]) == {"FINISHED"}
    assert scan["s2c_deviation_range"] == pytest.approx(0.123)
    assert bpy.ops.scan_to_cad.reconstruct(scan=scan.name, model_file=floor["model"],
                                           deviation_range=0.05) == {"FINISHED"}
    assert scan["s2c_deviation_range"] == pytest.approx(0.05)  # the caller's value wins
    prefs.reconstruct_voxel_size = 0.0  # a default out of range reaches the settings' check
    with pytest.raises(RuntimeError, match="voxel_size"):
        bpy.ops.scan_to_cad.reconstruct(scan=scan.name, model_file=floor["model"])
    prefs.property_unset("reconstruct_voxel_size")
    prefs.reconstruct_advanced = '{"refine_evaluations": -1}'
    with pytest.raises(RuntimeError, match="refine_evaluations"):
        bpy.ops.scan_to_cad.reconstruct(scan=scan.name, model_file=floor["model"])
    assert bpy.ops.scan_to_cad.reconstruct(scan=scan.name, model_file=floor["model"], advanced="") == {"FINISHED"}
