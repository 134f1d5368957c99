"""`rooms` and `generate` on one worker against the batch engines (issue 29), side by side in one run:

  rooms:    --workers 1 (this process), --workers 2 (local worker processes), --engine ray --workers 2
  generate: --workers 1 (this process), --workers 2 (its process pool),      --engine ray --workers 2

each the real command in a subprocess, end to end (Blender's and Ray's start-up included; the Ray
runs start a local Ray of 2 CPUs). Prints wall times, throughput, whether the files have the bytes
of the one-worker run, and the load average and speed probe before each run.

    .venv/bin/python tools/bench_shards.py [--rooms 8] [--samples 300] [--markdown]
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time

from scan_to_cad.tools.results_doc import machine_info, speed_probe, update_section

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROOM_ARGS = ("--seed", "100000", "--objects", "3", "--max-points", "300000")
GENERATE_ARGS = ("--classes", "furniture", "--points", "2048", "--shard-size", "64", "--seed", "0", "--mode", "mixed")
RUNS = (("1 worker (this process)", ("--workers", "1")), ("2 local workers", ("--workers", "2")),
        ("Ray, 2 CPUs (local Ray)", ("--engine", "ray", "--workers", "2")))


def _files(folder: str) -> dict[str, bytes]:
    return {f: open(os.path.join(folder, f), "rb").read() for f in sorted(os.listdir(folder))
            if os.path.isfile(os.path.join(folder, f))}


def _done(line: str) -> int | None:
    """Items finished at a progress line: 'k/n samples', 'Room k/n ... written' (k), 'Room k/n' (k - 1,
    said before room k), 'n room(s) written' (n)."""
    m = re.search(r"\] (\d+)/\d+ samples", line) or re.search(r"\] (\d+) room\(s\) written", line)
    if m:
        return int(m[1])
    m = re.search(r"\] Room (\d+)/\d+ \(seed \d+\)( written)?", line)
    return None if not m else int(m[1]) - (0 if m[2] else 1)


def _run(args: list[str]) -> tuple[float, float, str]:
    """-> (wall s, steady items/s from the first finished item to the last, the moment before)."""
    moment = f"load {os.getloadavg()[0]:.1f}, probe {speed_probe():.0f} ms"
    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-m", "scan_to_cad", *args], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, cwd=ROOT)
    marks = []
    for line in p.stdout:
        d = _done(line)
        if d:
            marks.append((time.perf_counter(), d))
    err = p.stderr.read()
    p.wait()
    dt = time.perf_counter() - t0
    if p.returncode != 0:
        sys.exit(f"{' '.join(args)} failed ({p.returncode}): {err[-2000:]}")
    (ta, da), (tb, db) = marks[0], marks[-1]
    return dt, (db - da) / (tb - ta) if tb > ta else float("nan"), moment


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rooms", type=int, default=8, help="rooms per run (default 8)")
    ap.add_argument("--samples", type=int, default=300, help="samples per class per generate run (default 300)")
    ap.add_argument("--markdown", action="store_true", help="write the section of docs/results.md")
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_shards_") as tmp:
        for cmd, extra, unit in (("rooms", ("--count", str(a.rooms), *ROOM_ARGS), "rooms/min"),
                                 ("generate", ("--count", str(a.samples), *GENERATE_ARGS), "samples/s")):
            first = first_steady = None
            for k, (label, how) in enumerate(RUNS):
                out = os.path.join(tmp, f"{cmd}-{k}")
                dt, steady, moment = _run([cmd, *extra, "--out", out, *how])
                files = _files(out)
                if cmd == "generate":
                    n = json.loads(files["manifest.json"])["count"]
                    rate = n / dt
                else:
                    n = a.rooms
                    rate, steady = 60.0 * n / dt, 60.0 * steady
                first = first or (dt, files)
                same = "yes" if files == first[1] else "**no**"
                first_steady = first_steady or steady
                rows.append((cmd, label, n, dt, rate, unit, first[0] / dt, steady, steady / first_steady, same, moment))
                print(f"{cmd:8s} {label:26s} {n:5d} in {dt:6.1f} s: {rate:7.1f} {unit}, {first[0] / dt:.2f}x; steady "
                      f"{steady:.1f}, {steady / first_steady:.2f}x; same bytes {same} ({moment})", flush=True)
    load_after = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    lines = [f"`.venv/bin/python tools/bench_shards.py --rooms {a.rooms} --samples {a.samples} --markdown` "
             f"({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {machine_info()}; load average {load_after} "
             f"at the end): `rooms` ({a.rooms} rooms, {' '.join(ROOM_ARGS)}) and `generate` ({' '.join(GENERATE_ARGS)}, "
             f"{a.samples} per class), side by side in one run: end to end (Blender's and Ray's start-up "
             "included) and steady (from the first finished room or shard to the last, from the progress lines). "
             "The machine was shared and loaded (the load before each run in the table): its 2 cores were not free "
             "for the second worker, so these ratios are lower bounds of what 2 free CPUs give.", "",
             "| command | run | items | wall s | end to end | vs 1 worker | steady | vs 1 worker | bytes of 1 worker "
             "| moment before |", "|---|---|---:|---:|---:|---:|---:|---:|---|---|"]
    lines += [f"| `{c}` | {lab} | {n} | {dt:.1f} | {rate:.1f} {u} | {x:.2f}x | {st:.1f} {u} | {xs:.2f}x | {same} | {m} |"
              for c, lab, n, dt, rate, u, x, st, xs, same, m in rows]
    text = "\n".join(lines)
    print(text)
    if a.markdown:
        print("wrote", update_section("bench_shards", text))


if __name__ == "__main__":
    main()
