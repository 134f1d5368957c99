"""Reconstruct Scene in Blender: job, operator, worker thread, results list, deviations, CLI.

The scan is real template geometry (the registry's node groups evaluated by
operators.templates.Evaluator, placed on a floor and sampled into points with
noise). The model is the tiny real ONNX fixture (tests/data): its predictions
are poor, so these tests run with confidence threshold 0 and check the
plumbing (objects, modifiers, attributes, replacement, rollback, files), not the
quality of the identification (the benchmark does that).
"""
from __future__ import annotations

import json
import re
import os
import shutil
import subprocess
import sys
import threading

import bpy
import numpy as np
import pytest

from scan_to_cad.addon.errors import Cancelled, ScanToCADError
from scan_to_cad.addon.fitting import pose_matrix, sample_surface
from scan_to_cad.addon.io_scan import write_ply
from scan_to_cad.addon.reconstruct import ReconstructSettings
from scan_to_cad.addon.registry import load_registry
from scan_to_cad.operators import bridge, jobs, templates

from helpers import FIXTURE, REPO_ROOT, check_report, metadata, read_report, scene_snapshot

LAYOUT = [("Table_1", (0.3, 0.9, 0.5)), ("Chair_1", (2.0, -0.8, -0.5))]


# The tiny model's templates fit badly: keep them instead of rejecting them as poor fits.
LENIENT = {"min_fitness": 0.0, "min_inlier_fitness": 0.0, "doubtful_fitness": 0.0}


def fast(**kw) -> ReconstructSettings:
    kw.setdefault("confidence_threshold", 0.0)  # the tiny model is never confident
    kw.setdefault("refine", False)
    kw.setdefault("icp_yaw_starts", 4)
    return ReconstructSettings(**{**LENIENT, **kw})


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A synthetic room scan (PLY) and the tiny model (+ metadata) on disk."""
    d = tmp_path_factory.mktemp("recon")
    reg = load_registry()
    names = [c.name for c in reg.subset("furniture")]
    shutil.copyfile(FIXTURE, d / "tiny.onnx")
    (d / "tiny.json").write_text(json.dumps(metadata(names)))
    rng = np.random.default_rng(100001)
    parts = []
    with templates.Evaluator(reg) as ev:
        for k, (name, pose) in enumerate(LAYOUT):
            V, F = ev(name, reg.get(name).defaults)
            p, _ = sample_surface(V, F, 6000, seed=k)
            M = pose_matrix(*pose)
            parts.append(p @ M[:3, :3].T + M[:3, 3])
    fl = rng.uniform(-2.0, 2.0, (15000, 2))
    parts.append(np.column_stack([fl, np.zeros(len(fl))]))
    pts = np.concatenate(parts) + rng.normal(0, 0.002, (sum(map(len, parts)), 3))
    cols = rng.uniform(0, 1, pts.shape)
    write_ply(d / "room.ply", pts, cols)
    write_ply(d / "geo.ply", pts + [10000.0, 20000.0, 0.0], cols, coord_type="double")
    write_ply(d / "few.ply", pts[:50], cols[:50])
    floor = np.column_stack([fl, rng.normal(0, 0.002, len(fl))])
    write_ply(d / "floor.ply", floor)
    return {"dir": d, "scan": str(d / "room.ply"), "geo": str(d / "geo.ply"), "few": str(d / "few.ply"),
            "floor": str(d / "floor.ply"),
            "model": str(d / "tiny.onnx"), "n": len(pts)}


def _scan(files, key="scan", name=None):
    obj = jobs.import_scan(files[key])
    if name:
        obj.name = obj.data.name = name
    return obj


def _user_object():
    mesh = bpy.data.meshes.new("UserMesh")
    mesh.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [(0, 1, 2)])
    obj = bpy.data.objects.new("UserThing", mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def _attr(obj, name, dtype=np.float32, width=1):
    a = obj.data.attributes[name]
    out = np.empty(len(a.data) * width, dtype=dtype)
    field = {1: "value", 4: "color"}[width]
    a.data.foreach_get(field, out)
    return out.reshape(-1, width) if width > 1 else out


def _run(obj, files, **kw):
    return jobs.reconstruct_scene(obj, fast(**kw), model_paths=[files["model"]])


def test_job_creates_collection_with_live_templates(files):
    scan = _scan(files)
    scan.location = (1.0, -2.0, 0.5)  # results follow the scan's placement
    scan.rotation_euler = (0.0, 0.0, 0.4)
    bpy.context.view_layer.update()
    pts_before = bridge.object_points(scan)
    col_before = bridge.object_colors(scan)
    job = _run(scan, files)
    res = job.result
    assert len(res.objects) >= 1
    coll = bpy.data.collections["room CAD"]
    assert coll.name in bpy.context.scene.collection.children
    assert coll == jobs.cad_collection(scan)
    assert len(coll.objects) == len(res.objects) == len(job.objects)
    reg = load_registry()
    depsgraph = bpy.context.evaluated_depsgraph_get()
    for o, fo in zip(job.objects, res.objects):
        mod = o.modifiers[0]
        assert mod.type == "NODES" and mod.node_group.get("s2c_class") == fo.class_name
        assert o["s2c_class"] == fo.class_name and o["s2c_scan"] == "room"
        params = json.loads(o["s2c_params"])
        assert list(params) == reg.get(fo.class_name).param_names
        live = templates.read_modifier_params(o, fo.class_name)
        for k, v in params.items():
            assert live[k] == pytest.approx(v, abs=1e-4)
        for key in ("s2c_confidence", "s2c_rmse", "s2c_mean_dev", "s2c_max_dev"):
            assert isinstance(o[key], float)
        assert o["s2c_mean_dev"] == pytest.approx(fo.mean_dev)
        assert o["s2c_network_class"] == (fo.network_class or fo.class_name)
        assert bool(o["s2c_touches_floor"]) == fo.touches_floor
        expect = np.array(scan.matrix_world) @ fo.matrix
        np.testing.assert_allclose(np.array(o.matrix_world), expect, atol=1e-5)
        assert len(o.evaluated_get(depsgraph).data.vertices) > 0  # the modifier is live
    # The scan's points and colours are untouched; per-point results were added.
    np.testing.assert_array_equal(bridge.object_points(scan), pts_before)
    np.testing.assert_array_equal(bridge.object_colors(scan), col_before)
    assert scan.data.color_attributes.active_color.name == bridge.COLOR_ATTRIBUTE
    dev = _attr(scan, jobs.DEVIATION_ATTRIBUTE)
    lab = _attr(scan, jobs.CLUSTER_ATTRIBUTE, np.int32)
    assert len(dev) == len(lab) == files["n"]
    fitted = np.zeros(files["n"], bool)
    for i, fo in enumerate(res.objects):
        np.testing.assert_allclose(dev[fo.point_indices], fo.deviations, atol=1e-6)
        assert np.all(lab[fo.point_indices] == i)
        fitted[fo.point_indices] = True
    assert np.all(dev[~fitted] == jobs.NO_DEVIATION) and np.all(dev[fitted] >= 0)
    assert np.all(lab[~fitted] < 0) or len(res.unidentified) > 0
    rgba = _attr(scan, jobs.DEVIATION_COLOR_ATTRIBUTE, width=4)
    assert rgba.shape == (files["n"], 4)
    np.testing.assert_allclose(rgba[dev < 0, :3], 0.5)  # grey where nothing was fitted
    far = dev >= jobs.DEFAULT_DEVIATION_RANGE
    if far.any():
        np.testing.assert_allclose(rgba[far, :3], [[1.0, 0.0, 0.0]] * int(far.sum()))
    nodes = [n for n in scan.data.materials[0].node_tree.nodes if n.type == "ATTRIBUTE"]
    assert nodes[0].attribute_name == jobs.DEVIATION_COLOR_ATTRIBUTE
    jobs.show_deviation_colors(scan, False)
    assert nodes[0].attribute_name == bridge.COLOR_ATTRIBUTE
    rep = check_report(json.loads(scan["s2c_report"]))
    assert rep["format"] == "scan_to_cad.report/1" and len(rep["objects"]) == len(res.objects)
    assert [o["blender_object"] for o in rep["objects"]] == [o.name for o in job.objects]


def test_rerun_replaces_only_its_collection(files):
    user = _user_object()
    other = _scan(files, name="other")
    _run(other, files)
    other_objs = sorted(o.name for o in bpy.data.collections["other CAD"].objects)
    scan = _scan(files)
    first = _run(scan, files)
    names = sorted(o.name for o in first.objects)
    n_meshes = len(bpy.data.meshes)
    mine = bpy.data.collections.new("Mine")  # the user keeps something inside the result collection
    bpy.data.collections["room CAD"].children.link(mine)
    second = _run(scan, files, voxel_size=0.025)
    assert "Mine" in bpy.context.scene.collection.children  # moved beside it, not deleted
    assert [c.name for c in bpy.data.collections if c.name.startswith("room")] == ["room CAD"]
    assert sorted(o.name for o in bpy.data.collections["room CAD"].objects) == \
        sorted(o.name for o in second.objects)
    # No ".001" names (the tiny model may name a cluster differently at another voxel size).
    assert not [o.name for o in second.objects if re.search(r"\.\d{3}$", o.name)]
    if sorted(o.name for o in second.objects) == names:
        assert len(bpy.data.meshes) == n_meshes  # old meshes went with their objects
    assert sorted(o.name for o in bpy.data.collections["other CAD"].objects) == other_objs
    assert bpy.data.objects["UserThing"] == user and user.data.name == "UserMesh"
    assert {o.name for o in bpy.data.objects} == {"UserThing", "room", "other", *other_objs,
                                                  *(o.name for o in second.objects)}


def test_failures_leave_the_scene_unchanged(files):
    scan = _scan(files)
    _run(scan, files)  # the file already holds a result
    few = _scan(files, "few")
    user = _user_object()
    before = scene_snapshot()
    attrs_before = sorted(a.name for a in scan.data.attributes)
    with pytest.raises(ScanToCADError, match="voxel_size"):
        _run(scan, files, voxel_size=-1.0)
    with pytest.raises(ScanToCADError, match="at least 100"):
        _run(few, files)
    with pytest.raises(ScanToCADError, match="not a scan"):
        _run(user, files)
    with pytest.raises(ScanToCADError, match="not found"):
        jobs.reconstruct_scene(scan, fast(), model_paths=[str(files["dir"] / "missing.onnx")])
    with pytest.raises(ScanToCADError, match="'robot' model"):
        jobs.reconstruct_scene(scan, fast(model="robot"), model_paths=[files["model"]])
    with pytest.raises(ScanToCADError, match="colour range"):
        jobs.reconstruct_scene(scan, fast(), model_paths=[files["model"]], deviation_range=0.0)
    assert scene_snapshot() == before
    assert sorted(a.name for a in scan.data.attributes) == attrs_before


def test_cancel_leaves_nothing(files):
    scan = _scan(files)
    before = scene_snapshot()
    seen = []

    def progress(f, text):
        seen.append(text)

    def cancel():  # cancel once the first object is being fitted (templates evaluated by then)
        return any(t.startswith("Fitting") for t in seen)

    with pytest.raises(Cancelled):
        jobs.reconstruct_scene(scan, fast(), model_paths=[files["model"]], progress=progress, cancel=cancel)
    assert any(t.startswith("Fitting") for t in seen)
    assert scene_snapshot() == before
    assert jobs.DEVIATION_ATTRIBUTE not in scan.data.attributes
    assert "s2c_cad_collection" not in scan


def test_worker_thread_with_main_thread_evaluation(files):
    """The modal operator's path: the core in a thread, templates evaluated on the main
    thread through the queue; same result as the synchronous job."""
    scan = _scan(files)
    sync = _run(scan, files)
    job = jobs.prepare_reconstruction(scan, fast(), model_paths=[files["model"]])
    guard = jobs.DataGuard()
    worker = jobs.ReconstructWorker(job).start()
    main = threading.get_ident()
    calls = []
    with templates.Evaluator(job.registry) as ev:
        def counted(name, params):
            calls.append(threading.get_ident())
            return ev(name, params)
        worker.wait(counted, timeout=120)
    assert worker.error is None, worker.error
    assert calls and set(calls) == {main}
    jobs.apply_reconstruction(job)
    assert [o.class_name for o in job.result.objects] == [o.class_name for o in sync.result.objects]
    for a, b in zip(job.result.objects, sync.result.objects):
        np.testing.assert_allclose(a.matrix, b.matrix, atol=5e-3)  # open3d ICP is multi-threaded
    assert len(bpy.data.collections["room CAD"].objects) == len(job.objects)
    del guard
    # Cancel while the worker is waiting for the main thread: it stops, nothing is made.
    before = scene_snapshot()
    job2 = jobs.prepare_reconstruction(scan, fast(), model_paths=[files["model"]])
    guard = jobs.DataGuard(jobs.DataGuard.TEMPLATE_KINDS)  # as the modal operator
    worker = jobs.ReconstructWorker(job2).start()
    while worker.evaluate.requests.empty() and not worker.done:
        worker.thread.join(0.01)
    worker.cancel()
    with templates.Evaluator(job2.registry) as ev:
        worker.wait(ev, timeout=60)
    assert isinstance(worker.error, Cancelled)
    guard.rollback()
    assert scene_snapshot() == before


def test_refine_through_worker(files):
    """Refinement (many evaluations) through the main-thread queue lowers or keeps the deviation."""
    scan = _scan(files)
    job = jobs.prepare_reconstruction(scan, fast(refine=True, refine_evaluations=40),
                                      model_paths=[files["model"]])
    worker = jobs.ReconstructWorker(job).start()
    with templates.Evaluator(job.registry) as ev:
        worker.wait(ev, timeout=300)
    assert worker.error is None, worker.error
    for fo in job.result.objects:
        assert fo.mean_dev <= fo.mean_dev_before_refine + 1e-9


def _made(scan) -> dict:
    """What a reconstruction left in the scene: per object its class, parameters, placement
    and deviations, the scan's per-point attributes, and the report without its timings."""
    coll = jobs.cad_collection(scan)
    objects = sorted(coll.objects, key=lambda o: o["s2c_index"])
    report = check_report(json.loads(scan["s2c_report"]))
    report.pop("timings_s")
    return {"objects": [(o.name, o["s2c_class"], o["s2c_params"], [list(r) for r in o.matrix_world],
                         o["s2c_mean_dev"], o["s2c_max_dev"], o["s2c_fitness"]) for o in objects],
            "deviation": _attr(scan, jobs.DEVIATION_ATTRIBUTE).tolist(),
            "cluster": _attr(scan, jobs.CLUSTER_ATTRIBUTE, np.int32).tolist(),
            "report": report}


def test_operator_and_job_make_the_same_objects(files, registered_addon):
    """The sidebar's Reconstruct Scene operator (EXEC, as scripts and the redo panel run it)
    and the job function, on the same scan with the same settings, make the same objects,
    attributes and report (as Molecular Nodes checks its operators against its API)."""
    from scan_to_cad.addon.reconstruct.settings import knobs, user_knobs

    scan = _scan(files)
    settings, default = fast(), ReconstructSettings()
    sidebar = {f.name for f in user_knobs()}
    advanced = {f.name: getattr(settings, f.name) for f in knobs()
                if f.name not in sidebar and getattr(settings, f.name) != getattr(default, f.name)}
    job = jobs.reconstruct_scene(scan, settings, model_paths=[files["model"]])
    assert job.objects
    by_job = _made(scan)
    assert bpy.ops.scan_to_cad.reconstruct(**{n: getattr(settings, n) for n in sidebar}, model_file=files["model"],
                                           advanced=json.dumps(advanced)) == {"FINISHED"}
    by_op = _made(scan)
    # Blender keeps a FloatProperty in single precision: the sidebar's float settings reach
    # the core rounded to float32 (voxel_size 0.02 -> 0.0199999996), which the report shows.
    op_settings, job_settings = by_op["report"].pop("settings"), by_job["report"].pop("settings")
    assert op_settings.keys() == job_settings.keys()
    for name, value in job_settings.items():
        if isinstance(value, float) and name in sidebar:
            assert np.float32(op_settings[name]) == np.float32(value), name
        else:
            assert op_settings[name] == value, name
    assert by_op == by_job
    assert len(bpy.data.collections) == 1  # the operator's run replaced the job's collection


def test_operator_results_list_and_colours(files, registered_addon):
    from scan_to_cad.operators import reconstruct_ops

    scan = _scan(files)
    assert bpy.ops.scan_to_cad.reconstruct(confidence_threshold=0.0, refine=False, model_file=files["model"],
                                           advanced=json.dumps(LENIENT)) == {"FINISHED"}
    coll = bpy.data.collections["room CAD"]
    rows = scan.s2c_results
    fitted = [r for r in rows if r.identified]
    assert len(fitted) == len(coll.objects) >= 1
    assert all(r.object is not None and r.object.name in coll.objects for r in fitted)
    assert all(r.class_name == r.object["s2c_class"] for r in fitted)
    assert fitted[0].mean_dev == pytest.approx(fitted[0].object["s2c_mean_dev"], rel=1e-5)
    scan.s2c_results_index = 0  # selecting a row selects its object
    assert bpy.context.view_layer.objects.active == fitted[0].object
    assert list(bpy.context.view_layer.objects.selected) == [fitted[0].object]
    assert reconstruct_ops.panel_scan(bpy.context) == scan  # the sidebar still shows the scan
    # Colour map: switch off, then recolour with another range.
    assert bpy.ops.scan_to_cad.deviation_colors(show=False) == {"FINISHED"}
    node = next(n for n in scan.data.materials[0].node_tree.nodes if n.type == "ATTRIBUTE")
    assert node.attribute_name == bridge.COLOR_ATTRIBUTE
    assert bpy.ops.scan_to_cad.deviation_colors(show=True, deviation_range=0.2) == {"FINISHED"}
    assert node.attribute_name == jobs.DEVIATION_COLOR_ATTRIBUTE and scan["s2c_deviation_range"] == pytest.approx(0.2)
    # With the default fit checks the tiny model's fits are rejected: each row says why.
    assert bpy.ops.scan_to_cad.reconstruct(confidence_threshold=0.0, refine=False,
                                           model_file=files["model"]) == {"FINISHED"}
    unid = [r for r in scan.s2c_results if not r.identified]
    assert unid and all(r.reason for r in unid), [(r.class_name, r.reason) for r in unid]
    # A failing run through the operator: reported, scene unchanged.
    before = scene_snapshot()
    bpy.context.view_layer.objects.active = scan
    with pytest.raises(RuntimeError, match="not found"):
        bpy.ops.scan_to_cad.reconstruct(model_file=str(files["dir"] / "missing.onnx"))
    with pytest.raises(RuntimeError, match="Unknown setting 'bogus'"):
        bpy.ops.scan_to_cad.reconstruct(model_file=files["model"], advanced='{"bogus": 1}')
    with pytest.raises(RuntimeError, match="JSON object"):
        bpy.ops.scan_to_cad.reconstruct(model_file=files["model"], advanced="[1, 2]")
    assert scene_snapshot() == before
    assert hasattr(bpy.types, "SCAN2CAD_PT_reconstruct") and hasattr(bpy.types, "SCAN2CAD_UL_results")
    assert bpy.context.scene.s2c_reconstruct.voxel_size == pytest.approx(ReconstructSettings().voxel_size)
    # The network passes per cluster: the sidebar's default is the pipeline's, and it reaches the settings.
    props = bpy.context.scene.s2c_reconstruct
    assert props.test_time_variants == ReconstructSettings().test_time_variants
    props.test_time_variants = 1
    assert reconstruct_ops.build_settings(props).test_time_variants == 1
    props.test_time_variants = ReconstructSettings().test_time_variants


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "scan_to_cad", *args], capture_output=True, text=True,
                          cwd=REPO_ROOT, timeout=300)


def test_cli_writes_blend_glb_report_png(files, tmp_path):
    out = tmp_path / "o"
    r = _cli("reconstruct", files["geo"], "-o", str(out / "room.blend"), "--glb", str(out / "room.glb"),
             "--report", str(out / "room.json"), "--render", str(out / "room.png"), "--render-size", "160", "120",
             "--model-file", files["model"], "--confidence", "0", "--no-refine", "--setting", "icp_yaw_starts=4",
             *[f"--setting={k}={v}" for k, v in LENIENT.items()])
    assert r.returncode == 0, r.stderr[-3000:]
    assert "stages (s):" in r.stdout
    rep = read_report(out / "room.json")
    assert rep["format"] == "scan_to_cad.report/1"
    assert rep["scan"]["offset"] == [10000.0, 20000.0, 0.0] and rep["scan"]["name"] == "geo"
    assert rep["n_points"] == files["n"] and rep["objects"]
    for o in rep["objects"]:
        for key in ("class", "group", "confidence", "parameters", "position", "position_file", "yaw_deg",
                    "rmse", "mean_deviation", "max_deviation", "n_points", "blender_object"):
            assert key in o, key
    assert {"preprocess", "cluster", "identify", "total", "blender_import", "blender_apply"} <= set(rep["timings_s"])
    png = bpy.data.images.load(str(out / "room.png"))
    assert tuple(png.size) == (160, 120)
    px = np.array(png.pixels[:]).reshape(-1, 4)[:, :3]
    assert px.std(axis=0).max() > 0.02  # not a blank image
    # The .blend holds the scan, its results list and live templates.
    from scan_to_cad.operators import reconstruct_ops

    reconstruct_ops.ensure_properties()
    try:
        bpy.ops.wm.open_mainfile(filepath=str(out / "room.blend"))
        coll = bpy.data.collections["geo CAD"]
        assert len(coll.objects) == len(rep["objects"])
        assert all(o.modifiers[0].type == "NODES" for o in coll.objects)
        scan = bpy.data.objects["geo"]
        assert jobs.DEVIATION_ATTRIBUTE in scan.data.attributes
        assert len(scan.s2c_results) == len(rep["objects"]) + len(rep["unidentified"])
        assert {r.object.name for r in scan.s2c_results if r.identified} == {o.name for o in coll.objects}
    finally:
        reconstruct_ops.remove_properties()
    # The .glb re-imports with one mesh per fitted object, in the file's coordinates.
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(out / "room.glb"))
    meshes = [o for o in bpy.data.objects if o.type == "MESH"]
    assert len(meshes) == len(rep["objects"])
    by_name = {o.name: o for o in meshes}
    for o in rep["objects"]:
        m = by_name[o["blender_object"]]
        assert len(m.data.vertices) > 0 and len(m.data.materials) > 0
        np.testing.assert_allclose(np.array(m.matrix_world.translation), o["position_file"], atol=0.01)


def test_cli_bad_input_exits_2(files, tmp_path):
    (tmp_path / "empty.ply").write_bytes(b"")
    cases = [
        (["reconstruct", str(tmp_path / "empty.ply"), "-o", str(tmp_path / "x.blend"),
          "--model-file", files["model"]], "empty"),
        (["reconstruct", files["few"], "-o", str(tmp_path / "x.blend"), "--model-file", files["model"]],
         "at least 100"),
        (["reconstruct", files["scan"], "-o", str(tmp_path / "x.blend"), "--glb", str(tmp_path / "x.obj"),
          "--model-file", files["model"]], ".glb"),
        (["reconstruct", files["scan"], "-o", str(tmp_path / "x.blend"), "--voxel", "-1",
          "--model-file", files["model"]], "voxel_size"),
        (["reconstruct", files["scan"], "-o", str(tmp_path / "x.blend"), "--setting", "refine=maybe",
          "--model-file", files["model"]], "needs a bool"),
        (["reconstruct", files["scan"], "-o", str(tmp_path / "x.blend"), "--model", "robot",
          "--model-file", files["model"]], "robot"),
    ]
    for args, msg in cases:
        r = _cli(*args)
        assert r.returncode == 2, (args, r.stderr[-2000:])
        assert msg in r.stderr and "Traceback" not in r.stderr
        assert r.stderr.strip().count("\n") == 0  # one clear line
    assert not (tmp_path / "x.blend").exists()


def test_undo_restores_the_scene(files, registered_addon):
    """Undo after Reconstruct Scene gives the scene back as it was; redo brings the result back.
    (In background mode operators called from Python push no undo step: pushed here by hand.)"""
    scan = _scan(files)
    bpy.context.view_layer.objects.active = scan
    bpy.ops.ed.undo_push(message="import")
    before = scene_snapshot()
    attrs = sorted(scan.data.attributes.keys())
    assert bpy.ops.scan_to_cad.reconstruct("INVOKE_DEFAULT", confidence_threshold=0.0, refine=False,
                                           model_file=files["model"], advanced=json.dumps(LENIENT)) == {"FINISHED"}
    after = scene_snapshot()
    bpy.ops.ed.undo_push(message="Reconstruct Scene")
    bpy.ops.ed.undo()
    assert scene_snapshot() == before
    assert sorted(bpy.data.objects["room"].data.attributes.keys()) == attrs
    bpy.ops.ed.redo()
    assert scene_snapshot()["scene_objects"] == after["scene_objects"]
    assert len(bpy.data.objects["room"].s2c_results) >= 1


def test_modal_run_steps_finish_and_cancel(files, registered_addon):
    """The modal operator's driver, stepped as the timer would: progress, result, and Esc."""
    from scan_to_cad.operators import reconstruct_ops

    scan = _scan(files)
    ctx = bpy.context
    reports = []
    job = jobs.prepare_reconstruction(scan, fast(), model_paths=[files["model"]])
    run = reconstruct_ops.ModalRun(job, lambda kind, text: reports.append((kind, text))).start(ctx)
    steps = 0
    while (state := run.step(ctx)) == "RUNNING":
        steps += 1
        assert steps < 20000
    assert state == "FINISHED", reports
    assert steps > 1 and reports[-1][0] == {"INFO"} and "Reconstructed" in reports[-1][1]
    assert len(bpy.data.collections["room CAD"].objects) == len(job.result.objects) >= 1
    assert jobs.DEVIATION_ATTRIBUTE in scan.data.attributes
    # Esc: nothing changes.
    before = scene_snapshot()
    dev_before = _attr(scan, jobs.DEVIATION_ATTRIBUTE)
    job = jobs.prepare_reconstruction(scan, fast(voxel_size=0.03), model_paths=[files["model"]])
    run = reconstruct_ops.ModalRun(job, lambda kind, text: reports.append((kind, text))).start(ctx)
    run.cancel(ctx)  # Esc right away (a later Esc is the same flag; the worker test covers a wait)
    while (state := run.step(ctx)) == "RUNNING":
        pass
    assert state == "CANCELLED" and "Cancelled" in reports[-1][1]
    assert scene_snapshot() == before
    np.testing.assert_array_equal(_attr(scan, jobs.DEVIATION_ATTRIBUTE), dev_before)


def test_find_models(files):
    from scan_to_cad.addon.inference import ONNX_DIR

    assert list(jobs.find_models("auto", [files["model"]])) == ["furniture"]
    assert list(jobs.find_models("furniture", [files["model"]])) == ["furniture"]
    with pytest.raises(ScanToCADError, match="auto, furniture or robot"):
        jobs.find_models("sofa")
    installed = [n for n in jobs.MODEL_NAMES if os.path.isfile(os.path.join(ONNX_DIR, f"{n}.onnx"))]
    if installed:  # the shipped models are picked up by name
        assert sorted(jobs.find_models("auto")) == sorted(installed)
    else:
        with pytest.raises(ScanToCADError, match="No trained identification model"):
            jobs.find_models("auto")


def test_nothing_found_gives_an_empty_result(files):
    scan = _scan(files, "floor")
    job = _run(scan, files)
    assert job.result.objects == [] and job.objects == []
    assert any("No object-sized clusters" in m for m in job.result.messages)
    assert len(bpy.data.collections["floor CAD"].objects) == 0
    dev = _attr(scan, jobs.DEVIATION_ATTRIBUTE)
    assert np.all(dev == jobs.NO_DEVIATION) and np.all(_attr(scan, jobs.CLUSTER_ATTRIBUTE, np.int32) == -1)
    assert "Reconstructed 0 object(s)" in jobs.summary(job)


def test_list_and_dict_settings_from_text():
    """--setting NAME=VALUE and the Advanced field give list and dict settings as JSON text."""
    from scan_to_cad.addon.errors import ScanToCADError
    from scan_to_cad.addon.reconstruct import ReconstructSettings
    from scan_to_cad.operators.jobs import override_settings, setting_items

    s = override_settings(ReconstructSettings(), setting_items(
        ["refine_plateau=[]", "refine_give_up=[[20, 0.6]]", 'refine_fixed={"Table_3": ["legDia"]}']))
    assert s.refine_plateau == [] and s.refine_give_up == [[20, 0.6]] and s.refine_fixed == {"Table_3": ["legDia"]}
    s.validate()
    for bad in ("refine_plateau=2,0.003", "refine_plateau={}", "refine_fixed=[1]"):
        with pytest.raises(ScanToCADError, match="needs a"):
            override_settings(ReconstructSettings(), setting_items([bad]))
