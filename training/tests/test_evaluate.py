"""training.evaluate end to end on tiny models (a few training steps) and a tiny fresh
test set: results.md section between its markers (other sections untouched), the
evaluation written into the metadata, test-set cache reuse, seed rules."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from scan_to_cad.addon.inference import load_model
from scan_to_cad.training.results_doc import detail_path, update_with_detail
from scan_to_cad.training.results_doc import update_section as write_section

from training import evaluate, train
from training.data import layout_for, write_synthetic_dataset

FAST = ["--batch", "8", "--limit", "16", "--val-limit", "8", "--threads", "1", "--epochs", "1"]


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    out = {}
    for which, kind in (("furniture", "smanet"), ("furniture", "pointnet"), ("robot", "smanet")):
        d = str(root / f"data_{which}")
        if not os.path.exists(d):
            write_synthetic_dataset(d, layout_for(which), per_class=16 if which == "robot" else 2, seed=3,
                                    n_points=256)
        run = str(root / f"{which}_{kind}")
        assert train.main(["--data", d, "--val", d, "--model", kind, "--which", which, "--out", run,
                           "--n-points", "128", *FAST]) == 0
        out[f"{which}_{kind}"] = os.path.join(run, "last.pt")
    return out


def test_write_section_replaces_only_its_own(tmp_path):
    path = str(tmp_path / "r.md")
    write_section("a", "first A", path)
    write_section("b", "only B", path)
    write_section("a", "second A", path)
    text = open(path, encoding="utf-8").read()
    assert "second A" in text and "first A" not in text and "only B" in text
    assert text.count("<!-- a:start -->") == 1 and text.index("<!-- a:end -->") < text.index("<!-- b:start -->")


def test_update_with_detail_writes_each_page_and_replaces_on_a_rerun(tmp_path):
    path = str(tmp_path / "results.md")
    write_section("other", "keep me", path)
    assert update_with_detail("a", "summary 1", "detail 1", path) == (path, str(tmp_path / "results_detail.md"))
    update_with_detail("a", "summary 2", "detail 2", path)
    text, detail = open(path).read(), open(detail_path(path)).read()
    assert "keep me" in text and text.count("<!-- a:start -->") == 1 and detail.count("<!-- a:start -->") == 1
    assert "summary 2" in text and "summary 1" not in text and "detail" not in text
    assert "detail 2" in detail and "detail 1" not in detail and "summary" not in detail
    assert detail.startswith("# Results in detail")


def _measured(layout, er: float) -> dict:
    """A furniture evaluation as evaluate_onnx returns it: every class right, Er `er` everywhere."""
    per_class = {c.name: {"accuracy": 1.0, "n": 3, "Er_avg": {p.name: er for p in c.params},
                          "Ea_avg": {p.name: 2.5 for p in c.params}} for c in layout.classes}
    return {"accuracy": 0.995, "Erm": er, "Eam": 2.5, "speed": {"batch1_hz": 70.0, "batch16_hz": 80.0},
            "per_class": per_class, "confusion": (3 * np.eye(len(layout.names), dtype=int)).tolist(),
            "training": "1 epochs"}


def test_report_puts_targets_and_headline_in_results_and_per_parameter_tables_in_the_detail(tmp_path):
    layout = layout_for("furniture")
    sets = {"furniture": {"n": 30, "per_class": 3, "seed": 777000, "dir": "out/x", "checked": [], "absent": []}}
    robot = {"mae_deg": {"A1": 1.0, "A2": 1.5}, "p95_deg": {"A1": 2.0, "A2": 3.0}, "mean_mae_deg": 1.25,
             "speed": {"batch1_hz": 140.0, "batch16_hz": 150.0}}
    path = str(tmp_path / "results.md")
    for er in (0.0123, 0.0456):  # a rerun replaces both sections
        summary, detail = evaluate.report(None, ["--workers", "2"], sets, _measured(layout, er), None, robot,
                                          None, None, layout, 60.0)
        update_with_detail("evaluate", summary, detail, path)
    text, detail = open(path).read(), open(detail_path(path)).read()
    for page in (text, detail):
        assert page.count("<!-- evaluate:start -->") == 1 and "0.0123" not in page
    for needle in ("### Targets", "| furniture Erm <= 0.02 | 0.0456 | **missed** |", "| classification accuracy | 99.50% |",
                   "| mean absolute error (deg) | 1.00 | 1.50 | **1.25** |", "Speed: 140 Hz at batch 1",
                   "(results_detail.md#sma-net-evaluation-confusion-matrices-and-per-parameter-errors)"):
        assert needle in text, needle
    for needle in ("Confusion matrix, SMA-Net (ONNX)", "| | p_seat (mm) | 0.046 / 2.50 |", "paper PointNet2",
                   "## SMA-Net evaluation: confusion matrices and per-parameter errors"):
        assert needle in detail and needle not in text, needle
    assert "### Targets" not in detail


@pytest.mark.slow
def test_evaluate_end_to_end(ckpts, tmp_path):
    onnx_dir, cache, results = tmp_path / "onnx", tmp_path / "cache", tmp_path / "results.md"
    results.write_text("# r\n\n<!-- other:start -->\nkeep me\n<!-- other:end -->\n")
    args = ["--furniture", ckpts["furniture_smanet"], "--baseline", ckpts["furniture_pointnet"],
            "--robot", ckpts["robot_smanet"], "--onnx-dir", str(onnx_dir), "--test-count", "2",
            "--cache-dir", str(cache), "--results", str(results)]
    assert evaluate.main(args) == 0
    text, detail = results.read_text(), (tmp_path / "results_detail.md").read_text()
    assert "keep me" in text and text.count("<!-- evaluate:start -->") == 1
    for needle in ("classification accuracy", "Erm (Eq. 14)", "robot mean absolute angle error",
                   "speed, batch 1 (Hz)", "seed 777000", "seed 777001",
                   f"with {evaluate.TEST_TIME_VARIANTS} test-time variants, as Reconstruct Scene runs it"):
        assert needle in text, needle
    for needle in ("Confusion matrix, SMA-Net", "Confusion matrix, PointNet baseline", "| | p_seat (mm) |"):
        assert needle in detail and needle not in text, needle
    meta = json.load(open(onnx_dir / "furniture.json"))
    ev = meta["evaluation"]
    assert ev["test_set"]["seed"] == 777000 and ev["metrics"]["n"] == 20
    assert 0.0 <= ev["metrics"]["accuracy"] <= 1.0 and ev["metrics"]["speed"]["batch1_hz"] > 0
    assert ev["baseline"]["architecture"] == "pointnet"
    assert len(ev["metrics"]["confusion"]) == 10
    tt = ev["metrics"]["test_time"]
    assert tt["variants"] == evaluate.TEST_TIME_VARIANTS > 1 and 0.0 <= tt["accuracy"] <= 1.0 and tt["Erm"] >= 0
    robot = json.load(open(onnx_dir / "robot.json"))["evaluation"]
    assert set(robot["robot"]["mae_deg"]) == {"A1", "A2", "A3", "A4"}
    assert set(robot["robot"]["test_time"]["mae_deg"]) == {"A1", "A2", "A3", "A4"}
    load_model(str(onnx_dir / "furniture.onnx"))  # still a valid shipped model after the update

    # Second run, no checkpoints: evaluates what is in onnx-dir and reuses the cached test sets.
    mtimes = {(d, p): os.path.getmtime(os.path.join(cache, d, p)) for d in os.listdir(cache)
              for p in os.listdir(os.path.join(cache, d))}
    assert evaluate.main(["--onnx-dir", str(onnx_dir), "--test-count", "2", "--cache-dir", str(cache),
                          "--results", str(results), "--no-write"]) == 0
    assert mtimes == {(d, p): os.path.getmtime(os.path.join(cache, d, p)) for d in os.listdir(cache)
                      for p in os.listdir(os.path.join(cache, d))}


def test_seed_rules(tmp_path, capsys):
    assert evaluate.main(["--baseline", "x", "--seed", "5", "--onnx-dir", str(tmp_path),
                          "--cache-dir", str(tmp_path)]) == 2
    assert ">= 777000" in capsys.readouterr().err
    assert evaluate.main(["--onnx-dir", str(tmp_path / "empty")]) == 2
    assert "Nothing to evaluate" in capsys.readouterr().err


def test_seed_check_skips_room_cloud_sets_and_catches_a_shared_seed(tmp_path):
    from training.room_clusters import ROOM_MODES

    test = str(tmp_path / "test")
    write_synthetic_dataset(test, layout_for("furniture"), per_class=2, seed=5, n_points=64)
    same = str(tmp_path / "same")
    write_synthetic_dataset(same, layout_for("furniture"), per_class=2, seed=5, n_points=64)
    with pytest.raises(evaluate.ScanToCADError, match="share their seed"):
        evaluate.check_disjoint(test, [same], log=lambda *a: None)
    for mode in ROOM_MODES:  # room clouds carry room seeds, not per-sample ones: not compared
        with open(os.path.join(same, "manifest.json"), encoding="utf-8") as fh:
            m = json.load(fh)
        m["settings"]["mode"] = mode
        with open(os.path.join(same, "manifest.json"), "w", encoding="utf-8") as fh:
            json.dump(m, fh)
        assert evaluate.check_disjoint(test, [same], log=lambda *a: None) == []
