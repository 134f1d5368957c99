"""The paper's metrics (Sect. 5.1, Eqs. 13-14), shared by training and evaluation."""
from __future__ import annotations

import numpy as np

from scan_to_cad.addon.metrics import relative_floor  # noqa: F401 (Er's floor, one definition; re-exported)

from .data import Layout


def denormalise(params_norm: np.ndarray, layout: Layout) -> np.ndarray:
    """(B, P_total) normalised network output -> raw units, clipped to the registry ranges."""
    lows, highs = layout.lows, layout.highs
    return lows + np.clip(params_norm, 0.0, 1.0) * (highs - lows)


def compute_metrics(cls_true: np.ndarray, logits: np.ndarray, params_norm: np.ndarray,
                    raw_true: np.ndarray, layout: Layout) -> dict:
    """Accuracy, confusion matrix and the per class / parameter errors.

    cls_true: (M,) int; logits: (M, n_classes); params_norm: (M, P_total);
    raw_true: (M, P_total) raw units, NaN outside each sample's class slice.
    Parameter errors use the true class's slice of the prediction (estimation
    quality separately from identification, as in the paper's tables).
    Er = |p_pred - p_true| / max(|p_true|, floor); Ea in mm (distances) or deg."""
    n = len(layout.classes)
    pred = logits.argmax(1)
    conf = np.zeros((n, n), dtype=np.int64)
    np.add.at(conf, (cls_true, pred), 1)
    raw_pred = denormalise(params_norm, layout)
    abs_err = np.abs(raw_pred - raw_true)
    rel_err = abs_err / np.maximum(np.abs(raw_true), relative_floor(layout))
    per_class = {}
    er_means, ea_means = [], []
    for ci, c in enumerate(layout.classes):
        sel = cls_true == ci
        if not sel.any():
            continue
        a, b = layout.slices[ci]
        scale = np.array([1000.0 if p.unit == "m" else 1.0 for p in c.params])
        er = rel_err[sel, a:b].mean(0)
        ea = (abs_err[sel, a:b] * scale).mean(0)
        per_class[c.name] = {"n": int(sel.sum()), "accuracy": float((pred[sel] == ci).mean()),
                             "Er_avg": {p.name: float(v) for p, v in zip(c.params, er)},
                             "Ea_avg": {p.name: float(v) for p, v in zip(c.params, ea)},
                             "units": {p.name: ("mm" if p.unit == "m" else "deg") for p in c.params}}
        er_means.append(er.mean())
        ea_means.append(ea.mean())
    return {"accuracy": float((pred == cls_true).mean()), "confusion": conf.tolist(),
            "Erm": float(np.mean(er_means)), "Eam": float(np.mean(ea_means)),
            "per_class": per_class, "n": int(len(cls_true))}
