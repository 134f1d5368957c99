"""tools/bench_import_modal.py on a small file: both paths run, give the same points, and the
figures it tables are there."""
from __future__ import annotations

import bpy  # noqa: F401  (a fresh scene per test)
import numpy as np

from scan_to_cad.addon.io_scan import write_ply


def test_the_benchmark_times_both_paths_on_the_same_points(tmp_path):
    from scan_to_cad.tools.bench_import_modal import case, positions

    rng = np.random.default_rng(0)
    path = str(tmp_path / "s.ply")
    write_ply(path, rng.uniform(0, 1, (3000, 3)), rng.uniform(0, 1, (3000, 3)))
    r = case("small", path, {"unit": "m", "up_axis": "auto", "voxel_size": 0.1})
    assert 0 < r["points"] < 3000 and r["steps"] >= 2
    assert r["sync_s"] > 0 and 0 < r["longest_s"] <= r["total_s"]
    assert set(positions(1000)) == {"co", "position"}
