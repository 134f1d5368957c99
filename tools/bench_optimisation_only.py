"""Network + refinement against optimisation-only fitting (issue 28's comparison for the
paper): per isolated as-scanned object, side by side in one run, time and deviation.

    .venv/bin/python -m scan_to_cad.tools.bench_optimisation_only [--per-class 5] [--seed 777000]
        [--classes furniture] [--factors 1 10] [--test-dir DIR] [--json PATH] [--markdown]

The clouds: the first --per-class samples of each class of training.evaluate's as-scanned test
set (addon.datagen.make_object_sample with the same per-sample seeds: sample_seed(seed, class
index, sample index), as-scanned, kinect, 2048 points, template space), made here in Blender,
or read from a cached set (--test-dir, training.evaluate's --cache-dir folder). Each cloud
loses what the pipeline's clustering calls noise (the sensor's flying pixels and scattered
outliers: without_noise), untimed, as a room's cluster would; then, on the same points:

- network: the pipeline's path on one cluster: Model.predict with the pipeline's test-time
  variants (the network's class and parameters), the template placed at them by
  fitting.coarse_placement(...).polish() and refined by fitting.refine_fit with the pipeline's
  settings (ReconstructSettings: budget, plateau, give-up, fixed parameters; not refined where
  the placement is hopeless), as rounds.Round._refine_and_judge calls them. Only the network's
  first class is placed (the pipeline also tries likely runners-up).
- optimisation-only xN (--factors): the true class given, its registry defaults as the start,
  the same placement, then refine_fit on the same objective with N x the pipeline's budget,
  every parameter free, no plateau and no give-up: it runs until least_squares converges or
  the budget is spent (the table counts how many spent it). x1: the same budget; x10: the
  large one. --starts K: also from K - 1 random parameter sets, the best fit kept (a search
  that may leave the defaults' local minimum, at K times the cost).

Each class's template and the network are run once before the timing starts. Printed per
class and overall: wall and CPU seconds (the whole path: inference, placement, refinement), template evaluations in Blender, the mean point-to-mesh deviation over the cloud
(mm), Er of the parameters against the truth (training.metrics, over the objects the network
classed rightly, so both methods are compared on the same objects), and the speed ratio
(optimisation-only time / network time), also over the objects where the network's deviation
is equal or better. Target (issue 28): network + refinement >= 20x faster at no worse mean
deviation. --markdown writes the docs/results.md section bench_optimisation_only (the per-class
table in the same section of docs/results_detail.md).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import sys
import time
from dataclasses import asdict, dataclass

import numpy as np

from scan_to_cad.addon.datagen import make_object_sample, resolve_classes, sample_seed
from scan_to_cad.addon.errors import ScanToCADError
from scan_to_cad.addon.metrics import relative_floor
from scan_to_cad.addon.reconstruct.settings import ReconstructSettings, fixed_indices
from scan_to_cad.addon.registry import Registry, load_registry

MIN_SEED = 777000   # training.evaluate's: the test seeds, never used in training
N_POINTS = 2048     # training.evaluate's test set: as-scanned, kinect, 2048 points
SENSOR = "kinect"
TARGET_SPEEDUP = 20.0
SECTION = "bench_optimisation_only"
NETWORK = "network + refinement"
ALONE = "network alone (placed, not refined)"


@dataclass
class Fit:
    """One method's result on one cloud."""
    method: str
    class_name: str           # the class it fitted (the network's, or the truth given)
    params: list[float]
    wall_s: float
    cpu_s: float
    evaluations: int          # template evaluations in Blender (placement and refinement)
    budget_used: int          # refine_fit's count (its budget's units)
    budget: int
    mean_dev: float           # m, mean point-to-mesh distance of the cloud's points
    refined: bool
    gave_up: bool = False


@dataclass
class Cloud:
    class_name: str
    index: int                # sample index within its class
    seed: int                 # the per-sample seed
    points: np.ndarray        # (N, 3) float64 template space (levelled, the object on z = 0)
    truth: np.ndarray         # (k,) raw units


class CountingEvaluate:
    """Blender's template evaluation, counted."""

    def __init__(self, evaluate):
        self.evaluate, self.n = evaluate, 0

    def __call__(self, class_name, params):
        self.n += 1
        return self.evaluate(class_name, params)


# --------------------------------------------------------------------------- clouds

def make_clouds(evaluate, classes: list[str], per_class: int, seed: int, reg: Registry) -> list[Cloud]:
    """The test set's first per_class clouds of each class (training.evaluate's generation)."""
    if seed < MIN_SEED:
        raise ScanToCADError(f"Test seeds must be >= {MIN_SEED} (never used in training); got {seed}")
    every = resolve_classes("furniture", reg)  # the test set's class indices
    index = {c.name: i for i, c in enumerate(every)}
    out = []
    for i in range(per_class):
        for name in classes:
            tc = reg.get(name)
            s = make_object_sample(tc, evaluate, sample_seed(seed, index[name], i), "as-scanned", N_POINTS, SENSOR)
            out.append(Cloud(name, i, s["seed"], s["points"].astype(np.float64), np.asarray(s["params"], np.float64)))
    return out


def read_clouds(directory: str, classes: list[str], per_class: int) -> list[Cloud]:
    """The first per_class as-scanned clouds of each class of a cached test set."""
    from scan_to_cad.training.data import layout_for, load_dataset

    layout = layout_for("furniture")
    samples = load_dataset(directory, layout, only_scanned=True)
    taken = {n: 0 for n in classes}
    out = []
    for j, ci in enumerate(samples.cls):
        name = layout.names[ci]
        if name in taken and taken[name] < per_class:
            a, b = layout.slices[ci]
            out.append(Cloud(name, taken[name], -1, samples.points[j].astype(np.float64), samples.raw[j, a:b]))
            taken[name] += 1
    short = [n for n, k in taken.items() if k < per_class]
    if short:
        raise ScanToCADError(f"The test set {directory} has fewer than {per_class} clouds of {', '.join(short)}")
    return out


def without_noise(points: np.ndarray, s: ReconstructSettings) -> np.ndarray:
    """The cloud without what the pipeline's clustering calls noise (clusters.cluster_points'
    label -1): the sensor's sparse flying pixels and scattered outliers, which a room's
    clusters do not carry and which would pull the placement's start away."""
    from scan_to_cad.addon.reconstruct.clusters import cluster_points

    keep = cluster_points(points, s) >= 0
    return points[keep] if keep.sum() >= 10 else points


# --------------------------------------------------------------------------- the two methods

def place_and_refine(cloud: np.ndarray, tc, params0: np.ndarray, evaluate, s: ReconstructSettings,
                     budget: int, pipeline: bool, placed: dict | None = None) -> tuple[np.ndarray, float, int, bool, bool]:
    """The template at params0 placed on the cloud and refined: (params, mean deviation m,
    refine_fit's evaluation count, refined, gave up); `placed`, where given, gets the placement's
    mean deviation ("dev") and the clocks at its end ("wall", "cpu"). pipeline: the pipeline's refinement
    (rounds.Round._refine_and_judge's arguments); else every parameter free, no plateau, no
    give-up, until least_squares converges or `budget` is spent."""
    from scan_to_cad.addon.fitting import MeshDistance, check_mesh, coarse_placement, refine_fit, to_template

    V, F = check_mesh(*evaluate(tc.name, params0), tc.name)
    place = coarse_placement(cloud, V, F, tc.yaw_symmetry, s.icp_yaw_starts, inlier_distance=s.icp_inlier_distance,
                             seed=s.seed).polish()
    d = MeshDistance(V, F)(to_template(cloud, place.pose))
    if placed is not None:
        placed.update(dev=float(d.mean()), wall=time.perf_counter(), cpu=time.process_time())
    if pipeline and (not s.refine or float(np.mean(d < s.reject_distance)) < s.min_fitness_to_refine):
        return params0, float(d.mean()), 0, False, False  # the pipeline does not refine a hopeless fit
    kw = dict(fixed=fixed_indices(tc, s), give_up=s.refine_give_up, plateau=tuple(s.refine_plateau) or None,
              give_up_distance=s.reject_distance) if pipeline else {}
    ref = refine_fit(cloud, tc.name, tc.lows, tc.highs, evaluate, params0, place.pose, max_evaluations=budget,
                     n_points=s.refine_points, seed=s.seed, mean_before=float(d.mean()),
                     held_jacobian=s.refine_linearised, **kw)
    return ref.params, ref.mean_after, ref.n_evaluations, ref.improved, ref.gave_up


def pipeline_budget(tc, s: ReconstructSettings) -> int:
    return int(s.refine_evaluations_by_group.get(tc.group, s.refine_evaluations))


def network_fit(c: Cloud, model, evaluate: CountingEvaluate, reg: Registry, s: ReconstructSettings
                ) -> tuple[Fit, Fit]:
    """The network's class and parameters, placed and refined as the pipeline does: (the
    refined fit, the network alone: its estimate at the placement, timed to the placement's end)."""
    n0, w0, c0 = evaluate.n, time.perf_counter(), time.process_time()
    pred = model.predict([c.points], s.test_time_variants, subsets="furniture" in s.subset_models)[0]
    tc = reg.get(pred.class_name)
    start, placed = tc.clip(pred.params), {}
    params, dev, used, refined, gave_up = place_and_refine(c.points, tc, start, evaluate, s, pipeline_budget(tc, s),
                                                           True, placed)
    fit = Fit(NETWORK, tc.name, [float(v) for v in params], time.perf_counter() - w0, time.process_time() - c0,
              evaluate.n - n0, used, pipeline_budget(tc, s), dev, refined, gave_up)
    alone = Fit(ALONE, tc.name, [float(v) for v in start], placed["wall"] - w0, placed["cpu"] - c0, 1, 0, 0,
                placed["dev"], False)
    return fit, alone


def optimisation_fit(c: Cloud, factor: float, evaluate: CountingEvaluate, reg: Registry,
                     s: ReconstructSettings, starts: int = 1) -> Fit:
    """The true class from its registry defaults, factor x the pipeline's budget; with starts > 1
    also from starts - 1 random parameter sets (seeded by the cloud), each placed and refined
    alike, the lowest mean deviation kept (the times and evaluations of all of them counted)."""
    n0, w0, c0 = evaluate.n, time.perf_counter(), time.process_time()
    tc = reg.get(c.class_name)
    budget = max(1, int(round(factor * pipeline_budget(tc, s))))
    rng = np.random.default_rng([max(c.seed, 0), c.index, 2])
    best, used, refined = None, 0, False
    for start in [tc.defaults] + [tc.sample(rng) for _ in range(starts - 1)]:
        params, dev, n, ok, _ = place_and_refine(c.points, tc, start, evaluate, s, budget, False)
        used, refined = used + n, refined or ok
        if best is None or dev < best[1]:
            best = (params, dev)
    return Fit(optimisation_name(factor, starts), tc.name, [float(v) for v in best[0]], time.perf_counter() - w0,
               time.process_time() - c0, evaluate.n - n0, used, budget * starts, best[1], refined)


def optimisation_name(factor: float, starts: int = 1) -> str:
    return f"optimisation only x{factor:g}" + (f", {starts} starts" if starts > 1 else "")


def warm_up(clouds: list[Cloud], model, evaluate, reg: Registry, s: ReconstructSettings) -> None:
    """Each class's node group loaded and the network run once before anything is timed."""
    for name in dict.fromkeys(c.class_name for c in clouds):
        evaluate(name, reg.get(name).defaults)
    model.predict([clouds[0].points], s.test_time_variants)


def collect(clouds: list[Cloud], model, evaluate, reg: Registry, s: ReconstructSettings,
            factors=(1.0, 10.0), log=print, starts=(1,)) -> list[dict]:
    """Per cloud: {"class", "index", "seed", "truth", "fits": [Fit as dict, ...]} (network first)."""
    ev = CountingEvaluate(evaluate)
    warm_up(clouds, model, evaluate, reg, s)
    rows = []
    for k, raw in enumerate(clouds):
        c = Cloud(raw.class_name, raw.index, raw.seed, without_noise(raw.points, s), raw.truth)
        fits = [*network_fit(c, model, ev, reg, s)] + [optimisation_fit(c, f, ev, reg, s, k)
                                                       for f in factors for k in starts]
        rows.append({"class": c.class_name, "index": c.index, "seed": c.seed, "truth": [float(v) for v in c.truth],
                     "points": len(raw.points), "kept": len(c.points), "fits": [asdict(f) for f in fits]})
        log(f"{k + 1}/{len(clouds)} {c.class_name} #{c.index}: " + "; ".join(
            f"{f.method} {f.class_name} {f.wall_s:.2f} s {f.evaluations} ev {f.mean_dev * 1000:.2f} mm" for f in fits),
            flush=True)
    return rows


# --------------------------------------------------------------------------- tables

def parameter_errors(rows: list[dict], method: str, reg: Registry) -> dict:
    """training.metrics.compute_metrics of one method over the rows the network classed
    rightly (Er per class, Erm), with each fit's parameters in its class's slice."""
    from scan_to_cad.training.data import layout_for
    from scan_to_cad.training.metrics import compute_metrics

    layout = layout_for("furniture", reg)
    keep = [r for r in rows if r["fits"][0]["class_name"] == r["class"]]
    if not keep:
        return {"Erm": float("nan"), "per_class": {}, "n": 0}
    cls = np.array([layout.names.index(r["class"]) for r in keep])
    logits = np.eye(len(layout.names))[cls]
    norm = np.zeros((len(keep), layout.p_total))
    raw = np.full((len(keep), layout.p_total), np.nan)
    for j, (r, ci) in enumerate(zip(keep, cls)):
        a, b = layout.slices[ci]
        tc = layout.classes[ci]
        fit = next(f for f in r["fits"] if f["method"] == method)
        norm[j, a:b] = (np.asarray(fit["params"]) - tc.lows) / (tc.highs - tc.lows)
        raw[j, a:b] = r["truth"]
    return compute_metrics(cls, logits, norm, raw, layout)


def summary(rows: list[dict], reg: Registry) -> dict:
    """Per method and class (and "all"): n, wall, cpu, evaluations, deviation, Er, speed ratio."""
    methods = [f["method"] for f in rows[0]["fits"]]
    classes = sorted({r["class"] for r in rows}) + ["all"]
    out = {"methods": methods, "classes": classes, "cells": {}, "accuracy": {}}
    errs = {m: parameter_errors(rows, m, reg) for m in methods}
    for c in classes:
        rs = [r for r in rows if c in ("all", r["class"])]
        out["accuracy"][c] = float(np.mean([r["fits"][0]["class_name"] == r["class"] for r in rs]))
        net_wall = sum(r["fits"][0]["wall_s"] for r in rs)
        for mi, m in enumerate(methods):
            f = [r["fits"][mi] for r in rs]
            er = errs[m]["Erm"] if c == "all" else \
                float(np.mean(list(errs[m]["per_class"][c]["Er_avg"].values()))) if c in errs[m]["per_class"] else math.nan
            cell = {"n": len(f), "wall_s": sum(x["wall_s"] for x in f), "cpu_s": sum(x["cpu_s"] for x in f),
                    "evaluations": float(np.mean([x["evaluations"] for x in f])),
                    "mean_dev_mm": float(np.mean([x["mean_dev"] for x in f])) * 1000, "Er": er,
                    "spent": sum(x["budget"] > 0 and x["budget_used"] >= x["budget"] for x in f), "gave_up": sum(x["gave_up"] for x in f)}
            if mi:
                cell["speedup"] = cell["wall_s"] / max(net_wall, 1e-12)
                # over the objects where the network's deviation is equal or better (0.01 mm)
                eq = [r for r in rs if r["fits"][0]["mean_dev"] <= r["fits"][mi]["mean_dev"] + 1e-5]
                cell["equal_or_better"] = len(eq)
                cell["speedup_equal_or_better"] = (sum(r["fits"][mi]["wall_s"] for r in eq) /
                                                   max(sum(r["fits"][0]["wall_s"] for r in eq), 1e-12)) if eq else math.nan
            out["cells"][f"{c}|{m}"] = cell
    return out


def verdicts(sm: dict) -> list[tuple[str, str, bool]]:
    """(method, measured, met) of the target per optimisation-only method."""
    net = sm["cells"][f"all|{NETWORK}"]
    out = []
    for m in sm["methods"][2:]:  # the optimisation-only ones
        cell = sm["cells"][f"all|{m}"]
        met = cell["speedup"] >= TARGET_SPEEDUP and net["mean_dev_mm"] <= cell["mean_dev_mm"]
        out.append((m, f"{cell['speedup']:.1f}x faster (CPU seconds {cell['cpu_s'] / max(net['cpu_s'], 1e-12):.1f}x); "
                       f"mean deviation {net['mean_dev_mm']:.2f} vs {cell['mean_dev_mm']:.2f} mm", met))
    return out


def table(sm: dict, classes: list[str] | None = None) -> list[str]:
    """The table of `sm`'s cells, of `classes` (default all of them, "all" last)."""
    lines = ["| class | method | n | wall s | CPU s | evaluations (mean) | mean deviation mm | Er | "
             "speed ratio | network equal or better: n, speed ratio | budget spent / gave up |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for c in sm["classes"] if classes is None else classes:
        for mi, m in enumerate(sm["methods"]):
            x = sm["cells"][f"{c}|{m}"]
            name = f"**{c}**" if c == "all" else c
            acc = f" (class accuracy {sm['accuracy'][c]:.2f})" if mi == 0 else ""
            ratio = f"{x['speedup']:.1f}x" if mi else "1"
            eq = f"{x['equal_or_better']}, {x['speedup_equal_or_better']:.1f}x" if mi and m != ALONE else ""
            lines.append(f"| {name} | {m}{acc} | {x['n']} | {x['wall_s']:.2f} | {x['cpu_s']:.2f} | "
                         f"{x['evaluations']:.0f} | {x['mean_dev_mm']:.2f} | {x['Er']:.4f} | {ratio} | {eq} | "
                         f"{x['spent']} / {x['gave_up']} |")
    return lines


def markdown(sm: dict, rows: list[dict], header: dict) -> tuple[str, str]:
    """(docs/results.md's section, the detail page's) of a run: `sm` its summary(), `rows` its clouds."""
    argv = [a for a in header.get("argv", []) if a != "--markdown"]
    for flag in ("--json", "--results"):  # where this run kept its files: not part of the measurement
        while flag in argv and argv.index(flag) + 1 < len(argv):
            del argv[argv.index(flag):argv.index(flag) + 2]
    cmd = ".venv/bin/python -m scan_to_cad.tools.bench_optimisation_only " + \
        " ".join(shlex.quote(a) for a in argv + ["--markdown"])
    net = sm["cells"][f"all|{NETWORK}"]
    run = (f"`{cmd.strip()}` ({header['date']}, {header['machine']}; {header['commit']}; load average "
           f"{header['load_before']} before, {header['load_after']} after; {_probe(header['speed_before'])} before, "
           f"{_probe(header['speed_after'])} after; {header['minutes']:.1f} min).")
    clouds = (f"{len(rows)} isolated as-scanned clouds: the first {header['per_class']} per class of "
              f"training.evaluate's test set (seed {header['seed']}, {N_POINTS} points, kinect){header['source']}, "
              f"without what the pipeline's DBSCAN calls noise (flying pixels, scattered outliers; "
              f"{sum(r['kept'] for r in rows) / max(sum(r['points'] for r in rows), 1):.1%} of the points kept).")
    method = ("Per cloud, side by side: the network (Model.predict with the pipeline's test-time variants), the "
              "template placed at its class and parameters (fitting.coarse_placement + polish) and refined as the "
              "pipeline refines (fitting.refine_fit with ReconstructSettings' budget, plateau, give-up and fixed "
              "parameters); and optimisation-only: the true class given, its registry defaults as the start, the "
              "same placement, refine_fit on the same objective with every parameter free, no plateau and no give-up, "
              "N x the pipeline's budget (it stops where least_squares converges or the budget is spent). The network "
              "alone: its estimate where the placement put it, timed to the placement's end. Times are "
              "whole paths (inference, placement, refinement; Blender's template evaluation included), summed over "
              "the class; evaluations are template evaluations in Blender per object; mean deviation is the "
              "cloud's mean point-to-mesh distance (mm); Er (training.metrics, Eq. 13-14) over the objects the "
              f"network classed rightly ({sum(r['fits'][0]['class_name'] == r['class'] for r in rows)} of {net['n']}); "
              "speed ratio = optimisation-only time / network time.")
    targets = ["| target | measured | |", "|---|---|---|"]
    for m, text, met in verdicts(sm):
        targets.append(f"| network + refinement >= {TARGET_SPEEDUP:g}x faster than {m} at no worse mean deviation | "
                       f"{text} | {'**met**' if met else '**missed**'} |")
    return sections(run, clouds, method, targets, reading(sm), table(sm, ["all"]), table(sm))


def sections(run: str, clouds: str, method: str, targets: list[str], reading_lines: list[str],
             overall: list[str], per_class: list[str]) -> tuple[str, str]:
    """The summary (targets, what the overall rows say, the overall rows) and the detail (how
    each method runs, the table per class): markdown()'s layout of its parts."""
    from scan_to_cad.tools.results_doc import detail_link

    heading = "## Network + refinement against optimisation-only fitting, per class (issue 28)"
    return ("\n".join(["## Network + refinement against optimisation-only fitting (issue 28)", "",
                       f"{run} {clouds}", "", *targets, "", *reading_lines, "", *overall, "",
                       f"Per class, and how each method is run and timed: {detail_link(heading)}."]),
            "\n".join([heading, "", f"{run} {clouds} {method}", "", *per_class]))


def reading(sm: dict) -> list[str]:
    """What the overall rows say, in words (figures from the table)."""
    net = sm["cells"][f"all|{NETWORK}"]
    out = []
    for m in sm["methods"][2:]:
        x = sm["cells"][f"all|{m}"]
        out.append(f"- {m}: {x['evaluations']:.0f} template evaluations per object against the network's "
                   f"{net['evaluations']:.0f}; the budget spent on {x['spent']} of {x['n']} (elsewhere least_squares "
                   f"converged); mean deviation {x['mean_dev_mm']:.2f} mm against {net['mean_dev_mm']:.2f} mm "
                   f"(the network's equal or better on {x['equal_or_better']} of {x['n']}); Erm {x['Er']:.4f} "
                   f"against {net['Er']:.4f}.")
    return out


def machine_header(argv: list[str], argv_seed: int, per_class: int, source: str) -> dict:
    from scan_to_cad.tools.results_doc import machine_info, speed_note

    import subprocess
    try:
        commit = subprocess.run(["git", "-C", os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                 "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                check=False).stdout.strip()
    except OSError:
        commit = ""
    return {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "machine": machine_info(),
            "commit": f"HEAD {commit}" if commit else "", "load_before": _load(), "speed_before": speed_note(),
            "seed": argv_seed, "per_class": per_class, "source": source, "argv": argv}


def _probe(note: str) -> str:
    """'speed probe N ms' of a results_doc.speed_note (its explanation said once in the docs)."""
    return note.split(" (")[0]


def _load() -> str:
    return ", ".join(f"{x:.1f}" for x in os.getloadavg())


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--per-class", type=int, default=5, help="clouds per class (default 5)")
    ap.add_argument("--seed", type=int, default=MIN_SEED, help="the test set's seed (>= 777000; default 777000)")
    ap.add_argument("--classes", default="furniture", help="'furniture' or a comma-separated list of classes")
    ap.add_argument("--factors", type=float, nargs="+", default=[1.0, 10.0],
                    help="optimisation-only budgets as multiples of the pipeline's (default 1 10)")
    ap.add_argument("--starts", type=int, nargs="+", default=[1],
                    help="optimisation-only starts: the defaults, then random parameter sets (default 1)")
    ap.add_argument("--setting", action="append", default=[], metavar="NAME=VALUE",
                    help="a ReconstructSettings knob for both methods (repeatable)")
    ap.add_argument("--test-dir", help="read the clouds from a cached test set (training.evaluate's) instead")
    ap.add_argument("--json", help="also write every cloud's fits here")
    ap.add_argument("--from-json", help="no run: the tables of an earlier run's --json")
    ap.add_argument("--markdown", action="store_true",
                    help="write the docs/results.md section (the per-class table: docs/results_detail.md)")
    ap.add_argument("--results", default=None,
                    help="the summary page (default docs/results.md; its detail page beside it)")
    a = ap.parse_args(argv)
    try:
        from scan_to_cad.addon.inference import load_model
        from scan_to_cad.addon.reconstruct.settings import override_settings, setting_items

        reg = load_registry()
        if a.from_json:
            return report_saved(a.from_json, reg, a.markdown, a.results)
        s = override_settings(ReconstructSettings(), setting_items(a.setting)) if a.setting else ReconstructSettings()
        names = [c.name for c in resolve_classes(a.classes, reg)]
        if a.seed < MIN_SEED:
            raise ScanToCADError(f"Test seeds must be >= {MIN_SEED} (never used in training); got {a.seed}")
        if a.per_class < 1 or any(f <= 0 for f in a.factors) or any(k < 1 for k in a.starts):
            raise ScanToCADError("--per-class, --factors and --starts must be positive")
        bad = [n for n in names if reg.get(n).group not in ("chairs", "tables")]
        if bad:
            raise ScanToCADError(f"Only furniture classes have a test set here; not {', '.join(bad)}")
        source = f", read from `{a.test_dir}`" if a.test_dir else ", made here with addon.datagen"
        header = machine_header(argv, a.seed, a.per_class, source)
        print(f"# {header['machine']}; load {header['load_before']}; {header['speed_before']}", flush=True)
        t0 = time.perf_counter()
        model = load_model("furniture", reg)
        from scan_to_cad.operators.templates import Evaluator  # bpy: the templates are evaluated in Blender

        with Evaluator(reg) as ev:
            clouds = read_clouds(a.test_dir, names, a.per_class) if a.test_dir else \
                make_clouds(ev, names, a.per_class, a.seed, reg)
            rows = collect(clouds, model, ev, reg, s, tuple(a.factors), starts=tuple(a.starts))
        from scan_to_cad.tools.results_doc import speed_note

        header.update(load_after=_load(), speed_after=speed_note(), minutes=(time.perf_counter() - t0) / 60)
        sm = summary(rows, reg)
        print(f"# load {header['load_after']}; {header['speed_after']}")
        print("\n".join(table(sm)))
        for m, text, met in verdicts(sm):
            print(f"target >= {TARGET_SPEEDUP:g}x at no worse mean deviation against {m}: {text}: "
                  f"{'met' if met else 'missed'}")
        if a.json:
            with open(a.json, "w", encoding="utf-8") as fh:
                json.dump({"header": header, "rows": rows, "summary": sm}, fh, indent=1)
        if a.markdown:
            write_markdown(sm, rows, header, a.results)
    except ScanToCADError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


def write_markdown(sm: dict, rows: list[dict], header: dict, path: str | None) -> None:
    """The section of `path` (default docs/results.md) and its detail on the page beside it."""
    from scan_to_cad.tools.results_doc import RESULTS, update_with_detail

    print("wrote", *update_with_detail(SECTION, *markdown(sm, rows, header), path or RESULTS))


def report_saved(path: str, reg: Registry, write: bool, results: str | None) -> int:
    """The tables (and with `write` the section) of a saved --json run."""
    try:
        with open(path, encoding="utf-8") as fh:
            saved = json.load(fh)
        header, rows = saved["header"], saved["rows"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ScanToCADError(f"Cannot read the saved run {path}: {exc}") from exc
    sm = summary(rows, reg)
    print("\n".join(table(sm)))
    if write:
        write_markdown(sm, rows, header, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
