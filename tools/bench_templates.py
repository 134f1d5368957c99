"""Benchmark: template evaluation through Blender (target: <= 5 ms per furniture call).

    .venv/bin/python -m tools.bench_templates [--calls 200] [--no-write]
"""
from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from scan_to_cad.addon.registry import load_registry
from scan_to_cad.operators.templates import Evaluator, evaluate


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--no-write", dest="write", action="store_false", help="do not update docs/results.md")
    a = ap.parse_args(argv)
    reg = load_registry()
    rng = np.random.default_rng(0)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}")
    print(f"{'class':9s} {'verts':>6s} {'tris':>6s} {'Evaluator ms/call':>18s} {'evaluate() ms/call':>19s}")
    worst = 0.0
    rows = []
    with Evaluator(reg) as ev:
        for cls in reg.classes:
            ev(cls.name, cls.defaults)  # first call appends the group
            sets = [cls.sample(rng) for _ in range(a.calls)]
            t = time.perf_counter()
            for s in sets:
                V, F = ev(cls.name, s)
            per = (time.perf_counter() - t) / a.calls * 1e3
            t = time.perf_counter()
            for s in sets[:20]:
                evaluate(cls.name, s)
            once = (time.perf_counter() - t) / 20 * 1e3
            if cls.group != "robot":
                worst = max(worst, per)
            print(f"{cls.name:9s} {len(V):6d} {len(F):6d} {per:18.2f} {once:19.2f}")
            rows.append(f"| {cls.name} | {len(V)} | {len(F)} | {per:.2f} | {once:.2f} |")
    print(f"worst furniture template: {worst:.2f} ms per call (target <= 5 ms): "
          f"{'PASS' if worst <= 5 else 'MISS'}")
    if a.write:
        from scan_to_cad.tools.results_doc import machine_info, update_section
        body = "\n".join(["## Template evaluation (issue 3)", "",
                          f"`.venv/bin/python -m tools.bench_templates --calls {a.calls}` on {machine_info()}:"
                          " random parameter sets, evaluated mesh as numpy arrays. Target: at most 5 ms per call"
                          " for a furniture template.", "",
                          "| class | verts | tris | Evaluator ms/call | one-shot evaluate() ms/call |",
                          "|---|---:|---:|---:|---:|", *rows, "",
                          f"Worst furniture template: {worst:.2f} ms per call -> "
                          f"{'meets' if worst <= 5 else 'MISSES'} the 5 ms target."])
        print("wrote", update_section("bench_templates", body))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
