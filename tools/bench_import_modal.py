"""Import from the UI (issue 30): how long Blender's main thread is blocked by one import, the
synchronous execute() (scripts, small files, as before) against the worker-thread ImportRun
(big files from the UI), paired in one run on the same files; and the bridge's position write
(vertices' "co", before, against the position attribute).

ImportRun is stepped as the modal timer would (a step every 50 ms); "longest step" is the longest
the UI waits at once, "total" the run's wall time. Both paths must give the same points.

Run: .venv/bin/python tools/bench_import_modal.py [--ply 10000000] [--text 2000000] [--no-write]
Prints the figures, the machine, a speed probe and the load average.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from scan_to_cad.tools.results_doc import machine_info, speed_note, update_section


def _run_modal(path: str, options: dict) -> dict:
    import bpy
    from scan_to_cad.operators import import_scan

    run = import_scan.ImportRun([path], options)
    t0 = time.perf_counter()
    run.start(bpy.context)
    longest, steps = 0.0, 0
    while True:
        t = time.perf_counter()
        state = run.step(bpy.context)
        longest = max(longest, time.perf_counter() - t)
        steps += 1
        if state != "RUNNING":
            break
        time.sleep(0.05)  # the modal timer's interval
    assert state == "FINISHED", state
    return {"obj": run.objects[0], "total_s": time.perf_counter() - t0, "longest_s": longest, "steps": steps}


def case(label: str, path: str, options: dict) -> dict:
    import bpy
    from scan_to_cad.operators import bridge, jobs

    bpy.ops.wm.read_factory_settings(use_empty=True)
    t0 = time.perf_counter()
    ref = jobs.import_scan(path, **options)
    sync_s = time.perf_counter() - t0
    ref_pts = bridge.object_points(ref)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    m = _run_modal(path, options)
    assert np.array_equal(bridge.object_points(m["obj"]), ref_pts), "the two paths differ"
    return {"case": label, "points": len(ref_pts), "file_mb": os.path.getsize(path) / 1e6, "sync_s": sync_s,
            "total_s": m["total_s"], "longest_s": m["longest_s"], "steps": m["steps"]}


def positions(n: int) -> dict:
    """The bridge's position write, before (vertices' co) and after (the position attribute)."""
    import bpy

    pts = np.random.default_rng(0).uniform(0, 10, (n, 3)).astype(np.float32).ravel()
    out = {}
    for how in ("co", "position"):
        mesh = bpy.data.meshes.new(how)
        mesh.vertices.add(n)
        t = time.perf_counter()
        if how == "co":
            mesh.vertices.foreach_set("co", pts)
        else:
            mesh.attributes["position"].data.foreach_set("vector", pts)
        out[how] = time.perf_counter() - t
        bpy.data.meshes.remove(mesh)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ply", type=int, default=10_000_000, help="points of the binary PLY")
    ap.add_argument("--text", type=int, default=2_000_000, help="points of the XYZ text file (0: skip)")
    ap.add_argument("--voxel", type=float, default=0.02, help="the decimation case's voxel (m)")
    ap.add_argument("--no-write", dest="write", action="store_false", help="do not update docs/results.md")
    args = ap.parse_args()
    from scan_to_cad.addon.io_scan import write_ply

    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    probe = speed_note()
    print("machine:", machine_info())
    rows = []
    plain = {"unit": "m", "up_axis": "auto", "voxel_size": 0.0}
    with tempfile.TemporaryDirectory() as d:
        rng = np.random.default_rng(0)
        ply = os.path.join(d, "big.ply")
        write_ply(ply, rng.uniform(0, 10, (args.ply, 3)), rng.uniform(0, 1, (args.ply, 3)))
        rows.append(case("binary PLY with colours", ply, plain))
        rows.append(case(f"the same, {args.voxel * 1000:g} mm voxel decimation", ply, {**plain, "voxel_size": args.voxel}))
        os.remove(ply)
        if args.text:
            xyz = os.path.join(d, "big.xyz")
            np.savetxt(xyz, rng.uniform(0, 10, (args.text, 3)), fmt="%.4f")
            rows.append(case("XYZ text", xyz, plain))
        pos = positions(args.ply)
    after = speed_note()
    load_after = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    lines = ["## Import from the UI (issue 30)", "",
             f"`.venv/bin/python tools/bench_import_modal.py` on {machine_info()}; {probe} (after: {after}); "
             f"load average {load} before, {load_after} after, on 2 shared cores. Main-thread time of one import: "
             "the synchronous execute() (scripts, background mode, files under 16 MiB) against ImportRun "
             "(from the UI, 16 MiB or more), stepped every 50 ms; both give the same points.", "",
             "| file | points kept | MB | synchronous: UI blocked s | ImportRun: longest step s | ImportRun: total s | steps |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['case']} | {r['points']:,} | {r['file_mb']:.0f} | {r['sync_s']:.2f} | "
                     f"**{r['longest_s']:.2f}** | {r['total_s']:.2f} | {r['steps']} |")
    lines += ["", f"The longest step is the one that makes the Blender object (main thread only). "
                  f"Its positions of {args.ply:,} points: vertices' co {pos['co']:.2f} s (before), "
                  f"the position attribute {pos['position']:.3f} s (bridge.points_to_object now)."]
    text = "\n".join(lines)
    print(text)
    if args.write:
        print("wrote", update_section("bench_import_modal", text))


if __name__ == "__main__":
    main()
