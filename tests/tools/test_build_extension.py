"""tools/build_extension.py: build the extension zip, validate it with Blender's validator,
install and enable it through Blender's extension mechanism (as a ``bl_ext`` module) and run
its import operator."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from scan_to_cad.addon.io_scan import write_ply
from scan_to_cad.tools import build_extension

from helpers import REPO_ROOT

INSTALL_SCRIPT = r"""
import json, sys
zip_path, ply, out = sys.argv[1:4]
import bpy
result = {"install": sorted(bpy.ops.extensions.package_install_files(
    repo="user_default", filepath=zip_path, enable_on_install=True))}
mod = sys.modules.get("bl_ext.user_default.scan_to_cad")
result["module_file"] = getattr(mod, "__file__", None)
result["operator"] = sorted(bpy.ops.scan_to_cad.import_scan(filepath=ply))
obj = bpy.data.objects.get("cloud")
result["points"] = len(obj.data.vertices) if obj else None
result["has_panel"] = hasattr(bpy.types, "SCAN2CAD_PT_sidebar")
import bl_ext.user_default.scan_to_cad.cli as cli
result["cli_rc"] = cli.main(["import", ply, "-o", out])
result["cli_bad_rc"] = cli.main(["import", ply + ".missing.ply", "-o", out + ".x.blend"])
print("RESULT " + json.dumps(result))
"""


@pytest.fixture(scope="module")
def built_zip(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist") / "scan_to_cad.zip"
    r = subprocess.run([sys.executable, os.path.join(REPO_ROOT, "tools", "build_extension.py"),
                        "--no-wheels", "-o", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return out


def test_zip_contents(built_zip):
    names = zipfile.ZipFile(built_zip).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names
    assert "operators/import_scan.py" in names and "addon/io_scan/__init__.py" in names
    for excluded in ("tests/", "tools/", "training/", "scripts/", "docs/", ".venv", ".git/", "samples/"):
        assert not any(n.startswith(excluded) for n in names), excluded


def test_validate_with_blender(built_zip):
    r = subprocess.run([sys.executable, build_extension.blender_ext_script(), "validate", str(built_zip)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    # the source manifest (with its wheel list) is valid too when the wheels are present
    manifest = open(os.path.join(REPO_ROOT, "blender_manifest.toml")).read()
    wheels = build_extension.manifest_wheels(manifest)
    assert wheels and not any(os.path.basename(w).startswith("numpy-") for w in wheels)
    assert any(os.path.basename(w).startswith("onnxruntime-") for w in wheels)
    assert 'network' not in manifest.split("[permissions]")[1].split("[")[0]


def test_install_enable_and_run_operator(built_zip, tmp_path):
    rng = np.random.default_rng(0)
    ply = tmp_path / "cloud.ply"
    write_ply(ply, rng.uniform(-1, 1, (1234, 3)), rng.uniform(0, 1, (1234, 3)))
    user = tmp_path / "blender_user"
    user.mkdir()
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(user))
    out = tmp_path / "batch.blend"
    r = subprocess.run([sys.executable, "-c", INSTALL_SCRIPT, str(built_zip), str(ply), str(out)],
                       capture_output=True, text=True, env=env, timeout=300, cwd=str(tmp_path))
    lines = [l for l in r.stdout.splitlines() if l.startswith("RESULT ")]
    assert r.returncode == 0 and lines, r.stdout[-3000:] + r.stderr[-3000:]
    result = json.loads(lines[-1][len("RESULT "):])
    assert result["install"] == ["FINISHED"]
    assert result["module_file"].startswith(str(user / "extensions" / "user_default" / "scan_to_cad"))
    assert result["operator"] == ["FINISHED"] and result["points"] == 1234
    assert result["has_panel"]
    assert result["cli_rc"] == 0 and out.is_file()
    assert result["cli_bad_rc"] == 2
