"""python -m scan_to_cad batch (batch/): the index and its rows, the outputs, --resume, a worker
killed mid-scan, SIGTERM then --resume, usage errors, and the Ray engine's reports equal to the
local engine's. Every batch runs as the real command in a subprocess (its exit status, its signals)."""
from __future__ import annotations

import csv
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from scan_to_cad.addon import io_scan

from helpers import read_report

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROOM = os.path.join(REPO_ROOT, "samples", "room.ply")
SAMPLE = os.path.join(REPO_ROOT, "samples", "sample_scan.ply")
CHAIR_AND_TABLE = (-0.22, -0.08, 0.7)  # a square of the bundled room: one chair, one table, floor (centre, half side m)
BROKEN_MESSAGE = "'broken.ply' is truncated: the header promises 30000 points but the file holds only 119."


def _batch(*args, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "scan_to_cad", "batch", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=REPO_ROOT)


def _crop(path, cx, cy, half) -> None:
    scan = io_scan.read_scan(ROOM)
    m = (np.abs(scan.points[:, 0] - cx) < half) & (np.abs(scan.points[:, 1] - cy) < half)
    io_scan.write_ply(str(path), scan.points[m] + scan.offset, colors=scan.colors[m])


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    """chairs.ply (a chair and a table: 2 objects), plain.ply (the sample scan: none found),
    broken.ply (truncated)."""
    d = tmp_path_factory.mktemp("scans")
    _crop(d / "chairs.ply", *CHAIR_AND_TABLE)
    shutil.copy(SAMPLE, d / "plain.ply")
    (d / "broken.ply").write_bytes(open(SAMPLE, "rb").read()[:2000])
    return d


def _index(out) -> dict:
    with open(os.path.join(out, "index.json"), encoding="utf-8") as fh:
        return json.load(fh)


def _rows(out) -> dict[str, dict]:
    return {r["name"]: r for r in _index(out)["scans"]}


def _temporaries(folder) -> list[str]:
    return [os.path.join(r, f) for r, _d, fs in os.walk(folder) for f in fs if ".s2c-" in f]


def _comparable(row: dict) -> dict:
    """A row without what differs from run to run (timings, which worker, attempts, its memory)."""
    return {k: v for k, v in row.items() if k not in ("seconds", "worker", "attempts", "peak_memory_mb")}


@pytest.fixture(scope="module")
def local_run(scans, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "out"
    return out, _batch(scans, "-o", out, "--workers", "2")


def test_local_batch_rows_outputs_and_exit_status(scans, local_run):
    out, r = local_run
    assert r.returncode == 1, r.stderr
    rows = _rows(out)
    assert sorted(rows) == ["broken", "chairs", "plain"]
    assert rows["broken"]["status"] == "failed" and rows["broken"]["message"] == BROKEN_MESSAGE
    assert rows["broken"]["outputs"] == {} and not os.path.exists(out / "broken")
    c, p = rows["chairs"], rows["plain"]
    assert c["status"] == p["status"] == "done"
    assert c["classes"] == {"Chair_2": 1, "Table_2": 1} and c["objects"] == 2
    assert p["objects"] == 0 and p["classes"] == {}
    assert len({c["worker"], p["worker"], rows["broken"]["worker"]}) == 2  # two workers served three scans
    for name, row in rows.items():
        size = os.path.getsize(scans / f"{name}.ply")
        assert row["size_bytes"] == size and len(row["sha256"]) == 64 and row["attempts"] == 1
    assert c["outputs"] == {"blend": "chairs/chairs.blend", "report": "chairs/chairs.json"}
    report = read_report(out / "chairs" / "chairs.json")
    assert sorted(o["class"] for o in report["objects"]) == ["Chair_2", "Table_2"]
    assert len(report["unidentified"]) == c["unidentified"]
    assert os.path.getsize(out / "chairs" / "chairs.blend") > 0
    with open(out / "index.csv", newline="") as fh:
        table = {row["name"]: row for row in csv.DictReader(fh)}
    assert table["chairs"]["classes"] == "Chair_2=1 Table_2=1" and table["broken"]["message"] == BROKEN_MESSAGE
    assert "chairs" in (out / "index.html").read_text() and _index(out)["counts"] == {"done": 2, "failed": 1,
                                                                                     "skipped": 0}
    assert re.search(r"\[\d/3\] failed broken", r.stdout) and "Batch of 3: 2 done, 1 failed" in r.stdout
    assert _temporaries(out) == []
    from scan_to_cad.batch.run import machine_cpus

    run = _index(out)["run"]  # where this run's time went
    assert run["workers"] == 2 and run["cpus_per_worker"] == max(1, machine_cpus() // 2)
    sec = run["seconds"]
    assert len(sec["worker_startup"]) == len(sec["worker_startup_cpu"]) == len(sec["workers_ready"]) == 2
    assert len(run["first_scans"]) == 2 and set(run["first_scans"]) <= set(rows)
    assert 0 < sec["index_writes"] < sec["until_last_scan"]
    assert all(0 < c["seconds"][k] for k in ("cpu", "total")) and float(table["chairs"]["seconds_cpu"]) > 0


def test_resume_keeps_the_done_scans_and_redoes_a_changed_one(scans, local_run, tmp_path):
    src, _ = local_run
    out = tmp_path / "out"
    shutil.copytree(src, out)
    inputs = tmp_path / "in"
    shutil.copytree(scans, inputs)
    before = _rows(src)
    plain = io_scan.read_scan(str(inputs / "plain.ply"))
    io_scan.write_ply(str(inputs / "plain.ply"), plain.points, colors=plain.colors, big_endian=True)  # new bytes
    r = _batch(inputs, "-o", out, "--resume", "--workers", "2")
    assert r.returncode == 1, r.stderr
    assert "Resuming: 1 scan(s) done before are kept, 2 to run" in r.stdout
    after = _rows(out)
    assert after["chairs"] == {**before["chairs"], "input": str(inputs / "chairs.ply")}  # kept: timings and all
    assert after["plain"]["sha256"] != before["plain"]["sha256"] and after["plain"]["status"] == "done"
    assert after["plain"]["worker"] != before["plain"]["worker"]
    assert after["broken"]["status"] == "failed"  # a failed scan is tried again
    from scan_to_cad.batch.run import BatchOptions, plan_batch

    same = plan_batch(BatchOptions([str(inputs)], str(out), resume=True))
    assert same.kept == 2 and [s.name for s in same.todo] == ["broken"]
    other = plan_batch(BatchOptions([str(inputs)], str(out), resume=True, settings={"seed": "1"}))
    assert other.kept == 0 and len(other.todo) == 3  # other settings: all redone
    (out / "plain" / "plain.blend").unlink()
    assert [s.name for s in plan_batch(BatchOptions([str(inputs)], str(out), resume=True)).todo] == ["broken", "plain"]


@pytest.mark.slow
def test_a_worker_killed_mid_scan_costs_only_a_retry(scans, tmp_path):
    out = tmp_path / "out"
    p = subprocess.Popen([sys.executable, "-m", "scan_to_cad", "batch", scans / "chairs.ply", scans / "plain.ply",
                          "-o", out, "--workers", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         cwd=REPO_ROOT)
    killed, deadline = None, time.monotonic() + 120
    while killed is None and time.monotonic() < deadline and p.poll() is None:
        for log in (out / "logs").glob("worker-*.log") if (out / "logs").is_dir() else ():
            m = re.search(r"\[worker (\d+)\] start chairs", log.read_text(errors="replace"))
            if m:
                killed = int(m.group(1))
                os.kill(killed, signal.SIGKILL)  # mid-scan: reading and reconstructing take seconds
                break
        time.sleep(0.05)
    stdout, stderr = p.communicate(timeout=300)
    assert killed is not None, stderr
    assert p.returncode == 0, stderr
    rows = _rows(out)
    assert rows["chairs"]["status"] == "done" and rows["chairs"]["attempts"] == 2
    assert rows["chairs"]["worker"] != killed and rows["chairs"]["classes"] == {"Chair_2": 1, "Table_2": 1}
    assert rows["plain"]["status"] == "done" and rows["plain"]["attempts"] == 1
    assert "after 1 retry" in stdout and _temporaries(out) == []


@pytest.mark.slow
def test_sigterm_keeps_a_consistent_index_and_resume_finishes_it(scans, local_run, tmp_path):
    out = tmp_path / "out"
    args = [scans / "plain.ply", scans / "chairs.ply", scans / "broken.ply"]
    p = subprocess.Popen([sys.executable, "-m", "scan_to_cad", "batch", *args, "-o", out, "--workers", "1"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO_ROOT)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and p.poll() is None:
        if (out / "index.json").exists() and _rows(out)["plain"]["status"] == "done":
            p.send_signal(signal.SIGTERM)  # chairs is being reconstructed now
            break
        time.sleep(0.05)
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 143, stderr
    assert "error: terminated (SIGTERM); the finished scans and the index" in stderr
    rows = _rows(out)
    assert rows["plain"]["status"] == "done" and rows["chairs"]["status"] == "skipped"
    assert not os.path.exists(out / "chairs" / "chairs.json") and _temporaries(out) == []
    plain_before = rows["plain"]
    r = _batch(*args, "-o", out, "--resume", "--workers", "1")
    assert r.returncode == 1 and "Resuming: 1 scan(s) done before are kept, 2 to run" in r.stdout
    rows = _rows(out)
    assert rows["plain"] == plain_before  # not redone
    whole = _rows(local_run[0])  # the uninterrupted batch of the same scans
    assert {k: _comparable(v) for k, v in rows.items()} == {k: _comparable(v) for k, v in whole.items()}


def test_usage_errors_exit_2_with_one_line(scans, tmp_path):
    cases = [((tmp_path / "missing.ply", "-o", tmp_path / "o"), "No such scan file or folder"),
             ((tmp_path / "*.nothing", "-o", tmp_path / "o"), "No scan matches"),
             ((scans, "-o", tmp_path / "o", "--address", "auto"), "--address needs --engine ray"),
             ((scans, "-o", tmp_path / "o", "--setting", "voxel_size=-1"), "voxel_size"),
             ((scans, "-o", tmp_path / "o", "--workers", "0"), "--workers must be at least 1")]
    for args, text in cases:
        r = _batch(*args, timeout=60)
        assert r.returncode == 2 and text in r.stderr and len(r.stderr.strip().splitlines()) == 1, (args, r.stderr)
    assert not os.path.exists(tmp_path / "o")
    r = subprocess.run([sys.executable, "-X", "importtime", "-m", "scan_to_cad", "batch", str(tmp_path / "missing.ply"),
                        "-o", str(tmp_path / "o")], capture_output=True, text=True, timeout=60, cwd=REPO_ROOT)
    imported = {line.rsplit("|", 1)[-1].strip() for line in r.stderr.splitlines() if "|" in line}
    assert r.returncode == 2 and "numpy" in imported  # the parent checks its arguments without these:
    assert not imported & {"bpy", "open3d", "onnxruntime", "ray"}
    (tmp_path / "empty").mkdir()
    r = _batch(tmp_path / "empty", "-o", tmp_path / "o", timeout=60)
    assert r.returncode == 2 and "No scans found" in r.stderr


def test_folders_globs_and_names(tmp_path):
    from scan_to_cad.batch.inputs import collect_paths, scan_names

    (tmp_path / "a" / "deep").mkdir(parents=True)
    (tmp_path / "b").mkdir()
    for rel in ("a/x.ply", "a/deep/y.pcd", "a/notes.md", "a/.hidden.ply", "b/x.ply", "b/z.xyz"):
        (tmp_path / rel).write_text("")
    found = collect_paths([str(tmp_path / "a"), str(tmp_path / "b" / "*.ply"), str(tmp_path / "a" / "x.ply")])
    assert [os.path.relpath(p, tmp_path) for p in found] == ["a/x.ply", "a/deep/y.pcd", "b/x.ply"]
    names = scan_names(found)
    assert names[1] == "y" and names[0] != names[2] and names[0].startswith("x-") and names[2].startswith("x-")


@pytest.mark.slow
def test_ray_engine_gives_the_reports_of_the_local_engine(scans, local_run):
    pytest.importorskip("ray")
    local_out, _ = local_run
    out = local_out.parent / "ray"
    r = _batch(scans, "-o", out, "--engine", "ray", "--workers", "2")  # a local Ray with 2 CPUs
    assert r.returncode == 1, r.stderr
    local, ray_rows = _rows(local_out), _rows(out)
    assert {k: _comparable(v) for k, v in ray_rows.items()} == {k: _comparable(v) for k, v in local.items()}
    for name in ("chairs", "plain"):
        a = read_report(local_out / name / f"{name}.json")
        b = read_report(out / name / f"{name}.json")
        assert [o["class"] for o in a["objects"]] == [o["class"] for o in b["objects"]]
        for oa, ob in zip(a["objects"], b["objects"]):
            assert oa["parameters"].keys() == ob["parameters"].keys()
            np.testing.assert_allclose([oa["parameters"][k] for k in oa["parameters"]],
                                       [ob["parameters"][k] for k in oa["parameters"]], atol=1e-6)
            np.testing.assert_allclose(oa["position"], ob["position"], atol=1e-6)
        assert len(a["unidentified"]) == len(b["unidentified"])


def test_default_cpus_share_this_machine_among_the_workers():
    from scan_to_cad.batch.run import BatchOptions, machine_cpus, worker_cpus

    cores = machine_cpus()
    assert worker_cpus(BatchOptions([], "o"), 1) == cores
    assert worker_cpus(BatchOptions([], "o"), cores) == 1 and worker_cpus(BatchOptions([], "o"), 4 * cores) == 1
    assert worker_cpus(BatchOptions([], "o", cpus_per_worker=3), 2) == 3
    assert worker_cpus(BatchOptions([], "o", engine="ray", address="auto"), None) == 1


WORKER_PROBE = """
import json, os, sys
from scan_to_cad.batch import worker
os.environ.update(worker.thread_env(1))
w = worker.Worker({"settings": {}, "unit": "m", "glb": False, "render": False, "render_size": [480, 360],
                   "model_files": None, "out_dir": sys.argv[1], "cpus": 1})
import bpy, open3d
from threadpoolctl import threadpool_info
print(json.dumps({"onnx": [m.session.get_session_options().intra_op_num_threads for m in w.models.values()],
                  "open3d": open3d.utility.get_max_threads(), "pools": [p["num_threads"] for p in threadpool_info()],
                  "session": bpy.app.tempdir, "pipeline": "scan_to_cad.addon.reconstruct.pipeline" in sys.modules}),
      flush=True)
worker._exit_now()
"""


@pytest.mark.slow
def test_a_worker_of_one_cpu_runs_one_thread_and_exits_without_leaving_its_session(tmp_path):
    r = subprocess.run([sys.executable, "-c", WORKER_PROBE, str(tmp_path)], capture_output=True, text=True,
                       timeout=300, cwd=REPO_ROOT)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["onnx"] and set(got["onnx"]) == {1} and got["open3d"] == 1 and set(got["pools"]) <= {1}
    assert got["pipeline"]  # loaded at start-up, not by the first scan
    assert os.path.basename(os.path.normpath(got["session"])).startswith("blender_")
    assert not os.path.exists(got["session"])  # _exit_now removed Blender's session folder


def test_a_local_worker_starts_a_session_of_its_own():
    """Linux's autogroup shares the CPU by session: workers in the command's session would share one share."""
    code = "import os; from scan_to_cad.batch import worker; worker._own_session(); print(os.getsid(0), os.getpid())"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=REPO_ROOT)
    sid, pid = map(int, r.stdout.split())
    assert r.returncode == 0 and sid == pid != os.getsid(0)
