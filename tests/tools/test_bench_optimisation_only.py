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
    text, detail = results.read_text(), (tmp_path / "results_detail.md").read_text()
    assert text.count(f"<!-- {bench.SECTION}:start -->") == 1 and "| **all** | optimisation only x1 |" in text
    assert "| Table_6 | network + refinement" in detail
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


def _row(reg, name: str, net_s: float, opt_s: float) -> dict:
    """One cloud's fits as collect() records them (network first), at the class's defaults."""
    params = [float(v) for v in reg.get(name).defaults]

    def fit(method, wall, dev):
        return {"method": method, "class_name": name, "params": params, "wall_s": wall, "cpu_s": wall / 2,
                "evaluations": 30, "budget_used": 20, "budget": 80, "mean_dev": dev, "refined": True, "gave_up": False}

    return {"class": name, "index": 0, "seed": 777000, "truth": params, "points": 2048, "kept": 2000,
            "fits": [fit(bench.NETWORK, net_s, 0.004), fit(bench.ALONE, net_s / 4, 0.006),
                     fit("optimisation only x1", opt_s, 0.005)]}


def test_markdown_puts_the_overall_rows_in_results_and_the_classes_in_the_detail(tmp_path):
    reg = bench.load_registry()
    header = {"date": "2026-12-21 20:26 UTC", "machine": "test machine", "commit": "HEAD abc", "load_before": "1.0",
              "load_after": "1.1", "speed_before": "speed probe 90 ms", "speed_after": "speed probe 91 ms",
              "minutes": 1.5, "seed": 777000, "per_class": 1, "source": ", made here", "argv": ["--per-class", "1"]}
    path = tmp_path / "results.md"
    for opt_s in (3.0, 50.0):  # a rerun replaces both sections
        rows = [_row(reg, "Table_3", 1.0, opt_s), _row(reg, "Table_6", 1.0, opt_s)]
        bench.write_markdown(bench.summary(rows, reg), rows, header, str(path))
    text, detail = path.read_text(), (tmp_path / "results_detail.md").read_text()
    for page in (text, detail):
        assert page.count(f"<!-- {bench.SECTION}:start -->") == 1 and "| 3.0x" not in page
    assert "| network + refinement >= 20x faster than optimisation only x1 at no worse mean deviation | " \
           "50.0x faster" in text and "**met**" in text
    assert "| **all** | optimisation only x1 | 2 | 100.00 |" in text and "| **all** | optimisation only x1 |" in detail
    assert "| Table_6 | network + refinement" in detail and "| Table_6 |" not in text
    assert "Per cloud, side by side" in detail and "Per cloud, side by side" not in text
    assert "(results_detail.md#network--refinement-against-optimisation-only-fitting-per-class-issue-28)" in text
