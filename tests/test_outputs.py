"""Outputs checked before the work and replaced together (addon/outputs.py), the CLI's use of
them, and one line with exit 130 / 143 at SIGINT / SIGTERM (addon/interrupts.py)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from scan_to_cad.addon.errors import ScanToCADError
from scan_to_cad.addon.outputs import OutputSet, remove_stale_temps

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROOM = os.path.join(REPO_ROOT, "samples", "room.ply")


def _names(folder) -> list[str]:
    return sorted(os.listdir(folder))


def test_commit_replaces_all_outputs_together(tmp_path):
    (tmp_path / "a.json").write_text("old a")
    (tmp_path / "b.txt").write_text("old b")
    with OutputSet() as out:
        a = out.add(str(tmp_path / "a.json"), ".json", "report")
        b = out.add(str(tmp_path / "b.txt"), ".txt", "notes")
        out.write_text(a, "new a")
        out.write_text(b, "new b")
        assert (tmp_path / "a.json").read_text() == "old a"  # nothing replaced before commit
        assert sorted(out.commit()) == sorted([a, b])
    assert (tmp_path / "a.json").read_text() == "new a" and (tmp_path / "b.txt").read_text() == "new b"
    assert _names(tmp_path) == ["a.json", "b.txt"]


def test_a_failed_run_leaves_the_previous_files_and_no_temporary_file(tmp_path):
    (tmp_path / "a.json").write_text("old a")
    with pytest.raises(RuntimeError):
        with OutputSet() as out:
            a = out.add(str(tmp_path / "a.json"), ".json", "report")
            out.write_text(a, "half")
            raise RuntimeError("the work failed")
    assert (tmp_path / "a.json").read_text() == "old a"
    assert _names(tmp_path) == ["a.json"]


def test_an_unwritten_output_replaces_nothing(tmp_path):
    (tmp_path / "a.json").write_text("old a")
    with OutputSet() as out:
        a = out.add(str(tmp_path / "a.json"), ".json", "report")
        b = out.add(str(tmp_path / "b.json"), ".json", "other")
        out.write_text(a, "new a")
        with pytest.raises(ScanToCADError, match="not written"):
            out.commit()
    assert (tmp_path / "a.json").read_text() == "old a" and _names(tmp_path) == ["a.json"]
    assert b.endswith("b.json")


def test_omit_removes_an_older_output(tmp_path):
    (tmp_path / "a.glb").write_bytes(b"old")
    with OutputSet() as out:
        out.omit(out.add(str(tmp_path / "a.glb"), ".glb", "glTF output"))
        out.commit()
    assert _names(tmp_path) == []


@pytest.mark.parametrize("case", ["folder", "input", "link to input", "twice", "extension", "fifo", "nul", "empty"])
def test_bad_output_paths_are_refused_before_any_work(tmp_path, case):
    scan = tmp_path / "scan.ply"
    scan.write_bytes(b"scan bytes")
    out = OutputSet(inputs=[str(scan)])
    if case == "folder":
        (tmp_path / "d.json").mkdir()
        path, match = tmp_path / "d.json", "is a folder"
    elif case == "input":
        path, match = tmp_path / "scan.ply", "is the input"
        out = OutputSet(inputs=[str(scan)])
        with pytest.raises(ScanToCADError, match=match):
            out.add(str(path), ".ply", "copy")
        return
    elif case == "link to input":
        (tmp_path / "x.json").symlink_to(scan)
        path, match = tmp_path / "x.json", "is the input"
    elif case == "twice":
        out.add(str(tmp_path / "x.json"), ".json", "report")
        path, match = tmp_path / "sub" / ".." / "x.json", "also another output"
    elif case == "extension":
        path, match = tmp_path / "x.obj", "must be a .json file"
    elif case == "fifo":
        os.mkfifo(tmp_path / "f.json")
        path, match = tmp_path / "f.json", "not a regular file"
    elif case == "nul":
        path, match = "x\0.json", "NUL"
    else:
        path, match = "", "empty"
    with pytest.raises(ScanToCADError, match=match):
        out.add(str(path), ".json", "report")
    assert scan.read_bytes() == b"scan bytes"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_an_unwritable_folder_is_refused(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        with pytest.raises(ScanToCADError, match="Cannot write"):
            OutputSet().add(str(ro / "a.json"), ".json", "report")
    finally:
        ro.chmod(0o700)


def test_a_killed_runs_temporary_file_is_removed_by_the_next_run(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".a.json.s2c-{dead.pid}-0123abcd.json"
    stale.write_text("half")
    mine = tmp_path / f".a.json.s2c-{os.getpid()}-0123abcd.json"
    mine.write_text("in flight")
    assert remove_stale_temps(str(tmp_path / "a.json")) == 1
    assert _names(tmp_path) == [mine.name]


def test_folders_made_for_a_failed_run_are_removed(tmp_path):
    with OutputSet() as out:
        out.add(str(tmp_path / "new" / "deeper" / "a.json"), ".json", "report")
    assert _names(tmp_path) == []


# ---------------------------------------------------------------- the command line

def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "scan_to_cad", *args], capture_output=True, text=True,
                          cwd=REPO_ROOT, timeout=300, **kw)


def _previous(tmp_path) -> dict:
    files = {n: f"previous {n}".encode() for n in ("o.blend", "o.glb", "o.json", "o.png")}
    for n, b in files.items():
        (tmp_path / n).write_bytes(b)
    return files


def _unchanged(tmp_path, files) -> bool:
    return all((tmp_path / n).read_bytes() == b for n, b in files.items()) and _names(tmp_path) == sorted(files)


@pytest.mark.parametrize("extra,match", [
    (["--render-size", "960", "0"], "preview size"),
    (["--radius", "0"], "point radius"),
    (["--deviation-range", "nan"], "deviation colour range"),
    (["--setting", "ransac_iterations=1000000000000"], "ransac_iterations"),
    (["--setting", "compare_points=0"], "compare_points"),
])
def test_cli_bad_options_change_no_output(tmp_path, extra, match):
    files = _previous(tmp_path)
    o = lambda n: str(tmp_path / n)  # noqa: E731
    r = _cli("reconstruct", ROOM, "-o", o("o.blend"), "--glb", o("o.glb"), "--report", o("o.json"),
             "--render", o("o.png"), *extra)
    assert r.returncode == 2 and match in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert r.stderr.strip().count("\n") == 0
    assert _unchanged(tmp_path, files)


def test_cli_output_linked_to_the_input_is_refused(tmp_path):
    scan = tmp_path / "scan.ply"
    scan.write_bytes(open(os.path.join(REPO_ROOT, "samples", "sample_scan.ply"), "rb").read())
    before = scan.read_bytes()
    (tmp_path / "x.glb").symlink_to(scan)
    r = _cli("reconstruct", str(scan), "-o", str(tmp_path / "x.blend"), "--glb", str(tmp_path / "x.glb"))
    assert r.returncode == 2 and "is the input" in r.stderr, r.stderr[-2000:]
    assert scan.read_bytes() == before and not (tmp_path / "x.blend").exists()


def test_cli_unwritable_report_fails_before_the_blend_is_replaced(tmp_path):
    files = _previous(tmp_path)
    (tmp_path / "blocker").write_text("a file where a folder would be")
    r = _cli("reconstruct", ROOM, "-o", str(tmp_path / "o.blend"), "--report", str(tmp_path / "blocker" / "r.json"))
    assert r.returncode == 2 and "Cannot create the folder" in r.stderr, r.stderr[-2000:]
    assert all((tmp_path / n).read_bytes() == b for n, b in files.items())


def test_cli_imports_a_file_whose_name_is_not_utf8(tmp_path):
    name = os.fsdecode(b"sc\xffan.ply")
    src = os.path.join(REPO_ROOT, "samples", "sample_scan.ply")
    with open(src, "rb") as a, open(os.path.join(os.fsencode(str(tmp_path)), os.fsencode(name)), "wb") as b:
        b.write(a.read())
    r = _cli("import", os.path.join(str(tmp_path), name), "-o", str(tmp_path / "o.blend"), errors="replace")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "Imported 30000 points" in r.stdout and (tmp_path / "o.blend").is_file()


@pytest.mark.parametrize("sig,code,moment", [(signal.SIGINT, 130, "start-up"), (signal.SIGTERM, 143, "Clustering")])
def test_cli_signal_gives_one_line_and_keeps_the_previous_outputs(tmp_path, sig, code, moment):
    """During Blender's start-up (0.3 s in) or once the reconstruction has begun (its
    "Clustering" progress line)."""
    files = _previous(tmp_path)
    o = lambda n: str(tmp_path / n)  # noqa: E731
    p = subprocess.Popen([sys.executable, "-m", "scan_to_cad", "reconstruct", ROOM, "-o", o("o.blend"), "--glb",
                          o("o.glb"), "--report", o("o.json"), "--render", o("o.png"), "--render-size", "64", "48"],
                         cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # as in a terminal
    if moment == "start-up":
        time.sleep(0.3)
    else:
        for line in p.stdout:
            if moment in line:
                break
    assert p.poll() is None, "the run ended before the signal"
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    assert p.returncode == code, err[-2000:]
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert lines and lines[-1].startswith("error: ") and "Traceback" not in err, err[-2000:]
    assert _unchanged(tmp_path, files)
