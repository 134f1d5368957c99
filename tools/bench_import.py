"""Import benchmark: 1,000,000-point binary PLY with colours (target <= 1.5 s from
file to Blender object) and a 10,000,000-point import with peak memory.

Run: .venv/bin/python tools/bench_import.py [--sizes 1000000 10000000] [--no-write]
Prints the figures and the machine they ran on (each size in a fresh process so
peak RSS is per import).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

from scan_to_cad.tools.results_doc import machine_info, update_section


def one(n: int, folder: str) -> dict:
    from scan_to_cad.addon.io_scan import read_scan, write_ply, display_colors

    path = os.path.join(folder, f"bench_{n}.ply")
    rng = np.random.default_rng(0)
    pts = rng.uniform(-10, 10, (n, 3)).astype(np.float32)
    cols = rng.uniform(0, 1, (n, 3))
    write_ply(path, pts, cols)
    del pts, cols
    size_mb = os.path.getsize(path) / 1e6
    import bpy
    from scan_to_cad.operators import bridge

    bpy.ops.wm.read_factory_settings(use_empty=True)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t0 = time.perf_counter()
    scan = read_scan(path)
    t1 = time.perf_counter()
    obj = bridge.points_to_object("bench", scan.points, display_colors(scan), offset=scan.offset)
    t2 = time.perf_counter()
    bpy.context.evaluated_depsgraph_get()  # modifier evaluation (points for drawing)
    t3 = time.perf_counter()
    assert len(obj.data.vertices) == n
    os.remove(path)
    return {"points": n, "file_mb": round(size_mb, 1), "read_s": round(t1 - t0, 3),
            "object_s": round(t2 - t1, 3), "import_total_s": round(t2 - t0, 3),
            "depsgraph_s": round(t3 - t2, 3),
            "peak_rss_mb_before": round(rss_before), "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[1_000_000, 10_000_000])
    ap.add_argument("--one", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--no-write", dest="write", action="store_false", help="do not update docs/results.md")
    args = ap.parse_args()
    if args.one:
        with tempfile.TemporaryDirectory() as d:
            print(json.dumps(one(args.one, d)))
        return
    print("machine:", machine_info())
    rows = []
    for n in args.sizes:
        out = subprocess.run([sys.executable, __file__, "--one", str(n)], capture_output=True, text=True)
        line = [l for l in out.stdout.splitlines() if l.startswith("{")]
        if out.returncode or not line:
            print(f"{n}: failed\n{out.stderr[-2000:]}")
            continue
        r = json.loads(line[-1])
        print(f"{n:>11,} points ({r['file_mb']} MB PLY): read {r['read_s']} s + object {r['object_s']} s"
              f" = {r['import_total_s']} s; depsgraph {r['depsgraph_s']} s; peak RSS {r['peak_rss_mb']} MB"
              f" (Blender baseline {r['peak_rss_mb_before']} MB)")
        rows.append(r)
    if args.write and rows:
        lines = ["## Scan import (issue 2)", "",
                 f"`.venv/bin/python tools/bench_import.py` on {machine_info()}. Binary PLY with colours,"
                 " from file to a Blender point object (read + object creation); target: 1,000,000 points"
                 " in at most 1.5 s; 10,000,000 points without running out of memory.", "",
                 "| points | file MB | read s | object s | import total s | peak RSS MB (Blender alone) |",
                 "|---:|---:|---:|---:|---:|---:|"]
        for r in rows:
            lines.append(f"| {r['points']:,} | {r['file_mb']} | {r['read_s']} | {r['object_s']} | "
                         f"**{r['import_total_s']}** | {r['peak_rss_mb']} ({r['peak_rss_mb_before']}) |")
        one_m = next((r for r in rows if r["points"] == 1_000_000), None)
        if one_m:
            lines += ["", f"1M points: {one_m['import_total_s']} s -> "
                          f"{'meets' if one_m['import_total_s'] <= 1.5 else 'MISSES'} the 1.5 s target."]
        print("wrote", update_section("bench_import", "\n".join(lines)))


if __name__ == "__main__":
    main()
