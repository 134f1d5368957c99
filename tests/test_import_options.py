"""Import options (addon/import_options.py and the import operator): the up axis the user
names stands the scan on Blender's floor and is the reconstruction's; a voxel decimation keeps
one real point per voxel with its own attributes; several files in one import, a bad one
reported without stopping the others."""
from __future__ import annotations

import itertools

import bpy
import numpy as np
import pytest

from scan_to_cad.addon import import_options, io_scan
from scan_to_cad.addon.errors import ScanToCADError
from scan_to_cad.operators import bridge, jobs


@pytest.mark.parametrize("axis", import_options.UP_AXES)
def test_up_to_z_is_a_rotation_taking_the_axis_up(axis):
    R = import_options.up_to_z(axis)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    if axis != "auto":
        v = np.zeros(3)
        v["xyz".index(axis[1])] = 1.0 if axis[0] == "+" else -1.0
        np.testing.assert_allclose(R @ v, [0.0, 0.0, 1.0], atol=1e-12)


def test_bad_options_give_one_clear_error():
    with pytest.raises(ScanToCADError, match="Unknown up axis 'up'"):
        import_options.up_to_z("up")
    for bad in (-0.01, float("nan"), float("inf"), "5mm"):
        with pytest.raises(ScanToCADError, match="voxel size must be a positive distance"):
            import_options.voxel_indices(np.zeros((3, 3)), bad)
    with pytest.raises(ScanToCADError, match="too small for a scan"):
        import_options.voxel_indices(np.array([[0.0, 0, 0], [5000.0, 0, 0]]), 1e-6)


def test_decimate_keeps_the_first_point_of_each_voxel_with_its_attributes():
    rng = np.random.default_rng(3)
    cells = np.array(list(itertools.product(range(4), range(3), range(2))), dtype=np.float64)  # 24 voxels
    pts = np.repeat(cells, 5, axis=0) * 0.1 + rng.uniform(0.001, 0.099, (len(cells) * 5, 3))
    order = rng.permutation(len(pts))
    pts = pts[order]
    scan = io_scan.ScanData(points=pts, colors=rng.uniform(0, 1, pts.shape).astype(np.float32),
                            intensity=np.arange(len(pts), dtype=np.float32),
                            normals=rng.normal(size=pts.shape).astype(np.float32), offset=np.array([1.0, 2, 3]))
    out = import_options.decimate(scan, 0.1)
    assert out.n_points == 24 and np.array_equal(out.offset, scan.offset)
    keep = out.intensity.astype(int)  # the intensity is each point's index in the file
    assert np.all(np.diff(keep) > 0)  # file order
    np.testing.assert_array_equal(out.points, pts[keep])
    np.testing.assert_array_equal(out.colors, scan.colors[keep])
    np.testing.assert_array_equal(out.normals, scan.normals[keep])
    cell = np.floor((pts - pts.min(axis=0)) / 0.1).astype(int)
    firsts = {}
    for i, c in enumerate(map(tuple, cell)):
        firsts.setdefault(c, i)
    assert sorted(firsts.values()) == keep.tolist()
    assert import_options.decimate(scan, 0.0) is scan


def _write(path, n, seed):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, 1, (n, 3))
    io_scan.write_ply(path, pts, rng.uniform(0, 1, (n, 3)))
    return pts


def test_operator_imports_several_files_with_up_axis_and_decimation(registered_addon, tmp_path, capfd):
    a = _write(tmp_path / "a.ply", 4000, 1)
    b = _write(tmp_path / "b.ply", 3000, 2)
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 5\nend_header\n1 2\n")
    res = bpy.ops.scan_to_cad.import_scan(directory=str(tmp_path), up_axis="+y", voxel_size=0.1,
                                          files=[{"name": "a.ply"}, {"name": "bad.ply"}, {"name": "b.ply"}])
    assert res == {"FINISHED"}
    out = capfd.readouterr().out  # Blender prints an operator's reports in background mode
    assert "Warning: 'bad.ply': the vertex element has no x, y, z properties" in out
    assert "Info: Imported" in out and "from b.ply (one per 100 mm voxel of 3000)" in out
    objs = {o.name: o for o in bpy.data.objects if jobs.is_scan(o)}
    assert set(objs) == {"a", "b"}  # the bad file left nothing
    for name, obj in objs.items():
        assert obj["s2c_up_axis"] == "+y"
        M = np.array(obj.matrix_world)
        np.testing.assert_allclose(M[:3, :3] @ [0, 1, 0], [0, 0, 1], atol=1e-6)  # file +y is Blender's up
        voxel, total = obj["s2c_decimation"]
        assert voxel == pytest.approx(0.1) and total == {"a": 4000, "b": 3000}[name]
        pts = {"a": a, "b": b}[name]
        assert len(obj.data.vertices) == len(import_options.voxel_indices(pts, 0.1)) < 1000 < len(pts)
    # the kept points are the file's own, in the file's axes (the object is turned, not the points)
    keep = import_options.voxel_indices(a, 0.1)
    np.testing.assert_allclose(bridge.object_points(objs["a"]), a[keep], atol=1e-6)
    with pytest.raises(RuntimeError, match="no x, y, z properties"):  # bpy.ops raises an operator's ERROR
        bpy.ops.scan_to_cad.import_scan(filepath=str(tmp_path / "bad.ply"))
    with pytest.raises(ScanToCADError, match="Unknown up axis"):
        jobs.import_scan(str(tmp_path / "a.ply"), up_axis="z")
    assert set(o.name for o in bpy.data.objects) == {"a", "b"}


def test_a_y_up_room_imported_with_up_axis_y_reconstructs_upright(tmp_path):
    """The sample room written y-up (file y = up) and imported with Up Axis +Y: the object is
    turned upright and the reconstruction (up axis auto) takes +y, so it fits what --up-axis +y
    fits on the plain import, the objects turned with the scan, standing on Blender's floor."""
    import os

    from scan_to_cad.addon.reconstruct import ReconstructSettings

    from helpers import REPO_ROOT

    room = io_scan.read_scan(os.path.join(REPO_ROOT, "samples", "room.ply"))
    R = import_options.up_to_z("+y")
    io_scan.write_ply(tmp_path / "room_yup.ply", room.points @ R, room.colors)  # p @ R = R.T @ p: z-up -> y-up
    plain = jobs.reconstruct_scene(jobs.import_scan(str(tmp_path / "room_yup.ply")), ReconstructSettings(up_axis="+y"))
    turned = jobs.reconstruct_scene(jobs.import_scan(str(tmp_path / "room_yup.ply"), up_axis="+y"),
                                    ReconstructSettings(up_axis="auto"))
    assert plain.objects and [o["s2c_class"] for o in turned.objects] == [o["s2c_class"] for o in plain.objects]
    for a, b in zip(plain.objects, turned.objects):
        np.testing.assert_allclose(np.array(b.matrix_world)[:3, 3], R @ np.array(a.matrix_world)[:3, 3], atol=1e-4)
        np.testing.assert_allclose(np.array(b.matrix_world)[:3, 2], [0, 0, 1], atol=0.02)  # upright
        assert abs(np.array(b.matrix_world)[2, 3]) < 0.05  # on the floor
