"""Start-up of the command line: seconds from process start to the first stage line of
``python -m scan_to_cad reconstruct samples/room.ply`` (issue 28's target: 2 s).

    .venv/bin/python -m scan_to_cad.tools.bench_startup --runs 5
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def first_stage_seconds(out: str) -> float:
    """Run the command and return the time to its first progress line (the run is stopped there)."""
    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-m", "scan_to_cad", "reconstruct", os.path.join(ROOT, "samples", "room.ply"),
                          "-o", out], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, bufsize=1)
    try:
        for line in p.stdout:
            if line.startswith("["):
                return time.perf_counter() - t0
        raise SystemExit(f"no stage line; exit {p.wait()}")
    finally:
        p.terminate()
        p.wait()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    a = ap.parse_args(argv)
    t = time.perf_counter()
    sum(i * i for i in range(2_000_000))
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f},"
          f" speed probe {time.perf_counter() - t:.3f} s", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        times = [first_stage_seconds(os.path.join(tmp, "x.blend")) for _ in range(a.runs)]
    print("runs: " + ", ".join(f"{x:.2f}" for x in times) + f" s; median {statistics.median(times):.2f} s;"
          f" load after {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
