"""The real Linux zip, as a user gets it: tools/build_extension.py builds linux-x64 with its
wheels (downloaded once into ./wheels/), Blender's own extension installer puts it into a
temporary user repository, and the installed copy (bl_ext.user_default.scan_to_cad)
imports the sample scan, reconstructs it and exports the .glb, and imports a LAZ and an E57
file (lazrs and pye57 from the wheels).

The Blender that installs it is a Python that sees nothing but the standard library, bpy
and numpy (``-S``, PYTHONPATH at links to those two): every other module the add-on loads
must come from the zip's wheels, so a run-time dependency left out of RUNTIME fails here."""
from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import time

import pytest

from scan_to_cad.tools import build_extension

from helpers import REPO_ROOT

pytestmark = pytest.mark.slow

INSTALL_SCRIPT = r"""
import json, os, sys, time
zip_path, scan, out, laz, e57 = sys.argv[1:6]
import bpy
t = time.perf_counter()
result = {"install": sorted(bpy.ops.extensions.package_install_files(
    repo="user_default", filepath=zip_path, enable_on_install=True))}
result["install_s"] = time.perf_counter() - t
name = "bl_ext.user_default.scan_to_cad"
result["enabled"] = name in bpy.context.preferences.addons
result["module_file"] = getattr(sys.modules.get(name), "__file__", None)
result["preferences"] = type(bpy.context.preferences.addons[name].preferences).__name__
result["asset_libraries"] = [lib.path for lib in bpy.context.preferences.filepaths.asset_libraries
                             if lib.name == "Scan to CAD Templates"]
jobs = sys.modules[name + ".operators.jobs"]
t = time.perf_counter()
result["import"] = sorted(bpy.ops.scan_to_cad.import_scan(filepath=scan))
scan_obj = bpy.context.view_layer.objects.active
result["reconstruct"] = sorted(bpy.ops.scan_to_cad.reconstruct(scan=scan_obj.name))
result["reconstruct_s"] = time.perf_counter() - t
coll = jobs.cad_collection(scan_obj)
result["classes"] = sorted(o["s2c_class"] for o in coll.objects) if coll else []
result["export"] = sorted(bpy.ops.scan_to_cad.export_glb(filepath=out, scan=scan_obj.name))
for key, path in (("laz", laz), ("e57", e57)):  # lazrs and pye57 from the wheels
    ok = sorted(bpy.ops.scan_to_cad.import_scan(filepath=path))
    obj = bpy.context.view_layer.objects.active
    result[key] = [ok, obj["s2c_format"], len(obj.data.vertices), obj.data.color_attributes[0].data[0].color[:3]]
import importlib  # noqa: E402
result["missing"] = []  # every module and name the add-on's sources import, from the slimmed wheels
for entry in json.loads(sys.argv[6]):
    module, _, attr = entry.partition(":")
    try:
        getattr(importlib.import_module(module), attr) if attr else importlib.import_module(module)
    except (ImportError, AttributeError) as exc:
        result["missing"].append(f"{entry}: {exc}")
import lzf  # noqa: E402  python-neo-lzf, the compressed-PCD decoder
result["modules"] = {m: getattr(sys.modules[m], "__file__", None) or "" for m in
                     ("open3d", "scipy", "onnxruntime", "threadpoolctl", "numpy", "lazrs", "pye57", "lzf",
                      "dash", "plotly")}
print("RESULT " + json.dumps(result))
"""


def _only_bpy_and_numpy(folder) -> str:
    """A folder with links to this Python's bpy and numpy (and numpy's libraries), nothing else."""
    os.makedirs(folder)
    for name in ("bpy", "numpy"):
        pkg = list(importlib.util.find_spec(name).submodule_search_locations)[0]
        for path in (pkg, pkg + ".libs"):
            if os.path.isdir(path):
                os.symlink(path, os.path.join(folder, os.path.basename(path)))
    return str(folder)


def _laz_and_e57(folder) -> tuple[str, str, dict]:
    """A LAZ (laspy + lazrs, 16-bit colours) and an E57 (pye57, 8-bit colours) file of 2000
    points, and each one's first colour in [0, 1]."""
    import laspy
    import numpy as np
    import pye57

    rng = np.random.default_rng(5)
    xyz = np.round(rng.uniform(0, 5, (2000, 3)), 3)
    rgb16 = rng.integers(0, 65536, (2000, 3))
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = [0.001] * 3
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz.T
    las.red, las.green, las.blue = rgb16.T
    laz = os.path.join(folder, "s.laz")
    las.write(laz)
    rgb8 = (rgb16 >> 8).astype(np.uint8)
    e57 = os.path.join(folder, "s.e57")
    with pye57.E57(e57, mode="w") as f:
        f.write_scan_raw({"cartesianX": xyz[:, 0], "cartesianY": xyz[:, 1], "cartesianZ": xyz[:, 2],
                          "colorRed": rgb8[:, 0], "colorGreen": rgb8[:, 1], "colorBlue": rgb8[:, 2]},
                         rotation=np.array([1.0, 0, 0, 0]), translation=np.array([0.0, 0.0, 0.0]))
    return laz, e57, {"laz": list(rgb16[0] / 65535), "e57": list(rgb8[0] / 255)}


def test_linux_zip_installs_enables_and_reconstructs_the_sample(tmp_path):
    t0 = time.perf_counter()
    dist = tmp_path / "dist"
    r = subprocess.run([sys.executable, os.path.join(REPO_ROOT, "tools", "build_extension.py"),
                        "--platform", "linux-x64", "-o", str(dist)], capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    (zip_path,) = dist.glob("scan_to_cad-*-linux_x64.zip")
    assert build_extension.check_zip(str(zip_path)) == []
    t_build = time.perf_counter() - t0
    user = tmp_path / "blender_user"
    user.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    env.update(BLENDER_USER_RESOURCES=str(user), PYTHONPATH=_only_bpy_and_numpy(tmp_path / "path"),
               PYTHONNOUSERSITE="1")
    glb = tmp_path / "room.glb"
    laz, e57, rgb = _laz_and_e57(tmp_path)
    imports = sorted(build_extension.addon_imports())
    assert {"open3d", "onnxruntime", "scipy:ndimage", "scipy.spatial:cKDTree", "scipy.optimize:least_squares"} \
        <= set(imports)
    r = subprocess.run([sys.executable, "-S", "-c", INSTALL_SCRIPT, str(zip_path),
                        os.path.join(REPO_ROOT, "samples", "room.ply"), str(glb), laz, e57, json.dumps(imports)],
                       capture_output=True, text=True, env=env, timeout=900, cwd=str(tmp_path))
    lines = [line for line in r.stdout.splitlines() if line.startswith("RESULT ")]
    assert r.returncode == 0 and lines, r.stdout[-4000:] + r.stderr[-4000:]
    result = json.loads(lines[-1][len("RESULT "):])
    installed = str(user / "extensions")
    assert result["install"] == ["FINISHED"] and result["enabled"]
    assert result["module_file"].startswith(os.path.join(installed, "user_default", "scan_to_cad"))
    assert result["preferences"] == "SCAN2CAD_AP_preferences"
    assert result["asset_libraries"] == [os.path.join(installed, "user_default", "scan_to_cad", "templates_blend")]
    assert result["import"] == ["FINISHED"] and result["reconstruct"] == ["FINISHED"]
    truth = json.load(open(os.path.join(REPO_ROOT, "samples", "room.json")))
    assert len(result["classes"]) >= len(truth["instances"]) // 2, result["classes"]
    assert result["export"] == ["FINISHED"] and glb.stat().st_size > 1000
    for key in ("laz", "e57"):
        assert result[key][:3] == [["FINISHED"], key, 2000], result[key]
        assert result[key][3] == pytest.approx(rgb[key], abs=1e-5)
    assert result["missing"] == []
    for mod in ("open3d", "scipy", "onnxruntime", "threadpoolctl", "lazrs", "pye57", "lzf", "dash", "plotly"):
        assert result["modules"][mod].startswith(os.path.join(installed, ".local")), result["modules"]  # the wheels'
    assert not result["modules"]["numpy"].startswith(installed)  # Blender's own
    print(f"build {t_build:.0f} s, install {result['install_s']:.0f} s, import + reconstruct "
          f"{result['reconstruct_s']:.0f} s, total {time.perf_counter() - t0:.0f} s")


def test_the_isolated_python_really_sees_no_third_party_package(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    env.update(PYTHONPATH=_only_bpy_and_numpy(tmp_path / "path"), PYTHONNOUSERSITE="1")
    code = ("import importlib.util as u, json; print(json.dumps({m: u.find_spec(m) is not None for m in "
            "('bpy', 'numpy', 'scipy', 'open3d', 'onnxruntime', 'sklearn', 'scan_to_cad', 'pytest')}))")
    r = subprocess.run([sys.executable, "-S", "-c", code], capture_output=True, text=True, env=env, timeout=60,
                       cwd=str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == {"bpy": True, "numpy": True, "scipy": False, "open3d": False,
                                    "onnxruntime": False, "sklearn": False, "scan_to_cad": False,
                                    "pytest": False}
