"""Importing scans into Blender: job function, operator, CLI; failures leave the scene as it was."""
from __future__ import annotations

import os
import subprocess
import sys

import bpy
import numpy as np
import pytest

from scan_to_cad.addon.errors import ScanToCADError
from scan_to_cad.addon.io_scan import write_ply
from scan_to_cad.operators import bridge, jobs

from helpers import REPO_ROOT, scene_snapshot


def _scan(tmp_path, n=2000, colors=True, name="room.ply", **kw):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (n, 3))
    cols = rng.uniform(0, 1, (n, 3)) if colors else None
    path = str(tmp_path / name)
    write_ply(path, pts, cols, **kw)
    return path, pts, cols


def _evaluated_points(obj) -> int:
    geom = obj.evaluated_get(bpy.context.evaluated_depsgraph_get()).evaluated_geometry()
    return len(geom.pointcloud.points) if geom.pointcloud else 0


def test_job_creates_one_coloured_point_object(tmp_path):
    path, pts, cols = _scan(tmp_path)
    obj = jobs.import_scan(path)
    assert [o.name for o in bpy.context.scene.objects] == ["room"]
    np.testing.assert_allclose(bridge.object_points(obj), pts, atol=1e-6)
    np.testing.assert_allclose(bridge.object_colors(obj)[:, :3], cols, atol=0.5 / 255 + 1e-6)
    assert obj.data.color_attributes.active_color.name == "Col"
    assert _evaluated_points(obj) == len(pts)  # the modifier makes real points
    mat = obj.data.materials[0]
    attr_nodes = [n for n in mat.node_tree.nodes if n.type == "ATTRIBUTE"]
    assert attr_nodes and attr_nodes[0].attribute_name == "Col"
    assert tuple(obj["s2c_offset"]) == (0.0, 0.0, 0.0)
    assert obj["s2c_source"] == os.path.abspath(path)
    assert bpy.context.view_layer.objects.active == obj


def test_offset_is_stored_for_georeferenced_scan(tmp_path):
    rng = np.random.default_rng(3)
    pts = np.round(rng.uniform(0, 30, (500, 3)), 3) + [500000.0, 5200000.0, 0.0]
    path = str(tmp_path / "geo.ply")
    write_ply(path, pts, coord_type="double")
    obj = jobs.import_scan(path)
    off = np.array(obj["s2c_offset"])
    assert off[0] > 4e5 and off[1] > 5e6
    assert np.abs(bridge.object_points(obj) + off - pts).max() < 0.001


def test_grey_without_colours_and_intensity_shading(tmp_path):
    path, _, _ = _scan(tmp_path, colors=False, name="plain.ply")
    obj = jobs.import_scan(path)
    c = bridge.object_colors(obj)
    np.testing.assert_allclose(c[:, :3], np.full((len(c), 3), bridge.NEUTRAL_GREY), atol=1e-6)
    rng = np.random.default_rng(1)
    pts = rng.uniform(-1, 1, (300, 3))
    write_ply(tmp_path / "int.ply", pts, intensity=np.linspace(0, 1000, 300))
    obj2 = jobs.import_scan(str(tmp_path / "int.ply"))
    c2 = bridge.object_colors(obj2)[:, 0]
    assert c2.min() < 0.05 and c2.max() > 0.95 and np.all(np.diff(c2) >= 0)
    assert "s2c_intensity" in obj2.data.attributes


def test_set_point_attribute_keeps_points(tmp_path):
    path, pts, _ = _scan(tmp_path)
    obj = jobs.import_scan(path)
    ids = np.arange(len(pts)) % 7
    bridge.set_point_attribute(obj, "cluster_id", ids)
    bridge.set_point_attribute(obj, "deviation", np.linspace(0, 1, len(pts)))
    out = np.empty(len(pts), dtype=np.int32)
    obj.data.attributes["cluster_id"].data.foreach_get("value", out)
    np.testing.assert_array_equal(out, ids)
    np.testing.assert_allclose(bridge.object_points(obj), pts, atol=1e-6)
    with pytest.raises(ScanToCADError):
        bridge.set_point_attribute(obj, "bad", np.zeros(3))


def test_operator_matches_job(tmp_path, registered_addon):
    path, pts, _ = _scan(tmp_path)
    assert bpy.ops.scan_to_cad.import_scan(filepath=path) == {"FINISHED"}
    via_op = bpy.context.scene.objects["room"]
    via_job = jobs.import_scan(path)
    np.testing.assert_array_equal(bridge.object_points(via_op), bridge.object_points(via_job))
    np.testing.assert_array_equal(bridge.object_colors(via_op), bridge.object_colors(via_job))


def test_entry_points_registered(registered_addon):
    assert hasattr(bpy.types, "SCAN2CAD_PT_sidebar")
    assert bpy.types.SCAN2CAD_PT_sidebar.bl_category == "Scan to CAD"
    fh = bpy.types.SCAN2CAD_FH_scan
    assert issubclass(fh, bpy.types.FileHandler)
    assert fh.bl_import_operator == "scan_to_cad.import_scan"
    assert ".pcd" in fh.bl_file_extensions and ".laz" in fh.bl_file_extensions
    draw_funcs = [f.__name__ for f in bpy.types.TOPBAR_MT_file_import._dyn_ui_initialize()]
    assert "_menu_import" in draw_funcs


def _bad_files(tmp_path):
    d = tmp_path / "bad"
    d.mkdir()
    (d / "empty.ply").write_bytes(b"")
    path, *_ = _scan(d, name="trunc.ply")
    raw = open(path, "rb").read()
    open(path, "wb").write(raw[:-100])
    write_ply(d / "allnan.ply", np.full((10, 3), np.nan))
    (d / "words.xyz").write_text("1 2 3\nfoo bar baz\n")
    (d / "scan.obj").write_text("v 0 0 0\n")
    (d / "folder.pcd").mkdir()
    return d


BAD = {"empty.ply": "empty", "trunc.ply": "truncated", "allnan.ply": "0 valid points",
       "words.xyz": "numbers belong", "scan.obj": "Unsupported", "folder.pcd": "folder"}


@pytest.mark.parametrize("name", sorted(BAD))
def test_failed_import_leaves_scene_untouched(tmp_path, registered_addon, name):
    good, *_ = _scan(tmp_path, name="existing.ply")
    jobs.import_scan(good)  # the user's scene already holds a scan
    before = scene_snapshot()
    bad = str(_bad_files(tmp_path) / name)
    with pytest.raises(ScanToCADError, match=BAD[name]):
        jobs.import_scan(bad)
    assert scene_snapshot() == before
    # the operator reports the error (bpy.ops raises it as RuntimeError) and cancels
    with pytest.raises(RuntimeError, match=BAD[name]):
        bpy.ops.scan_to_cad.import_scan(filepath=bad)
    assert scene_snapshot() == before


def test_render_shows_colours(tmp_path):
    """Points render in Cycles with their colour and are visible in Workbench."""
    n = 20000
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (n, 3))
    write_ply(tmp_path / "red.ply", pts, np.tile([1.0, 0.0, 0.0], (n, 1)))
    jobs.import_scan(str(tmp_path / "red.ply"), radius=0.03)
    scene = bpy.context.scene
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    cam.location, cam.rotation_euler = (0, -5, 0), (np.pi / 2, 0, 0)
    scene.render.resolution_x = scene.render.resolution_y = 48
    scene.view_settings.view_transform = "Standard"  # AgX would desaturate bright red
    results = {}
    for engine in ("CYCLES", "BLENDER_WORKBENCH"):
        scene.render.engine = engine
        if engine == "CYCLES":
            scene.cycles.samples = 4
            scene.cycles.device = "CPU"
        scene.render.filepath = str(tmp_path / f"{engine}.png")
        bpy.ops.render.render(write_still=True)
        img = bpy.data.images.load(scene.render.filepath)
        px = np.array(img.pixels[:], dtype=np.float32).reshape(-1, 4)[:, :3]
        results[engine] = px
    cyc = results["CYCLES"]
    lit = cyc.sum(axis=1) > 0.05  # empty world renders black
    assert lit.mean() > 0.2
    assert cyc[lit, 0].mean() > 5 * (cyc[lit, 1].mean() + cyc[lit, 2].mean())  # the points are red
    wb = results["BLENDER_WORKBENCH"]
    assert (np.abs(wb - wb[0]).sum(axis=1) > 0.05).mean() > 0.2  # points differ from background


def test_real_scan_import(realdata_dir):
    obj = jobs.import_scan(os.path.join(realdata_dir, "office1.pcd"))
    assert len(obj.data.vertices) == 254456
    assert obj["s2c_invalid_dropped"] == 307200 - 254456
    assert _evaluated_points(obj) == 254456


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "scan_to_cad", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=120)


def test_cli_import_and_user_error(tmp_path):
    path, pts, _ = _scan(tmp_path)
    out = tmp_path / "o" / "scene.blend"
    r = _cli("import", path, "-o", str(out), cwd=REPO_ROOT)
    assert r.returncode == 0, r.stderr
    assert out.is_file()
    bpy.ops.wm.open_mainfile(filepath=str(out))
    obj = bpy.data.objects["room"]
    np.testing.assert_allclose(bridge.object_points(obj), pts, atol=1e-6)
    (tmp_path / "empty.ply").write_bytes(b"")
    r = _cli("import", str(tmp_path / "empty.ply"), "-o", str(tmp_path / "x.blend"), cwd=REPO_ROOT)
    assert r.returncode == 2
    assert "empty" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x.blend").exists()


def test_a_scan_in_millimetres_is_imported_in_metres(tmp_path, registered_addon):
    """The import's unit option (operator and CLI) scales the file's coordinates to metres."""
    path, pts, _ = _scan(tmp_path)
    write_ply(path, pts * 1000.0, coord_type="double")
    assert bpy.ops.scan_to_cad.import_scan(filepath=path, unit="mm") == {"FINISHED"}
    np.testing.assert_allclose(bridge.object_points(bpy.context.scene.objects["room"]), pts, atol=1e-6)
    out = tmp_path / "mm.blend"
    r = _cli("import", path, "-o", str(out), "--unit", "mm", cwd=REPO_ROOT)
    assert r.returncode == 0, r.stderr
    bpy.ops.wm.open_mainfile(filepath=str(out))
    np.testing.assert_allclose(bridge.object_points(bpy.data.objects["room"]), pts, atol=1e-6)
