"""Does a single Kinect frame in its camera's own coordinates come out upright? Per tuning
room (seeds 380000.., one sensor) and camera roll about the viewing axis, the angle between
the true up and the one the pipeline's levelling finds (addon.reconstruct.floor.level_scan,
default settings, up_axis "auto").

    .venv/bin/python -m scan_to_cad.tools.probe_camera_up [--rooms 4] [--rolls 0,30,50,70,90,180]
"""
from __future__ import annotations

import argparse

import numpy as np

from scan_to_cad.addon import rooms
from scan_to_cad.addon.reconstruct import ReconstructSettings, voxel_downsample
from scan_to_cad.addon.reconstruct.floor import level_scan
from scan_to_cad.addon.registry import load_registry


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rooms", type=int, default=4)
    ap.add_argument("--seed", type=int, default=380000)
    ap.add_argument("--rolls", default="0,30,50,70,90,180")
    args = ap.parse_args(argv)
    from scan_to_cad.operators.templates import Evaluator

    reg = load_registry()
    ev = Evaluator(reg)
    rolls = [float(r) for r in args.rolls.split(",")]
    upright = {r: 0 for r in rolls}
    print("seed   " + " ".join(f"roll {r:>4.0f}" for r in rolls) + "   (up error, deg)")
    for seed in range(args.seed, args.seed + args.rooms):
        room = rooms.make_room(seed, ev, registry=reg, n_sensors=1)
        to_cam = np.linalg.inv(room.sensor_poses[0])  # world -> camera (x right, y down, z forward)
        cam = room.points.astype(np.float64) @ to_cam[:3, :3].T + to_cam[:3, 3]
        row = []
        for r in rolls:
            a = np.radians(r)
            Rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
            vox, _ = voxel_downsample(cam @ Rz.T, 0.02)
            R = level_scan(vox, ReconstructSettings())[0]
            up_true = Rz @ to_cam[:3, :3] @ np.array([0.0, 0.0, 1.0])
            err = float(np.degrees(np.arccos(np.clip(up_true @ (R.T @ np.array([0.0, 0.0, 1.0])), -1, 1))))
            upright[r] += err < 5.0
            row.append(f"{err:9.1f}")
        print(f"{seed} " + " ".join(row), flush=True)
    print("upright (within 5 deg): " + ", ".join(f"roll {r:.0f}: {upright[r]}/{args.rooms}" for r in rolls))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
