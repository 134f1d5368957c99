"""Import benchmark: 1,000,000-point binary PLY with colours (target <= 1.5 s from
file to Blender object) and a 10,000,000-point import with peak memory; and a
1,100,000-point binary_compressed PCD (written by open3d) read by read_scan with the C
LZF decoder (python-neo-lzf) and with the pure-Python loop it replaced, paired in one run,
beside pypcd4 and open3d (target <= 0.2 s, at least as fast as pypcd4).

And --georef: the sample room shifted by (+500000.25, +5000000.75, +120.5) through `reconstruct`
with default settings against the unshifted one (objects, .glb positions in float64).

Run: .venv/bin/python tools/bench_import.py [--sizes 1000000 10000000] [--pcd 1100000]
     [--pypcd4 DIR] [--no-ply] [--georef] [--no-write]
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


def pcd_bench(n: int, folder: str, pypcd4_dir: str | None = None, repeats: int = 7) -> dict:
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
        out["pypcd4_all_s"], _ = _best(lambda: PointCloud.from_path(path).numpy(), repeats)  # x, y, z, rgb
    os.remove(path)
    return {k: round(v, 3) if isinstance(v, float) else v for k, v in out.items()}


def pcd_section(r: dict, probe: str, load: str) -> str:
    pypcd4 = f"{r['pypcd4_s']}" if "pypcd4_s" in r else "not run"
    ratio = f"{r['new_s'] / r['pypcd4_s']:.2f}x pypcd4's x, y, z read" if "pypcd4_s" in r else "pypcd4 not run"
    verdict = (f"{'meets' if r['new_s'] <= 0.2 else 'MISSES'} the 0.2 s target; {ratio} "
               f"({'meets' if r['new_s'] <= r.get('pypcd4_s', 0.0) else 'misses'} 'at least as fast as pypcd4')")
    return "\n".join([
        "## Compressed PCD read (issue 30)", "",
        f"`.venv/bin/python tools/bench_import.py --no-ply --pypcd4 /tmp/pypcd4` on {machine_info()}; {probe}; "
        f"load average {load}. A {r['points']:,}-point binary_compressed PCD (x y z rgb, written by open3d, "
        f"{r['file_mb']} MB), best of 7 reads each (the loop: 1); same points and colours from both decoders. "
        "read_scan gives float64 points, float32 colours in [0, 1] and checks every value. "
        "Target: 0.2 s or less, at least as fast as pypcd4.", "",
        "| reader | seconds |", "|---|---:|",
        f"| read_scan, pure-Python LZF loop (before) | {r['loop_s']} |",
        f"| read_scan, python-neo-lzf C decoder (now) | **{r['new_s']}** |",
        f"| pypcd4 1.5.1, x, y, z (float32) | {pypcd4} |",
        f"| pypcd4 1.5.1, every field (float32 x, y, z, packed rgb) | {r.get('pypcd4_all_s', 'not run')} |",
        f"| open3d 0.20 read_point_cloud | {r['open3d_s']} |", "",
        f"{r['points']:,} points: {r['new_s']} s -> {verdict}."])


GEO_SHIFT = (500000.25, 5000000.75, 120.5)


def georef_bench(folder: str) -> dict:
    """The sample room, the same shifted by GEO_SHIFT (written in doubles), and the shifted one's
    local points without a georeference, each reconstructed by the CLI with default settings:
    objects, and how far each .glb position (float64 nodes, back to z-up) lies from the truth."""
    from scan_to_cad.addon.io_scan import glb, read_scan, write_ply

    sample = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "samples", "room.ply")
    room = read_scan(sample)
    shift = np.array(GEO_SHIFT)
    write_ply(os.path.join(folder, "geo.ply"), room.points + shift, room.colors, coord_type="double")
    offset = read_scan(os.path.join(folder, "geo.ply")).offset
    write_ply(os.path.join(folder, "local.ply"), room.points + shift - offset, room.colors, coord_type="double")
    runs = {}
    for name, path in (("room", sample), ("geo", os.path.join(folder, "geo.ply")),
                       ("local", os.path.join(folder, "local.ply"))):
        out = os.path.join(folder, name)
        t = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "scan_to_cad", "reconstruct", path, "-o", out + ".blend",
                            "--glb", out + ".glb", "--report", out + ".json"], capture_output=True, text=True)
        if r.returncode:
            raise SystemExit(f"{name}: the CLI failed\n{r.stderr[-2000:]}")
        with open(out + ".json") as f:
            rep = json.load(f)
        doc, _ = glb.read_glb(out + ".glb")
        w = glb.node_world_translations(doc)
        yup = np.array([w[o["blender_object"]] for o in rep["objects"]]).reshape(-1, 3)
        runs[name] = {"rep": rep, "glb": np.column_stack([yup[:, 0], -yup[:, 2], yup[:, 1]]),
                      "pos": np.array([o["position_file"] for o in rep["objects"]]).reshape(-1, 3),
                      "s": time.perf_counter() - t}
    u, g, l_ = runs["room"], runs["geo"], runs["local"]
    same = [o["class"] for o in u["rep"]["objects"]] == [o["class"] for o in g["rep"]["objects"]]
    mm = lambda a: round(float(np.abs(a).max()) * 1000, 3) if len(a) else None  # noqa: E731
    return {"offset": offset.tolist(), "objects": {k: len(v["rep"]["objects"]) for k, v in runs.items()},
            "unidentified": {k: len(v["rep"]["unidentified"]) for k, v in runs.items()}, "same_classes": same,
            "glb_vs_report_mm": mm(g["glb"] - g["pos"]),
            "geo_vs_local_mm": mm(g["glb"] - l_["glb"] - offset) if len(g["glb"]) == len(l_["glb"]) else None,
            "geo_vs_room_mm": mm(g["pos"] - shift - u["pos"]) if same else None,
            "seconds": {k: round(v["s"], 1) for k, v in runs.items()}}


def georef_section(r: dict, probe: str, load: str) -> str:
    o, un = r["objects"], r["unidentified"]
    return "\n".join([
        "## Georeferenced round trip (issue 30)", "",
        f"`.venv/bin/python tools/bench_import.py --no-ply --pcd 0 --georef` on {machine_info()}; {probe}; load "
        f"average {load}. samples/room.ply, the same shifted by {GEO_SHIFT} (offset taken off: {r['offset']}), and "
        "the shifted one's local points without a georeference, each through `reconstruct` with default settings "
        "and `--glb`; .glb positions composed in float64 from its nodes. Before (as issue 30 measured it) the shifted room gave 0 "
        "objects (the up prior took the 120 m height for a camera's depth) and, with `--up-axis +z`, .glb objects "
        "8-21 cm off.", "",
        "| | room | shifted | shifted, local points |", "|---|---:|---:|---:|",
        f"| objects | {o['room']} | {o['geo']} | {o['local']} |",
        f"| unidentified clusters | {un['room']} | {un['geo']} | {un['local']} |", "",
        f"Same classes in the same order: {r['same_classes']}. Shifted .glb against its report's float64 file "
        f"positions: {r['glb_vs_report_mm']} mm at most; against the local run plus the offset: "
        f"{r['geo_vs_local_mm']} mm; shifted positions minus the shift against the unshifted room's: "
        f"{r['geo_vs_room_mm']} mm (the pipeline on points moved by a fraction of a metre, not the georeference)."])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[1_000_000, 10_000_000])
    ap.add_argument("--one", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--no-write", dest="write", action="store_false", help="do not update docs/results.md")
    ap.add_argument("--pcd", type=int, default=1_100_000, help="points of the compressed PCD (0: skip it)")
    ap.add_argument("--pypcd4", help="a folder holding pypcd4, to time it beside read_scan")
    ap.add_argument("--no-ply", dest="ply", action="store_false", help="only the compressed PCD")
    ap.add_argument("--georef", action="store_true", help="also the georeferenced round trip of the sample room")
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
              f"(C LZF: {r['lzf_c']}), with the pure-Python loop {r['loop_s']} s, pypcd4 {r.get('pypcd4_s', '-')} s "
              f"(every field {r.get('pypcd4_all_s', '-')} s), "
              f"open3d {r['open3d_s']} s")
        if args.write:
            print("wrote", update_section("bench_import_pcd", pcd_section(r, probe, load)))
    if args.georef:
        load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
        probe = speed_note()
        with tempfile.TemporaryDirectory() as d:
            r = georef_bench(d)
        print(f"georeferenced sample: {json.dumps(r)}")
        if args.write:
            print("wrote", update_section("bench_georef", georef_section(r, probe, load)))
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
