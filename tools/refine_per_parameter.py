"""Does the refinement help each parameter? Per class and parameter, the relative error Er
before refinement (the network and its detail stages) and after it, over the matched,
rightly classified objects of synthetic tuning rooms; the list that chooses
ReconstructSettings.refine_fixed (reconstruct.REFINE_FIXED: parameters the refinement pulls
the wrong way keep the estimate).

    .venv/bin/python -m tools.refine_per_parameter [--seed 260000] [--rooms 40]

A parameter is marked "worse" where its mean paired difference (after - before) exceeds
both 0.003 and twice its standard error. Parameters in refine_fixed show a zero difference.
"""
from __future__ import annotations

import argparse

import numpy as np

from scan_to_cad.addon.inference import load_model
from scan_to_cad.addon.reconstruct import ReconstructSettings, reconstruct
from scan_to_cad.addon.registry import load_registry


def collect(seed0: int, n_rooms: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(class, Er before (k,), Er after (k,)) of every matched object of the right class."""
    from scan_to_cad.operators.templates import Evaluator
    from scan_to_cad.tools.bench_reconstruct import evaluate_room, make_room

    reg = load_registry()
    models = {k: load_model(k, reg) for k in ("furniture", "robot")}
    rows = []
    with Evaluator() as ev:
        for i in range(n_rooms):
            room = make_room(seed0 + i, ev, reg)
            res = reconstruct(room.points, models, ev, ReconstructSettings(), registry=reg)
            rows += [(p.truth_class, p.rel_before, p.rel_after)
                     for p in evaluate_room(res, room, reg)["pairs"] if p.rel_after is not None]
    return rows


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
    a = ap.parse_args(argv)
    print("\n".join(table(collect(a.seed, a.rooms))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
