"""Synthetic rooms (addon/rooms.py): determinism, layout on the floor without overlaps,
per-point labels against the meshes they came from, files, the bundled sample, the CLI.

The rooms are made with the real template evaluator (Blender), once per module."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from scan_to_cad.addon import rooms, scanner
from scan_to_cad.addon.errors import ScanToCADError
from scan_to_cad.addon.io_scan import read_scan
from scan_to_cad.addon.registry import load_registry

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SAMPLE_JSON = os.path.join(REPO_ROOT, "samples", "room.json")
FURNITURE_SEEDS = (100001, 100002, 100003)
ROBOT_SEED = 100020


def _evaluator():
    from scan_to_cad.operators.templates import Evaluator  # imports bpy
    return Evaluator()


def _meshes(room, ev):
    return [rooms.instance_mesh(room, i, ev) for i in range(len(room.instances))]


@pytest.fixture(scope="module")
def made():
    """(room, instance meshes in the room frame) for a few furniture rooms and a robot room."""
    out = {}
    with _evaluator() as ev:
        for s in FURNITURE_SEEDS:
            r = rooms.make_room(s, ev)
            out[s] = (r, _meshes(r, ev))
        r = rooms.make_room(ROBOT_SEED, ev, classes="robot")
        out[ROBOT_SEED] = (r, _meshes(r, ev))
    return out


def _xy_gap(A, B, rng) -> float:
    """Smallest horizontal distance between two meshes' surfaces (dense samples)."""
    from scipy.spatial import cKDTree  # scikit-learn's dependency
    pa = scanner.sample_surface(*A, 10000, rng)[:, :2]
    pb = scanner.sample_surface(*B, 10000, rng)[:, :2]
    d, _ = cKDTree(pb).query(pa)
    return float(d.min())


# ------------------------------------------------------------------ pure helpers

def test_poly_distance():
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    assert rooms.poly_distance(sq, sq + [2.5, 0]) == pytest.approx(1.5)
    assert rooms.poly_distance(sq, sq + [0.5, 0.5]) == 0.0
    assert rooms.poly_distance(sq, sq + [2, 2]) == pytest.approx(np.sqrt(2))
    diamond = np.array([[0, -1], [1, 0], [0, 1], [-1, 0]], float) * 0.5 + [2.0, 0.5]
    assert rooms.poly_distance(sq, diamond) == pytest.approx(0.5)


def test_bad_arguments_raise_one_message():
    def never(*_a):
        raise AssertionError("evaluate must not be called for bad arguments")
    for kw in ({"n_instances": 11}, {"n_instances": 0}, {"n_sensors": 6}, {"sensor": "lidar"},
               {"classes": "sofa"}, {"max_points": 10}):
        with pytest.raises(ScanToCADError):
            rooms.make_room(100000, never, **kw)


# ------------------------------------------------------------------ rooms

@pytest.mark.blender
def test_same_seed_same_bytes(tmp_path):
    with _evaluator() as ev:
        a = rooms.make_room(100004, ev, n_sensors=2, max_points=150000)
        b = rooms.make_room(100004, ev, n_sensors=2, max_points=150000)
        c = rooms.make_room(100005, ev, n_sensors=2, max_points=150000)
    pa, ja = rooms.save_room(a, str(tmp_path / "a"))
    pb, jb = rooms.save_room(b, str(tmp_path / "b"))
    assert open(pa, "rb").read() == open(pb, "rb").read()
    assert np.array_equal(np.load(tmp_path / "a.labels.npy"), np.load(tmp_path / "b.labels.npy"))
    assert (tmp_path / "a.labels.npy").read_bytes() == (tmp_path / "b.labels.npy").read_bytes()
    da, db = json.load(open(ja)), json.load(open(jb))
    da["labels_file"] = db["labels_file"]
    assert da == db
    assert c.n_points != a.n_points or not np.array_equal(c.points, a.points)  # another seed, another room


@pytest.mark.blender
def test_instances_on_floor_inside_and_apart(made):
    rng = np.random.default_rng(0)
    reg = load_registry()
    for seed, (room, meshes) in made.items():
        n = len(room.instances)
        if seed == ROBOT_SEED:
            assert n == 1 and room.instances[0].class_name == "Robot"
        else:
            assert 2 <= n <= 10
            assert {i.group for i in room.instances} <= {"chairs", "tables"}
        W, D = room.info["room"]["size"]
        assert 2 <= len(room.info["walls"]) <= 4
        assert any(c["kind"] in ("boxes", "shelf", "cabinet") for c in room.info["clutter"])
        for inst, (V, F) in zip(room.instances, meshes):
            cls = reg.get(inst.class_name)
            assert np.all(inst.params >= cls.lows - 1e-12) and np.all(inst.params <= cls.highs + 1e-12)
            assert inst.position[2] == 0.0
            assert abs(V[:, 2].min()) < 2e-3, f"{inst.class_name} does not stand on the floor"
            assert np.all(np.abs(V[:, 0]) < W / 2) and np.all(np.abs(V[:, 1]) < D / 2)
        for i in range(n):
            for j in range(i + 1, n):
                gap = _xy_gap(meshes[i], meshes[j], rng)
                assert gap > rooms.MARGIN - 0.01, f"seed {seed}: instances {i} and {j} only {gap:.3f} m apart"
        # clutter footprints (boxes, shelf, cabinet) keep the margin too
        for c in room.info["clutter"]:
            for V, F in meshes:
                pts = scanner.sample_surface(V, F, 10000, rng)[:, :2]
                d = _rect_distance(pts, np.array(c["center"]), np.array(c["half_size"]), np.radians(c["yaw_deg"]))
                assert d.min() > rooms.MARGIN - 0.01, f"seed {seed}: an instance is {d.min():.3f} m from {c['kind']}"


def _rect_distance(pts, center, half, yaw):
    """Distance of points (n,2) to an oriented rectangle (0 inside)."""
    c, s = np.cos(yaw), np.sin(yaw)
    d = pts - center
    loc = np.abs(np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1))
    return np.linalg.norm(np.maximum(loc - half, 0.0), axis=1)


def _mesh_distance(V, F, pts):
    import open3d as o3d
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()


@pytest.mark.blender
def test_labels_match_the_meshes(made):
    sensor = scanner.SENSORS["kinect"]
    for seed, (room, meshes) in made.items():
        labels = room.labels
        assert labels.dtype == np.int32 and labels.min() >= -1 and labels.max() < len(room.instances)
        assert room.points.dtype == np.float32 and room.colors.dtype == np.uint8
        assert 100_000 <= room.n_points <= 2_000_000
        eyes = room.sensor_poses[:, :3, 3]
        assert 1 <= len(eyes) <= 5
        assert np.all((eyes[:, 2] >= 0.8) & (eyes[:, 2] <= 2.0))
        for i, (inst, (V, F)) in enumerate(zip(room.instances, meshes)):
            idx = np.flatnonzero(labels == i)
            assert inst.n_points == len(idx)
            assert len(idx) > 300, f"seed {seed}: {inst.class_name} has only {len(idx)} points"
            p = room.points[idx].astype(np.float64)
            dist = _mesh_distance(V, F, p)
            rng_max = np.linalg.norm(p[:, None, :] - eyes[None], axis=2).max(axis=1)
            bound = 3.0 * sensor.sigma(rng_max) + 0.005
            assert np.mean(dist < bound) > 0.99, f"seed {seed}: {inst.class_name} labels stray from its mesh"
            assert np.median(dist) < 0.01
            # and the points on that instance's surface carry its label (not -1 or another's)
            lo, hi = V.min(axis=0) - 0.05, V.max(axis=0) + 0.05
            box = np.flatnonzero(np.all((room.points > lo) & (room.points < hi), axis=1) & (room.points[:, 2] > 0.05))
            near = box[_mesh_distance(V, F, room.points[box].astype(np.float64)) < 0.003]
            assert np.mean(labels[near] == i) > 0.95, f"seed {seed}: points on {inst.class_name} unlabelled"


@pytest.mark.blender
def test_point_cap_and_sensor_count():
    with _evaluator() as ev:
        r = rooms.make_room(100006, ev, n_sensors=3, max_points=120000)
        laser = rooms.make_room(100007, ev, n_sensors=1, sensor="laser", max_points=300000)
    assert r.n_points == 120000 and len(r.sensor_poses) == 3
    assert laser.n_points == 300000 and laser.info["sensor"] == "laser"
    assert all(i.n_points > 0 for i in laser.instances)


@pytest.mark.blender
def test_save_load_round_trip(made, tmp_path):
    room = made[FURNITURE_SEEDS[0]][0]
    ply, js = rooms.save_room(room, str(tmp_path / "sub" / "r"))
    scan = read_scan(ply)
    assert scan.source_format == "ply-binary-le" and scan.n_points == room.n_points
    np.testing.assert_array_equal(scan.points.astype(np.float32), room.points)
    np.testing.assert_array_equal(np.round(scan.colors * 255).astype(np.uint8), room.colors)
    meta = json.load(open(js))
    assert meta["format"] == "scan_to_cad.room/1" and meta["labels_file"] == "r.labels.npy"
    assert list(meta["instances"][0]["params"]) == load_registry().get(room.instances[0].class_name).param_names
    back = rooms.load_room(js)
    np.testing.assert_array_equal(back.points, room.points)
    np.testing.assert_array_equal(back.colors, room.colors)
    np.testing.assert_array_equal(back.labels, room.labels)
    np.testing.assert_allclose(back.sensor_poses, room.sensor_poses)
    assert back.seed == room.seed and back.classes == room.classes
    for a, b in zip(back.instances, room.instances):
        assert (a.class_name, a.group, a.n_points) == (b.class_name, b.group, b.n_points)
        np.testing.assert_array_equal(a.params, b.params)
        np.testing.assert_array_equal(a.position, b.position)
        assert a.yaw_deg == b.yaw_deg
    with pytest.raises(ScanToCADError):
        rooms.load_room(str(tmp_path / "missing.json"))


@pytest.mark.blender
def test_bundled_sample_matches_generator():
    assert os.path.isfile(SAMPLE_JSON), "samples/room.json is missing"
    meta = json.load(open(SAMPLE_JSON))
    base = os.path.splitext(SAMPLE_JSON)[0]
    size = sum(os.path.getsize(p) for p in (base + ".ply", SAMPLE_JSON, base + ".labels.npy"))
    assert size <= 5 * 1024 * 1024
    sample = rooms.load_room(SAMPLE_JSON)
    assert sample.seed == 100000 and 6 <= len(sample.instances) <= 8
    assert 200_000 <= sample.n_points <= 300_000
    with _evaluator() as ev:
        again = rooms.make_room(100000, ev, **meta["info"]["settings"])
    assert again.classes == sample.classes == meta["classes"]
    assert len(again.instances) == len(sample.instances)
    for a, b in zip(again.instances, sample.instances):
        assert a.class_name == b.class_name
        np.testing.assert_allclose(a.params, b.params, atol=1e-9)
        np.testing.assert_allclose(a.position, b.position, atol=1e-9)
        assert a.yaw_deg == pytest.approx(b.yaw_deg, abs=1e-9)
        assert abs(a.n_points - b.n_points) <= 0.03 * b.n_points + 10
    assert again.n_points == sample.n_points


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "scan_to_cad", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=180)


@pytest.mark.slow
def test_cli_rooms(tmp_path):
    out = tmp_path / "rooms"
    r = _cli("rooms", "--count", "2", "--out", str(out), "--seed", "100008", "--objects", "3",
             "--sensors", "2", "--max-points", "120000", cwd=str(tmp_path))
    assert r.returncode == 0, r.stderr
    names = sorted(os.listdir(out))
    assert names == ["room_100008.json", "room_100008.labels.npy", "room_100008.ply",
                     "room_100009.json", "room_100009.labels.npy", "room_100009.ply", "rooms.json"]
    room = rooms.load_room(str(out / "room_100009.json"))
    assert room.seed == 100009 and len(room.instances) == 3 and room.n_points == 120000
    assert len(room.sensor_poses) == 2
    for bad in (["--sensors", "9"], ["--objects", "0"], ["--classes", "sofa"], ["--count", "0"],
                ["--sensor", "lidar"]):
        r = _cli("rooms", "--out", str(tmp_path / "bad"), *bad, cwd=str(tmp_path))
        assert r.returncode == 2, (bad, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), (bad, r.stderr)
        assert "Traceback" not in r.stderr
    assert not (tmp_path / "bad").exists()
