"""tools/build_extension.py: build the extension zip (sources only), validate it with
Blender's validator, install and enable it through Blender's extension mechanism (as a
``bl_ext`` module) and run its import operator; the wheel list of every platform against
check_wheels (tags, Pythons, Blender versions, run-time imports only). The real zip with
its wheels is installed by tests/test_install_zip.py."""
from __future__ import annotations

import ast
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


def _manifest() -> tuple[str, dict]:
    import tomllib

    text = open(os.path.join(REPO_ROOT, "blender_manifest.toml")).read()
    return text, tomllib.loads(text)


def test_every_platforms_wheels_pass_the_check():
    text, manifest = _manifest()
    assert build_extension.manifest_platforms(text) == ["linux-x64", "windows-x64", "macos-arm64"]
    assert build_extension.supported_pythons(manifest) == ["3.11", "3.13"]
    wheels = [os.path.basename(w) for w in build_extension.manifest_wheels(text)]
    for platform in manifest["platforms"]:
        mine = build_extension.wheels_for(platform, wheels)
        assert build_extension.check_wheels(platform, mine, manifest) == [], platform
        # both Pythons get each compiled package
        for py in ("cp311", "cp313"):
            assert any(w.startswith(("open3d-", "open3d_cpu-")) and f"-{py}-" in w for w in mine), (platform, py)
    never_loaded = ("scikit_learn", "joblib", "ipython", "ipywidgets", "nbformat", "jedi", "jupyter", "flask",
                    "configargparse", "numpy-")
    assert not [w for w in wheels if w.lower().startswith(never_loaded)]


def test_check_wheels_names_each_problem():
    _, manifest = _manifest()
    good = [w for w in build_extension.wheels_for("linux-x64", build_extension.manifest_wheels(_manifest()[0]))]
    good = [os.path.basename(w) for w in good]
    assert build_extension.check_wheels("linux-x64", good, manifest) == []
    bad = good + ["foo-1.0-cp311-cp311-win_amd64.whl", "bar-1.0-cp312-cp312-manylinux_2_28_x86_64.whl",
                  "numpy-1.26.4-cp311-cp311-manylinux_2_17_x86_64.whl"]
    bad = [w for w in bad if not (w.startswith("scipy-") and "-cp313-" in w)]
    problems = build_extension.check_wheels("linux-x64", bad, manifest)
    assert any("foo-1.0" in p and "not linux-x64" in p for p in problems)
    assert any("bar-1.0" in p and "none of the supported Pythons" in p for p in problems)
    assert any("numpy" in p and "Blender ships" in p for p in problems)
    assert "no wheel of scipy for Python 3.13 on linux-x64" in problems
    # abi3 wheels serve later Pythons, pure ones every Python 3
    assert build_extension.wheel_runs_on_python("cp310", "abi3", "3.13")
    assert not build_extension.wheel_runs_on_python("cp311", "cp311", "3.13")
    assert build_extension.wheel_runs_on_python("py2.py3", "none", "3.11")
    assert build_extension.wheel_platforms("macosx_10_9_universal2") == {"macos-arm64", "macos-x64"}


def test_blender_versions_and_pythons_agree():
    _, manifest = _manifest()
    assert manifest["blender_version_min"] == "5.0.0" and manifest["blender_version_max"] == "5.4.0"
    for lo, hi in (("4.2.0", "5.4.0"), ("5.0.0", "5.5.0")):
        with pytest.raises(ValueError):
            build_extension.supported_pythons({"blender_version_min": lo, "blender_version_max": hi})
    assert build_extension.supported_pythons({"blender_version_min": "5.1.0", "blender_version_max": "5.2.0"}) \
        == ["3.13"]
    problems = build_extension.check_wheels("linux-x64", [], {"blender_version_min": "5.0.0"})
    assert problems and "blender_version_max" in problems[0]


def _third_party_module_paths() -> set[str]:
    return build_extension.addon_imports()


def _third_party_imports() -> set[str]:
    """Top-level modules the add-on's own code imports (the packaged sources), stdlib left out."""
    return {m.split(":")[0].split(".")[0] for m in _third_party_module_paths()}


def test_the_wheels_cover_every_import_of_the_add_on():
    from importlib.metadata import packages_distributions

    dists = packages_distributions()
    blender = {"bpy", "bpy_extras", "mathutils", "numpy", "addon_utils", "gpu", "bmesh"}
    optional = {"lzf"}  # io_scan/pcd.py: python-neo-lzf's C decoder where installed, else numpy's
    wanted = _third_party_imports() - blender - optional
    assert {"open3d", "scipy", "onnxruntime", "laspy", "threadpoolctl"} <= wanted
    runtime = {n.lower() for n in build_extension.RUNTIME}
    for module in sorted(wanted):
        names = {d.lower() for d in dists.get(module, [])}
        assert names & runtime, f"{module} is imported by the add-on but no RUNTIME wheel provides it"


def _wheel(folder, name, files: dict) -> str:
    dist, version = name.split("-")[:2]
    info = f"{dist}-{version}.dist-info"
    files = {**files, f"{info}/METADATA": f"Name: {dist}\nVersion: {version}\n",
             f"{info}/WHEEL": f"Wheel-Version: 1.0\nTag: {'-'.join(name[:-4].split('-')[2:])}\n", f"{info}/RECORD": ""}
    path = os.path.join(folder, name)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for k, v in files.items():
            z.writestr(k, v)
    return path


def test_fuse_wheels_ships_shared_bytes_once_for_both_pythons(tmp_path, monkeypatch):
    import base64
    import hashlib

    src, out = tmp_path / "wheels", tmp_path / "fused"
    src.mkdir()
    monkeypatch.setattr(build_extension, "WHEEL_DIR", str(src))
    lib = "".join(f"symbol_{i} " for i in range(20000))  # over LZMA_MIN_BYTES: stored LZMA-compressed
    assert len(lib) >= build_extension.LZMA_MIN_BYTES
    for py in ("cp311", "cp313"):
        _wheel(src, f"open3d-1.0-{py}-{py}-win_amd64.whl",
               {"open3d/lib.dll": lib, f"open3d/pybind.{py}-win_amd64.pyd": py, "open3d/__init__.pyi": py,
                "open3d/resources/gui.ktx": "gui", "open3d/__init__.py": "x = 1\n"})
        _wheel(src, f"other-1.0-{py}-{py}-win_amd64.whl", {"other/__init__.py": f"v = '{py}'\n"})
        # scipy's build information differs per Python, the rest is the same: fused
        _wheel(src, f"scipy-1.0-{py}-{py}-win_amd64.whl",
               {"scipy/__init__.py": "", "scipy/__config__.py": f"python = '{py}'\n", "scipy/special/tests/t.py": "",
                "scipy/odr/__init__.py": "", f"scipy/_lib/_x.{py}-win_amd64.pyd": py})
    _wheel(src, "pure-1.0-py2.py3-none-any.whl", {"pure/__init__.py": ""})
    _wheel(src, "dash-1.0-py3-none-any.whl", {"dash/__init__.py": "", "dash/dcc/bundle.js": "js", "dash/dcc/b.js.map": "m",
                                              "dash/dcc/package-info.json": "{}"})
    names = sorted(os.listdir(src))
    got = sorted(os.path.basename(p) for p in build_extension.fuse_wheels(names, str(out)))
    # open3d and scipy fused (stubs and scipy's __config__.py may differ, GUI resources dropped);
    # `other` differs in loaded code: kept apart; single wheels keep their names
    assert got == ["dash-1.0-py3-none-any.whl", "open3d-1.0-cp311.cp313-cp311.cp313-win_amd64.whl",
                   "other-1.0-cp311-cp311-win_amd64.whl", "other-1.0-cp313-cp313-win_amd64.whl",
                   "pure-1.0-py2.py3-none-any.whl", "scipy-1.0-cp311.cp313-cp311.cp313-win_amd64.whl"]
    with zipfile.ZipFile(out / "scipy-1.0-cp311.cp313-cp311.cp313-win_amd64.whl") as z:  # tests, unused subpackages out
        assert set(z.namelist()) >= {"scipy/__init__.py", "scipy/_lib/_x.cp311-win_amd64.pyd",
                                     "scipy/_lib/_x.cp313-win_amd64.pyd"}
        assert not any("/tests/" in n or n.startswith("scipy/odr/") for n in z.namelist())
        assert z.read("scipy/__config__.py") == b"python = 'cp311'\n"  # the first one's
    with zipfile.ZipFile(out / "dash-1.0-py3-none-any.whl") as z:  # JavaScript bundles out, the rest kept
        assert sorted(n for n in z.namelist() if n.startswith("dash/")) == ["dash/__init__.py",
                                                                            "dash/dcc/package-info.json"]
    with zipfile.ZipFile(out / "pure-1.0-py2.py3-none-any.whl") as z:
        assert "Tag: py2.py3-none-any" in z.read("pure-1.0.dist-info/WHEEL").decode()
    with zipfile.ZipFile(out / got[1]) as z:
        files = set(z.namelist())
        assert {"open3d/lib.dll", "open3d/pybind.cp311-win_amd64.pyd", "open3d/pybind.cp313-win_amd64.pyd"} <= files
        assert not any(n.startswith("open3d/resources/") for n in files)
        assert z.read("open3d/lib.dll").decode() == lib
        kinds = {i.filename: i.compress_type for i in z.infolist()}
        assert kinds["open3d/lib.dll"] == zipfile.ZIP_LZMA and kinds["open3d/__init__.py"] == zipfile.ZIP_DEFLATED
        wheel = z.read("open3d-1.0.dist-info/WHEEL").decode()
        assert "Tag: cp311-cp311-win_amd64" in wheel and "Tag: cp313-cp313-win_amd64" in wheel
        rows = dict(r.split(",", 1) for r in z.read("open3d-1.0.dist-info/RECORD").decode().splitlines())
        assert set(rows) == files
        for name in files - {"open3d-1.0.dist-info/RECORD"}:
            data = z.read(name)
            digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
            assert rows[name] == f"sha256={digest},{len(data)}"
    for py in ("3.11", "3.13"):
        assert build_extension.wheel_runs_on_python("cp311.cp313", "cp311.cp313", py)


def test_strip_debug_keeps_a_library_that_loads():
    import ctypes
    import glob

    import pye57

    (path,) = glob.glob(os.path.join(os.path.dirname(os.path.dirname(pye57.__file__)), "pye57.libs", "libxerces-c*.so"))
    data = open(path, "rb").read()
    assert build_extension.elf_debug_bytes(data) > len(data) // 2  # pye57's Linux libraries ship their DWARF
    stripped = build_extension.strip_debug(data)
    assert build_extension.elf_debug_bytes(stripped) == 0 and len(stripped) < len(data) // 3
    assert build_extension.elf_debug_bytes(b"MZ not an ELF file" * 10) == 0
    lib = os.path.join(os.environ.get("TMPDIR", "/tmp"), f"s2c-stripped-{os.getpid()}.so")
    try:
        with open(lib, "wb") as f:
            f.write(stripped)
        ctypes.CDLL(lib)  # still a library the loader takes
    finally:
        os.remove(lib)


def _scipy_references(folder: str) -> dict[str, set[str]]:
    """{scipy subpackage: the subpackages its modules import anywhere (functions too, relative
    imports resolved) or its compiled modules name}, of an installed scipy."""
    import re

    from_import = re.compile(r"^[ \t]*from[ \t]+([\w.]+)[ \t]+import[ \t]+(\([^)]*\)|[^#\n]+)", re.M)
    plain_import = re.compile(r"^[ \t]*import[ \t]+([^#\n]+)", re.M)
    refs: dict[str, set[str]] = {}
    for d, _, fs in os.walk(folder):
        rel = os.path.relpath(d, os.path.dirname(folder)).split(os.sep)
        if len(rel) < 2 or "tests" in rel:
            continue
        mine = refs.setdefault(rel[1], set())
        for f in fs:
            path = os.path.join(d, f)
            if f.endswith(".py"):
                text = open(path, encoding="utf-8", errors="replace").read()
                mods = [m.strip().split()[0] for line in plain_import.findall(text) for m in line.split(",") if m.strip()]
                for module, names in from_import.findall(text):
                    dots = len(module) - len(module.lstrip("."))
                    if not dots:
                        mods.append(module)
                        continue
                    base = rel[:len(rel) - dots + 1]
                    names = [n.strip().split()[0] for n in names.strip("()").split(",") if n.strip()]
                    mods += [".".join(base + [module.lstrip(".") or n]) for n in names]
                mine |= {m.split(".")[1] for m in mods if m.startswith("scipy.")}
            elif f.endswith((".so", ".pyd")):
                mine |= {m.decode() for m in re.findall(rb"scipy\.([A-Za-z_]+)", open(path, "rb").read())}
    return refs


def test_the_scipy_subpackages_left_out_are_imported_by_none_we_keep():
    import scipy

    folder = os.path.dirname(scipy.__file__)
    refs = _scipy_references(folder)
    unused = set(build_extension.SCIPY_UNUSED)
    assert unused < set(refs) and not unused & {"ndimage", "spatial", "sparse", "optimize", "linalg", "special"}
    used = {m.replace(":", ".").split(".")[1] for m in _third_party_module_paths() if m.startswith("scipy")}
    assert {"ndimage", "spatial", "sparse", "optimize"} <= used
    assert used and not used & unused
    # every subpackage reachable from the add-on's (and scipy/__init__'s), even through lazy imports, is kept
    reach, todo = set(), sorted(used | {"_lib", "__init__.py"})
    while todo:
        sub = todo.pop()
        if sub not in reach:
            reach.add(sub)
            todo += sorted(refs.get(sub, ()))
    assert not reach & unused, reach & unused
    for sub in unused:  # the regular expression SLIM drops them with
        assert build_extension._slimmed(f"scipy/{sub}/__init__.py", "scipy")
    assert not build_extension._slimmed("scipy/optimize/__init__.py", "scipy")


def test_onnxruntimes_python_module_does_not_load_its_c_api_library():
    """The C-API library SLIM leaves out is not named by the Python module of any platform's
    wheel (the cached ones; this Python's own where none is cached)."""
    import glob
    import re

    import onnxruntime

    capi = os.path.join(os.path.dirname(onnxruntime.__file__), "capi")
    modules = {p: open(p, "rb").read() for p in glob.glob(os.path.join(capi, "onnxruntime_pybind11_state*"))}
    names = [os.path.basename(p) for p in glob.glob(os.path.join(capi, "*onnxruntime.*"))]
    for wheel in glob.glob(os.path.join(build_extension.WHEEL_DIR, "onnxruntime-*.whl")):
        with zipfile.ZipFile(wheel) as z:
            names += [os.path.basename(n) for n in z.namelist() if re.search(r"capi/(lib)?onnxruntime\.", n)]
            modules.update({f"{wheel}:{n}": z.read(n) for n in z.namelist() if "onnxruntime_pybind11_state" in n})
    assert modules and names
    for lib in set(names):
        assert build_extension._slimmed(f"onnxruntime/capi/{lib}", "onnxruntime"), lib
        for where, data in modules.items():
            assert lib.encode() not in data, (lib, where)
    assert not build_extension._slimmed("onnxruntime/capi/libonnxruntime_providers_shared.so", "onnxruntime")
