"""Batch mode against single runs (issue 29 targets), side by side in one run:

  (1) N separate ``python -m scan_to_cad reconstruct`` runs in a row (the shell loop),
  (2) ``python -m scan_to_cad batch`` with 1 worker (its default threads: all cores),
  (3) the same with 1 worker held to 1 thread (``--cpus-per-worker 1``: what one core gives),
  (4) the same with 2 workers (1 thread each, the default on 2 cores),

on N scans cut from the bundled room (samples/room.ply: squares of 1.4 m around its 4 chairs,
each with its neighbours and the floor; copies until N). Prints wall times, throughput, the
per-scan overhead (wall time per scan minus the pipeline's own seconds from the reports), the
peak memory of one worker, and where each batch's time went (the index's "run" and rows):
the workers' start-up, per-scan wall and CPU seconds (all threads), a worker's first scan against
the later copies of the same file, the workers' idle time, the index rewrites, the shutdown, the
CPU seconds of the run (ours, and the other processes' on this shared machine from /proc/stat) and
the cores it got.
Beside each figure: the load average, the speed probe and the pair probe (two processes at once
against one: the most a second worker can gain at that moment) before and after.
One more scan, a truncated file, in the 2-worker run checks the failure target (N done, 1 failed,
exit 1); a last batch of the whole room (220k points) measures one worker's peak memory (the Ray
engine's declared memory per worker, batch/engines.py WORKER_MEMORY_BYTES).

    .venv/bin/python tools/bench_batch.py [--scans 20] [--markdown] [--baseline DIR]

--baseline DIR: also every batch run with the package at DIR/scan_to_cad (e.g. `git archive
HEAD~1 --prefix=scan_to_cad/ | tar -x -C DIR`), interleaved with this tree's (old, new per run).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

from scan_to_cad.addon import io_scan
from scan_to_cad.tools.results_doc import RESULTS, detail_link, machine_info, speed_probe, update_with_detail

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROOM = os.path.join(ROOT, "samples", "room.ply")
CENTRES = [(-0.22, -0.08), (0.44, 1.07), (2.07, -0.46), (-1.64, 0.85)]  # the room's chairs (m)
HALF_SIDE = 0.7
PAIR_WORK = 6  # sorts of 1M floats per process in the pair probe (about 0.5 s on one free core)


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


def _sorts(_k: int = 0) -> float:
    a = np.random.default_rng(0).random(1_000_000)
    t = time.perf_counter()
    for _ in range(PAIR_WORK):
        np.sort(a)
    return time.perf_counter() - t


def pair_probe() -> float:
    """Work done by two processes at once over one alone (2.0 on two free cores, 1.0 on one), each
    in a session of its own as the batch's workers (Linux's autogroup shares the CPU by session)."""
    with mp.get_context("fork").Pool(2, initializer=os.setsid) as pool:
        one = pool.apply(_sorts)
        two = max(pool.map(_sorts, [0, 1], chunksize=1))
    return 2 * one / two


def moment() -> str:
    return f"load {os.getloadavg()[0]:.1f}, probe {speed_probe():.0f} ms, pair {pair_probe():.2f}x"


def machine_cpu_s() -> tuple[float, float]:
    """(busy, steal) CPU seconds of the whole machine since boot (/proc/stat)."""
    with open("/proc/stat") as fh:
        f = [int(v) for v in fh.readline().split()[1:]]
    tick = os.sysconf("SC_CLK_TCK")
    user, nice, system, _idle, _iowait, irq, softirq, steal = f[:8]
    return (user + nice + system + irq + softirq) / tick, steal / tick


def children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)  # the finished runs, their worker processes included
    return r.ru_utime + r.ru_stime


def run(cmd: list[str], tree: str | None = None) -> tuple[float, subprocess.CompletedProcess]:
    env = dict(os.environ, PYTHONPATH=tree) if tree else None  # the baseline package first on the path
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "scan_to_cad", *cmd], capture_output=True, text=True, cwd=ROOT, env=env)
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
    return {"wall": wall, "pipeline": pipeline, "done": len(paths), "failed": 0, "rc": 0, "workers": 1}


def breakdown(doc: dict, rows: list[dict]) -> dict:
    """Where a batch's time went, from its index ("run", the rows' seconds)."""
    ran = [x for x in rows if x.get("seconds", {}).get("total")]
    run_s = doc.get("run", {}).get("seconds", {})
    ready, first = run_s.get("workers_ready", []), set(doc["run"].get("first_scans", []))
    n = len(first)
    until = run_s.get("until_last_scan", 0.0)
    busy = sum(x["seconds"]["total"] for x in ran)
    extra = []  # a worker's first scan against the later copies of the same file (same bytes)
    for x in ran:
        same = [y["seconds"]["total"] for y in ran if y["sha256"] == x["sha256"] and y["name"] not in first]
        if x["name"] in first and same:
            extra.append(x["seconds"]["total"] - float(np.mean(same)))
    return {"startup": float(np.mean(run_s.get("worker_startup") or [0.0])), "ready": max(ready or [0.0]),
            "scan_wall": busy / max(1, len(ran)),
            "scan_cpu": sum(x["seconds"].get("cpu", 0.0) for x in ran) / max(1, len(ran)),
            "first_extra": float(np.mean(extra)) if extra else float("nan"),
            "idle": max(0.0, n * until - sum(ready[:n]) - busy), "index": run_s.get("index_writes", 0.0),
            "close": run_s.get("close", 0.0), "until": until}


def batch_run(inputs: list[str], out: str, workers: int, cpus: int | None = None, tree: str | None = None) -> dict:
    extra = ["--cpus-per-worker", str(cpus)] if cpus else []
    dt, r = run(["batch", *inputs, "-o", out, "--workers", str(workers), *extra], tree)
    if r.returncode not in (0, 1):
        raise SystemExit(f"batch failed ({r.returncode}): {r.stderr}")
    doc = json.load(open(os.path.join(out, "index.json")))
    rows = doc["scans"]
    done = [x for x in rows if x["status"] == "done"]
    return {"wall": dt, "pipeline": sum(x["seconds"]["reconstruct"] for x in done), "done": len(done),
            "failed": sum(x["status"] == "failed" for x in rows), "rc": r.returncode, "workers": workers,
            "memory_mb": max(x.get("peak_memory_mb", 0) for x in done), "objects": sum(x["objects"] for x in done),
            "message": next((x["message"] for x in rows if x["status"] == "failed"), ""),
            "cpus": doc.get("run", {}).get("cpus_per_worker", cpus or 1),
            "parts": breakdown(doc, rows) if "run" in doc else None,
            "schedules": schedules(rows, workers), "startup_cpu": doc.get("run", {}).get("seconds", {}).get(
                "worker_startup_cpu", [])}


def makespan(costs: list[float], workers: int) -> float:
    """The batch's length when each scan goes to the first free worker in the given order."""
    free = [0.0] * workers
    for c in costs:
        free[free.index(min(free))] += c
    return max(free)


def schedules(rows: list[dict], workers: int) -> str:
    """Input order against largest file first and against longest scan first (known only
    afterwards), on the scans' measured CPU seconds: what the order of the queue can gain."""
    ran = [x for x in rows if x.get("seconds", {}).get("cpu")]
    cost = [x["seconds"]["cpu"] for x in ran]
    by_size = [x["seconds"]["cpu"] for x in sorted(ran, key=lambda x: -x["size_bytes"])]
    return (f"schedules of these scans' CPU seconds over {workers} workers: input order (the batch's) "
            f"{makespan(cost, workers):.2f} s, largest file first {makespan(by_size, workers):.2f} s, longest "
            f"scan first (known only afterwards) {makespan(sorted(cost, reverse=True), workers):.2f} s, "
            f"perfectly even {sum(cost) / workers:.2f} s")


def measured(job) -> dict:
    """job() with the moment before and after, our CPU seconds and the other processes'."""
    before, cpu0, (busy0, steal0) = moment(), children_cpu_s(), machine_cpu_s()
    res = job()
    ours = children_cpu_s() - cpu0
    busy1, steal1 = machine_cpu_s()
    res.update(moment=before, after=moment(), cpu=ours, others=max(0.0, busy1 - busy0 - ours), steal=steal1 - steal0)
    return res


def table(res: dict, labels: dict, n: int) -> list[str]:
    base = res["separate"]["wall"]
    lines = ["| run | wall s | scans/min | per-scan overhead s | vs separate runs | done / failed, exit "
             "| moment before | moment after |", "|---|---|---|---|---|---|---|---|"]
    for key, label in labels.items():
        r = res[key]
        over = (r["wall"] * r["workers"] - r["pipeline"]) / n
        lines.append(f"| {label} | {r['wall']:.1f} | {60 * n / r['wall']:.1f} | {over:.2f} | "
                     f"{base / r['wall']:.2f}x | {r['done']} / {r['failed']}, {r['rc']} | {r['moment']} "
                     f"| {r['after']} |")
    return lines


def parts_table(res: dict, labels: dict) -> list[str]:
    lines = ["| run | threads per worker | worker start-up s (all ready at) | scan wall / CPU s (mean) "
             "| first scan extra s | workers idle s | index writes s | shutdown s | CPU s ours / others' (steal) "
             "| cores used |", "|---|---|---|---|---|---|---|---|---|---|"]
    for key, label in labels.items():
        r = res[key]
        cores = f"{r['cpu'] / r['wall']:.2f}"
        if not r.get("parts"):  # the separate runs, a baseline without the index's "run"
            lines.append(f"| {label} | | | | | | | | {r['cpu']:.1f} / {r['others']:.1f} ({r['steal']:.1f}) | {cores} |")
            continue
        p = r["parts"]
        lines.append(f"| {label} | {r['cpus']} | {p['startup']:.2f} ({p['ready']:.2f}) | {p['scan_wall']:.2f} / "
                     f"{p['scan_cpu']:.2f} | {p['first_extra']:.2f} | {p['idle']:.2f} | {p['index']:.2f} | "
                     f"{p['close']:.2f} | {r['cpu']:.1f} / {r['others']:.1f} ({r['steal']:.1f}) | {cores} |")
    return lines


def report(res: dict, labels: dict, n: int, room: dict, stamp: str) -> tuple[str, str, str]:
    """(what is printed, docs/results.md's Batch section, the detail page's) of the measured runs
    `res` (by key of `labels`) and the whole-room batch `room`; `stamp`: machine and time."""
    runs, parts = table(res, labels, n), parts_table(res, labels)
    t1 = res["w1t1"]
    s_cpu = float(np.mean(t1.get("startup_cpu") or [0.0]))
    w_cpu = t1["parts"]["scan_cpu"] * t1["done"]
    bound = (f"on two free cores, from the 1-thread worker's CPU seconds (start-up {s_cpu:.2f} s, {n} scans "
             f"{w_cpu:.1f} s), 2 workers could be at most {(s_cpu + w_cpu) / (s_cpu + w_cpu / 2):.2f}x one worker "
             "(the start-up is paid once by each, at the same time)")
    summary = (f"2 workers / 1 worker throughput {res['w1']['wall'] / res['w2']['wall']:.2f}x (target >= 1.7; "
               f"{res['w1t1']['wall'] / res['w2']['wall']:.2f}x over 1 worker of 1 thread); "
               f"2 workers / {n} separate runs {res['separate']['wall'] / res['w2']['wall']:.2f}x (target >= 1.5); "
               f"peak memory of one worker {res['w1']['memory_mb']} MB on these scans, {room['memory_mb']} MB on "
               f"the whole room (220k points); the broken scan: "
               f"{res['w2']['done']} done, {res['w2']['failed']} failed ('{res['w2']['message']}'), "
               f"exit {res['w2']['rc']}; {res['w2']['schedules']}; {bound}")
    head = (f"{n} scans of {len(CENTRES)} kinds cut from samples/room.ply (1.4 m squares, about 30k points, "
            f"{res['w1']['objects'] / n:.1f} objects found per scan); {stamp}; the `batch --workers 2` run "
            f"also has a truncated scan ({n + 1} in all: exit 1). Per-scan overhead: wall time x workers / scans "
            "minus the pipeline's own seconds per scan (reports' timings). Moment: load average (1 min), speed probe "
            "(results_doc.speed_probe, lower is faster), pair probe (two processes at once over one, each in its "
            "own session as the workers: the most a second worker could gain then).")
    notes = ("The table, from each batch's index.json (`run` and the rows' `seconds`): start-up is a worker's "
             "own (Blender, open3d, scipy, the pipeline, the models), the first scan's extra is its wall time over "
             "the later copies of the same file (what the start-up leaves to it), idle is the workers' time "
             "neither starting nor scanning before the last scan ended (waiting for work at the end), shutdown "
             "the workers' exit after it. CPU s: user + system of the run's processes (ours) and of every other "
             "process on the machine meanwhile (others', /proc/stat; steal: the hypervisor's); cores used: "
             "ours / wall.")
    printed = "\n".join([head, "", *runs, "", *parts, "", notes, "", summary])
    return printed, *sections(head, runs, parts, notes, summary, stamp)


def sections(head: str, runs: list[str], parts: list[str], notes: str, summary: str, stamp: str) -> tuple[str, str]:
    """The summary (the runs' table and the targets' line) and the detail (where the time went)."""
    cmd = "`.venv/bin/python tools/bench_batch.py --markdown` (all runs in one invocation, side by side)."
    heading = "## Batch: where the time went (issue 29)"
    return ("\n".join(["## Batch (issue 29)", "", cmd, "", head, "", *runs, "", summary, "",
                       f"Where each batch's time went: {detail_link(heading)}."]),
            "\n".join([heading, "", f"{cmd} {stamp}; the runs of docs/results.md's Batch section.", "",
                       *parts, "", notes]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=20)
    ap.add_argument("--markdown", action="store_true",
                    help="write the Batch section of docs/results.md (where the time went: docs/results_detail.md)")
    ap.add_argument("--results", default=RESULTS,
                    help="the summary page (default docs/results.md; its detail page beside it)")
    ap.add_argument("--baseline", metavar="DIR", help="also run each batch with the package at DIR/scan_to_cad")
    ap.add_argument("--no-separate", action="store_true", help="leave out the separate runs (development)")
    args = ap.parse_args(argv)
    if args.baseline and not os.path.isfile(os.path.join(args.baseline, "scan_to_cad", "__init__.py")):
        raise SystemExit(f"--baseline {args.baseline}: no scan_to_cad/__init__.py there")
    n = args.scans
    labels = {"separate": f"{n} separate `reconstruct` runs", "w1": "`batch --workers 1`",
              "w1t1": "`batch --workers 1 --cpus-per-worker 1`", "w2": "`batch --workers 2`"}
    if args.no_separate:
        del labels["separate"]
    trees = [("", None)] + ([("old ", os.path.abspath(args.baseline))] if args.baseline else [])
    with tempfile.TemporaryDirectory(prefix="bench_batch_") as tmp:
        inputs = os.path.join(tmp, "in")
        os.makedirs(inputs)
        paths = make_scans(inputs, n)
        broken = os.path.join(tmp, "broken.ply")
        with open(paths[0], "rb") as fh, open(broken, "wb") as out:
            out.write(fh.read(2000))
        jobs = {"separate": lambda t: separate_runs(paths, os.path.join(tmp, "sep")),
                "w1": lambda t: batch_run([inputs], os.path.join(tmp, f"w1{bool(t)}"), 1, tree=t),
                "w1t1": lambda t: batch_run([inputs], os.path.join(tmp, f"w1t1{bool(t)}"), 1, cpus=1, tree=t),
                "w2": lambda t: batch_run([inputs, broken], os.path.join(tmp, f"w2{bool(t)}"), 2, tree=t)}
        res = {}
        for key in list(labels):
            for prefix, tree in (trees if key != "separate" else trees[:1]):
                if prefix:
                    labels[prefix + key] = f"old: {labels[key]}"
                res[prefix + key] = measured(lambda: jobs[key](tree))
                r = res[prefix + key]
                print(f"{prefix}{key}: {r['wall']:.1f} s, CPU {r['cpu']:.1f} s, others {r['others']:.1f} s "
                      f"({r['moment']} -> {r['after']})", flush=True)
        room = batch_run([ROOM], os.path.join(tmp, "room"), 1)
    labels = {k: labels[k] for k in sorted(labels, key=lambda k: (k.replace("old ", ""), k))}
    if "separate" not in res:
        res["separate"] = {"wall": float("nan")}
    stamp = f"{machine_info()}; {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}"
    printed, summary, detail = report(res, labels, n, room, stamp)
    print(printed)
    if args.markdown:
        print("wrote", *update_with_detail("bench_batch", summary, detail, args.results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
