"""Exports from the UI (operators/export_ops.py), the add-on preferences and the templates'
asset library (operators/preferences.py), the run's messages as reports.

The scan is real template geometry on a floor, reconstructed with the tiny ONNX fixture
(lenient settings, as in test_reconstruct_blender); the files written by the operators
are read back by Blender's glTF importer, the project's reader and open3d's."""
from __future__ import annotations

import json
import os
import shutil

import bpy
import numpy as np
import pytest

from scan_to_cad.addon import io_scan
from scan_to_cad.addon.errors import ScanToCADError
from scan_to_cad.addon.fitting import pose_matrix, sample_surface
from scan_to_cad.addon.reconstruct import ReconstructSettings
from scan_to_cad.addon.registry import load_registry
from scan_to_cad.operators import export_ops, jobs, preferences, reconstruct_ops, templates

from helpers import FIXTURE, metadata

OFFSET = np.array([500000.0, 5000000.0, 120.0])


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A table on a floor (PLY, double coordinates far from the origin) and the tiny model."""
    d = tmp_path_factory.mktemp("export")
    reg = load_registry()
    shutil.copyfile(FIXTURE, d / "tiny.onnx")
    (d / "tiny.json").write_text(json.dumps(metadata([c.name for c in reg.subset("furniture")])))
    rng = np.random.default_rng(7)
    with templates.Evaluator(reg) as ev:
        V, F = ev("Table_1", reg.get("Table_1").defaults)
    p, _ = sample_surface(V, F, 6000, seed=1)
    M = pose_matrix(0.3, 0.4, 0.6)
    fl = rng.uniform(-2.0, 2.0, (12000, 2))
    pts = np.concatenate([p @ M[:3, :3].T + M[:3, 3], np.column_stack([fl, np.zeros(len(fl))])])
    pts = pts + rng.normal(0, 0.002, pts.shape) + OFFSET
    cols = rng.uniform(0, 1, pts.shape)
    io_scan.write_ply(d / "room.ply", pts, cols, coord_type="double")
    io_scan.write_ply(d / "floor.ply", np.column_stack([fl, rng.normal(0, 0.002, len(fl))]))
    return {"dir": d, "scan": str(d / "room.ply"), "floor": str(d / "floor.ply"), "model": str(d / "tiny.onnx"),
            "points": pts, "colors": cols}


def _settings() -> ReconstructSettings:
    return ReconstructSettings(confidence_threshold=0.0, refine=False, icp_yaw_starts=4, min_fitness=0.0,
                               min_inlier_fitness=0.0, doubtful_fitness=0.0)


def _reconstructed(files):
    scan = jobs.import_scan(files["scan"])
    job = jobs.reconstruct_scene(scan, _settings(), model_paths=[files["model"]])
    assert job.objects, "the fixture must fit at least one object"
    return scan, job


def _leftovers(folder) -> list[str]:
    return [n for n in os.listdir(folder) if n.startswith(".")]


def test_export_glb_operator_writes_a_file_the_gltf_importer_reads(files, registered_addon, tmp_path):
    scan, job = _reconstructed(files)
    out = tmp_path / "room.glb"
    assert bpy.ops.scan_to_cad.export_glb(filepath=str(out), scan=scan.name) == {"FINISHED"}
    assert out.is_file() and not _leftovers(tmp_path)
    expected = {o.name: np.array(o.matrix_world.translation) + OFFSET for o in job.objects}
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(out))
    meshes = {o.name: o for o in bpy.data.objects if o.type == "MESH"}
    assert set(meshes) == set(expected)
    for name, pos in expected.items():
        assert len(meshes[name].data.vertices) > 0
        # float32 node matrices in Blender: within a few cm at 5e6 m until the root carries the offset
        np.testing.assert_allclose(np.array(meshes[name].matrix_world.translation), pos, atol=1.0)


def test_export_deviations_ply_csv_txt_read_back(files, registered_addon, tmp_path):
    import open3d as o3d

    scan, job = _reconstructed(files)
    dev = np.empty(len(scan.data.vertices), dtype=np.float32)
    scan.data.attributes[jobs.DEVIATION_ATTRIBUTE].data.foreach_get("value", dev)
    cluster = np.empty(len(dev), dtype=np.int32)
    scan.data.attributes[jobs.CLUSTER_ATTRIBUTE].data.foreach_get("value", cluster)
    assert (dev >= 0).any() and (dev < 0).any()
    for fmt in (".ply", ".csv", ".txt"):
        assert bpy.ops.scan_to_cad.export_deviations(filepath=str(tmp_path / f"dev{fmt}"), file_format=fmt,
                                                     scan=scan.name) == {"FINISHED"}
    assert not _leftovers(tmp_path)
    # The project's reader: the points in the file's coordinates (float64), the colours.
    back = io_scan.read_scan(str(tmp_path / "dev.ply"))
    np.testing.assert_allclose(back.points + back.offset, files["points"], atol=1e-4)
    np.testing.assert_allclose(back.colors, np.round(files["colors"] * 255) / 255, atol=1e-6)
    # open3d reads the scalar fields as CloudCompare does (by name).
    pc = o3d.t.io.read_point_cloud(str(tmp_path / "dev.ply"))
    got_dev = pc.point["scalar_deviation"].numpy().ravel()
    np.testing.assert_array_equal(np.isnan(got_dev), dev < 0)
    np.testing.assert_allclose(got_dev[dev >= 0], dev[dev >= 0])
    np.testing.assert_array_equal(pc.point["scalar_cluster"].numpy().ravel(), cluster)
    for fmt, sep in ((".csv", ","), (".txt", None)):
        text = (tmp_path / f"dev{fmt}").read_text().splitlines()
        assert text[0].lower().lstrip("/") == (sep or " ").join(export_ops.DEVIATION_COLUMNS)
        table = np.loadtxt(tmp_path / f"dev{fmt}", delimiter=sep, skiprows=1)
        np.testing.assert_allclose(table[:, :3], files["points"], atol=1e-4)
        np.testing.assert_array_equal(table[:, 3:6], np.round(files["colors"] * 255))
        np.testing.assert_array_equal(np.isnan(table[:, 6]), dev < 0)
        np.testing.assert_allclose(table[dev >= 0, 6], dev[dev >= 0], atol=1e-6)
        np.testing.assert_array_equal(table[:, 7], cluster)


def test_exports_refuse_cleanly_and_never_leave_half_a_file(files, registered_addon, tmp_path, monkeypatch):
    scan = jobs.import_scan(files["scan"])
    with pytest.raises(ScanToCADError, match="no deviations yet"):
        export_ops.export_deviations(str(tmp_path / "a.ply"), scan)
    with pytest.raises(ScanToCADError, match="no fitted objects"):
        export_ops.export_reconstruction_glb(str(tmp_path / "a.glb"), scan)
    bpy.context.view_layer.objects.active = scan
    assert not bpy.ops.scan_to_cad.export_deviations.poll()
    with pytest.raises(ScanToCADError, match="must be one of"):
        export_ops.export_deviations(str(tmp_path / "a.las"), scan)
    scan, _ = _reconstructed(files)
    target = tmp_path / "kept.ply"
    target.write_bytes(b"the user's old file")

    def dies(path, *table):
        with open(path, "wb") as f:
            f.write(b"ply\nformat binary_little_endian 1.0\n")
        raise ScanToCADError("disk full")

    monkeypatch.setattr(export_ops, "write_deviations", dies)
    with pytest.raises(ScanToCADError, match="disk full"):
        export_ops.export_deviations(str(target), scan)
    assert target.read_bytes() == b"the user's old file" and not _leftovers(tmp_path)
    monkeypatch.undo()
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if not os.access(ro, os.W_OK):  # root writes anywhere: nothing to check then
            with pytest.raises(ScanToCADError, match="Cannot write"):
                export_ops.export_deviations(str(ro / "d.ply"), scan)
    finally:
        ro.chmod(0o700)


def test_menus_panel_and_preferences_register_and_unregister_cleanly():
    import scan_to_cad

    before = [(lib.name, lib.path) for lib in bpy.context.preferences.filepaths.asset_libraries]
    scan_to_cad.register()
    try:
        assert preferences.SCAN2CAD_AP_preferences.is_registered and export_ops.SCAN2CAD_PT_export.is_registered
        assert preferences.SCAN2CAD_AP_preferences.bl_idname == "scan_to_cad"
        draw = bpy.types.TOPBAR_MT_file_export._dyn_ui_initialize()
        assert export_ops._menu_export in draw
        lib = preferences.find_asset_library()
        assert lib is not None and lib.name == preferences.ASSET_LIBRARY
        assert os.path.samefile(lib.path, preferences.TEMPLATES_DIR)
        # the add-on is registered, not enabled: the preferences' defaults answer
        assert preferences.get().deviations_format == ".ply" and preferences.model_paths() is None
    finally:
        scan_to_cad.unregister()
    assert not preferences.SCAN2CAD_AP_preferences.is_registered and not export_ops.SCAN2CAD_PT_export.is_registered
    assert export_ops._menu_export not in bpy.types.TOPBAR_MT_file_export._dyn_ui_initialize()
    assert [(lib.name, lib.path) for lib in bpy.context.preferences.filepaths.asset_libraries] == before


def test_a_library_the_user_made_is_neither_doubled_nor_removed():
    import scan_to_cad

    libs = bpy.context.preferences.filepaths.asset_libraries
    mine = libs.new(name="My Templates", directory=preferences.TEMPLATES_DIR)
    try:
        scan_to_cad.register()
        scan_to_cad.unregister()
        hits = [lib.name for lib in libs if os.path.realpath(lib.path) == os.path.realpath(preferences.TEMPLATES_DIR)]
        assert hits == ["My Templates"]
    finally:
        libs.remove(mine)


def test_the_library_holds_the_templates_as_assets():
    reg = load_registry()
    blends = sorted(n for n in os.listdir(preferences.TEMPLATES_DIR) if n.endswith(".blend"))
    assert blends and os.path.isfile(os.path.join(preferences.TEMPLATES_DIR, "blender_assets.cats.txt"))
    names = set()
    for b in blends:
        with bpy.data.libraries.load(os.path.join(preferences.TEMPLATES_DIR, b), assets_only=True) as (src, _):
            names |= set(src.node_groups) | set(src.objects)
    assert {c.node_group for c in reg.subset("furniture")} <= names


def test_model_folder_of_the_preferences(files, tmp_path):
    class Prefs:
        model_folder = str(tmp_path)

    real = preferences.get
    preferences.get = lambda context=None: Prefs()
    try:
        with pytest.raises(ScanToCADError, match="holds no furniture.onnx or robot.onnx"):
            preferences.model_paths()
        shutil.copyfile(files["model"], tmp_path / "furniture.onnx")
        assert preferences.model_paths() == [str(tmp_path / "furniture.onnx")]
        assert preferences.model_paths("//x.onnx") == [bpy.path.abspath("//x.onnx")]
    finally:
        preferences.get = real


def test_reconstruct_reports_the_runs_messages(files, registered_addon, capfd):
    scan = jobs.import_scan(files["floor"])
    capfd.readouterr()
    assert bpy.ops.scan_to_cad.reconstruct(scan=scan.name, model_file=files["model"]) == {"FINISHED"}
    out = capfd.readouterr().out
    assert "Info: Reconstructed 0 object(s)" in out  # Blender prints an operator's reports in background mode
    assert "Warning: No object-sized clusters were found in the scan" in out
    reports = []
    job = jobs.reconstruct_scene(scan, _settings(), model_paths=[files["model"]])
    reconstruct_ops.report_run(lambda kind, text: reports.append((kind, text)), job)
    assert job.result.messages and reports == [({"INFO"}, jobs.summary(job))] + [
        ({"WARNING"}, m) for m in job.result.messages]


def test_the_deviations_file_name_follows_the_chosen_format():
    from types import SimpleNamespace

    check = export_ops.SCAN2CAD_OT_export_deviations.check
    op = SimpleNamespace(filepath="/tmp/room.ply", file_format=".csv")
    assert check(op, None) and op.filepath == "/tmp/room.csv"
    assert not check(op, None)  # already right
    op = SimpleNamespace(filepath="/tmp/room.v2", file_format=".txt")
    assert check(op, None) and op.filepath == "/tmp/room.v2.txt"
    op = SimpleNamespace(filepath="/tmp/", file_format=".ply")
    assert not check(op, None) and op.filepath == "/tmp/"


def test_cli_deviations_ply_with_the_other_outputs(files, tmp_path):
    """reconstruct --deviations-ply: the scan's points in the file's coordinates with
    scalar_deviation / scalar_cluster agreeing with the report; a wrong extension is refused
    before the work, and a failed run keeps the older files."""
    import subprocess
    import sys

    import open3d as o3d

    from helpers import REPO_ROOT, read_report

    out = tmp_path / "o"
    lenient = ["confidence_threshold=0", "refine=false", "icp_yaw_starts=4", "min_fitness=0",
               "min_inlier_fitness=0", "doubtful_fitness=0"]

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "scan_to_cad", "reconstruct", *args, "--model-file",
                               files["model"], *[f"--setting={s}" for s in lenient]],
                              capture_output=True, text=True, cwd=REPO_ROOT, timeout=600)

    r = cli(files["scan"], "-o", str(out / "r.blend"), "--report", str(out / "r.json"),
            "--deviations-ply", str(out / "r.ply"))
    assert r.returncode == 0, r.stderr[-3000:]
    assert str(out / "r.ply") in r.stdout and not _leftovers(out)
    rep = read_report(out / "r.json")
    assert rep["objects"]
    pc = o3d.t.io.read_point_cloud(str(out / "r.ply"))
    dev = pc.point["scalar_deviation"].numpy().ravel()
    cluster = pc.point["scalar_cluster"].numpy().ravel()
    back = io_scan.read_scan(str(out / "r.ply"))
    np.testing.assert_allclose(back.points + back.offset, files["points"], atol=1e-4)
    for i, o in enumerate(rep["objects"]):
        mine = cluster == i
        assert int(mine.sum()) == o["n_points"]
        assert abs(float(np.nanmean(dev[mine])) - o["mean_deviation"]) < 1e-4
    assert np.isnan(dev[cluster >= len(rep["objects"])]).all() and np.isnan(dev[cluster < 0]).all()
    # A wrong extension: one clear line, exit 2, nothing written or replaced.
    before = (out / "r.ply").read_bytes()
    r = cli(files["scan"], "-o", str(out / "r.blend"), "--deviations-ply", str(out / "r.csv"))
    assert r.returncode == 2 and "deviations PLY must be a .ply file" in r.stderr and "Traceback" not in r.stderr
    r = cli(files["floor"][:-4] + "_missing.ply", "-o", str(out / "r.blend"), "--deviations-ply", str(out / "r.ply"))
    assert r.returncode == 2 and (out / "r.ply").read_bytes() == before and not _leftovers(out)


def test_glb_extras_are_objects_and_each_material_kind_is_written_once(files, registered_addon, tmp_path):
    """The .glb's JSON chunk: every node's s2c_params / s2c_network_params are JSON objects
    (the .blend keeps its JSON text); template files that each bring S2C_Wood, S2C_Metal... give
    one material per kind in the scene and in the file, not one per template or object."""
    from scan_to_cad.addon.io_scan import glb
    from scan_to_cad.operators import export, scene

    reg = load_registry()
    for name in ("Table_2", "Table_3", "Chair_2"):  # earlier runs appended these groups and their materials
        templates.load_node_group(name, reg)
    assert any(scene._COPY_SUFFIX.match(m.name) for m in bpy.data.materials)
    scan, job = _reconstructed(files)  # the real apply path merges the copies
    assert not [m.name for m in bpy.data.materials if scene._COPY_SUFFIX.match(m.name)]
    for g in bpy.data.node_groups:
        for n in g.nodes:
            if n.bl_idname == "GeometryNodeSetMaterial" and n.inputs["Material"].default_value is not None:
                assert n.inputs["Material"].default_value.name in bpy.data.materials
    coll = job.collection
    extra = [templates.instantiate(name, reg.get(name).defaults, coll, f"{name} extra", registry=reg)
             for name in ("Table_2", "Table_3", "Chair_2")]
    for o in extra:
        o["s2c_params"] = json.dumps(reg.get(o["s2c_class"]).as_dict(reg.get(o["s2c_class"]).defaults))
    objects = job.objects + extra
    kinds = {m.name for o in objects for g in [o.modifiers[0].node_group] for n in g.nodes
             if n.bl_idname == "GeometryNodeSetMaterial" and (m := n.inputs["Material"].default_value)}
    texts = {o.name: o["s2c_params"] for o in objects}
    path = export.export_glb(str(tmp_path / "all.glb"), objects, scan)
    doc, _ = glb.read_glb(path)
    names = [m["name"] for m in doc["materials"]]
    assert sorted(names) == sorted(kinds) and len(set(names)) == len(names)  # one per kind
    assert {"S2C_Wood", "S2C_Metal"} <= set(names)
    nodes = {n["name"]: n for n in doc["nodes"] if "extras" in n and "s2c_class" in n["extras"]}
    assert set(nodes) == {o.name for o in objects}
    for o in objects:
        ex = nodes[o.name]["extras"]
        assert isinstance(ex["s2c_params"], dict) and ex["s2c_params"] == pytest.approx(json.loads(texts[o.name]))
        assert o["s2c_params"] == texts[o.name]  # the object keeps its JSON text
    assert isinstance(nodes[job.objects[0].name]["extras"]["s2c_network_params"], dict)
    assert nodes[job.objects[0].name]["extras"]["s2c_class"] == job.objects[0]["s2c_class"]


def test_preferences_give_model_threads_and_the_import_defaults(files, registered_addon, tmp_path):
    """Model Threads reaches onnxruntime; Import Scan takes its unit, up axis, decimation and
    radius from the preferences unless the caller sets them; the registered properties' defaults
    are the ones used where the add-on is not enabled."""
    rna = preferences.SCAN2CAD_AP_preferences.bl_rna.properties
    for name in ("threads", *preferences.IMPORT_DEFAULTS.values()):
        assert rna[name].default == pytest.approx(getattr(preferences._Defaults, name)), name
    scan = jobs.import_scan(files["floor"])

    class Prefs(preferences._Defaults):
        threads = 3
        import_up_axis = "+y"
        import_voxel_size = 0.1
        point_radius = 0.01

    real = preferences.get
    preferences.get = lambda context=None: Prefs()
    try:
        job = jobs.prepare_reconstruction(scan, _settings(), model_paths=[files["model"]])
        assert [m.session.get_session_options().intra_op_num_threads for m in job.models.values()] == [3]
        assert bpy.ops.scan_to_cad.import_scan(filepath=files["floor"]) == {"FINISHED"}
        obj = bpy.context.active_object
        assert obj["s2c_up_axis"] == "+y" and obj["s2c_decimation"][0] == pytest.approx(0.1)
        assert len(obj.data.vertices) < len(scan.data.vertices)
        assert bpy.ops.scan_to_cad.import_scan(filepath=files["floor"], up_axis="+z",
                                               voxel_size=0.0) == {"FINISHED"}
        obj = bpy.context.active_object
        assert obj["s2c_up_axis"] == "+z" and "s2c_decimation" not in obj  # the caller's values win
        assert len(obj.data.vertices) == len(scan.data.vertices)
    finally:
        preferences.get = real
