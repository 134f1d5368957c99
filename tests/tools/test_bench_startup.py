"""tools/bench_startup.py: the real command timed to its first stage line, the import profile
before it, and the copy of this tree a paired run starts from."""
from __future__ import annotations

import os

from scan_to_cad.tools import bench_startup as bench


def test_the_first_stage_is_timed_and_the_imports_before_it_name_bpy(tmp_path):
    wall, before, cpu = bench.first_stage_seconds(str(tmp_path / "x.blend"))
    assert 0 < cpu and 0 < wall < 300
    assert not any(line.startswith("[") for line in before)  # stopped at the first stage line
    total, top = bench.import_profile(str(tmp_path))
    names = [n for _, n in top]
    assert "bpy" in names and total >= max(s for s, _ in top) > 0
    assert not (tmp_path / "x.blend").exists()  # stopped before anything was written


def test_the_tree_copy_holds_the_working_files_and_not_the_ignored_ones(tmp_path):
    top = bench.tree_copy(str(tmp_path))
    pkg = os.path.join(top, "scan_to_cad")
    with open(os.path.join(pkg, "tools", "bench_startup.py"), encoding="utf-8") as fh, \
            open(bench.__file__, encoding="utf-8") as here:
        assert fh.read() == here.read()
    assert os.path.isfile(os.path.join(pkg, "onnx", "furniture.onnx"))
    assert not os.path.exists(os.path.join(pkg, ".venv"))
