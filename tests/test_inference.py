"""onnxruntime inference: metadata check, refusal of bad models, prediction format.

A tiny real ONNX graph (tests/data, built with the onnx helper) stands in for a
trained model; the shipped models are checked when they are in the repo."""
import json
import os
import shutil

import numpy as np
import pytest

from scan_to_cad.addon.errors import ScanToCADError
from scan_to_cad.addon.inference import ONNX_DIR, load_model
from scan_to_cad.addon.preprocess import preprocess_variants, resolve_settings, stack_prepared
from scan_to_cad.addon.registry import load_registry

from helpers import FIXTURE, metadata, write_tiny_model  # noqa: F401 (FIXTURE: used below)

@pytest.fixture
def tiny(tmp_path):
    names = [c.name for c in load_registry().subset("furniture")]
    meta = metadata(names)
    path = str(tmp_path / "tiny.onnx")
    write_tiny_model(path)
    with open(tmp_path / "tiny.json", "w") as fh:
        json.dump(meta, fh)
    return path, meta


def rewrite(path: str, meta: dict) -> None:
    with open(os.path.splitext(path)[0] + ".json", "w") as fh:
        json.dump(meta, fh)


def clouds(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.uniform(-0.5, 0.5, (int(rng.integers(200, 2000)), 3)) * rng.uniform(0.3, 1.5, 3) for _ in range(n)]


def test_predict_format(tiny):
    path, meta = tiny
    model = load_model(path)
    reg = load_registry()
    preds = model.predict(clouds(5))
    assert len(preds) == 5
    for p in preds:
        cls = reg.get(p.class_name)
        assert p.group == cls.group
        assert p.params.shape == (len(cls.params),) and p.params.dtype == np.float64
        assert np.all(p.params >= cls.lows) and np.all(p.params <= cls.highs)
        assert list(p.params_dict) == cls.param_names
        assert p.probabilities.shape == (len(meta["classes"]),)
        assert abs(p.probabilities.sum() - 1.0) < 1e-6
        assert p.confidence == pytest.approx(p.probabilities.max())
    assert model.predict([]) == []


def test_batched_equals_single(tiny):
    model = load_model(tiny[0])
    cs = clouds(3, seed=4)
    batched = model.predict(cs)
    for c, b in zip(cs, batched):
        single = model.predict([c])[0]
        assert single.class_name == b.class_name
        np.testing.assert_allclose(single.params, b.params, atol=1e-6)


def test_variants_average_the_network_over_the_variants(tiny):
    model = load_model(tiny[0])
    assert model.variants == 1 and not model.mirror  # the tiny model records no mirrored training
    cs = clouds(3, seed=5)
    out = model.outputs(cs, variants=3)
    lo, pa = [], []
    for c in cs:
        v, s = stack_prepared(preprocess_variants(c, 3, model.settings, model.mirror))
        lg, pr = model.run({"voxels": v, "size": s})
        lo.append(lg.mean(0))
        pa.append(pr.mean(0))
    np.testing.assert_allclose(out.logits, np.stack(lo), atol=1e-5)
    np.testing.assert_allclose(out.network_params, np.stack(pa), atol=1e-5)
    assert not np.allclose(model.outputs(cs, variants=1).logits, out.logits)
    # load_model's count is every call's default; a call's own count wins
    three = load_model(tiny[0], variants=3)
    np.testing.assert_allclose(three.outputs(cs).logits, out.logits, atol=1e-6)
    np.testing.assert_allclose(three.outputs(cs, variants=1).logits, model.outputs(cs).logits, atol=1e-6)
    assert [p.class_name for p in three.predict(cs)] == [model.class_names[i] for i in out.probs.argmax(1)]
    for bad in (0, -2, 1.5, True, "4"):
        with pytest.raises(ScanToCADError, match="variants"):
            model.predict(cs, variants=bad)
    with pytest.raises(ScanToCADError, match="variants"):
        load_model(tiny[0], variants=0)


def test_a_large_cloud_read_as_subsets_averages_the_network_and_every_stage_over_them():
    if not os.path.exists(os.path.join(ONNX_DIR, "furniture.params.npz")):
        pytest.skip("no shipped furniture model with its stages")
    from scan_to_cad.addon.detail import measure
    from scan_to_cad.addon.inference import _softmax

    model = load_model("furniture")
    rng = np.random.default_rng(3)
    seat = rng.uniform([-0.23, -0.23, 0.43], [0.23, 0.23, 0.46], (5000, 3))
    back = rng.uniform([-0.23, 0.2, 0.46], [0.23, 0.23, 0.9], (2000, 3))
    legs = np.concatenate([rng.uniform([x - 0.02, y - 0.02, 0.0], [x + 0.02, y + 0.02, 0.43], (400, 3))
                           for x in (-0.2, 0.2) for y in (-0.2, 0.2)])
    big = np.concatenate([seat, back, legs])  # 8600 points: 4 subsets
    out = model.outputs([big], variants=4, subsets=True)
    preps = preprocess_variants(big, 4, model.settings, model.mirror, subsets=True)
    assert [p.variant for p in preps] == ["subset"] * 4
    v, s = stack_prepared(preps)
    lg, pr = model.run({"voxels": v, "size": s})
    lgm, prm = lg.mean(0, keepdims=True), pr.mean(0, keepdims=True)
    np.testing.assert_allclose(out.logits, lgm, atol=1e-6)
    np.testing.assert_allclose(out.network_params, prm, atol=1e-6)
    # the stages read every subset with the network's means, and their outputs are averaged
    locs = [p.local for p in preps]
    meas = [measure(p) for p in locs]
    probs = np.mean([model.detail.apply([l], lgm, _softmax(lgm.astype(np.float64)), [m])[0]
                     for l, m in zip(locs, meas)], axis=0)
    np.testing.assert_allclose(out.probs[0], probs, atol=1e-12)
    ci = np.array([int(probs.argmax())])
    params = np.mean([model.params_stage.apply([m], lgm, prm, ci)[0] for m in meas], axis=0)
    np.testing.assert_allclose(out.params[0], params, atol=1e-12)
    # without subsets: the cloud and its copies, the stages reading the cloud alone
    copies = model.outputs([big], variants=4)
    v, s = stack_prepared(preprocess_variants(big, 4, model.settings, model.mirror))
    np.testing.assert_allclose(copies.logits, model.run({"voxels": v, "size": s})[0].mean(0, keepdims=True),
                               atol=1e-6)
    assert not np.allclose(copies.logits, out.logits)
    # a cloud too small for two subsets reads the same either way
    small = big[rng.permutation(len(big))[:3000]]
    a, b = model.outputs([small], variants=4, subsets=True), model.outputs([small], variants=4)
    assert all(np.array_equal(getattr(a, f), getattr(b, f)) for f in a._fields)


def test_run_in_chunks_equals_one_call(tiny):
    from scan_to_cad.addon.inference import RUN_CHUNK
    model = load_model(tiny[0])
    feeds = model.inputs(clouds(2 * RUN_CHUNK + 5, seed=6))
    logits, params = model.run(feeds)
    whole = model.session.run(["logits", "params"], feeds)
    assert logits.shape == whole[0].shape and params.shape == whole[1].shape
    np.testing.assert_allclose(logits, whole[0], atol=1e-5)
    np.testing.assert_allclose(params, whole[1], atol=1e-5)


def test_refuses_other_registry(tiny):
    path, meta = tiny
    bad = dict(meta, registry_fingerprint="0" * 64)
    rewrite(path, bad)
    with pytest.raises(ScanToCADError, match="different template registry"):
        load_model(path)


def test_refuses_param_order_and_unknown_class(tiny):
    path, meta = tiny
    names = dict(meta["param_names"])
    names["Chair_1"] = list(reversed(names["Chair_1"]))
    rewrite(path, dict(meta, param_names=names))
    with pytest.raises(ScanToCADError, match="parameters"):
        load_model(path)
    rewrite(path, dict(meta, classes=["Sofa_9"] + meta["classes"]))
    with pytest.raises(ScanToCADError, match="Sofa_9"):
        load_model(path)
    rewrite(path, {k: v for k, v in meta.items() if k != "registry_fingerprint"})
    with pytest.raises(ScanToCADError, match="incomplete"):
        load_model(path)


def test_refuses_output_shape_mismatch(tmp_path):
    names = ["Chair_1", "Chair_2"]
    path = str(tmp_path / "m.onnx")
    write_tiny_model(path)  # ten logits for two classes
    rewrite(path, metadata(names))
    with pytest.raises(ScanToCADError, match="do not match"):
        load_model(path)


def test_missing_and_corrupt_files(tmp_path, tiny):
    with pytest.raises(ScanToCADError, match="not found"):
        load_model(str(tmp_path / "nothing.onnx"))
    path, meta = tiny
    os.remove(os.path.splitext(path)[0] + ".json")
    with pytest.raises(ScanToCADError, match="metadata not found"):
        load_model(path)
    rewrite(path, meta)
    with open(path, "wb") as fh:
        fh.write(b"\x00not an onnx file" * 10)
    with pytest.raises(ScanToCADError, match="corrupt"):
        load_model(path)
    with open(os.path.splitext(path)[0] + ".json", "w") as fh:
        fh.write("{broken")
    with pytest.raises(ScanToCADError, match="unreadable"):
        load_model(path)


@pytest.mark.parametrize("name", ["furniture", "robot"])
def test_shipped_model_loads_and_runs(name):
    path = os.path.join(ONNX_DIR, f"{name}.onnx")
    if not os.path.exists(path):
        pytest.skip(f"{path} not shipped yet")
    model = load_model(name)
    # mirrored variants only for the model trained on mirrored clouds (the robot's arm is not symmetric)
    assert model.mirror == (name == "furniture")
    feeds = model.inputs(clouds(2))
    logits, params = model.run(feeds)
    assert logits.dtype == np.float32 and params.dtype == np.float32
    assert logits.shape == (2, len(model.classes))
    assert params.shape == (2, sum(len(c.params) for c in model.classes))


def test_identify_all_in_chunks_equals_one_call_and_can_be_cancelled(tiny):
    from scan_to_cad.addon.errors import Cancelled
    from scan_to_cad.addon.inference import RUN_CHUNK
    from scan_to_cad.addon.reconstruct import IDENTIFY_CHUNK, identify_all

    assert IDENTIFY_CHUNK == RUN_CHUNK  # the rows meet the network in the same batches
    model = load_model(tiny[0])
    cs = clouds(2 * (IDENTIFY_CHUNK // 4) + 3, seed=7)  # with 4 variants: three predict calls
    whole = model.predict(cs, variants=4)
    out = identify_all(cs, {"furniture": model}, "auto", variants=4)
    assert [len(o) for o in out] == [1] * len(cs)
    for w, ((p, name, hint),) in zip(whole, out):
        assert name == "furniture" and hint is None and p.class_name == w.class_name
        assert p.confidence == w.confidence and np.array_equal(p.params, w.params)
    asked = []

    def cancel():
        asked.append(1)
        return len(asked) > 1  # Esc pressed during the first chunk

    with pytest.raises(Cancelled):
        identify_all(cs, {"furniture": model}, "auto", variants=4, cancel=cancel)
    assert len(asked) == 2


def test_identify_all_gives_a_subset_model_its_larger_clouds(tiny):
    from scan_to_cad.addon.reconstruct import identify_all

    model = load_model(tiny[0])
    rng = np.random.default_rng(11)
    big = [rng.uniform(-0.4, 0.4, (9000, 3)) * [1.0, 0.6, 1.2] for _ in range(3)]
    small = [c[:3000] for c in big]  # what the other models see of the same clusters
    out = identify_all(small, {"furniture": model}, "auto", variants=4, subset_clouds=big,
                       subset_models=["furniture"])
    want = model.predict(big, variants=4, subsets=True)
    assert [np.array_equal(p.params, w.params) for ((p, _, _),), w in zip(out, want)] == [True] * 3
    plain = identify_all(small, {"furniture": model}, "auto", variants=4, subset_clouds=big)
    want = model.predict(small, variants=4)
    assert [np.array_equal(p.params, w.params) for ((p, _, _),), w in zip(plain, want)] == [True] * 3
    assert not np.allclose(out[0][0][0].params, plain[0][0][0].params)
