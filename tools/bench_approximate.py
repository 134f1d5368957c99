"""Approximate fits, paired: the same rooms reconstructed with approximate_fits off (the
close-fit rules alone, as before the furniture gate) and on, side by side.

    .venv/bin/python -m scan_to_cad.tools.bench_approximate [--rooms 8] [--varied-rooms 8]
        [--seed 260000] [--varied-seed 370000] [--furniture-model PATH] [--json OUT]

Two kinds of TUNING rooms (never the benchmark's (a) 200000.., (e) 250000.., (f) 290000..):
- plain rooms (addon.rooms.make_room, seeds from --seed): the templates' own world; the gate
  must add no false fits here (precision, recall, class accuracy as bench_reconstruct counts);
- varied rooms (the same generator through addon.variation.VariedEvaluate, seeds from
  --varied-seed, an own seed range apart from train_gate's 350000.. / 360000..): pieces with
  armrests, cushions, castors, drawer units and things on tables that no template fits
  closely, and non-furniture objects (bins, plants, people, ...) in the places of pieces.
  Furniture recall counts template and varied pieces (right group within MATCH_RADIUS);
  a fit on an "other" object or on nothing is a false fit.
Prints a speed probe and the load average with the figures.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace

import numpy as np

from scan_to_cad.addon import rooms
from scan_to_cad.addon.reconstruct import ReconstructSettings, reconstruct
from scan_to_cad.addon.registry import load_registry
from scan_to_cad.addon.variation import VariedEvaluate
from scan_to_cad.tools.bench_reconstruct import cpu_load, evaluate_room, match, summarise
from scan_to_cad.tools.results_doc import machine_info

ROOT = os.path.dirname(os.path.dirname(os.path.realpath(__file__)))


def varied_score(res, room, kinds) -> dict:
    """Right-group fits on template / varied pieces, and false fits (on "other" pieces or
    on nothing), for one varied room."""
    real = [i for i, k in enumerate(kinds) if k != "other"]
    pairs = match(res.objects, [room.instances[i] for i in real])
    right = [(oi, real[ii]) for oi, ii in pairs if res.objects[oi].group == room.instances[real[ii]].group]
    hit = {ii for _, ii in right}
    out = {"template": sum(kinds[i] == "template" for i in real), "varied": sum(kinds[i] == "varied" for i in real)}
    out["template_hit"] = sum(kinds[i] == "template" for i in hit)
    out["varied_hit"] = sum(kinds[i] == "varied" for i in hit)
    out["approximate"] = sum(o.fit == "approximate" for o in res.objects)
    out["false"] = len(res.objects) - len(right)
    out["other"] = sum(k == "other" for k in kinds)
    return out


def run(args) -> dict:
    from scan_to_cad.addon.inference import load_model
    from scan_to_cad.operators.templates import Evaluator

    registry = load_registry()
    model_path = args.furniture_model or os.path.join(ROOT, "onnx", "furniture.onnx")
    models = {"furniture": load_model(model_path, registry)}
    ev = Evaluator(registry)
    groups = {c.name: c.group for c in registry.classes}
    arms = {"off": ReconstructSettings(approximate_fits=False), "on": ReconstructSettings()}
    for k, v in args.setting:
        arms = {a: replace(s, **{k: v}) for a, s in arms.items()}
    plain = {a: [] for a in arms}
    varied = {a: [] for a in arms}
    times = {a: 0.0 for a in arms}
    for i in range(args.rooms):
        room = rooms.make_room(args.seed + i, ev, registry=registry)
        for a, s in arms.items():
            res = reconstruct(room.points, models, ev, s, registry=registry)
            times[a] += res.timings["total"]
            plain[a].append(evaluate_room(res, room, registry))
        print(f"plain room {args.seed + i}: " + ", ".join(
            f"{a} {plain[a][-1]['n_objects']} fitted / {len(plain[a][-1]['pairs'])} matched" for a in arms), flush=True)
    for i in range(args.varied_rooms):
        seed = args.varied_seed + i
        ve = VariedEvaluate(ev, groups, seed=seed)
        room = rooms.make_room(seed, ve, registry=registry)
        kinds = [ve.kind_of(inst.class_name, inst.params) for inst in room.instances]
        for a, s in arms.items():
            res = reconstruct(room.points, models, ev, s, registry=registry)
            times[a] += res.timings["total"]
            varied[a].append(varied_score(res, room, kinds))
        print(f"varied room {seed}: " + ", ".join(f"{a} {varied[a][-1]}" for a in arms), flush=True)
    out = {"model": os.path.relpath(model_path, ROOT) if model_path.startswith(ROOT) else model_path,
           "plain_seeds": [args.seed, args.seed + args.rooms], "varied_seeds": [args.varied_seed,
                                                                                args.varied_seed + args.varied_rooms],
           "machine": machine_info(), "load": cpu_load(), "arms": {}}
    for a in arms:
        s = summarise(plain[a], registry) if plain[a] else {}
        tot = {k: sum(r[k] for r in varied[a]) for k in ("template", "varied", "template_hit", "varied_hit",
                                                          "approximate", "false", "other")}
        out["arms"][a] = {"plain": {k: s.get(k) for k in ("truth", "objects", "recall", "precision",
                                                          "class_accuracy", "Erm_after", "false_positives")},
                          "varied": tot, "reconstruct_s": round(times[a], 1)}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rooms", type=int, default=8)
    ap.add_argument("--varied-rooms", type=int, default=8)
    ap.add_argument("--seed", type=int, default=260000)
    ap.add_argument("--varied-seed", type=int, default=370000)
    ap.add_argument("--furniture-model")
    ap.add_argument("--setting", action="append", default=[], type=lambda t: (t.split("=")[0], json.loads(t.split("=", 1)[1])),
                    metavar="NAME=JSON")
    ap.add_argument("--json", metavar="OUT")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    out = run(args)
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    for a, r in out["arms"].items():
        p, v = r["plain"], r["varied"]
        print(f"approximate fits {a}: plain rooms recall {p['recall']:.3f} precision {p['precision']:.3f} "
              f"class accuracy {p['class_accuracy']:.3f} Erm {p['Erm_after']:.4f} | varied rooms: templates "
              f"{v['template_hit']}/{v['template']}, varied {v['varied_hit']}/{v['varied']}, approximate "
              f"{v['approximate']}, false fits {v['false']} (others in the rooms: {v['other']}) | "
              f"{r['reconstruct_s']} s")
    print(f"machine {out['machine']}, load {out['load']}")
    if args.json:
        with open(args.json + ".tmp", "w") as fh:
            json.dump(out, fh, indent=1, default=str)
        os.replace(args.json + ".tmp", args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
