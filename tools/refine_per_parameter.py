"""Does the refinement help each parameter? Per class and parameter, the relative error Er
before refinement (the network and its detail stages) and after it, over the matched,
rightly classified objects of synthetic tuning rooms; the list that chooses
ReconstructSettings.refine_fixed (reconstruct.REFINE_FIXED: parameters the refinement pulls
the wrong way keep the estimate).

    .venv/bin/python -m tools.refine_per_parameter [--seed 260000] [--rooms 40] [--setting NAME=VALUE]

A parameter is marked "worse" where its mean paired difference (after - before) exceeds
both 0.003 and twice its standard error. Parameters in refine_fixed show a zero difference.
--setting: ReconstructSettings fields (the CLI's --setting); with --against-default each
room is also reconstructed with the default settings, and the table compares the two
refinements' Er on the objects both matched (after (default) -> after (set)).

Replaying the refinement alone (the global search's settings, refine_search*: the same
objects and starts, no re-run of the pipeline; docs/experiments/2026-12-21-global-search.md):

    .venv/bin/python -m tools.refine_per_parameter --capture /tmp/cap240.pkl --seed 240000 --rooms 8 [--robot]
    .venv/bin/python -m tools.refine_per_parameter --replay /tmp/cap240.pkl --classes Chair_3,Table_5 \
        --variant "refine_search_evaluations=0" --variant "refine_search_evaluations=20;refine_search_values=9"

--capture records every refinement of the default pipeline on the rooms (generated once into
--rooms-dir) with the truth of the objects matched with their class; --replay runs each
captured call once per --variant (";"-separated NAME=VALUE settings) and prints Er per class
and parameter (the start where the refinement was not kept, as the pipeline does), the mean
deviation and the CPU time.
"""
from __future__ import annotations

import argparse

import numpy as np

from scan_to_cad.addon.inference import load_model
from scan_to_cad.addon.reconstruct import ReconstructSettings, reconstruct
from scan_to_cad.addon.registry import load_registry


def _settings(items) -> ReconstructSettings:
    from scan_to_cad.operators import jobs

    s = ReconstructSettings()
    jobs.override_settings(s, jobs.setting_items(items))
    s.validate()
    return s


def _by_truth(res, room, reg) -> dict:
    """{true instance index: bench_reconstruct.Pair} of the objects matched with the right class."""
    from scan_to_cad.tools.bench_reconstruct import evaluate_room, match

    pairs = evaluate_room(res, room, reg)["pairs"]  # in match's order
    return {ii: p for (_, ii), p in zip(match(res.objects, room.instances), pairs) if p.rel_after is not None}


def collect(seed0: int, n_rooms: int, items=(), against_default: bool = False
            ) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(class, Er before (k,), Er after (k,)) of every matched object of the right class; with
    against_default, (class, Er after with the default settings, Er after with `items`) of
    the objects (by their true instance) matched rightly in both."""
    from scan_to_cad.operators.templates import Evaluator
    from scan_to_cad.tools.bench_reconstruct import make_room

    reg = load_registry()
    models = {k: load_model(k, reg) for k in ("furniture", "robot")}
    settings = _settings(items)
    rows = []
    with Evaluator() as ev:
        for i in range(n_rooms):
            room = make_room(seed0 + i, ev, reg)
            new = _by_truth(reconstruct(room.points, models, ev, settings, registry=reg), room, reg)
            if not against_default:
                rows += [(p.truth_class, p.rel_before, p.rel_after) for p in new.values()]
                continue
            old = _by_truth(reconstruct(room.points, models, ev, ReconstructSettings(), registry=reg), room, reg)
            rows += [(p.truth_class, old[i].rel_after, p.rel_after) for i, p in new.items() if i in old]
            print(f"room {seed0 + i}: {len(rows)} objects so far", flush=True)
    return rows


def capture(seeds: list[int], rooms_dir: str, out: str, robot: bool = False) -> None:
    """Every refinement of the pipeline's default run on the rooms, with its inputs (the
    cluster subset, the start, refine_fit's arguments) and, where the object matched a true
    instance of its class, the truth's parameters: pickled to `out` for replay."""
    import pickle

    from scan_to_cad.addon import fitting
    from scan_to_cad.addon.reconstruct import rounds
    from scan_to_cad.operators.templates import Evaluator
    from scan_to_cad.tools.ab_reconstruct import _cached_room
    from scan_to_cad.tools.bench_reconstruct import match

    reg = load_registry()
    # robot rooms (bench_reconstruct's part (b)): the robot model alone
    models = {k: load_model(k, reg) for k in (("robot",) if robot else ("furniture", "robot"))}
    calls, real = [], fitting.refine_fit

    def recording(cluster, class_name, lows, highs, evaluate, params0, pose0, **kw):
        kw = {k: v for k, v in kw.items() if k != "cancel"}
        calls.append(dict(cluster=np.array(cluster), class_name=class_name, params0=np.array(params0),
                          pose0=tuple(pose0), kw=kw, truth=None))
        return real(cluster, class_name, lows, highs, evaluate, params0, pose0, **kw)

    rounds.refine_fit = recording
    kept = []
    try:
        with Evaluator(reg) as ev:
            for seed in seeds:
                room = _cached_room(rooms_dir, seed, ev, reg, **({"classes": "robot"} if robot else {}))
                calls.clear()
                res = reconstruct(room.points, models, ev, ReconstructSettings(), registry=reg)
                for oi, ii in match(res.objects, room.instances):
                    o, inst = res.objects[oi], room.instances[ii]
                    if o.class_name != inst.class_name:
                        continue
                    p0 = reg.get(o.class_name).as_vector(o.network_params)
                    for c in calls:
                        if c["class_name"] == o.class_name and c["truth"] is None and np.allclose(c["params0"], p0):
                            c["truth"] = np.asarray(inst.params, dtype=np.float64)
                            break
                kept += [c for c in calls if c["truth"] is not None]
                print(f"room {seed}: {len(kept)} matched refinements so far", flush=True)
    finally:
        rounds.refine_fit = real
    with open(out, "wb") as fh:
        pickle.dump(kept, fh)


def replay(path: str, variants: list[list[str]], classes: list[str]) -> list[str]:
    """The captured refinements (of `classes`, all where empty) run again with each variant's
    settings for the search (refine_search*); Er per class and parameter of the start and of
    each variant (the start where the refinement was not kept), and the CPU time."""
    import pickle
    import time

    from scan_to_cad.addon.reconstruct.settings import fixed_indices
    from scan_to_cad.operators.templates import Evaluator
    from scan_to_cad.tools.bench_reconstruct import parameter_errors, relative_floor

    reg = load_registry()
    with open(path, "rb") as fh:
        calls = [c for c in pickle.load(fh) if not classes or c["class_name"] in classes]
    rows = {v: [] for v in range(len(variants))}
    cpu = [0.0] * len(variants)
    with Evaluator(reg) as ev:
        for c in calls:
            tc = reg.get(c["class_name"])
            fl = np.maximum(np.abs(c["truth"]), relative_floor(tc))
            er0 = parameter_errors(tc, c["params0"], c["truth"]) / fl
            for v, items in enumerate(variants):
                s = _settings(items)
                t = time.process_time()
                ref = fitting_refine(c, tc, ev, s, fixed_indices(tc, s, "refine_search"))
                cpu[v] += time.process_time() - t
                est = ref.params if ref.improved else c["params0"]
                rows[v].append((tc.name, er0, parameter_errors(tc, est, c["truth"]) / fl, ref.mean_after,
                                parameter_errors(tc, est, c["truth"])))
    out = [f"{len(calls)} refinements of {sorted({c['class_name'] for c in calls})}"]
    for v, items in enumerate(variants):
        r = rows[v]
        per = {}
        for name, b, a, *_ in r:
            per.setdefault(name, []).append((b.mean(), a.mean()))
        erm = np.mean([np.mean([a for _, a in x]) for x in per.values()])
        out.append(f"variant {items or ['default']}: mean Er {np.mean([x[2].mean() for x in r]):.4f} "
                   f"(start {np.mean([x[1].mean() for x in r]):.4f}), class mean {erm:.4f}, mean deviation "
                   f"{np.mean([x[3] for x in r]) * 1e3:.2f} mm, cpu {cpu[v]:.1f} s; " + ", ".join(
                       f"{n} {np.mean([a for _, a in x]):.3f}" for n, x in sorted(per.items())))
        for n in sorted(per):
            names = reg.get(n).param_names
            A = np.array([a for name, _, a, *_ in r if name == n])
            out.append(f"    {n}: " + " ".join(f"{names[k]} {A[:, k].mean():.3f}" for k in range(len(names))))
            if reg.get(n).group == "robot":  # the angles' errors in degrees: mean (max)
                E = np.array([x[4] for x in r if x[0] == n])
                out.append(f"    {n} (deg): " + " ".join(f"{names[k]} {E[:, k].mean():.2f} ({E[:, k].max():.1f})"
                                                     for k in range(len(names))))
    return out


def fitting_refine(c: dict, tc, ev, s: ReconstructSettings, search: list[int]):
    """refine_fit on a captured call with s's search settings (its other arguments as captured)."""
    from scan_to_cad.addon.fitting import refine_fit

    return refine_fit(c["cluster"], tc.name, tc.lows, tc.highs, ev, c["params0"], c["pose0"], **{
        **c["kw"], **dict(search=search, search_values=s.refine_search_values,
                          search_evaluations=s.refine_search_evaluations, search_starts=s.refine_search_starts,
                          search_margin=s.refine_search_margin)})


def table(rows) -> list[str]:
    reg = load_registry()
    out, erm_b, erm_a = [], [], []
    for c in sorted({r[0] for r in rows}):
        b = np.array([r[1] for r in rows if r[0] == c])
        a = np.array([r[2] for r in rows if r[0] == c])
        erm_b.append(b.mean())
        erm_a.append(a.mean())
        out.append(f"{c} (n {len(b)}): Er {b.mean():.3f} -> {a.mean():.3f}")
        for k, name in enumerate(reg.get(c).param_names):
            d = a[:, k] - b[:, k]
            se = d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else float("inf")
            worse = "  worse" if d.mean() > max(0.003, 2 * se) else ""
            out.append(f"    {name:18s} {b[:, k].mean():.3f} -> {a[:, k].mean():.3f}  "
                       f"difference {d.mean():+.4f} (standard error {se:.4f}){worse}")
    out.append(f"Erm {np.mean(erm_b):.4f} -> {np.mean(erm_a):.4f} ({len(rows)} objects)")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=260000, help="first tuning room")
    ap.add_argument("--rooms", type=int, default=40)
    ap.add_argument("--setting", action="append", default=[], metavar="NAME=VALUE",
                    help="a ReconstructSettings field (JSON value)")
    ap.add_argument("--against-default", action="store_true",
                    help="compare the refinement with --setting against the default one, room by room")
    ap.add_argument("--capture", metavar="FILE", help="record the default run's refinements on --rooms rooms "
                                                     "from --seed (generated into --rooms-dir) for --replay")
    ap.add_argument("--robot", action="store_true", help="--capture: robot rooms, the robot model alone")
    ap.add_argument("--rooms-dir", default="/tmp/refine_rooms")
    ap.add_argument("--replay", metavar="FILE", help="rerun captured refinements once per --variant")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME=VALUE[;NAME=VALUE]",
                    help="--replay: settings of one variant ('' = the defaults)")
    ap.add_argument("--classes", default="", help="--replay: comma-separated classes (default: all)")
    a = ap.parse_args(argv)
    if a.capture:
        capture(list(range(a.seed, a.seed + a.rooms)), a.rooms_dir, a.capture, a.robot)
        return 0
    if a.replay:
        variants = [[x for x in v.split(";") if x] for v in (a.variant or [""])]
        print("\n".join(replay(a.replay, variants, [c for c in a.classes.split(",") if c])))
        return 0
    print("\n".join(table(collect(a.seed, a.rooms, a.setting, a.against_default))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
