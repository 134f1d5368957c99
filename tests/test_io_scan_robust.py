"""Hostile scan files (issue 32): every reader raises only ScanToCADError, with a message
naming the problem, in bounded time and memory, or returns a scan that keeps its
invariants. One test per signature the fuzzing found, each from a minimal file written
here, then property-based mutations (hypothesis) of small valid files of every format."""
from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import tempfile
import time
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from scan_to_cad.addon.errors import ScanToCADError
from scan_to_cad.addon.io_scan import ScanData, read_scan, write_ply

REPO_PARENT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture(autouse=True)
def deadline():
    """No reader may take more than 10 s on these tiny files (a hang fails, not blocks)."""
    def fail(*_):
        raise TimeoutError("the reader ran past its 10 s deadline")

    old = signal.signal(signal.SIGALRM, fail)
    signal.alarm(10)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


def assert_valid(scan: ScanData) -> None:
    """The invariants every returned scan keeps."""
    p = scan.points
    assert isinstance(p, np.ndarray) and p.dtype == np.float64 and p.ndim == 2 and p.shape[1] == 3
    n = p.shape[0]
    assert n >= 2 and np.isfinite(p).all()
    assert np.abs(p).max() <= np.finfo(np.float32).max
    assert scan.offset.shape == (3,) and np.isfinite(scan.offset).all()
    for a, shape in ((scan.colors, (n, 3)), (scan.normals, (n, 3)), (scan.intensity, (n,))):
        if a is not None:
            assert a.shape == shape and a.dtype == np.float32 and np.isfinite(a).all()
    if scan.colors is not None:
        assert scan.colors.min() >= 0.0 and scan.colors.max() <= 1.0


def refused(path, match: str) -> str:
    with pytest.raises(ScanToCADError, match=match) as info:
        read_scan(str(path))
    msg = str(info.value)
    assert "\n" not in msg and os.path.basename(str(path)) in msg
    return msg


# ------------------------------------------------------------ file makers

def pcd_bytes(fields="x y z", size=None, type_=None, count=None, width="3", height="1",
              points="3", data="ascii", body=None, extra=""):
    k = len(fields.split())
    size = size or " ".join(["4"] * k)
    type_ = type_ or " ".join(["F"] * k)
    count = count or " ".join(["1"] * k)
    lines = ["# .PCD v0.7", "VERSION 0.7", f"FIELDS {fields}", f"SIZE {size}", f"TYPE {type_}",
             f"COUNT {count}", f"WIDTH {width}".rstrip(), f"HEIGHT {height}".rstrip(),
             "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {points}".rstrip(), f"DATA {data}"]
    head = ("\n".join(lines) + "\n" + extra).encode()
    if body is None:
        body = b"0 0 0\n1 1 1\n2 2 2\n"
    return head + body


def ply_bytes(props=("float x", "float y", "float z"), n="3", fmt="ascii", body=None, extra=b""):
    head = f"ply\nformat {fmt} 1.0\nelement vertex {n}\n".encode()
    head += b"".join(f"property {p}\n".encode() for p in props) + extra + b"end_header\n"
    if body is None:
        body = b"0 0 0\n1 1 1\n2 2 2\n" if fmt == "ascii" else np.arange(9, dtype="<f4").tobytes()
    return head + body


def las_file(path, version="1.2", n=20):
    import laspy

    header = laspy.LasHeader(point_format=3 if version == "1.2" else 6, version=version)
    header.scales = [0.001] * 3
    las = laspy.LasData(header)
    rng = np.random.default_rng(1)
    xyz = np.round(rng.uniform(0, 5, (n, 3)), 3)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.write(str(path))
    return bytearray(open(path, "rb").read())


def lzf_literals(raw: bytes) -> bytes:
    """A valid LZF stream of literal runs only (enough to write a binary_compressed PCD)."""
    out = bytearray()
    for i in range(0, len(raw), 32):
        chunk = raw[i:i + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def compressed_pcd(pts: np.ndarray, fields="x y z", counts=None) -> bytes:
    n = len(pts)
    soa = b"".join(np.ascontiguousarray(pts[:, i], dtype="<f4").tobytes() for i in range(pts.shape[1]))
    packed = lzf_literals(soa)
    k = len(fields.split())
    head = pcd_bytes(fields=fields, count=counts or " ".join(["1"] * k), width=str(n), points=str(n),
                     data="binary_compressed", body=b"")
    return head + struct.pack("<II", len(packed), len(soa)) + packed


# ------------------------------------------------------- one test per signature

def test_pcd_field_named_twice(tmp_path):
    p = tmp_path / "twice.pcd"
    p.write_bytes(pcd_bytes(fields="x y z x", body=b"0 0 0 0\n1 1 1 1\n2 2 2 2\n"))
    refused(p, "field 'x' is named twice")


def test_pcd_huge_count(tmp_path):
    p = tmp_path / "count.pcd"
    p.write_bytes(pcd_bytes(count="1 1 1000000000"))
    refused(p, "COUNT of field 'z' is 1000000000")


@pytest.mark.parametrize("key", ["WIDTH", "HEIGHT", "POINTS"])
def test_pcd_key_with_no_value(tmp_path, key):
    p = tmp_path / "novalue.pcd"
    p.write_bytes(pcd_bytes(**{key.lower(): ""}))
    refused(p, f"{key} line has 0 values")


def test_binary_ply_property_declared_twice(tmp_path):
    p = tmp_path / "twice.ply"
    p.write_bytes(ply_bytes(props=("float x", "float y", "float z", "float x"), fmt="binary_little_endian",
                            body=np.zeros(12, "<f4").tobytes()))
    refused(p, "property 'x' of element 'vertex' is declared twice")


@pytest.mark.parametrize("n,match", [("-1", "negative count"),
                                     (str(2 ** 63), f"promises {2 ** 63} ")])
@pytest.mark.parametrize("fmt", ["binary_little_endian", "ascii"])
def test_ply_vertex_count_negative_or_huge(tmp_path, n, match, fmt):
    p = tmp_path / "count.ply"
    p.write_bytes(ply_bytes(n=n, fmt=fmt))
    refused(p, match)


def test_ply_non_utf8_property_name(tmp_path):
    p = tmp_path / "bytes.ply"
    p.write_bytes(ply_bytes(extra=b"element face 1\nproperty list uchar int vertex_ind\xffces\n",
                            body=b"0 0 0\n1 1 1\n2 2 2\n3 0 1 2\n"))
    refused(p, r"byte \(0xff\) that is not text")


def test_compressed_pcd_field_with_count_zero(tmp_path):
    p = tmp_path / "zero.pcd"
    pts = np.arange(12, dtype=np.float64).reshape(3, 4)
    p.write_bytes(compressed_pcd(pts, fields="x y z intensity", counts="1 1 1 0"))
    refused(p, "COUNT of field 'intensity' is 0; it must be at least 1")


@pytest.mark.parametrize("size,count", [("4", "2"), ("2", "1")])
def test_pcd_rgb_count_or_size(tmp_path, size, count):
    p = tmp_path / "rgb.pcd"
    p.write_bytes(pcd_bytes(fields="x y z rgb", size=f"4 4 4 {size}", type_="F F F U",
                            count=f"1 1 1 {count}", body=b"0 0 0 1 1\n1 1 1 1 1\n2 2 2 1 1\n"))
    refused(p, f"field 'rgb' has COUNT {count} and SIZE {size}; a packed colour needs COUNT 1 and SIZE 4")


@pytest.mark.parametrize("count", ["-1", "-2"])
@pytest.mark.parametrize("ext", ["xyz", "pts"])
def test_text_negative_point_count(tmp_path, count, ext):
    p = tmp_path / f"neg.{ext}"
    p.write_text(f"{count}\n0 0 0\n1 1 1\n2 2 2\n")
    refused(p, f"point count on its first line is {count}")


def test_las_minor_version_9(tmp_path):
    raw = las_file(tmp_path / "v.las")
    raw[25] = 9
    (tmp_path / "v.las").write_bytes(bytes(raw))
    refused(tmp_path / "v.las", r"LAS version 1\.9 is not one of 1\.0 to 1\.4")


def test_las_point_count_2_63(tmp_path):
    raw = las_file(tmp_path / "c.las", version="1.4")
    raw[247:255] = struct.pack("<Q", 2 ** 63)
    (tmp_path / "c.las").write_bytes(bytes(raw))
    refused(tmp_path / "c.las", f"promises {2 ** 63} points")


@pytest.mark.parametrize("field,value,match", [
    (96, struct.pack("<I", 2 ** 31), "puts the points at byte"),        # offset to point data
    (105, struct.pack("<H", 3), "point record length is 3 bytes"),
    (104, bytes([0x3F]), "point format 63"),
    (94, struct.pack("<H", 100), "header size is 100 bytes"),
])
def test_las_header_fields(tmp_path, field, value, match):
    raw = las_file(tmp_path / "h.las")
    raw[field:field + len(value)] = value
    (tmp_path / "h.las").write_bytes(bytes(raw))
    refused(tmp_path / "h.las", match)


def test_las_vlr_count_2_31_fails_fast(tmp_path):
    """laspy trusts the VLR count and reads past the end forever (40 MB/s): a subprocess,
    so a regression is a timeout, not a hung test run."""
    raw = las_file(tmp_path / "vlr.las", n=4)
    raw[100:104] = struct.pack("<I", 2 ** 31)
    (tmp_path / "vlr.las").write_bytes(bytes(raw))
    code = (
        "import sys, time\n"
        "from scan_to_cad.addon.io_scan import read_scan\n"
        "from scan_to_cad.addon.errors import ScanToCADError\n"
        "t = time.perf_counter()\n"
        "try:\n"
        "    read_scan(sys.argv[1]); print('READ')\n"
        "except ScanToCADError as e:\n"
        "    print('REFUSED', e)\n"
        "print('SECONDS', time.perf_counter() - t)\n"
    )
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "vlr.las")], capture_output=True,
                         text=True, timeout=60, cwd=REPO_PARENT)
    assert "REFUSED" in out.stdout and "variable-length records" in out.stdout, out.stdout + out.stderr
    assert float(out.stdout.split("SECONDS")[1]) < 5.0


def test_las_extended_record_longer_than_the_file(tmp_path):
    """laspy reads an EVLR's payload with one read() of its stated length (2^40 here)."""
    import laspy
    from laspy.vlrs.vlrlist import VLRList

    las = laspy.LasData(laspy.LasHeader(point_format=6, version="1.4"))
    las.x = las.y = las.z = np.arange(5.0)
    evlrs = VLRList()
    evlrs.append(laspy.VLR("fuzz", 1, "test", b"12345678"))
    las.evlrs = evlrs
    p = tmp_path / "e.las"
    las.write(str(p))
    assert read_scan(str(p)).n_points == 5
    raw = bytearray(p.read_bytes())
    start = struct.unpack_from("<Q", raw, 235)[0]
    raw[start + 20:start + 28] = struct.pack("<Q", 2 ** 40)
    p.write_bytes(bytes(raw))
    refused(p, "extended record 1 of the LAS file claims 1099511627776 bytes")


def test_pcd_x_with_count_3(tmp_path):
    p = tmp_path / "x3.pcd"
    p.write_bytes(pcd_bytes(count="3 1 1", body=b"0 0 0 0 0\n1 1 1 1 1\n2 2 2 2 2\n"))
    refused(p, "field 'x' has COUNT 3; x, y and z must have COUNT 1")


def test_pcd_attribute_with_count_3_is_ignored(tmp_path):
    """A non-coordinate field of COUNT 3 cannot be a per-point scalar: not taken as intensity."""
    p = tmp_path / "i3.pcd"
    p.write_bytes(pcd_bytes(fields="x y z intensity", count="1 1 1 3",
                            body=b"0 0 0 1 2 3\n1 1 1 1 2 3\n2 2 2 1 2 3\n"))
    scan = read_scan(str(p))
    assert_valid(scan)
    assert scan.n_points == 3 and scan.intensity is None


@pytest.mark.parametrize("ext", ["xyz", "ply", "pcd"])
def test_coordinates_near_float64_max(tmp_path, ext):
    p = tmp_path / f"big.{ext}"
    if ext == "xyz":
        p.write_text("1.7e308 0 0\n1.7e308 1 1\n-1.7e308 2 2\n")
    elif ext == "ply":
        write_ply(p, np.array([[1.7e308, 0, 0], [1.7e308, 1, 1], [1.6e308, 2, 2]]), coord_type="double")
    else:
        p.write_bytes(pcd_bytes(body=b"1.7e308 0 0\n1.7e308 1 1\n1.7e308 2 2\n", size="8 8 8"))
    refused(p, "beyond the 1e\\+12 m a scan may reach")


def test_float32_overflowing_attributes_are_kept_finite(tmp_path):
    """Intensity beyond float32, NaN or infinite, and NaN colours: finite in the scan."""
    p = tmp_path / "attr.ply"
    p.write_bytes(ply_bytes(props=("float x", "float y", "float z", "double intensity", "float red",
                                   "float green", "float blue"),
                            body=b"0 0 0 1e39 nan 0 0\n1 0 0 nan 0 inf 0\n0 1 0 -inf 1 2 3\n"))
    scan = read_scan(str(p))
    assert_valid(scan)
    assert scan.intensity[0] == np.finfo(np.float32).max


def test_compressed_pcd_claiming_2_5_gb(tmp_path):
    """A 145-byte file whose compressed header claims 2.5 GB: refused before any buffer."""
    n = 2_500_000_000 // 12
    head = pcd_bytes(width=str(n), points=str(n), data="binary_compressed", body=b"")
    packed = lzf_literals(b"\0" * 20)
    p = tmp_path / "bomb.pcd"
    p.write_bytes(head + struct.pack("<II", len(packed), n * 12) + packed)
    assert p.stat().st_size < 400
    tracemalloc.start()
    try:
        refused(p, "claims 2499999996 bytes uncompressed, more than its 21 compressed bytes can hold")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 10 * 2 ** 20


def test_compressed_pcd_round_trip(tmp_path):
    pts = np.random.default_rng(3).uniform(-1, 1, (50, 4))
    p = tmp_path / "ok.pcd"
    p.write_bytes(compressed_pcd(pts, fields="x y z intensity"))
    scan = read_scan(str(p))
    assert_valid(scan)
    np.testing.assert_allclose(scan.points, pts[:, :3], atol=1e-6)
    np.testing.assert_allclose(scan.intensity, pts[:, 3], atol=1e-6)


def test_text_line_without_end_is_refused_in_bounded_memory(tmp_path):
    p = tmp_path / "long.xyz"
    p.write_bytes(b"0 0 0\n1 1 1\n" + b"7" * (3 << 20))
    refused(p, "longer than 1024 KB")


def test_text_parsed_in_blocks_matches_whole(tmp_path, monkeypatch):
    """Blocks cut lines anywhere: a tiny block size gives the same scan, comments and all."""
    from scan_to_cad.addon import io_scan

    pts = np.random.default_rng(4).uniform(-5, 5, (300, 3))
    body = "\n".join(("# c\n" if i % 50 == 0 else "") + " ".join(f"{v:.6f}" for v in r)
                     for i, r in enumerate(pts))
    p = tmp_path / "b.xyz"
    p.write_text("300\n" + body + "\n")
    whole = read_scan(str(p))
    monkeypatch.setattr(io_scan, "TEXT_BLOCK_BYTES", 7)
    blocked = read_scan(str(p))
    np.testing.assert_array_equal(whole.points, blocked.points)
    np.testing.assert_allclose(whole.points, pts, atol=1e-6)
    ply = tmp_path / "b.ply"
    write_ply(ply, pts, binary=False)
    np.testing.assert_allclose(read_scan(str(ply)).points, pts, atol=1e-6)


# ---------------------------------------------------- property-based mutations

def _seeds() -> dict:
    """Small valid files of every format and flavour, as bytes."""
    rng = np.random.default_rng(5)
    pts = rng.uniform(-2, 2, (12, 3))
    cols = rng.uniform(0, 1, (12, 3))
    out = {}
    with tempfile.TemporaryDirectory() as d:
        for name, kw in (("a.ply", dict(binary=False)), ("le.ply", dict()), ("be.ply", dict(big_endian=True))):
            write_ply(os.path.join(d, name), pts, cols, intensity=rng.uniform(0, 9, 12), **kw)
            out[name] = open(os.path.join(d, name), "rb").read()
        rgb = (np.round(cols * 255).astype(np.uint32) * [65536, 256, 1]).sum(1).astype(np.uint32)
        rec = np.empty(12, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")])
        rec["x"], rec["y"], rec["z"], rec["rgb"] = pts[:, 0], pts[:, 1], pts[:, 2], rgb
        out["b.pcd"] = pcd_bytes(fields="x y z rgb", type_="F F F U", width="12", points="12",
                                 data="binary", body=rec.tobytes())
        out["a.pcd"] = pcd_bytes(fields="x y z intensity", width="12", points="12",
                                 body="".join(f"{a} {b} {c} 3\n" for a, b, c in pts).encode())
        out["c.pcd"] = compressed_pcd(np.column_stack([pts, rng.uniform(0, 1, 12)]), fields="x y z intensity")
        out["p.xyz"] = "".join(f"{a:.5f} {b:.5f} {c:.5f} 10 20 30\n" for a, b, c in pts).encode()
        out["s.pts"] = ("12\n" + "".join(f"{a:.5f},{b:.5f},{c:.5f},7\n" for a, b, c in pts)).encode()
        out["l.las"] = bytes(las_file(os.path.join(d, "l.las"), n=12))
        out["m.las"] = bytes(las_file(os.path.join(d, "m.las"), version="1.4", n=12))
    return out


SEEDS = _seeds()
HUGE = [b"-1", b"0", b"-2", b"2147483648", b"4294967296", b"9223372036854775808",
        b"1e308", b"nan", b"", b"\xff", b"1 1", b"3"]


@st.composite
def mutated(draw):
    key = draw(st.sampled_from(sorted(SEEDS)))
    data = bytearray(SEEDS[key])
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["flip", "byte", "truncate", "token", "insert", "le-int"]))
        if not data:
            break
        i = draw(st.integers(0, len(data) - 1))
        if kind == "flip":
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif kind == "byte":
            data[i] = draw(st.sampled_from([0, 0x20, 0x0A, 0x2D, 0x39, 0x7F, 0xFF]))
        elif kind == "truncate":
            del data[i:]
        elif kind == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=8))
        elif kind == "le-int":  # a binary count or offset patched with a large number
            v = draw(st.sampled_from([2 ** 31, 2 ** 32 - 1, 2 ** 16 - 1, 0, 1]))
            data[i:i + 4] = struct.pack("<I", v)
        else:  # replace one whitespace-separated token of the (text) header with a hostile one
            head = bytes(data[:400]).split(b" ")
            j = draw(st.integers(0, len(head) - 1))
            head[j] = draw(st.sampled_from(HUGE))
            data[:400] = b" ".join(head)
    return key, bytes(data)


@settings(max_examples=300, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(case=mutated())
def test_mutated_files_give_a_clear_error_or_a_valid_scan(tmp_path, case):
    key, data = case
    p = tmp_path / key
    p.write_bytes(data)
    t = time.perf_counter()
    try:
        scan = read_scan(str(p))
    except ScanToCADError as exc:
        assert str(exc) and "\n" not in str(exc)
        assert type(exc).__name__ != "UnexpectedReaderError", str(exc)
    else:
        assert_valid(scan)
    assert time.perf_counter() - t < 5.0
