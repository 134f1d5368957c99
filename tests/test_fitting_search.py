"""The refinement's global stage (fitting.refine_fit's search, ReconstructSettings.refine_search):
on the real templates' geometry-node groups, a cluster scanned from a template with one
parameter at the far end of its range and a start at the other end."""
from __future__ import annotations

import numpy as np
import pytest

from scan_to_cad.addon.fitting import refine_fit
from scan_to_cad.addon.registry import load_registry

from helpers import scan_mesh

bpy = pytest.importorskip("bpy")
from scan_to_cad.operators import templates as T  # noqa: E402

REG = load_registry()
POSE = (0.3, 0.2, -0.1)


@pytest.fixture
def ev():
    e = T.Evaluator(REG)
    yield e
    e.close()


def _far_case(ev, name: str, param: str):
    """(class, index, true params, cloud, start): the template at its ranges' middles with
    `param` at its high end, scanned at POSE; the start the same with `param` at its low end."""
    tc = REG.get(name)
    j = tc.param_names.index(param)
    true = (tc.lows + tc.highs) / 2
    true[j] = tc.highs[j]
    start = true.copy()
    start[j] = tc.lows[j]
    V, F = ev(name, true)
    return tc, j, true, scan_mesh(V, F, POSE, n_per_m2=6000, seed=1), start


@pytest.mark.parametrize("name,param", [("Chair_1", "u_loc"), ("Table_5", "radius")])
def test_the_global_stage_finds_the_optimum_the_local_search_misses(ev, name, param):
    tc, j, true, cloud, start = _far_case(ev, name, param)
    kw = dict(max_evaluations=80, n_points=3000, plateau=(2, 0.003))
    local = refine_fit(cloud, name, tc.lows, tc.highs, ev, start, POSE, **kw)
    found = refine_fit(cloud, name, tc.lows, tc.highs, ev, start, POSE, search=[j], search_values=5,
                       search_evaluations=12, **kw)
    span = tc.highs[j] - tc.lows[j]
    # the local search stays near the start's value; the global stage reaches the truth's
    assert abs(local.params[j] - true[j]) > 0.5 * span
    assert abs(found.params[j] - true[j]) < 0.1 * span
    assert found.improved and found.mean_after < 0.5 * local.mean_after
    assert 0 < found.n_searched <= 12


def test_the_global_stage_stays_in_range_and_within_its_budget(ev):
    tc, j, true, cloud, start = _far_case(ev, "Chair_1", "leg_loc")
    seen = []

    def recording(name, params):
        seen.append(np.array(params, dtype=np.float64))
        return ev(name, params)

    k = tc.param_names.index("u_loc")
    off = refine_fit(cloud, "Chair_1", tc.lows, tc.highs, recording, start, POSE, max_evaluations=30,
                     n_points=2000, mean_before=1.0)
    n_off = len(seen)
    assert off.n_searched == 0
    seen.clear()
    ref = refine_fit(cloud, "Chair_1", tc.lows, tc.highs, recording, start, POSE, max_evaluations=30,
                     n_points=2000, mean_before=1.0, search=[j, k], search_values=7, search_evaluations=9,
                     search_starts=2)
    assert ref.n_searched == 9  # 2 x 7 grid points in all, the budget stops it at 9
    # the search's evaluations and two local searches of at most 30 each (+ the result's mesh)
    assert len(seen) <= 9 + 2 * 30 + 1 and len(seen) > n_off
    P = np.array(seen)
    assert np.all(P >= tc.lows - 1e-12) and np.all(P <= tc.highs + 1e-12)
    # only the searched parameters moved during the search: every grid point is the start elsewhere
    grid = P[:9]
    others = [i for i in range(len(start)) if i not in (j, k)]
    assert np.allclose(grid[:, others], start[others])
    assert ref.n_evaluations >= ref.n_searched
    # a fixed parameter is not searched
    seen.clear()
    held = refine_fit(cloud, "Chair_1", tc.lows, tc.highs, recording, start, POSE, max_evaluations=30,
                      n_points=2000, mean_before=1.0, search=[j], search_evaluations=9, fixed=[j])
    assert held.n_searched == 0 and held.params[j] == start[j]


def test_a_setting_naming_an_unknown_parameter_fails_clearly():
    from scan_to_cad.addon.errors import ScanToCADError
    from scan_to_cad.addon.reconstruct import ReconstructSettings
    from scan_to_cad.addon.reconstruct.settings import fixed_indices

    s = ReconstructSettings(refine_search={"Chair_1": ["no_such_parameter"]})
    with pytest.raises(ScanToCADError, match="refine_search names"):
        fixed_indices(REG.get("Chair_1"), s, "refine_search")
    assert fixed_indices(REG.get("Chair_3"), ReconstructSettings(), "refine_search") == [5]
    assert fixed_indices(REG.get("Chair_1"), ReconstructSettings(), "refine_search") == []


def test_a_margin_keeps_the_start_unless_a_searched_point_is_clearly_better(ev):
    tc, j, true, cloud, start = _far_case(ev, "Table_5", "radius")
    kw = dict(max_evaluations=40, n_points=2000, plateau=(2, 0.003), search=[j], search_evaluations=12)
    local = refine_fit(cloud, "Table_5", tc.lows, tc.highs, ev, start, POSE, max_evaluations=40, n_points=2000,
                       plateau=(2, 0.003))
    # the start's objective is far above the truth's: a 50% margin still moves, a 99.9% one does not
    moved = refine_fit(cloud, "Table_5", tc.lows, tc.highs, ev, start, POSE, search_margin=0.5, **kw)
    kept = refine_fit(cloud, "Table_5", tc.lows, tc.highs, ev, start, POSE, search_margin=0.999, **kw)
    span = tc.highs[j] - tc.lows[j]
    assert abs(moved.params[j] - true[j]) < 0.1 * span
    assert np.array_equal(kept.params, local.params) and kept.pose == local.pose
    assert kept.n_searched == moved.n_searched == 5
