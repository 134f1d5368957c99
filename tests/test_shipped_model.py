"""The shipped models (onnx/furniture.onnx, onnx/robot.onnx): input/output shapes and
dtypes, metadata against the registry (a tampered copy is refused), and a score floor
on a small fresh as-scanned test set generated here, so a broken export or a change
of the preprocessing fails CI.

The floors sit well below what `python -m training.evaluate` measures on 300 clouds
per class (docs/results.md) so that sampling noise on 40 clouds per class does not
trip them, and well above what a broken model scores (10% accuracy, tens of degrees).
"""
import json
import os
import shutil

import numpy as np
import pytest

from scan_to_cad.addon.datagen import generate_dataset, load_shard
from scan_to_cad.addon.errors import ScanToCADError
from scan_to_cad.addon.inference import ONNX_DIR, load_model
from scan_to_cad.addon.preprocess import resolve_settings
from scan_to_cad.addon.registry import DEFAULT_REGISTRY, load_registry

from helpers import evaluate_factory

PER_CLASS = 40
SEEDS = {"furniture": 900000, "robot": 900001}   # never used in training (<= 4) nor evaluation (777000+)
FURNITURE_MIN_ACCURACY = 0.95
# Mean over parameters of |p - p*| / (max - min), on the correctly identified clouds
# (a constant mid-range guess scores about 0.25).
FURNITURE_MAX_RANGE_ERROR = 0.20
# Shipped robot model (22 epochs): 3.09 deg on the 300-cloud evaluation set; a broken one ~25 deg.
ROBOT_MAX_MEAN_ANGLE_ERROR_DEG = 5.0


def model_path(name: str) -> str:
    path = os.path.join(ONNX_DIR, f"{name}.onnx")
    if not os.path.exists(path):
        pytest.skip(f"{path} is not shipped yet (train and export it: docs/results.md)")
    return path


def read_meta(name: str) -> dict:
    with open(os.path.join(ONNX_DIR, f"{name}.json"), encoding="utf-8") as fh:
        return json.load(fh)


@pytest.fixture(scope="module")
def fresh_sets(tmp_path_factory):
    """As-scanned clouds of each shipped model's classes, generated once per module."""
    cache = {}

    def get(name: str):
        if name not in cache:
            d = str(tmp_path_factory.mktemp(f"fresh_{name}"))
            generate_dataset(name, PER_CLASS, d, seed=SEEDS[name], mode="as-scanned", n_points=2048,
                             workers=1, sensor="kinect", evaluate_factory=evaluate_factory())
            with open(os.path.join(d, "manifest.json"), encoding="utf-8") as fh:
                classes = json.load(fh)["classes"]
            shards = [load_shard(os.path.join(d, f)) for f in sorted(os.listdir(d)) if f.startswith("shard_")]
            pts = [c for s in shards for c in s["points"]]
            cls = [classes[i] for s in shards for i in s["class_index"]]
            par = [p for s in shards for p in s["params"]]
            cache[name] = (pts, cls, par)
        return cache[name]
    return get


@pytest.mark.parametrize("name", ["furniture", "robot"])
def test_io_shapes_and_dtypes(name):
    import onnxruntime as ort

    path = model_path(name)
    meta = read_meta(name)
    reg = load_registry()
    classes = reg.subset(name)
    settings = resolve_settings(meta["preprocess"])
    g, c = settings["grid"], len(settings["channels"])
    sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    ins = {i.name: i for i in sess.get_inputs()}
    outs = {o.name: o for o in sess.get_outputs()}
    assert list(ins) == ["voxels", "size"] and list(outs) == ["logits", "params"]
    assert all(i.type == "tensor(float)" for i in ins.values())
    assert all(o.type == "tensor(float)" for o in outs.values())
    assert ins["voxels"].shape[1:] == [c, g, g, g]
    assert ins["size"].shape[1:] == [7]
    p_total = sum(len(k.params) for k in classes)
    assert outs["logits"].shape[1:] == [len(classes)]
    assert outs["params"].shape[1:] == [p_total]
    assert all(isinstance(s[0], str) for s in (ins["voxels"].shape, outs["logits"].shape)), "batch must be dynamic"
    for b in (1, 5):
        rng = np.random.default_rng(b)
        vox = (rng.random((b, c, g, g, g)) < 0.05).astype(np.float32)
        size = rng.uniform(-1, 1, (b, 7)).astype(np.float32)
        logits, params = sess.run(["logits", "params"], {"voxels": vox, "size": size})
        assert logits.dtype == np.float32 and params.dtype == np.float32
        assert logits.shape == (b, len(classes)) and params.shape == (b, p_total)
        assert np.isfinite(logits).all() and np.isfinite(params).all()


@pytest.mark.parametrize("name", ["furniture", "robot"])
def test_metadata_matches_registry(name):
    model_path(name)
    reg = load_registry()
    meta = read_meta(name)
    classes = reg.subset(name)
    model = load_model(name)
    assert model.class_names == [c.name for c in classes] == meta["classes"]
    assert meta["model"] == name and meta["architecture"] == "smanet" and meta["input"] == "voxels"
    assert meta["registry_version"] == reg.version
    for c in classes:
        assert meta["param_names"][c.name] == c.param_names
        assert meta["ranges"][c.name] == [[p.min, p.max] for p in c.params]
    assert meta["preprocess"] == resolve_settings(meta["preprocess"]), "preprocessing settings incomplete"
    assert meta["training"]["epochs_done"] >= 1
    assert meta["export_check"]["max_abs_diff"] < 1e-4
    ev = meta.get("evaluation")
    assert ev, "run python -m training.evaluate: the metadata carries no evaluation results"
    assert ev["test_set"]["seed"] >= 777000 and ev["metrics"]["n"] >= 300 * len(classes)


def copy_model(name: str, dst) -> str:
    src = model_path(name)
    out = str(dst / f"{name}.onnx")
    shutil.copyfile(src, out)
    shutil.copyfile(os.path.splitext(src)[0] + ".json", str(dst / f"{name}.json"))
    return out


@pytest.mark.parametrize("name", ["furniture", "robot"])
def test_tampered_metadata_refused(name, tmp_path):
    path = copy_model(name, tmp_path)
    jpath = os.path.splitext(path)[0] + ".json"
    meta = read_meta(name)
    load_model(path)  # the untouched copy loads

    first = meta["classes"][0]
    swapped = json.loads(json.dumps(meta))
    swapped["param_names"][first] = list(reversed(swapped["param_names"][first]))
    with open(jpath, "w") as fh:
        json.dump(swapped, fh)
    with pytest.raises(ScanToCADError, match=f"{first} parameters .* differ from the registry"):
        load_model(path)

    other = dict(meta, registry_fingerprint="f" * 64)
    with open(jpath, "w") as fh:
        json.dump(other, fh)
    with pytest.raises(ScanToCADError, match="different template registry"):
        load_model(path)


@pytest.mark.parametrize("name", ["furniture", "robot"])
def test_changed_registry_refused(name, tmp_path):
    """A registry whose ranges changed after training no longer matches the shipped model."""
    model_path(name)
    with open(DEFAULT_REGISTRY, encoding="utf-8") as fh:
        data = json.load(fh)
    cls_name = load_registry().subset(name)[0].name
    entry = next(c for c in data["classes"] if c["name"] == cls_name)
    entry["params"][0]["max"] = entry["params"][0]["max"] * 1.1
    reg_path = tmp_path / "registry.json"
    reg_path.write_text(json.dumps(data))
    with pytest.raises(ScanToCADError, match="different template registry"):
        load_model(name, load_registry(str(reg_path)))


@pytest.mark.slow
def test_furniture_scores_above_floor(fresh_sets):
    model_path("furniture")
    model = load_model("furniture")
    reg = load_registry()
    pts, cls, par = fresh_sets("furniture")
    preds = model.predict(pts)
    hit = np.array([p.class_name == c for p, c in zip(preds, cls)])
    acc = hit.mean()
    wrong = {}
    for p, c in zip(preds, cls):
        if p.class_name != c:
            wrong[f"{c}->{p.class_name}"] = wrong.get(f"{c}->{p.class_name}", 0) + 1
    assert acc >= FURNITURE_MIN_ACCURACY, f"accuracy {acc:.3f} on {len(pts)} fresh clouds; confusions {wrong}"
    errs = []
    for p, c, q, h in zip(preds, cls, par, hit):
        if h:
            k = reg.get(c)
            errs.append(np.mean(np.abs(p.params - q[:len(k.params)]) / (k.highs - k.lows)))
    err = float(np.mean(errs))
    assert err <= FURNITURE_MAX_RANGE_ERROR, f"mean range-relative parameter error {err:.3f}"


def test_robot_scores_above_floor(fresh_sets):
    model_path("robot")
    model = load_model("robot")
    pts, cls, par = fresh_sets("robot")
    preds = model.predict(pts)
    assert all(p.class_name == "Robot" for p in preds)
    err = np.abs(np.stack([p.params for p in preds]) - np.stack(par)[:, :4])
    per_angle = err.mean(0)
    assert err.mean() <= ROBOT_MAX_MEAN_ANGLE_ERROR_DEG, \
        f"mean angle error {err.mean():.2f} deg (A1-A4: {np.round(per_angle, 2).tolist()}) on {len(pts)} clouds"
