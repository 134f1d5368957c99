"""The paper's tables on our data: SMA-Net (shipped ONNX, through the add-on's
inference path) beside the PointNet-style baseline, on a fresh as-scanned test set.

    .venv-train/bin/python -m training.evaluate \\
        [--furniture runs/furniture_smanet/best.pt] [--baseline runs/furniture_pointnet/best.pt] \\
        [--robot runs/robot_smanet/best.pt] [--onnx-dir onnx] [--test-count 300] [--seed 777000]

--furniture / --robot CKPT: export that checkpoint to <onnx-dir>/<name>.onnx (+ .json)
first (training.export, with its torch/onnxruntime agreement check); without it the
model already in <onnx-dir> is evaluated. The SMA-Net numbers always come from the
ONNX file through addon.inference (load_model + Model.inputs/run, what Model.predict
does), 2 onnxruntime threads. --baseline CKPT: the PointNet baseline, metrics from
the torch checkpoint on the same clouds, speed from a temporary ONNX export through
the same add-on path.

Test sets: addon.datagen.generate_dataset, mode as-scanned, kinect, 2048 points,
--test-count per class, furniture seed --seed, robot seed --seed + 1 (both must be
>= 777000; the per-sample seeds are checked to be disjoint from every training and
validation set the checkpoints name). Cached in --cache-dir and reused when the
settings match. Writes docs/results.md between <!-- evaluate:start/end --> (targets and
headline figures; the confusion matrices and per-parameter tables in the same section of
docs/results_detail.md) and the "evaluation" entry of each evaluated model's metadata JSON.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import shlex
import sys
import tempfile
import time

import numpy as np
import torch

from scan_to_cad.addon.datagen import generate_dataset
from scan_to_cad.addon.errors import ScanToCADError
from scan_to_cad.addon.inference import Model, Outputs, load_model
from scan_to_cad.addon.reconstruct import ReconstructSettings
from scan_to_cad.addon.registry import load_registry

from . import export as export_mod
from .data import Layout, Samples, dataset_is_current, layout_for, load_dataset, make_inputs
from .metrics import compute_metrics, relative_floor
from .results_doc import RESULTS as RESULTS_MD, detail_link, machine_info, update_with_detail
from .room_clusters import ROOM_MODES
from .train import build_model, load_checkpoint, predict

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MIN_SEED = 777000
N_POINTS = 2048
SENSOR = "kinect"
TARGETS = {"accuracy": 0.99, "Erm": 0.02, "robot_mae_deg": 2.0, "ms_per_object": 10.0}
THREADS = 2
# The test-time variants Reconstruct Scene runs the networks with, also reported here.
TEST_TIME_VARIANTS = ReconstructSettings().test_time_variants
#: The paper's furniture numbers that survived text extraction (../shared/paper/NOTES.md):
#: (class, parameter) -> (PointNet2-dagger Er, Ea, SMA-Net Er, Ea); Ea in mm or deg.
PAPER = {
    ("Table_3", "upLength"): (0.014, 12.90, 0.005, 4.56), ("Table_3", "downLength"): (0.019, 10.16, 0.009, 4.57),
    ("Table_3", "legHigh"): (0.012, 6.15, 0.004, 1.79), ("Table_3", "legDia"): (0.047, 6.03, 0.017, 2.34),
    ("Table_5", "width"): (0.024, 19.63, 0.009, 7.14), ("Table_5", "length"): (0.014, 15.69, 0.008, 9.28),
    ("Table_5", "high"): (0.010, 7.87, 0.003, 2.12), ("Table_5", "radius"): (0.323, 71.72, 0.029, 5.29),
    ("Table_6", "high"): (0.011, 8.50, 0.003, 2.68), ("Table_6", "dia"): (0.017, 14.50, 0.011, 9.08),
    ("Table_6", "leg_angle"): (0.028, 2.59, 0.014, 1.32), ("Table_6", "support_dis"): (0.083, 18.06, 0.025, 5.35),
}


# --------------------------------------------------------------------------- test sets

def test_set(which: str, count: int, seed: int, cache_dir: str, workers: int = 1,
             log=print) -> str:
    """Directory of the cached as-scanned test set (generated when missing or stale)."""
    if seed < MIN_SEED:
        raise ScanToCADError(f"Test seeds must be >= {MIN_SEED} (never used in training); got {seed}")
    reg = load_registry()
    names = [c.name for c in reg.subset(which)]
    d = os.path.join(cache_dir, f"{which}_as-scanned_s{seed}_n{count}_p{N_POINTS}")
    want = {"seed": seed, "mode": "as-scanned", "n_points": N_POINTS, "sensor": SENSOR, "count_per_class": count}
    if dataset_is_current(d, names, want, reg):
        log(f"test set {which}: reusing {d}")
        return d
    log(f"test set {which}: generating {count} as-scanned clouds per class (seed {seed}) into {d}")
    t = time.perf_counter()
    from scan_to_cad.operators import templates  # bpy: the templates are evaluated in Blender

    generate_dataset(which, count, d, seed=seed, mode="as-scanned", n_points=N_POINTS, workers=workers,
                     sensor=SENSOR, registry=reg, evaluate_factory=templates.evaluate_factory(workers))
    log(f"test set {which}: {len(names) * count} clouds in {time.perf_counter() - t:.0f} s")
    return d


def _shard_seeds(directory: str) -> np.ndarray:
    seeds = []
    for path in sorted(glob.glob(os.path.join(directory, "shard_*.npz"))):
        with np.load(path) as z:
            if "seed" in z.files:
                seeds.append(z["seed"].astype(np.int64))
    return np.concatenate(seeds) if seeds else np.empty(0, np.int64)


def check_disjoint(test_dir: str, training_dirs: list[str], log=print) -> list[str]:
    """Raise if a test sample's seed occurs in one of the training/validation sets; returns the sets checked."""
    test_seeds = _shard_seeds(test_dir)
    checked = []
    for d in dict.fromkeys(os.path.abspath(x) for x in training_dirs if x):
        if not os.path.isfile(os.path.join(d, "manifest.json")):
            continue
        with open(os.path.join(d, "manifest.json"), encoding="utf-8") as fh:
            if json.load(fh).get("settings", {}).get("mode") in ROOM_MODES:
                continue  # clouds cut out of rooms (training.room_clusters): room seeds, no per-sample seeds
        common = np.intersect1d(test_seeds, _shard_seeds(d))
        if len(common):
            raise ScanToCADError(f"{len(common)} test samples of {test_dir} share their seed with {d}; "
                                 f"choose another --seed")
        checked.append(os.path.relpath(d, REPO) if d.startswith(REPO) else d)
    checked.sort()
    log(f"seeds of {os.path.basename(test_dir)} disjoint from {checked or 'no training set found'}")
    return checked


# --------------------------------------------------------------------------- models

def run_onnx(model: Model, clouds: list, batch: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Raw outputs through the add-on's path (Model.inputs -> Model.run, as Model.predict)."""
    logits, params = [], []
    for i in range(0, len(clouds), batch):
        lo, pa = model.run(model.inputs(clouds[i:i + batch]))
        logits.append(lo)
        params.append(pa)
    return np.concatenate(logits), np.concatenate(params)


def model_outputs(model: Model, clouds: list, batch: int = 64, variants: int | None = None) -> Outputs:
    """Model.outputs over all clouds (the network, then the model's detail stages where
    it has them: what Model.predict uses), in one pass; with `variants`, that many
    test-time variants per cloud (Model.outputs)."""
    out = [model.outputs(clouds[i:i + batch], variants) for i in range(0, len(clouds), batch)]
    return Outputs(*(np.concatenate([o[k] for o in out]) for k in range(len(Outputs._fields))))


def speed_hz(model: Model, clouds: list, batch: int, n: int, variants: int | None = None) -> float:
    """Objects per second through Model.predict (preprocessing + onnxruntime + decoding)."""
    n = min(n, len(clouds))
    model.predict(clouds[:batch], variants)  # warm-up
    t = time.perf_counter()
    for i in range(0, n, batch):
        model.predict(clouds[i:i + batch], variants)
    return n / (time.perf_counter() - t)


def speeds(model: Model, clouds: list, variants: int | None = None) -> dict:
    return {"batch1_hz": speed_hz(model, clouds, 1, 100, variants),
            "batch16_hz": speed_hz(model, clouds, 16, 320, variants)}


def check_predict_consistent(model: Model, clouds: list, scores: np.ndarray) -> None:
    """Model.predict must pick the same classes as the outputs used for the metrics."""
    preds = model.predict(clouds[:16])
    names = [model.class_names[i] for i in scores[:16].argmax(1)]
    if [p.class_name for p in preds] != names:
        raise RuntimeError("Model.predict disagrees with Model.run on the test clouds")


def maybe_export(ckpt: str | None, onnx_path: str, which: str, log=print) -> None:
    if not ckpt:
        return
    c = load_checkpoint(ckpt)["config"]
    if c["which"] != which or c["kind"] != "smanet":
        raise ScanToCADError(f"{ckpt} is a {c['kind']}/{c['which']} checkpoint, expected smanet/{which}")
    meta = export_mod.export(ckpt, onnx_path)
    log(f"exported {ckpt} -> {onnx_path} (torch/onnxruntime max abs diff "
        f"{meta['export_check']['max_abs_diff']:.1e})")


def write_evaluation(json_path: str, evaluation: dict) -> None:
    """Set the "evaluation" entry of a model's metadata JSON in place (atomic)."""
    with open(json_path, encoding="utf-8") as fh:
        meta = json.load(fh)
    meta["evaluation"] = evaluation
    tmp = json_path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(meta, fh, indent=1)
    os.replace(tmp, json_path)


def training_summary(meta_or_ckpt: dict) -> str:
    t = meta_or_ckpt.get("training", meta_or_ckpt)
    epochs = t.get("epochs_done", t.get("epoch"))
    minutes = t.get("elapsed_min", t.get("elapsed_s", 0) / 60 if "elapsed_s" in t else None)
    parts = [f"{epochs} epochs" if epochs is not None else None,
             f"{minutes:.0f} min" if minutes is not None else None]
    return ", ".join(p for p in parts if p) or "?"


def evaluate_onnx(path: str, samples: Samples, layout: Layout, log=print) -> tuple[dict, Model]:
    model = load_model(path, load_registry(), threads=THREADS)
    if model.class_names != layout.names:
        raise ScanToCADError(f"{path} has classes {model.class_names}, expected {layout.names}")
    t = time.perf_counter()
    out = model_outputs(model, samples.points)
    params = out.params
    log(f"{os.path.basename(path)}: {len(samples.points)} clouds in {time.perf_counter() - t:.1f} s")
    check_predict_consistent(model, samples.points, out.probs)
    m = compute_metrics(samples.cls, out.probs, params, samples.raw, layout)
    if model.detail is not None or model.params_stage is not None:
        alone = compute_metrics(samples.cls, out.logits, out.network_params, samples.raw, layout)
        m["network_only"] = {"accuracy": alone["accuracy"], "confusion": alone["confusion"],
                             "Erm": alone["Erm"], "Eam": alone["Eam"],
                             "Er_avg": {c: v["Er_avg"] for c, v in alone["per_class"].items()},
                             "detail_stage": os.path.basename(model.detail.source) if model.detail else None,
                             "pairs": [list(pr) for pr in model.detail.pairs] if model.detail else None,
                             "params_stage": (os.path.basename(model.params_stage.source)
                                              if model.params_stage else None)}
    m["speed"] = speeds(model, samples.points)
    # As Reconstruct Scene runs it: the network over the cloud and its test-time variants.
    n = TEST_TIME_VARIANTS
    t = time.perf_counter()
    tv = model_outputs(model, samples.points, variants=n)
    log(f"{os.path.basename(path)} with {n} test-time variants: {time.perf_counter() - t:.1f} s")
    mt = compute_metrics(samples.cls, tv.probs, tv.params, samples.raw, layout)
    m["test_time"] = {"variants": n, "accuracy": mt["accuracy"], "confusion": mt["confusion"],
                      "Erm": mt["Erm"], "Eam": mt["Eam"],
                      "Er_avg": {c: v["Er_avg"] for c, v in mt["per_class"].items()},
                      "speed": speeds(model, samples.points, n)}
    m["abs_err_test_time"] = _abs_err(tv.params, samples, layout)
    m["abs_err"] = _abs_err(params, samples, layout)
    if model.params_stage is not None:
        m["abs_err_network"] = _abs_err(out.network_params, samples, layout)
    return m, model


def _abs_err(params: np.ndarray, samples: Samples, layout: Layout) -> np.ndarray:
    from .metrics import denormalise
    return np.abs(denormalise(params, layout) - samples.raw)


def evaluate_baseline(ckpt_path: str, samples: Samples, layout: Layout, log=print) -> dict:
    ckpt = load_checkpoint(ckpt_path)
    config = ckpt["config"]
    if config["which"] != "furniture":
        raise ScanToCADError(f"{ckpt_path} is a {config['which']} checkpoint, expected furniture")
    net = build_model(config)
    net.load_state_dict(ckpt["model"])
    net.eval()
    t = time.perf_counter()
    inputs = make_inputs(samples.points, config["kind"], config["preprocess"], config["hparams"]["n_points"])
    logits, params = predict(net, inputs)
    log(f"baseline (torch): {len(samples.points)} clouds in {time.perf_counter() - t:.1f} s")
    m = compute_metrics(samples.cls, logits, params, samples.raw, layout)
    m["architecture"] = config["kind"]
    m["training"] = training_summary(ckpt)
    with tempfile.TemporaryDirectory() as tmp:
        onnx_path = os.path.join(tmp, "baseline.onnx")
        meta = export_mod.export(ckpt_path, onnx_path)
        model = load_model(onnx_path, load_registry(), threads=THREADS)
        o_logits, o_params = run_onnx(model, samples.points[:64])
        m["onnx_vs_torch_max_abs_diff"] = float(max(np.abs(o_logits - logits[:64]).max(),
                                                    np.abs(o_params - params[:64]).max()))
        m["speed"] = speeds(model, samples.points)
        m["export_check"] = meta["export_check"]
    return m


# --------------------------------------------------------------------------- report

def _fmt_pct(x):
    return "n/a" if x is None else f"{100 * x:.2f}%"


def _met(ok):
    return "n/a" if ok is None else ("**met**" if ok else "**missed**")


def confusion_md(conf: list, names: list[str]) -> str:
    short = [n.replace("Chair_", "C").replace("Table_", "T") for n in names]
    lines = ["| true \\ predicted | " + " | ".join(short) + " |",
             "|---|" + "---:|" * len(names)]
    for n, row in zip(short, conf):
        lines.append(f"| {n} | " + " | ".join(str(v) if v else "." for v in row) + " |")
    return "\n".join(lines)


def erm_unfloored(m: dict, layout: Layout) -> float:
    """Erm over the parameters whose Er denominator is never floored (range not starting at 0)."""
    floors = relative_floor(layout)
    means = []
    for ci, c in enumerate(layout.classes):
        pc = m["per_class"].get(c.name)
        a, _ = layout.slices[ci]
        vals = [pc["Er_avg"][p.name] for k, p in enumerate(c.params) if pc and p.min >= floors[a + k]]
        if vals:
            means.append(np.mean(vals))
    return float(np.mean(means)) if means else float("nan")


def furniture_md(sma: dict | None, base: dict | None, layout: Layout,
                 sma_meta: dict | None) -> tuple[list[str], list[str]]:
    """(the headline table, the rest: confusion matrices, stages, per-parameter tables)."""
    out = []
    cols = [("SMA-Net (ONNX)", sma), ("PointNet baseline", base)]
    cols = [(n, m) for n, m in cols if m is not None]
    out.append("| | " + " | ".join(n for n, _ in cols) + " |")
    out.append("|---|" + "---:|" * len(cols))
    rows = [("classification accuracy", lambda m: _fmt_pct(m["accuracy"])),
            ("Erm (Eq. 14)", lambda m: f"{m['Erm']:.4f}"),
            ("Erm without the * parameters (context)", lambda m: f"{erm_unfloored(m, layout):.4f}"),
            ("Eam (Eq. 14, mm; one angle in deg)", lambda m: f"{m['Eam']:.2f}"),
            ("speed, batch 1 (Hz)", lambda m: f"{m['speed']['batch1_hz']:.0f}"),
            ("speed, batch 16 (Hz)", lambda m: f"{m['speed']['batch16_hz']:.0f}")]
    tt = (sma or {}).get("test_time")
    if tt:
        rows += [(f"with {tt['variants']} test-time variants: accuracy / Erm / Eam",
                  lambda m: (f"{_fmt_pct(m['test_time']['accuracy'])} / {m['test_time']['Erm']:.4f} / "
                             f"{m['test_time']['Eam']:.2f}") if m.get("test_time") else "-"),
                 (f"with {tt['variants']} test-time variants: speed, batch 1 / 16 (Hz)",
                  lambda m: (f"{m['test_time']['speed']['batch1_hz']:.0f} / "
                             f"{m['test_time']['speed']['batch16_hz']:.0f}") if m.get("test_time") else "-")]
    for label, f in rows:
        out.append(f"| {label} | " + " | ".join(f(m) for _, m in cols) + " |")
    trained = [training_summary(sma_meta) if m is sma and sma_meta else m.get("training", "?") for _, m in cols]
    out.append("| training | " + " | ".join(trained) + " |")
    headline, out = out, []
    for name, m in cols:
        out += [f"Confusion matrix, {name} (rows: true class, columns: predicted; C = Chair_, T = Table_):", "",
                confusion_md(m["confusion"], layout.names), ""]
    alone = (sma or {}).get("network_only")
    if alone and alone.get("pairs"):
        which = "; ".join(f"{a} or {b}" for a, b in alone["pairs"])
        out += [f"The SMA-Net column includes the pair stages (`addon/detail.py`, `onnx/{alone['detail_stage']}`, "
                f"trained by `python -m training.train_detail`): where the network's top class is {which}, "
                "the pair's summed probability is split by a boosted-tree classifier on measured details (for "
                "the tables: corner rounding of the top, leg widths low and high, rail depth, leg set-back; for "
                "a pair learnt on room clusters, every measured feature) and the network's "
                "logit difference. The network alone, on the same clouds: accuracy "
                f"{_fmt_pct(alone['accuracy'])}, confusion matrix:", "",
                confusion_md(alone["confusion"], layout.names), ""]
    if alone and alone.get("params_stage") and "Erm" in alone:
        out += [f"The SMA-Net parameters include the parameter stage (`addon/detail.py`, "
                f"`onnx/{alone['params_stage']}`, trained by `python -m training.train_detail --params`): per "
                "class, boosted regression trees correct the network's estimate of the identified class from "
                "measured shape features (height histogram, per-height spreads, occupancy maps finer than the "
                "voxels, the pair stage's details), the network's estimate and its logit. The network alone, on "
                f"the same clouds: Erm {alone['Erm']:.4f}, Eam {alone['Eam']:.2f} (per parameter below: "
                "\"network Er\").", ""]
    net_er = (alone or {}).get("Er_avg") if alone and alone.get("params_stage") else None
    tt_er = tt["Er_avg"] if tt else None
    if tt:
        out += [f"With {tt['variants']} test-time variants (what Reconstruct Scene runs, "
                "`ReconstructSettings.test_time_variants`; `addon/preprocess.py` `preprocess_variants`): the "
                "network also sees the cloud mirrored and 80% subsets of it with 2 mm jitter, in the same "
                "batched call, its logits and parameters are averaged, then the detail stages read the cloud: "
                f"accuracy {_fmt_pct(tt['accuracy'])}, Erm {tt['Erm']:.4f} (per parameter below: "
                f"\"{tt['variants']} variants Er\").", ""]
    floors = relative_floor(layout)
    out.append("Per class: accuracy and, per parameter, Er_avg / Ea_avg (Eq. 13; Ea in mm, or deg for angles). "
               "Parameters marked * can be 0, so their Er denominator is floored (Er's definition in results.md).")
    out.append("")
    hdr = "| class | parameter | " + " | ".join(f"{n} Er / Ea" for n, _ in cols) + (
        " | network Er" if net_er else "") + (f" | {tt['variants']} variants Er" if tt_er else "") + " |"
    out += [hdr, "|---|---|" + "---:|" * (len(cols) + bool(net_er) + bool(tt_er))]
    for ci, c in enumerate(layout.classes):
        accs = " | ".join(f"acc {_fmt_pct(m['per_class'][c.name]['accuracy'])} (n={m['per_class'][c.name]['n']})"
                          if c.name in m["per_class"] else "n/a" for _, m in cols)
        out.append(f"| **{c.name}** | | {accs} |" + (" |" if net_er else "") + (" |" if tt_er else ""))
        a, _ = layout.slices[ci]
        for k, p in enumerate(c.params):
            star = "*" if p.min < floors[a + k] else ""
            cells = []
            for _, m in cols:
                pc = m["per_class"].get(c.name)
                cells.append(f"{pc['Er_avg'][p.name]:.3f} / {pc['Ea_avg'][p.name]:.2f}" if pc else "n/a")
            if net_er:
                cells.append(f"{net_er[c.name][p.name]:.3f}" if c.name in net_er else "n/a")
            if tt_er:
                cells.append(f"{tt_er[c.name][p.name]:.3f}" if c.name in tt_er else "n/a")
            unit = "mm" if p.unit == "m" else "deg"
            out.append(f"| | {p.name}{star} ({unit}) | " + " | ".join(cells) + " |")
    out.append("")
    out += ["Beside the paper (its furniture numbers that survived extraction, ../shared/paper/NOTES.md; "
            "the paper's templates and ranges differ from ours, so this is a scale check, not a like-for-like "
            "comparison). Er / Ea:", "",
            "| class | parameter | paper PointNet2† | paper SMA-Net | " + " | ".join(f"ours: {n}" for n, _ in cols) + " |",
            "|---|---|---:|---:|" + "---:|" * len(cols)]
    for (cname, pname), (pe, pa, se, sa) in PAPER.items():
        cells = []
        for _, m in cols:
            pc = m["per_class"].get(cname)
            ok = pc is not None and pname in pc["Er_avg"]
            cells.append(f"{pc['Er_avg'][pname]:.3f} / {pc['Ea_avg'][pname]:.2f}" if ok else "n/a")
        out.append(f"| {cname} | {pname} | {pe:.3f} / {pa:.2f} | {se:.3f} / {sa:.2f} | " + " | ".join(cells) + " |")
    return headline, out


def robot_summary(m: dict, layout: Layout) -> dict:
    c = layout.classes[0]
    err = m["abs_err"][:, layout.slices[0][0]:layout.slices[0][1]]
    out = {"mae_deg": {p.name: float(err[:, k].mean()) for k, p in enumerate(c.params)},
           "p95_deg": {p.name: float(np.percentile(err[:, k], 95)) for k, p in enumerate(c.params)},
           "mean_mae_deg": float(err.mean()), "Erm": m["Erm"], "n": m["n"], "speed": m["speed"]}
    if "abs_err_network" in m:
        net = m["abs_err_network"][:, layout.slices[0][0]:layout.slices[0][1]]
        out["network_only"] = {"mae_deg": {p.name: float(net[:, k].mean()) for k, p in enumerate(c.params)},
                               "mean_mae_deg": float(net.mean()),
                               "params_stage": m.get("network_only", {}).get("params_stage")}
    if "abs_err_test_time" in m:
        tt = m["abs_err_test_time"][:, layout.slices[0][0]:layout.slices[0][1]]
        out["test_time"] = {"variants": m["test_time"]["variants"],
                            "mae_deg": {p.name: float(tt[:, k].mean()) for k, p in enumerate(c.params)},
                            "mean_mae_deg": float(tt.mean()), "speed": m["test_time"]["speed"]}
    return out


def robot_md(r: dict, meta: dict | None) -> list[str]:
    names = list(r["mae_deg"])
    out = ["| | " + " | ".join(names) + " | mean |", "|---|" + "---:|" * (len(names) + 1),
           "| mean absolute error (deg) | " + " | ".join(f"{r['mae_deg'][n]:.2f}" for n in names)
           + f" | **{r['mean_mae_deg']:.2f}** |",
           "| 95th percentile (deg) | " + " | ".join(f"{r['p95_deg'][n]:.2f}" for n in names) + " | |"]
    if r.get("network_only"):
        net = r["network_only"]
        out.append("| the network alone, without the parameter stage (deg) | "
                   + " | ".join(f"{net['mae_deg'][n]:.2f}" for n in names) + f" | {net['mean_mae_deg']:.2f} |")
    if r.get("test_time"):
        tt = r["test_time"]
        out.append(f"| with {tt['variants']} test-time variants, as Reconstruct Scene runs it (deg) | "
                   + " | ".join(f"{tt['mae_deg'][n]:.2f}" for n in names) + f" | {tt['mean_mae_deg']:.2f} |")
    out += ["",
           f"Speed: {r['speed']['batch1_hz']:.0f} Hz at batch 1, {r['speed']['batch16_hz']:.0f} Hz at batch 16"
           + (f" ({r['test_time']['speed']['batch1_hz']:.0f} / {r['test_time']['speed']['batch16_hz']:.0f} Hz "
              f"with {r['test_time']['variants']} test-time variants). " if r.get("test_time") else ". ") +
           f"Training: {training_summary(meta) if meta else '?'}. Paper (Sect. 5.2): about 0.7 deg on A1, "
           f"0.6 deg on A2, 3.1 deg on A4.", ""]
    if r.get("network_only"):
        out += [f"The robot's angles include its parameter stage (`onnx/{r['network_only']['params_stage']}`, "
                "`python -m training.train_detail --params --model robot --seed 49 --val-seed 50 --weighting "
                "absolute`), trained like the furniture's on its absolute angle errors.", ""]
    return out


def report(args, argv, sets: dict, furn: dict | None, base: dict | None, robot: dict | None,
           furn_meta, robot_meta, layout_f: Layout, elapsed: float) -> tuple[str, str]:
    """(docs/results.md's section: targets and headline figures; the detail page's: the rest)."""
    cmd = ".venv-train/bin/python -m training.evaluate " + " ".join(shlex.quote(a) for a in argv)
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    written = (f"Written by `{cmd.strip()}` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} "
               f"({elapsed / 60:.1f} min; {machine_info()}, load average {load} "
               f"at the end: speeds are measured on a shared machine).")
    out = []
    for which, info in sets.items():
        out.append(f"- Test set {which}: {info['n']} as-scanned clouds ({info['per_class']} per class, "
                   f"kinect, {N_POINTS} points, seed {info['seed']}, `{info['dir']}`); per-sample seeds "
                   f"disjoint from {', '.join(info['checked']) or 'no training set found'}."
                   + (f" Not on this machine, so not checked in this run: {', '.join(info['absent'])} (the "
                      "model's own training sets; their per-sample seeds derive from seeds below 777000)."
                      if info.get("absent") else ""))
    base_line = ("Baseline: torch checkpoint on the same clouds; its speed through a temporary ONNX export on "
                 "the same path." if base else
                 "Baseline: no checkpoint given to this run; its figures are those of the run named in the "
                 "targets table, on the same test set (same seed, count and generator).")
    out += ["- SMA-Net: the shipped ONNX model through `addon.inference` (Model.classify: preprocessing, "
            "onnxruntime, then the detail stage where the model has one; i.e. Model.predict), onnxruntime "
            "CPU, 2 threads. " + base_line,
            "- Er = |p_pred - p_true| / max(|p_true|, 0.1 max(|min|, |max|)) per sample, with the true "
            "class's parameter slice (estimation judged apart from identification); Er_avg/Ea_avg = mean "
            "over the class's test samples (Eq. 13); Erm/Eam = mean over classes of the mean over that "
            "class's parameters (Eq. 14). The floor only acts on parameters whose range starts at 0 "
            "(marked *), where the paper's |p_true| denominator is unbounded.",
            "- Speed in Hz: objects per second through Model.predict, preprocessing included.", ""]
    tgt = ["### Targets", "", "| target | measured | |", "|---|---:|---|"]
    if furn:
        tgt.append(f"| furniture accuracy >= 99% | {_fmt_pct(furn['accuracy'])} | "
                   f"{_met(furn['accuracy'] >= TARGETS['accuracy'])} |")
        tgt.append(f"| furniture Erm <= 0.02 | {furn['Erm']:.4f} | {_met(furn['Erm'] <= TARGETS['Erm'])} |")
        cmp_base = base or furn.get("earlier_baseline")
        if cmp_base:
            ahead = furn["accuracy"] >= cmp_base["accuracy"] and furn["Erm"] < cmp_base["Erm"]
            when = "" if base else f" (baseline from the run of {cmp_base['date']}, same test set)"
            tgt.append(f"| SMA-Net ahead of the baseline (accuracy and Erm) | acc {_fmt_pct(furn['accuracy'])} "
                       f"vs {_fmt_pct(cmp_base['accuracy'])}; Erm {furn['Erm']:.4f} vs {cmp_base['Erm']:.4f}"
                       f"{when} | {_met(ahead)} |")
        alone = furn.get("network_only")
        if alone and alone.get("detail_stage"):
            tgt.append(f"| (furniture accuracy of the network alone, without the pair stage "
                       f"`{alone['detail_stage']}`) | {_fmt_pct(alone['accuracy'])} | - |")
        if alone and alone.get("params_stage") and "Erm" in alone:
            tgt.append(f"| (furniture Erm of the network alone, without the parameter stage "
                       f"`{alone['params_stage']}`) | {alone['Erm']:.4f} | - |")
        tt = furn.get("test_time")
        if tt:
            tgt.append(f"| (furniture with {tt['variants']} test-time variants, as Reconstruct Scene runs it: "
                       f"accuracy / Erm) | {_fmt_pct(tt['accuracy'])} / {tt['Erm']:.4f} | "
                       f"{_met(tt['accuracy'] >= TARGETS['accuracy'] and tt['Erm'] <= TARGETS['Erm'])} |")
    if robot:
        tgt.append(f"| robot mean absolute angle error <= 2 deg | {robot['mean_mae_deg']:.2f} deg | "
                   f"{_met(robot['mean_mae_deg'] <= TARGETS['robot_mae_deg'])} |")
        if robot.get("test_time"):
            tgt.append(f"| (robot with {robot['test_time']['variants']} test-time variants) | "
                       f"{robot['test_time']['mean_mae_deg']:.2f} deg | "
                       f"{_met(robot['test_time']['mean_mae_deg'] <= TARGETS['robot_mae_deg'])} |")
    headline, detail = furniture_md(furn, base, layout_f, furn_meta) if furn or base else ([], [])
    return sections(written, out + tgt, headline, detail, robot_md(robot, robot_meta) if robot else [])


def sections(written: str, intro: list[str], headline: list[str], detail: list[str],
             robot: list[str]) -> tuple[str, str]:
    """report()'s layout of its parts: the summary (what was measured, the targets, the furniture's
    headline table, the robot's) and the detail (the rest of the furniture's)."""
    heading = "## SMA-Net evaluation: confusion matrices and per-parameter errors"
    out = ["## SMA-Net evaluation (paper Tables 1-3 on our data)", "", written, "", *intro, ""]
    if headline:
        out += ["### Furniture", "", *headline, "",
                f"Confusion matrices, the pair and parameter stages, the test-time variants and the error per "
                f"class and parameter (beside the paper's): {detail_link(heading)}.", ""]
    if robot:
        out += ["### Robot (SMA-Net, ONNX)", "", *robot]
    return "\n".join(out).rstrip() + "\n", "\n".join([heading, "", written, "", *detail]).rstrip() + "\n"


def evaluation_entry(m: dict, sets_info: dict, base: dict | None = None) -> dict:
    keep = {k: v for k, v in m.items()
            if k not in ("abs_err", "abs_err_network", "abs_err_test_time", "earlier_baseline")}
    entry = {"date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "test_set": sets_info,
             "metrics": keep, "targets": TARGETS}
    if base is not None:
        entry["baseline"] = {k: base[k] for k in ("architecture", "accuracy", "Erm", "Eam", "speed", "training")}
    elif m.get("earlier_baseline"):
        entry["baseline"] = m["earlier_baseline"]
    return entry


def absent_training_sets(meta_path: str) -> list[str]:
    """The training / validation sets a model's metadata names that are not on this machine
    (their seeds cannot be checked against the test set here)."""
    try:
        with open(meta_path, encoding="utf-8") as fh:
            t = json.load(fh).get("training", {})
    except (OSError, json.JSONDecodeError):
        return []
    return sorted({os.path.relpath(d, REPO) if d.startswith(REPO) else d
                   for d in named_data_sets(t) if not os.path.isdir(d)})


def named_data_sets(training: dict) -> list[str]:
    """The training and validation directories a training record (a checkpoint's config or
    a model's metadata "training") names: "data" is one directory or a list of them,
    data_history the sets of earlier epochs, "val" the validation set."""
    named = []
    for rec in [training.get("data")] + [h.get("data") for h in training.get("data_history", [])] \
            + [training.get("val")]:
        named += rec if isinstance(rec, list) else [rec] if rec else []
    return named


def earlier_baseline(meta: dict, test_info: dict) -> dict | None:
    """The baseline summary of the model's last evaluation, if it was run on the same
    test set (seed, count, mode, points): shown, with its date, when no --baseline is given."""
    ev = meta.get("evaluation") or {}
    base, ts = ev.get("baseline"), ev.get("test_set") or {}
    same = all(ts.get(k) == test_info.get(k) for k in ("seed", "per_class", "n", "mode", "sensor", "n_points"))
    if not base or not same:
        return None
    return dict(base, date=base.get("date", ev.get("date")))


# --------------------------------------------------------------------------- main

def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--furniture", help="SMA-Net furniture checkpoint to export first")
    ap.add_argument("--baseline", help="PointNet baseline checkpoint (furniture)")
    ap.add_argument("--robot", help="SMA-Net robot checkpoint to export first")
    ap.add_argument("--onnx-dir", default=os.path.join(REPO, "onnx"))
    ap.add_argument("--test-count", type=int, default=300, help="as-scanned test clouds per class")
    ap.add_argument("--seed", type=int, default=MIN_SEED, help="furniture test seed; robot uses seed + 1")
    ap.add_argument("--cache-dir", default=os.path.join(REPO, "out", "testsets"))
    ap.add_argument("--workers", type=int, default=1, help="processes for test-set generation")
    ap.add_argument("--results", default=RESULTS_MD,
                    help="markdown file to write the section into (its detail: results_detail.md beside it)")
    ap.add_argument("--no-write", action="store_true", help="print only; leave results.md and metadata alone")
    args = ap.parse_args(argv)
    torch.set_num_threads(THREADS)
    t0 = time.perf_counter()
    log = lambda msg: print(f"[evaluate] {msg}", flush=True)  # noqa: E731
    try:
        os.makedirs(args.onnx_dir, exist_ok=True)
        paths = {w: os.path.join(args.onnx_dir, f"{w}.onnx") for w in ("furniture", "robot")}
        maybe_export(args.furniture, paths["furniture"], "furniture", log)
        maybe_export(args.robot, paths["robot"], "robot", log)
        do_f = os.path.exists(paths["furniture"]) or args.baseline
        do_r = os.path.exists(paths["robot"])
        if not (do_f or do_r):
            raise ScanToCADError(f"Nothing to evaluate: no model in {args.onnx_dir} and no checkpoint given")
        sets, results = {}, {}
        layout_f = layout_for("furniture")
        furn = base = robot = None
        furn_meta = robot_meta = None
        for which, seed, wanted in (("furniture", args.seed, do_f), ("robot", args.seed + 1, do_r)):
            if not wanted:
                continue
            d = test_set(which, args.test_count, seed, args.cache_dir, args.workers, log)
            train_dirs = [os.path.join(REPO, "data", x) for x in os.listdir(os.path.join(REPO, "data"))] \
                if os.path.isdir(os.path.join(REPO, "data")) else []
            for ck in (args.furniture, args.baseline, args.robot):
                if ck:
                    cfg = load_checkpoint(ck)["config"]
                    train_dirs += named_data_sets(cfg)
            checked = check_disjoint(d, train_dirs, log)
            absent = absent_training_sets(os.path.join(args.onnx_dir, f"{which}.json"))
            layout = layout_for(which)
            samples = load_dataset(d, layout, only_scanned=True)
            sets[which] = {"dir": os.path.relpath(d, REPO) if d.startswith(REPO) else d, "seed": seed,
                           "per_class": args.test_count, "n": len(samples.points), "checked": checked,
                           "mode": "as-scanned", "sensor": SENSOR, "n_points": N_POINTS, "absent": absent}
            results[which] = samples
        if do_f:
            samples = results["furniture"]
            if os.path.exists(paths["furniture"]):
                furn, model = evaluate_onnx(paths["furniture"], samples, layout_f, log)
                furn_meta = model.meta
                log(f"SMA-Net furniture: accuracy {furn['accuracy']:.4f} Erm {furn['Erm']:.4f} "
                    f"Eam {furn['Eam']:.2f} speed {furn['speed']['batch1_hz']:.0f}/"
                    f"{furn['speed']['batch16_hz']:.0f} Hz")
            if args.baseline:
                base = evaluate_baseline(args.baseline, samples, layout_f, log)
                log(f"baseline furniture: accuracy {base['accuracy']:.4f} Erm {base['Erm']:.4f} "
                    f"Eam {base['Eam']:.2f} speed {base['speed']['batch1_hz']:.0f}/"
                    f"{base['speed']['batch16_hz']:.0f} Hz")
            elif furn_meta:
                earlier = earlier_baseline(furn_meta, sets["furniture"])
                if earlier:
                    log(f"baseline furniture: no checkpoint given; its figures from the run of "
                        f"{earlier['date']} on the same test set")
                    furn["earlier_baseline"] = earlier
        if do_r:
            layout_r = layout_for("robot")
            m, model = evaluate_onnx(paths["robot"], results["robot"], layout_r, log)
            robot_meta = model.meta
            robot = robot_summary(m, layout_r)
            robot["metrics"] = m
            log("SMA-Net robot: MAE " + ", ".join(f"{k} {v:.2f}" for k, v in robot["mae_deg"].items())
                + f" deg; mean {robot['mean_mae_deg']:.2f} deg")
        summary, detail = report(args, argv, sets, furn, base, robot, furn_meta, robot_meta, layout_f,
                                 time.perf_counter() - t0)
        print(summary + "\n" + detail)
        if not args.no_write:
            log("wrote " + " and ".join(update_with_detail("evaluate", summary, detail, args.results)))
            if furn:
                write_evaluation(os.path.splitext(paths["furniture"])[0] + ".json",
                                 evaluation_entry(furn, sets["furniture"], base))
            if robot:
                entry = evaluation_entry(robot["metrics"], sets["robot"])
                entry["robot"] = {k: robot[k] for k in ("mae_deg", "p95_deg", "mean_mae_deg", "test_time")
                                  if k in robot}
                write_evaluation(os.path.splitext(paths["robot"])[0] + ".json", entry)
            log("wrote the evaluation into the models' metadata JSON")
    except ScanToCADError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
