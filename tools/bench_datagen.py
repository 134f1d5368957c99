"""Data generation benchmark: as-scanned object samples per second (target >= 100/s
with 2 workers at 4096 points on the 2-core machine).

Run: .venv/bin/python tools/bench_datagen.py [--count 100] [--workers 2] [--points 4096]
        [--mode as-scanned] [--shard-size 32] [--no-write]

Generates count x 11 classes samples through jobs.generate_training_data (the CLI's
path) into a temporary folder and reports two rates: end to end (worker start-up,
which imports bpy and loads the templates in every worker, included) and steady state
(from the moment every worker has finished its first shard to the end). Prints the figures with the machine
and its load, and writes them between the bench_datagen markers of docs/results.md
(only that section is replaced; the rest of the file is kept).
"""
from __future__ import annotations

import argparse
import os
import resource
import shutil
import sys
import tempfile
import time

from scan_to_cad.tools.results_doc import RESULTS, machine_info, update_section

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run(count: int, workers: int, points: int, mode: str, shard_size: int, seed: int = 0) -> dict:
    from scan_to_cad.operators import jobs  # imports bpy here, before the clock starts

    folder = tempfile.mkdtemp(prefix="bench_datagen_")
    stamps: list[tuple[float, int]] = []

    def progress(fraction: float, text: str) -> None:
        if "/" in text:
            stamps.append((time.perf_counter(), int(text.split("/")[0])))

    load_before = os.getloadavg()[0]
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN), resource.getrusage(resource.RUSAGE_SELF)
    try:
        t0 = time.perf_counter()
        manifest = jobs.generate_training_data(folder, classes="all", count=count, seed=seed, mode=mode,
                                               n_points=points, workers=workers, shard_size=shard_size,
                                               progress=progress)
        total_s = time.perf_counter() - t0
        ru1 = resource.getrusage(resource.RUSAGE_CHILDREN), resource.getrusage(resource.RUSAGE_SELF)
        cpu_s = sum(b.ru_utime + b.ru_stime - a.ru_utime - a.ru_stime for a, b in zip(ru0, ru1))
        size_mb = sum(os.path.getsize(os.path.join(folder, f)) for f in os.listdir(folder)) / 1e6
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    n = manifest["count"]
    # steady state: from the moment every worker has finished its first shard to the end
    steady = None
    if len(stamps) >= workers + 2:
        (t_a, n_a), (t_b, n_b) = stamps[workers - 1], stamps[-1]
        steady = (n_b - n_a) / (t_b - t_a) if t_b > t_a else None
    return {"samples": n, "classes": len(manifest["classes"]), "workers": workers, "points": points,
            "mode": mode, "shard_size": shard_size, "total_s": total_s, "rate": n / total_s,
            "steady_rate": steady, "first_shard_s": stamps[0][0] - t0 if stamps else None,
            "size_mb": size_mb, "cpu_s": cpu_s, "load_before": load_before, "load_after": os.getloadavg()[0]}


def section(r: dict, command: str) -> str:
    steady = f"{r['steady_rate']:.0f}" if r["steady_rate"] else "n/a"
    target = 100.0
    verdict = "meets" if r["rate"] >= target else "misses"
    return "\n".join([
        "## Data generation",
        "",
        f"As-scanned object samples per second, `{command}` "
        f"({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}).",
        "",
        "| samples | mode | points | workers | shard size | total s | samples/s (end to end) "
        "| samples/s (steady) | first shard s | data MB |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        f"| {r['samples']} ({r['classes']} classes) | {r['mode']} | {r['points']} | {r['workers']} "
        f"| {r['shard_size']} | {r['total_s']:.1f} | {r['rate']:.0f} | {steady} "
        f"| {r['first_shard_s']:.1f} | {r['size_mb']:.0f} |",
        "",
        f"End to end: {r['rate']:.0f} samples/s, which {verdict} the target of {target:.0f} samples/s "
        f"(worker start-up included: each spawned worker imports bpy and loads the templates); steady "
        f"state (from the moment every worker has finished its first shard to the end): {steady} samples/s"
        f" ({'meets' if (r['steady_rate'] or 0) >= target else 'misses'} it).",
        "",
        f"The run used {r['cpu_s']:.1f} CPU seconds in all ({r['samples'] / r['cpu_s']:.0f} samples per CPU "
        f"second, start-up included), i.e. about {2 * r['samples'] / r['cpu_s']:.0f} samples/s if both "
        "cores were free for it (an estimate, not a measurement).",
        "",
        f"Machine: {machine_info()}. It was shared: the training runs and other work were using the CPUs "
        f"at the same time (1-min load average {r['load_before']:.1f} before, {r['load_after']:.1f} after, "
        f"on {os.cpu_count()} cores), so the wall-clock rates above are lower than on an idle machine.",
    ])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=int, default=100, help="samples per class (11 classes)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--points", type=int, default=4096)
    ap.add_argument("--mode", default="as-scanned")
    ap.add_argument("--shard-size", type=int, default=32)
    ap.add_argument("--no-write", action="store_true", help=f"do not update {os.path.relpath(RESULTS, ROOT)}")
    args = ap.parse_args(argv)
    r = run(args.count, args.workers, args.points, args.mode, args.shard_size)
    steady = f"{r['steady_rate']:.1f}" if r["steady_rate"] else "n/a"
    print(f"{r['samples']} {r['mode']} samples, {r['points']} points, {r['workers']} workers: "
          f"{r['total_s']:.1f} s, {r['rate']:.1f} samples/s end to end, {steady} samples/s steady "
          f"(first shard after {r['first_shard_s']:.1f} s; {r['cpu_s']:.1f} CPU s; load {r['load_before']:.1f} -> {r['load_after']:.1f})")
    print(machine_info())
    if not args.no_write:
        cmd = "python tools/bench_datagen.py" + "".join(
            f" {a}" for a in (argv if argv is not None else sys.argv[1:]))
        update_section("bench_datagen", section(r, cmd))
        print(f"updated {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
