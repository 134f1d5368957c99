"""Benchmark: synthetic room generation speed (target: a 1M-point room in seconds).

    .venv/bin/python -m tools.bench_rooms [--rooms 3]

Times make_room (layout, template evaluation, sensor choice, ray casting, labels,
colours; not file writing) for Kinect rooms of 4 views (~1M points) and laser rooms
capped at 2M points, seeds 100500... .
"""
from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from scan_to_cad.addon import rooms
from scan_to_cad.operators.templates import Evaluator


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rooms", type=int, default=3)
    a = ap.parse_args(argv)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}")
    cases = [("kinect x4", dict(sensor="kinect", n_sensors=4)),
             ("laser x2, 2M cap", dict(sensor="laser", n_sensors=2)),
             ("robot, kinect x3", dict(classes="robot", n_sensors=3))]
    with Evaluator() as ev:
        rooms.make_room(100499, ev, n_sensors=1)  # warm-up: node groups, ray grids
        for name, kw in cases:
            times, pts = [], []
            for k in range(a.rooms):
                t = time.perf_counter()
                r = rooms.make_room(100500 + k, ev, **kw)
                times.append(time.perf_counter() - t)
                pts.append(r.n_points)
            print(f"{name:18s} mean {np.mean(times):5.2f} s/room (max {max(times):5.2f}), "
                  f"mean {np.mean(pts) / 1e6:4.2f} M points, {np.sum(pts) / np.sum(times) / 1e6:4.2f} M points/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
