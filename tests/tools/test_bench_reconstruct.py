"""tools/bench_reconstruct.py's scoring."""
from __future__ import annotations

import numpy as np

from scan_to_cad.addon.registry import load_registry


def test_benchmark_compares_the_robots_turret_turn_modulo_its_bases_symmetry():
    from scan_to_cad.tools.bench_reconstruct import parameter_errors

    reg = load_registry()
    robot, table = reg.get("Robot"), reg.get("Table_3")
    truth = np.array([87.0, 87.0, 87.0, 87.0])
    # A1 = 3 deg in the frame a quarter turn on is the same pose: 6 deg off, not 84
    np.testing.assert_allclose(parameter_errors(robot, np.array([3.0, 3.0, 3.0, 3.0]), truth), [6.0, 84, 84, 84])
    np.testing.assert_allclose(parameter_errors(robot, np.array([53.6, 87, 87, 87]), truth), [33.4, 0, 0, 0])
    p = np.array(table.defaults)
    np.testing.assert_allclose(parameter_errors(table, p + 0.01, p), [0.01] * len(p))
