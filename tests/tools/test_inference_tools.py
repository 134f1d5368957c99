"""tools/ab_inference.py (a paired comparison against another revision) and
tools/bench_subsets.py (copies against disjoint subsets) on small runs."""
from __future__ import annotations

import os

import pytest

from scan_to_cad.addon.inference import ONNX_DIR


@pytest.mark.slow
def test_paired_speed_comparison_against_a_revision_runs_both_and_cleans_up(capsys):
    """tools.ab_inference: the base revision in a temporary worktree, imported beside this
    checkout; HEAD against the checkout gives the same outputs, and the worktree is gone after."""
    import subprocess

    from scan_to_cad.tools import ab_inference

    repo = ab_inference.REPO
    if subprocess.run(["git", "-C", repo, "rev-parse", "HEAD"], capture_output=True).returncode != 0:
        pytest.skip("not a git checkout")
    before = subprocess.run(["git", "-C", repo, "worktree", "list"], capture_output=True, text=True).stdout
    assert ab_inference.main(["--base", "HEAD", "--model", "robot", "--calls", "4"]) == 0
    out = capsys.readouterr().out
    assert out.count("block pairs") == 2 and "DIFFERENT" not in out and "outputs the same" in out
    after = subprocess.run(["git", "-C", repo, "worktree", "list"], capture_output=True, text=True).stdout
    assert after == before
    with pytest.raises(SystemExit):
        ab_inference.main(["--base", "no-such-revision"])


@pytest.mark.slow
def test_subset_benchmark_compares_the_two_readings_on_fresh_dense_clouds(capsys):
    if not os.path.exists(os.path.join(ONNX_DIR, "robot.onnx")):
        pytest.skip("no shipped models")
    from scan_to_cad.tools import bench_subsets

    assert bench_subsets.main(["--isolated", "1", "--room-clusters", "0", "--pipeline-rooms", "0",
                               "--robot-rooms", "0"]) == 0
    out = capsys.readouterr().out
    assert out.count("copies, 4096 points") == 3 and out.count("subsets, 8192 points") == 3
    assert "A1-A4 mean abs error" in out
