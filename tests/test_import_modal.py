"""Import Scan's worker-thread path (operators/import_scan.ImportRun, the modal operator's driver,
stepped here as its timer would): the same objects and reports as the synchronous import, Esc
leaves the scene as it was, a bad file gives one report, the reader stops at its next block."""
from __future__ import annotations

import threading

import bpy
import numpy as np
import pytest

from scan_to_cad.addon import io_scan
from scan_to_cad.addon.errors import Cancelled
from scan_to_cad.operators import import_scan, jobs

from helpers import scene_snapshot

OPTIONS = {"unit": "m", "up_axis": "auto", "voxel_size": 0.0}


def _ply(path, n, seed):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, 2, (n, 3))
    normals = rng.normal(size=(n, 3))
    io_scan.write_ply(str(path), pts, rng.uniform(0, 1, (n, 3)),
                      normals=normals / np.linalg.norm(normals, axis=1, keepdims=True),
                      intensity=rng.uniform(0, 4000, n))
    return str(path)


def _xyz(path, n, seed):
    pts = np.random.default_rng(seed).uniform(0, 3, (n, 3))
    np.savetxt(path, pts, fmt="%.4f")
    return str(path)


def _drive(run, limit=100000):
    """Step the run as the modal timer would, until it ends; returns its state and step count."""
    steps = 0
    while (state := run.step(bpy.context)) == "RUNNING":
        steps += 1
        assert steps < limit
    return state, steps


def _describe(obj) -> dict:
    """Everything an import makes of a file, but the object's name."""
    mesh = obj.data
    attrs = {}
    for a in mesh.attributes:
        if a.name.startswith("."):
            continue
        key = {"FLOAT_COLOR": "color", "FLOAT_VECTOR": "vector", "FLOAT": "value"}.get(a.data_type, "value")
        width = {"color": 4, "vector": 3}.get(key, 1)
        buf = np.empty(len(a.data) * width, dtype=np.float32)
        a.data.foreach_get(key, buf)
        attrs[a.name] = (a.domain, a.data_type, buf)
    props = {k: (list(v) if hasattr(v, "__len__") and not isinstance(v, str) else v) for k, v in obj.items()}
    return {"attrs": attrs, "props": props, "matrix": np.array(obj.matrix_world),
            "modifiers": [(m.type, m.node_group.name) for m in obj.modifiers],
            "materials": len(mesh.materials), "active_color": mesh.color_attributes.active_color.name}


def _assert_same(a, b):
    da, db = _describe(a), _describe(b)
    assert da["attrs"].keys() == db["attrs"].keys()
    for k, (dom, typ, buf) in da["attrs"].items():
        assert (dom, typ) == db["attrs"][k][:2], k
        np.testing.assert_array_equal(buf, db["attrs"][k][2], err_msg=k)
    assert da["props"] == db["props"]
    np.testing.assert_array_equal(da["matrix"], db["matrix"])
    assert da["modifiers"] == db["modifiers"] and da["materials"] == db["materials"] == 1
    assert da["active_color"] == db["active_color"]


@pytest.mark.parametrize("options", [OPTIONS, {"unit": "cm", "up_axis": "+y", "voxel_size": 0.2}])
def test_the_worker_import_makes_what_the_synchronous_one_makes(tmp_path, options):
    paths = [_ply(tmp_path / "a.ply", 6000, 1), _xyz(tmp_path / "b.xyz", 4000, 2)]
    reports = []
    run = import_scan.ImportRun(paths, options, 0.007, lambda kind, text: reports.append((kind, text)))
    run.start(bpy.context)
    fractions = [run.fraction]
    while (state := run.step(bpy.context)) == "RUNNING":
        fractions.append(run.fraction)
    assert state == "FINISHED" and fractions[-1] < 1.0 and run.fraction == 1.0
    assert np.all(np.diff(fractions) >= 0) and len(set(fractions)) > 2  # the bar moves, never back
    made = list(run.objects)
    assert [o.name for o in made] == ["a", "b"] and bpy.context.view_layer.objects.active == made[-1]
    for path, obj in zip(paths, made):  # the synchronous import of each file, renamed "a.001" ...
        ref = jobs.import_scan(path, radius=0.007, **options)
        assert ref.name != obj.name
        _assert_same(obj, ref)
        assert reports.pop(0) == ({"INFO"}, import_scan.import_message(ref, path))
    assert reports == []


def test_esc_removes_what_the_run_made(tmp_path):
    paths = [_ply(tmp_path / "a.ply", 3000, 1), _ply(tmp_path / "b.ply", 3000, 2)]
    bpy.ops.mesh.primitive_cube_add()  # the user's own things stay
    before = scene_snapshot()
    reports = []
    run = import_scan.ImportRun(paths, OPTIONS, report=lambda kind, text: reports.append((kind, text)))
    run.start(bpy.context)
    while run.index == 0:  # until the first file's object is made
        assert run.step(bpy.context) == "RUNNING"
    assert [o.name for o in run.objects] == ["a"] and "a" in bpy.data.objects
    worker = run.worker
    run.cancel(bpy.context)  # Esc while the second file is read
    assert run.step(bpy.context) == "CANCELLED" and run.step(bpy.context) == "CANCELLED"
    assert scene_snapshot() == before  # object, mesh, material and the points node group: gone
    assert reports[-1] == ({"INFO"}, "Import cancelled; nothing was added.")
    worker.thread.join(30)
    assert worker.done and (worker.error is None or isinstance(worker.error, Cancelled))
    assert scene_snapshot() == before


def test_esc_keeps_what_the_user_imported_meanwhile(tmp_path):
    """The points node group the run made stays where an object the user imported while the run
    went on uses it."""
    paths = [_ply(tmp_path / "a.ply", 3000, 1), _ply(tmp_path / "b.ply", 3000, 2)]
    run = import_scan.ImportRun(paths, OPTIONS).start(bpy.context)
    while run.index == 0:
        run.step(bpy.context)
    mine = jobs.import_scan(_ply(tmp_path / "mine.ply", 500, 3))  # the UI stays usable
    run.cancel(bpy.context)
    assert run.step(bpy.context) == "CANCELLED"
    assert sorted(o.name for o in bpy.data.objects) == ["mine"]
    group = mine.modifiers[0].node_group
    assert group is not None and group.name in bpy.data.node_groups
    assert _evaluated_points(mine) == 500


def _evaluated_points(obj) -> int:
    geom = obj.evaluated_get(bpy.context.evaluated_depsgraph_get()).evaluated_geometry()
    return len(geom.pointcloud.points) if geom.pointcloud else 0


def test_the_reader_stops_at_the_next_block_once_cancelled(tmp_path, monkeypatch):
    """Esc reaches a text body's reader between blocks: its worker ends with Cancelled, the rest
    of the file unread."""
    path = _xyz(tmp_path / "big.xyz", 20000, 3)
    monkeypatch.setattr(io_scan, "TEXT_BLOCK_BYTES", 8192)  # about 60 blocks
    seen = []
    third = threading.Event()

    class Worker(import_scan.ImportWorker):
        def _progress(self, fraction, text):
            seen.append(fraction)
            if len(seen) == 3:
                self.cancel()  # as Esc would, from the main thread
                third.set()
            super()._progress(fraction, text)

    w = Worker(path, OPTIONS).start()
    w.thread.join(60)
    assert third.is_set() and isinstance(w.error, Cancelled) and w.result is None
    assert len(seen) == 3 and 0.0 < seen[-1] < 0.1  # stopped after the second block, not at the end
    # not cancelled: the progress goes block by block and the points are the synchronous read's
    seen.clear()
    w = import_scan.ImportWorker(path, OPTIONS)
    w._progress = lambda fraction, text: seen.append(fraction)
    w.start().thread.join(60)
    assert w.error is None and len(seen) > 50 and np.all(np.diff(seen) >= 0)
    np.testing.assert_array_equal(w.result[0].points, io_scan.read_scan(path).points)


def test_a_bad_file_gives_one_report_and_leaves_nothing(tmp_path):
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 5\nend_header\n1 2\n")
    before = scene_snapshot()
    reports = []
    run = import_scan.ImportRun([str(bad)], OPTIONS, report=lambda kind, text: reports.append((kind, text)))
    state, _ = _drive(run.start(bpy.context))
    assert state == "CANCELLED" and scene_snapshot() == before
    assert len(reports) == 1 and reports[0][0] == {"ERROR"}
    assert reports[0][1].startswith("'bad.ply': the vertex element has no x, y, z properties")
    good = _ply(tmp_path / "good.ply", 500, 4)
    reports.clear()
    run = import_scan.ImportRun([str(bad), good], OPTIONS, report=lambda kind, text: reports.append((kind, text)))
    state, _ = _drive(run.start(bpy.context))
    assert state == "FINISHED" and [o.name for o in run.objects] == ["good"]
    assert [k for k, _ in reports] == [{"INFO"}, {"WARNING"}] and "bad.ply" in reports[1][1]


def test_small_files_scripts_and_background_mode_stay_synchronous(tmp_path, registered_addon, monkeypatch):
    small = _ply(tmp_path / "small.ply", 500, 5)
    assert not import_scan.wants_worker([small])
    big = tmp_path / "big.ply"
    with open(big, "wb") as f:  # the size alone decides (a sparse file)
        f.truncate(import_scan.MODAL_MIN_BYTES)
    assert import_scan.wants_worker([str(big)]) and import_scan.wants_worker([small, str(big)])
    monkeypatch.setattr(import_scan, "MODAL_MIN_BYTES", 1)  # every file is "big"
    # background mode: invoke (drag and drop's path) and execute both finish at once
    assert bpy.ops.scan_to_cad.import_scan("INVOKE_DEFAULT", filepath=small) == {"FINISHED"}
    assert bpy.ops.scan_to_cad.import_scan(filepath=small, in_background=True) == {"FINISHED"}
    assert sorted(o.name for o in bpy.data.objects if jobs.is_scan(o)) == ["small", "small.001"]
