"""A georeferenced scan (issue 30): the offset is taken off every far axis, so the up prior
sees a sane scan; the .glb carries the offset in float64 on a root node, so the objects
sit in the file's coordinates to the millimetre; the shifted sample room gives the same
objects as the unshifted one with the default settings."""
from __future__ import annotations

import json
import os
import struct
import subprocess
import sys

import numpy as np
import pytest

from scan_to_cad.addon.errors import ScanToCADError
from scan_to_cad.addon.io_scan import glb, read_scan, write_ply
from scan_to_cad.addon.reconstruct.floor import up_prior

from helpers import REPO_ROOT, read_report

SHIFT = np.array([500000.25, 5000000.75, 120.5])
SAMPLE = os.path.join(REPO_ROOT, "samples", "room.ply")


def _shifted_sample(path, shift=SHIFT) -> np.ndarray:
    """The sample room with `shift` added, written in doubles; returns the unshifted points."""
    room = read_scan(SAMPLE)
    write_ply(str(path), room.points + shift, room.colors, coord_type="double")
    return room.points


def test_every_far_axis_is_offset_and_the_up_prior_sees_z_up(tmp_path):
    pts = _shifted_sample(tmp_path / "geo.ply")
    scan = read_scan(str(tmp_path / "geo.ply"))
    assert (scan.offset != 0).all()  # the 120 m height too, not only the easting and northing
    assert np.abs(scan.points).max() < 10.0
    restored = scan.points.astype(np.float32).astype(np.float64) + scan.offset  # what Blender keeps
    assert np.abs(restored - (pts + SHIFT)).max() < 0.001
    np.testing.assert_array_equal(up_prior(scan.points), [0.0, 0.0, 1.0])
    assert up_prior(read_scan(SAMPLE).points) @ [0.0, 0.0, 1.0] == 1.0


def test_a_floor_at_the_datum_keeps_its_height(tmp_path):
    """A georeferenced scan whose heights straddle 0 keeps z as it is (only axes off 0 move)."""
    rng = np.random.default_rng(4)
    pts = rng.uniform([0, 0, -0.2], [20, 20, 3], (800, 3)) + [500000.0, 5200000.0, 0.0]
    write_ply(str(tmp_path / "g.ply"), pts, coord_type="double")
    scan = read_scan(str(tmp_path / "g.ply"))
    assert scan.offset[0] > 4e5 and scan.offset[1] > 5e6 and scan.offset[2] == 0.0


def test_sensor_frames_are_not_offset(tmp_path):
    """A depth camera's frame (every point ahead, z of 1-5 m) is left alone: no axis is far."""
    rng = np.random.default_rng(5)
    pts = rng.uniform([-1, -1, 1], [1, 1, 5], (800, 3))
    write_ply(str(tmp_path / "cam.ply"), pts)
    assert not read_scan(str(tmp_path / "cam.ply")).offset.any()


def _tiny_glb(path, translations):
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": list(range(len(translations)))}],
           "nodes": [{"name": f"n{i}", "translation": list(t)} for i, t in enumerate(translations)],
           "buffers": [{"byteLength": 4}]}
    glb.write_glb(str(path), doc, [(0x004E4942, b"\x01\x02\x03\x04")])


def test_root_offset_is_exact_float64(tmp_path):
    path = tmp_path / "t.glb"
    _tiny_glb(path, [(1.5, 0.25, -2.0), (0.0, 1.0, 0.0)])
    off = (500000.25, 5000000.75, 120.5)
    glb.set_root_offset(str(path), off)
    doc, chunks = glb.read_glb(str(path))
    assert chunks == [(0x004E4942, b"\x01\x02\x03\x04")]  # the binary chunk untouched
    root = doc["nodes"][doc["scenes"][0]["nodes"][0]]
    assert root["name"] == glb.ROOT_NAME and root["extras"][glb.OFFSET_KEY] == list(off)
    assert root["translation"] == [off[0], off[2], -off[1]]  # glTF is y-up
    w = glb.node_world_translations(doc)
    assert w["n0"].tolist() == [1.5 + off[0], 0.25 + off[2], -2.0 - off[1]]  # exact in float64
    raw = path.read_bytes()
    assert struct.unpack_from("<I", raw, 8)[0] == len(raw) and struct.unpack_from("<I", raw, 12)[0] % 4 == 0
    glb.set_root_offset(str(path), (0.0, 0.0, 0.0))  # nothing to carry: unchanged
    assert path.read_bytes() == raw


@pytest.mark.parametrize("data,msg", [(b"not a glb at all....", "not a binary glTF"),
                                      (b"glTF" + struct.pack("<II", 2, 40) + b"\0" * 8, "not a glTF 2.0"),
                                      (b"glTF" + struct.pack("<II", 2, 24) + struct.pack("<II", 99, 0x4E4F534A)
                                       + b"{}\0\0", "truncated")])
def test_bad_glb_is_one_clear_error(tmp_path, data, msg):
    (tmp_path / "b.glb").write_bytes(data)
    with pytest.raises(ScanToCADError, match=msg):
        glb.set_root_offset(str(tmp_path / "b.glb"), (1.0, 2.0, 3.0))


def _reconstruct(scan_path, out):
    """The CLI with default settings: report and .glb of `scan_path` into folder `out`."""
    r = subprocess.run([sys.executable, "-m", "scan_to_cad", "reconstruct", str(scan_path), "-o",
                        str(out / "r.blend"), "--glb", str(out / "r.glb"), "--report", str(out / "r.json")],
                       capture_output=True, text=True, cwd=REPO_ROOT, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    rep = read_report(out / "r.json")
    doc, _ = glb.read_glb(str(out / "r.glb"))
    w = glb.node_world_translations(doc)
    yup = np.array([w[o["blender_object"]] for o in rep["objects"]])
    return rep, np.column_stack([yup[:, 0], -yup[:, 2], yup[:, 1]]), doc  # back to z-up


@pytest.mark.slow
def test_shifted_sample_round_trip(tmp_path):
    """Default settings. The shifted room (offset on all three axes) gives the unshifted room's
    objects; its .glb puts them where its report says to 1 mm (float64 root node); and against
    the same local points with no georeference, the positions differ by the offset to 1 mm."""
    _shifted_sample(tmp_path / "geo.ply")
    offset = read_scan(str(tmp_path / "geo.ply")).offset
    room = read_scan(SAMPLE)
    write_ply(str(tmp_path / "local.ply"), room.points + SHIFT - offset, room.colors, coord_type="double")
    runs = {}
    for name, path in (("room", SAMPLE), ("geo", tmp_path / "geo.ply"), ("local", tmp_path / "local.ply")):
        (tmp_path / name).mkdir()
        runs[name] = _reconstruct(path, tmp_path / name)
    (u, u_glb, _), (g, g_glb, g_doc), (l_, l_glb, _) = runs["room"], runs["geo"], runs["local"]
    assert g["scan"]["offset"] == offset.tolist() and all(v != 0 for v in offset)
    classes = [o["class"] for o in u["objects"]]
    assert len(classes) >= 4 and [o["class"] for o in g["objects"]] == classes == [o["class"] for o in l_["objects"]]
    g_pos = np.array([o["position_file"] for o in g["objects"]])
    assert np.abs(g_glb - g_pos).max() < 0.001  # the .glb: file coordinates at full precision
    assert np.abs(u_glb - np.array([o["position_file"] for o in u["objects"]])).max() < 0.001
    root = g_doc["nodes"][g_doc["scenes"][0]["nodes"][0]]
    assert root["extras"][glb.OFFSET_KEY] == offset.tolist()
    assert np.abs(g_glb - l_glb - offset).max() < 0.001  # georeferencing adds nothing
    # the .blend keeps the offset on the scan and on its CAD collection
    probe = ("import bpy, json, sys; bpy.ops.wm.open_mainfile(filepath=sys.argv[1]); "
             "print(json.dumps([list(bpy.data.objects['geo']['s2c_offset']), "
             "list(bpy.data.collections['geo CAD']['s2c_offset'])]))")
    r = subprocess.run([sys.executable, "-c", probe, str(tmp_path / "geo" / "r.blend")], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout.strip().splitlines()[-1]) == [offset.tolist(), offset.tolist()]
    # against the unshifted room: the same objects, as far as the pipeline is translation-invariant
    # (its local points differ by a fraction of a metre: 2.5-23 mm measured as the pipeline changed)
    assert np.abs(g_pos - SHIFT - np.array([o["position_file"] for o in u["objects"]])).max() < 0.05
