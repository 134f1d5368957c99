"""Scan readers (pure core, no bpy): every format, real files, every bad input."""
from __future__ import annotations

import os
import struct

import numpy as np
import pytest

from scan_to_cad.addon import io_scan
from scan_to_cad.addon.errors import ScanToCADError
from scan_to_cad.addon.io_scan import display_colors, lzf_decompress, read_scan, write_ply


def _cloud(n=500, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-3, 3, (n, 3))
    cols = rng.uniform(0, 1, (n, 3))
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    inten = rng.uniform(0, 4000, n)
    return pts, cols, nrm, inten


# ------------------------------------------------------------------ PLY

@pytest.mark.parametrize("binary,big", [(False, False), (True, False), (True, True)])
@pytest.mark.parametrize("coord_type", ["float", "double"])
@pytest.mark.parametrize("color_type", ["uchar", "ushort", "float"])
def test_ply_variants(tmp_path, binary, big, coord_type, color_type):
    pts, cols, nrm, inten = _cloud()
    path = tmp_path / "c.ply"
    write_ply(path, pts, cols, nrm, inten, binary=binary, big_endian=big,
              coord_type=coord_type, color_type=color_type)
    scan = read_scan(str(path))
    assert scan.n_points == len(pts) and scan.n_invalid == 0
    tol = 1e-6 if coord_type == "float" else 1e-12
    np.testing.assert_allclose(scan.points, pts, atol=tol * 10)
    ctol = {"uchar": 0.5 / 255, "ushort": 0.5 / 65535, "float": 1e-6}[color_type]
    np.testing.assert_allclose(scan.colors, cols, atol=ctol + 1e-7)
    np.testing.assert_allclose(scan.normals, nrm, atol=1e-6)
    np.testing.assert_allclose(scan.intensity, inten, rtol=1e-6)
    assert scan.source_format == ("ply-ascii" if not binary else ("ply-binary-be" if big else "ply-binary-le"))
    assert scan.points.dtype == np.float64 and scan.colors.dtype == np.float32


def test_ply_without_colours(tmp_path):
    pts, *_ = _cloud()
    write_ply(tmp_path / "p.ply", pts)
    scan = read_scan(str(tmp_path / "p.ply"))
    assert scan.colors is None and scan.normals is None and scan.intensity is None
    assert display_colors(scan) is None


@pytest.mark.parametrize("ascii_", [True, False])
def test_ply_written_by_open3d(tmp_path, ascii_):
    """An independent writer: open3d's PLY (double coordinates, uchar colours, normals)."""
    import open3d as o3d

    pts, cols, nrm, _ = _cloud()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.colors = o3d.utility.Vector3dVector(cols)
    pc.normals = o3d.utility.Vector3dVector(nrm)
    path = str(tmp_path / "o3d.ply")
    assert o3d.io.write_point_cloud(path, pc, write_ascii=ascii_)
    scan = read_scan(path)
    np.testing.assert_allclose(scan.points, pts, atol=1e-5)
    np.testing.assert_allclose(scan.colors, cols, atol=0.5 / 255 + 1e-6)
    np.testing.assert_allclose(scan.normals, nrm, atol=1e-5)


def test_ply_mesh_with_faces_reads_vertices(tmp_path):
    text = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
            "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
            "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    (tmp_path / "m.ply").write_text(text)
    scan = read_scan(str(tmp_path / "m.ply"))
    np.testing.assert_allclose(scan.points, [[0, 0, 0], [1, 0, 0], [0, 1, 0]])


def test_ply_large_coordinates_get_offset(tmp_path):
    rng = np.random.default_rng(1)
    base = np.array([500000.0, 4500000.0, 120.0])
    local = rng.uniform(0, 20, (1000, 3))
    local = np.round(local, 3)  # millimetre grid
    write_ply(tmp_path / "geo.ply", base + local, coord_type="double")
    scan = read_scan(str(tmp_path / "geo.ply"))
    assert scan.offset[0] != 0 and scan.offset[1] != 0 and scan.offset[2] == 130  # the height is centred too
    as32 = scan.points.astype(np.float32)  # what Blender stores
    restored = as32.astype(np.float64) + scan.offset
    assert np.abs(restored - (base + local)).max() < 0.001
    # without the offset float32 would be off by up to ~25 cm at y = 4.5e6
    assert np.abs((base + local).astype(np.float32) - (base + local)).max() > 0.01


# ------------------------------------------------------------------ PCD

def _write_pcd(path, fields, arrays, data="binary", width=None, height=1, types=None):
    """Minimal PCD writer: fields names, arrays list of (N,) arrays."""
    n = len(arrays[0])
    types = types or ["F"] * len(fields)
    dts = [{"F": "<f4", "U": "<u4"}[t] for t in types]
    width = width or n // height
    header = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS {' '.join(fields)}\nSIZE {' '.join('4' for _ in fields)}\n"
              f"TYPE {' '.join(types)}\nCOUNT {' '.join('1' for _ in fields)}\nWIDTH {width}\n"
              f"HEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n")
    with open(path, "wb") as f:
        f.write(header.encode())
        if data == "ascii":
            for row in zip(*arrays):
                f.write((" ".join(repr(float(v)) if t == "F" else str(int(v))
                                  for v, t in zip(row, types)) + "\n").encode())
        else:
            rec = np.empty(n, dtype=[(fn, dt) for fn, dt in zip(fields, dts)])
            for fn, a in zip(fields, arrays):
                rec[fn] = a
            f.write(rec.tobytes())


@pytest.mark.parametrize("data", ["ascii", "binary"])
def test_pcd_intensity_and_organised_nan(tmp_path, data):
    """Organised 8x6 cloud with NaN holes and an intensity field."""
    h, w = 6, 8
    pts, _, _, inten = _cloud(h * w)
    pts[::5] = np.nan
    path = tmp_path / "org.pcd"
    _write_pcd(path, ["x", "y", "z", "intensity"], [pts[:, 0], pts[:, 1], pts[:, 2], inten],
               data=data, width=w, height=h)
    scan = read_scan(str(path))
    keep = np.isfinite(pts).all(1)
    assert scan.n_invalid == (~keep).sum() == 10
    np.testing.assert_allclose(scan.points, pts[keep], atol=1e-5)
    np.testing.assert_allclose(scan.intensity, inten[keep], rtol=1e-5)
    grey = display_colors(scan)
    assert grey.shape == (keep.sum(), 3) and grey.min() >= 0 and grey.max() <= 1


def test_pcd_packed_rgba_uint(tmp_path):
    pts, cols, _, _ = _cloud(50)
    c8 = np.round(cols * 255).astype(np.uint32)
    packed = (255 << 24) | (c8[:, 0] << 16) | (c8[:, 1] << 8) | c8[:, 2]
    _write_pcd(tmp_path / "c.pcd", ["x", "y", "z", "rgba"], [pts[:, 0], pts[:, 1], pts[:, 2], packed],
               types=["F", "F", "F", "U"])
    scan = read_scan(str(tmp_path / "c.pcd"))
    np.testing.assert_allclose(scan.colors, c8 / 255.0, atol=1e-6)


@pytest.mark.parametrize("mode", ["ascii", "binary", "binary_compressed"])
def test_pcd_written_by_open3d(tmp_path, mode):
    """open3d writes packed-float rgb, and LZF for binary_compressed."""
    import open3d as o3d

    pts, cols, _, _ = _cloud(3000)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.colors = o3d.utility.Vector3dVector(np.round(cols * 255) / 255)
    path = str(tmp_path / "o.pcd")
    assert o3d.io.write_point_cloud(path, pc, write_ascii=mode == "ascii", compressed=mode == "binary_compressed")
    with open(path, "rb") as f:
        assert f"DATA {mode}".encode() in f.read(400)
    scan = read_scan(path)
    np.testing.assert_allclose(scan.points, pts, atol=1e-5)
    np.testing.assert_allclose(scan.colors, np.round(cols * 255) / 255, atol=1e-6)


def test_lzf_overlapping_backreference():
    # literal 'a', then a back-reference of length 5 at distance 1 -> 'aaaaaa'; literal 'bc'
    data = bytes([0x00, ord("a"), (3 << 5) | 0, 0x00, 0x01, ord("b"), ord("c")])
    assert lzf_decompress(data, 8) == b"aaaaaabc"
    with pytest.raises(ValueError):
        lzf_decompress(data, 9)
    with pytest.raises(ValueError):
        lzf_decompress(bytes([(3 << 5), 0x05]), 8)  # reference before the start


REAL_FILES = {  # name: (format, points in file, has colour, has intensity)
    "office1.pcd": ("pcd-binary-compressed", 307200, True, False),
    "region_growing_rgb_tutorial.pcd": ("pcd-binary-compressed", 307200, True, False),
    "table_scene_mug_stereo_textured.pcd": ("pcd-binary-compressed", 307200, True, False),
    "table_scene_lms400_downsampled.pcd": ("pcd-ascii", 41049, False, True),
}


@pytest.mark.parametrize("name", sorted(REAL_FILES))
def test_real_pcd_matches_open3d(realdata_dir, name):
    import open3d as o3d

    fmt, total, has_col, has_int = REAL_FILES[name]
    path = os.path.join(realdata_dir, name)
    scan = read_scan(path)
    assert scan.source_format == fmt
    assert scan.n_points + scan.n_invalid == total
    ref = o3d.io.read_point_cloud(path)
    P = np.asarray(ref.points)
    keep = np.isfinite(P).all(1)
    assert scan.n_invalid == (~keep).sum()
    np.testing.assert_allclose(scan.points, P[keep], atol=1e-6)
    assert (scan.colors is not None) == has_col and (scan.intensity is not None) == has_int
    if has_col:
        np.testing.assert_allclose(scan.colors, np.asarray(ref.colors)[keep], atol=1e-6)
    assert np.isfinite(scan.points).all() and scan.points.shape[0] > 40000


# ------------------------------------------------------------ XYZ / PTS / TXT

def test_xyz_plain_and_comma(tmp_path):
    pts, *_ = _cloud(20)
    np.savetxt(tmp_path / "a.xyz", pts, fmt="%.6f")
    np.savetxt(tmp_path / "b.txt", pts, fmt="%.6f", delimiter=",", header="x,y,z")
    for f in ("a.xyz", "b.txt"):
        scan = read_scan(str(tmp_path / f))
        np.testing.assert_allclose(scan.points, pts, atol=1e-6)
        assert scan.colors is None


def test_xyz_rgb_255_and_intensity(tmp_path):
    pts, cols, _, inten = _cloud(20)
    c255 = np.round(cols * 255)
    np.savetxt(tmp_path / "c.xyz", np.column_stack([pts, c255, inten]), fmt="%.6f")
    scan = read_scan(str(tmp_path / "c.xyz"))
    np.testing.assert_allclose(scan.colors, c255 / 255, atol=1e-6)
    np.testing.assert_allclose(scan.intensity, inten, rtol=1e-5)
    np.savetxt(tmp_path / "i.txt", np.column_stack([pts, inten]), fmt="%.6f")
    scan = read_scan(str(tmp_path / "i.txt"))
    assert scan.colors is None and scan.intensity is not None


def test_pts_with_count_and_leica_columns(tmp_path):
    pts, cols, _, inten = _cloud(20)
    c255 = np.round(cols * 255)
    body = np.column_stack([pts, inten, c255])
    with open(tmp_path / "s.pts", "w") as f:
        f.write("20\n")
        np.savetxt(f, body, fmt="%.6f")
    scan = read_scan(str(tmp_path / "s.pts"))
    np.testing.assert_allclose(scan.points, pts, atol=1e-6)
    np.testing.assert_allclose(scan.intensity, inten, rtol=1e-5)
    np.testing.assert_allclose(scan.colors, c255 / 255, atol=1e-6)


# -------------------------------------------------------------- LAS / LAZ

def _write_las(path, n=100):
    import laspy

    header = laspy.LasHeader(point_format=2, version="1.2")
    header.offsets = [500000.0, 4000000.0, 0.0]
    header.scales = [0.001, 0.001, 0.001]
    las = laspy.LasData(header)
    rng = np.random.default_rng(2)
    xyz = np.round(rng.uniform(0, 50, (n, 3)), 3) + [500000.0, 4000000.0, 0.0]
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    rgb = rng.integers(0, 65536, (n, 3))
    las.red, las.green, las.blue = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    las.intensity = rng.integers(0, 1000, n)
    las.write(str(path))
    return xyz, rgb


def test_las_georeferenced(tmp_path):
    xyz, rgb = _write_las(tmp_path / "g.las")
    scan = read_scan(str(tmp_path / "g.las"))
    assert scan.source_format == "las" and scan.offset[0] > 400000
    restored = scan.points.astype(np.float32).astype(np.float64) + scan.offset
    assert np.abs(restored - xyz).max() < 0.001
    np.testing.assert_allclose(scan.colors, rgb / 65535, atol=1e-6)
    assert scan.intensity is not None


def test_laz_without_backend_is_clear(tmp_path, monkeypatch):
    """lazrs is a requirement; where an install lacks it (every backend reports unavailable)
    a real LAZ file is one clear message."""
    import laspy

    _write_las(tmp_path / "g.laz")  # laspy compresses with lazrs
    monkeypatch.setattr(laspy.LazBackend, "detect_available", classmethod(lambda cls: ()))
    monkeypatch.setattr(laspy.LazBackend, "is_available", lambda self: False)
    with pytest.raises(ScanToCADError, match="no LAZ decoder is installed"):
        read_scan(str(tmp_path / "g.laz"))


# --------------------------------------------------------------- bad input

def _ply_header(n, fmt="binary_little_endian"):
    return (f"ply\nformat {fmt} 1.0\nelement vertex {n}\nproperty float x\nproperty float y\n"
            "property float z\nend_header\n").encode()


def test_empty_file(tmp_path):
    (tmp_path / "e.ply").write_bytes(b"")
    with pytest.raises(ScanToCADError, match="empty"):
        read_scan(str(tmp_path / "e.ply"))


@pytest.mark.parametrize("kind", ["ply-ascii", "pcd-ascii", "pts"])
def test_header_promises_more_points(tmp_path, kind):
    if kind == "ply-ascii":
        p = tmp_path / "a.ply"
        p.write_bytes(_ply_header(10, "ascii") + b"0 0 0\n1 1 1\n2 2 2\n")
    elif kind == "pcd-ascii":
        p = tmp_path / "a.pcd"
        _write_pcd(p, ["x", "y", "z"], [np.arange(3.0)] * 3, data="ascii")
        p.write_bytes(p.read_bytes().replace(b"POINTS 3", b"POINTS 10"))
    else:
        p = tmp_path / "a.pts"
        p.write_text("10\n0 0 0\n1 1 1\n2 2 2\n")
    with pytest.raises(ScanToCADError, match="promises 10 points"):
        read_scan(str(p))


@pytest.mark.parametrize("ext", ["ply", "pcd"])
def test_truncated_binary_body(tmp_path, ext):
    pts, *_ = _cloud(100)
    p = tmp_path / f"t.{ext}"
    if ext == "ply":
        write_ply(p, pts)
    else:
        _write_pcd(p, ["x", "y", "z"], [pts[:, 0], pts[:, 1], pts[:, 2]])
    p.write_bytes(p.read_bytes()[:-50])
    with pytest.raises(ScanToCADError, match="truncated"):
        read_scan(str(p))


def test_truncated_compressed_pcd(tmp_path):
    import open3d as o3d

    pts, *_ = _cloud(2000)
    path = str(tmp_path / "c.pcd")
    o3d.io.write_point_cloud(path, o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)), compressed=True)
    with open(path, "rb") as f:
        raw = f.read()
    with open(path, "wb") as f:
        f.write(raw[:-100])
    with pytest.raises(ScanToCADError, match="truncated"):
        read_scan(path)


def test_nan_and_inf_dropped_and_counted(tmp_path):
    pts, cols, _, _ = _cloud(100)
    pts[3, 0] = np.nan
    pts[7, 2] = np.inf
    pts[9, 1] = -np.inf
    write_ply(tmp_path / "n.ply", pts, cols)
    scan = read_scan(str(tmp_path / "n.ply"))
    assert scan.n_invalid == 3 and scan.n_points == 97
    keep = np.isfinite(pts).all(1)
    np.testing.assert_allclose(scan.colors, cols[keep], atol=0.5 / 255 + 1e-7)


def test_only_nan_points(tmp_path):
    pts = np.full((50, 3), np.nan)
    pts[0] = 1.0
    write_ply(tmp_path / "n.ply", pts)
    with pytest.raises(ScanToCADError, match=r"1 valid point .*49 had NaN"):
        read_scan(str(tmp_path / "n.ply"))


@pytest.mark.parametrize("ext,body", [
    ("xyz", "0 0 0\n1 abc 1\n2 2 2\n"),
    ("ply", None),
])
def test_text_where_numbers_belong(tmp_path, ext, body):
    p = tmp_path / f"bad.{ext}"
    if ext == "ply":
        p.write_bytes(_ply_header(2, "ascii") + b"0 0 0\n1 abc 1\n")
    else:
        p.write_text(body)
    with pytest.raises(ScanToCADError, match="text where numbers belong: 'abc'"):
        read_scan(str(p))


def test_not_a_ply(tmp_path):
    (tmp_path / "x.ply").write_text("hello world\n")
    with pytest.raises(ScanToCADError, match="not a PLY"):
        read_scan(str(tmp_path / "x.ply"))


def test_unknown_extension(tmp_path):
    (tmp_path / "x.obj").write_text("v 0 0 0\n")
    with pytest.raises(ScanToCADError, match="Unsupported scan format '.obj'"):
        read_scan(str(tmp_path / "x.obj"))


def test_directory(tmp_path):
    d = tmp_path / "folder.ply"
    d.mkdir()
    with pytest.raises(ScanToCADError, match="is a folder"):
        read_scan(str(d))


def test_missing_file(tmp_path):
    with pytest.raises(ScanToCADError, match="not found"):
        read_scan(str(tmp_path / "nope.ply"))


def test_unreadable_file_permission_bits(tmp_path):
    p = tmp_path / "locked.ply"
    write_ply(p, _cloud(10)[0])
    os.chmod(p, 0)
    try:
        if os.access(p, os.R_OK):
            pytest.skip("running as root: permission bits do not stop reading")
        with pytest.raises(ScanToCADError, match="permission denied"):
            read_scan(str(p))
    finally:
        os.chmod(p, 0o644)


def test_unreadable_file_open_fails(tmp_path, monkeypatch):
    """The OS refusing the open (as for a file locked by ACL or on a broken share)."""
    p = tmp_path / "locked.ply"
    write_ply(p, _cloud(10)[0])

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied", str(p))

    monkeypatch.setattr(io_scan, "open", refuse, raising=False)
    with pytest.raises(ScanToCADError, match="permission denied"):
        read_scan(str(p))


@pytest.mark.parametrize("n", [0, 1])
def test_zero_or_one_point(tmp_path, n):
    p = tmp_path / "few.ply"
    write_ply(p, np.zeros((n, 3)))
    with pytest.raises(ScanToCADError, match=f"{n} (valid )?points?"):
        read_scan(str(p))


def test_two_points_is_enough(tmp_path):
    write_ply(tmp_path / "two.ply", np.array([[0, 0, 0], [1, 2, 3.0]]))
    assert read_scan(str(tmp_path / "two.ply")).n_points == 2


@pytest.mark.parametrize("unit, scale", [("m", 1.0), ("cm", 0.01), ("mm", 0.001)])
def test_unit_scales_the_points_to_metres(tmp_path, unit, scale):
    pts = np.array([[0.0, 0.0, 0.0], [1000.0, 2500.0, 750.0], [12.5, -3.0, 4.0]])
    write_ply(tmp_path / "u.ply", pts, coord_type="double")
    scan = read_scan(str(tmp_path / "u.ply"), unit=unit)
    np.testing.assert_allclose(scan.points + scan.offset, pts * scale, rtol=0, atol=1e-9)


def test_unknown_unit_is_one_clear_error(tmp_path):
    write_ply(tmp_path / "u.ply", np.zeros((3, 3)))
    with pytest.raises(ScanToCADError, match="Unknown scan unit 'inch'"):
        read_scan(str(tmp_path / "u.ply"), unit="inch")


def _lzf_stream(raw: bytes) -> bytes:
    """A valid LZF stream of `raw`: literal runs, and back-references (distance 1 to 8) to
    repeats, so overlapping and plain copies both occur."""
    out, lit, i = bytearray(), bytearray(), 0

    def flush():
        for k in range(0, len(lit), 32):
            out.append(len(lit[k:k + 32]) - 1)
            out.extend(lit[k:k + 32])
        lit.clear()

    while i < len(raw):
        best = (0, 0)
        for dist in range(1, min(8, i) + 1):
            run = 0
            while i + run < len(raw) and run < 264 and raw[i + run] == raw[i + run - dist]:
                run += 1
            best = max(best, (run, dist))
        run, dist = best
        if run >= 3:
            flush()
            length = run - 2
            off = dist - 1
            out.extend([(length << 5) | (off >> 8)] if length < 7 else [(7 << 5) | (off >> 8), length - 7])
            out.append(off & 0xFF)
            i += run
        else:
            lit.append(raw[i])
            i += 1
    flush()
    return bytes(out)


def test_lzf_decoder_agrees_with_the_loop_on_valid_and_damaged_streams():
    """lzf_decompress (python-neo-lzf's C decoder when that optional package is installed)
    gives the pure-Python loop's bytes, or fails where it fails."""
    rng = np.random.default_rng(11)
    for trial in range(150):
        raw = bytes(rng.choice([0, 1, 2, 255], size=int(rng.integers(1, 2000))).astype(np.uint8))
        data = bytearray(_lzf_stream(raw))
        assert io_scan._lzf_decompress_loop(bytes(data), len(raw)) == raw
        assert lzf_decompress(bytes(data), len(raw)) == raw
        if trial % 2:
            for _ in range(int(rng.integers(1, 4))):
                data[int(rng.integers(len(data)))] = int(rng.integers(256))
        out_len = len(raw) + int(rng.choice([0, 0, 1, -1, 50]))
        results = []
        for fn in (io_scan._lzf_decompress_loop, lzf_decompress):
            try:
                results.append(fn(bytes(data), max(out_len, 1)))
            except ValueError:
                results.append("damaged")
        assert results[0] == results[1]


def test_lzf_c_decoder_when_installed(realdata_dir):
    """With python-neo-lzf installed, the real compressed PCDs decode to the loop's bytes."""
    pytest.importorskip("lzf")
    assert io_scan._LZF_C is not None
    raw = open(os.path.join(realdata_dir, "table_scene_mug_stereo_textured.pcd"), "rb").read()
    i = raw.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    csize, usize = struct.unpack_from("<II", raw, i)
    body = raw[i + 8:i + 8 + csize]
    assert lzf_decompress(body, usize) == io_scan._lzf_decompress_loop(body, usize)
