"""The detail stage (addon/detail.py): features, the numpy tree evaluation, loading
and refusal, and the shipped stage beating the network alone on fresh Table_1 /
Table_5 scans."""
import json
import os
import shutil

import numpy as np
import pytest

from scan_to_cad.addon import detail
from scan_to_cad.addon.datagen import generate_dataset, load_shard
from scan_to_cad.addon.errors import ScanToCADError
from scan_to_cad.addon.inference import ONNX_DIR, _softmax, load_model
from scan_to_cad.addon.preprocess import preprocess

SHIPPED = detail.detail_path(os.path.join(ONNX_DIR, "furniture.onnx"))
FRESH_SEED = 900100  # never used in training (41, 42), tests (900000) nor evaluation (777000+)


def table_cloud(seed=0, n=3000):
    """A plain table: top slab 1.2 x 0.8 at 0.72 m, four legs; z up, floor at 0."""
    rng = np.random.default_rng(seed)
    top = np.c_[rng.uniform(-0.6, 0.6, n), rng.uniform(-0.4, 0.4, n), rng.uniform(0.69, 0.72, n)]
    legs = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            m = n // 8
            legs.append(np.c_[sx * 0.52 + rng.uniform(-0.02, 0.02, m), sy * 0.32 + rng.uniform(-0.02, 0.02, m),
                              rng.uniform(0.0, 0.69, m)])
    return np.vstack([top] + legs)


def test_features_shape_finite_and_pose_invariant():
    pts = table_cloud()
    f = detail.features(pts)
    assert f.shape == (len(detail.FEATURE_NAMES),) and np.isfinite(f).all()
    assert abs(f[0] - 1.2) < 0.05 and abs(f[1] - 0.8) < 0.05 and abs(f[2] - 0.72) < 0.01  # top L, W, height
    a = np.deg2rad(37.0)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    moved = pts @ rot.T + np.array([3.0, -2.0, 0.0])
    np.testing.assert_allclose(detail.features(moved), f, atol=1e-6)
    before = pts.copy()
    detail.features(pts)
    np.testing.assert_array_equal(pts, before)  # the input is never modified


def test_features_use_a_deterministic_subset_of_dense_clouds():
    pts = table_cloud(n=20000)
    assert len(pts) > detail.N_POINTS
    f = detail.features(pts)
    np.testing.assert_array_equal(f, detail.features(pts))
    # What the model measures: the preprocessing's cleaned canonical points, the same features.
    np.testing.assert_allclose(detail.features_local(preprocess(pts).local), f, atol=1e-9)


@pytest.mark.parametrize("kind", ["sparse", "flat", "one point repeated"])
def test_features_of_degenerate_clouds_are_finite(kind):
    rng = np.random.default_rng(0)
    pts = {"sparse": rng.uniform(0, 1, (17, 3)), "flat": np.c_[rng.uniform(0, 1, (100, 2)), np.full(100, 0.7)],
           "one point repeated": np.zeros((30, 3)) + [0.2, 0.1, 0.5]}[kind]
    assert np.isfinite(detail.features(pts)).all()
    assert np.isfinite(detail.features_local(preprocess(pts).local)).all()


def tiny_trees():
    """Two stumps by hand: feature 0 <= 1 -> -2 else +2, feature 1 missing -> left."""
    stump = lambda f, thr, lo, hi: {"feature": [f, 0, 0], "threshold": [thr, 0, 0], "missing_left": [1, 0, 0],
                                    "left": [1, 0, 0], "right": [2, 0, 0], "is_leaf": [0, 1, 1],
                                    "value": [0.0, lo, hi]}
    return detail.Trees(0.5, [stump(0, 1.0, -2.0, 2.0), stump(1, 0.0, 1.0, -1.0)])


def test_trees_evaluate_node_arrays():
    t = tiny_trees()
    X = np.array([[0.0, -1.0], [2.0, 1.0], [1.0, np.nan]])
    np.testing.assert_allclose(t.raw(X), [0.5 - 2 + 1, 0.5 + 2 - 1, 0.5 - 2 + 1])
    p = t.proba(X)
    assert ((p > 0) & (p < 1)).all()


def stage_meta(trees: detail.Trees, pair=("Table_1", "Table_5")) -> dict:
    return {"format": detail.FORMAT, "pair": list(pair), "features": list(detail.FEATURE_NAMES),
            "uses_logit_difference": False, "baseline": trees.baseline,
            "trees": [{k: v.tolist() for k, v in t.items()} for t in trees.trees]}


def test_apply_splits_only_the_pair():
    names = ["Chair_1", "Table_1", "Table_5"]
    # A stump on top_length (feature 0): long tops are Table_5 here.
    t = detail.Trees(0.0, [{"feature": [0, 0, 0], "threshold": [1.0, 0, 0], "missing_left": [1, 0, 0],
                            "left": [1, 0, 0], "right": [2, 0, 0], "is_leaf": [0, 1, 1], "value": [0.0, 3.0, -3.0]}])
    stage = detail.DetailStage(stage_meta(t), names, "test")
    clouds = [preprocess(table_cloud(k)).local for k in (1, 2, 3)]
    logits = np.array([[0.0, 2.0, 1.0], [5.0, 0.0, 0.0], [0.0, 1.0, 3.0]])
    probs = _softmax(logits)
    out = stage.apply(clouds, logits, probs)
    np.testing.assert_allclose(out.sum(1), 1.0)
    np.testing.assert_array_equal(out[1], probs[1])  # top class Chair_1: untouched
    for i in (0, 2):  # 1.2 m tops: P(Table_1) = sigmoid(-3) of the pair's mass
        assert out[i, 0] == probs[i, 0]
        np.testing.assert_allclose(out[i, 1], (probs[i, 1] + probs[i, 2]) / (1 + np.exp(3.0)))
        assert out[i].argmax() == 2


def test_bad_stage_files_refused(tmp_path):
    names = ["Table_1", "Table_5"]
    meta = stage_meta(tiny_trees())
    with pytest.raises(ScanToCADError, match="other features"):
        detail.DetailStage(dict(meta, features=["x"]), names, "f")
    with pytest.raises(ScanToCADError, match="not a detail-stage file"):
        detail.DetailStage(dict(meta, format="other"), names, "f")
    with pytest.raises(ScanToCADError, match="does not fit the model"):
        detail.DetailStage(meta, ["Chair_1", "Table_1"], "f")
    model = tmp_path / "m.onnx"
    (tmp_path / "m.detail.json").write_text("{not json")
    with pytest.raises(ScanToCADError, match="unreadable"):
        detail.load_detail(str(model), names)
    assert detail.load_detail(str(tmp_path / "other.onnx"), names) is None


def shipped_copy(tmp_path) -> dict:
    """The shipped furniture model copied into tmp_path (without its stage); returns the stage's JSON."""
    if not os.path.exists(SHIPPED):
        pytest.skip("no detail stage shipped")
    for ext in (".onnx", ".json"):
        shutil.copyfile(os.path.join(ONNX_DIR, "furniture" + ext), str(tmp_path / ("furniture" + ext)))
    with open(SHIPPED, encoding="utf-8") as fh:
        return json.load(fh)


def test_load_model_refuses_a_broken_shipped_stage(tmp_path):
    meta = shipped_copy(tmp_path)
    meta["features"] = meta["features"][:-1]
    (tmp_path / "furniture.detail.json").write_text(json.dumps(meta))
    with pytest.raises(ScanToCADError, match="other features"):
        load_model(str(tmp_path / "furniture.onnx"))


def test_stage_trained_for_another_model_is_refused(tmp_path):
    meta = shipped_copy(tmp_path)
    (tmp_path / "furniture.detail.json").write_text(json.dumps(meta))
    assert load_model(str(tmp_path / "furniture.onnx")).detail is not None  # the same model file: accepted
    (tmp_path / "furniture.detail.json").write_text(json.dumps(dict(meta, model_sha256="0" * 64)))
    with pytest.raises(ScanToCADError, match="trained for another furniture.onnx"):
        load_model(str(tmp_path / "furniture.onnx"))


def test_shipped_stage_beats_the_network_on_fresh_tables(tmp_path):
    if not os.path.exists(SHIPPED):
        pytest.skip("no detail stage shipped")
    d = str(tmp_path / "fresh")
    generate_dataset("Table_1,Table_5", 60, d, seed=FRESH_SEED, mode="as-scanned", n_points=2048, workers=1)
    shards = [load_shard(os.path.join(d, f)) for f in sorted(os.listdir(d)) if f.startswith("shard_")]
    pts = [c for s in shards for c in s["points"]]
    truth = np.array([("Table_1", "Table_5")[i] for s in shards for i in s["class_index"]])
    model = load_model("furniture")
    assert model.detail is not None and model.detail.pair == ("Table_1", "Table_5")
    names = model.class_names
    logits, _ = model.run(model.inputs(pts))
    alone = np.array([names[i] for i in logits.argmax(1)])
    staged = np.array([p.class_name for p in model.predict(pts)])
    acc_alone, acc = float(np.mean(alone == truth)), float(np.mean(staged == truth))
    # Measured at training (400 + 400 validation clouds): about 0.93 alone, 0.98 with the stage.
    assert acc >= 0.93, f"accuracy with the detail stage {acc:.3f} (network alone {acc_alone:.3f})"
    assert acc >= acc_alone, f"the detail stage made it worse: {acc:.3f} < {acc_alone:.3f}"
