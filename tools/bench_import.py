"""Import benchmark: 1,000,000-point binary PLY with colours (target <= 1.5 s from
file to Blender object) and a 10,000,000-point import with peak memory; and a
1,100,000-point binary_compressed PCD (written by open3d) read by read_scan with the C
LZF decoder (python-neo-lzf) and with the pure-Python loop it replaced, paired in one run,
beside pypcd4 and open3d (target <= 0.2 s, at least as fast as pypcd4).

Run: .venv/bin/python tools/bench_import.py [--sizes 1000000 10000000] [--pcd 1100000]
     [--pypcd4 DIR] [--no-ply] [--no-write]
(--pypcd4: a folder holding pypcd4, e.g. from `pip install --no-deps --target DIR pypcd4==1.5.1`;
without it that column is left out.) Prints the figures, the machine, a speed probe and
the load average (each PLY size in a fresh process so peak RSS is per import).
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

from scan_to_cad.tools.results_doc import machine_info, speed_note, update_section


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


def _best(fn, repeats: int) -> tuple[float, object]:
    """(fastest seconds of `repeats` calls, the last result)."""
    best, out = float("inf"), None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def pcd_bench(n: int, folder: str, pypcd4_dir: str | None = None, repeats: int = 3) -> dict:
    """Seconds to read an n-point binary_compressed PCD (x y z rgb, open3d's writer) by each reader."""
    import open3d as o3d

    from scan_to_cad.addon.io_scan import pcd, read_scan

    rng = np.random.default_rng(0)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rng.uniform(-10, 10, (n, 3))))
    cloud.colors = o3d.utility.Vector3dVector(rng.uniform(0, 1, (n, 3)))
    path = os.path.join(folder, f"bench_{n}.pcd")
    o3d.io.write_point_cloud(path, cloud, write_ascii=False, compressed=True)
    with open(path, "rb") as f:
        assert b"DATA binary_compressed" in f.read(1000)
    out = {"points": n, "file_mb": round(os.path.getsize(path) / 1e6, 1), "lzf_c": pcd._LZF_C is not None}
    out["new_s"], scan = _best(lambda: read_scan(path), repeats)
    c_decoder = pcd._LZF_C
    pcd._LZF_C = None  # the pure-Python loop, as before python-neo-lzf was a requirement
    try:
        out["loop_s"], old = _best(lambda: read_scan(path), 1)
    finally:
        pcd._LZF_C = c_decoder
    assert np.array_equal(old.points, scan.points) and np.array_equal(old.colors, scan.colors)
    want = np.asarray(cloud.points)
    assert np.abs(scan.points + scan.offset - want).max() < 1e-5  # float32 in the file
    out["open3d_s"], _ = _best(lambda: o3d.io.read_point_cloud(path), repeats)
    if pypcd4_dir:
        sys.path.insert(0, pypcd4_dir)
        from pypcd4 import PointCloud

        out["pypcd4_s"], arr = _best(lambda: PointCloud.from_path(path).numpy(("x", "y", "z")), repeats)
        assert np.abs(arr - scan.points).max() < 1e-6
    os.remove(path)
    return {k: round(v, 3) if isinstance(v, float) else v for k, v in out.items()}


def pcd_section(r: dict, probe: str, load: str) -> str:
    pypcd4 = f"{r['pypcd4_s']}" if "pypcd4_s" in r else "not run"
    verdict = "meets" if r["new_s"] <= 0.2 and r["new_s"] <= r.get("pypcd4_s", float("inf")) else "MISSES"
    return "\n".join([
        "## Compressed PCD read (issue 30)", "",
        f"`.venv/bin/python tools/bench_import.py --no-ply --pypcd4 /tmp/pypcd4` on {machine_info()}; {probe}; "
        f"load average {load}. A {r['points']:,}-point binary_compressed PCD (x y z rgb, written by open3d, "
        f"{r['file_mb']} MB), best of 3 reads (the loop: 1); same points and colours from both decoders. "
        "Target: 0.2 s or less, at least as fast as pypcd4.", "",
        "| reader | seconds |", "|---|---:|",
        f"| read_scan, pure-Python LZF loop (before) | {r['loop_s']} |",
        f"| read_scan, python-neo-lzf C decoder (now) | **{r['new_s']}** |",
        f"| pypcd4 1.5.1 (x, y, z only) | {pypcd4} |",
        f"| open3d 0.20 read_point_cloud | {r['open3d_s']} |", "",
        f"{r['points']:,} points: {r['new_s']} s -> {verdict} the target."])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[1_000_000, 10_000_000])
    ap.add_argument("--one", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--no-write", dest="write", action="store_false", help="do not update docs/results.md")
    ap.add_argument("--pcd", type=int, default=1_100_000, help="points of the compressed PCD (0: skip it)")
    ap.add_argument("--pypcd4", help="a folder holding pypcd4, to time it beside read_scan")
    ap.add_argument("--no-ply", dest="ply", action="store_false", help="only the compressed PCD")
    args = ap.parse_args()
    if args.one:
        with tempfile.TemporaryDirectory() as d:
            print(json.dumps(one(args.one, d)))
        return
    print("machine:", machine_info())
    if args.pcd:
        load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
        probe = speed_note()
        with tempfile.TemporaryDirectory() as d:
            r = pcd_bench(args.pcd, d, args.pypcd4)
        print(f"{speed_note()} (before: {probe}); load average {load}")
        print(f"{r['points']:,}-point binary_compressed PCD ({r['file_mb']} MB): read_scan {r['new_s']} s "
              f"(C LZF: {r['lzf_c']}), with the pure-Python loop {r['loop_s']} s, pypcd4 {r.get('pypcd4_s', '-')} s, "
              f"open3d {r['open3d_s']} s")
        if args.write:
            print("wrote", update_section("bench_import_pcd", pcd_section(r, probe, load)))
    rows = []
    for n in args.sizes if args.ply else []:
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
