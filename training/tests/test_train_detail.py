"""The detail stages' training (.venv-train): the exported trees evaluate in numpy
exactly as scikit-learn does, and tiny end-to-end runs write stage files that the
add-on loads beside the model."""
from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
from sklearn.ensemble import HistGradientBoostingClassifier

from scan_to_cad.addon.detail import FEATURE_NAMES, MEASURED_NAMES, Trees, load_detail, params_path
from scan_to_cad.addon.inference import ONNX_DIR, load_model

from training import train_detail


def test_exported_trees_match_sklearn():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(400, 6))
    X[rng.random(X.shape) < 0.05] = np.nan  # missing values take the learnt side
    y = (np.nan_to_num(X[:, 0]) + 0.5 * np.nan_to_num(X[:, 3]) ** 2 > 0.3).astype(int)
    clf = HistGradientBoostingClassifier(max_iter=30, random_state=0).fit(X, y)
    baseline, trees = train_detail.export_trees(clf)
    Xt = rng.normal(size=(200, 6))
    Xt[rng.random(Xt.shape) < 0.05] = np.nan
    np.testing.assert_allclose(Trees(baseline, trees).proba(Xt), clf.predict_proba(Xt)[:, 1], atol=1e-12)


def model_copy(tmp_path) -> str:
    """The shipped furniture network (without its stages) copied into tmp_path/onnx."""
    onnx_dir = tmp_path / "onnx"
    onnx_dir.mkdir()
    for ext in (".onnx", ".json"):
        shutil.copyfile(os.path.join(ONNX_DIR, "furniture" + ext), str(onnx_dir / ("furniture" + ext)))
    return str(onnx_dir / "furniture.onnx")


def test_tiny_training_writes_a_loadable_stage(tmp_path):
    model = model_copy(tmp_path)
    rc = train_detail.main(["--model", model, "--count", "12", "--val-count", "4", "--seed", "900200",
                            "--val-seed", "900201", "--data-dir", str(tmp_path / "data"), "--workers", "1"])
    assert rc == 0
    meta = json.load(open(os.path.join(os.path.dirname(model), "furniture.detail.json")))
    assert meta["features"] == list(FEATURE_NAMES) and meta["pair"] == ["Table_1", "Table_5"]
    assert meta["validation"]["n"] == 8 and meta["validation"]["max_abs_diff_numpy_vs_sklearn"] < 1e-9
    stage = load_detail(model, load_model(model).class_names)
    assert stage is not None and len(stage.stages[0].trees.is_leaf) == train_detail.HPARAMS["max_iter"]
    assert load_model(model).detail is not None


@pytest.mark.slow
def test_exported_regressor_trees_match_sklearn():
    from sklearn.ensemble import HistGradientBoostingRegressor

    rng = np.random.default_rng(1)
    X = rng.normal(size=(600, 5))
    y = np.sin(X[:, 0]) + 0.3 * X[:, 2]
    regs = [HistGradientBoostingRegressor(**dict(train_detail.PARAM_HPARAMS, max_iter=25)).fit(X, y * k)
            for k in (1.0, -2.0)]
    exported = [train_detail.export_trees(r) for r in regs]
    packed = train_detail.pack([b for b, _ in exported], [t for _, t in exported])
    trees = Trees.from_packed(packed["baseline"], packed, packed["output"], 2)
    Xt = rng.normal(size=(50, 5))
    np.testing.assert_allclose(trees.raw_outputs(Xt), np.stack([r.predict(Xt) for r in regs], 1), atol=1e-12)


@pytest.mark.slow
def test_tiny_params_training_writes_a_loadable_stage(tmp_path):
    model = model_copy(tmp_path)
    rc = train_detail.main(["--params", "--model", model, "--count", "24", "--val-count", "3", "--seed", "900210",
                            "--val-seed", "900211", "--data-dir", str(tmp_path / "data"), "--workers", "1"])
    assert rc == 0
    path = params_path(model)
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
    assert meta["features"] == list(MEASURED_NAMES) and meta["validation"]["max_abs_diff_numpy_vs_sklearn"] < 1e-9
    loaded = load_model(model)
    assert loaded.params_stage is not None and set(meta["classes"]) == set(loaded.class_names)
    out = loaded.outputs([np.random.default_rng(0).uniform(0, 1, (500, 3))])
    assert out.params.shape == out.network_params.shape and np.isfinite(out.params).all()
    # The ablation: the same data, the seat features left out; no tree splits on them.
    ablated_path = str(tmp_path / "ablated.params.npz")
    assert train_detail.main(["--params", "--model", model, "--count", "24", "--val-count", "3", "--seed", "900210",
                              "--val-seed", "900211", "--data-dir", str(tmp_path / "data"), "--workers", "1",
                              "--ablate-features", "seat_", "--out", ablated_path]) == 0
    with np.load(ablated_path, allow_pickle=False) as z:
        meta2 = json.loads(str(z["meta"]))
        seat = [i for i, n in enumerate(MEASURED_NAMES) if n.startswith("seat_")]
        assert meta2["training"]["ablated_features"] == [MEASURED_NAMES[i] for i in seat] and seat
        for name in meta2["classes"]:
            used = z[f"{name}/feature"][~z[f"{name}/is_leaf"]]
            assert not np.isin(used, seat).any()


def test_room_clouds_are_a_data_set_of_the_rooms_instances(tmp_path):
    from scan_to_cad.addon.registry import load_registry

    from training import room_clusters

    m = room_clusters.generate(str(tmp_path / "rooms"), 910000, 2, n_points=512, log=lambda *a, **k: None)
    clouds, labels, true = train_detail.load_clouds(str(tmp_path / "rooms"), with_params=True)
    assert m["count"] == len(clouds) == len(labels) > 0
    reg = load_registry()
    for cloud, name, p in zip(clouds, labels, true):
        tc = reg.get(name)
        assert cloud.shape == (512, 3) and np.isfinite(cloud).all()
        assert cloud[:, 2].min() > -0.05  # stands on the room's floor
        k = len(tc.params)
        assert np.all(p[:k] >= tc.lows - 1e-6) and np.all(p[:k] <= tc.highs + 1e-6) and np.isnan(p[k:]).all()


def test_pipeline_room_clouds_are_the_reconstructions_clusters_of_one_instance(tmp_path):
    from scan_to_cad.addon import rooms
    from scan_to_cad.addon.reconstruct import ReconstructSettings
    from scan_to_cad.addon.registry import load_registry
    from scan_to_cad.operators.templates import Evaluator

    from training import room_clusters

    reg, s = load_registry(), ReconstructSettings()
    with Evaluator(reg) as ev:
        room = rooms.make_room(910300, ev, classes="furniture", registry=reg)
    got = room_clusters.pipeline_clouds(room, s, s.max_points_per_cluster)
    assert len(got) >= 1  # a cluster of several instances joined (this room has one) is left out
    assert len({j for j, _ in got}) == len(got)  # one cloud per instance at most
    for j, cloud in got:
        finite = np.isfinite(cloud).all(axis=1)
        n = int(finite.sum())
        assert cloud.shape == (s.max_points_per_cluster, 3) and finite[:n].all() and not finite[n:].any()
        pts = cloud[:n]
        centre = 0.5 * (pts[:, :2].min(0) + pts[:, :2].max(0))
        assert np.linalg.norm(centre - room.instances[j].position[:2]) < 0.25  # on its instance
        assert pts[:, 2].min() > -0.05 and n >= s.min_cluster_points
    m = room_clusters.generate(str(tmp_path / "pipe"), 910300, 1, s.max_points_per_cluster, pipeline=True,
                               log=lambda *a, **k: None)
    assert m["settings"]["mode"] == room_clusters.PIPELINE_MODE and m["count"] == len(got)
    clouds, labels, _ = train_detail.load_clouds(str(tmp_path / "pipe"), with_params=True)
    assert [room.instances[j].class_name for j, _ in got] == list(labels)
    assert all(np.array_equal(a, b, equal_nan=True) for a, b in zip(clouds, [c for _, c in got]))


@pytest.mark.slow
def test_tiny_params_training_with_room_clouds(tmp_path):
    model = model_copy(tmp_path)
    rc = train_detail.main(["--params", "--model", model, "--count", "24", "--val-count", "3", "--seed", "900220",
                            "--val-seed", "900221", "--room-seed", "910100", "--rooms", "3",
                            "--room-val-seed", "910200", "--room-val-rooms", "2", "--room-weight", "2",
                            "--pipeline-room-seed", "910100", "--pipeline-room-val-seed", "910200",
                            "--data-dir", str(tmp_path / "data"), "--workers", "1"])
    assert rc == 0
    with np.load(params_path(model), allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
    rooms = meta["training"]["rooms"]
    assert rooms["count"] > 0 and rooms["weight"] == 2.0 and len(rooms["dirs"]) == 2
    assert any("pipeline" in d for d in rooms["dirs"])
    for key in ("validation", "pipeline_validation"):
        assert rooms[key]["classes"] >= 1 and np.isfinite(rooms[key]["Erm_stage"])
    assert load_model(model).params_stage is not None


@pytest.mark.slow
def test_tiny_pair_training_on_room_clusters_adds_a_stage(tmp_path):
    model = model_copy(tmp_path)
    common = ["--model", model, "--data-dir", str(tmp_path / "data"), "--workers", "1"]
    assert train_detail.main(common + ["--count", "12", "--val-count", "4", "--seed", "900200",
                                       "--val-seed", "900201"]) == 0  # the tables' stage first
    # Rooms 910100-910102 hold clusters of both chairs; 910102 Chair_1 ones.
    chairs = common + ["--pair", "Chair_1,Chair_3", "--pipeline-room-seed", "910100", "--rooms", "3",
                       "--pair-val-seed", "910102", "--room-val-rooms", "1"]
    assert train_detail.main(chairs) == 0
    path = os.path.join(os.path.dirname(model), "furniture.detail.json")
    meta = json.load(open(path))
    assert [st["pair"] for st in meta["stages"]] == [["Table_1", "Table_5"], ["Chair_1", "Chair_3"]]
    chair = meta["stages"][1]
    assert chair["features"] == list(MEASURED_NAMES) and chair["logit_variants"] >= 1
    assert chair["validation"]["n"] >= 1 and chair["validation"]["max_abs_diff_numpy_vs_sklearn"] < 1e-9
    assert load_model(model).detail.pairs == [("Table_1", "Table_5"), ("Chair_1", "Chair_3")]
    # Training the tables' pair again replaces its stage and keeps the chairs'.
    assert train_detail.main(common + ["--count", "12", "--val-count", "4", "--seed", "900200",
                                       "--val-seed", "900201"]) == 0
    assert [st["pair"] for st in json.load(open(path))["stages"]] == [["Chair_1", "Chair_3"], ["Table_1", "Table_5"]]
    with pytest.raises(SystemExit, match="two different classes"):
        train_detail.main(common + ["--pair", "Chair_1,Chair_1", "--pipeline-room-seed", "910100"])
