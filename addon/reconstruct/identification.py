"""Identification: the models' predictions per cluster in batched calls, the candidate
classes a prediction suggests, and the order the models run in (the cascade)."""
from __future__ import annotations

import math
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ..errors import Cancelled, ScanToCADError
from ..inference import RUN_CHUNK
from ..registry import Registry
from .common import Cancel
from .footprint import Frame, frame_hints
from .settings import ReconstructSettings


def _model_items(models, selected: str) -> list[tuple[str, Any]]:
    if models is None:
        raise ScanToCADError("No identification model was given")
    if isinstance(models, Mapping):
        items = list(models.items())
    elif hasattr(models, "predict"):
        items = [(getattr(models, "name", "model"), models)]
    else:
        items = [(getattr(m, "name", f"model{i}"), m) for i, m in enumerate(models)]
    if not items:
        raise ScanToCADError("No identification model was given")
    if selected != "auto":
        items = [(n, m) for n, m in items if n == selected]
        if not items:
            raise ScanToCADError(f"The model '{selected}' is not loaded")
    return items


def class_candidates(pred, settings: ReconstructSettings, registry: Registry) -> list[tuple[str, float, np.ndarray]]:
    """[(class, probability, params)] to try on a cluster: the network's choice, then up
    to max_class_candidates - 1 runners-up with probability >= candidate_probability
    (when the prediction carries every class's parameters, Prediction.all_params)."""
    out = [(str(pred.class_name), float(pred.confidence), np.asarray(pred.params, dtype=np.float64))]
    every = getattr(pred, "all_params", None)
    probs = getattr(pred, "probabilities", None)
    if every is None or probs is None or len(every) != len(probs) or settings.max_class_candidates < 2:
        return out
    ranked = sorted(zip(every, probs), key=lambda kv: -float(kv[1]))
    for name, p in ranked:
        if len(out) >= settings.max_class_candidates or float(p) < settings.candidate_probability:
            break
        if name != out[0][0] and name in registry.by_name:
            out.append((name, float(p), np.asarray(every[name], dtype=np.float64)))
    return out


def _n_classes(pred) -> int:
    probs = getattr(pred, "probabilities", None)
    return len(probs) if probs is not None else 1


def is_frame_bound(model) -> bool:
    """A model trained in its template's own frame (no canonical yaw: the robot, whose A1
    is a rotation about Z) must see a cluster turned into that frame."""
    return not bool(getattr(model, "settings", {}).get("canonical_yaw", True))


def cascade_models(items: list[tuple[str, Any]], settings: "ReconstructSettings"
                   ) -> tuple[list[tuple[str, Any]], list[tuple[str, Any]]]:
    """(first, later) of the models: with cascade_score > 0 and models of both kinds, the
    frame-bound ones (the robot) come later, run only on the clusters the others do not
    fit; otherwise every model is first."""
    if settings.cascade_score <= 0:
        return items, []
    first = [(n, m) for n, m in items if not is_frame_bound(m)]
    later = [(n, m) for n, m in items if is_frame_bound(m)]
    return (first, later) if first and later else (items, [])


def _turned(cloud: np.ndarray, yaw: float) -> np.ndarray:
    """cloud (levelled) expressed in a frame turned by `yaw` about Z (template = Rz(-yaw) levelled)."""
    c, s = math.cos(yaw), math.sin(yaw)
    out = cloud.copy()
    out[:, 0] = c * cloud[:, 0] + s * cloud[:, 1]
    out[:, 1] = -s * cloud[:, 0] + c * cloud[:, 1]
    return out


#: Network rows (clouds x test-time variants) per predict call in identify_all: the
#: onnxruntime chunk, so the rows meet the network in the same batches as in one call.
IDENTIFY_CHUNK = RUN_CHUNK


def identify_all(clouds: list[np.ndarray], models, selected: str, footprint_band: float = 0.08,
                 footprints: list[np.ndarray] | None = None,
                 frame_ok: Callable[[str, Frame], bool] | None = None,
                 variants: int = 1, cancel: Cancel | None = None,
                 bases: Mapping[str, Sequence[np.ndarray]] | None = None,
                 fit_tolerance: float = 0.2, subset_clouds: Sequence[np.ndarray] | None = None,
                 subset_models: Sequence[str] = ()) -> list[list[tuple[Any, str, Any]]]:
    """Every model's predictions per cloud, [(prediction, model name, frame hint)], in
    batched predict calls per model of IDENTIFY_CHUNK rows (clouds x variants; cancel() is
    asked between them, so Esc does not wait for a whole scene's inference). A frame-bound
    model sees each cloud turned into its four candidate template frames (frame_hints) and
    gives one prediction per frame, with that frame (yaw, x, y) as the hint for the
    placement; other models give one prediction (hint None). footprints: per cloud, the
    points whose outline gives its frame (_footprint_clouds); where one has fewer than 20,
    the cloud's lowest footprint_band metres are used. frame_ok(model name, frame): where
    given, only the frames it accepts are run through the network (the footprint check the
    placement makes anyway, made before the inference it saves); a cloud with none
    accepted keeps its first frame, for its report. variants: the network passes per cloud
    (inference.Model.outputs: the cloud and its test-time variants, averaged). bases: per
    frame-bound model, its templates' base sides, for the footprint's yaw (footprint_rect,
    with fit_tolerance). subset_models: the models whose variants are disjoint subsets
    (Model.predict with subsets): they read subset_clouds (the same clusters, more points)
    where given."""
    out: list[list[tuple[Any, str, Any]]] = [[] for _ in clouds]

    def hints(i, base):
        if footprints is not None and len(footprints[i]) >= 20:
            return frame_hints(footprints[i], math.inf, base, fit_tolerance)
        return frame_hints(clouds[i], footprint_band, base, fit_tolerance)

    for name, model in _model_items(models, selected):
        subsets = name in subset_models
        source = subset_clouds if subsets and subset_clouds is not None else clouds
        kw = {"subsets": True} if subsets else {}  # asked of a subset model's predict only
        if is_frame_bound(model):
            base = (bases or {}).get(name) or ()
            frames = [hints(i, base) for i in range(len(clouds))]
            if frame_ok is not None:
                frames = [[h for h in hs if frame_ok(name, h)] or hs[:1] for hs in frames]
            batch = [_turned(c, h[0]) for c, hs in zip(source, frames) for h in hs]
            owner = [(i, h) for i, hs in enumerate(frames) for h in hs]
        else:
            batch, owner = list(source), [(i, None) for i in range(len(clouds))]
        step = max(1, IDENTIFY_CHUNK // variants)
        preds = []
        for a in range(0, len(batch), step):
            if cancel is not None and cancel():
                raise Cancelled()
            preds += model.predict(batch[a:a + step], variants=variants, **kw)
        if len(preds) != len(batch):
            raise ScanToCADError(f"Model '{name}' returned {len(preds)} predictions for {len(batch)} clusters")
        for (i, hint), p in zip(owner, preds):
            out[i].append((p, name, hint))
    return out
