"""Benchmark: test-time variants as disjoint subsets of a large cloud against the cloud and
its copies (preprocess.preprocess_variants, ReconstructSettings.subset_models).

    .venv/bin/python -m tools.bench_subsets [--isolated 40] [--room-clusters 30] [--pipeline-rooms 12]
        [--robot-rooms 10]

Each part compares the reading Reconstruct Scene uses by default (a cluster's 4096 points,
the cloud and 3 copies: mirrored / jittered 80% subsets) with the subset reading (8192
points, 4 disjoint subsets of 2048, each cleaned on its own, every stage averaged over
them), both with 4 network passes per cloud:
- isolated: fresh as-scanned clouds of 16384 (furniture, --isolated per class, seed 999300)
  and 8192 points (robot, 5 x --isolated clouds, seed 999200), those scanned with at
  least 8192 hits: a random 4096 of them against 8192; furniture Erm (true class) and
  accuracy, robot mean absolute angle error;
- room clusters: the clusters the reconstruction cuts out of tuning rooms 240000..
  (training.room_clusters.pipeline_clouds, at most 8192 points, mostly one instance): a
  random 4096 of each against all; Erm (true class) and accuracy before placement;
- pipeline rooms: reconstruct() of tuning rooms (furniture 240000.., robot 211000.. and
  212000..) with subset_models [] against ["furniture", "robot"], in alternating order;
  recall, class accuracy, Erm after refinement, robot A1-A4 after refinement.
Prints the figures (docs/results.md, "Test-time variants from disjoint subsets", has a run).
"""
from __future__ import annotations

import argparse
import glob
import os
import tempfile
import time

import numpy as np

from scan_to_cad.addon.datagen import generate_dataset, load_shard
from scan_to_cad.addon.inference import load_model
from scan_to_cad.addon.reconstruct import ReconstructSettings, reconstruct
from scan_to_cad.addon.registry import load_registry

VARIANTS = 4
SMALL, LARGE = 4096, 8192


def relative_error(tc, est: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Er per parameter, as bench_reconstruct and training/metrics.py (floored denominator)."""
    from scan_to_cad.addon.metrics import relative_floor

    return np.abs(est - true) / np.maximum(np.abs(true), relative_floor(tc))


def erm(rows: list[tuple[int, np.ndarray]]) -> float:
    """Mean over classes of the mean over that class's parameters (Eq. 14)."""
    classes = sorted({c for c, _ in rows})
    return float(np.mean([np.mean([e for c, e in rows if c == ci], axis=0).mean() for ci in classes]))


def readings(model, cloud: np.ndarray, rng) -> dict:
    """{reading: Outputs} of one cloud: copies of a random SMALL subset, subsets of it all."""
    small = cloud if len(cloud) <= SMALL else cloud[np.sort(rng.choice(len(cloud), SMALL, replace=False))]
    return {"copies, 4096 points": model.outputs([small], VARIANTS),
            "subsets, 8192 points": model.outputs([cloud[:LARGE]], VARIANTS, subsets=True)}


def report(title: str, rows: dict) -> None:
    print(title)
    for key, rr in rows.items():
        print(f"  {key:22s} n {len(rr)}  accuracy {np.mean([ok for _, _, ok in rr]):.4f}  "
              f"Erm {erm([(c, e) for c, e, _ in rr]):.4f}")


def isolated(per_class: int) -> None:
    from scan_to_cad.operators import templates  # bpy: the templates are evaluated in Blender

    furniture, robot = load_model("furniture"), load_model("robot")
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        for which, model, n_points, count, seed in (("furniture", furniture, 16384, per_class, 999300),
                                                     ("robot", robot, LARGE, 5 * per_class, 999200)):
            t = time.perf_counter()
            d = os.path.join(tmp, which)
            generate_dataset(which, count, d, seed=seed, mode="as-scanned", n_points=n_points, workers=2,
                             evaluate_factory=templates.evaluate_factory(2))
            shards = [load_shard(p) for p in sorted(glob.glob(os.path.join(d, "shard_*.npz")))]
            rows: dict = {}
            angles: dict = {}
            for s in shards:
                for pts, ci, params, hits in zip(s["points"], s["class_index"], s["params"], s["n_hits"]):
                    if hits < LARGE:
                        continue  # resampled with repeats: not disjoint subsets
                    tc = model.classes[int(ci)]
                    a, b = model.slices[int(ci)]
                    true = np.asarray(params, np.float64)[:b - a]
                    for key, out in readings(model, pts.astype(np.float64), rng).items():
                        est = tc.lows + np.clip(out.params[0, a:b], 0, 1) * (tc.highs - tc.lows)
                        rows.setdefault(key, []).append((int(ci), relative_error(tc, est, true),
                                                         int(out.probs[0].argmax()) == int(ci)))
                        angles.setdefault(key, []).append(np.abs(est - true))
            report(f"isolated {which} clouds ({n_points} points scanned, seed {seed}; "
                   f"{time.perf_counter() - t:.0f} s):", rows)
            if which == "robot":
                for key, v in angles.items():
                    print(f"  {key:22s} A1-A4 mean abs error (deg) {np.round(np.mean(v, axis=0), 2)}, "
                          f"mean {np.mean(v):.2f}")


def room_clusters(n_rooms: int) -> None:
    from scan_to_cad.operators.templates import Evaluator
    from scan_to_cad.addon import rooms
    from scan_to_cad.training.room_clusters import pipeline_clouds

    reg = load_registry()
    model = load_model("furniture", reg)
    rng = np.random.default_rng(0)
    rows: dict = {}
    with Evaluator() as ev:
        for i in range(n_rooms):
            room = rooms.make_room(240000 + i, ev, registry=reg)
            for j, cloud in pipeline_clouds(room, ReconstructSettings(max_points_per_cluster=LARGE), LARGE):
                inst = room.instances[j]
                if inst.class_name not in model.class_names:
                    continue
                ci = model.class_names.index(inst.class_name)
                tc, (a, b) = model.classes[ci], model.slices[ci]
                cloud = cloud[np.isfinite(cloud).all(axis=1)].astype(np.float64)
                for key, out in readings(model, cloud, rng).items():
                    est = tc.lows + np.clip(out.params[0, a:b], 0, 1) * (tc.highs - tc.lows)
                    rows.setdefault(key, []).append((ci, relative_error(tc, est, np.asarray(inst.params)),
                                                     int(out.probs[0].argmax()) == ci))
    report(f"furniture clusters of tuning rooms 240000..{240000 + n_rooms - 1} (before placement):", rows)


def pipeline_rooms(n_furniture: int, n_robot: int) -> None:
    from scan_to_cad.operators.templates import Evaluator
    from scan_to_cad.tools.bench_reconstruct import evaluate_room, make_room, summarise

    reg = load_registry()
    models = {"furniture": load_model("furniture", reg), "robot": load_model("robot", reg)}
    settings = {"copies": ReconstructSettings(), "subsets": ReconstructSettings(subset_models=["furniture", "robot"])}
    with Evaluator() as ev:
        for kind, seeds in (("furniture", [240000 + i for i in range(n_furniture)]),
                            ("robot", [211000 + i for i in range(n_robot)] + [212000 + i for i in range(n_robot)])):
            if not seeds:
                continue
            evals: dict = {k: [] for k in settings}
            for k, seed in enumerate(seeds):
                room = make_room(seed, ev, reg, classes=kind)
                for key in (list(settings) if k % 2 == 0 else list(settings)[::-1]):
                    res = reconstruct(room.points, models, ev, settings[key], registry=reg)
                    evals[key].append(evaluate_room(res, room, reg))
            print(f"reconstruct() of {len(seeds)} tuning {kind} rooms ({seeds[0]}..):")
            for key, evs in evals.items():
                s = summarise(evs, reg)
                line = (f"  {key:8s} recall {s['recall']:.3f} precision {s['precision']:.3f} "
                        f"class {s['class_accuracy']:.3f} Erm before {s['Erm_before']:.4f} after {s['Erm_after']:.4f}")
                if kind == "robot":
                    after = [p.abs_after for e in evs for p in e["pairs"] if p.abs_after is not None]
                    line += f"  A1-A4 after {np.round(np.mean(after, axis=0), 2)}"
                print(line)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--isolated", type=int, default=40, help="furniture clouds per class (0: skip)")
    ap.add_argument("--room-clusters", type=int, default=30, help="tuning rooms (0: skip)")
    ap.add_argument("--pipeline-rooms", type=int, default=12, help="furniture tuning rooms (0: skip)")
    ap.add_argument("--robot-rooms", type=int, default=10, help="robot tuning rooms of each of 211000, 212000")
    a = ap.parse_args(argv)
    if a.isolated:
        isolated(a.isolated)
    if a.room_clusters:
        room_clusters(a.room_clusters)
    if a.pipeline_rooms or a.robot_rooms:
        pipeline_rooms(a.pipeline_rooms, a.robot_rooms)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
