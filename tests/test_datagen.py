"""Object data generation: determinism (whatever the number of workers), labels that
match the mesh they came from, partial as-scanned clouds, the sensor noise model, the
hpr and mixed modes, the manifest, and the CLI / operator / background-runner entry points."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import bpy
import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree

from scan_to_cad import cli
from scan_to_cad.addon import datagen, scanner
from scan_to_cad.addon.errors import Cancelled, ScanToCADError
from scan_to_cad.addon.registry import load_registry
from scan_to_cad.operators import jobs
from scan_to_cad.operators import templates as T

from helpers import REPO_ROOT, scene_snapshot

REG = load_registry()
KINECT = scanner.SENSORS["kinect"]
MIXED = dict(classes="Chair_1,Table_2,Robot", count=4, seed=7, mode="mixed", n_points=512, shard_size=5)


@pytest.fixture
def ev():
    e = T.Evaluator()
    yield e
    e.close()


def _files(folder) -> dict[str, bytes]:
    return {f: open(os.path.join(folder, f), "rb").read() for f in sorted(os.listdir(folder))}


def _load_all(folder) -> tuple[dict, dict[str, np.ndarray]]:
    with open(os.path.join(folder, "manifest.json"), encoding="utf-8") as fh:
        manifest = json.load(fh)
    shards = [datagen.load_shard(os.path.join(folder, s["file"])) for s in manifest["shards"]]
    return manifest, {k: np.concatenate([s[k] for s in shards]) for k in shards[0]}


def _distance(V, F, points) -> np.ndarray:
    """Distance of each point to the mesh surface. open3d's closest-point query is float32
    and was measured to be off by up to ~0.3 mm on the templates' long thin triangles, so
    noise-free checks allow 1 mm."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(V, np.float32)), o3d.core.Tensor(np.asarray(F, np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy()


def _tolerance(points, poses) -> np.ndarray:
    """Per point: 4 sigma of the Kinect noise at the farthest sensor's range, plus 2 mm."""
    valid = poses[~np.isnan(poses[:, 0, 0])]
    if len(valid) == 0:
        return np.full(len(points), 0.001)
    r = np.linalg.norm(points[:, None, :] - valid[None, :, :3, 3], axis=2).max(axis=1)
    return 4.0 * KINECT.sigma(r) + 0.002


def _unseen_fraction(V, F, points) -> float:
    """Fraction of the surface with no cloud point within r, r chosen so that a uniform
    sampling with this many points would leave about 1% unseen (at least 2 cm)."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum()
    r = max(0.02, float(np.sqrt(np.log(100.0) * area / (np.pi * len(points)))))
    dense = scanner.sample_surface(V, F, 20000, np.random.default_rng(0))
    d, _ = cKDTree(points).query(dense, distance_upper_bound=r)
    return float(np.isinf(d).mean())


@pytest.fixture(scope="module")
def mixed_set(tmp_path_factory):
    folder = str(tmp_path_factory.mktemp("mixed") / "set")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    jobs.generate_training_data(folder, workers=1, **MIXED)
    return folder


# ------------------------------------------------------------------ determinism, manifest

def test_same_seed_same_bytes_with_one_or_two_workers(mixed_set, tmp_path):
    first = _files(mixed_set)
    assert len(first) == 4  # 12 samples in shards of 5 + manifest
    jobs.generate_training_data(str(tmp_path / "again"), workers=1, **MIXED)
    assert _files(tmp_path / "again") == first
    jobs.generate_training_data(str(tmp_path / "two"), workers=2, **MIXED)
    assert _files(tmp_path / "two") == first
    jobs.generate_training_data(str(tmp_path / "other"), workers=1, **dict(MIXED, seed=8))
    other = _files(tmp_path / "other")
    assert other.keys() == first.keys()
    assert all(other[k] != first[k] for k in first if k.startswith("shard_"))


def test_manifest_and_shard_layout(mixed_set):
    manifest, data = _load_all(mixed_set)
    names = ["Chair_1", "Table_2", "Robot"]
    assert manifest["format"] == "scan_to_cad.dataset/1"
    assert manifest["classes"] == names
    assert manifest["groups"] == [REG.get(n).group for n in names]
    assert manifest["params"] == {n: REG.get(n).param_names for n in names}
    assert manifest["ranges"] == {n: [[p.min, p.max] for p in REG.get(n).params] for n in names}
    assert manifest["registry_fingerprint"] == REG.fingerprint(names)
    assert manifest["settings"] == {"seed": 7, "mode": "mixed", "n_points": 512, "sensor": "kinect",
                                    "count_per_class": 4, "shard_size": 5}
    assert [s["count"] for s in manifest["shards"]] == [5, 5, 2] and manifest["count"] == 12
    assert [s["file"] for s in manifest["shards"]] == ["shard_00000.npz", "shard_00001.npz", "shard_00002.npz"]
    K = max(len(REG.get(n).params) for n in names)
    expect = {"points": (np.float32, (12, 512, 3)), "class_index": (np.int16, (12,)),
              "params": (np.float32, (12, K)), "as_scanned": (np.bool_, (12,)), "seed": (np.int64, (12,)),
              "sensor_poses": (np.float32, (12, datagen.MAX_SENSORS, 4, 4)), "n_hits": (np.int32, (12,))}
    assert set(data) == set(expect)
    for key, (dtype, shape) in expect.items():
        assert data[key].dtype == dtype and data[key].shape == shape, key
    # order: sample index major, class minor; seeds from (seed, class, sample index)
    assert data["class_index"].tolist() == [0, 1, 2] * 4
    assert data["seed"].tolist() == [datagen.sample_seed(7, c, i) for i in range(4) for c in range(3)]
    for j, c in enumerate(data["class_index"]):
        cls = REG.get(names[c])
        k = len(cls.params)
        p = data["params"][j]
        assert np.all(np.isnan(p[k:])) and not np.any(np.isnan(p[:k]))
        lo, hi = np.array([q.min for q in cls.params]), np.array([q.max for q in cls.params])
        assert np.all(p[:k] >= lo - 1e-5) and np.all(p[:k] <= hi + 1e-5)
        assert np.isfinite(data["points"][j]).all()


def test_mixed_mode_mixes_full_and_as_scanned(mixed_set):
    _, data = _load_all(mixed_set)
    scanned = data["as_scanned"]
    assert 0 < scanned.sum() < len(scanned)
    poses = data["sensor_poses"]
    assert np.all(np.isnan(poses[~scanned]))
    assert np.all(data["n_hits"][~scanned] == 512)
    n_sensors = (~np.isnan(poses[scanned][:, :, 0, 0])).sum(axis=1)
    assert n_sensors.min() >= 1 and n_sensors.max() <= 3
    # a valid rigid camera-to-world pose, 1.2-4 m from the object horizontally, 0.5-2 m high
    for pose in poses[scanned].reshape(-1, 4, 4):
        if np.isnan(pose[0, 0]):
            continue
        np.testing.assert_allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3), atol=1e-5)
        assert 0.5 - 1e-6 <= pose[2, 3] <= 2.0 + 1e-6
        assert 0.9 < np.hypot(pose[0, 3], pose[1, 3]) < 4.5


# ------------------------------------------------------------------ labels and geometry

def test_labels_and_params_match_the_mesh(ev, tmp_path):
    folder = str(tmp_path / "scan")
    jobs.generate_training_data(folder, classes="Chair_1,Table_2,Robot", count=2, seed=3, mode="as-scanned",
                                n_points=1024, workers=1)
    manifest, data = _load_all(folder)
    meshes = [ev(manifest["classes"][c], data["params"][j][:len(REG.get(manifest["classes"][c]).params)])
              for j, c in enumerate(data["class_index"])]
    off = []
    for j in range(len(meshes)):
        pts, poses = data["points"][j], data["sensor_poses"][j]
        tol = _tolerance(pts, poses)
        scores = []
        for V, F in meshes:  # the sample against every mesh of the set
            d = np.minimum(_distance(V, F, pts), 0.05)
            scores.append(((d <= tol).mean(), d.mean()))
        inside, _ = scores[j]
        # the outliers (~2%) are the only points off the surface by more than the noise
        assert inside >= 0.95, (j, inside)
        off.append(1 - inside)
        assert int(np.argmin([s[1] for s in scores])) == j  # its own mesh fits best
        d = _distance(*meshes[j], pts)
        assert np.median(d) > 2e-4  # noisy, not on the surface
    assert 0.005 < np.mean(off) < 0.03  # and there are outliers
    # the stored seed reproduces the stored sample
    cls = REG.get(manifest["classes"][data["class_index"][4]])
    s = datagen.make_object_sample(cls, ev, int(data["seed"][4]), "as-scanned", 1024)
    np.testing.assert_array_equal(s["points"], data["points"][4])
    np.testing.assert_allclose(s["params"], data["params"][4][:len(cls.params)], rtol=1e-6)


def test_full_samples_lie_on_the_mesh_and_cover_it(ev, tmp_path):
    folder = str(tmp_path / "full")
    jobs.generate_training_data(folder, classes="Chair_1,Table_1,Robot", count=1, seed=5, mode="full",
                                n_points=8192, workers=1)
    manifest, data = _load_all(folder)
    for j, c in enumerate(data["class_index"]):
        name = manifest["classes"][c]
        V, F = ev(name, data["params"][j][:len(REG.get(name).params)])
        d = _distance(V, F, data["points"][j])
        assert d.max() < 0.001 and np.median(d) < 1e-5, name
        assert _unseen_fraction(V, F, data["points"][j]) < 0.05, name


def test_as_scanned_clouds_are_partial(ev):
    for name in ("Chair_1", "Table_1", "Robot"):
        cls = REG.get(name)
        for seed in (11, 12):
            s = datagen.make_object_sample(cls, ev, seed, "as-scanned", 8192)
            V, F = ev(name, s["params"])
            unseen = _unseen_fraction(V, F, s["points"])
            assert unseen > 0.15, (name, seed, unseen)
            assert s["as_scanned"] and 1 <= len(s["sensor_poses"]) <= 3
            assert s["n_hits"] >= 64


def test_hpr_mode(ev, tmp_path):
    folder = str(tmp_path / "hpr")
    jobs.generate_training_data(folder, classes="Chair_2,Table_3", count=1, seed=2, mode="hpr",
                                n_points=2048, workers=1)
    manifest, data = _load_all(folder)
    assert manifest["settings"]["mode"] == "hpr" and data["as_scanned"].all()
    for j, c in enumerate(data["class_index"]):
        name = manifest["classes"][c]
        V, F = ev(name, data["params"][j][:len(REG.get(name).params)])
        pts = data["points"][j]
        assert (_distance(V, F, pts) <= _tolerance(pts, data["sensor_poses"][j])).mean() >= 0.95
        assert _unseen_fraction(V, F, pts) > 0.15, name


# ------------------------------------------------------------------ the sensor model

def _plane_scan(distance, sensor="kinect", half=3.0, **kw):
    """A square plane x = distance (normal -x) scanned frontally by a sensor at the origin."""
    V = np.array([[distance, -half, -half], [distance, half, -half], [distance, half, half],
                  [distance, -half, half]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    pose = scanner.look_at([0, 0, 0], [distance, 0, 0])
    pts, info = scanner.scan_mesh(V, F, pose[None], sensor, np.random.default_rng(int(distance * 10)), **kw)
    return pts, info


def _plane_residual(pts) -> np.ndarray:
    c = pts.mean(axis=0)
    normal = np.linalg.svd(pts - c, full_matrices=False)[2][-1]
    return (pts - c) @ normal


@pytest.mark.parametrize("distance, sigma", [(1.0, 0.0015), (2.0, KINECT.sigma(2.0)), (3.0, 0.010)])
def test_kinect_noise_follows_the_model(distance, sigma):
    pts, info = _plane_scan(distance, outliers=False)
    assert info["n_hits"] == 640 * 480  # the plane fills the frame
    std = _plane_residual(pts).std()
    assert abs(std - sigma) < 0.05 * sigma, (distance, std, sigma)


def test_outliers_and_laser_noise():
    pts, info = _plane_scan(2.0)
    res = np.abs(_plane_residual(pts[~info["outlier"]]))
    assert res.max() < 6 * KINECT.sigma(2.0)
    frac = info["outlier"].mean()
    assert 0.015 < frac < 0.025
    far = (np.abs(_plane_residual(pts)) > 6 * KINECT.sigma(2.0)).mean()
    assert 0.005 < far <= frac + 1e-9  # most outliers are visibly off the surface
    pts, info = _plane_scan(2.0, sensor="laser", half=0.2, outliers=False)
    laser = scanner.SENSORS["laser"]
    assert info["n_points"] > 5000
    std = _plane_residual(pts).std()
    assert abs(std - laser.sigma(2.0)) < 0.07 * laser.sigma(2.0)


def test_grazing_hits_are_dropped():
    # a floor seen from 0.3 m height: incidence 76 to 88 degrees over most of the frame
    V = np.array([[-10, 0.5, 0], [10, 0.5, 0], [10, 12, 0], [-10, 12, 0]], float)
    F = np.array([[0, 1, 2], [0, 2, 3]])
    pose = scanner.look_at([0, 0, 0.3], [0, 3, 0.0])
    keep, _ = scanner.scan_mesh(V, F, pose[None], "kinect", np.random.default_rng(0), outliers=False)
    allp, _ = scanner.scan_mesh(V, F, pose[None], "kinect", np.random.default_rng(0), outliers=False,
                                grazing=False)
    ang = lambda p: np.degrees(np.arccos(np.abs(p[:, 2] - 0.3) / np.linalg.norm(p - [0, 0, 0.3], axis=1)))
    a_keep, a_all = ang(keep), ang(allp)
    for lo, hi in ((70, 75), (80, 84), (86, 88)):
        frac = ((a_keep >= lo) & (a_keep < hi)).sum() / max(((a_all >= lo) & (a_all < hi)).sum(), 1)
        expect = 1 - np.clip(((lo + hi) / 2 - 70) / 18, 0, 1)
        assert abs(frac - expect) < 0.08, (lo, hi, frac, expect)


# ------------------------------------------------------------------ entry points

def _cli(*args):
    return subprocess.run([sys.executable, "-m", "scan_to_cad", *args], capture_output=True, text=True,
                          cwd=REPO_ROOT, timeout=180)


def test_cli_generate_matches_the_job(tmp_path):
    out = tmp_path / "cli"
    r = _cli("generate", "--classes", "Chair_1,Table_2", "--count", "3", "--out", str(out), "--seed", "4",
             "--mode", "as-scanned", "--points", "256", "--workers", "1", "--shard-size", "4")
    assert r.returncode == 0, r.stderr
    assert "[100.0%] 6/6 samples" in r.stdout and "Wrote 6 samples" in r.stdout
    jobs.generate_training_data(str(tmp_path / "job"), classes="Chair_1,Table_2", count=3, seed=4,
                                mode="as-scanned", n_points=256, workers=1, shard_size=4)
    assert _files(out) == _files(tmp_path / "job")


@pytest.mark.parametrize("args, message", [
    (["--classes", "Chair_9"], "Unknown template class 'Chair_9'"),
    (["--classes", "Chair_1,Chair_1"], "listed twice"),
    (["--mode", "partial"], "--mode must be one of"),
    (["--count", "0"], "--count must be at least 1"),
    (["--count", "ten"], "--count must be a whole number"),
    (["--points", "-5"], "--points must be at least 1"),
    (["--workers", "0"], "--workers must be at least 1"),
    (["--sensor", "sonar"], "Unknown sensor 'sonar'"),
    (["--seed", "-1"], "--seed must be at least 0"),
    (["--variation", "much"], "--variation must be a number from 0 to 1"),
    (["--variation", "1.5"], "The variation share must be a number from 0 to 1"),
    (["--realism", "fog"], "Unknown sensor realism fog"),
    (["--realism", "all", "--sensor", "laser"], "need a depth camera"),
    (["--mode", "fused", "--sensor", "laser"], "need a depth camera"),
    (["--realism", "quantise", "--mode", "full"], "applies to the as-scanned clouds"),
    (["--coords", "camera", "--mode", "mixed"], "Camera coordinates need a scan from a camera"),
    (["--coords", "world"], "Unknown coordinates 'world'"),
])
def test_cli_bad_input_is_one_message_and_exit_2(tmp_path, capsys, args, message):
    argv = ["generate", "--count", "2", "--out", str(tmp_path / "x")]
    code = cli.main(argv + args)
    err = capsys.readouterr().err
    assert code == 2
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "x").exists()


def test_cli_refuses_existing_data_set_unless_overwrite(tmp_path, capsys):
    out = str(tmp_path / "d")
    base = ["generate", "--classes", "Robot", "--count", "2", "--out", out, "--mode", "full", "--points", "64",
            "--workers", "1"]
    assert cli.main(base) == 0
    before = _files(out)
    capsys.readouterr()
    assert cli.main(base + ["--seed", "1"]) == 2
    assert "already holds a data set" in capsys.readouterr().err
    assert _files(out) == before
    assert cli.main(base + ["--seed", "1", "--count", "1", "--overwrite"]) == 0
    manifest, data = _load_all(out)
    assert manifest["settings"]["seed"] == 1 and len(data["seed"]) == 1
    assert sorted(os.listdir(out)) == ["manifest.json", "shard_00000.npz"]
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:  # argparse: a missing option
        cli.main(["generate", "--out", out])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: generate: ") and "--count" in err and err.count("\n") == 1, err


def test_operator_matches_the_job_and_leaves_the_scene(tmp_path, registered_addon):
    assert bpy.types.SCAN2CAD_PT_datagen.bl_parent_id == "SCAN2CAD_PT_sidebar"
    from scan_to_cad.operators import datagen_ops

    ids = [i[0] for i in datagen_ops.CLASS_ITEMS]
    assert ids[:3] == ["all", "furniture", "robot"] and set(REG.names) <= set(ids)
    settings = bpy.context.scene.scan2cad_datagen
    assert settings.mode == "mixed" and settings.points == 4096
    before = scene_snapshot()
    out = tmp_path / "op"
    r = bpy.ops.scan_to_cad.generate_training_data(classes="robot", count=3, mode="as-scanned", points=300,
                                                   directory=str(out), seed=9, shard_size=2)
    assert r == {"FINISHED"}
    after = scene_snapshot()
    for key in ("objects", "meshes", "scene_objects", "collections"):
        assert after[key] == before[key], key
    assert [s.name for s in bpy.data.scenes] == ["Scene"]
    jobs.generate_training_data(str(tmp_path / "job"), classes="robot", count=3, mode="as-scanned",
                                n_points=300, seed=9, shard_size=2)
    assert _files(out) == _files(tmp_path / "job")
    # INVOKE without a window (background) runs synchronously too
    r = bpy.ops.scan_to_cad.generate_training_data("INVOKE_DEFAULT", classes="Chair_4", count=1, points=100,
                                                   directory=str(tmp_path / "inv"), mode="full")
    assert r == {"FINISHED"} and sorted(os.listdir(tmp_path / "inv")) == ["manifest.json", "shard_00000.npz"]
    # failures: nothing written, scene untouched
    with pytest.raises(RuntimeError, match="Save the .blend file first"):
        bpy.ops.scan_to_cad.generate_training_data(classes="robot", count=1, directory="//training_data")
    with pytest.raises(RuntimeError, match="already holds a data set"):
        bpy.ops.scan_to_cad.generate_training_data(classes="robot", count=1, directory=str(out))
    assert _files(out) == _files(tmp_path / "job")
    assert scene_snapshot()["objects"] == before["objects"]


def test_background_runner_same_bytes_and_cancel(tmp_path, registered_addon):
    from scan_to_cad.operators.datagen_ops import GenerationRunner

    kw = dict(classes="Chair_3,Table_4", count=3, seed=1, mode="as-scanned", n_points=256, shard_size=2)
    runner = GenerationRunner(out_dir=str(tmp_path / "bg"), **kw)
    runner.start()
    served, seen = 0, []
    while not runner.finished:
        served += runner.pump(0.02)
        seen.append(runner.status[0])
    runner.close()
    assert runner.error is None and runner.manifest["count"] == 6 and served == runner.served == 6
    assert runner.status == (1.0, "6/6 samples") and seen == sorted(seen)
    jobs.generate_training_data(str(tmp_path / "sync"), workers=1, **kw)
    assert _files(tmp_path / "bg") == _files(tmp_path / "sync")
    # cancel once the first shard is written: no half data set is left, the evaluator is cleaned up
    runner = GenerationRunner(out_dir=str(tmp_path / "cancel"), **kw)
    runner.start()
    served = 0
    while served < 3:  # the third sample is asked for after shard 0 was written
        served += runner.pump(0.05, limit=3 - served)
    deadline = time.time() + 10
    while not os.path.exists(tmp_path / "cancel" / "shard_00000.npz") and time.time() < deadline:
        time.sleep(0.01)
    assert os.path.exists(tmp_path / "cancel" / "shard_00000.npz")
    runner.cancel()
    runner.wait()
    runner.close()
    assert isinstance(runner.error, Cancelled)
    assert os.listdir(tmp_path / "cancel") == []
    assert not [o for o in bpy.data.objects if o.name.startswith(".S2C_eval")]
    assert [s.name for s in bpy.data.scenes] == ["Scene"]


def test_job_rejects_bad_settings_before_writing(tmp_path):
    out = tmp_path / "bad"
    for kwargs, message in ((dict(count=0), "count"), (dict(mode="x"), "Unknown generation mode"),
                            (dict(n_points=2.5), "points"), (dict(classes=""), "No template classes"),
                            (dict(sensor="sonar"), "Unknown sensor")):
        with pytest.raises(ScanToCADError, match=message):
            jobs.generate_training_data(str(out), **{"classes": "Robot", "count": 1, **kwargs})
    assert not out.exists()
    (tmp_path / "file").write_text("x")
    with pytest.raises(ScanToCADError, match="is a file"):
        jobs.generate_training_data(str(tmp_path / "file"), classes="Robot", count=1)


def test_a_worker_that_cannot_start_is_an_error_not_a_hang(tmp_path):
    import threading

    result = {}

    def go():
        try:
            datagen.generate_dataset("Robot", 2, str(tmp_path / "w"), n_points=64, workers=2,
                                     evaluate_factory="scan_to_cad.no_such_module:Evaluator")
        except Exception as exc:  # noqa: BLE001
            result["error"] = exc

    t = threading.Thread(target=go, daemon=True)
    t.start()
    t.join(120)
    assert not t.is_alive(), "generate_dataset hangs when its workers cannot start"
    assert isinstance(result.get("error"), ScanToCADError)
    assert "could not start" in str(result["error"]) and "no_such_module" in str(result["error"])
    assert jobs.workers_can_start()  # here (the bpy module, package on sys.path) they can


# ------------------------------------------------------------------ variation, sensor realism, camera frames
# Shard hashes of _GOLDEN made by the generator before the realism options existed (HEAD e8ee896):
# with the options off, a data set's bytes are those. (A change of the templates or of the
# registry changes them too: then regenerate them at the commit before the change.)
_GOLDEN = dict(classes="Chair_1,Table_2,Robot", count=2, seed=7, mode="mixed", n_points=256, shard_size=4)
_GOLDEN_SHARDS = {"shard_00000.npz": "63d3bfa8a17685535c6073f05adf05e65aa442de763dcd9439bc54d6d9e8326e",
                  "shard_00001.npz": "7e6e94daa6765af2a5f1006759e408f46de4a94e5966e0b5edd5b5377aef7d6f"}
REAL = dict(classes="Chair_1,Table_2", count=3, seed=5, mode="mixed", n_points=512, shard_size=4,
            variation=0.3, realism=scanner.REALISM)


def test_options_off_leave_the_bytes_as_they_were(tmp_path):
    import hashlib

    jobs.generate_training_data(str(tmp_path / "a"), workers=1, **_GOLDEN)
    jobs.generate_training_data(str(tmp_path / "b"), workers=1, variation=0.0, realism=(), coords="template",
                                **_GOLDEN)
    a = _files(tmp_path / "a")
    assert a == _files(tmp_path / "b")
    assert {k: hashlib.sha256(v).hexdigest() for k, v in a.items() if k.startswith("shard_")} == _GOLDEN_SHARDS
    settings = json.loads(a["manifest.json"])["settings"]
    assert settings == {"count_per_class": 2, "mode": "mixed", "n_points": 256, "seed": 7, "sensor": "kinect",
                        "shard_size": 4}


def test_options_same_seed_same_bytes_and_labels_of_the_template(tmp_path):
    jobs.generate_training_data(str(tmp_path / "one"), workers=1, **REAL)
    jobs.generate_training_data(str(tmp_path / "two"), workers=2, **REAL)
    first = _files(tmp_path / "one")
    assert first == _files(tmp_path / "two")  # the options reach the spawned workers
    manifest, arr = _load_all(tmp_path / "one")
    assert manifest["settings"]["variation"] == 0.3 and manifest["settings"]["realism"] == list(scanner.REALISM)
    assert 0 < arr["varied"].sum() < len(arr["varied"])
    jobs.generate_training_data(str(tmp_path / "plain"), workers=1, **dict(REAL, variation=0.0, realism=()))
    _, plain = _load_all(tmp_path / "plain")
    # the label is the template's: same classes and parameters as the unvaried set, other clouds
    assert np.array_equal(plain["params"], arr["params"], equal_nan=True)
    assert np.array_equal(plain["class_index"], arr["class_index"])
    assert not np.array_equal(plain["points"][arr["varied"]], arr["points"][arr["varied"]])


def _box_mesh(lo, hi):
    from scan_to_cad.addon.variation import _box

    return _box(lo, hi)


def test_kinect_quantisation_puts_every_depth_on_a_disparity_step():
    V, F = _box_mesh([-0.3, -0.3, 0.0], [0.3, 0.3, 0.8])
    pose = scanner.look_at([0.0, -2.5, 1.2], [0.0, 0.0, 0.4])
    pts, info = scanner.scan_frames(V, F, pose[None], "kinect", np.random.default_rng(0), realism=("quantise",))
    z = scanner.to_camera(pts[~info["outlier"]], pose)[:, 2]
    disparity = scanner._KINECT_BF / z / scanner._KINECT_DISPARITY_STEP
    assert np.abs(disparity - np.round(disparity)).max() < 1e-6
    raw, info0 = scanner.scan_frames(V, F, pose[None], "kinect", np.random.default_rng(0), realism=())
    z0 = scanner.to_camera(raw[~info0["outlier"]], pose)[:, 2]
    d0 = scanner._KINECT_BF / z0 / scanner._KINECT_DISPARITY_STEP
    assert np.abs(d0 - np.round(d0)).mean() > 0.2  # without it, depths fall anywhere


def test_flying_pixels_lie_between_an_edge_and_the_floor_behind():
    V, F = _box_mesh([-0.3, -0.3, 0.0], [0.3, 0.3, 0.8])
    pose = scanner.look_at([0.0, -2.5, 1.2], [0.0, 0.0, 0.4])
    pts, info = scanner.scan_frames(V, F, pose[None], "kinect", np.random.default_rng(1), realism=("flying",))
    inside = (np.abs(pts[:, 0]) <= 0.32) & (np.abs(pts[:, 1]) <= 0.32) & (pts[:, 2] <= 0.82)
    assert (~inside & ~info["outlier"]).mean() < 0.01  # the real hits are on the box
    _, plain = scanner.scan_frames(V, F, pose[None], "kinect", np.random.default_rng(1), realism=())
    n_scattered = int(plain["outlier"].sum())  # 0.5% scattered outliers, with or without flying pixels
    assert int(info["outlier"].sum()) > 3 * n_scattered > 0
    # they end at the floor behind: below it only scattered ones (10% of those fall under -5 cm)
    assert (pts[:, 2] < -0.05).sum() < 0.25 * n_scattered


def test_dark_parts_lose_hits_with_range():
    V, F = _box_mesh([-0.3, -0.3, 0.0], [0.3, 0.3, 0.8])
    dark = np.ones(len(F), np.int8)
    counts = []
    for dist in (1.2, 3.0):
        pose = scanner.look_at([0.0, -dist, 0.4], [0.0, 0.0, 0.4])
        n = [int((~scanner.scan_frames(V, F, pose[None], "kinect", np.random.default_rng(2), realism=r,
                                        materials=dark)[1]["outlier"]).sum()) for r in ((), ("dropout",))]
        counts.append(n[1] / n[0])
    assert 0.6 < counts[0] < 0.85 and 0.1 < counts[1] < 0.35, counts  # 0.3 z - 0.1: 26% and 80% lost
    mats = scanner.part_materials(*_box_mesh([0, 0, 0], [1, 1, 1]), np.random.default_rng(0))
    assert mats.shape == (12,) and len(set(mats.tolist())) == 1  # one part, one material


def test_camera_frames_are_in_the_camera_axes_and_level_back(ev, tmp_path):
    jobs.generate_training_data(str(tmp_path / "cam"), classes="Chair_1", count=3, seed=3, mode="as-scanned",
                                n_points=512, workers=1, realism=("quantise",), coords="camera")
    _, arr = _load_all(tmp_path / "cam")
    cls = REG.get("Chair_1")
    for j in range(3):
        pose = arr["sensor_poses"][j, 0].astype(np.float64)
        assert np.isnan(arr["sensor_poses"][j, 1]).all()  # a single frame
        cam = arr["points"][j].astype(np.float64)
        assert np.median(cam[:, 2]) > 1.0  # in front of the camera, z forward
        world = cam @ pose[:3, :3].T + pose[:3, 3]
        V, F = ev(cls.name, arr["params"][j, :len(cls.params)])
        d = _distance(V, F, world)
        assert np.median(d) < 0.02 and world[:, 2].min() > -0.1


def test_fused_mode_gives_the_smooth_vertices_of_a_fused_mesh(ev, tmp_path):
    s = datagen.make_object_sample(REG.get("Table_2"), ev, 11, mode="fused", n_points=1024)
    assert s["as_scanned"] and s["sensor_poses"].shape == (3, 4, 4) and s["n_hits"] > 500
    V, F = ev("Table_2", s["params"])
    d = _distance(V, F, s["points"])
    assert np.median(d) < 0.01 and np.quantile(d, 0.95) < 0.03  # within a voxel or two of the surface


def test_operator_forwards_the_realism_options(tmp_path, registered_addon):
    kw = dict(classes="Chair_2", count=2, seed=4, mode="as-scanned", shard_size=4)
    r = bpy.ops.scan_to_cad.generate_training_data(directory=str(tmp_path / "op"), points=256, variation=1.0,
                                                   realism={"quantise", "dropout"}, coords="camera", **kw)
    assert r == {"FINISHED"}
    jobs.generate_training_data(str(tmp_path / "job"), n_points=256, variation=1.0, realism=("dropout", "quantise"),
                                coords="camera", **kw)
    assert _files(tmp_path / "op") == _files(tmp_path / "job")
    settings = json.loads(_files(tmp_path / "op")["manifest.json"])["settings"]
    assert settings["realism"] == ["quantise", "dropout"] and settings["coords"] == "camera"
    with pytest.raises(RuntimeError, match="need a depth camera"):
        bpy.ops.scan_to_cad.generate_training_data(directory=str(tmp_path / "laser"), points=256, sensor="laser",
                                                   realism={"flying"}, **kw)
    assert not (tmp_path / "laser").exists() or not os.listdir(tmp_path / "laser")
