"""Batch mode against single runs (issue 29 targets), side by side in one run:

  (1) N separate ``python -m scan_to_cad reconstruct`` runs in a row (the shell loop),
  (2) ``python -m scan_to_cad batch`` with 1 worker, (3) the same with 2 workers,

on N scans cut from the bundled room (samples/room.ply: squares of 1.4 m around its 4 chairs,
each with its neighbours and the floor; copies until N). Prints wall times, throughput, the
per-scan overhead (wall time per scan minus the pipeline's own seconds from the reports), the
peak memory of one worker, the load average and the speed probe before and after each run.
One more scan, a truncated file, in the 2-worker run checks the failure target (N done, 1 failed,
exit 1); a last batch of the whole room (220k points) measures one worker's peak memory (the Ray
engine's declared memory per worker, batch/engines.py WORKER_MEMORY_BYTES).

    .venv/bin/python tools/bench_batch.py [--scans 20] [--markdown]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

from scan_to_cad.addon import io_scan
from scan_to_cad.tools.results_doc import machine_info, speed_probe, update_section

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROOM = os.path.join(ROOT, "samples", "room.ply")
CENTRES = [(-0.22, -0.08), (0.44, 1.07), (2.07, -0.46), (-1.64, 0.85)]  # the room's chairs (m)
HALF_SIDE = 0.7


def make_scans(folder: str, n: int) -> list[str]:
    scan = io_scan.read_scan(ROOM)
    paths = []
    for k in range(n):
        cx, cy = CENTRES[k % len(CENTRES)]
        m = (np.abs(scan.points[:, 0] - cx) < HALF_SIDE) & (np.abs(scan.points[:, 1] - cy) < HALF_SIDE)
        p = os.path.join(folder, f"scan{k:02d}.ply")
        if k < len(CENTRES):
            io_scan.write_ply(p, scan.points[m] + scan.offset, colors=scan.colors[m])
        else:
            shutil.copy(paths[k % len(CENTRES)], p)
        paths.append(p)
    return paths


def moment() -> str:
    return f"load {os.getloadavg()[0]:.1f}, probe {speed_probe():.0f} ms"


def run(cmd: list[str]) -> tuple[float, subprocess.CompletedProcess]:
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "scan_to_cad", *cmd], capture_output=True, text=True, cwd=ROOT)
    return time.perf_counter() - t, r


def separate_runs(paths: list[str], out: str) -> dict:
    wall, pipeline = 0.0, 0.0
    for p in paths:
        name = os.path.splitext(os.path.basename(p))[0]
        dt, r = run(["reconstruct", p, "-o", os.path.join(out, f"{name}.blend"),
                     "--report", os.path.join(out, f"{name}.json")])
        if r.returncode != 0:
            raise SystemExit(f"reconstruct {p} failed: {r.stderr}")
        wall += dt
        rep = json.load(open(os.path.join(out, f"{name}.json")))
        pipeline += rep["timings_s"]["total"]
    return {"wall": wall, "pipeline": pipeline, "done": len(paths), "failed": 0, "rc": 0}


def batch_run(inputs: list[str], out: str, workers: int) -> dict:
    dt, r = run(["batch", *inputs, "-o", out, "--workers", str(workers)])
    if r.returncode not in (0, 1):
        raise SystemExit(f"batch failed ({r.returncode}): {r.stderr}")
    rows = json.load(open(os.path.join(out, "index.json")))["scans"]
    done = [x for x in rows if x["status"] == "done"]
    return {"wall": dt, "pipeline": sum(x["seconds"]["reconstruct"] for x in done), "done": len(done),
            "failed": sum(x["status"] == "failed" for x in rows), "rc": r.returncode,
            "memory_mb": max(x.get("peak_memory_mb", 0) for x in done), "objects": sum(x["objects"] for x in done),
            "message": next((x["message"] for x in rows if x["status"] == "failed"), "")}


def table(res: dict, n: int) -> list[str]:
    base = res["separate"]["wall"]
    lines = ["| run | wall s | scans/min | per-scan overhead s | vs separate runs | done / failed, exit "
             "| moment before |", "|---|---|---|---|---|---|---|"]
    for key, label in (("separate", f"{n} separate `reconstruct` runs"), ("w1", "`batch --workers 1`"),
                       ("w2", "`batch --workers 2`")):
        r = res[key]
        over = (r["wall"] * (2 if key == "w2" else 1) - r["pipeline"]) / n
        lines.append(f"| {label} | {r['wall']:.1f} | {60 * n / r['wall']:.1f} | {over:.2f} | "
                     f"{base / r['wall']:.2f}x | {r['done']} / {r['failed']}, {r['rc']} | {r['moment']} |")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=20)
    ap.add_argument("--markdown", action="store_true", help="write the Batch section of docs/results.md")
    args = ap.parse_args(argv)
    n = args.scans
    with tempfile.TemporaryDirectory(prefix="bench_batch_") as tmp:
        inputs = os.path.join(tmp, "in")
        os.makedirs(inputs)
        paths = make_scans(inputs, n)
        broken = os.path.join(tmp, "broken.ply")
        with open(paths[0], "rb") as fh, open(broken, "wb") as out:
            out.write(fh.read(2000))
        res = {}
        for key, job in (("separate", lambda: separate_runs(paths, os.path.join(tmp, "sep"))),
                         ("w1", lambda: batch_run([inputs], os.path.join(tmp, "w1"), 1)),
                         ("w2", lambda: batch_run([inputs, broken], os.path.join(tmp, "w2"), 2))):
            before = moment()
            res[key] = job()
            res[key]["moment"] = before
            print(f"{key}: {res[key]['wall']:.1f} s ({before} -> {moment()})", flush=True)
        room = batch_run([ROOM], os.path.join(tmp, "room"), 1)
    lines = table(res, n)
    summary = (f"2 workers / 1 worker throughput {res['w1']['wall'] / res['w2']['wall']:.2f}x (target >= 1.7); "
               f"2 workers / {n} separate runs {res['separate']['wall'] / res['w2']['wall']:.2f}x (target >= 1.5); "
               f"peak memory of one worker {res['w1']['memory_mb']} MB on these scans, {room['memory_mb']} MB on "
               f"the whole room (220k points); the broken scan: "
               f"{res['w2']['done']} done, {res['w2']['failed']} failed ('{res['w2']['message']}'), "
               f"exit {res['w2']['rc']}")
    head = (f"{n} scans of {len(CENTRES)} kinds cut from samples/room.ply (1.4 m squares, about 30k points, "
            f"{res['w1']['objects'] / n:.1f} objects found per scan); {machine_info()}; "
            f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; the `batch --workers 2` run also has a "
            f"truncated scan ({n + 1} in all: exit 1). Per-scan overhead: wall time x workers / scans minus the "
            "pipeline's own seconds per scan (reports' timings).")
    print("\n".join([head, "", *lines, "", summary]))
    if args.markdown:
        update_section("bench_batch", "\n".join([
            "## Batch (issue 29)", "", "`.venv/bin/python tools/bench_batch.py --markdown` "
            "(all three runs in one invocation, side by side).", "", head, "", *lines, "", summary]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
