"""Touching furniture (issue 27 item 3): synthetic rooms whose pieces stand 1-2 cm apart
(chairs pushed against their table and against each other), each reconstructed twice in
the same process, back to back: without the cut at tops and seats (old:
split_furniture_extent=inf, the pipeline as it was before it) and with the defaults (new).

    .venv/bin/python tools/bench_touching.py --set tuning --rooms 12
    .venv/bin/python tools/bench_touching.py --set reporting --rooms 12 [--markdown]
    .venv/bin/python tools/bench_touching.py --set e --rooms 8     # (e) rooms, margin 0.3: unchanged?

Sets (seeds, placement margin): tuning 265000.. and reporting 275000.. with margin 0.01 m
(addon/rooms placement: footprints at least that far apart; chairs at a table 1-26 cm from
its edge); tuning decisions were taken on the tuning set only, the reporting set was run
once they were. e (250000..) and f (290000..) are tools/bench_reconstruct.py's hold-out
rooms (margin 0.3), run here to check that nothing is lost where nothing touches. The
seeds avoid tools/bench_reconstruct.py's (a) 200000.., (e), (f) and its tuning rooms
240000/260000/270000/280000 + 0..19.

Scoring is bench_reconstruct's (fitted origin within 20 cm, one-to-one): recall,
precision, class accuracy, Erm after refinement, and recall over the truth pieces that
touch another (a point within 3 cm of another piece's point). Prints the machine, the
load average before and after, and each side's reconstruct() time (a speed probe).
--markdown writes the summary into docs/results.md between <!-- bench_touching:start/end -->
(--json saves a run's results, with its machine, load and arguments; --from-json A.json B.json
--markdown writes the tables of several runs made side by side).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from scan_to_cad.addon.inference import load_model
from scan_to_cad.addon.reconstruct import ReconstructSettings, reconstruct
from scan_to_cad.addon.registry import load_registry
from scan_to_cad.tools.bench_reconstruct import cpu_load, evaluate_room, fmt, summarise
from scan_to_cad.tools.results_doc import machine_info, update_section

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: name: (first seed, placement margin in m)
SETS = {"tuning": (265000, 0.01), "reporting": (275000, 0.01), "e": (250000, 0.3), "f": (290000, 0.3)}
TOUCH = 0.03  # m: a piece with a point this close to another piece's point touches it


def log(*a):
    print(*a, flush=True)


def touching(room) -> np.ndarray:
    """(n_instances,) bool: the truth pieces with a point within TOUCH of another piece's."""
    from scipy.spatial import cKDTree

    lab = room.labels
    out = np.zeros(len(room.instances), dtype=bool)
    own = lab >= 0
    pts, lab = room.points[own].astype(np.float64), lab[own]
    step = max(1, len(pts) // 400000)  # a thinned cloud keeps 1-3 cm spacing on surfaces
    pts, lab = pts[::step], lab[::step]
    for i in range(len(room.instances)):
        mine, other = lab == i, lab != i
        if mine.any() and other.any():
            d, _ = cKDTree(pts[other]).query(pts[mine], distance_upper_bound=TOUCH)
            out[i] = bool(np.isfinite(d).any())
    return out


def run(set_name: str, n_rooms: int, model_path: str) -> dict:
    from scan_to_cad.addon import rooms
    from scan_to_cad.operators.templates import Evaluator

    seed0, margin = SETS[set_name]
    registry = load_registry()
    models = {"furniture": load_model(model_path, registry)}
    sides = {"old": ReconstructSettings(split_furniture_extent=float("inf")), "new": ReconstructSettings()}
    evals = {k: [] for k in sides}
    times = {k: [] for k in sides}
    touch_hits = {k: 0 for k in sides}
    n_touch = 0
    with Evaluator(registry) as ev:
        for seed in range(seed0, seed0 + n_rooms):
            room = rooms.make_room(seed, ev, registry=registry, margin=margin)
            touch = touching(room)
            n_touch += int(touch.sum())
            line = [f"room {seed}: {len(room.points) // 1000}k points, {len(room.instances)} pieces, "
                    f"{int(touch.sum())} touching"]
            for side, settings in sides.items():
                t0 = time.perf_counter()
                res = reconstruct(room.points, models, ev, settings, registry=registry)
                times[side].append(time.perf_counter() - t0)
                e = evaluate_room(res, room, registry)
                evals[side].append(e)
                touch_hits[side] += int(sum(touch[i] for i in _matched_truth(res, room)))
                line.append(f"{side}: fitted {e['n_objects']} matched {len(e['pairs'])} right class "
                            f"{sum(p.truth_class == p.pred_class for p in e['pairs'])} "
                            f"({times[side][-1]:.1f} s)")
            log("  " + "; ".join(line))
    out = {"set": set_name, "seeds": f"{seed0}..{seed0 + n_rooms - 1}", "margin": margin, "touching": n_touch}
    for side in sides:
        s = summarise(evals[side], registry)
        out[side] = {k: s[k] for k in ("truth", "objects", "matched", "recall", "precision", "class_accuracy",
                                       "Erm_after", "missed", "false_positives")}
        out[side]["touching_recall"] = touch_hits[side] / max(n_touch, 1)
        out[side]["touching_matched"] = touch_hits[side]
        out[side]["time_s"] = float(np.mean(times[side]))
    return out


def _matched_truth(res, room) -> set[int]:
    from scan_to_cad.tools.bench_reconstruct import match
    return {ii for _, ii in match(res.objects, room.instances)}


def table(r: dict) -> list[str]:
    o, n = r["old"], r["new"]
    rows = [("recall", "recall", lambda s: f"{fmt(s['recall'])} ({s['matched']}/{s['truth']})"),
            ("recall of touching pieces", None,
             lambda s: f"{fmt(s['touching_recall'])} ({s['touching_matched']}/{r['touching']})"),
            ("precision", None, lambda s: f"{fmt(s['precision'])} ({s['matched']}/{s['objects']})"),
            ("class accuracy (matched)", None, lambda s: fmt(s["class_accuracy"])),
            ("Erm after refinement", None, lambda s: fmt(s["Erm_after"], 4)),
            ("mean reconstruct() time (s)", None, lambda s: fmt(s["time_s"], 1))]
    out = [f"Set {r['set']} (seeds {r['seeds']}, margin {r['margin']} m, {o['truth']} pieces, "
           f"{r['touching']} touching another):", "", "| metric | old (no cut) | new |", "|---|---|---|"]
    out += [f"| {name} | {f(o)} | {f(n)} |" for name, _, f in rows]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--set", action="append", choices=sorted(SETS), help="room sets (repeatable; default tuning)")
    ap.add_argument("--rooms", type=int, default=12, help="rooms per set")
    ap.add_argument("--model", default=os.path.join(ROOT, "onnx", "furniture.onnx"))
    ap.add_argument("--markdown", action="store_true", help="write the tables into docs/results.md")
    ap.add_argument("--json", help="also write the results here")
    ap.add_argument("--from-json", nargs="+", metavar="JSON", help="no rooms: the tables of earlier --json runs")
    args = ap.parse_args(argv)
    if args.rooms < 1:
        ap.error("--rooms must be at least 1")
    started = time.strftime("%Y-%m-%d %H:%M", time.gmtime())
    log(f"bench_touching: {started} UTC, {machine_info()}, {cpu_load()}")
    results = []
    for path in args.from_json or []:
        with open(path, encoding="utf-8") as fh:
            results += json.load(fh)["results"]
    for name in [] if args.from_json else args.set or ["tuning"]:
        log(f"set {name}")
        results.append(run(name, args.rooms, args.model))
        if args.json:
            with open(args.json, "w", encoding="utf-8") as fh:
                json.dump({"started": started, "machine": machine_info(), "argv": sys.argv[1:],
                           "load_end": cpu_load(), "results": results}, fh, indent=1, default=str)
        for line in table(results[-1]):
            log(line)
        log("missed old", results[-1]["old"]["missed"], "new", results[-1]["new"]["missed"])
        log("false old", results[-1]["old"]["false_positives"], "new", results[-1]["new"]["false_positives"])
    log(f"done: {cpu_load()}")
    if args.markdown:
        cmd = "python tools/bench_touching.py " + " ".join(argv if argv is not None else sys.argv[1:])
        md = ["## Touching furniture (tools/bench_touching.py, issue 27 item 3)", "",
              "Old = the same code with split_furniture_extent=inf (without the cut), run on each room just "
              "before new, in the same process. Rooms with 1 cm placement margin: tuning set 265000.. (every "
              "decision), reporting set 275000.. (shown here, run once the decisions were taken); e and f: "
              "tools/bench_reconstruct.py's hold-out rooms (margin 0.3 m), where nothing touches. A piece "
              f"touches another when a point of it lies within {TOUCH * 100:.0f} cm of the other's.", ""]
        runs = []
        for path in args.from_json or []:
            with open(path, encoding="utf-8") as fh:
                meta = json.load(fh)
            runs.append(f"`python tools/bench_touching.py {' '.join(meta['argv'])}` ({meta['started']} UTC, "
                        f"{meta['machine']}; at the end {meta['load_end']})")
        md += [f"`{cmd}` ({started} UTC, {machine_info()})" if not runs else "Runs: " + "; ".join(runs) + ".", ""]
        for r in results:
            md += table(r) + [""]
        update_section("bench_touching", "\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
