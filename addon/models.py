"""Model discovery: which identification models a reconstruction uses (the shipped
onnx/furniture.onnx and onnx/robot.onnx, or the files given). No bpy; onnxruntime loads
with the first model."""
from __future__ import annotations

import os
from typing import TYPE_CHECKING

from .errors import ScanToCADError
from .registry import Registry, load_registry

if TYPE_CHECKING:
    from .inference import Model

#: The shipped models' names (onnx/<name>.onnx); "auto" is every one of them.
MODEL_NAMES = ("furniture", "robot")


def _model_key(model: Model) -> str:
    groups = {c.group for c in model.classes}
    return "robot" if groups == {"robot"} else "furniture"


def find_models(selected: str = "auto", paths=None, registry: Registry | None = None,
                threads: int = 2) -> dict[str, Model]:
    """The identification models to use, {name: Model}.

    paths: explicit .onnx files (each needs its .json beside it); their name is
    "robot" when they cover only the robot group, else "furniture". Without
    paths the add-on's onnx/furniture.onnx and onnx/robot.onnx are loaded, those
    that exist. selected: "auto" (all) or a model name. threads: onnxruntime's per model."""
    from .inference import ONNX_DIR, load_model

    registry = registry or load_registry()
    if selected not in ("auto", *MODEL_NAMES):
        raise ScanToCADError(f"Model must be auto, furniture or robot, got '{selected}'.")
    models: dict[str, Model] = {}
    if paths:
        for p in paths:
            m = load_model(os.path.abspath(p), registry, threads=threads)
            key = _model_key(m)
            if key in models:
                key = os.path.splitext(os.path.basename(p))[0]
            models[key] = m
    else:
        # Only the shipped names: other .onnx files there (baselines, experiments) would
        # compete with them under "auto"; use them through `paths`.
        for name in MODEL_NAMES:
            p = os.path.join(ONNX_DIR, f"{name}.onnx")
            if selected in ("auto", name) and os.path.isfile(p):
                models[name] = load_model(p, registry, threads=threads)
    if selected != "auto":
        models = {k: v for k, v in models.items() if k == selected}
    if not models:
        if paths:
            raise ScanToCADError(f"None of the given model files is a '{selected}' model.")
        want = "" if selected == "auto" else f" '{selected}'"
        raise ScanToCADError(f"No trained{want} identification model is installed in {ONNX_DIR} "
                             f"(expected furniture.onnx / robot.onnx with their .json); "
                             f"pass a model file instead.")
    return models
