"""Train the furniture gate (addon/gate.py): P(furniture) of a cluster, apart from its fit.

    .venv/bin/python -m training.train_gate --rooms 240 --val-rooms 40 --objects 200 --pieces N
        [--cache data/gate_rooms] [--model onnx/furniture.onnx] [--out PATH]

Data: rooms from addon.rooms.make_room (seeds 350000.. for training, 360000.. for
validation; the benchmarks use 200000..299999), whose meshes come through
addon.variation.VariedEvaluate: a share of the pieces are varied templates (armrests,
cushions, castors, drawer units, things on tables) and a share are not furniture (bins,
plants, people, lamps, monitors, doors, bags, columns), beside the rooms' own clutter
(shelves, cabinets, box stacks). Margins between pieces vary down to a few cm, so chairs
stand against tables. Each room is cut by the pipeline's own segmentation
(addon.reconstruct.segment) and identified by the furniture network as the pipeline does
(identify_all, its test-time variants); a cluster is labelled furniture where at least
LABEL_SHARE of its points lie on one template or varied instance, not furniture where at
least LABEL_SHARE lie on clutter, walls or an "other" instance, and left out otherwise.
Isolated scanned objects add what rooms lack: object_scene (upholstered armchairs and sofas
against other shapes and boxes) and piece_scene (stools, bar and step stools, coffee and side
tables, boxy armchairs, templates at children's scale, against boxes and bins of their sizes),
and cut_scene (the pieces that the cut at tops and seats makes of sofas and of wide blocks).
Per-scene rows are cached (--cache, a folder per model: it is stamped with the model's
sha256), so an interrupted run resumes.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from scan_to_cad.addon import gate as gate_mod
from scan_to_cad.addon.detail import model_sha256
from scan_to_cad.addon.reconstruct import ReconstructSettings, identify_all, network_clouds, segment
from scan_to_cad.addon.registry import load_registry
from scan_to_cad.addon.variation import VariedEvaluate

LABEL_SHARE = 0.6
MODEL = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "onnx", "furniture.onnx")
TRAIN_SEED, VAL_SEED = 350000, 360000
HPARAMS = {"max_iter": 250, "learning_rate": 0.05, "max_leaf_nodes": 15, "l2_regularization": 1.0,
           "early_stopping": False, "random_state": 0}
MARGINS = (0.3, 0.12, 0.04)


def cluster_rows(seg, model, settings: ReconstructSettings, built: list | None = None):
    """(cluster, its rows of seg.pts, features()) of every cluster of a segmentation (or of
    `built`, clusters made from it), the network run as the pipeline runs it (identify_all,
    its test-time variants) and the gate features measured as the pipeline measures them,
    when features() is called."""
    built = seg.built if built is None else built
    clouds, _ = network_clouds(seg, built, np.random.default_rng(settings.seed))
    preds = identify_all(clouds, {"furniture": model}, "auto", variants=settings.test_time_variants)
    groups = [c.group for c in model.classes]

    def measured(c, local, probabilities):
        return lambda: gate_mod.cluster_features(seg.pts[local] @ seg.R.T + seg.t, probabilities, groups,
                                                 c.touches_floor, settings.seed)[0]

    for (c, _, local), per_model in zip(built, preds):
        yield c, local, measured(c, local, per_model[0][0].probabilities)


def room_rows(seed: int, evaluate, model, registry, settings: ReconstructSettings) -> dict:
    """One generated room's clusters: gate features, label (1 furniture / 0 not), the kind
    ('template', 'varied', 'other', 'clutter') and, for furniture, its group."""
    from scan_to_cad.addon import rooms

    rng = np.random.default_rng(seed)
    groups = {c.name: c.group for c in registry.classes}
    varied = VariedEvaluate(evaluate, groups, seed=seed)
    room = rooms.make_room(seed, varied, registry=registry, margin=float(rng.choice(MARGINS)),
                           sensor="laser" if rng.random() < 0.15 else "kinect")
    kinds = [varied.kind_of(inst.class_name, inst.params) for inst in room.instances]
    seg = segment(room.points.astype(np.float64), settings)
    X, y, kind, group = [], [], [], []
    if seg.built:
        labels = np.asarray(room.labels)
        for c, local, features in cluster_rows(seg, model, settings):
            lab = labels[seg.valid_idx[local]]
            counts = np.bincount(lab[lab >= 0], minlength=len(room.instances))
            j = int(np.argmax(counts)) if len(counts) else -1
            on_furniture = j >= 0 and kinds[j] != "other" and counts[j] >= LABEL_SHARE * len(lab)
            furniture_points = sum(counts[i] for i in range(len(counts)) if kinds[i] != "other")
            off_furniture = len(lab) - furniture_points >= LABEL_SHARE * len(lab)
            if not (on_furniture or off_furniture):
                continue
            X.append(features())
            y.append(int(on_furniture))
            kind.append(kinds[j] if on_furniture or (j >= 0 and counts[j] >= LABEL_SHARE * len(lab))
                        else "clutter")
            group.append(room.instances[j].group if on_furniture else "")
    return {"X": np.asarray(X, np.float64).reshape(-1, len(gate_mod.FEATURE_NAMES)), "y": np.asarray(y, np.int8),
            "kind": np.asarray(kind, dtype="U8"), "group": np.asarray(group, dtype="U8"),
            "seed": np.full(len(y), seed, np.int64)}


OBJECT_SEED = 390000


def object_scene(seed: int):
    """One isolated object on a floor between two walls, scanned: (points, labels 1 on the
    object / 0 elsewhere, is furniture, group). Upholstered armchairs and sofas (furniture
    no template resembles, addon.variation.upholstered_chair) against non-furniture shapes
    and plain boxes and cabinets (blocks without a seat)."""
    from scan_to_cad.addon import variation

    rng = np.random.default_rng(seed)
    u = rng.random()
    if u < 0.5:
        (V, F), furniture = variation.upholstered_chair(rng), True
    elif u < 0.6:
        (V, F), furniture = variation.upholstered_chair(rng, sofa=True), True
    elif u < 0.8:
        (V, F), furniture = variation.other_shape(str(rng.choice(variation.OTHER_SHAPES)), rng), False
    else:
        s = rng.uniform([0.3, 0.3, 0.3], [1.3, 0.7, 1.4])
        (V, F), furniture = variation._box([-s[0] / 2, -s[1] / 2, 0.0], [s[0] / 2, s[1] / 2, s[2]]), False
    return (*_scanned(V, F, rng), furniture)


def _scanned(V, F, rng: np.random.Generator):
    """The object (template frame) turned about z, on a floor between two walls, scanned by
    1-3 Kinect views or a laser: (points, labels 1 on the object / 0 elsewhere)."""
    from scan_to_cad.addon import scanner, variation

    a = rng.uniform(0, 2 * np.pi)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    V = V @ Rz.T
    h = 2.0 + rng.uniform(0.3, 1.0)
    shell = [variation._box([-h, -h, -0.02], [h, h, 0.0]), variation._box([-h, h, 0.0], [h, h + 0.1, 2.5]),
             variation._box([-h - 0.1, -h, 0.0], [-h, h, 2.5])]
    Vs, Fs = variation._merge([(V, F)] + shell)
    poses = scanner.random_sensor_poses(rng, 0.5 * (V.min(0) + V.max(0)), int(rng.integers(1, 4)),
                                        distance=(1.2, 2.6), height=(0.8, 1.9))
    pts, info = scanner.scan_mesh(Vs, Fs, poses, "laser" if rng.random() < 0.15 else "kinect", rng)
    prim = info["primitive_ids"]
    return pts, ((prim >= 0) & (prim < len(F))).astype(np.int32)


PIECE_SEED = 395000
#: What a piece scene holds (piece_scene): a GATE_PIECES shape, a child-scale template, or not furniture.
PIECE_KINDS = ("stool", "bar_stool", "step_stool", "boxy_armchair", "coffee_table", "side_table", "child")
PIECE_OTHER_SHARE = 0.3


def piece_scene(seed: int, evaluate, registry):
    """One isolated object on a floor between two walls, scanned as object_scene scans: furniture
    that the templates and object_scene miss (addon.variation.GATE_PIECES: stools, bar and step
    stools, boxy armchairs, coffee and side tables; and chair and table templates at children's
    scale, variation.child_scale) or, PIECE_OTHER_SHARE of the time, what is not furniture at
    their sizes (low boxes and blocks, bins, bags, plants). (points, labels, is furniture,
    group, kind). Seeds PIECE_SEED.. (their own cache rows, apart from object_scene's)."""
    from scan_to_cad.addon import variation

    rng = np.random.default_rng(seed)
    if rng.random() < PIECE_OTHER_SHARE:
        if rng.random() < 0.5:  # a box or an ottoman-like block of a stool's or a low table's size
            s = rng.uniform([0.25, 0.25, 0.2], [1.3, 0.8, 0.8])
            V, F = variation._box([-s[0] / 2, -s[1] / 2, 0.0], [s[0] / 2, s[1] / 2, s[2]])
        else:
            V, F = variation.other_shape(str(rng.choice(["bin", "bag", "plant"])), rng)
        return (*_scanned(V, F, rng), False, "", "object")
    kind = str(rng.choice(PIECE_KINDS))
    if kind == "child":
        cls = registry.get(str(rng.choice([c.name for c in registry.classes if c.group in ("chairs", "tables")])))
        V, F, _ = variation.child_scale(*evaluate(cls.name, cls.sample(rng)), rng)
        group = cls.group
    else:
        V, F = variation.gate_piece(kind, rng)
        group = variation.GATE_PIECES[kind]
    return (*_scanned(V, F, rng), True, group, kind)


CUT_SEED = 397000


def cut_scene(seed: int):
    """An upholstered sofa or armchair (furniture of the chairs group), or half of the time a wide
    box, cabinet or bench-like block (not furniture), scanned as object_scene scans: the scenes
    whose wide clusters the pipeline cuts at tops and seats (split_furniture), so that the gate
    also learns the pieces it is asked about there. (points, labels, is furniture)."""
    from scan_to_cad.addon import variation

    rng = np.random.default_rng(seed)
    if rng.random() < 0.5:
        return (*_scanned(*variation.upholstered_chair(rng, sofa=rng.random() < 0.7), rng), True)
    s = rng.uniform([0.8, 0.35, 0.35], [2.0, 0.8, 1.2])
    V, F = variation._box([-s[0] / 2, -s[1] / 2, 0.0], [s[0] / 2, s[1] / 2, s[2]])
    if rng.random() < 0.5:  # a bench or sideboard on a plinth: a top over a narrower block
        V2, F2 = variation._box([-s[0] / 2 + 0.05, -s[1] / 2 + 0.05, 0.0], [s[0] / 2 - 0.05, s[1] / 2 - 0.05, s[2] * 0.6])
        V, F = variation._merge([variation._box([-s[0] / 2, -s[1] / 2, s[2] * 0.6], [s[0] / 2, s[1] / 2, s[2]]), (V2, F2)])
    return (*_scanned(V, F, rng), False)


def cut_pieces(seg, settings: ReconstructSettings) -> list:
    """The pieces that furniture_pieces cuts of a segmentation's wide clusters, as
    Reconstruction.split_furniture cuts them: [(Cluster, voxel indices, rows of pts)]."""
    from scan_to_cad.addon.reconstruct.clusters import furniture_pieces
    from scan_to_cad.addon.reconstruct.verdicts import size_verdict

    pieces = []
    for c, vidx, _ in seg.built:
        if c.size[:2].max() < settings.split_furniture_extent:
            continue
        labels = furniture_pieces(seg.lev[vidx], settings)
        for g in np.unique(labels) if len(np.unique(labels)) > 1 else []:
            members = vidx[labels == g]
            if size_verdict(seg.lev[members], settings) is None:
                pieces.append(seg.make_cluster(members))
    return pieces


def cut_rows(seed: int, model, settings: ReconstructSettings) -> dict:
    """The cut pieces of one cut_scene, labelled as scene_rows labels (kind 'cut')."""
    return scene_rows(seed, *cut_scene(seed), "chairs", "cut", model, settings, cut=True)


def object_rows(seed: int, model, settings: ReconstructSettings) -> dict:
    """The clusters of one object_scene, labelled as room_rows labels them (kind 'upholstered'
    for furniture, 'object' for the rest)."""
    pts, on_object, furniture = object_scene(seed)
    return scene_rows(seed, pts, on_object, furniture, "chairs", "upholstered", model, settings)


def piece_rows(seed: int, evaluate, registry, model, settings: ReconstructSettings) -> dict:
    """The clusters of one piece_scene (kind: the piece's PIECE_KINDS name, 'object' for the rest)."""
    return scene_rows(seed, *piece_scene(seed, evaluate, registry), model, settings)


def scene_rows(seed: int, pts, on_object, furniture: bool, group: str, kind_name: str, model,
               settings: ReconstructSettings, cut: bool = False) -> dict:
    """The clusters of one scanned isolated object: furniture (of `group`, kind `kind_name`)
    where at least LABEL_SHARE of a cluster's points lie on the object and it is furniture,
    not furniture where the object is not or LABEL_SHARE lie off it, left out between.
    cut: the pieces that the cut at tops and seats makes of the wide clusters (cut_pieces)."""
    seg = segment(pts, settings)
    built = cut_pieces(seg, settings) if cut else seg.built
    X, y, kind = [], [], []
    if built:
        for c, local, features in cluster_rows(seg, model, settings, built):
            share = float(on_object[seg.valid_idx[local]].mean())
            if LABEL_SHARE > share > 1 - LABEL_SHARE:
                continue
            X.append(features())
            y.append(int(furniture and share >= LABEL_SHARE))
            kind.append(kind_name if y[-1] else "object")
    return {"X": np.asarray(X, np.float64).reshape(-1, len(gate_mod.FEATURE_NAMES)), "y": np.asarray(y, np.int8),
            "kind": np.asarray(kind, dtype="U13"), "group": np.asarray([group if v else "" for v in y], dtype="U8"),
            "seed": np.full(len(y), seed, np.int64)}


def _check_cache(cache: str, model_path: str) -> None:
    """Cached rows hold one network's probabilities: a cache folder is stamped with its model's
    sha256 on first use, and refused for another model (give that one its own --cache)."""
    os.makedirs(cache, exist_ok=True)
    stamp, sha = os.path.join(cache, "model.sha256"), model_sha256(model_path)
    if os.path.isfile(stamp):
        with open(stamp, encoding="utf-8") as fh:
            if fh.read().strip() != sha:
                raise SystemExit(f"{cache} holds rows of another model than {model_path}: pass another --cache")
    else:
        with open(stamp, "w", encoding="utf-8") as fh:
            fh.write(sha + "\n")


def rows_for(seeds, cache: str | None, log=print, objects: bool | str = False, model_path: str = MODEL) -> dict:
    """Rows of every scene in seeds (rooms; objects=True: object_scene; objects='pieces':
    piece_scene), each read from the cache or made (and cached)."""
    from scan_to_cad.addon.inference import load_model
    from scan_to_cad.operators.templates import Evaluator

    registry = load_registry()
    model = evaluate = None
    settings = ReconstructSettings()
    prefix = {False: "room", True: "object", "pieces": "piece", "cut": "cut"}[objects]
    if cache:
        _check_cache(cache, model_path)
    parts = []
    t0 = time.perf_counter()
    for k, seed in enumerate(seeds):
        path = os.path.join(cache, f"{prefix}_{seed}.npz") if cache else None
        if path and os.path.isfile(path):
            with np.load(path, allow_pickle=False) as z:
                parts.append({key: z[key] for key in z.files})
            continue
        if model is None:
            model = load_model(model_path, registry)
            evaluate = Evaluator(registry)
        if objects == "pieces":
            part = piece_rows(seed, evaluate, registry, model, settings)
        elif objects == "cut":
            part = cut_rows(seed, model, settings)
        elif objects:
            part = object_rows(seed, model, settings)
        else:
            part = room_rows(seed, evaluate, model, registry, settings)
        parts.append(part)
        if path:
            np.savez(path + ".tmp.npz", **part)
            os.replace(path + ".tmp.npz", path)
        log(f"{prefix} {seed} ({k + 1}/{len(seeds)}): {len(part['y'])} clusters, "
            f"{int(part['y'].sum())} furniture; {time.perf_counter() - t0:.0f} s")
    return {key: np.concatenate([p[key].astype(str) if p[key].dtype.kind == "U" else p[key] for p in parts])
            for key in parts[0]}


def report(name: str, p: np.ndarray, d: dict, threshold: float) -> dict:
    """Accuracy per kind of cluster at the threshold."""
    out = {"n": int(len(p)), "accuracy": float(np.mean((p >= threshold) == (d["y"] == 1)))}
    for kind in np.unique(d["kind"]):
        m = d["kind"] == kind
        want = d["y"][m] == 1
        out[f"{kind}_n"] = int(m.sum())
        out[f"{kind}_right"] = float(np.mean((p[m] >= threshold) == want))
    print(name, json.dumps(out))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rooms", type=int, default=240)
    ap.add_argument("--val-rooms", type=int, default=60)
    ap.add_argument("--seed", type=int, default=TRAIN_SEED)
    ap.add_argument("--val-seed", type=int, default=VAL_SEED)
    ap.add_argument("--cache", default="data/gate_rooms")
    ap.add_argument("--threshold", type=float, default=0.5)
    ap.add_argument("--objects", type=int, default=240, help="isolated object scenes (OBJECT_SEED..)")
    ap.add_argument("--pieces", type=int, default=0,
                    help="isolated stools, low tables, boxy armchairs, child-scale templates (PIECE_SEED..)")
    ap.add_argument("--cut", type=int, default=0,
                    help="scenes of sofas against wide blocks whose clusters are cut at tops and seats (CUT_SEED..)")
    ap.add_argument("--model", default=MODEL, help="the furniture network whose probabilities the gate reads")
    ap.add_argument("--out", default=None, help="gate file (default: beside --model)")
    args = ap.parse_args(argv)
    from sklearn.ensemble import HistGradientBoostingClassifier

    from scan_to_cad.training.train_detail import export_trees

    model_path = os.path.abspath(args.model)
    train = rows_for(range(args.seed, args.seed + args.rooms), args.cache, model_path=model_path)
    val = rows_for(range(args.val_seed, args.val_seed + args.val_rooms), args.cache, model_path=model_path)
    for n, first, objects in ((args.objects, OBJECT_SEED, True), (args.pieces, PIECE_SEED, "pieces"),
                              (args.cut, CUT_SEED, "cut")):
        if n:  # isolated objects, three quarters for training
            n_train = n * 3 // 4
            o_train = rows_for(range(first, first + n_train), args.cache, objects=objects, model_path=model_path)
            o_val = rows_for(range(first + n_train, first + n), args.cache, objects=objects, model_path=model_path)
            train = {k: np.concatenate([train[k], o_train[k]]) for k in train}
            val = {k: np.concatenate([val[k], o_val[k]]) for k in val}
    t = time.perf_counter()
    clf = HistGradientBoostingClassifier(**HPARAMS).fit(train["X"], train["y"])
    fit_s = time.perf_counter() - t
    baseline, trees = export_trees(clf)
    gate = gate_mod.Gate({"format": gate_mod.FORMAT, "features": list(gate_mod.FEATURE_NAMES),
                          "baseline": baseline, "trees": trees}, "(new)")
    p_val = gate.probability(val["X"])
    diff = float(np.abs(p_val - clf.predict_proba(val["X"])[:, 1]).max())
    if diff > 1e-9:
        raise SystemExit(f"the numpy evaluation of the exported trees differs from scikit-learn by {diff:g}")
    tr = report("train", gate.probability(train["X"]), train, args.threshold)
    va = report("val", p_val, val, args.threshold)
    # The group of furniture (P(chairs)), on the furniture rows alone.
    ftr, fva = train["y"] == 1, val["y"] == 1
    t = time.perf_counter()
    gclf = HistGradientBoostingClassifier(**HPARAMS).fit(train["X"][ftr], train["group"][ftr] == "chairs")
    group_fit_s = time.perf_counter() - t
    g_baseline, g_trees = export_trees(gclf)
    from scan_to_cad.addon.detail import Trees

    pg = Trees(g_baseline, g_trees).proba(val["X"][fva])
    if float(np.abs(pg - gclf.predict_proba(val["X"][fva])[:, 1]).max()) > 1e-9:
        raise SystemExit("the numpy evaluation of the exported group trees differs from scikit-learn")
    want = val["group"][fva] == "chairs"
    group_val = {"n": int(fva.sum()), "accuracy": float(np.mean((pg >= 0.5) == want))}
    for kind in np.unique(val["kind"][fva]):
        m = val["kind"][fva] == kind
        group_val[f"{kind}_right"] = float(np.mean((pg[m] >= 0.5) == want[m]))
    print("val group", json.dumps(group_val))
    out = args.out or gate_mod.gate_path(model_path)
    meta = {"format": gate_mod.FORMAT, "model": os.path.basename(model_path),
            "model_sha256": model_sha256(model_path), "features": list(gate_mod.FEATURE_NAMES),
            "baseline": baseline, "trees": trees, "threshold": args.threshold,
            "group": {"baseline": g_baseline, "trees": g_trees, "positive": "chairs"},
            "training": {"classifier": "sklearn HistGradientBoostingClassifier", "hparams": HPARAMS,
                         "train_seeds": [args.seed, args.seed + args.rooms],
                         "object_seeds": [OBJECT_SEED, OBJECT_SEED + args.objects],
                         "piece_seeds": [PIECE_SEED, PIECE_SEED + args.pieces],
                         "val_seeds": [args.val_seed, args.val_seed + args.val_rooms],
                         "label_share": LABEL_SHARE, "fit_s": round(fit_s, 2), "train": tr, "val": va,
                         "max_abs_diff_numpy_vs_sklearn": diff, "group_val": group_val,
                         "group_fit_s": round(group_fit_s, 2),
                         "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}}
    tmp = out + ".tmp"
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(meta, fh, separators=(",", ":"), default=lambda a: np.asarray(a).tolist())
    os.replace(tmp, out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
