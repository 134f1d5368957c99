"""Seeded fuzzing of the scan readers (addon/io_scan/, issue 32).

Mutates small valid files of every format (PLY ascii / little / big endian with faces,
PCD ascii / binary / binary_compressed, XYZ / PTS / TXT, LAS 1.2 / 1.4, LAZ 1.2 / 1.4
written by laspy with lazrs, E57 with one scan and with two posed scans written by pye57, their
page checksums mostly recomputed after the mutation) and,
when ../shared/realdata is there, real PCL files: bit flips, byte edits, truncations,
insertions, deletions, header lines duplicated or dropped, header tokens replaced by
hostile values (negative, 2^31, 2^63, 1.7e308, empty, non-UTF-8), binary integers
patched with huge numbers, splices of two files. Each case is read in a worker
process with a watchdog (--timeout) and a memory cap (RLIMIT_AS, --mem-mb above the
worker's size after its imports); a worker that hangs or dies is replaced.

Outcomes: ok (a scan that keeps the invariants), refused (ScanToCADError), crash
(any other exception, or io_scan's UnexpectedReaderError), invalid (a scan that breaks
an invariant), memory (MemoryError under the cap), hang (no answer in --timeout),
died (the worker was killed by a signal). Crashes, invalid scans, memory blow-ups,
hangs and deaths are counted by signature and printed as a table.

    nice -n 10 .venv/bin/python tools/fuzz_readers.py --cases 20000 --seed 1
    .venv/bin/python tools/fuzz_readers.py --cases 2000 --root /tmp/io_base  # older code
    ... --write   puts the figures in docs/results.md (the fuzz_readers section)

One worker, one core; the whole run is a pure function of --seed and --cases (and of
the real files present).
"""
from __future__ import annotations

import argparse
import collections
import importlib.util
import json
import os
import random
import re
import select
import signal
import struct
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
REALDATA = os.path.join(os.path.dirname(REPO), "shared", "realdata")
MARK_BEGIN, MARK_END = "<!-- fuzz_readers -->", "<!-- /fuzz_readers -->"


# ------------------------------------------------------------------ worker

def _import_root(root: str) -> None:
    """Make `import scan_to_cad` load the tree at `root`: the installed package (the .venv
    link) when it is that tree, else the tree loaded by path as `scan_to_cad` (importlib;
    sys.path is left alone). Before any scan_to_cad import."""
    root = os.path.realpath(root)
    found = importlib.util.find_spec("scan_to_cad")
    if found is not None and any(os.path.realpath(p) == root for p in found.submodule_search_locations or ()):
        return
    spec = importlib.util.spec_from_file_location("scan_to_cad", os.path.join(root, "__init__.py"),
                                                  submodule_search_locations=[root])
    package = importlib.util.module_from_spec(spec)
    sys.modules["scan_to_cad"] = package
    spec.loader.exec_module(package)


def _reader_file(filename: str) -> str | None:
    """'io_scan.py' or 'io_scan/<module>.py' for a frame in the readers (one module before
    the split into a package, a package after), else None."""
    parts = filename.replace(os.sep, "/").split("/")
    if parts[-1] == "io_scan.py":
        return "io_scan.py"
    if len(parts) >= 2 and parts[-2] == "io_scan" and parts[-1].endswith(".py"):
        return "io_scan/" + parts[-1]
    return None


def worker(root: str, mem_mb: int, fault_path: str) -> None:
    """Read the scan files named on stdin, one per line; answer one JSON line each."""
    import faulthandler
    import resource
    import traceback

    _import_root(root)
    import numpy as np
    import laspy  # noqa: F401  (imported before the cap and the clock)
    try:
        import pye57  # noqa: F401  (the same, for E57)
    except ImportError:  # an environment without it: its E57 cases are refused
        pass
    from scan_to_cad.addon import io_scan
    from scan_to_cad.addon.errors import ScanToCADError

    fault = open(fault_path, "w")
    faulthandler.register(signal.SIGUSR1, file=fault, all_threads=False)
    unexpected = getattr(io_scan, "UnexpectedReaderError", None)
    with open("/proc/self/status") as f:
        vm = next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmSize:"))
    cap = vm + mem_mb * 2 ** 20
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
    f32 = float(np.finfo(np.float32).max)

    def where(exc: BaseException) -> str:
        frames = traceback.extract_tb(exc.__traceback__)
        mine = [fr for fr in frames if _reader_file(fr.filename)]
        fr = (mine or frames or [None])[-1]
        if fr is None:
            return "?"
        inner = frames[-1]
        at = f"{_reader_file(fr.filename) or os.path.basename(fr.filename)}:{fr.lineno} {fr.name}"
        if inner is not fr:
            at += f" -> {os.path.basename(inner.filename)}:{inner.lineno} {inner.name}"
        return at

    def check(scan) -> str | None:
        p = scan.points
        if not (isinstance(p, np.ndarray) and p.dtype == np.float64 and p.ndim == 2 and p.shape[1] == 3):
            return f"points {getattr(p, 'dtype', '?')} {getattr(p, 'shape', '?')}"
        n = p.shape[0]
        if n < 2:
            return "fewer than 2 points"
        if not np.isfinite(p).all():
            return "non-finite points"
        if np.abs(p).max() > f32:
            return "points beyond float32"
        if not (np.shape(scan.offset) == (3,) and np.isfinite(scan.offset).all()):
            return "bad offset"
        for key, shape in (("colors", (n, 3)), ("normals", (n, 3)), ("intensity", (n,))):
            a = getattr(scan, key)
            if a is not None:
                if np.shape(a) != shape:
                    return f"{key} of shape {np.shape(a)} for {n} points"
                if not np.isfinite(a).all():
                    return f"non-finite {key}"
        if scan.colors is not None and (scan.colors.min() < 0 or scan.colors.max() > 1):
            return "colours outside [0, 1]"
        return None

    out = sys.stdout
    for line in sys.stdin:
        path = line.rstrip("\n")
        t = time.perf_counter()
        try:
            scan = io_scan.read_scan(path)
        except MemoryError as exc:
            res = {"kind": "memory", "sig": "MemoryError " + where(exc)}
        except ScanToCADError as exc:
            cause = exc.__cause__
            if isinstance(cause, MemoryError) or "too large for the available memory" in str(exc):
                res = {"kind": "memory", "sig": "MemoryError " + (where(cause) if cause else where(exc))}
            elif unexpected is not None and isinstance(exc, unexpected):
                c = cause or exc
                res = {"kind": "crash", "sig": f"{type(c).__name__} {where(c)} (wrapped)"}
            elif "\n" in str(exc) or not str(exc):
                res = {"kind": "crash", "sig": "ScanToCADError with an empty or multi-line message"}
            else:
                res = {"kind": "refused", "sig": str(exc)[:90]}
        except RecursionError as exc:
            res = {"kind": "crash", "sig": "RecursionError " + where(exc)}
        except Exception as exc:  # noqa: BLE001 - what the fuzzing is for
            res = {"kind": "crash", "sig": f"{type(exc).__name__} {where(exc)}"}
        else:
            bad = check(scan)
            res = {"kind": "invalid", "sig": bad} if bad else {"kind": "ok", "sig": ""}
            del scan
        res["s"] = round(time.perf_counter() - t, 4)
        res["rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
        out.write(json.dumps(res) + "\n")
        out.flush()


class Worker:
    def __init__(self, root: str, mem_mb: int, tmp: str):
        self.fault_path = os.path.join(tmp, f"fault_{time.monotonic_ns()}.txt")
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        self.proc = subprocess.Popen(
            [sys.executable, os.path.abspath(__file__), "--worker", "--root", root, "--mem-mb", str(mem_mb),
             "--fault", self.fault_path],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, bufsize=1,
            env=env,
        )

    def ask(self, path: str, timeout: float) -> dict:
        try:
            self.proc.stdin.write(path + "\n")
            self.proc.stdin.flush()
        except BrokenPipeError:
            return self._died()
        first = timeout + 60.0 if not hasattr(self, "_warm") else timeout  # the first answer waits for imports
        ready, _, _ = select.select([self.proc.stdout], [], [], first)
        if not ready:
            return self._hang()
        line = self.proc.stdout.readline()
        if not line:
            return self._died()
        self._warm = True
        return json.loads(line)

    def _hang(self) -> dict:
        try:
            os.kill(self.proc.pid, signal.SIGUSR1)
            time.sleep(0.5)
        except OSError:
            pass
        self.kill()
        where = "?"
        try:
            frames = [ln.strip() for ln in open(self.fault_path) if ln.strip().startswith("File")]
            if frames:  # faulthandler prints the innermost frame first: 'File "/p/x.py", line 66 in f'
                def short(fr, line=True):
                    m = re.match(r'File "(.*)", line (\S+) in (.*)', fr)
                    if not m:
                        return fr
                    base = _reader_file(m.group(1)) or os.path.basename(m.group(1))
                    return f"{base}:{m.group(2)} {m.group(3)}" if line else f"{base} {m.group(3)}"
                mine = [fr for fr in frames if _reader_file(fr.split('"')[1] if '"' in fr else fr)] or frames
                where = short(mine[0])
                if mine[0] is not frames[0]:  # the library's frame without its line: one loop, one signature
                    where += " -> " + short(frames[0], line=False)
        except OSError:
            pass
        return {"kind": "hang", "sig": f"hang in {where}", "s": None, "rss_mb": None}

    def _died(self) -> dict:
        self.kill()
        rc = self.proc.returncode
        return {"kind": "died", "sig": f"worker died (exit {rc})", "s": None, "rss_mb": None}

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()

    def close(self) -> None:
        try:
            self.proc.stdin.close()
            self.proc.wait(timeout=10)
        except Exception:  # noqa: BLE001
            self.kill()


# ------------------------------------------------------------------- seeds

def _lzf_literals(raw: bytes) -> bytes:
    out = bytearray()
    for i in range(0, len(raw), 32):
        out.append(len(raw[i:i + 32]) - 1)
        out += raw[i:i + 32]
    return bytes(out)


def _lzf_runs(raw: bytes) -> bytes:
    """A small LZF compressor (literals and back-references to repeated bytes), so the
    mutations also hit the decoder's back-reference paths."""
    out = bytearray()
    lit = bytearray()
    i, n = 0, len(raw)

    def flush():
        for k in range(0, len(lit), 32):
            out.append(len(lit[k:k + 32]) - 1)
            out.extend(lit[k:k + 32])
        lit.clear()

    while i < n:
        run = 1
        while i + run < n and raw[i + run] == raw[i] and run < 264:
            run += 1
        if run >= 4 and i > 0 and raw[i - 1] == raw[i]:
            flush()
            length = run - 2  # copies `run` bytes from one back (distance 1)
            if length < 7:
                out.append(length << 5)
            else:
                out += bytes([7 << 5, length - 7])
            out.append(0)
            i += run
        else:
            lit.append(raw[i])
            i += 1
    flush()
    return bytes(out)


def _e57_seeds(tmp: str, pts, cols, inten) -> list[tuple[str, str, bytes, float]]:
    """E57 files written by pye57: one scan with colours and intensity; two scans with poses."""
    import numpy as np
    import pye57

    raw = {"cartesianX": pts[:, 0], "cartesianY": pts[:, 1], "cartesianZ": pts[:, 2],
           "colorRed": (cols[:, 0] * 255).astype(np.uint8), "colorGreen": (cols[:, 1] * 255).astype(np.uint8),
           "colorBlue": (cols[:, 2] * 255).astype(np.uint8), "intensity": inten.astype(np.float32)}
    out = []
    for label, poses in (("e57-one", [None]), ("e57-two-poses", [([0.9, 0.0, 0.0, 0.43589], [2.0, -1.0, 0.5]),
                                                                   ([1.0, 0.0, 0.0, 0.0], [500000.0, 5e6, 120.0])])):
        p = os.path.join(tmp, label + ".e57")
        with pye57.E57(p, mode="w") as f:
            for pose in poses:
                kw = {} if pose is None else {"rotation": np.array(pose[0]), "translation": np.array(pose[1])}
                f.write_scan_raw(raw, **kw)
        out.append((label, ".e57", open(p, "rb").read(), 0.6))
    return out


def seeds(tmp: str) -> list[tuple[str, str, bytes, float]]:
    """[(label, extension, bytes, weight)] of valid files."""
    import numpy as np
    import laspy

    _import_root(REPO)
    from scan_to_cad.addon.io_scan import write_ply

    rng = np.random.default_rng(0)
    out = []
    n = 40
    pts = rng.uniform(-3, 3, (n, 3))
    cols = rng.uniform(0, 1, (n, 3))
    nrm = rng.normal(size=(n, 3))
    inten = rng.uniform(0, 4000, n)
    for label, kw in (("ply-ascii", dict(binary=False)), ("ply-le", dict()),
                      ("ply-be", dict(big_endian=True, coord_type="double", color_type="ushort"))):
        p = os.path.join(tmp, label + ".ply")
        write_ply(p, pts, cols, nrm, inten, **kw)
        out.append((label, ".ply", open(p, "rb").read(), 1.0))
    faces = (b"ply\nformat ascii 1.0\ncomment mesh\nelement vertex 4\nproperty float x\nproperty float y\n"
             b"property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
             b"element face 2\nproperty list uchar int vertex_indices\nend_header\n"
             b"0 0 0 255 0 0\n1 0 0 0 255 0\n0 1 0 0 0 255\n1 1 1 9 9 9\n3 0 1 2\n3 1 2 3\n")
    out.append(("ply-faces", ".ply", faces, 0.5))
    # binary PLY with an element before the vertices
    head = (b"ply\nformat binary_little_endian 1.0\nelement camera 1\nproperty float view_px\n"
            b"property float view_py\nelement vertex 6\nproperty double x\nproperty double y\n"
            b"property double z\nproperty float intensity\nend_header\n")
    rec = np.zeros(6, dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("i", "<f4")])
    rec["x"], rec["y"], rec["z"], rec["i"] = pts[:6, 0], pts[:6, 1], pts[:6, 2], inten[:6]
    out.append(("ply-camera", ".ply", head + np.zeros(2, "<f4").tobytes() + rec.tobytes(), 0.5))

    def pcd(fields, size, type_, count, npts, data, body):
        return (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {fields}\nSIZE {size}\n"
                f"TYPE {type_}\nCOUNT {count}\nWIDTH {npts}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
                f"POINTS {npts}\nDATA {data}\n").encode() + body

    rgb = (np.round(cols * 255).astype(np.uint32) * np.array([65536, 256, 1], np.uint32)).sum(1).astype(np.uint32)
    body = "".join(f"{a:.6f} {b:.6f} {c:.6f} {int(r)} {i:.2f}\n" for (a, b, c), r, i in zip(pts, rgb, inten))
    out.append(("pcd-ascii", ".pcd", pcd("x y z rgb intensity", "4 4 4 4 4", "F F F U F", "1 1 1 1 1", n,
                                         "ascii", body.encode()), 1.0))
    rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("_", "u1", (4,)), ("rgb", "<f4"),
                             ("normal_x", "<f4"), ("normal_y", "<f4"), ("normal_z", "<f4")])
    rec["x"], rec["y"], rec["z"] = pts.T.astype("<f4")
    rec["rgb"] = rgb.view("<f4")
    rec["normal_x"], rec["normal_y"], rec["normal_z"] = nrm.T.astype("<f4")
    out.append(("pcd-binary", ".pcd", pcd("x y z _ rgb normal_x normal_y normal_z", "4 4 4 1 4 4 4 4",
                                          "F F F U F F F F", "1 1 1 4 1 1 1 1", n, "binary", rec.tobytes()), 1.0))
    soa = b"".join(np.ascontiguousarray(a, "<f4").tobytes() for a in (pts[:, 0], pts[:, 1], pts[:, 2], inten))
    for label, comp in (("pcd-lzf-literal", _lzf_literals), ("pcd-lzf-runs", _lzf_runs)):
        raw = soa if label.endswith("literal") else soa[:80] + bytes(4 * n * 4 - 80)
        packed = comp(raw)
        out.append((label, ".pcd", pcd("x y z intensity", "4 4 4 4", "F F F F", "1 1 1 1", n,
                                       "binary_compressed", struct.pack("<II", len(packed), len(raw)) + packed),
                    1.0))
    xyz = "".join(f"{a:.5f} {b:.5f} {c:.5f} {int(r * 255)} {int(g * 255)} {int(bl * 255)}\n"
                  for (a, b, c), (r, g, bl) in zip(pts, cols))
    out.append(("xyz-rgb", ".xyz", xyz.encode(), 1.0))
    pts_ = f"{n}\n" + "".join(f"{a:.4f} {b:.4f} {c:.4f} {int(i)} 10 200 30\n" for (a, b, c), i in zip(pts, inten))
    out.append(("pts-count", ".pts", pts_.encode(), 1.0))
    txt = "# x,y,z,i\n" + "".join(f"{a:.4f},{b:.4f},{c:.4f},{i:.1f}\n" for (a, b, c), i in zip(pts, inten))
    out.append(("txt-comma", ".txt", txt.encode(), 0.7))
    for label, version, fmt in (("las-1.2", "1.2", 3), ("las-1.4", "1.4", 7)):
        header = laspy.LasHeader(point_format=fmt, version=version)
        header.scales = [0.001] * 3
        header.offsets = [500000.0, 4000000.0, 0.0]
        las = laspy.LasData(header)
        las.x, las.y, las.z = pts[:, 0] + 500000.0, pts[:, 1] + 4000000.0, pts[:, 2]
        las.red, las.green, las.blue = (cols * 65535).astype(np.uint16).T
        las.intensity = inten.astype(np.uint16)
        p = os.path.join(tmp, label + ".las")
        las.write(p)
        raw = open(p, "rb").read()
        out.append((label, ".las", raw, 1.0))
        if version == "1.2":
            laz = bytearray(raw)
            laz[104] |= 0x80
            out.append(("laz-flag", ".laz", bytes(laz), 0.3))
        p = os.path.join(tmp, label + ".laz")
        las.write(p)  # really compressed (lazrs)
        out.append((label.replace("las", "laz"), ".laz", open(p, "rb").read(), 0.7))
    out += _e57_seeds(tmp, pts, cols, inten)
    # real files (PCL's samples): an ascii one cut to 300 points, the compressed ones whole (slow: rare)
    if os.path.isdir(REALDATA):
        for fn in sorted(os.listdir(REALDATA)):
            if not fn.endswith(".pcd"):
                continue
            raw = open(os.path.join(REALDATA, fn), "rb").read()
            if b"DATA ascii" in raw[:2000]:
                head, _, body = raw.partition(b"DATA ascii\n")
                lines = body.split(b"\n")[:300]
                head = b"\n".join(ln if not ln.startswith((b"WIDTH", b"POINTS")) else
                                  ln.split(b" ")[0] + b" 300" for ln in head.split(b"\n"))
                out.append(("real-" + fn[:-4] + "-300", ".pcd", head + b"DATA ascii\n" + b"\n".join(lines) + b"\n",
                            0.7))
            else:
                out.append(("real-" + fn[:-4], ".pcd", raw, 0.02))
    return out


# --------------------------------------------------------------- mutations

_CRC32C = []
for _i in range(256):
    _c = _i
    for _ in range(8):
        _c = (_c >> 1) ^ 0x82F63B78 if _c & 1 else _c >> 1
    _CRC32C.append(_c)


def e57_recrc(data: bytes) -> bytes:
    """An E57 file with the CRC-32C (big endian) of every whole 1024-byte page recomputed, so
    libE57 parses a mutation instead of refusing its page's checksum."""
    d = bytearray(data)
    for start in range(0, len(d) - 1023, 1024):
        c = 0xFFFFFFFF
        for x in d[start:start + 1020]:
            c = _CRC32C[(c ^ x) & 0xFF] ^ (c >> 8)
        d[start + 1020:start + 1024] = struct.pack(">I", c ^ 0xFFFFFFFF)
    return bytes(d)


HOSTILE = [b"-1", b"0", b"-2", b"1", b"2147483648", b"4294967295", b"4294967296", b"9223372036854775808",
           b"18446744073709551616", b"1000000000", b"1.7e308", b"-1.7e308", b"1e39", b"nan", b"inf", b"",
           b"\xff\xfe", b"3 3", b"x", b"binary", b"ascii", b"binary_compressed", b"F", b"U", b"8", b"2"]


def mutate(rng: random.Random, data: bytes, others: list[bytes]) -> tuple[bytes, list[str]]:
    d = bytearray(data)
    ops = []
    for _ in range(rng.choice([1, 1, 1, 2, 2, 3, 4])):
        if not d:
            break
        op = rng.choice(["flip", "flip", "byte", "truncate", "insert", "delete", "token", "token", "token",
                         "line-dup", "line-drop", "int", "int", "splice", "body-number"])
        ops.append(op)
        head_end = min(len(d), max(64, d.find(b"end_header") + 11, d.find(b"\nDATA") + 24, 400))
        i = rng.randrange(len(d))
        if op == "flip":
            for _ in range(rng.choice([1, 1, 2, 8])):
                j = rng.randrange(len(d)) if rng.random() < 0.5 else rng.randrange(head_end)
                d[j] ^= 1 << rng.randrange(8)
        elif op == "byte":
            d[rng.randrange(head_end)] = rng.choice([0, 9, 10, 13, 32, 45, 46, 48, 57, 127, 128, 255])
        elif op == "truncate":
            del d[rng.choice([i, rng.randrange(head_end), len(d) - rng.randint(1, 16)]):]
        elif op == "insert":
            d[i:i] = rng.choice([bytes(rng.randrange(256) for _ in range(rng.randint(1, 16))), b"\n", b" ",
                                 b"\x00" * rng.randint(1, 64), rng.choice(HOSTILE)])
        elif op == "delete":
            del d[i:i + rng.randint(1, 32)]
        elif op in ("token", "line-dup", "line-drop"):
            head, rest = bytes(d[:head_end]), bytes(d[head_end:])
            lines = head.split(b"\n")
            k = rng.randrange(len(lines))
            if op == "line-dup":
                lines.insert(k, lines[k])
            elif op == "line-drop":
                del lines[k]
            else:
                toks = lines[k].split(b" ")
                toks[rng.randrange(len(toks))] = rng.choice(HOSTILE)
                lines[k] = b" ".join(toks)
            d = bytearray(b"\n".join(lines) + rest)
        elif op == "int":  # a binary count/offset: LAS header fields, or anywhere
            las_fields = [(94, 2), (96, 4), (100, 4), (104, 1), (105, 2), (107, 4), (235, 8), (243, 4),
                          (247, 8), (227, 8)]
            if d[:4] == b"LASF" and rng.random() < 0.8:
                pos, width = rng.choice(las_fields)
            else:
                pos, width = rng.randrange(len(d)), rng.choice([1, 2, 4, 8])
            value = rng.choice([0, 1, 2, 9, 255, 2 ** 15, 2 ** 16 - 1, 2 ** 31, 2 ** 32 - 1, 2 ** 63, 2 ** 64 - 1,
                                rng.randrange(2 ** (8 * width))]) % (2 ** (8 * width))
            d[pos:pos + width] = value.to_bytes(width, "little")
        elif op == "splice":
            o = rng.choice(others)
            j = rng.randrange(len(o))
            d = d[:i] + bytearray(o[j:j + rng.randint(1, 4096)])
        elif op == "body-number":
            j = d.find(b" ", rng.randrange(len(d)))
            if j >= 0:
                d[j:j] = b" " + rng.choice([b"1.7e308", b"-1.7e308", b"1e39", b"nan", b"1e400", b"-0"])
    return bytes(d), ops


# --------------------------------------------------------------------- run

def run(args) -> dict:
    rng = random.Random(args.seed)
    tmp = tempfile.mkdtemp(prefix="fuzz_readers_")
    pool = seeds(tmp)
    weights = [w for *_, w in pool]
    others = [b for _, _, b, _ in pool if len(b) < 200000]
    counts = collections.Counter()
    by_sig: dict[tuple[str, str], dict] = {}
    slowest = (0.0, "")
    max_rss = 0.0
    w = Worker(args.root, args.mem_mb, tmp)
    t0 = time.perf_counter()
    try:
        for case in range(args.cases):
            label, ext, data, _ = rng.choices(pool, weights)[0]
            mutated, ops = mutate(rng, data, others)
            if ext == ".e57" and rng.random() < 0.7:  # most mutations then reach libE57's parsers
                mutated = e57_recrc(mutated)
                ops.append("recrc")
            path = os.path.join(tmp, f"case{ext}")
            with open(path, "wb") as f:
                f.write(mutated)
            res = w.ask(path, args.timeout)
            if res["kind"] in ("hang", "died"):
                w = Worker(args.root, args.mem_mb, tmp)
            counts[res["kind"]] += 1
            if res.get("s") and res["s"] > slowest[0]:
                slowest = (res["s"], f"{label} {'+'.join(ops)}")
            if res.get("rss_mb"):
                max_rss = max(max_rss, res["rss_mb"])
            if res["kind"] not in ("ok", "refused"):
                key = (res["kind"], res["sig"])
                e = by_sig.setdefault(key, {"n": 0, "example": None, "size": None})
                e["n"] += 1
                if e["size"] is None or len(mutated) < e["size"]:
                    e["size"], e["example"] = len(mutated), f"case {case}: {label} {'+'.join(ops)}"
                    if args.keep:
                        os.makedirs(args.keep, exist_ok=True)
                        with open(os.path.join(args.keep, f"{res['kind']}_{len(by_sig)}{ext}"), "wb") as f:
                            f.write(mutated)
            if args.progress and (case + 1) % args.progress == 0:
                print(f"  {case + 1} cases, {time.perf_counter() - t0:.0f} s: {dict(counts)}", flush=True)
    finally:
        w.close()
    return {
        "cases": args.cases, "seed": args.seed, "root": os.path.abspath(args.root),
        "timeout_s": args.timeout, "mem_cap_mb": args.mem_mb, "seconds": round(time.perf_counter() - t0, 1),
        "seeds": [f"{lab} ({len(b)} B)" for lab, _, b, _ in pool],
        "counts": dict(counts), "max_rss_mb": max_rss, "slowest": slowest,
        "signatures": [{"kind": k, "sig": s, **v} for (k, s), v in
                       sorted(by_sig.items(), key=lambda kv: (-kv[1]["n"], kv[0]))],
    }


def table(rep: dict) -> str:
    c = rep["counts"]
    bad = sum(c.get(k, 0) for k in ("crash", "invalid", "memory", "hang", "died"))
    lines = [
        f"{rep['cases']} cases, seed {rep['seed']}, {rep['seconds']} s, timeout {rep['timeout_s']} s, "
        f"memory cap {rep['mem_cap_mb']} MB above the worker; code: {rep['root']}",
        "",
        "| outcome | cases |",
        "|---|---:|",
    ]
    for k in ("ok", "refused", "crash", "invalid", "memory", "hang", "died"):
        lines.append(f"| {k} | {c.get(k, 0)} |")
    sigs = rep["signatures"]
    lines += ["", f"{bad} bad outcomes in {len(sigs)} distinct signatures; worker peak RSS "
              f"{rep['max_rss_mb']} MB; slowest case {rep['slowest'][0]:.2f} s ({rep['slowest'][1]})."]
    if sigs:
        lines += ["", "| outcome | cases | signature | smallest example |", "|---|---:|---|---|"]
        for s in sigs:
            sig = s["sig"].replace("|", "/")
            lines.append(f"| {s['kind']} | {s['n']} | {sig} | {s['example']} ({s['size']} B) |")
    return "\n".join(lines)


def write_results(text: str, path: str) -> None:
    doc = open(path, encoding="utf-8").read() if os.path.exists(path) else ""
    section = f"{MARK_BEGIN}\n{text}\n{MARK_END}"
    if MARK_BEGIN in doc and MARK_END in doc:
        a = doc.index(MARK_BEGIN)
        b = doc.index(MARK_END) + len(MARK_END)
        doc = doc[:a] + section + doc[b:]
    else:
        doc = doc.rstrip("\n") + "\n\n" + section + "\n"
    with open(path, "w", encoding="utf-8") as f:
        f.write(doc)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--timeout", type=float, default=10.0, help="seconds a case may take (a hang beyond)")
    ap.add_argument("--mem-mb", type=int, default=512, help="memory cap above the worker's size (RLIMIT_AS)")
    ap.add_argument("--root", default=REPO, help="the scan_to_cad source tree to fuzz (default: this one)")
    ap.add_argument("--keep", help="folder for the smallest file of each bad signature")
    ap.add_argument("--json", help="write the full report here")
    ap.add_argument("--progress", type=int, default=0, help="print a line every N cases")
    ap.add_argument("--write", action="store_true", help="put the table in docs/results.md (fuzz_readers)")
    ap.add_argument("--note", default="", help="a line to put above the table with --write")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--fault", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        worker(args.root, args.mem_mb, args.fault)
        return 0
    rep = run(args)
    text = table(rep)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rep, f, indent=1)
    if args.write:
        write_results((args.note + "\n\n" if args.note else "") + text, os.path.join(REPO, "docs", "results.md"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
