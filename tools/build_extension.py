"""Build the installable extension zip with Blender's own extension tool.

    .venv/bin/python tools/build_extension.py                  # zip with wheels (downloads them into ./wheels/)
    .venv/bin/python tools/build_extension.py --no-wheels      # zip without wheels (tests, quick checks)
    .venv/bin/python tools/build_extension.py --update-manifest  # re-resolve the wheel list into the manifest

The wheel list is resolved by pip for linux-x64 / CPython 3.11 from the exact
versions installed in .venv (so the add-on runs with what the tests ran with),
leaving out numpy, which Blender ships. The zip is built from a staging copy of
the repository (only tracked-style source files, never .venv or data), then
checked with ``blender_ext.py validate``.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MANIFEST = os.path.join(ROOT, "blender_manifest.toml")
WHEEL_DIR = os.path.join(ROOT, "wheels")
# Top-level packages the add-on imports; their dependency closure is bundled.
TOP_LEVEL = ("onnxruntime", "open3d-cpu", "scikit-learn", "scipy", "laspy")
SHIPPED_BY_BLENDER = ("numpy",)
PLATFORMS = ("manylinux_2_35_x86_64", "manylinux_2_28_x86_64", "manylinux2014_x86_64")
# Never copied into the staging folder (big or not part of the extension).
STAGING_IGNORE = (".git", ".venv", ".venv-train", "data", "runs", "out", "wheels", "build", "dist",
                  "__pycache__", ".pytest_cache", "training", "tests", "tools", "scripts", "docs", "samples")


def blender_ext_script() -> str:
    """Path of Blender's extension CLI inside the bpy module."""
    import importlib.util

    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("bpy is not installed in this Python; run scripts/setup.sh first")
    base = list(spec.submodule_search_locations)[0]
    for version in sorted(os.listdir(base), reverse=True):
        path = os.path.join(base, version, "scripts", "addons_core", "bl_pkg", "cli", "blender_ext.py")
        if os.path.isfile(path):
            return path
    raise SystemExit(f"blender_ext.py not found under {base}")


def installed_versions() -> dict[str, str]:
    from importlib.metadata import version

    return {name: version(name) for name in TOP_LEVEL + SHIPPED_BY_BLENDER}


def _pip_platform_args() -> list[str]:
    args = ["--only-binary=:all:", "--python-version", "3.11", "--implementation", "cp"]
    for p in PLATFORMS:
        args += ["--platform", p]
    return args


def resolve_wheels() -> list[str]:
    """Wheel file names of the runtime dependency closure (without numpy), via pip's resolver."""
    pins = [f"{n}=={v}" for n, v in installed_versions().items()]
    with tempfile.TemporaryDirectory() as tmp:
        report = os.path.join(tmp, "report.json")
        cmd = [sys.executable, "-m", "pip", "install", "--dry-run", "--ignore-installed", "-q",
               "--target", os.path.join(tmp, "t"), "--report", report, *_pip_platform_args(), *pins]
        subprocess.run(cmd, check=True)
        with open(report) as f:
            items = json.load(f)["install"]
    names = []
    for item in items:
        fname = item["download_info"]["url"].rsplit("/", 1)[-1]
        if item["metadata"]["name"].lower() not in SHIPPED_BY_BLENDER:
            names.append(fname)
    return sorted(names, key=str.lower)


def manifest_wheels(text: str) -> list[str]:
    m = re.search(r"^wheels = \[(.*?)^\]", text, re.S | re.M)
    return re.findall(r'"([^"]+)"', m.group(1)) if m else []


def set_manifest_wheels(text: str, wheels: list[str]) -> str:
    body = "".join(f'  "./wheels/{w}",\n' for w in wheels)
    new, n = re.subn(r"^wheels = \[.*?^\]", "wheels = [\n" + body + "]", text, flags=re.S | re.M)
    if n != 1:
        raise SystemExit("blender_manifest.toml has no 'wheels = [...]' block")
    return new


def download_wheels(wheels: list[str]) -> None:
    os.makedirs(WHEEL_DIR, exist_ok=True)
    missing = [w for w in wheels if not os.path.isfile(os.path.join(WHEEL_DIR, os.path.basename(w)))]
    if not missing:
        return
    specs = []
    for w in missing:
        name, ver = os.path.basename(w).split("-")[:2]
        specs.append(f"{name}=={ver}")
    subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "-d", WHEEL_DIR,
                    *_pip_platform_args(), *specs], check=True)


def stage(dest: str, with_wheels: bool) -> None:
    """Copy the extension sources into dest (and the wheels, or a manifest without them)."""
    def ignore(folder, names):
        top = os.path.abspath(folder) == ROOT
        return [n for n in names if (top and n in STAGING_IGNORE) or n == "__pycache__" or n.endswith(".pyc")]

    shutil.copytree(ROOT, dest, ignore=ignore, symlinks=False)
    with open(MANIFEST) as f:
        text = f.read()
    if with_wheels:
        shutil.copytree(WHEEL_DIR, os.path.join(dest, "wheels"))
    else:
        text = set_manifest_wheels(text, [])
    with open(os.path.join(dest, "blender_manifest.toml"), "w") as f:
        f.write(text)


def run_blender_ext(*args: str) -> None:
    subprocess.run([sys.executable, blender_ext_script(), *args], check=True)


def build(output: str, with_wheels: bool = True) -> str:
    """Build (and validate) the extension zip; returns its path."""
    output = os.path.abspath(output)
    os.makedirs(os.path.dirname(output), exist_ok=True)
    if with_wheels:
        with open(MANIFEST) as f:
            wheels = manifest_wheels(f.read())
        if not wheels:
            raise SystemExit("the manifest lists no wheels: run with --update-manifest first")
        download_wheels([os.path.basename(w) for w in wheels])
    with tempfile.TemporaryDirectory() as tmp:
        src = os.path.join(tmp, "scan_to_cad")
        stage(src, with_wheels)
        run_blender_ext("build", "--source-dir", src, "--output-filepath", output)
    run_blender_ext("validate", output)
    return output


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-o", "--output", default=os.path.join(ROOT, "dist", "scan_to_cad.zip"))
    ap.add_argument("--no-wheels", action="store_true", help="leave the third-party wheels out")
    ap.add_argument("--update-manifest", action="store_true",
                    help="resolve the wheel list from .venv's versions and write it into the manifest")
    args = ap.parse_args(argv)
    if args.update_manifest:
        with open(MANIFEST) as f:
            text = f.read()
        wheels = resolve_wheels()
        with open(MANIFEST, "w") as f:
            f.write(set_manifest_wheels(text, wheels))
        print(f"wrote {len(wheels)} wheels into {MANIFEST}")
        return 0
    path = build(args.output, with_wheels=not args.no_wheels)
    print(f"built {path} ({os.path.getsize(path) / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
