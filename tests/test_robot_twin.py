"""The robot digital twin (issue 6): a robot standing among clutter in a scanned synthetic
room is found and reconstructed by the shipped robot model, in the frame its square base
shows (footprint), with its angles A1-A4 close to the truth."""
from __future__ import annotations

import math
import os

import numpy as np
import pytest

from scan_to_cad.addon.reconstruct import ReconstructSettings, reconstruct
from scan_to_cad.addon.registry import load_registry

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROBOT_ONNX = os.path.join(ROOT, "onnx", "robot.onnx")
SEEDS = (230000, 230001)  # never used by training, evaluation or the benchmark (210000+)

pytestmark = pytest.mark.blender


@pytest.fixture(scope="module")
def twins():
    from scan_to_cad.addon import rooms
    from scan_to_cad.addon.inference import load_model
    from scan_to_cad.operators.templates import Evaluator

    if not os.path.isfile(ROBOT_ONNX):
        pytest.fail("onnx/robot.onnx is missing")
    reg = load_registry()
    model = load_model("robot", reg)
    out = []
    with Evaluator(reg) as ev:
        for seed in SEEDS:
            room = rooms.make_room(seed, ev, classes="robot", max_points=400000, registry=reg)
            res = reconstruct(room.points, {"robot": model}, ev, ReconstructSettings(), registry=reg)
            out.append((room, res))
    return out


@pytest.mark.slow
def test_robot_is_found_in_its_base_frame_with_its_angles(twins):
    for room, res in twins:
        inst = next(i for i in room.instances if i.class_name == "Robot")
        near = [o for o in res.objects
                if np.hypot(*(o.position[:2] - np.asarray(inst.position)[:2])) < 0.1]
        assert len(near) == 1, f"room {room.seed}: robot not found ({len(res.objects)} objects)"
        o = near[0]
        d = (o.yaw_deg - inst.yaw_deg) % 90.0
        assert min(d, 90.0 - d) < 5.0, f"room {room.seed}: base yaw off by {min(d, 90 - d):.1f} deg"
        err = np.abs(np.array([o.params[f"A{k}"] for k in range(1, 5)]) - np.asarray(inst.params))
        # A1 near a range end (0 / 90 deg) is the same shape as the other end with the
        # square base a quarter turn on: the turret's heading (base yaw + A1) is judged.
        h = (o.yaw_deg + o.params["A1"] - inst.yaw_deg - inst.params[0]) % 360.0
        err[0] = min(h, 360.0 - h)
        # The benchmark's mean over 10 rooms is 4.5 / 0.8 / 1.5 / 4.3 deg; a robot
        # placed by a free ICP yaw (A1 traded against the base) is 20-70 deg off in A1.
        assert err[0] < 15.0 and err[1:3].max() < 10.0, f"room {room.seed}: angle errors {err.round(1)}"
        assert o.mean_dev < 0.015
