"""tools/bench_batch.py's writer: the runs' table and the targets' line go to results.md, where
the time went to the detail page beside it, and a rerun replaces both sections."""
from __future__ import annotations

from scan_to_cad.tools import bench_batch


def _run(wall: float, workers: int, **extra) -> dict:
    """One measured run as measured()/batch_run() return it."""
    parts = {"startup": 2.1, "ready": 2.2, "scan_wall": 1.0, "scan_cpu": 1.3, "first_extra": 0.1, "idle": 0.05,
             "index": 0.1, "close": 0.05}
    return {"wall": wall, "workers": workers, "pipeline": wall * 0.8, "done": 20, "failed": 0, "rc": 0,
            "moment": "load 1.0", "after": "load 1.1", "cpu": wall * 1.2, "others": 0.1, "steal": 0.0,
            "cpus": 2 // workers, "parts": parts, "startup_cpu": [2.0], "memory_mb": 580, "objects": 24,
            "message": "", "schedules": "schedules: input order 12.5 s", **extra}


def test_report_splits_the_summary_and_the_detail_and_a_rerun_replaces_them(tmp_path):
    labels = {"separate": "20 separate `reconstruct` runs", "w1": "`batch --workers 1`",
              "w1t1": "`batch --workers 1 --cpus-per-worker 1`", "w2": "`batch --workers 2`"}
    path = str(tmp_path / "results.md")
    for w2 in (20.0, 15.0):  # a rerun replaces both sections
        res = {"separate": {**_run(80.0, 1), "parts": None}, "w1": _run(24.0, 1), "w1t1": _run(28.0, 1),
               "w2": _run(w2, 2, failed=1, rc=1, message="'broken.ply' is truncated")}
        printed, summary, detail = bench_batch.report(res, labels, 20, {"memory_mb": 560}, "test machine; now")
        bench_batch.update_with_detail("bench_batch", summary, detail, path)
    text, detail = open(path).read(), open(tmp_path / "results_detail.md").read()
    for page in (text, detail):
        assert page.count("<!-- bench_batch:start -->") == 1 and "| 20.0 |" not in page
    assert "2 workers / 1 worker throughput 1.60x (target >= 1.7" in text and "| `batch --workers 2` | 15.0 |" in text
    assert "worker start-up s" in detail and "worker start-up s" not in text
    assert "| `batch --workers 2` | 1 | 2.10 (2.20) |" in detail and "The table, from each batch's index.json" in detail
    assert "(results_detail.md#batch-where-the-time-went-issue-29)" in text
    assert summary.split("\n")[-1] not in printed and "worker start-up s" in printed  # the printout has all
