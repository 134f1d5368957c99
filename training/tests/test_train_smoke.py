"""Training smoke test (.venv-train): a few steps on tiny synthetic data for both
architectures, resume from a checkpoint, export to ONNX and torch/onnxruntime
agreement. No real training: each run is a couple of seconds."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

from scan_to_cad.addon.inference import load_model
from scan_to_cad.addon.registry import load_registry

from training import export as export_mod
from training import train
from training.data import layout_for, write_synthetic_dataset

FAST = ["--batch", "8", "--limit", "24", "--val-limit", "12", "--threads", "1", "--grid", "16"]


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    layout = layout_for("furniture")
    write_synthetic_dataset(str(root / "train"), layout, per_class=4, seed=11, n_points=256)
    write_synthetic_dataset(str(root / "val"), layout, per_class=2, seed=12, n_points=256,
                            scanned_fraction=1.0)
    return str(root / "train"), str(root / "val")


def run_train(data, val, out, kind, *extra):
    rc = train.main(["--data", data, "--val", val, "--model", kind, "--which", "furniture",
                     "--out", out, *FAST, "--n-points", "128", *extra])
    assert rc == 0


@pytest.mark.parametrize("kind", ["smanet", "pointnet"])
def test_train_resume_export(tiny_data, tmp_path, kind):
    data, val = tiny_data
    out = str(tmp_path / kind)
    run_train(data, val, out, kind, "--epochs", "1")
    last = torch.load(os.path.join(out, "last.pt"), map_location="cpu", weights_only=True)
    assert last["epoch"] == 1 and len(last["history"]) == 1
    rec = last["history"][0]
    assert np.isfinite(rec["loss"]) and 0.0 <= rec["val_acc"] <= 1.0 and np.isfinite(rec["val_Erm"])
    assert os.path.exists(os.path.join(out, "best.pt"))
    weights_1 = {k: v.clone() for k, v in last["model"].items()}

    # Resume: continues at epoch 2 from the saved weights and optimiser state.
    run_train(data, val, out, kind, "--epochs", "2", "--resume")
    last2 = torch.load(os.path.join(out, "last.pt"), map_location="cpu", weights_only=True)
    assert last2["epoch"] == 2
    assert [h["epoch"] for h in last2["history"]] == [1, 2]
    assert last2["history"][0] == last["history"][0]
    assert last2["optimizer"]["state"], "optimiser state lost on resume"
    changed = any(not torch.equal(weights_1[k], v) for k, v in last2["model"].items()
                  if v.dtype.is_floating_point)
    assert changed, "resumed training did not update the weights"
    with open(os.path.join(out, "train.log"), encoding="utf-8") as fh:
        assert "resuming from" in fh.read()
    with open(os.path.join(out, "history.json"), encoding="utf-8") as fh:
        assert len(json.load(fh)) == 2

    # Export: torch and onnxruntime agree; metadata loads through the add-on path.
    onnx_path = str(tmp_path / f"{kind}.onnx")
    meta = export_mod.export(os.path.join(out, "last.pt"), onnx_path)
    assert meta["export_check"]["max_abs_diff"] < 1e-4
    assert meta["architecture"] == kind and meta["training"]["epochs_done"] == 2
    model = load_model(onnx_path, load_registry())
    assert model.class_names == layout_for("furniture").names

    # Independent agreement check on other clouds, through the add-on's own preprocessing.
    ckpt = torch.load(os.path.join(out, "last.pt"), map_location="cpu", weights_only=True)
    net = train.build_model(ckpt["config"])
    net.load_state_dict(ckpt["model"])
    net.eval()
    rng = np.random.default_rng(5)
    clouds = [rng.uniform(-0.4, 0.4, (int(rng.integers(100, 900)), 3)) + [0, 0, 0.4] for _ in range(6)]
    feeds = model.inputs(clouds)
    o_logits, o_params = model.run(feeds)
    with torch.no_grad():
        t_logits, t_params = net(*(torch.from_numpy(v) for v in feeds.values()))
    assert o_logits.shape == (6, 10) and o_params.shape == (6, layout_for("furniture").p_total)
    assert np.abs(o_logits - t_logits.numpy()).max() < 1e-4
    assert np.abs(o_params - t_params.numpy()).max() < 1e-4


def test_resume_without_checkpoint_fails(tiny_data, tmp_path):
    data, val = tiny_data
    rc = train.main(["--data", data, "--val", val, "--out", str(tmp_path / "none"), "--resume", *FAST])
    assert rc == 2


def test_resume_with_a_second_data_set(tiny_data, tmp_path):
    # A fresh set added on --resume: both are loaded and the change is recorded.
    data, val = tiny_data
    extra = str(tmp_path / "extra")
    write_synthetic_dataset(extra, layout_for("furniture"), per_class=2, seed=13, n_points=256)
    out = str(tmp_path / "two")
    run_train(data, val, out, "smanet", "--epochs", "1", "--limit", "0")
    rc = train.main(["--data", data, "--data", extra, "--val", val, "--model", "smanet", "--which", "furniture",
                     "--out", out, *FAST, "--limit", "0", "--epochs", "2", "--resume"])
    assert rc == 0
    cfg = torch.load(os.path.join(out, "last.pt"), map_location="cpu", weights_only=True)["config"]
    assert cfg["data"] == [os.path.abspath(data), os.path.abspath(extra)]
    assert cfg["data_history"] == [{"until_epoch": 1, "data": os.path.abspath(data)}]
    with open(os.path.join(out, "train.log"), encoding="utf-8") as fh:
        log = fh.read()
    assert "training data changes on resume" in log and "60 training samples" in log
