"""Train the detail stages (addon/detail.py): the pair stage that separates Table_1
from Table_5, and (--params) the parameter stage that corrects the network's estimates.

    python -m training.train_detail [--model onnx/furniture.onnx] [--count 10000] \\
        [--val-count 400] [--seed 41] [--val-seed 42] [--data-dir data] [--workers 2]
    python -m training.train_detail --params [--count 5000] [--val-count 300] \\
        [--seed 47] [--val-seed 48]

Generates (or reuses) as-scanned virtual scans of the two classes (kinect, 2048
points, like the test set), computes `addon.detail.features` and the shipped
network's logits for each, fits a boosted-tree classifier (scikit-learn
HistGradientBoosting; its fit is the only training, a few seconds), checks
that the add-on's numpy evaluation of the exported trees agrees with
scikit-learn on the validation clouds, and writes <model>.detail.json beside
the model with the training settings and the validation figures.

--params: as-scanned clouds of every class of the model; per class and parameter a
boosted-tree regressor (absolute error, the training clouds drawn with weights
1/|true value| so that the loss is the paper's relative error Er) learns the
correction of the network's normalised estimate from `addon.detail.measure`, that
estimate and the class's logit; written to <model>.params.npz (node arrays and a
JSON "meta" entry), checked against scikit-learn the same way. --room-seed /
--pipeline-room-seed add clouds cut out of synthetic rooms (training.room_clusters: by
the rooms' truth / by the reconstruction's own segmentation), --room-val-seed /
--pipeline-room-val-seed validate on such clouds.

--pair A,B with --pipeline-room-seed (pair stage only): a stage for another confused pair,
learnt from the clusters the reconstruction cuts out of synthetic rooms (where the network
confuses A and B; on isolated clouds it hardly does), on the whole `measure` vector and the
pair's logit difference averaged over the test-time variants Reconstruct Scene runs;
validated on --pair-val-seed room sets; added to <model>.detail.json beside the stages
already there (a stage of the same pair is replaced).

    python -m training.train_detail --pair Chair_1,Chair_3 --pipeline-room-seed 340000 \
        --pipeline-room-seed 341000 --rooms 400 --pair-val-seed 342000 --pair-val-seed 342100 \
        --room-val-rooms 100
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
from scan_to_cad.addon.detail import FEATURE_NAMES, FORMAT, ParamStage, Trees, detail_path, features
from scan_to_cad.addon.inference import load_model, resolve_model_path
from scan_to_cad.addon.metrics import relative_floor
from scan_to_cad.addon.registry import load_registry

from .data import dataset_is_current

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAIR = ("Table_1", "Table_5")
N_POINTS = 2048
HPARAMS = {"max_iter": 400, "learning_rate": 0.05, "max_leaf_nodes": 31, "l2_regularization": 0.0,
           "early_stopping": False, "random_state": 0}


PARAM_HPARAMS = {"loss": "absolute_error", "max_iter": 200, "learning_rate": 0.1, "max_leaf_nodes": 15,
                 "early_stopping": False, "random_state": 0}


def dataset(out_dir: str, count: int, seed: int, workers: int, classes=PAIR, log=print) -> str:
    reg = load_registry()
    want = {"seed": seed, "mode": "as-scanned", "n_points": N_POINTS, "sensor": "kinect", "count_per_class": count}
    if dataset_is_current(out_dir, list(classes), want, reg):
        log(f"reusing {out_dir}")
        return out_dir
    log(f"generating {count} as-scanned clouds per class of {', '.join(classes)} (seed {seed}) into {out_dir}")
    from scan_to_cad.operators import templates  # bpy: the templates are evaluated in Blender

    generate_dataset(",".join(classes), count, out_dir, seed=seed, mode="as-scanned", n_points=N_POINTS,
                     workers=workers, registry=reg, evaluate_factory=templates.evaluate_factory(workers))
    return out_dir


def load_clouds(d: str, with_params: bool = False):
    """(clouds, class names) of a generated data set; with_params: also the true
    parameters (M, K) raw units, NaN beyond each sample's class."""
    with open(os.path.join(d, "manifest.json"), encoding="utf-8") as fh:
        m = json.load(fh)
    clouds, labels, params = [], [], []
    for s in m["shards"]:
        z = load_shard(os.path.join(d, s["file"]))
        clouds += list(z["points"])
        labels += [m["classes"][int(i)] for i in z["class_index"]]
        params.append(z["params"])
    if with_params:
        return clouds, np.array(labels), np.concatenate(params).astype(np.float64)
    return clouds, np.array(labels)


def _features_chunk(chunk):
    return np.stack([features(c) for c in chunk])


def design_matrix(model, clouds, workers: int) -> np.ndarray:
    names = model.class_names
    a, b = names.index(PAIR[0]), names.index(PAIR[1])
    logits = np.concatenate([model.run(model.inputs(clouds[i:i + 64]))[0] for i in range(0, len(clouds), 64)])
    F = map_chunks(_features_chunk, [clouds[i:i + 200] for i in range(0, len(clouds), 200)], workers)
    return np.hstack([F, (logits[:, a] - logits[:, b])[:, None]]), logits[:, [a, b]]


def cache_key(model) -> str:
    """What a cache of network outputs and measured features depends on: the model file
    and the feature code (addon/detail.py, addon/preprocess.py), as one SHA-256."""
    h = hashlib.sha256()
    for path in (model.path, detail_mod.__file__, preprocess_mod.__file__):
        with open(path, "rb") as fh:
            h.update(fh.read())
    return h.hexdigest()


def map_chunks(fn, chunks: list, workers: int) -> np.ndarray:
    """fn over chunks of clouds, in `workers` spawned processes when more than one; rows stacked."""
    if workers > 1:
        with mp.get_context("spawn").Pool(workers) as pool:
            return np.concatenate(pool.map(fn, chunks))
    return np.concatenate([fn(c) for c in chunks])


def cached_design_matrix(model, d: str, workers: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(X, network logits of the pair, labels) of a dataset; cached in it as detail_features.npz,
    keyed by the model file and the feature code (addon/detail.py, addon/preprocess.py)."""
    key = cache_key(model)
    path = os.path.join(d, "detail_features.npz")
    if os.path.exists(path):
        with np.load(path) as z:
            if str(z["key"]) == key:
                return z["X"], z["logits"], z["labels"]
    clouds, labels = load_clouds(d)
    X, logits = design_matrix(model, clouds, workers)
    np.savez(path, key=key, X=X, logits=logits, labels=labels)
    return X, logits, labels


def _measure_chunk(chunk):
    from scan_to_cad.addon.preprocess import preprocess

    return np.stack([detail_mod.measure(preprocess(c).local) for c in chunk])


def cached_param_inputs(model, d: str, workers: int) -> dict:
    """Per cloud of a data set: measure(local) (M, F), network logits and normalised params,
    class names, true raw params; cached in it as params_inputs.npz, keyed like the pair
    stage's cache (model file, addon/detail.py, addon/preprocess.py)."""
    key = cache_key(model)
    path = os.path.join(d, "params_inputs.npz")
    if os.path.exists(path):
        with np.load(path) as z:
            if str(z["key"]) == key:
                return {k: z[k] for k in z.files}
    clouds, labels, true = load_clouds(d, with_params=True)
    outs = [model.run(model.inputs(clouds[i:i + 64])) for i in range(0, len(clouds), 64)]
    F = map_chunks(_measure_chunk, [clouds[i:i + 250] for i in range(0, len(clouds), 250)], workers)
    z = {"key": np.array(key), "measured": F, "logits": np.concatenate([o[0] for o in outs]),
         "params": np.concatenate([o[1] for o in outs]), "labels": labels, "true": true}
    np.savez(path, **z)
    return z


def export_trees(est) -> tuple[float, list[dict]]:
    """A fitted HistGradientBoosting binary classifier or regressor -> (baseline, node
    arrays per tree, as detail.Trees reads them)."""
    baseline = float(np.asarray(est._baseline_prediction).ravel()[0])
    return baseline, [_node_arrays(pred) for (pred,) in est._predictors]


def fit_pair_trees(hparams: dict, X: np.ndarray, is_first: np.ndarray, Xva: np.ndarray):
    """A pair stage's classifier: fit on X (label: the pair's first class), exported, and its
    numpy evaluation checked against scikit-learn on Xva -> (baseline, trees, P(first) on
    Xva, max |difference|, fit seconds)."""
    from sklearn.ensemble import HistGradientBoostingClassifier

    t = time.perf_counter()
    clf = HistGradientBoostingClassifier(**hparams).fit(X, np.asarray(is_first).astype(int))
    fit_s = time.perf_counter() - t
    baseline, trees = export_trees(clf)
    ours = Trees(baseline, trees).proba(Xva)
    diff = float(np.abs(ours - clf.predict_proba(Xva)[:, 1]).max())
    if diff > 1e-9:
        raise SystemExit(f"the numpy evaluation of the exported trees differs from scikit-learn by {diff:g}")
    return baseline, trees, ours, diff, fit_s


def _node_arrays(pred) -> dict:
    n = pred.nodes
    return {"feature": n["feature_idx"].astype(int), "threshold": n["num_threshold"].astype(float),
            "missing_left": n["missing_go_to_left"].astype(int), "left": n["left"].astype(int),
            "right": n["right"].astype(int), "is_leaf": n["is_leaf"].astype(int), "value": n["value"].astype(float)}


def pack(baselines: list[float], tree_lists: list[list[dict]]) -> dict:
    """One class's regressors (one per parameter) -> the (n_trees, max_nodes) arrays of
    the parameter-stage file, with each tree's output index and the baselines."""
    flat = [(j, t) for j, trees in enumerate(tree_lists) for t in trees]
    n = max(len(t["is_leaf"]) for _, t in flat)
    out = {"feature": np.zeros((len(flat), n), np.int16), "threshold": np.zeros((len(flat), n)),
           "missing_left": np.zeros((len(flat), n), bool), "left": np.zeros((len(flat), n), np.int16),
           "right": np.zeros((len(flat), n), np.int16), "is_leaf": np.ones((len(flat), n), bool),
           "value": np.zeros((len(flat), n))}
    for i, (_, t) in enumerate(flat):
        k = len(t["is_leaf"])
        for key, arr in out.items():
            arr[i, :k] = t[key]
    out["output"] = np.array([j for j, _ in flat], np.int16)
    out["baseline"] = np.asarray(baselines, np.float64)
    return out


def relative_error(model, ci: int, norm: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Er (training.metrics) of normalised estimates of class ci against true raw values."""
    c = model.classes[ci]
    raw = c.lows + np.clip(norm, 0.0, 1.0) * (c.highs - c.lows)
    return np.abs(raw - true) / np.maximum(np.abs(true), relative_floor(c))


# Room-cloud validation sets: (key prefix in the validation record, name in the log).
ROOM_VALS = {"val": ("rooms_", "room clouds"), "pipeline_val": ("pipeline_rooms_", "pipeline room clouds")}


def room_set(data_dir: str, seed: int, n_rooms: int, pipeline: bool = False) -> str:
    """The room-cloud data set of rooms seed.. seed + n_rooms - 1 (training.room_clusters: cut
    by the truth, or with `pipeline` by the reconstruction) in data_dir, generated if missing."""
    from . import room_clusters

    reg = load_registry()
    names = [c.name for c in room_clusters.room_classes(reg)]
    n_points = room_clusters.default_n_points(pipeline)
    d = os.path.join(data_dir, f"params_rooms_{'pipeline_' if pipeline else ''}s{seed}_r{n_rooms}")
    if dataset_is_current(d, names, room_clusters.set_settings(seed, n_rooms, n_points, pipeline), reg):
        print(f"reusing {d}")
    else:
        room_clusters.generate(d, seed, n_rooms, n_points, pipeline=pipeline)
    return d


def room_data_dirs(args, which: str) -> dict:
    """--room-seed S (repeatable) / --room-val-seed: room-cloud data sets cut by the truth,
    --pipeline-room-seed / --pipeline-room-val-seed: cut by the reconstruction
    (training.room_clusters, --rooms / --room-val-rooms rooms each), generated where missing."""
    def one(seed, n_rooms, pipeline=False):
        return room_set(args.data_dir, seed, n_rooms, pipeline)
    given = args.room_seed or args.room_val_seed is not None or args.pipeline_room_seed or \
        args.pipeline_room_val_seed is not None
    if given and which != "furniture":
        raise SystemExit("room clouds are furniture rooms: --room-seed is for the furniture model")
    return {"train": [one(s, args.rooms) for s in (args.room_seed or [])]
            + [one(s, args.rooms, True) for s in (args.pipeline_room_seed or [])],
            "val": one(args.room_val_seed, args.room_val_rooms) if args.room_val_seed is not None else None,
            "pipeline_val": (one(args.pipeline_room_val_seed, args.room_val_rooms, True)
                             if args.pipeline_room_val_seed is not None else None)}


def train_params(args) -> int:
    """--params: fit, check and write the parameter stage."""
    from sklearn.ensemble import HistGradientBoostingRegressor

    t0 = time.perf_counter()
    model = load_model(args.model, detail=False)
    names = model.class_names
    count, val_count = args.count or 5000, args.val_count or 300
    seeds = list(args.seed or [47])
    val_seed = args.val_seed if args.val_seed is not None else 48
    which = os.path.splitext(os.path.basename(resolve_model_path(args.model)))[0]
    # One data set per training seed (a second seed adds data without regenerating the first).
    trs = [dataset(os.path.join(args.data_dir, f"params_{which}_train_s{seed}_n{count}"), count, seed, args.workers,
                   names) for seed in seeds]
    va = dataset(os.path.join(args.data_dir, f"params_{which}_val_s{val_seed}_n{val_count}"), val_count, val_seed,
                 args.workers, names)
    room_dirs = room_data_dirs(args, which)
    relative = args.weighting == "relative"
    t_data = time.perf_counter() - t0
    parts = [cached_param_inputs(model, tr, args.workers) for tr in trs]
    # Room clouds (training.room_clusters) beside the isolated ones, their rows drawn
    # --room-weight times as often.
    parts += [cached_param_inputs(model, d, args.workers) for d in room_dirs["train"]]
    for i, p in enumerate(parts):
        p["domain_weight"] = np.full(len(p["labels"]), 1.0 if i < len(trs) else args.room_weight)
    T = {k: np.concatenate([p[k] for p in parts]) for k in parts[0] if k != "key"}
    V = cached_param_inputs(model, va, args.workers)
    room_vals = {key: cached_param_inputs(model, room_dirs[key], args.workers)
                 for key in ("val", "pipeline_val") if room_dirs[key]}  # rooms_* / pipeline_rooms_*
    t_feat = time.perf_counter() - t0 - t_data
    arrays, classes, validation, fit_s, max_diff = {}, {}, {}, 0.0, 0.0
    n_meas = len(detail_mod.MEASURED_NAMES)
    # --ablate-features: measured features left out (held constant), to see what they earn.
    ablated = [i for i, n in enumerate(detail_mod.MEASURED_NAMES)
               if any(n.startswith(pre) for pre in args.ablate_features or [])]
    if args.ablate_features:
        print(f"ablated: {len(ablated)} measured features starting with {', '.join(args.ablate_features)}")
    stage_trees = {}
    for ci, c in enumerate(model.classes):
        a, b = model.slices[ci]
        k = b - a

        def rows(z):
            s = z["labels"] == c.name
            net = np.clip(z["params"][s, a:b].astype(np.float64), 0.0, 1.0)
            X = np.stack([ParamStage.inputs(f, p, l) for f, p, l in
                          zip(z["measured"][s], net, z["logits"][s, ci])])
            X[:, ablated] = 0.0  # a constant: the trees never split on them
            return X, net, z["true"][s, :k]
        Xt, nt, yt = rows(T)
        dw = T["domain_weight"][T["labels"] == c.name]
        Xv, nv, yv = rows(V)
        target = (yt - c.lows) / (c.highs - c.lows) - nt
        floor = relative_floor(c)
        baselines, tree_lists, sk = [], [], np.zeros_like(nv)
        t = time.perf_counter()
        for j in range(k):
            # Drawing the training rows with weight 1/max(|true|, floor) makes the absolute
            # error the relative error Er (scikit-learn's own sample_weight is ~80x slower here);
            # --weighting absolute (the robot, judged by its angle errors) draws them uniformly.
            w = (1.0 / np.maximum(np.abs(yt[:, j]), floor[j]) if relative else np.ones(len(yt))) * dw
            idx = np.random.default_rng(1000 * ci + j).choice(len(w), len(w), p=w / w.sum())
            reg = HistGradientBoostingRegressor(**PARAM_HPARAMS).fit(Xt[idx], target[idx, j])
            base, trees = export_trees(reg)
            baselines.append(base)
            tree_lists.append(trees)
            sk[:, j] = reg.predict(Xv)
        fit_s += time.perf_counter() - t
        packed = pack(baselines, tree_lists)
        stage = Trees.from_packed(packed["baseline"], packed, packed["output"], k)
        ours = stage.raw_outputs(Xv)
        max_diff = max(max_diff, float(np.abs(ours - sk).max()))
        refined = np.clip(nv + ours, 0.0, 1.0)
        er_net, er_new = relative_error(model, ci, nv, yv), relative_error(model, ci, refined, yv)
        span = c.highs - c.lows
        truth = (yv - c.lows) / span
        ea_net, ea_new = np.abs(nv - truth) * span, np.abs(refined - truth) * span
        validation[c.name] = {"n": int(len(yv)), "Er_network": dict(zip(c.param_names, er_net.mean(0).round(5).tolist())),
                              "Er_stage": dict(zip(c.param_names, er_new.mean(0).round(5).tolist())),
                              "Ea_network": dict(zip(c.param_names, ea_net.mean(0).round(5).tolist())),
                              "Ea_stage": dict(zip(c.param_names, ea_new.mean(0).round(5).tolist())),
                              "Erm_network": float(er_net.mean()), "Erm_stage": float(er_new.mean())}
        for key, VR in room_vals.items():  # the room clouds' validation sets
            if not (VR["labels"] == c.name).any():
                continue
            pre, label = ROOM_VALS[key]
            Xr, nr, yr = rows(VR)
            r_ours = stage.raw_outputs(Xr)
            er_rnet = relative_error(model, ci, nr, yr)
            er_rnew = relative_error(model, ci, np.clip(nr + r_ours, 0.0, 1.0), yr)
            validation[c.name].update({pre + "n": int(len(yr)), pre + "Erm_network": float(er_rnet.mean()),
                                       pre + "Erm_stage": float(er_rnew.mean())})
            print(f"{c.name}: {label} ({len(yr)}) Er {er_rnet.mean():.4f} -> "
                  f"{er_rnew.mean():.4f}")
        print(f"{c.name}: validation Er {er_net.mean():.4f} -> {er_new.mean():.4f}; mean abs error (raw units) "
              + ", ".join(f"{p} {x:.4g} -> {y:.4g}" for p, x, y in zip(c.param_names, ea_net.mean(0), ea_new.mean(0)))
              + f" ({time.perf_counter() - t:.0f} s)", flush=True)
        arrays.update({f"{c.name}/{key}": v for key, v in packed.items()})
        classes[c.name] = k
        stage_trees[c.name] = len(packed["output"])
    if max_diff > 1e-9:
        raise SystemExit(f"the numpy evaluation of the exported trees differs from scikit-learn by {max_diff:g}")
    erm_net = float(np.mean([v["Erm_network"] for v in validation.values()]))
    erm_new = float(np.mean([v["Erm_stage"] for v in validation.values()]))
    rooms_vals = {}
    for key in room_vals:
        pre, label = ROOM_VALS[key]
        seen = [v for v in validation.values() if pre + "Erm_stage" in v]
        rooms_vals[key] = {"Erm_network": float(np.mean([v[pre + "Erm_network"] for v in seen])),
                           "Erm_stage": float(np.mean([v[pre + "Erm_stage"] for v in seen])), "classes": len(seen),
                           "dir": os.path.relpath(room_dirs[key], REPO)}
        print(f"{label} validation Erm: network {rooms_vals[key]['Erm_network']:.4f}, "
              f"with the parameter stage {rooms_vals[key]['Erm_stage']:.4f}")
    out = args.out or detail_mod.params_path(resolve_model_path(args.model))
    meta = {"format": detail_mod.PARAMS_FORMAT, "features": list(detail_mod.MEASURED_NAMES),
            "inputs": f"measure(local) ({n_meas}), the class's normalised network estimate (clipped), its logit",
            "classes": classes, "model": os.path.basename(resolve_model_path(args.model)),
            "model_sha256": detail_mod.model_sha256(model.path),
            "registry_fingerprint": load_registry().fingerprint(names),
            "training": {"regressor": "sklearn HistGradientBoostingRegressor, one per parameter",
                         "hparams": PARAM_HPARAMS,
                         "weighting": ("rows drawn with p ~ 1/max(|true|, floor)" if relative else "rows drawn uniformly"),
                         "train": {"seeds": seeds, "count_per_class": count * len(seeds), "mode": "as-scanned",
                                   "sensor": "kinect", "n_points": N_POINTS,
                                   "dirs": [os.path.relpath(tr, REPO) for tr in trs]},
                         "val": {"seed": val_seed, "count_per_class": val_count, "dir": os.path.relpath(va, REPO)},
                         "rooms": {"dirs": [os.path.relpath(d, REPO) for d in room_dirs["train"]],
                                   "count": int(sum(len(p["labels"]) for p in parts[len(trs):])),
                                   "weight": args.room_weight, "validation": rooms_vals.get("val"),
                                   "pipeline_validation": rooms_vals.get("pipeline_val")},
                         "ablated_features": [detail_mod.MEASURED_NAMES[i] for i in ablated],
                         "trees": stage_trees, "fit_s": round(fit_s, 1), "data_s": round(t_data, 1),
                         "features_s": round(t_feat, 1), "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())},
            "validation": {"per_class": validation, "Erm_network": erm_net, "Erm_stage": erm_new,
                           "max_abs_diff_numpy_vs_sklearn": max_diff}}
    tmp = out + ".tmp.npz"
    np.savez_compressed(tmp, meta=np.array(json.dumps(meta)), **arrays)
    os.replace(tmp, out)
    print(f"fit {fit_s:.0f} s; validation Erm (true class, {sum(v['n'] for v in validation.values())} clouds): "
          f"network {erm_net:.4f}, with the parameter stage {erm_new:.4f}; numpy vs sklearn max diff "
          f"{max_diff:.1e}; wrote {out} ({os.path.getsize(out) / 1e6:.1f} MB) in {time.perf_counter() - t0:.0f} s")
    return 0


def write_stage(out: str, model, model_arg: str, stage: dict) -> int:
    """Write one pair stage into the detail file `out`, beside the stages of other pairs
    already there for the same model (one of the same pair is replaced): a single stage is
    written as before (its fields at the top level), several as {"stages": [...]}.
    Returns the number of stages written."""
    sha = detail_mod.model_sha256(model.path)
    pair = tuple(stage["pair"])
    stages = []
    if os.path.exists(out):
        with open(out, encoding="utf-8") as fh:
            old = json.load(fh)
        if old.get("model_sha256") == sha:
            stages = [{k: v for k, v in st.items() if k not in ("format", "model", "model_sha256")}
                      for st in (old["stages"] if "stages" in old else [old])]
            stages = [st for st in stages if tuple(st["pair"]) != pair]
            clash = [c for st in stages for c in st["pair"] if c in pair]
            if clash:
                raise SystemExit(f"{clash} already belong to another pair stage in {out}")
    top = {"format": FORMAT, "model": os.path.basename(resolve_model_path(model_arg)), "model_sha256": sha}
    meta = dict(top, **stage) if not stages else dict(top, stages=stages + [stage])
    tmp = out + ".tmp"
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(meta, fh, separators=(",", ":"))
    os.replace(tmp, out)
    return len(stages) + 1


ROOM_PAIR_HPARAMS = {"max_iter": 200, "learning_rate": 0.05, "max_leaf_nodes": 15, "l2_regularization": 0.0,
                     "early_stopping": False, "random_state": 0}


def room_pair_inputs(model, d: str, pair: tuple[str, str], variants: int) -> dict:
    """Per cloud of a room data set whose class is in `pair`: measure(local), the network's
    logits averaged over `variants` test-time variants (as Reconstruct Scene runs it), the
    label; cached in it as pair_inputs_<A>_<B>_v<n>.npz, keyed like the other caches."""
    key = cache_key(model)
    path = os.path.join(d, f"pair_inputs_{pair[0]}_{pair[1]}_v{variants}.npz")
    if os.path.exists(path):
        with np.load(path) as z:
            if str(z["key"]) == key:
                return {k: z[k] for k in z.files}
    clouds, labels = load_clouds(d)
    keep = [i for i, c in enumerate(labels) if c in pair]
    clouds, labels = [clouds[i] for i in keep], labels[keep]
    meas, logits = [], []
    for a in range(0, len(clouds), 32):
        lg, _, locals_ = model.network(clouds[a:a + 32], variants)
        logits.append(lg)
        meas += [detail_mod.measure(p) for p in locals_]
    z = {"key": np.array(key), "measured": np.array(meas), "logits": np.concatenate(logits), "labels": labels}
    np.savez(path, **z)
    return z


def train_room_pair(args, pair: tuple[str, str]) -> int:
    """--pair A,B --pipeline-room-seed S...: fit, check and add a pair stage learnt on room clusters."""
    from scan_to_cad.addon.reconstruct import ReconstructSettings

    from . import room_clusters

    t0 = time.perf_counter()
    model = load_model(args.model, detail=False)
    names = model.class_names
    missing = [c for c in pair if c not in names]
    if missing or pair[0] == pair[1]:
        raise SystemExit(f"--pair needs two different classes of the model, got {pair}")
    if not args.pipeline_room_seed or not args.pair_val_seed:
        raise SystemExit("--pair needs --pipeline-room-seed (training rooms) and --pair-val-seed (validation rooms)")
    variants = ReconstructSettings().test_time_variants
    reg = load_registry()
    trs = [room_set(args.data_dir, s, args.rooms, True) for s in args.pipeline_room_seed]
    vas = [room_set(args.data_dir, s, args.room_val_rooms, True) for s in args.pair_val_seed]
    t_data = time.perf_counter() - t0
    a, b = names.index(pair[0]), names.index(pair[1])

    def design(dirs):
        parts = [room_pair_inputs(model, d, pair, variants) for d in dirs]
        M = np.concatenate([p["measured"] for p in parts])
        L = np.concatenate([p["logits"] for p in parts])
        y = np.concatenate([p["labels"] for p in parts])
        return np.hstack([M, (L[:, a] - L[:, b])[:, None]]), L, y
    Xtr, _, ytr = design(trs)
    Xva, lva, yva = design(vas)
    short = [c for c in pair if not (ytr == c).any()]
    if short or not len(yva):
        raise SystemExit(f"the room sets hold no clusters of {short or 'either class'} "
                         f"({'training' if short else 'validation'}); give more rooms")
    t_feat = time.perf_counter() - t0 - t_data
    baseline, trees, ours, diff, fit_s = fit_pair_trees(ROOM_PAIR_HPARAMS, Xtr, ytr == pair[0], Xva)
    yb = yva == pair[0]
    top = lva.argmax(axis=1)
    in_pair = np.isin(top, [a, b])  # where the stage acts: the network's top class is one of the pair
    net_acc = float(np.mean((lva[:, a] > lva[:, b]) == yb))
    acc = float(np.mean((ours > 0.5) == yb))
    net_in = float(np.mean((lva[in_pair, a] > lva[in_pair, b]) == yb[in_pair]))
    acc_in = float(np.mean((ours[in_pair] > 0.5) == yb[in_pair]))
    stage = {"pair": list(pair), "features": list(detail_mod.MEASURED_NAMES), "uses_logit_difference": True,
             "logit_variants": variants,
             "registry_fingerprint": reg.fingerprint(list(pair)),
             "baseline": baseline, "trees": [{k: v.tolist() for k, v in tr.items()} for tr in trees],
             "training": {"classifier": "sklearn HistGradientBoostingClassifier", "hparams": ROOM_PAIR_HPARAMS,
                          "train": {"mode": room_clusters.PIPELINE_MODE, "seeds": args.pipeline_room_seed,
                                    "rooms_per_seed": args.rooms, "clouds": int(len(ytr)),
                                    "per_class": {c: int(np.sum(ytr == c)) for c in pair},
                                    "dirs": [os.path.relpath(d, REPO) for d in trs]},
                          "val": {"seeds": args.pair_val_seed, "rooms_per_seed": args.room_val_rooms,
                                  "dirs": [os.path.relpath(d, REPO) for d in vas]},
                          "fit_s": round(fit_s, 2), "data_s": round(t_data, 1), "features_s": round(t_feat, 1),
                          "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())},
             "validation": {"n": int(len(yva)), "pair_accuracy_network": net_acc, "pair_accuracy_detail": acc,
                            "n_top_in_pair": int(in_pair.sum()), "top_in_pair_accuracy_network": net_in,
                            "top_in_pair_accuracy_detail": acc_in, "max_abs_diff_numpy_vs_sklearn": diff}}
    out = args.out or detail_path(resolve_model_path(args.model))
    n_stages = write_stage(out, model, args.model, stage)
    print(f"fit {fit_s:.1f} s on {len(ytr)} room clusters ({len(trees)} trees); validation ({len(yva)} room "
          f"clusters of {' and '.join(pair)}): pair accuracy network {net_acc:.4f}, with the stage {acc:.4f}; "
          f"where the network's top class is one of them ({int(in_pair.sum())}): {net_in:.4f} -> {acc_in:.4f}; "
          f"numpy vs sklearn max |dP| {diff:.1e}; wrote {out} ({n_stages} stages) "
          f"in {time.perf_counter() - t0:.0f} s")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m training.train_detail", description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="furniture")
    ap.add_argument("--params", action="store_true", help="train the parameter stage instead of the pair stage")
    ap.add_argument("--count", type=int, default=None, help="training clouds per class (10000; --params 5000)")
    ap.add_argument("--val-count", type=int, default=None, help="(400; --params 300)")
    ap.add_argument("--seed", type=int, action="append", default=None,
                    help="(41; --params 47; --params takes it more than once: one data set of --count per seed)")
    ap.add_argument("--val-seed", type=int, default=None, help="(42; --params 48)")
    ap.add_argument("--weighting", choices=("relative", "absolute"), default="relative",
                    help="--params: fit the relative error Er (furniture) or the absolute error (the robot's angles)")
    ap.add_argument("--room-seed", type=int, action="append", default=None,
                    help="--params: add room clouds (training.room_clusters, --rooms rooms from this seed; repeatable)")
    ap.add_argument("--room-val-seed", type=int, default=None, help="--params: room clouds to validate on")
    ap.add_argument("--pipeline-room-seed", type=int, action="append", default=None,
                    help="--params: add room clouds cut by the reconstruction (room_clusters --pipeline; repeatable)")
    ap.add_argument("--pipeline-room-val-seed", type=int, default=None,
                    help="--params: room clouds cut by the reconstruction to validate on")
    ap.add_argument("--rooms", type=int, default=800, help="rooms per --room-seed data set (800)")
    ap.add_argument("--room-val-rooms", type=int, default=150, help="rooms of the --room-val-seed data set (150)")
    ap.add_argument("--room-weight", type=float, default=1.0,
                    help="--params: room clouds' rows are drawn this many times as often as isolated ones")
    ap.add_argument("--ablate-features", action="append", default=None, metavar="PREFIX",
                    help="--params: train without the measured features whose names start with PREFIX "
                         "(repeatable; they are held constant), to measure what they add")
    ap.add_argument("--data-dir", default=os.path.join(REPO, "data"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None, help="default: <model>.detail.json beside the model")
    ap.add_argument("--pair", default=None, metavar="A,B",
                    help="pair stage of these two classes from room clusters (with --pipeline-room-seed)")
    ap.add_argument("--pair-val-seed", type=int, action="append", default=None,
                    help="--pair: pipeline room sets to validate on (--room-val-rooms rooms each)")
    args = ap.parse_args(argv)
    if args.params:
        return train_params(args)
    if args.pair is not None and tuple(args.pair.split(",")) != PAIR:
        return train_room_pair(args, tuple(args.pair.split(",")))
    args.count, args.val_count = args.count or 10000, args.val_count or 400
    if args.seed and len(args.seed) > 1:
        raise SystemExit("the pair stage takes one --seed")
    args.seed = 41 if not args.seed else args.seed[0]
    args.val_seed = 42 if args.val_seed is None else args.val_seed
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
    baseline, trees, ours, diff, fit_s = fit_pair_trees(HPARAMS, Xtr, ytr == PAIR[0], Xva)
    yb = (yva == PAIR[0])
    net_acc = float(np.mean((lva[:, 0] > lva[:, 1]) == yb))
    acc = float(np.mean((ours > 0.5) == yb))
    out = args.out or detail_path(resolve_model_path(args.model))
    stage = {"pair": list(PAIR), "features": list(FEATURE_NAMES), "uses_logit_difference": True,
             "registry_fingerprint": load_registry().fingerprint(list(PAIR)),
             "baseline": baseline, "trees": [{k: v.tolist() for k, v in t.items()} for t in trees],
             "training": {"classifier": "sklearn HistGradientBoostingClassifier", "hparams": HPARAMS,
                          "train": {"seed": args.seed, "count_per_class": args.count, "mode": "as-scanned",
                                    "sensor": "kinect", "n_points": N_POINTS},
                          "val": {"seed": args.val_seed, "count_per_class": args.val_count},
                          "fit_s": round(fit_s, 2), "data_s": round(t_data, 1), "features_s": round(t_feat, 1),
                          "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())},
             "validation": {"n": int(len(yva)), "pair_accuracy_network": net_acc, "pair_accuracy_detail": acc,
                            "max_abs_diff_numpy_vs_sklearn": diff}}
    write_stage(out, model, args.model, stage)
    print(f"fit {fit_s:.1f} s on {len(ytr)} clouds ({len(trees)} trees); validation ({len(yva)} clouds of "
          f"{' and '.join(PAIR)}): network alone {net_acc:.4f}, with the detail stage {acc:.4f}; "
          f"numpy vs sklearn max |dP| {diff:.1e}; wrote {out} ({os.path.getsize(out) / 1e6:.1f} MB) "
          f"in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
