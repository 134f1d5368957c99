"""Import benchmark: 1,000,000-point binary PLY with colours (target <= 1.5 s from
file to Blender object) and a 10,000,000-point import with peak memory.

Run: .venv/bin/python tools/bench_import.py [--sizes 1000000 10000000] [--keep]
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


def machine_info() -> str:
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(l.split(":", 1)[1].strip() for l in f if l.startswith("model name"))
    except (OSError, StopIteration):
        pass
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return f"{cpu}, {os.cpu_count()} cores, {mem:.0f} GiB RAM, {platform.system()} {platform.release()}, Python {platform.python_version()}"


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
    args = ap.parse_args()
    if args.one:
        with tempfile.TemporaryDirectory() as d:
            print(json.dumps(one(args.one, d)))
        return
    print("machine:", machine_info())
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


if __name__ == "__main__":
    main()
