"""Build the installable extension zips, one per platform, with Blender's own extension tool.

    .venv/bin/python tools/build_extension.py                       # every platform's zip, with wheels
    .venv/bin/python tools/build_extension.py --platform linux-x64  # that platform's zip only
    .venv/bin/python tools/build_extension.py --no-wheels           # one zip without wheels (tests, quick checks)
    .venv/bin/python tools/build_extension.py --update-manifest     # re-resolve the wheel list into the manifest
    .venv/bin/python tools/build_extension.py --check dist/*.zip    # check built zips (tags, Pythons, versions)
    .venv/bin/python tools/build_extension.py --time-install a.zip b.zip  # Blender's install time of each, in turns

Only the distributions the add-on imports at run time are bundled (RUNTIME, measured by
running it: scikit-learn, joblib, IPython, jupyter and the rest of open3d's declared
dependencies are never loaded), at the versions installed in .venv, as wheels for every
platform in PLATFORM_TAGS and every Python of a supported Blender (PYTHON_OF_BLENDER),
numpy left out (Blender ships it). A platform where one of them has no wheel for one of
those Pythons gets no zip (the manifest's `platforms` leaves it out). Wheels are
downloaded once into the gitignored ./wheels/ cache. The zips are made by
``blender_ext.py build --split-platforms`` from a staging copy of the sources, then
checked with ``check_zip`` and ``blender_ext.py validate``.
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
import zipfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MANIFEST = os.path.join(ROOT, "blender_manifest.toml")
WHEEL_DIR = os.path.join(ROOT, "wheels")
DIST_DIR = os.path.join(ROOT, "dist")

#: The distributions imported at run time (import, reconstruct, export of the sample with
#: every other package blocked: tests/test_install_zip.py). `import open3d` loads dash,
#: plotly, werkzeug and narwhals (and dash's pydantic, janus, typing helpers), never flask,
#: nbformat, ipywidgets or configargparse; threadpoolctl keeps the fitting's BLAS single-
#: threaded (it came with scikit-learn, which only training uses); laspy + lazrs read
#: LAS/LAZ, pye57 E57 (`import pye57` loads pyquaternion).
RUNTIME = ("onnxruntime", "open3d-cpu", "scipy", "threadpoolctl", "laspy", "lazrs", "pye57", "pyquaternion",
           "python-neo-lzf", "dash", "plotly", "werkzeug", "markupsafe", "narwhals", "janus", "pydantic", "pydantic-core",
           "annotated-types", "typing-inspection", "typing-extensions")
#: The same module under another distribution name: open3d-cpu is built for Linux only,
#: the Windows and macOS builds of open3d have no CUDA anyway.
DIST_ON_PLATFORM = {("open3d-cpu", "windows-x64"): "open3d", ("open3d-cpu", "macos-arm64"): "open3d",
                    ("open3d-cpu", "macos-x64"): "open3d"}
SHIPPED_BY_BLENDER = ("numpy",)
#: Paths (regular expressions from the start) of a distribution's wheels the add-on never
#: loads, left out of the zips: open3d's GUI resources (26 MB; no window is opened), its
#: TensorFlow / PyTorch ops (open3d.ml) and notebook extensions; onnxruntime's C-API library
#: (13 MB deflated on Linux: the Python module links its own copy, neither the .so, the .pyd
#: nor the macOS .so names it) and its model tools; scipy's test suites (4.6 MB per wheel)
#: and the subpackages no module of the ones we use imports, even lazily (checked by
#: tests/tools/test_build_extension.py); dash's and plotly's JavaScript bundles (14 MB,
#: served to a browser only; `import open3d` loads their Python).
_OPEN3D_SLIM = (r"open3d/resources/", r"open3d/open3d_tf_ops\.", r"open3d/open3d_torch_ops\.", r"open3d/ml/tf/",
                r"open3d/examples/", r"open3d/(lab|nb)extension/", r"open3d(_cpu)?-[\d.]+\.data/")
SCIPY_UNUSED = ("cluster", "datasets", "differentiate", "fftpack", "io", "misc", "odr")
SLIM = {"open3d": _OPEN3D_SLIM, "open3d_cpu": _OPEN3D_SLIM,
        "onnxruntime": (r"onnxruntime/capi/(libonnxruntime\.so\.[\d.]+|libonnxruntime\.[\d.]+dylib|onnxruntime\.dll)$",
                        r"onnxruntime/(transformers|quantization|tools)/"),
        "scipy": (r"scipy/(.+/)?tests/", r"scipy/(" + "|".join(SCIPY_UNUSED) + r")/"),
        "dash": (r"dash/.+\.js(\.map)?$",),
        "plotly": (r"plotly/.+\.js$", r"plotly/labextension/", r"plotly-[\d.]+\.data/")}
#: Files never loaded at run time, which may differ between the wheels that fuse_wheels fuses
#: (the first one's is kept): type stubs, software bills of materials, delvewheel's log.
NEVER_LOADED = (".pyi", ".dist-info/DELVEWHEEL")
NEVER_LOADED_DIRS = (".dist-info/sboms/",)
#: Loaded files that may differ between fused wheels, the first one's kept: scipy's build
#: information (the build machine's paths and Python, shown by scipy.show_config() only).
MAY_DIFFER = {"scipy": (r"scipy/__config__\.py$",)}
#: Members of at least this many bytes are stored LZMA-compressed in the wheels we write
#: (Blender extracts wheels with Python's zipfile, which reads ZIP_LZMA; RECORD's hashes are
#: of the uncompressed files, so they stay valid): 25-28 % smaller than deflate on those
#: members (docs/tuning.md, "Zip size"); installing costs about 5 s more CPU.
LZMA_MIN_BYTES = 64 * 1024
#: xz's preset of those members: 1 compresses about 5x faster than the default 6 for some 10 %
#: more bytes (onnxruntime's library, 12 MB: deflate 4.39 MB, preset 1 3.52 MB in 2.5 s,
#: preset 6 3.20 MB in 11.8 s of CPU); the first build compresses about 1 GB.
LZMA_PRESET = 1
#: ELF libraries that carry DWARF debug sections are shipped without them (objcopy
#: --strip-debug; pye57's Linux libraries: 34 MB -> 2.2 MB and 27 MB -> 5.6 MB).
STRIP_DEBUG = True
# The wheels fuse_wheels makes, in a folder named by the rules that made them.
FUSED_DIR = os.path.join(WHEEL_DIR, "fused-" + __import__("hashlib").sha256(
    repr((SLIM, NEVER_LOADED, NEVER_LOADED_DIRS, MAY_DIFFER, LZMA_MIN_BYTES, LZMA_PRESET, STRIP_DEBUG)).encode()).hexdigest()[:8])
#: The Python of each Blender release the manifest allows (blender_version_min to
#: blender_version_max, exclusive).
PYTHON_OF_BLENDER = {(5, 0): "3.11", (5, 1): "3.13", (5, 2): "3.13", (5, 3): "3.13"}
#: pip's platform tags per Blender platform, most specific first.
PLATFORM_TAGS = {
    "linux-x64": tuple(f"manylinux_2_{v}_x86_64" for v in range(35, 16, -1))
    + ("manylinux2014_x86_64", "manylinux2010_x86_64", "manylinux1_x86_64"),
    "windows-x64": ("win_amd64",),
    "macos-arm64": tuple(f"macosx_{v}_0_arm64" for v in range(15, 10, -1))
    + tuple(f"macosx_{v}_0_universal2" for v in range(15, 10, -1)) + ("macosx_10_9_universal2",),
    "macos-x64": tuple(f"macosx_{v}_0_x86_64" for v in range(15, 10, -1))
    + tuple(f"macosx_10_{v}_x86_64" for v in range(15, 8, -1))
    + tuple(f"macosx_{v}_0_universal2" for v in range(15, 10, -1)) + ("macosx_10_9_universal2",),
}
# Never copied into the staging folder (big or not part of the extension).
STAGING_IGNORE = (".git", ".venv", ".venv-train", "data", "runs", "out", "wheels", "build", "dist", "batch",
                  "__pycache__", ".pytest_cache", ".hypothesis", "training", "tests", "tools", "scripts", "docs",
                  "samples")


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
    """{distribution: version in this Python} of RUNTIME."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in RUNTIME:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            raise SystemExit(f"{name} is not installed in this Python; run scripts/setup.sh first") from None
    return out


def pythons() -> list[str]:
    return sorted(set(PYTHON_OF_BLENDER.values()), key=lambda v: tuple(map(int, v.split("."))))


def _pip_args(platform: str, python: str) -> list[str]:
    args = ["--only-binary=:all:", "--no-deps", "--python-version", python, "--implementation", "cp"]
    for tag in PLATFORM_TAGS[platform]:
        args += ["--platform", tag]
    return args


def _pins(platform: str, versions: dict[str, str]) -> list[str]:
    return [f"{DIST_ON_PLATFORM.get((n, platform), n)}=={v}" for n, v in versions.items()]


def _resolve_pins(platform: str, python: str, pins: list[str]) -> list[str] | None:
    """Wheel file names pip picks for `pins` on platform/python, or None if one has none."""
    with tempfile.TemporaryDirectory() as tmp:
        report = os.path.join(tmp, "report.json")
        cmd = [sys.executable, "-m", "pip", "install", "--dry-run", "--ignore-installed", "-q",
               "--target", os.path.join(tmp, "t"), "--report", report, *_pip_args(platform, python), *pins]
        if subprocess.run(cmd, capture_output=True, text=True).returncode != 0:
            return None
        with open(report) as f:
            return [i["download_info"]["url"].rsplit("/", 1)[-1] for i in json.load(f)["install"]]


def resolve_wheels(versions: dict[str, str] | None = None) -> tuple[dict[str, list[str]], dict[str, list[str]]]:
    """({platform: wheel names for every Python}, {platform: what has no wheel}) of RUNTIME."""
    versions = versions or installed_versions()
    found, missing = {}, {}
    for platform in PLATFORM_TAGS:
        names, lacking = set(), []
        for python in pythons():
            pins = _pins(platform, versions)
            got = _resolve_pins(platform, python, pins)
            if got is None:  # name the pins without a wheel
                lacking += [f"{p} (Python {python})" for p in pins if _resolve_pins(platform, python, [p]) is None]
                continue
            names.update(got)
        if lacking:
            missing[platform] = lacking
        else:
            found[platform] = sorted(names, key=str.lower)
    return found, missing


def addon_imports() -> set[str]:
    """What the packaged sources import from outside the standard library (anywhere, functions
    too), as "module" (import module) and "module:name" (from module import name): what the
    zip's wheels (or Blender) must provide."""
    import ast

    found = set()
    for top in ("addon", "operators", "cli.py", "__init__.py", "__main__.py"):
        path = os.path.join(ROOT, top)
        files = [path] if path.endswith(".py") else [os.path.join(d, f) for d, _, fs in os.walk(path)
                                                     for f in fs if f.endswith(".py")]
        for f in files:
            with open(f, encoding="utf-8") as fh:
                tree = ast.parse(fh.read())
            for node in ast.walk(tree):
                if isinstance(node, ast.Import):
                    found |= {a.name for a in node.names}
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    found |= {f"{node.module}:{a.name}" for a in node.names}
    return {m for m in found if m.split(".")[0].split(":")[0] not in sys.stdlib_module_names
            and not m.startswith("__future__")}


# ---------------------------------------------------------------- wheel tags
def parse_wheel(filename: str) -> tuple[str, str, str, str, str]:
    """(distribution, version, python tag, abi tag, platform tag) of a wheel file name."""
    parts = os.path.basename(filename)[:-4].split("-")
    if not filename.endswith(".whl") or len(parts) not in (5, 6):
        raise ValueError(f"not a wheel file name: {filename}")
    return parts[0], parts[1], parts[-3], parts[-2], parts[-1]


def wheel_platforms(platform_tag: str) -> set[str]:
    """Blender platforms a wheel's platform tag (possibly compressed: a.b) runs on; "any" -> {"any"}."""
    out = set()
    for tag in platform_tag.split("."):
        if tag == "any":
            out.add("any")
        elif tag.startswith(("manylinux", "musllinux", "linux")) and tag.endswith("_x86_64"):
            out.add("linux-x64")
        elif tag.startswith(("manylinux", "linux")) and tag.endswith("_aarch64"):
            out.add("linux-arm64")
        elif tag == "win_amd64":
            out.add("windows-x64")
        elif tag.startswith("macosx_") and tag.endswith("_arm64"):
            out.add("macos-arm64")
        elif tag.startswith("macosx_") and tag.endswith("_x86_64"):
            out.add("macos-x64")
        elif tag.startswith("macosx_") and tag.endswith("_universal2"):
            out |= {"macos-arm64", "macos-x64"}
        else:
            out.add(tag)
    return out


def wheel_runs_on_python(python_tag: str, abi_tag: str, python: str) -> bool:
    """Whether CPython `python` ("3.11") loads a wheel with these tags (Blender's own rule:
    cpXY exactly, abi3 from its version on, pyX / pyXY any)."""
    major, minor = (int(v) for v in python.split("."))
    for tag in python_tag.split("."):
        m = re.fullmatch(r"(cp|py)(\d)(\d*)", tag)
        if m is None or int(m.group(2)) != major:
            continue
        if not m.group(3) or m.group(1) == "py":
            return True
        if int(m.group(3)) == minor or ("abi3" in abi_tag.split(".") and int(m.group(3)) <= minor):
            return True
    return False


def _version(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in text.split("."))


def supported_pythons(manifest: dict) -> list[str]:
    """The Pythons of the Blender releases from blender_version_min to blender_version_max
    (exclusive); raises ValueError where PYTHON_OF_BLENDER does not know one of them."""
    lo = _version(manifest["blender_version_min"])[:2]
    hi = _version(manifest.get("blender_version_max", "99.0.0"))
    releases = [r for r in PYTHON_OF_BLENDER if lo <= r and r + (0,) < hi]
    if lo not in PYTHON_OF_BLENDER or "blender_version_max" not in manifest:
        raise ValueError(f"blender_version_min {manifest['blender_version_min']} to blender_version_max "
                         f"{manifest.get('blender_version_max')} is not within the known releases "
                         f"{sorted(PYTHON_OF_BLENDER)} (PYTHON_OF_BLENDER)")
    last = max(PYTHON_OF_BLENDER)
    if hi > (last[0], last[1] + 1, 0):
        raise ValueError(f"blender_version_max {manifest['blender_version_max']} allows releases after "
                         f"{last[0]}.{last[1]} whose Python PYTHON_OF_BLENDER does not know")
    return sorted({PYTHON_OF_BLENDER[r] for r in releases}, key=_version)


def check_wheels(platform: str, wheels: list[str], manifest: dict) -> list[str]:
    """Problems of a platform's wheel set: a wheel for another platform or for no supported
    Python, numpy bundled, or a RUNTIME distribution missing for one supported Python."""
    problems = []
    try:
        wanted = supported_pythons(manifest)
    except ValueError as exc:
        return [str(exc)]
    have: dict[str, set[str]] = {}
    for w in wheels:
        dist, _, py, abi, plat = parse_wheel(w)
        dist = re.sub(r"[-_.]+", "-", dist).lower()
        if dist in SHIPPED_BY_BLENDER:
            problems.append(f"{w}: Blender ships {dist}; it must not be bundled")
        runs = wheel_platforms(plat)
        if "any" not in runs and platform not in runs:
            problems.append(f"{w}: built for {', '.join(sorted(runs))}, not {platform}")
        ok = [p for p in wanted if wheel_runs_on_python(py, abi, p)]
        if not ok:
            problems.append(f"{w}: for none of the supported Pythons {', '.join(wanted)}")
        for p in ok:
            have.setdefault(p, set()).add(dist)
    for p in wanted:
        for name in RUNTIME:
            dist = DIST_ON_PLATFORM.get((name, platform), name)
            if dist not in have.get(p, set()):
                problems.append(f"no wheel of {dist} for Python {p} on {platform}")
    return problems


def check_zip(path: str) -> list[str]:
    """Problems of a built platform zip: its manifest names one platform, the wheels it lists
    are the ones it holds, and they pass check_wheels for that platform."""
    import tomllib

    with zipfile.ZipFile(path) as z:
        names = z.namelist()
        manifest = tomllib.loads(z.read("blender_manifest.toml").decode("utf-8"))
    manifest.update(manifest.get("build", {}).get("generated", {}))  # what a split build wrote for this zip
    platforms = manifest.get("platforms", [])
    if len(platforms) != 1:
        return [f"{os.path.basename(path)}: names platforms {platforms}, not one"]
    listed = sorted(os.path.basename(w) for w in manifest.get("wheels", []))
    held = sorted(os.path.basename(n) for n in names if n.startswith("wheels/") and n.endswith(".whl"))
    problems = [f"listed but not in the zip: {w}" for w in sorted(set(listed) - set(held))]
    problems += [f"in the zip but not listed: {w}" for w in sorted(set(held) - set(listed))]
    return problems + check_wheels(platforms[0], held, manifest)


# ---------------------------------------------------------------- manifest
def manifest_wheels(text: str) -> list[str]:
    m = re.search(r"^wheels = \[(.*?)^\]", text, re.S | re.M)
    return re.findall(r'"([^"]+)"', m.group(1)) if m else []


def manifest_platforms(text: str) -> list[str]:
    m = re.search(r"^platforms = \[(.*?)\]", text, re.S | re.M)
    return re.findall(r'"([^"]+)"', m.group(1)) if m else []


def set_manifest_wheels(text: str, wheels: list[str]) -> str:
    body = "".join(f'  "./wheels/{os.path.basename(w)}",\n' for w in wheels)
    new, n = re.subn(r"^wheels = \[.*?^\]", "wheels = [\n" + body + "]", text, flags=re.S | re.M)
    if n != 1:
        raise SystemExit("blender_manifest.toml has no 'wheels = [...]' block")
    return new


def set_manifest_platforms(text: str, platforms: list[str]) -> str:
    body = ", ".join(f'"{p}"' for p in platforms)
    new, n = re.subn(r"^platforms = \[.*?\]", f"platforms = [{body}]", text, flags=re.S | re.M)
    if n != 1:
        raise SystemExit("blender_manifest.toml has no 'platforms = [...]' line")
    return new


def wheels_for(platform: str, wheels: list[str]) -> list[str]:
    """The wheels of `wheels` that run on `platform`."""
    return [w for w in wheels if {"any", platform} & wheel_platforms(parse_wheel(os.path.basename(w))[4])]


def update_manifest() -> dict[str, list[str]]:
    """Resolve RUNTIME for every platform and Python into the manifest's wheels and platforms;
    returns what has no wheel, per platform left out."""
    with open(MANIFEST) as f:
        text = f.read()
    found, missing = resolve_wheels()
    wheels = sorted({w for ws in found.values() for w in ws}, key=str.lower)
    text = set_manifest_platforms(set_manifest_wheels(text, wheels), list(found))
    with open(MANIFEST, "w") as f:
        f.write(text)
    return missing


# ---------------------------------------------------------------- build
def download_wheels(wheels: list[str]) -> None:
    """Fetch the listed wheels that are not yet in ./wheels/ (pip, per platform and Python)."""
    os.makedirs(WHEEL_DIR, exist_ok=True)
    missing = {os.path.basename(w) for w in wheels} - set(os.listdir(WHEEL_DIR))
    for platform in PLATFORM_TAGS:
        for python in pythons():
            group = sorted(w for w in missing if platform in wheel_platforms(parse_wheel(w)[4])
                           and wheel_runs_on_python(*parse_wheel(w)[2:4], python))
            if group:
                specs = [f"{parse_wheel(w)[0]}=={parse_wheel(w)[1]}" for w in group]
                subprocess.run([sys.executable, "-m", "pip", "download", "-q", "-d", WHEEL_DIR,
                                *_pip_args(platform, python), *specs], check=True)
                missing -= set(group)
    if missing:  # the pure-Python ones are fetched with the first group that needs them
        specs = [f"{parse_wheel(w)[0]}=={parse_wheel(w)[1]}" for w in sorted(missing)]
        subprocess.run([sys.executable, "-m", "pip", "download", "-q", "-d", WHEEL_DIR, "--only-binary=:all:",
                        "--no-deps", *specs], check=True)
    still = {os.path.basename(w) for w in wheels} - set(os.listdir(WHEEL_DIR))
    if still:
        raise SystemExit(f"pip did not fetch {sorted(still)}; run --update-manifest")


def _entries(path: str) -> dict[str, zipfile.ZipInfo]:
    with zipfile.ZipFile(path) as z:
        return {i.filename: i for i in z.infolist() if not i.is_dir()}


def _dist_info_file(names, leaf: str) -> str:
    return next(n for n in names if n.count("/") == 1 and n.split("/")[0].endswith(".dist-info")
                and n.endswith("/" + leaf))


def _record_rows(z: zipfile.ZipFile) -> dict[str, str]:
    """{path: "sha256=...,size"} from a wheel's RECORD."""
    import csv
    import io

    record = _dist_info_file(z.namelist(), "RECORD")
    rows = csv.reader(io.StringIO(z.read(record).decode("utf-8")))
    return {r[0]: f"{r[1]},{r[2]}" for r in rows if len(r) == 3 and r[1]}


def _copy_raw(src: zipfile.ZipFile, info: zipfile.ZipInfo, dst: zipfile.ZipFile) -> None:
    """Append `info`'s member of `src` to `dst` as it is compressed (no inflate / deflate)."""
    import copy
    import struct

    src.fp.seek(info.header_offset)
    head = src.fp.read(30)
    name_len, extra_len = struct.unpack("<HH", head[26:30])
    src.fp.seek(info.header_offset + 30 + name_len + extra_len)
    raw = src.fp.read(info.compress_size)
    zi = copy.copy(info)
    zi.flag_bits &= ~0x08  # sizes and CRC go into the local header, no data descriptor
    zi.extra = b""
    _append_member(dst, zi, raw)


def _append_member(dst: zipfile.ZipFile, zi: zipfile.ZipInfo, payload: bytes) -> None:
    """Write member `zi` (its sizes and CRC set) with its already compressed `payload` at the end of `dst`."""
    dst.fp.seek(dst.start_dir)
    zi.header_offset = dst.fp.tell()
    dst.fp.write(zi.FileHeader())
    dst.fp.write(payload)
    dst.start_dir = dst.fp.tell()
    dst.filelist.append(zi)
    dst.NameToInfo[zi.filename] = zi
    dst._didModify = True


def _write_lzma(dst: zipfile.ZipFile, info: zipfile.ZipInfo, data: bytes, preset: int) -> None:
    """Append `data` to `dst` as a ZIP_LZMA member like `info` (name, date, attributes),
    compressed with xz's `preset` (zipfile itself always uses 6); zipfile reads it back."""
    import lzma
    import struct
    import zlib

    props = lzma._encode_filter_properties({"id": lzma.FILTER_LZMA1, "preset": preset})
    comp = lzma.LZMACompressor(lzma.FORMAT_RAW, filters=[{"id": lzma.FILTER_LZMA1, "preset": preset}])
    payload = struct.pack("<BBH", 9, 4, len(props)) + props + comp.compress(data) + comp.flush()
    zi = zipfile.ZipInfo(info.filename, date_time=info.date_time)
    zi.external_attr, zi.create_system = info.external_attr, info.create_system
    zi.compress_type = zipfile.ZIP_LZMA
    zi.flag_bits |= 0x02  # the stream ends with an end-of-payload marker (as zipfile writes it)
    zi.CRC, zi.file_size, zi.compress_size = zlib.crc32(data), len(data), len(payload)
    _append_member(dst, zi, payload)


def _hash_row(data: bytes) -> str:
    """RECORD's "sha256=...,size" of `data`."""
    import base64
    import hashlib

    digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
    return f"sha256={digest},{len(data)}"


def elf_debug_bytes(data: bytes) -> int:
    """Bytes of DWARF sections (.debug_*) in a 64-bit little-endian ELF file; 0 for anything else."""
    import struct

    if data[:6] != b"\x7fELF\x02\x01" or len(data) < 64:
        return 0
    shoff, = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", data, 0x3A)
    if not shoff or shstrndx >= shnum or shoff + shnum * shentsize > len(data):
        return 0
    sections = [struct.unpack_from("<IIQQQQ", data, shoff + i * shentsize) for i in range(shnum)]
    names = sections[shstrndx][4]
    total = 0
    for name, kind, _, _, _, size in sections:
        if kind != 8 and data[names + name:names + name + 7] == b".debug_":  # 8: SHT_NOBITS, no bytes in the file
            total += size
    return total


def strip_debug(data: bytes) -> bytes:
    """`data` (an ELF library) without its debug sections (objcopy --strip-debug: code,
    symbols for linking and RPATH unchanged)."""
    objcopy = shutil.which("objcopy")
    if objcopy is None:
        raise SystemExit("objcopy (GNU binutils) is needed to strip the debug sections of the Linux wheels' "
                         "libraries; install binutils")
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = os.path.join(tmp, "in"), os.path.join(tmp, "out")
        with open(src, "wb") as f:
            f.write(data)
        subprocess.run([objcopy, "--strip-debug", src, dst], check=True)
        with open(dst, "rb") as f:
            return f.read()


def write_wheel(out: str, sources: list[str], tags: list[str] | None) -> None:
    """Write the wheel `out` holding the files of `sources` (the first one's where a path is in
    several), less SLIM's, with WHEEL's Tag lines set to `tags` (None: kept) and RECORD
    rewritten from the sources' RECORDs. Members of LZMA_MIN_BYTES or more are stored
    LZMA-compressed (ELF debug sections stripped first), the others copied compressed as
    they are."""
    dist = parse_wheel(os.path.basename(sources[0]))[0].lower()
    opened = {src: zipfile.ZipFile(src) for src in sources}
    files: dict[str, tuple[str, zipfile.ZipInfo]] = {}
    hashes: dict[str, str] = {}
    for src, z in opened.items():
        rows = _record_rows(z)
        for info in z.infolist():
            if not info.is_dir() and info.filename not in files and not _slimmed(info.filename, dist):
                files[info.filename] = (src, info)
                if info.filename in rows:
                    hashes[info.filename] = rows[info.filename]
    wheel_meta, record = _dist_info_file(files, "WHEEL"), _dist_info_file(files, "RECORD")
    lines = [ln for ln in opened[files[wheel_meta][0]].read(wheel_meta).decode("utf-8").splitlines()
             if ln.strip() and (tags is None or not ln.startswith("Tag:"))]  # a blank line would end the header block
    tmp = out + ".part"
    try:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
            for name, (src, info) in files.items():
                if name in (wheel_meta, record):
                    continue
                if info.file_size >= LZMA_MIN_BYTES:
                    data = opened[src].read(name)
                    if STRIP_DEBUG and elf_debug_bytes(data):
                        data = strip_debug(data)
                        hashes[name] = _hash_row(data)
                    _write_lzma(z, info, data, LZMA_PRESET)
                else:
                    _copy_raw(opened[src], info, z)
                if name not in hashes:  # a file its RECORD does not hash
                    hashes[name] = _hash_row(opened[src].read(name))
            data = ("\n".join(lines + [f"Tag: {tag}" for tag in tags or ()]) + "\n").encode("utf-8")
            z.writestr(wheel_meta, data)
            hashes[wheel_meta] = _hash_row(data)
            rows = [f"{n},{hashes[n]}" for n in files if n != record]
            z.writestr(record, "\n".join(rows + [f"{record},,"]) + "\n")
    finally:
        for zs in opened.values():
            zs.close()
    os.replace(tmp, out)


def _may_differ(name: str, dist: str) -> bool:
    """Whether a path two fused wheels share may hold other bytes in each (never loaded,
    rewritten, or MAY_DIFFER's)."""
    return (name.endswith(("/RECORD", "/WHEEL") + NEVER_LOADED) or _slimmed(name, dist)
            or any(d in name for d in NEVER_LOADED_DIRS) or any(re.match(p, name) for p in MAY_DIFFER.get(dist, ())))


def _slimmed(name: str, dist: str) -> bool:
    return any(re.match(p, name) for p in SLIM.get(dist, ()))


def fuse_wheels(wheels: list[str], folder: str = FUSED_DIR) -> list[str]:
    """The wheels to ship (paths in `folder`): one wheel for every Python where the wheels of
    one distribution, version and platform tag hold the same bytes under every path they
    share that is loaded, MAY_DIFFER's aside (their compiled modules carry the Python in their
    names, so open3d's 70 MB library, scipy's OpenBLAS and the GUI-free rest are shipped
    once, not once per Python), tagged cp311.cp313 (PEP 425 compressed tags, read by Blender
    as both); every wheel rewritten by write_wheel (SLIM's files left out, large members
    LZMA-compressed, debug sections stripped). Made once into `folder`."""
    groups: dict[tuple, list[str]] = {}
    for w in wheels:
        dist, version, py, abi, plat = parse_wheel(os.path.basename(w))
        groups.setdefault((dist.lower(), version, plat), []).append(os.path.basename(w))
    os.makedirs(folder, exist_ok=True)
    out = []
    for (dist, version, plat), names in sorted(groups.items()):
        names = sorted(names)
        paths = [os.path.join(WHEEL_DIR, n) for n in names]
        fusable = len(names) > 1 and all(parse_wheel(n)[3] != "none" for n in names)
        if fusable:
            entries = [_entries(p) for p in paths]
            for a in entries[1:]:
                shared = set(a) & set(entries[0])
                if any((a[n].CRC, a[n].file_size) != (entries[0][n].CRC, entries[0][n].file_size)
                       for n in shared if not _may_differ(n, dist)):
                    fusable = False
        if fusable:
            out.append(_rewrite(folder, names, paths, plat))
        else:  # every wheel is rewritten: SLIM, LZMA and the debug strip apply to it too
            out += [_rewrite(folder, [n], [p], plat) for n, p in zip(names, paths)]
    return out


def _rewrite(folder: str, names: list[str], paths: list[str], plat: str) -> str:
    """The wheel of `paths` (several: fused) less SLIM's files in `folder`, made once."""
    if len(names) == 1:  # one wheel: its name and Tag lines kept
        name = os.path.join(folder, names[0])
        if not os.path.isfile(name):
            write_wheel(name, paths, None)
        return name
    pys, abis = [parse_wheel(n)[2] for n in names], [parse_wheel(n)[3] for n in names]
    dist, version = parse_wheel(names[0])[:2]
    name = os.path.join(folder, f"{dist}-{version}-{'.'.join(pys)}-{'.'.join(abis)}-{plat}.whl")
    if not os.path.isfile(name):
        write_wheel(name, paths, [f"{p}-{a}-{pt}" for p, a in zip(pys, abis) for pt in plat.split(".")])
    return name


def stage(dest: str, wheels: list[str], platforms: list[str]) -> None:
    """Copy the extension sources into dest, with `wheels` (paths; hard links where possible)
    and a manifest listing them and `platforms`."""
    def ignore(folder, names):
        top = os.path.abspath(folder) == ROOT
        return [n for n in names if (top and n in STAGING_IGNORE) or n == "__pycache__" or n.endswith(".pyc")]

    shutil.copytree(ROOT, dest, ignore=ignore, symlinks=False)
    with open(MANIFEST) as f:
        text = f.read()
    if wheels:
        os.makedirs(os.path.join(dest, "wheels"))
        for src in wheels:
            dst = os.path.join(dest, "wheels", os.path.basename(src))
            try:
                os.link(src, dst)
            except OSError:
                shutil.copyfile(src, dst)
    text = set_manifest_platforms(set_manifest_wheels(text, wheels), platforms)
    with open(os.path.join(dest, "blender_manifest.toml"), "w") as f:
        f.write(text)


def run_blender_ext(*args: str) -> None:
    subprocess.run([sys.executable, blender_ext_script(), *args], check=True)


def build(out_dir: str = DIST_DIR, platforms: list[str] | None = None) -> list[str]:
    """Build, check and validate one zip per platform (default: the manifest's) with its
    wheels; returns their paths."""
    with open(MANIFEST) as f:
        text = f.read()
    wheels, known = manifest_wheels(text), manifest_platforms(text)
    if not wheels:
        raise SystemExit("the manifest lists no wheels: run with --update-manifest first")
    platforms = platforms or known
    unknown = [p for p in platforms if p not in known]
    if unknown:
        raise SystemExit(f"the manifest has no wheels for {unknown} (its platforms: {known})")
    wheels = sorted({w for p in platforms for w in wheels_for(p, wheels)}, key=str.lower)
    download_wheels(wheels)
    out_dir = os.path.abspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        src = os.path.join(tmp, "scan_to_cad")
        stage(src, fuse_wheels(wheels), platforms)
        run_blender_ext("build", "--source-dir", src, "--output-dir", out_dir, "--split-platforms")
    version = re.search(r'^version = "([^"]+)"', text, re.M).group(1)
    paths = [os.path.join(out_dir, zip_name(version, p)) for p in platforms]
    for path in paths:
        problems = check_zip(path)
        if problems:
            raise SystemExit(f"{path}:\n  " + "\n  ".join(problems))
        run_blender_ext("validate", path)
    return paths


def zip_name(version: str, platform: str) -> str:
    """File name blender_ext.py build --split-platforms gives a platform's zip."""
    return f"scan_to_cad-{version}-{platform.replace('-', '_')}.zip"


def build_without_wheels(output: str) -> str:
    """One zip of the sources only (every platform, no wheels), validated; returns its path."""
    output = os.path.abspath(output)
    os.makedirs(os.path.dirname(output), exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        src = os.path.join(tmp, "scan_to_cad")
        with open(MANIFEST) as f:
            stage(src, [], manifest_platforms(f.read()))
        run_blender_ext("build", "--source-dir", src, "--output-filepath", output)
    run_blender_ext("validate", output)
    return output


_INSTALL_TIMER = r"""
import sys, time
import bpy
t = time.perf_counter()
ok = bpy.ops.extensions.package_install_files(repo="user_default", filepath=sys.argv[1], enable_on_install=True)
print("SECONDS", time.perf_counter() - t, time.process_time(), sorted(ok))
"""


def time_install(path: str) -> tuple[float, float]:
    """Seconds Blender's own installer takes on `path` (package_install_files with
    enable_on_install: the zip unpacked, the wheels for this Python unpacked, the add-on
    enabled), into a fresh temporary user repository, and the CPU seconds of that Blender
    process (its start included: a figure less hit by the machine's load)."""
    with tempfile.TemporaryDirectory() as user:
        env = dict(os.environ, BLENDER_USER_RESOURCES=user)
        r = subprocess.run([sys.executable, "-c", _INSTALL_TIMER, os.path.abspath(path)], capture_output=True,
                           text=True, env=env, cwd=user)
    line = next((ln for ln in r.stdout.splitlines() if ln.startswith("SECONDS ")), None)
    if r.returncode != 0 or line is None or not line.endswith("['FINISHED']"):
        raise SystemExit(f"installing {path} failed:\n{r.stdout[-2000:]}{r.stderr[-2000:]}")
    return float(line.split()[1]), float(line.split()[2])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-o", "--output", default=None,
                    help="output folder of the platform zips (default dist/); with --no-wheels the zip's path")
    ap.add_argument("--platform", action="append", choices=sorted(PLATFORM_TAGS),
                    help="build only this platform's zip (repeatable; default every platform of the manifest)")
    ap.add_argument("--no-wheels", action="store_true", help="one zip without the third-party wheels")
    ap.add_argument("--update-manifest", action="store_true",
                    help="resolve the wheel list from .venv's versions and write it into the manifest")
    ap.add_argument("--check", nargs="+", metavar="ZIP", help="check built zips and exit")
    ap.add_argument("--time-install", nargs="+", metavar="ZIP",
                    help="time Blender's installer on each zip, in turns (--rounds), and exit")
    ap.add_argument("--rounds", type=int, default=2, help="rounds of --time-install (default 2)")
    args = ap.parse_args(argv)
    if args.time_install:
        times: dict[str, list[tuple[float, float]]] = {p: [] for p in args.time_install}
        for _ in range(args.rounds):
            for path in args.time_install:  # in turns, so a change of load hits each zip alike
                times[path].append(time_install(path))
                wall, cpu = times[path][-1]
                print(f"{path}: {wall:.1f} s, CPU {cpu:.1f} s (load {os.getloadavg()[0]:.1f})", flush=True)
        for path, ts in times.items():
            print(f"{path}: {os.path.getsize(path) / 1e6:.1f} MB, install min {min(t[0] for t in ts):.1f} s, "
                  f"CPU min {min(t[1] for t in ts):.1f} s of {len(ts)}")
        return 0
    if args.check:
        bad = 0
        for path in args.check:
            problems = check_zip(path)
            print(f"{path}: " + ("ok" if not problems else "\n  " + "\n  ".join(problems)))
            bad += bool(problems)
        return 1 if bad else 0
    if args.update_manifest:
        missing = update_manifest()
        with open(MANIFEST) as f:
            text = f.read()
        print(f"wrote {len(manifest_wheels(text))} wheels for {manifest_platforms(text)} into {MANIFEST}")
        for platform, lacking in missing.items():
            print(f"left out {platform}: no wheel of " + ", ".join(lacking))
        return 0
    if args.no_wheels:
        path = build_without_wheels(args.output or os.path.join(DIST_DIR, "scan_to_cad.zip"))
        print(f"built {path} ({os.path.getsize(path) / 1e6:.1f} MB)")
        return 0
    for path in build(args.output or DIST_DIR, args.platform):
        with zipfile.ZipFile(path) as z:
            n = sum(1 for i in z.namelist() if i.endswith(".whl"))
        print(f"built {path} ({os.path.getsize(path) / 1e6:.1f} MB, {n} wheels)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
