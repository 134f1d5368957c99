"""Train the detail stage (addon/detail.py) that separates Table_1 from Table_5.

    python -m training.train_detail [--model onnx/furniture.onnx] [--count 10000] \\
        [--val-count 400] [--seed 41] [--val-seed 42] [--data-dir data] [--workers 2]

Generates (or reuses) as-scanned virtual scans of the two classes (kinect, 2048
points, like the test set), computes `addon.detail.features` and the shipped
network's logits for each, fits a boosted-tree classifier (scikit-learn
HistGradientBoosting; its fit is the only training, a few seconds), checks
that the add-on's numpy evaluation of the exported trees agrees with
scikit-learn on the validation clouds, and writes <model>.detail.json beside
the model with the training settings and the validation figures.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing as mp
import os
import time

import numpy as np

from scan_to_cad.addon import detail as detail_mod, preprocess as preprocess_mod
from scan_to_cad.addon.datagen import generate_dataset, load_shard
from scan_to_cad.addon.detail import FEATURE_NAMES, FORMAT, Trees, detail_path, features
from scan_to_cad.addon.inference import load_model, resolve_model_path
from scan_to_cad.addon.registry import load_registry

from .data import dataset_is_current

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAIR = ("Table_1", "Table_5")
N_POINTS = 2048
HPARAMS = {"max_iter": 400, "learning_rate": 0.05, "max_leaf_nodes": 31, "l2_regularization": 0.0,
           "early_stopping": False, "random_state": 0}


def dataset(out_dir: str, count: int, seed: int, workers: int, log=print) -> str:
    reg = load_registry()
    want = {"seed": seed, "mode": "as-scanned", "n_points": N_POINTS, "sensor": "kinect", "count_per_class": count}
    if dataset_is_current(out_dir, list(PAIR), want, reg):
        log(f"reusing {out_dir}")
        return out_dir
    log(f"generating {count} as-scanned clouds per class of {', '.join(PAIR)} (seed {seed}) into {out_dir}")
    generate_dataset(",".join(PAIR), count, out_dir, seed=seed, mode="as-scanned", n_points=N_POINTS,
                     workers=workers, registry=reg)
    return out_dir


def load_clouds(d: str) -> tuple[list[np.ndarray], np.ndarray]:
    with open(os.path.join(d, "manifest.json"), encoding="utf-8") as fh:
        m = json.load(fh)
    clouds, labels = [], []
    for s in m["shards"]:
        z = load_shard(os.path.join(d, s["file"]))
        clouds += list(z["points"])
        labels += [m["classes"][int(i)] for i in z["class_index"]]
    return clouds, np.array(labels)


def _features_chunk(chunk):
    return np.stack([features(c) for c in chunk])


def design_matrix(model, clouds, workers: int) -> np.ndarray:
    names = model.class_names
    a, b = names.index(PAIR[0]), names.index(PAIR[1])
    logits = np.concatenate([model.run(model.inputs(clouds[i:i + 64]))[0] for i in range(0, len(clouds), 64)])
    chunks = [clouds[i:i + 200] for i in range(0, len(clouds), 200)]
    if workers > 1:
        with mp.get_context("spawn").Pool(workers) as pool:
            F = np.concatenate(pool.map(_features_chunk, chunks))
    else:
        F = np.concatenate([_features_chunk(c) for c in chunks])
    return np.hstack([F, (logits[:, a] - logits[:, b])[:, None]]), logits[:, [a, b]]


def cached_design_matrix(model, d: str, workers: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(X, network logits of the pair, labels) of a dataset; cached in it as detail_features.npz,
    keyed by the model file and the feature code (addon/detail.py, addon/preprocess.py)."""
    h = hashlib.sha256()
    for path in (model.path, detail_mod.__file__, preprocess_mod.__file__):
        with open(path, "rb") as fh:
            h.update(fh.read())
    key = h.hexdigest()
    path = os.path.join(d, "detail_features.npz")
    if os.path.exists(path):
        with np.load(path) as z:
            if str(z["key"]) == key:
                return z["X"], z["logits"], z["labels"]
    clouds, labels = load_clouds(d)
    X, logits = design_matrix(model, clouds, workers)
    np.savez(path, key=key, X=X, logits=logits, labels=labels)
    return X, logits, labels


def export_trees(clf) -> tuple[float, list[dict]]:
    """HistGradientBoostingClassifier (binary) -> (baseline, node arrays per tree)."""
    baseline = float(np.asarray(clf._baseline_prediction).ravel()[0])
    trees = []
    for (pred,) in clf._predictors:
        n = pred.nodes
        trees.append({"feature": n["feature_idx"].astype(int).tolist(),
                      "threshold": n["num_threshold"].astype(float).tolist(),
                      "missing_left": n["missing_go_to_left"].astype(int).tolist(),
                      "left": n["left"].astype(int).tolist(), "right": n["right"].astype(int).tolist(),
                      "is_leaf": n["is_leaf"].astype(int).tolist(),
                      "value": n["value"].astype(float).tolist()})
    return baseline, trees


def main(argv=None) -> int:
    from sklearn.ensemble import HistGradientBoostingClassifier

    ap = argparse.ArgumentParser(prog="python -m training.train_detail", description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="furniture")
    ap.add_argument("--count", type=int, default=10000, help="training clouds per class")
    ap.add_argument("--val-count", type=int, default=400)
    ap.add_argument("--seed", type=int, default=41)
    ap.add_argument("--val-seed", type=int, default=42)
    ap.add_argument("--data-dir", default=os.path.join(REPO, "data"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None, help="default: <model>.detail.json beside the model")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    model = load_model(args.model, detail=False)  # the network alone: its logits are the stage's input
    tr = dataset(os.path.join(args.data_dir, f"detail_train_s{args.seed}_n{args.count}"), args.count,
                 args.seed, args.workers)
    va = dataset(os.path.join(args.data_dir, f"detail_val_s{args.val_seed}_n{args.val_count}"), args.val_count,
                 args.val_seed, args.workers)
    t_data = time.perf_counter() - t0
    Xtr, _, ytr = cached_design_matrix(model, tr, args.workers)
    Xva, lva, yva = cached_design_matrix(model, va, args.workers)
    t_feat = time.perf_counter() - t0 - t_data
    t = time.perf_counter()
    clf = HistGradientBoostingClassifier(**HPARAMS).fit(Xtr, (ytr == PAIR[0]).astype(int))
    fit_s = time.perf_counter() - t
    baseline, trees = export_trees(clf)
    ours = Trees(baseline, trees).proba(Xva)
    theirs = clf.predict_proba(Xva)[:, 1]
    diff = float(np.abs(ours - theirs).max())
    if diff > 1e-9:
        raise SystemExit(f"the numpy evaluation of the exported trees differs from scikit-learn by {diff:g}")
    yb = (yva == PAIR[0])
    net_acc = float(np.mean((lva[:, 0] > lva[:, 1]) == yb))
    acc = float(np.mean((ours > 0.5) == yb))
    out = args.out or detail_path(resolve_model_path(args.model))
    meta = {"format": FORMAT, "pair": list(PAIR), "features": list(FEATURE_NAMES), "uses_logit_difference": True,
            "model": os.path.basename(resolve_model_path(args.model)),
            "model_sha256": detail_mod.model_sha256(model.path),
            "registry_fingerprint": load_registry().fingerprint(list(PAIR)),
            "baseline": baseline, "trees": trees,
            "training": {"classifier": "sklearn HistGradientBoostingClassifier", "hparams": HPARAMS,
                         "train": {"seed": args.seed, "count_per_class": args.count, "mode": "as-scanned",
                                   "sensor": "kinect", "n_points": N_POINTS},
                         "val": {"seed": args.val_seed, "count_per_class": args.val_count},
                         "fit_s": round(fit_s, 2), "data_s": round(t_data, 1), "features_s": round(t_feat, 1),
                         "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())},
            "validation": {"n": int(len(yva)), "pair_accuracy_network": net_acc, "pair_accuracy_detail": acc,
                           "max_abs_diff_numpy_vs_sklearn": diff}}
    with open(out, "w", encoding="utf-8") as fh:
        json.dump(meta, fh, separators=(",", ":"))
    print(f"fit {fit_s:.1f} s on {len(ytr)} clouds ({len(trees)} trees); validation ({len(yva)} clouds of "
          f"{' and '.join(PAIR)}): network alone {net_acc:.4f}, with the detail stage {acc:.4f}; "
          f"numpy vs sklearn max |dP| {diff:.1e}; wrote {out} ({os.path.getsize(out) / 1e6:.1f} MB) "
          f"in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
