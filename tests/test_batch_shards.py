"""generate and rooms over the batch engines (batch/shards.py): the same bytes from one worker in
this process, from local worker processes and from a local Ray of 2 CPUs (ray.init(address="local",
num_cpus=2), as batch/engines.py starts it); rooms --resume keeps the whole rooms and makes the
rest; an interrupted run leaves only whole rooms and no temporary file. Every run is the real
command in a subprocess (its exit status, its signals)."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROOM_ARGS = ("--seed", "100000", "--objects", "2", "--sensors", "1", "--max-points", "100000")
GENERATE_ARGS = ("--classes", "Chair_1,Table_1", "--count", "5", "--points", "256", "--shard-size", "3",
                 "--seed", "7", "--mode", "mixed")


def _cli(*args, timeout=240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "scan_to_cad", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO_ROOT)


def _files(folder) -> dict[str, bytes]:
    """Every data file of a rooms or data set folder, by name (the local workers' logs left out)."""
    return {f: open(os.path.join(folder, f), "rb").read() for f in sorted(os.listdir(folder))
            if os.path.isfile(os.path.join(folder, f))}


def _temporaries(folder) -> list[str]:
    return [os.path.join(r, f) for r, _d, fs in os.walk(folder) for f in fs if ".s2c-" in f or f.endswith(".tmp")]


@pytest.fixture(scope="module")
def local_rooms(tmp_path_factory):
    """3 rooms made by one worker in the command's own process (the engine-less path)."""
    out = tmp_path_factory.mktemp("rooms") / "one"
    r = _cli("rooms", "--count", "3", "--out", out, *ROOM_ARGS)
    assert r.returncode == 0, r.stderr
    files = _files(out)
    assert sorted(files) == sorted([f"room_{s}{e}" for s in (100000, 100001, 100002)
                                    for e in (".json", ".labels.npy", ".ply")] + ["rooms.json"])
    return out, files


@pytest.mark.slow
def test_rooms_on_ray_have_the_bytes_of_one_worker(local_rooms, tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    r = _cli("rooms", "--count", "3", "--out", out, *ROOM_ARGS, "--engine", "ray", "--workers", "2")
    assert r.returncode == 0, r.stderr
    assert _files(out) == local_rooms[1]
    assert not _temporaries(out)
    assert "written" in r.stdout  # the progress lines of rooms finished on the actors


@pytest.mark.slow
def test_generate_on_ray_has_the_bytes_of_one_worker(tmp_path):
    pytest.importorskip("ray")
    one, ray = tmp_path / "one", tmp_path / "ray"
    r1 = _cli("generate", *GENERATE_ARGS, "--out", one, "--workers", "1")
    assert r1.returncode == 0, r1.stderr
    r2 = _cli("generate", *GENERATE_ARGS, "--out", ray, "--workers", "2", "--engine", "ray")
    assert r2.returncode == 0, r2.stderr
    files = _files(one)
    assert sorted(files) == ["manifest.json"] + [f"shard_{k:05d}.npz" for k in range(4)]  # 10 samples, 3 a shard
    assert _files(ray) == files
    assert "with 2 Ray workers" in r2.stdout


@pytest.mark.slow
def test_rooms_on_local_workers_resume_and_interrupt(local_rooms, tmp_path):
    """2 local worker processes give the same bytes; a room whose PLY was cut short, one with a file
    missing and a stale temporary file are made again by --resume, a whole room is kept as it stands
    (same inode and time); SIGTERM mid-run leaves only whole rooms and no temporary file."""
    out = tmp_path / "workers"
    r = _cli("rooms", "--count", "3", "--out", out, *ROOM_ARGS, "--workers", "2")
    assert r.returncode == 0, r.stderr
    assert _files(out) == local_rooms[1]
    assert sorted(os.listdir(out / "logs")) == ["worker-0.log", "worker-1.log"]
    kept = os.stat(out / "room_100001.ply")
    with open(out / "room_100000.ply", "r+b") as fh:
        fh.truncate(os.path.getsize(out / "room_100000.ply") - 15)  # one point short: not whole
    os.remove(out / "room_100002.labels.npy")
    (out / ".room_100002.ply.s2c-999999-0123abcd.ply").write_bytes(b"half")  # a killed run's (pid gone)
    r = _cli("rooms", "--count", "3", "--out", out, *ROOM_ARGS, "--resume")
    assert r.returncode == 0, r.stderr
    assert "Resuming: 1 room(s) kept, 2 to make" in r.stdout
    again = os.stat(out / "room_100001.ply")
    assert (again.st_ino, again.st_mtime_ns) == (kept.st_ino, kept.st_mtime_ns)
    assert _files(out) == local_rooms[1]
    assert not _temporaries(out)

    # other arguments: no room stands whole "with these arguments", all are made again
    r = _cli("rooms", "--count", "1", "--out", out, *ROOM_ARGS[:-1], "120000", "--resume")
    assert r.returncode == 0, r.stderr
    assert "Resuming" not in r.stdout and os.path.getsize(out / "room_100000.labels.npy") == 128 + 4 * 120000

    stopped = tmp_path / "stopped"
    p = subprocess.Popen([sys.executable, "-m", "scan_to_cad", "rooms", "--count", "6", "--out", str(stopped),
                          "--seed", "100000", "--objects", "2", "--max-points", "150000", "--workers", "2"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO_ROOT)
    for line in p.stdout:
        if "written" in line:
            p.send_signal(signal.SIGTERM)
            break
    _rest, err = p.communicate(timeout=120)
    assert p.returncode == 143, err
    assert err.strip().splitlines()[-1] == "error: terminated (SIGTERM)"
    assert not _temporaries(stopped)
    from scan_to_cad.addon import rooms

    names = [f for f in os.listdir(stopped) if f.startswith("room_")]
    seeds = sorted({int(f.split(".")[0][5:]) for f in names})
    assert seeds and len(names) == 3 * len(seeds) and len(seeds) < 6  # whole rooms only, and not all of them
    for s in seeds:
        room = rooms.load_room(str(stopped / f"room_{s}.json"))
        assert room.n_points == len(room.labels) <= 150000 and room.seed == s


def test_room_done_refuses_what_is_not_whole(local_rooms, tmp_path):
    from scan_to_cad.addon.rooms.files import room_done

    out = tmp_path / "r"
    shutil.copytree(local_rooms[0], out)
    kw = dict(classes="furniture", n_instances=2, n_sensors=1, sensor="kinect", max_points=100000)
    assert room_done(str(out), 100000, **kw)
    assert not room_done(str(out), 100000, **{**kw, "n_instances": 3})
    assert not room_done(str(out), 100000, **{**kw, "sensor": "laser"})
    assert not room_done(str(out), 100003, **kw)
    np.save(out / "room_100001.labels.npy", np.zeros(5, "<i4"))
    assert not room_done(str(out), 100001, **kw)
    (out / "room_100002.json").write_text("{")
    assert not room_done(str(out), 100002, **kw)


def test_engine_usage_errors_exit_2_with_one_line(tmp_path):
    for args, message in ((("rooms", "--out", tmp_path / "r", "--address", "auto"), "--address needs --engine ray"),
                          (("generate", "--count", "1", "--out", tmp_path / "g", "--engine", "spark"),
                           "--engine must be local or ray"),
                          (("rooms", "--out", tmp_path / "r", "--workers", "0"), "--workers must be at least 1")):
        r = _cli(*args, timeout=60)
        assert r.returncode == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], (args, r.stderr)
    assert not (tmp_path / "r").exists() and not (tmp_path / "g").exists()
    # Ray and the batch package stay out of the add-on's modules (the extension bundles neither)
    code = ("import sys, scan_to_cad.cli, scan_to_cad.addon.datagen, scan_to_cad.addon.rooms, "
            "scan_to_cad.operators.jobs; print(sorted(m for m in sys.modules if m == 'ray' or "
            "m.startswith('scan_to_cad.batch')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO_ROOT, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stderr
