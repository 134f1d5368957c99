"""E57 and LAZ scans into Blender (issue 30): the import operator and its file filter, the
file's own up axis kept on the scan and taken by a reconstruction's "auto" up axis."""
from __future__ import annotations

import bpy
import numpy as np
import pytest

from scan_to_cad.addon.reconstruct import ReconstructSettings
from scan_to_cad.operators import bridge, import_scan, jobs


def _e57(path, n=3000):
    import pye57

    rng = np.random.default_rng(3)
    pts = rng.uniform(-3, 3, (n, 3))
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    with pye57.E57(str(path), mode="w") as f:
        f.write_scan_raw({"cartesianX": pts[:, 0], "cartesianY": pts[:, 1], "cartesianZ": pts[:, 2],
                          "colorRed": rgb[:, 0], "colorGreen": rgb[:, 1], "colorBlue": rgb[:, 2]},
                         rotation=np.array([1.0, 0, 0, 0]), translation=np.array([0.0, 0.0, 1.0]))
    return pts + [0.0, 0.0, 1.0], rgb


def test_e57_through_the_import_operator(tmp_path, registered_addon):
    pts, rgb = _e57(tmp_path / "site.e57")
    assert "*.e57" in import_scan.FILTER_GLOB.split(";") and ".e57" in import_scan.MENU_LABEL
    assert bpy.ops.scan_to_cad.import_scan(filepath=str(tmp_path / "site.e57")) == {"FINISHED"}
    obj = bpy.data.objects["site"]
    assert obj["s2c_format"] == "e57" and obj["s2c_up_axis"] == "+z"
    assert np.abs(bridge.object_points(obj) - pts).max() < 1e-5
    np.testing.assert_allclose(bridge.object_colors(obj)[:, :3], rgb / 255.0, atol=1e-6)


def test_the_files_up_axis_is_taken_by_auto_only(tmp_path):
    _e57(tmp_path / "site.e57")
    obj = jobs.import_scan(str(tmp_path / "site.e57"))
    assert jobs.prepare_reconstruction(obj, ReconstructSettings(), models={}).settings.up_axis == "+z"
    chosen = ReconstructSettings(up_axis="-y")
    assert jobs.prepare_reconstruction(obj, chosen, models={}).settings.up_axis == "-y"
    ply = jobs.import_scan(str(tmp_path / "site.e57"))
    del ply["s2c_up_axis"]  # a format without one: auto stays auto
    assert jobs.prepare_reconstruction(ply, ReconstructSettings(), models={}).settings.up_axis == "auto"


def test_laz_through_the_job(tmp_path):
    import laspy

    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = [0.001] * 3
    las = laspy.LasData(header)
    rng = np.random.default_rng(4)
    xyz = np.round(rng.uniform(0, 5, (2000, 3)), 3)
    las.x, las.y, las.z = xyz.T
    las.red = las.green = las.blue = rng.integers(0, 65536, 2000)
    las.write(str(tmp_path / "s.laz"))
    obj = jobs.import_scan(str(tmp_path / "s.laz"))
    assert obj["s2c_format"] == "laz" and "s2c_up_axis" not in obj
    assert np.abs(bridge.object_points(obj) - xyz).max() < 1e-5
    assert bridge.object_colors(obj)[:, :3].std() > 0.1  # its colours, not the neutral grey
