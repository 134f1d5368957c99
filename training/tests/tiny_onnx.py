"""Writes tests/data/tiny_furniture.onnx: a tiny real ONNX graph with the shipped
models' inputs and outputs, for the add-on's inference tests (.venv has no onnx).

    .venv-train/bin/python -m training.tests.tiny_onnx
"""
from __future__ import annotations

import os

import numpy as np
import onnx
from onnx import TensorProto, helper

from scan_to_cad.addon.preprocess import resolve_settings
from scan_to_cad.addon.registry import load_registry

OUT = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))),
                   "tests", "data", "tiny_furniture.onnx")


def write_tiny_model(path: str, n_classes: int, p_total: int, seed: int = 0) -> None:
    """logits = [size, mean(voxels)] @ W1, params = sigmoid([size, mean(voxels)] @ W2)."""
    rng = np.random.default_rng(seed)
    w1 = helper.make_tensor("w1", TensorProto.FLOAT, [8, n_classes], rng.normal(size=8 * n_classes).tolist())
    w2 = helper.make_tensor("w2", TensorProto.FLOAT, [8, p_total], rng.normal(size=8 * p_total).tolist())
    nodes = [helper.make_node("Flatten", ["voxels"], ["flat"], axis=1),
             helper.make_node("ReduceMean", ["flat"], ["mean"], axes=[1], keepdims=1),
             helper.make_node("Concat", ["size", "mean"], ["feat"], axis=1),
             helper.make_node("MatMul", ["feat", "w1"], ["logits"]),
             helper.make_node("MatMul", ["feat", "w2"], ["pre"]),
             helper.make_node("Sigmoid", ["pre"], ["params"])]
    s = resolve_settings({})
    g, c = s["grid"], len(s["channels"])
    graph = helper.make_graph(
        nodes, "tiny",
        [helper.make_tensor_value_info("voxels", TensorProto.FLOAT, ["batch", c, g, g, g]),
         helper.make_tensor_value_info("size", TensorProto.FLOAT, ["batch", 7])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["batch", n_classes]),
         helper.make_tensor_value_info("params", TensorProto.FLOAT, ["batch", p_total])],
        initializer=[w1, w2])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, path)


if __name__ == "__main__":
    classes = load_registry().subset("furniture")
    write_tiny_model(OUT, len(classes), sum(len(c.params) for c in classes))
    print("wrote", OUT)
