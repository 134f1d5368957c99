"""Is the refinement's Erm limited by its search or by what the scan shows? On synthetic
tuning rooms, for each matched, rightly classified object, the refinement's objective and
mean deviation are compared at the pipeline's fit and at the ground truth, and the refinement
is run once more from the truth (its parameters and pose, every parameter free):

- if the truth fits the cluster better than the pipeline's result (lower mean deviation),
  a better search would lower Erm;
- if the refinement started at the truth walks away from it (its Erm well above 0), the
  objective's optimum is not the truth: the points do not pin those parameters (occlusion,
  noise, the processing voxel), and no search on this objective can reach Erm 0.

A wider search is also tried ("sweep", --sweep): from the network's estimate at the fit's
pose, each free parameter in turn is set to the best of 5 values across its range (by a
fit score over 2000 of the cluster's points), then the refinement runs from there; the
result with the lowest score among it, the sweep's end and the pipeline's fit is kept. Two
scores: the mean point-to-mesh deviation ("dev", one-sided), and that plus 0.3 x the mean
distance of 1500 mesh samples to the cluster, both capped at 5 cm ("two-sided", as the
refinement's own coverage term). If the sweep fits better but estimates worse, the scan's
best fit is not the truth: the start, the network, sets the error.

    .venv/bin/python -m tools.refine_oracle [--seed 260000] [--rooms 20] [--sweep]

Prints per class: n, Er of the network + stages ("before"), of the pipeline ("after"), of the
refinement from the truth ("oracle"), of the sweeps; mean deviations (mm) of the pipeline
fit and of the truth over the same points; the share of objects where the truth fits better.
Then the Erm of each column, and per parameter the oracle's Er (where the objective's
optimum lies).
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np

from scipy.spatial import cKDTree

from scan_to_cad.addon.fitting import MeshDistance, check_mesh, pose_matrix, refine_fit, sample_surface, to_template
from scan_to_cad.addon.inference import load_model
from scan_to_cad.addon.reconstruct import ReconstructSettings, reconstruct
from scan_to_cad.addon.registry import load_registry


def levelled_pose(up: np.ndarray, matrix: np.ndarray) -> tuple[tuple[float, float, float], float]:
    """(yaw rad, tx, ty) of a template -> scan transform in the levelled frame, and its
    height offset (the refinement's pose stands on z = 0)."""
    m = up @ matrix
    return (math.atan2(m[1, 0], m[0, 0]), float(m[0, 3]), float(m[1, 3])), float(m[2, 3])


SWEEP_LEVELS = 5        # values per parameter across its range
SCORE_POINTS = 2000     # cluster points in the sweep's score
SCORE_SAMPLES = 1500    # mesh samples in the two-sided score
SCORE_CAP = 0.05        # m: both distances capped, as the refinement's coverage term
COVERAGE_WEIGHT = 0.3   # as fitting.refine_fit's coverage_weight
SCORES = ("dev", "two-sided")


def fit_score(ev, tc, cluster: np.ndarray, two_sided: bool):
    """score(params, pose) -> float (m) over a fixed subset of the levelled cluster: the mean
    capped point-to-mesh distance, plus (two_sided) COVERAGE_WEIGHT x the mean capped
    distance of mesh samples to the cluster."""
    rng = np.random.default_rng(0)
    pts = cluster if len(cluster) <= SCORE_POINTS else cluster[rng.choice(len(cluster), SCORE_POINTS, replace=False)]
    tree = cKDTree(cluster)

    def score(params, pose) -> float:
        V, F = check_mesh(*ev(tc.name, params), tc.name)
        out = float(np.minimum(MeshDistance(V, F)(to_template(pts, pose)), SCORE_CAP).mean())
        if two_sided:
            S, _ = sample_surface(V, F, SCORE_SAMPLES, 0)
            L = pose_matrix(*pose)
            d, _ = tree.query(S @ L[:3, :3].T + L[:3, 3], k=1, distance_upper_bound=SCORE_CAP)
            out += COVERAGE_WEIGHT * float(np.minimum(d, SCORE_CAP).mean())
        return out
    return score


def sweep_refine(ev, tc, cluster, params0, pose0, fit_params, fit_pose, fixed, settings, score) -> np.ndarray:
    """The sweep (module docstring): the parameters of the lowest score among the pipeline's
    fit, the sweep's end and the refinement from it."""
    x, cur = np.array(params0, dtype=np.float64), score(params0, pose0)
    for j in range(len(x)):
        if j in fixed:
            continue
        for v in np.linspace(tc.lows[j], tc.highs[j], SWEEP_LEVELS):
            y = x.copy()
            y[j] = v
            s = score(y, pose0)
            if s < cur:
                cur, x = s, y
    ref = refine_fit(cluster, tc.name, tc.lows, tc.highs, ev, x, pose0,
                     max_evaluations=int(settings.refine_evaluations_by_group.get(tc.group, settings.refine_evaluations)),
                     n_points=settings.refine_points, seed=settings.seed, fixed=sorted(fixed))
    cands = [(score(fit_params, fit_pose), fit_params), (cur, x), (score(ref.params, ref.pose), ref.params)]
    return min(cands, key=lambda c: c[0])[1]


def collect(seed0: int, n_rooms: int, sweep: bool = False, log=print) -> list[dict]:
    from scan_to_cad.operators.templates import Evaluator
    from scan_to_cad.addon.reconstruct import fixed_indices
    from scan_to_cad.addon.metrics import relative_floor
    from scan_to_cad.tools.bench_reconstruct import match, make_room, parameter_errors

    reg = load_registry()
    models = {k: load_model(k, reg) for k in ("furniture", "robot")}
    settings = ReconstructSettings()
    rows = []
    with Evaluator() as ev:
        for i in range(n_rooms):
            t0 = time.time()
            room = make_room(seed0 + i, ev, reg)
            res = reconstruct(room.points, models, ev, settings, registry=reg)
            up = res.up
            for oi, ii in match(res.objects, room.instances):
                o, inst = res.objects[oi], room.instances[ii]
                if o.class_name != inst.class_name:
                    continue
                tc = reg.get(inst.class_name)
                truth = np.asarray(inst.params, dtype=np.float64)
                fl = np.maximum(np.abs(truth), relative_floor(tc))
                pts = room.points[o.point_indices].astype(np.float64) @ up[:3, :3].T + up[:3, 3]
                rng = np.random.default_rng(settings.seed)
                sub = pts if len(pts) <= settings.compare_points else \
                    pts[rng.choice(len(pts), settings.compare_points, replace=False)]
                fit_pose, _ = levelled_pose(up, o.matrix)
                true_pose, dz = levelled_pose(up, inst.matrix)
                fit_params = tc.as_vector(o.params)

                def mean_dev(params, pose):
                    V, F = check_mesh(*ev(tc.name, params), tc.name)
                    return float(MeshDistance(V, F)(to_template(sub, pose)).mean())

                dev_fit, dev_truth = mean_dev(fit_params, fit_pose), mean_dev(truth, true_pose)
                ref = refine_fit(sub, tc.name, tc.lows, tc.highs, ev, truth, true_pose,
                                 max_evaluations=int(settings.refine_evaluations_by_group.get(
                                     tc.group, settings.refine_evaluations)),
                                 n_points=settings.refine_points, seed=settings.seed,
                                 mean_before=dev_truth)
                row = {"class": tc.name, "names": tc.param_names,
                       "before": parameter_errors(tc, tc.as_vector(o.network_params), truth) / fl,
                       "after": parameter_errors(tc, fit_params, truth) / fl,
                       "oracle": parameter_errors(tc, ref.params, truth) / fl,
                       "dev_fit": dev_fit, "dev_truth": dev_truth, "dev_oracle": ref.mean_after,
                       "truth_dz": dz}
                if sweep:
                    fixed = set(fixed_indices(tc, settings))
                    for name in SCORES:
                        p = sweep_refine(ev, tc, sub, tc.as_vector(o.network_params), fit_pose, fit_params,
                                         fit_pose, fixed, settings, fit_score(ev, tc, sub, name == "two-sided"))
                        row[f"sweep {name}"] = parameter_errors(tc, p, truth) / fl
                rows.append(row)
            log(f"room {seed0 + i}: {len(res.objects)} objects, {time.time() - t0:.1f} s", flush=True)
    return rows


def table(rows) -> list[str]:
    out = []
    erm = {k: [] for k in ("before", "after", "oracle") + tuple(f"sweep {n}" for n in SCORES) if k in rows[0]}
    for c in sorted({r["class"] for r in rows}):
        rs = [r for r in rows if r["class"] == c]
        m = {k: np.array([r[k] for r in rs]) for k in erm}
        for k in erm:
            erm[k].append(m[k].mean())
        dev_f = np.array([r["dev_fit"] for r in rs]) * 1000
        dev_t = np.array([r["dev_truth"] for r in rs]) * 1000
        out.append(f"{c} (n {len(rs)}): Er " + ", ".join(f"{k} {m[k].mean():.3f}" for k in erm) +
                   f"; mean deviation fit {dev_f.mean():.2f} mm, "
                   f"truth {dev_t.mean():.2f} mm, truth fits better in {np.mean(dev_t < dev_f):.2f}")
        for k, name in enumerate(rs[0]["names"]):
            out.append(f"    {name:18s} " + "  ".join(f"{key} {m[key][:, k].mean():.3f}" for key in erm))
    out.append("Erm " + ", ".join(f"{k} {np.mean(v):.4f}" for k, v in erm.items()) +
               f" ({len(rows)} objects; oracle: refined from the truth)")
    dev_f, dev_t = (np.array([r[k] for r in rows]) for k in ("dev_fit", "dev_truth"))
    out.append(f"mean deviation of the pipeline fit {dev_f.mean() * 1000:.2f} mm, of the truth "
               f"{dev_t.mean() * 1000:.2f} mm; the truth fits better in {np.mean(dev_t < dev_f):.2f}")
    dz = np.abs([r["truth_dz"] for r in rows])
    out.append(f"truth pose height off the levelled floor: mean {dz.mean() * 1000:.1f} mm, max {dz.max() * 1000:.1f} mm")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=260000, help="first tuning room seed")
    ap.add_argument("--rooms", type=int, default=20)
    ap.add_argument("--sweep", action="store_true", help="also the wider searches (module docstring)")
    a = ap.parse_args(argv)
    rows = collect(a.seed, a.rooms, a.sweep)
    if not rows:
        print("no matched object of the right class")
        return 1
    for line in table(rows):
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
