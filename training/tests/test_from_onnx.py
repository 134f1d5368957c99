"""Fine-tuning from a shipped model (training.from_onnx, train --init-onnx): the .onnx weights,
their folded batch norms rebuilt, compute what onnxruntime computes; a model of another shape is
refused; a run started from them records where it started."""
from __future__ import annotations

import json
import os

import pytest
import torch

from training import export as export_mod
from training import train
from training.export import example_inputs
from training.from_onnx import load_onnx_weights

from .test_train_smoke import run_train, tiny_data  # noqa: F401  (the fixture)


@pytest.fixture(scope="module")
def tiny_onnx(tiny_data, tmp_path_factory):  # noqa: F811
    out = str(tmp_path_factory.mktemp("run"))
    run_train(*tiny_data, out, "smanet", "--epochs", "1")
    path = os.path.join(out, "tiny.onnx")
    export_mod.export(os.path.join(out, "last.pt"), path)
    return path, train.load_checkpoint(os.path.join(out, "last.pt"))["config"]


def test_loaded_weights_compute_what_onnxruntime_computes(tiny_onnx):
    path, config = tiny_onnx
    torch.manual_seed(123)  # other random weights than the exported run's
    model = train.build_model(config)
    diff = load_onnx_weights(model, path, example_inputs(config, 24, seed=5))
    assert diff <= 2e-4
    x, s = example_inputs(config, 8, seed=6)  # clouds the calibration never saw
    import onnxruntime as ort
    sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    o_logits, _ = sess.run(["logits", "params"], {"voxels": x, "size": s})
    with torch.no_grad():
        logits, _ = model(torch.from_numpy(x), torch.from_numpy(s))
    assert float((logits - torch.from_numpy(o_logits)).abs().max()) <= 2e-4


def test_a_model_of_another_width_is_refused(tiny_onnx):
    path, config = tiny_onnx
    other = dict(config, hparams=dict(config["hparams"], width=config["hparams"]["width"] * 2))
    with pytest.raises(ValueError, match="shape|fit"):
        load_onnx_weights(train.build_model(other), path, example_inputs(config, 4))


def test_train_init_onnx_starts_from_the_model(tiny_data, tiny_onnx, tmp_path):  # noqa: F811
    path, _ = tiny_onnx
    out = str(tmp_path / "fine")
    # its preprocessing comes from the model (FAST's --grid 16 is the tiny model's own)
    run_train(*tiny_data, out, "smanet", "--epochs", "1", "--init-onnx", path)
    config = train.load_checkpoint(os.path.join(out, "last.pt"))["config"]
    assert config["init_onnx"]["path"] == os.path.abspath(path) and len(config["init_onnx"]["sha256"]) == 64
    with open(os.path.join(out, "train.log"), encoding="utf-8") as fh:
        assert "weights from" in fh.read()
    with open(os.path.splitext(path)[0] + ".json", encoding="utf-8") as fh:
        assert config["preprocess"]["grid"] == json.load(fh)["training"]["preprocess"]["grid"]
