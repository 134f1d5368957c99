"""tools/bench_optimisation_only.py: network + refinement beside optimisation-only fitting on
two test-set clouds (Blender's templates, the shipped model), its table and its section."""
from __future__ import annotations

import json
import math

import bpy  # noqa: F401 (a Blender test: the templates are evaluated in Blender)

from scan_to_cad.tools import bench_optimisation_only as bench


def test_both_methods_fit_each_cloud_and_the_table_and_section_are_written(tmp_path, capsys):
    saved, results = tmp_path / "run.json", tmp_path / "results.md"
    assert bench.main(["--per-class", "1", "--classes", "Table_3,Table_6", "--factors", "1", "--starts", "1", "2",
                       "--json", str(saved), "--markdown", "--results", str(results)]) == 0
    run = json.loads(saved.read_text())
    rows = run["rows"]
    assert [r["class"] for r in rows] == ["Table_3", "Table_6"]
    for r in rows:
        net, alone, opt, two = r["fits"]
        assert (net["method"], alone["method"], opt["method"]) == (bench.NETWORK, bench.ALONE, "optimisation only x1")
        assert opt["class_name"] == r["class"]  # the true class given
        assert alone["class_name"] == net["class_name"] and alone["wall_s"] < net["wall_s"]
        assert two["method"] == "optimisation only x1, 2 starts" and two["evaluations"] > opt["evaluations"]
        assert two["mean_dev"] <= opt["mean_dev"]  # its first start is opt's: the best of both is kept
        for f in (net, alone, opt, two):
            assert math.isfinite(f["mean_dev"]) and 0 < f["mean_dev"] < 0.05
            # refine_fit's count adds each start's deviation to the budget's evaluations
            assert f["wall_s"] > 0 and f["evaluations"] >= 1 and f["budget_used"] <= f["budget"] + 2
        assert opt["budget"] == net["budget"] == 80  # x1: the pipeline's furniture budget
        assert net["mean_dev"] <= alone["mean_dev"]  # the refinement keeps the better of start and result
        assert opt["evaluations"] > 1  # it did refine from the defaults
    out = capsys.readouterr().out
    assert "| **all** | optimisation only x1 |" in out and "target >= 20x" in out
    text = results.read_text()
    assert text.count(f"<!-- {bench.SECTION}:start -->") == 1 and "| Table_6 | network + refinement" in text
    # the saved run gives the same table without running again
    assert bench.main(["--from-json", str(saved)]) == 0
    again = capsys.readouterr().out
    assert "\n".join(bench.table(bench.summary(rows, bench.load_registry()))) in again


def test_bad_requests_get_one_clear_message(capsys):
    assert bench.main(["--seed", "5"]) == 2
    assert "777000" in capsys.readouterr().err
    assert bench.main(["--classes", "Robot"]) == 2
    assert "Only furniture classes" in capsys.readouterr().err
    assert bench.main(["--from-json", "/nonexistent/run.json"]) == 2
    assert "Cannot read the saved run" in capsys.readouterr().err
