"""LAZ (laspy + lazrs) and E57 (pye57's libE57) scans: files written by those libraries in the
test, two small public E57 files (tests/data/e57, from pye57's tests, MIT), and bad input."""
from __future__ import annotations

import os
import uuid

import numpy as np
import pytest

from scan_to_cad.addon.errors import ScanToCADError
from scan_to_cad.addon.io_scan import SUPPORTED_EXTENSIONS, UnexpectedReaderError, display_colors, read_scan

from helpers import REPO_ROOT

E57_DATA = os.path.join(REPO_ROOT, "tests", "data", "e57")


# ------------------------------------------------------------------ LAZ

def _write_laz(path, n=3000, fmt=3, version="1.2", base=(0.0, 0.0, 0.0), seed=0):
    import laspy

    header = laspy.LasHeader(point_format=fmt, version=version)
    header.scales, header.offsets = [0.001] * 3, list(base)
    las = laspy.LasData(header)
    rng = np.random.default_rng(seed)
    xyz = np.round(rng.uniform(0, 8, (n, 3)), 3) + base
    las.x, las.y, las.z = xyz.T
    rgb = rng.integers(0, 65536, (n, 3))
    las.red, las.green, las.blue = rgb.T
    las.intensity = rng.integers(0, 4000, n)
    las.write(str(path))  # .laz: laspy compresses with lazrs
    return xyz, rgb, np.asarray(las.intensity)


@pytest.mark.parametrize("fmt,version", [(3, "1.2"), (7, "1.4")])
def test_laz_written_by_laspy_reads_with_colours(tmp_path, fmt, version):
    xyz, rgb, inten = _write_laz(tmp_path / "s.laz", fmt=fmt, version=version, base=(500000.0, 4000000.0, 0.0))
    raw = (tmp_path / "s.laz").read_bytes()
    assert raw[104] & 0x80  # really compressed
    scan = read_scan(str(tmp_path / "s.laz"))
    assert scan.source_format == "laz" and scan.n_points == len(xyz)
    assert np.abs(scan.points + scan.offset - xyz).max() < 1e-6
    np.testing.assert_allclose(scan.colors, rgb / 65535, atol=1e-6)
    np.testing.assert_array_equal(scan.intensity, inten.astype(np.float32))


def test_damaged_laz_is_one_clear_error(tmp_path):
    _write_laz(tmp_path / "s.laz", n=20000)
    raw = (tmp_path / "s.laz").read_bytes()
    cases = {"cut": raw[: len(raw) * 2 // 3],
             "noise": raw[:len(raw) // 2] + bytes(np.random.default_rng(1).integers(0, 256, 400, dtype=np.uint8))
             + raw[len(raw) // 2 + 400:]}
    for label, data in cases.items():
        (tmp_path / f"{label}.laz").write_bytes(data)
        try:
            scan = read_scan(str(tmp_path / f"{label}.laz"))
        except ScanToCADError as exc:
            assert f"{label}.laz" in str(exc) and "\n" not in str(exc)
            assert not isinstance(exc, UnexpectedReaderError), exc  # foreseen, not a reader's bug
        else:  # noise that lazrs decodes is still a scan within the promises
            assert label == "noise" and np.isfinite(scan.points).all() and scan.n_points >= 2


def test_laz_chunk_table_is_checked_before_lazrs(tmp_path):
    """A chunk count of 2^30 made lazrs allocate 22 GB for the table and abort the process
    (found by tools/fuzz_readers.py under its memory cap); it is refused before lazrs runs."""
    import struct

    _write_laz(tmp_path / "s.laz", n=500)
    raw = bytearray((tmp_path / "s.laz").read_bytes())
    point_offset = struct.unpack_from("<I", raw, 96)[0]
    table = struct.unpack_from("<q", raw, point_offset)[0]
    bad = bytearray(raw)
    struct.pack_into("<I", bad, table + 4, 1 << 30)
    (tmp_path / "chunks.laz").write_bytes(bytes(bad))
    with pytest.raises(ScanToCADError, match="chunk table lists 1073741824 chunks"):
        read_scan(str(tmp_path / "chunks.laz"))
    bad = bytearray(raw)
    struct.pack_into("<q", bad, point_offset, len(raw) + 100)
    (tmp_path / "where.laz").write_bytes(bytes(bad))
    with pytest.raises(ScanToCADError, match="chunk table is at byte"):
        read_scan(str(tmp_path / "where.laz"))
    bad = bytearray(raw)  # the LASzip record's points per chunk (lazrs' parallel decoder reserves a chunk)
    vlr = bytes(raw).index(b"laszip encoded") - 2 + 54
    struct.pack_into("<I", bad, vlr + 12, 268485456)
    (tmp_path / "chunk.laz").write_bytes(bytes(bad))
    with pytest.raises(ScanToCADError, match="chunk size is 268485456 points, more than the file's 500"):
        read_scan(str(tmp_path / "chunk.laz"))


def test_laz_layer_sizes_are_checked_before_lazrs(tmp_path):
    """LAS 1.4 layered compression: a layer size of 2^31 (lazrs allocated it and aborted under
    fuzz_readers' memory cap) is refused; the file as written reads."""
    import struct

    _write_laz(tmp_path / "s.laz", n=70000, fmt=7, version="1.4")  # two chunks of 50,000 points
    raw = bytearray((tmp_path / "s.laz").read_bytes())
    assert read_scan(str(tmp_path / "s.laz")).n_points == 70000
    point_offset = struct.unpack_from("<I", raw, 96)[0]
    first_layer = point_offset + 8 + 36 + 4  # the first point (30 + 6 bytes raw), its count, then the sizes
    struct.pack_into("<I", raw, first_layer + 4 * 3, 1 << 31)
    (tmp_path / "layer.laz").write_bytes(bytes(raw))
    with pytest.raises(ScanToCADError, match="LAZ chunk 1 states"):
        read_scan(str(tmp_path / "layer.laz"))


# ------------------------------------------------------------------ E57

def _e57_scan(n=1500, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-4, 4, (n, 3))
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    inten = rng.uniform(0, 1, n).astype(np.float32)
    return pts, rgb, inten


def _raw(pts, rgb=None, inten=None):
    d = {"cartesianX": pts[:, 0], "cartesianY": pts[:, 1], "cartesianZ": pts[:, 2]}
    if rgb is not None:
        d.update(colorRed=rgb[:, 0], colorGreen=rgb[:, 1], colorBlue=rgb[:, 2])
    if inten is not None:
        d["intensity"] = inten
    return d


def _quat_z(angle):
    return np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])


def _rot_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_e57_one_scan_with_colours_and_intensity(tmp_path):
    import pye57

    pts, rgb, inten = _e57_scan()
    with pye57.E57(str(tmp_path / "one.e57"), mode="w") as f:
        f.write_scan_raw(_raw(pts, rgb, inten))
    scan = read_scan(str(tmp_path / "one.e57"))
    assert scan.source_format == "e57" and scan.up_axis == "+z" and scan.n_points == len(pts)
    assert np.abs(scan.points - pts).max() < 1e-6  # pye57 stores float32
    np.testing.assert_allclose(scan.colors, rgb / 255.0, atol=1e-6)
    np.testing.assert_allclose(scan.intensity, inten, atol=1e-6)
    assert display_colors(scan) is scan.colors


def test_e57_two_scans_with_their_poses(tmp_path):
    """Each scan's rigid pose brings it into the file's frame; pye57's own reader agrees."""
    import pye57

    a, rgb_a, ia = _e57_scan(seed=1)
    b, rgb_b, ib = _e57_scan(n=900, seed=2)
    poses = [(_quat_z(0.3), np.array([2.0, -1.0, 0.5])), (_quat_z(-2.0), np.array([-6.0, 3.0, 0.0]))]
    with pye57.E57(str(tmp_path / "two.e57"), mode="w") as f:
        for p, c, i, (q, t) in zip((a, b), (rgb_a, rgb_b), (ia, ib), poses):
            f.write_scan_raw(_raw(p, c, i), rotation=q, translation=t)
    scan = read_scan(str(tmp_path / "two.e57"))
    want = np.concatenate([a @ _rot_z(0.3).T + poses[0][1], b @ _rot_z(-2.0).T + poses[1][1]])
    assert scan.n_points == len(want) and np.abs(scan.points + scan.offset - want).max() < 1e-5
    np.testing.assert_allclose(scan.colors, np.concatenate([rgb_a, rgb_b]) / 255.0, atol=1e-6)
    with pye57.E57(str(tmp_path / "two.e57")) as f:
        theirs = np.concatenate([np.column_stack([d["cartesianX"], d["cartesianY"], d["cartesianZ"]])
                                 for d in (f.read_scan(k, ignore_missing_fields=True) for k in range(2))])
    assert np.abs(scan.points + scan.offset - theirs).max() < 1e-9


def test_e57_georeferenced_pose_is_offset(tmp_path):
    """A survey pose (UTM-sized translation): the offset comes off every far axis, float64 kept."""
    import pye57

    pts, rgb, _ = _e57_scan()
    t = np.array([500000.25, 5000000.75, 120.5])
    with pye57.E57(str(tmp_path / "geo.e57"), mode="w") as f:
        f.write_scan_raw(_raw(pts, rgb), rotation=np.array([1.0, 0, 0, 0]), translation=t)
    scan = read_scan(str(tmp_path / "geo.e57"))
    assert (scan.offset != 0).all()
    assert np.abs(scan.points.astype(np.float32) + scan.offset - (pts + t)).max() < 0.001


def _write_spherical_e57(path, rae, rgb16, invalid, pose):
    """An E57 with spherical coordinates, 16-bit colours and an invalid-state field, written
    through libE57 (pye57's writer does cartesian only)."""
    from pye57 import libe57

    imf = libe57.ImageFile(str(path), "w")
    root = imf.root()
    imf.extensionsAdd("", libe57.E57_V1_0_URI)
    root.set("formatName", libe57.StringNode(imf, "ASTM E57 3D Imaging Data File"))
    root.set("guid", libe57.StringNode(imf, "{%s}" % uuid.uuid4()))
    root.set("versionMajor", libe57.IntegerNode(imf, 1))
    root.set("versionMinor", libe57.IntegerNode(imf, 0))
    data3d = libe57.VectorNode(imf, True)
    root.set("data3D", data3d)
    scan = libe57.StructureNode(imf)
    scan.set("guid", libe57.StringNode(imf, "{%s}" % uuid.uuid4()))
    q, t = pose
    pose_node, rot, tr = libe57.StructureNode(imf), libe57.StructureNode(imf), libe57.StructureNode(imf)
    for k, v in zip("wxyz", q):
        rot.set(k, libe57.FloatNode(imf, float(v)))
    for k, v in zip("xyz", t):
        tr.set(k, libe57.FloatNode(imf, float(v)))
    pose_node.set("rotation", rot)
    pose_node.set("translation", tr)
    scan.set("pose", pose_node)
    limits = libe57.StructureNode(imf)
    for c in ("Red", "Green", "Blue"):
        limits.set(f"color{c}Minimum", libe57.IntegerNode(imf, 0))
        limits.set(f"color{c}Maximum", libe57.IntegerNode(imf, 65535))
    scan.set("colorLimits", limits)
    proto = libe57.StructureNode(imf)
    proto.set("sphericalRange", libe57.FloatNode(imf, 0.0, libe57.E57_DOUBLE, 0.0, 1e3))
    proto.set("sphericalAzimuth", libe57.FloatNode(imf, 0.0, libe57.E57_DOUBLE, -4.0, 4.0))
    proto.set("sphericalElevation", libe57.FloatNode(imf, 0.0, libe57.E57_DOUBLE, -2.0, 2.0))
    for c in ("colorRed", "colorGreen", "colorBlue"):
        proto.set(c, libe57.IntegerNode(imf, 0, 0, 65535))
    proto.set("sphericalInvalidState", libe57.IntegerNode(imf, 0, 0, 2))
    points = libe57.CompressedVectorNode(imf, proto, libe57.VectorNode(imf, True))
    scan.set("points", points)
    data3d.append(scan)
    n = len(rae)
    arrays = {"sphericalRange": rae[:, 0].copy(), "sphericalAzimuth": rae[:, 1].copy(),
              "sphericalElevation": rae[:, 2].copy(), "colorRed": rgb16[:, 0].astype(np.float64),
              "colorGreen": rgb16[:, 1].astype(np.float64), "colorBlue": rgb16[:, 2].astype(np.float64),
              "sphericalInvalidState": invalid.astype(np.float64)}
    bufs = libe57.VectorSourceDestBuffer()
    for k, a in arrays.items():
        bufs.append(libe57.SourceDestBuffer(imf, k, a, n, True, True))
    writer = points.writer(bufs)
    writer.write(n)
    writer.close()
    imf.close()


def test_e57_spherical_16bit_colours_invalid_points(tmp_path):
    rng = np.random.default_rng(7)
    n = 2000
    rae = np.column_stack([rng.uniform(0.5, 20, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(-1.2, 1.2, n)])
    rgb16 = rng.integers(0, 65536, (n, 3))
    invalid = np.zeros(n, dtype=np.int64)
    invalid[::10] = 2
    q, t = _quat_z(1.0), np.array([3.0, 4.0, 1.5])
    _write_spherical_e57(tmp_path / "sph.e57", rae, rgb16, invalid, (q, t))
    scan = read_scan(str(tmp_path / "sph.e57"))
    r, az, el = rae.T
    local = np.column_stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)])
    keep = invalid == 0
    want = local[keep] @ _rot_z(1.0).T + t
    assert scan.n_invalid == int((~keep).sum()) and scan.n_points == int(keep.sum())
    assert np.abs(scan.points + scan.offset - want).max() < 1e-9
    np.testing.assert_allclose(scan.colors, rgb16[keep] / 65535.0, atol=1e-6)
    import pye57

    with pye57.E57(str(tmp_path / "sph.e57")) as f:  # pye57's reader converts and poses the same points
        d = f.read_scan(0)
    assert np.abs(np.column_stack([d["cartesianX"], d["cartesianY"], d["cartesianZ"]]) - want).max() < 1e-9


@pytest.mark.parametrize("name,want", [
    ("testWithNormals.e57", [[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]),  # written by open3d and CloudCompare
    ("translationWithoutRotation.e57", [[4.0, 5.0, 6.0], [5.0, 5.0, 6.0], [4.0, 6.0, 6.0], [5.0, 6.0, 6.0]]),
])
def test_public_e57_samples(name, want):
    scan = read_scan(os.path.join(E57_DATA, name))
    assert scan.source_format == "e57" and scan.up_axis == "+z"
    np.testing.assert_allclose(scan.points + scan.offset, want, atol=1e-6)


def test_e57_bad_input_is_one_clear_error(tmp_path):
    import pye57

    pts, rgb, inten = _e57_scan(n=4000)
    with pye57.E57(str(tmp_path / "ok.e57"), mode="w") as f:
        f.write_scan_raw(_raw(pts, rgb, inten))
    raw = (tmp_path / "ok.e57").read_bytes()
    flipped = bytearray(raw)
    flipped[len(raw) // 2] ^= 0x10
    cases = [("cut", raw[:-1024], "truncated"), ("short", raw[:30], "truncated"),
             ("sign", b"ASTM-E58" + raw[8:], "not an E57"), ("flip", bytes(flipped), "not a valid or complete E57"),
             ("zero", raw[:48] + bytes(len(raw) - 48), "not a valid or complete E57")]
    for label, data, msg in cases:
        (tmp_path / f"{label}.e57").write_bytes(data)
        with pytest.raises(ScanToCADError, match=msg) as info:
            read_scan(str(tmp_path / f"{label}.e57"))
        assert f"{label}.e57" in str(info.value) and "\n" not in str(info.value)
    with pye57.E57(str(tmp_path / "none.e57"), mode="w"):
        pass  # a valid file with no scan in it
    with pytest.raises(ScanToCADError, match="no 3D scans"):
        read_scan(str(tmp_path / "none.e57"))


def test_e57_is_offered():
    assert ".e57" in SUPPORTED_EXTENSIONS


def test_e57_without_pye57_is_one_clear_error(tmp_path, monkeypatch):
    import sys

    import pye57

    pts, rgb, inten = _e57_scan(n=50)
    with pye57.E57(str(tmp_path / "a.e57"), mode="w") as f:
        f.write_scan_raw(_raw(pts, rgb, inten))
    monkeypatch.setitem(sys.modules, "pye57", None)  # no pye57 at all: the import fails
    monkeypatch.setitem(sys.modules, "pye57.libe57", None)
    with pytest.raises(ScanToCADError, match="pye57 cannot be loaded"):
        read_scan(str(tmp_path / "a.e57"))


def test_e57_needs_only_the_compiled_libe57():
    """pye57's Python side imports pyquaternion, which the extension need not ship: with it
    blocked, the reader loads libE57's module from the pye57 folder and reads the file."""
    import subprocess
    import sys

    probe = ("import sys; sys.modules['pyquaternion'] = None\n"
             "from scan_to_cad.addon.io_scan import read_scan\n"
             f"s = read_scan({os.path.join(E57_DATA, 'translationWithoutRotation.e57')!r})\n"
             "print((s.points + s.offset).tolist(), 'pye57' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "[[4.0, 5.0, 6.0], [5.0, 5.0, 6.0], [4.0, 6.0, 6.0], [5.0, 6.0, 6.0]] False"


def test_a_lazrs_panic_is_one_clear_error(tmp_path, monkeypatch):
    """tests/data/laz/lazrs_panic.laz: fuzz_readers' LAZ 1.4 seed with one bit flipped (seed 1, case
    10511): its chunk table claims 2^64 - 594 bytes, on which lazrs panicked ('capacity overflow');
    the chunk table check refuses it first. A panic that still happens reaches Python as pyo3's
    PanicException, a BaseException that `except Exception` lets through: it is one message too."""
    import laspy

    with pytest.raises(ScanToCADError, match="chunk table's 1 chunks claim") as info:
        read_scan(os.path.join(REPO_ROOT, "tests", "data", "laz", "lazrs_panic.laz"))
    assert not isinstance(info.value, UnexpectedReaderError)

    class PanicException(BaseException):  # what pyo3 raises for a Rust panic (pyo3_runtime.PanicException)
        pass

    def panic(*_args, **_kwargs):
        raise PanicException("capacity overflow")

    _write_laz(tmp_path / "ok.laz", n=100)
    monkeypatch.setattr(laspy, "read", panic)
    with pytest.raises(ScanToCADError, match="could not be decoded; the file is damaged") as info:
        read_scan(str(tmp_path / "ok.laz"))
    assert not isinstance(info.value, UnexpectedReaderError)
