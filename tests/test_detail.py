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
from scan_to_cad.addon.metrics import relative_floor
from scan_to_cad.addon.preprocess import preprocess

from helpers import evaluate_factory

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


def stump(f, thr, lo, hi) -> dict:
    return {"feature": [f, 0, 0], "threshold": [thr, 0, 0], "missing_left": [1, 0, 0],
            "left": [1, 0, 0], "right": [2, 0, 0], "is_leaf": [0, 1, 1], "value": [0.0, lo, hi]}


#: Two stumps by hand: feature 0 <= 1 -> -2 else +2, feature 1 missing -> left.
TINY = [stump(0, 1.0, -2.0, 2.0), stump(1, 0.0, 1.0, -1.0)]


def test_trees_evaluate_node_arrays():
    t = detail.Trees(0.5, TINY)
    X = np.array([[0.0, -1.0], [2.0, 1.0], [1.0, np.nan]])
    np.testing.assert_allclose(t.raw(X), [0.5 - 2 + 1, 0.5 + 2 - 1, 0.5 - 2 + 1])
    p = t.proba(X)
    assert ((p > 0) & (p < 1)).all()


def stage_meta(baseline: float, trees: list[dict], pair=("Table_1", "Table_5")) -> dict:
    return {"format": detail.FORMAT, "pair": list(pair), "features": list(detail.FEATURE_NAMES),
            "uses_logit_difference": False, "baseline": baseline, "trees": trees}


def test_apply_splits_only_the_pair():
    names = ["Chair_1", "Table_1", "Table_5"]
    # A stump on top_length (feature 0): long tops are Table_5 here.
    stage = detail.DetailStage(stage_meta(0.0, [stump(0, 1.0, 3.0, -3.0)]), names, "test")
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


def test_several_pair_stages_each_split_their_own_pair():
    names = ["Chair_1", "Chair_3", "Table_1", "Table_5"]
    # Tables: a stump on top_length, long tops are Table_5. Chairs: a stage on the whole
    # measure vector, a stump on its first entry (height): tall clouds are Chair_3.
    tables = stage_meta(0.0, [stump(0, 1.0, 3.0, -3.0)])
    chairs = dict(stage_meta(0.0, [stump(0, 0.5, 3.0, -3.0)], pair=("Chair_1", "Chair_3")),
                  features=list(detail.MEASURED_NAMES))
    stages = detail.DetailStages({"format": detail.FORMAT, "stages": [tables, chairs]}, names, "test")
    assert stages.pairs == [("Table_1", "Table_5"), ("Chair_1", "Chair_3")] and stages.needs_measure
    clouds = [preprocess(table_cloud(k)).local for k in (1, 2)]
    logits = np.array([[0.0, 0.0, 2.0, 1.0], [2.0, 1.0, 0.0, 0.0]])
    probs = _softmax(logits)
    measured = [detail.measure(c) for c in clouds]
    out = stages.apply(clouds, logits, probs, measured)
    np.testing.assert_allclose(out.sum(1), 1.0)
    assert out[0].argmax() == 3 and out[1].argmax() == 1  # 1.2 m top; 0.72 m tall
    np.testing.assert_array_equal(out[0, :2], probs[0, :2])  # each stage leaves the other pair alone
    np.testing.assert_array_equal(out[1, 2:], probs[1, 2:])
    # Without the measured vectors the stages measure the clouds themselves: the same result.
    np.testing.assert_allclose(stages.apply(clouds, logits, probs), out)
    # A single-stage file is a DetailStages of one; a class in two pairs is refused.
    assert detail.DetailStages(tables, names, "one").pairs == [("Table_1", "Table_5")]
    clash = dict(chairs, pair=["Chair_1", "Table_1"])
    with pytest.raises(ScanToCADError, match="more than one pair"):
        detail.DetailStages({"format": detail.FORMAT, "stages": [tables, clash]}, names, "f")
    with pytest.raises(ScanToCADError, match="no valid list"):
        detail.DetailStages({"format": detail.FORMAT, "stages": []}, names, "f")


def test_bad_stage_files_refused(tmp_path):
    names = ["Table_1", "Table_5"]
    meta = stage_meta(0.5, TINY)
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
    first = meta["stages"][0] if "stages" in meta else meta
    first["features"] = first["features"][:-1]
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
    generate_dataset("Table_1,Table_5", 60, d, seed=FRESH_SEED, mode="as-scanned", n_points=2048, workers=1,
                     evaluate_factory=evaluate_factory())
    shards = [load_shard(os.path.join(d, f)) for f in sorted(os.listdir(d)) if f.startswith("shard_")]
    pts = [c for s in shards for c in s["points"]]
    truth = np.array([("Table_1", "Table_5")[i] for s in shards for i in s["class_index"]])
    model = load_model("furniture")
    assert model.detail is not None and ("Table_1", "Table_5") in model.detail.pairs
    names = model.class_names
    logits, _ = model.run(model.inputs(pts))
    alone = np.array([names[i] for i in logits.argmax(1)])
    staged = np.array([p.class_name for p in model.predict(pts)])
    acc_alone, acc = float(np.mean(alone == truth)), float(np.mean(staged == truth))
    # Measured at training (400 + 400 validation clouds): about 0.93 alone, 0.98 with the stage.
    assert acc >= 0.93, f"accuracy with the detail stage {acc:.3f} (network alone {acc_alone:.3f})"
    assert acc >= acc_alone, f"the detail stage made it worse: {acc:.3f} < {acc_alone:.3f}"


# --------------------------------------------------------------------------- parameter stage

SHIPPED_PARAMS = detail.params_path(os.path.join(ONNX_DIR, "furniture.onnx"))


def test_measure_is_pose_invariant_and_leaves_the_points_alone():
    pts = table_cloud()
    local = preprocess(pts).local
    before = local.copy()
    m = detail.measure(local)
    assert m.shape == (len(detail.MEASURED_NAMES),) and np.isfinite(m).all()
    np.testing.assert_array_equal(local, before)
    n_shape, n_pair = len(detail.SHAPE_FEATURE_NAMES), len(detail.FEATURE_NAMES)
    np.testing.assert_allclose(m[n_shape:n_shape + n_pair], detail.features_local(local))
    np.testing.assert_allclose(m[n_shape + n_pair:], detail.seat_features(local))
    assert abs(m[0] - 0.72) < 0.01 and abs(m[1] - 1.2) < 0.05 and abs(m[2] - 0.8) < 0.05  # height, length, width
    a = np.deg2rad(-61.0)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    np.testing.assert_allclose(detail.measure(preprocess(pts @ rot.T + [1.0, 2.0, 0.0]).local), m, atol=1e-6)
    for kind in ("sparse", "flat"):
        rng = np.random.default_rng(1)
        odd = {"sparse": rng.uniform(0, 1, (17, 3)),
               "flat": np.c_[rng.uniform(0, 1, (100, 2)), np.full(100, 0.7)]}[kind]
        assert np.isfinite(detail.measure(preprocess(odd).local)).all()


def test_multi_output_trees_sum_per_output():
    t = detail.Trees([0.5, -1.0], TINY + [stump(0, 0.0, 10.0, 20.0)], output=[0, 0, 1], n_outputs=2)
    X = np.array([[0.0, -1.0], [2.0, 1.0]])
    np.testing.assert_allclose(t.raw_outputs(X), [[0.5 - 2 + 1, -1 + 10], [0.5 + 2 - 1, -1 + 20]])
    bad = dict(TINY[0], left=[5, 0, 0])  # a child beyond the node array
    with pytest.raises(ValueError, match="inconsistent"):
        detail.Trees(0.0, [bad])
    cyc = dict(TINY[0], left=[1, 0, 0], right=[1, 0, 0], is_leaf=[0, 0, 1])  # node 1 points to itself
    cyc["left"], cyc["right"] = [1, 1, 0], [2, 1, 0]
    with pytest.raises(ValueError, match="inconsistent"):
        detail.Trees(0.0, [cyc])


def tiny_param_stage(names, slices, k):
    """A stage for names[1] only: every parameter's correction is +0.25, or +0.9 where
    the first measured feature (the height) is above 1 m."""
    arrays = {}
    packed = [stump(0, 1.0, 0.25, 0.9) for _ in range(k)]
    t = detail.Trees(np.zeros(k), packed, output=list(range(k)), n_outputs=k)
    for key in ("feature", "threshold", "missing_left", "left", "right", "is_leaf", "value", "output"):
        arrays[f"{names[1]}/{key}"] = getattr(t, key)
    arrays[f"{names[1]}/baseline"] = np.zeros(k)
    meta = {"format": detail.PARAMS_FORMAT, "features": list(detail.MEASURED_NAMES), "classes": {names[1]: k}}
    return meta, arrays


def test_param_stage_corrects_only_the_identified_class_and_clips():
    names, slices = ["Chair_1", "Table_1"], [(0, 2), (2, 5)]
    meta, arrays = tiny_param_stage(names, slices, 3)
    stage = detail.ParamStage(meta, arrays, names, slices, "test")
    low = detail.measure(preprocess(table_cloud(1)).local)
    high = low.copy()
    high[0] = 1.5
    params = np.full((3, 5), 0.5)
    logits = np.zeros((3, 2))
    out = stage.apply([low, high, low], logits, params, np.array([1, 1, 0]))
    np.testing.assert_allclose(out[0], [0.5, 0.5, 0.75, 0.75, 0.75])
    np.testing.assert_allclose(out[1], [0.5, 0.5, 1.0, 1.0, 1.0])  # 0.5 + 0.9, clipped to the range
    np.testing.assert_allclose(out[2], params[2])  # Chair_1: no trees for it, untouched
    np.testing.assert_allclose(params, 0.5)  # the input is not modified


def test_bad_param_stage_files_refused(tmp_path):
    names, slices = ["Chair_1", "Table_1"], [(0, 2), (2, 5)]
    meta, arrays = tiny_param_stage(names, slices, 3)
    with pytest.raises(ScanToCADError, match="other features"):
        detail.ParamStage(dict(meta, features=["x"]), arrays, names, slices, "f")
    with pytest.raises(ScanToCADError, match="not a parameter-stage file"):
        detail.ParamStage(dict(meta, format="x"), arrays, names, slices, "f")
    with pytest.raises(ScanToCADError, match="does not fit the model"):
        detail.ParamStage(meta, arrays, names, [(0, 2), (2, 6)], "f")  # Table_1 has 4 parameters there
    missing = {k: v for k, v in arrays.items() if not k.endswith("/value")}
    with pytest.raises(ScanToCADError, match="does not fit the model"):
        detail.ParamStage(meta, missing, names, slices, "f")
    model = tmp_path / "m.onnx"
    model.write_bytes(b"not really a model")
    (tmp_path / "m.params.npz").write_bytes(b"PK\x03\x04 broken")
    with pytest.raises(ScanToCADError, match="unreadable"):
        detail.load_params_stage(str(model), names, slices)
    np.savez(str(tmp_path / "m.params.npz"), meta=np.array(json.dumps(dict(meta, model_sha256="0" * 64))), **arrays)
    with pytest.raises(ScanToCADError, match="trained for another m.onnx"):
        detail.load_params_stage(str(model), names, slices)
    np.savez(str(tmp_path / "m.params.npz"), meta=np.array(json.dumps(dict(meta, model_sha256=detail.model_sha256(
        str(model))))), **arrays)
    assert detail.load_params_stage(str(model), names, slices) is not None
    assert detail.load_params_stage(str(tmp_path / "other.onnx"), names, slices) is None


def test_shipped_param_stage_beats_the_network_on_fresh_clouds(tmp_path):
    if not os.path.exists(SHIPPED_PARAMS):
        pytest.skip("no parameter stage shipped")
    d = str(tmp_path / "fresh")
    generate_dataset("furniture", 20, d, seed=FRESH_SEED + 1, mode="as-scanned", n_points=2048, workers=1,
                     evaluate_factory=evaluate_factory())
    with open(os.path.join(d, "manifest.json"), encoding="utf-8") as fh:
        classes = json.load(fh)["classes"]
    shards = [load_shard(os.path.join(d, f)) for f in sorted(os.listdir(d)) if f.startswith("shard_")]
    pts = [c for s in shards for c in s["points"]]
    cls = np.array([classes[i] for s in shards for i in s["class_index"]])
    true = np.concatenate([s["params"] for s in shards]).astype(np.float64)
    model = load_model("furniture")
    assert model.params_stage is not None
    out = model.outputs(pts)
    names = model.class_names
    er = {"network": [], "stage": []}
    for ci, c in enumerate(model.classes):
        rows = (cls == c.name) & (out.probs.argmax(1) == ci)
        a, b = model.slices[ci]
        floor = relative_floor(c)
        for key, p in (("network", out.network_params), ("stage", out.params)):
            raw = c.lows + np.clip(p[rows, a:b], 0, 1) * (c.highs - c.lows)
            t = true[rows, :b - a]
            er[key].append(float((np.abs(raw - t) / np.maximum(np.abs(t), floor)).mean()))
    net, staged = np.mean(er["network"]), np.mean(er["stage"])
    assert staged < 0.9 * net, f"Erm with the parameter stage {staged:.4f}, network alone {net:.4f} ({names})"
    # Model.predict reports the corrected values.
    p0 = model.predict(pts[:1])[0]
    ci = names.index(p0.class_name)
    a, b = model.slices[ci]
    c = model.classes[ci]
    np.testing.assert_allclose(p0.params, c.lows + np.clip(out.params[0, a:b], 0, 1) * (c.highs - c.lows), rtol=1e-5)


def chair_cloud(fillet: float, seed=0, n=4000):
    """A chair: a 0.46 m square seat (top at 0.45 m) with corners rounded by `fillet`,
    four legs and a back rest standing behind the seat up to 0.9 m."""
    rng = np.random.default_rng(seed)
    h = 0.23
    seat = np.c_[rng.uniform(-h, h, n), rng.uniform(-h, h, n), rng.uniform(0.43, 0.45, n)]
    c = np.maximum(np.abs(seat[:, :2]) - (h - fillet), 0.0)  # beyond the corner circles' centres
    seat = seat[np.hypot(c[:, 0], c[:, 1]) <= fillet]
    legs = [np.c_[sx * 0.2 + rng.uniform(-0.015, 0.015, 200), sy * 0.2 + rng.uniform(-0.015, 0.015, 200),
                  rng.uniform(0.0, 0.43, 200)] for sx in (-1, 1) for sy in (-1, 1)]
    back = np.c_[rng.uniform(-0.2, 0.2, 800), rng.uniform(0.25, 0.27, 800), rng.uniform(0.6, 0.9, 800)]
    return np.vstack([seat] + legs + [back])


def test_seat_features_find_the_seat_and_its_rounding():
    names = detail.SEAT_FEATURE_NAMES
    sharp, round_ = (detail.seat_features(preprocess(chair_cloud(r)).local) for r in (0.005, 0.08))
    for f in (sharp, round_):
        assert f.shape == (len(names),) and np.isfinite(f).all()
        assert abs(f[names.index("seat_z")] - 0.44) < 0.02
        assert abs(f[names.index("seat_length")] - 0.46) < 0.03 and abs(f[names.index("seat_width")] - 0.46) < 0.03
    gap = names.index("seat_corner_gap_mean")
    assert round_[gap] > sharp[gap] + 1.0  # in point spacings: about 3.3 cm against nothing
    ratio = names.index("seat_corner_ratio_6cm_mean")
    assert round_[ratio] < 0.8 < sharp[ratio]
    # A cloud with nothing between a quarter and four fifths of its height: all missing.
    flat = np.c_[np.random.default_rng(2).uniform(0, 1, (200, 2)), np.full(200, 0.7)]
    assert (detail.seat_features(preprocess(flat).local)[:3] == -1).all()


def test_percentiles_are_numpys():
    rng = np.random.default_rng(3)
    for n in (1, 2, 7, 100, 2048):
        v = rng.normal(size=n)
        for q in ([0.5, 99.5], [5, 50], [90], [0, 100]):
            np.testing.assert_array_equal(detail._percentiles(v, q), np.percentile(v, q))


def test_nearest_rank_quantiles_and_bounds_are_the_sorts_and_reductions_they_replace():
    from scan_to_cad.addon.preprocess import bounds

    rng = np.random.default_rng(4)
    for n in (1, 2, 7, 100, 2048):
        v = rng.normal(size=n)
        qs = np.array([0.0, 0.005, 0.1, 0.5, 0.9, 0.99, 0.995, 1.0])
        np.testing.assert_array_equal(detail._quantiles(v, qs), np.sort(v)[np.round(qs * (n - 1)).astype(int)])
        pts = rng.normal(size=(n, 3))
        lo, hi = bounds(pts)
        np.testing.assert_array_equal(lo, pts.min(axis=0))
        np.testing.assert_array_equal(hi, pts.max(axis=0))


def _corner_reference(top, tx0, tx1, ty0, ty1, spacing):
    """_corner_features as its definition reads: every corner, every square size, all points."""
    f = []
    corners = [(cx, sx, cy, sy) for cx, sx in ((tx0, 1), (tx1, -1)) for cy, sy in ((ty0, 1), (ty1, -1))]
    U = [(top[:, 0] - cx) * sx for cx, sx, _, _ in corners]
    V = [(top[:, 1] - cy) * sy for _, _, cy, sy in corners]
    for d in (0.03, 0.06, 0.10):
        ratios = []
        for u, v in zip(U, V):
            in_u, in_v = (u >= 0) & (u < d), (v >= 0) & (v < d)
            ref = 0.5 * (np.sum((u >= 2 * d) & (u < 3 * d) & in_v) + np.sum(in_u & (v >= 2 * d) & (v < 3 * d)))
            if ref >= 3:
                ratios.append(np.sum(in_u & in_v) / ref)
        f += [np.mean(ratios), np.min(ratios), len(ratios)] if ratios else [-1.0, -1.0, 0]
    gaps = [np.min(np.hypot(np.maximum(u, 0), np.maximum(v, 0))) / spacing for u, v in zip(U, V)
            if np.sum((u < 0.03) & (v > 0.15) & (v < 0.3)) >= 2 and np.sum((v < 0.03) & (u > 0.15) & (u < 0.3)) >= 2]
    f += [np.mean(gaps), np.max(gaps), len(gaps)] if gaps else [-1.0, -1.0, 0]
    return f


def test_corner_features_read_only_the_points_near_each_corner_and_lose_nothing():
    rng = np.random.default_rng(5)
    for size, n, r in ((1.2, 900, 0.0), (1.2, 900, 0.08), (0.45, 400, 0.05), (0.2, 60, 0.0), (2.0, 50, 0.1)):
        xy = rng.uniform(-size / 2 - 0.01, size / 2 + 0.01, (n, 2))  # a few points outside the box
        if r:  # rounded corners: none of the points beyond the fillets
            q = np.maximum(np.abs(xy) - (size / 2 - r), 0)
            xy = xy[np.hypot(q[:, 0], q[:, 1]) <= r]
        top = np.c_[xy, np.full(len(xy), 0.7)]
        box = (-size / 2, size / 2, -size / 2, size / 2)
        spacing = float(np.sqrt(size * size / len(top)))
        np.testing.assert_array_equal(detail._corner_features(top, *box, spacing), _corner_reference(top, *box, spacing))
