"""Tests of addon/fitting.py and addon/colormap.py, on the stand-in templates of
tests/helpers.py (real open3d box meshes)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from scan_to_cad.addon.colormap import deviation_colors
from scan_to_cad.addon.errors import ScanToCADError
from scan_to_cad.addon.fitting import (MeshDistance, place_at_yaw, place_by_icp, pose_matrix,
                                       refine_fit, sample_surface, to_template, yaw_starts)
from scan_to_cad.addon.registry import load_registry

from helpers import box, mesh, scan_mesh, standin_evaluate, yaw_error_deg


CHAIR = {"sideRails_length": 0.33, "seat_length": 0.44, "width": 0.46, "backlegs_high": 0.9,
         "frontLegs_high": 0.46}


# ---------------------------------------------------------------- tests
def test_sample_surface_is_deterministic_and_on_the_mesh():
    V, F = standin_evaluate("Chair_2", CHAIR)
    p1, n1 = sample_surface(V, F, 2000, seed=3)
    p2, _ = sample_surface(V, F, 2000, seed=3)
    p3, _ = sample_surface(V, F, 2000, seed=4)
    assert np.array_equal(p1, p2) and not np.array_equal(p1, p3)
    assert np.allclose(np.linalg.norm(n1, axis=1), 1.0)
    assert MeshDistance(V, F)(p1).max() < 1e-4  # float32 scene


def test_mesh_distance_of_a_unit_box():
    V, F = mesh([box(0, 1, 0, 1, 0, 1)])
    d = MeshDistance(V, F)(np.array([[0.5, 0.5, 2.0], [0.5, 0.5, 0.5], [1.0, 1.0, 1.0], [2, 2, 1]]))
    assert np.allclose(d, [1.0, 0.5, 0.0, math.sqrt(2)], atol=1e-5)


def test_pose_round_trip():
    pts = np.random.default_rng(0).normal(size=(50, 3))
    pose = (0.7, 1.5, -2.0)
    M = pose_matrix(*pose)
    lev = pts @ M[:3, :3].T + M[:3, 3]
    assert np.allclose(to_template(lev, pose), pts)


def test_yaw_starts_follow_symmetry():
    assert len(yaw_starts(8, 1)) == 8
    assert len(yaw_starts(8, 4)) == 2 and yaw_starts(8, 4).max() < math.pi / 2


@pytest.mark.parametrize("true_yaw", [0.3, 2.2, 4.0])
def test_icp_recovers_yaw_and_position_of_a_chair(true_yaw):
    V, F = standin_evaluate("Chair_2", CHAIR)
    pose = (true_yaw, 1.2, -0.4)
    cloud = scan_mesh(V, F, pose, seed=1)
    cloud = cloud[cloud[:, 1] - cloud[:, 1].mean() < 0.15]  # partial: one side missing
    pl = place_by_icp(cloud, V, F, yaw_symmetry=1, n_starts=8)
    assert yaw_error_deg(pl.yaw, true_yaw, 1) < 3.0
    assert np.hypot(pl.tx - 1.2, pl.ty + 0.4) < 0.02
    assert pl.fitness > 0.95 and pl.rmse < 0.01


def test_icp_placement_is_the_same_every_run():
    # open3d's ICP on its thread pool returned a different transform (in the last bits,
    # amplified through the iterations) nearly every time; placements, and the classes
    # kept, then changed from run to run.
    # (here 4 different placements in 12 runs before).
    V, F = standin_evaluate("Table_3", np.array([0.9, 0.5, 0.72, 0.08]))
    cloud = scan_mesh(V, F, (0.7, 0.3, -0.2), noise=0.02, seed=2)
    clutter = np.random.default_rng(3).uniform([-0.5, -0.8, 0], [1.2, 0.6, 1.0], (800, 3))
    cloud = np.concatenate([cloud, clutter])
    runs = {tuple(vars(place_by_icp(cloud, V, F, yaw_symmetry=4, n_starts=8)).values()) for _ in range(12)}
    assert len(runs) == 1


def _plate_and_arm():
    """A square 0.42 m base plate with a column and a one-sided arm: the robot's layout
    (4-fold base, the arm breaking the symmetry)."""
    return mesh([box(-0.21, 0.21, -0.21, 0.21, 0.0, 0.05), box(-0.1, 0.1, -0.1, 0.1, 0.05, 0.4),
                  box(-0.05, 0.05, 0.0, 0.6, 0.35, 0.45)])


@pytest.mark.parametrize("true_yaw", [0.2, 1.3, 2.9])
def test_footprint_gives_the_base_frame(true_yaw):
    from scan_to_cad.addon.reconstruct import footprint_rect, frame_hints

    V, F = _plate_and_arm()
    cloud = scan_mesh(V, F, (true_yaw, 0.7, -1.1), seed=3)
    yaw, centre, _ = footprint_rect(cloud, band=0.06)
    assert yaw_error_deg(yaw, true_yaw, 4) < 1.0
    assert np.hypot(centre[0] - 0.7, centre[1] + 1.1) < 0.02
    hints = frame_hints(cloud, band=0.06)
    assert len(hints) == 4 and min(yaw_error_deg(h[0], true_yaw, 1) for h in hints) < 1.0


def _plate_part(keep, yaw, seed=0):
    """Points of the top of a 0.42 m square plate turned by yaw, those with keep(u, v) in its
    own frame (u, v from -0.21 to 0.21)."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-0.21, 0.21, (4000, 2))
    u = u[keep(u[:, 0], u[:, 1])]
    c, s = math.cos(yaw), math.sin(yaw)
    xy = u @ np.array([[c, s], [-s, c]]) + [1.0, 2.0]
    return np.c_[xy, rng.uniform(0.02, 0.05, len(xy))]


@pytest.mark.parametrize("yaw", [0.2, 0.47, 1.1])
def test_a_base_seen_on_two_sides_keeps_its_frame_where_its_size_is_known(yaw):
    """Two sides of the plate seen (the turret shadows the rest, robot rooms 211013, 211015,
    212009): the smallest rectangle around that L lies along its diagonal, 45 degrees off and
    longer than the base. With the base's size known, the yaw of the shortest longer side is
    taken. One side seen (a strip) keeps the smallest rectangle, which is right for it."""
    from scan_to_cad.addon.reconstruct import footprint_rect, frame_hints

    base = [np.array([0.42, 0.42])]
    ell = _plate_part(lambda u, v: (u < -0.15) | (v < -0.15), yaw)
    y_area, _, size = footprint_rect(ell, math.inf)
    assert yaw_error_deg(y_area, yaw, 4) > 40 and size.max() > 0.5  # the failure
    y_base, _, size = footprint_rect(ell, math.inf, base, 0.2)
    assert yaw_error_deg(y_base, yaw, 4) < 2 and size.max() < 0.45
    assert min(yaw_error_deg(h.yaw, yaw, 1) for h in frame_hints(ell, math.inf, base, 0.2)) < 2
    strip = _plate_part(lambda u, v: u < -0.15, yaw)
    assert footprint_rect(strip, math.inf, base, 0.2)[0] == footprint_rect(strip, math.inf)[0]
    assert yaw_error_deg(footprint_rect(strip, math.inf, base, 0.2)[0], yaw, 4) < 2
    # A whole plate: the same either way.
    whole = _plate_part(lambda u, v: u < 1, yaw)
    assert footprint_rect(whole, math.inf, base, 0.2)[0] == footprint_rect(whole, math.inf)[0]


def test_place_at_yaw_solves_the_translation_and_keeps_the_yaw():
    V, F = _plate_and_arm()
    pose = (0.7, 1.5, 0.4)
    cloud = scan_mesh(V, F, pose, seed=4)
    pl = place_at_yaw(cloud, V, F, 0.7, (1.5 + 0.09, 0.4 - 0.07))
    assert pl.yaw == pytest.approx(0.7)
    assert np.hypot(pl.tx - 1.5, pl.ty - 0.4) < 0.01
    assert pl.fitness > 0.95
    # The wrong quarter turn of the same base fits worse (the arm points elsewhere).
    wrong = place_at_yaw(cloud, V, F, 0.7 + math.pi / 2, (1.5, 0.4))
    assert wrong.score > 2 * pl.score


def test_refine_yaw_tolerance_holds_the_yaw():
    tc = load_registry().get("Table_3")
    true = np.array([0.9, 0.5, 0.72, 0.08])
    V, F = standin_evaluate("Table_3", true)
    cloud = scan_mesh(V, F, (0.5, 0.0, 0.0), n_per_m2=3000, seed=5)
    ref = refine_fit(cloud, "Table_3", tc.lows, tc.highs, standin_evaluate, true, (0.3, 0.0, 0.0),
                     max_evaluations=60, yaw_tolerance=math.radians(3.0))
    assert abs(ref.pose[0] - 0.3) <= math.radians(3.0) + 1e-9


def _offset_table(n_per_m2: int, seed: int):
    """A Table_3 stand-in scanned at pose (0.2, 0.5, 0.3), and a start off in params and pose:
    (class, true params, cloud, start params, start pose)."""
    tc = load_registry().get("Table_3")
    true = np.array([0.9, 0.5, 0.72, 0.08])
    V, F = standin_evaluate("Table_3", true)
    cloud = scan_mesh(V, F, (0.2, 0.5, 0.3), n_per_m2=n_per_m2, seed=seed)
    return tc, true, cloud, np.array([0.8, 0.56, 0.68, 0.06]), (0.23, 0.53, 0.28)


def test_refine_reduces_deviation_and_stays_in_range():
    tc, true, cloud, start, pose0 = _offset_table(3000, 2)
    ref = refine_fit(cloud, "Table_3", tc.lows, tc.highs, standin_evaluate, start, pose0, max_evaluations=150)
    assert ref.improved and ref.mean_after < 0.5 * ref.mean_before
    assert ref.n_evaluations <= 152
    assert np.all(ref.params >= tc.lows) and np.all(ref.params <= tc.highs)
    # Observable parameters move towards the truth.
    assert np.abs(ref.params - true)[[0, 2]].max() < np.abs(start - true)[[0, 2]].max()


def test_refine_leaves_fixed_parameters_at_the_start():
    tc, true, cloud, start, pose0 = _offset_table(3000, 2)
    ref = refine_fit(cloud, "Table_3", tc.lows, tc.highs, standin_evaluate, start, pose0, max_evaluations=150,
                     fixed=[1, 3])
    assert ref.improved
    assert ref.params[1] == start[1] and ref.params[3] == start[3]
    # ... while the free ones still move towards the truth
    assert np.abs(ref.params - true)[[0, 2]].max() < np.abs(start - true)[[0, 2]].max()


def test_refine_with_the_callers_start_deviation_is_the_same_and_returns_its_mesh():
    tc, _, cloud, start, pose0 = _offset_table(2000, 4)
    own = refine_fit(cloud, "Table_3", tc.lows, tc.highs, standin_evaluate, start, pose0, max_evaluations=60)
    V0, F0 = standin_evaluate("Table_3", start)
    given = refine_fit(cloud, "Table_3", tc.lows, tc.highs, standin_evaluate, start, pose0, max_evaluations=60,
                       mean_before=float(MeshDistance(V0, F0)(to_template(cloud, pose0)).mean()))
    assert given.improved and own.improved
    assert np.array_equal(given.params, own.params) and given.pose == own.pose
    assert given.mean_before == pytest.approx(own.mean_before) and given.mean_after == own.mean_after
    V1, F1 = standin_evaluate("Table_3", given.params)
    assert np.array_equal(given.V, V1) and np.array_equal(given.F, F1)
    assert given.mean_after == pytest.approx(float(MeshDistance(V1, F1)(to_template(cloud, given.pose)).mean()))


def test_refine_keeps_a_perfect_start():
    tc = load_registry().get("Table_3")
    true = np.array([0.9, 0.5, 0.72, 0.08])
    V, F = standin_evaluate("Table_3", true)
    cloud = scan_mesh(V, F, (0.0, 0.0, 0.0), n_per_m2=2000, noise=0.0, seed=2)
    ref = refine_fit(cloud, "Table_3", tc.lows, tc.highs, standin_evaluate, true, (0.0, 0.0, 0.0),
                     max_evaluations=40)
    assert ref.mean_after <= ref.mean_before < 1e-4


def test_deviation_colors_ramp():
    c = deviation_colors(np.array([0.0, 0.05, 0.1, 1.0, np.nan]), vmax=0.1)
    assert c.dtype == np.float32 and c.shape == (5, 3)
    assert np.allclose(c[0], [0, 0, 1]) and np.allclose(c[2], [1, 0, 0]) and np.allclose(c[3], [1, 0, 0])
    assert np.allclose(c[1], [0, 1, 0])
    assert np.allclose(c[4], [0.5, 0.5, 0.5])
    with pytest.raises(ScanToCADError):
        deviation_colors(np.zeros(3), 0.0)


def test_refine_evaluates_the_template_only_when_parameters_change():
    tc = load_registry().get("Table_3")
    true = np.array([0.9, 0.5, 0.72, 0.08])
    V, F = standin_evaluate("Table_3", true)
    cloud = scan_mesh(V, F, (0.2, 0.5, 0.3), n_per_m2=2000, seed=3)
    calls = []

    def counting(name, params):
        calls.append(np.array(params))
        return standin_evaluate(name, params)

    ref = refine_fit(cloud, "Table_3", tc.lows, tc.highs, counting, np.array([0.8, 0.56, 0.68, 0.06]),
                     (0.23, 0.53, 0.28), max_evaluations=60)
    # the 3 pose columns of each finite-difference Jacobian reuse the mesh
    assert len(calls) < ref.n_evaluations - 10
    # ... also of the point the Jacobian is taken at, evaluated before its k parameter
    # columns: no parameters are evaluated twice, except by the before/after deviations
    assert len(calls) - len({c.tobytes() for c in calls}) <= 2
    assert ref.improved


def test_footprint_cloud_is_the_base_under_the_turret_not_the_clutter_by_the_arm():
    # Voxels of a levelled scan: a 0.42 m base plate (top at 5 cm) turned by 30 deg, a
    # turret on it, an arm reaching out and down towards a crate whose low rim lies
    # 0.35 m beyond the plate. The crate's low voxels are within footprint_reach of
    # the arm's end; the outline must still be the plate's alone.
    from scan_to_cad.addon.reconstruct import ReconstructSettings, _footprint_clouds, footprint_rect

    s = ReconstructSettings()
    v = s.voxel_size
    yaw = math.radians(30.0)
    g = np.arange(-0.21, 0.21 + 1e-9, v)
    gx, gy = np.meshgrid(g, g)
    c, sn = math.cos(yaw), math.sin(yaw)
    plate = np.column_stack([c * gx.ravel() - sn * gy.ravel(), sn * gx.ravel() + c * gy.ravel(),
                             np.full(gx.size, 0.05)])
    h = np.arange(0.06, 0.30, v)
    a = np.linspace(0, 2 * math.pi, 40, endpoint=False)
    turret = np.array([(0.13 * math.cos(t), 0.13 * math.sin(t), z) for z in h for t in a])
    s_arm = np.linspace(0, 1, 60)
    arm = np.column_stack([0.1 + 0.7 * s_arm, np.zeros(60), 0.45 - 0.3 * s_arm])
    cx, cy = np.meshgrid(np.arange(0.0, 0.4, v), np.arange(-0.15, 0.15, v))
    crate = np.column_stack([0.9 + cx.ravel(), cy.ravel(), np.full(cx.size, 0.06)])
    lev = np.concatenate([plate, turret, arm, crate])
    n_p, n_t, n_a = len(plate), len(turret), len(arm)
    cluster = np.arange(n_p, n_p + n_t + n_a)        # what DBSCAN kept above the floor band
    keep = np.ones(len(lev), dtype=bool)
    band = np.full(len(lev), 0.08)
    sigma = np.full(len(lev), 0.003)
    (out,) = _footprint_clouds(lev, keep, band, sigma, [cluster], s)
    assert len(out) >= n_p and np.linalg.norm(out[:, :2], axis=1).max() < 0.31  # no crate voxel
    got, centre, _ = footprint_rect(out, band=s.footprint_band)
    assert yaw_error_deg(got, yaw, 4) < 1.0 and np.hypot(*centre[:2]) < 0.02


def test_frame_sizes_and_footprint_match():
    from scan_to_cad.addon.reconstruct import footprint_matches, frame_hints

    V, F = _plate_and_arm()
    cloud = scan_mesh(V, F, (0.4, 0.0, 0.0), seed=5)
    hints = frame_hints(cloud, band=0.06)
    low = V[V[:, 2] <= 0.06]
    plate = low[:, :2].max(0) - low[:, :2].min(0)
    for h in hints:  # each quarter-turned frame carries the footprint's sides in its own axes
        assert sorted([h.size_x, h.size_y]) == pytest.approx(sorted(plate), abs=0.03)
        assert footprint_matches(h, V, 0.06, 0.5)
    rng = np.random.default_rng(1)

    def block(dx, dy):
        return rng.uniform([-dx / 2, -dy / 2, 0.0], [dx / 2, dy / 2, 0.9], (3000, 3))

    # The base seen edge-on (only its front side, a 0.42 m strip) may still be it ...
    assert any(footprint_matches(h, V, 0.06, 0.5) for h in frame_hints(block(0.42, 0.03), band=0.06))
    # ... a short sliver, a wide box or a long bench are not.
    for dx, dy in ((0.04, 0.2), (0.9, 0.7), (1.4, 0.4)):
        assert not any(footprint_matches(h, V, 0.06, 0.5) for h in frame_hints(block(dx, dy), band=0.06))


@pytest.mark.parametrize("yaw", [-0.01, 0.0, 0.3, 1.5615, 2.0])
def test_frame_sides_follow_the_frame(yaw):
    # A 0.6 x 0.3 m rectangle turned by `yaw`: the frame turned the same way carries its
    # 0.6 m side along x, whichever quarter the footprint's own yaw (in [0, 90) deg) took.
    from scan_to_cad.addon.reconstruct import frame_hints

    rng = np.random.default_rng(4)
    local = rng.uniform([-0.3, -0.15, 0.0], [0.3, 0.15, 0.05], (4000, 3))
    c, s = math.cos(yaw), math.sin(yaw)
    pts = local @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
    h = min(frame_hints(pts, band=0.06), key=lambda f: yaw_error_deg(f.yaw, yaw, 1))
    assert yaw_error_deg(h.yaw, yaw, 1) < 1.0
    assert h.size_x == pytest.approx(0.6, abs=0.03) and h.size_y == pytest.approx(0.3, abs=0.03)


def test_frames_unlike_the_template_base_are_not_run_through_the_network():
    from scan_to_cad.addon.reconstruct import base_size, footprint_matches, frame_hints, identify_all

    V, F = _plate_and_arm()
    seen = []

    class FrameBound:  # a one-class model trained in its template's frame, like the robot's
        settings = {"canonical_yaw": False}

        def predict(self, clouds, variants=1):
            seen.append(len(clouds))
            return [("Robot", 1.0) for _ in clouds]

    rng = np.random.default_rng(2)
    plate = scan_mesh(V, F, (0.4, 0.0, 0.0), seed=5)
    bench = rng.uniform([-0.7, -0.2, 0.0], [0.7, 0.2, 0.45], (3000, 3))
    base = base_size(V, 0.06)
    for h in frame_hints(plate, 0.06) + frame_hints(bench, 0.06):  # given base == measured on V
        assert footprint_matches(h, None, 0.06, 0.5, base=base) == footprint_matches(h, V, 0.06, 0.5)

    def ok(name, frame):
        return footprint_matches(frame, None, 0.06, 0.5, base=base)

    out = identify_all([plate, bench], {"robot": FrameBound()}, "auto", 0.06, frame_ok=ok)
    n_plate = sum(ok("robot", h) for h in frame_hints(plate, 0.06))
    assert n_plate >= 1 and seen == [n_plate + 1]  # the bench keeps one frame, for its report
    assert len(out[0]) == n_plate and len(out[1]) == 1
    assert not ok("robot", out[1][0][2])
    seen.clear()
    out = identify_all([plate, bench], {"robot": FrameBound()}, "auto", 0.06)
    assert seen == [8] and [len(o) for o in out] == [4, 4]


def test_refine_gives_up_on_a_fit_that_will_not_be_kept():
    tc, true, cloud, start, pose0 = _offset_table(2000, 4)
    far = (pose0[0], pose0[1] + 0.6, pose0[2])  # the template 60 cm beside its points
    lost = refine_fit(cloud, "Table_3", tc.lows, tc.highs, standin_evaluate, start, far, max_evaluations=60,
                      give_up=[(8, 0.5), (12, 0.9)])
    assert lost.gave_up and lost.n_evaluations <= 8 + 2  # + the deviations before and after
    # Without the checks the same search spends its budget.
    spent = refine_fit(cloud, "Table_3", tc.lows, tc.highs, standin_evaluate, start, far, max_evaluations=60)
    assert not spent.gave_up and spent.n_evaluations > 30
    # A start near the truth passes the same checks and refines as without them.
    near = refine_fit(cloud, "Table_3", tc.lows, tc.highs, standin_evaluate, start, pose0, max_evaluations=60,
                      give_up=[(8, 0.5), (12, 0.9)])
    plain = refine_fit(cloud, "Table_3", tc.lows, tc.highs, standin_evaluate, start, pose0, max_evaluations=60)
    assert not near.gave_up and near.improved
    assert np.array_equal(near.params, plain.params) and near.pose == plain.pose


def test_refine_stops_where_its_objective_levels_off():
    """refine_fit(..., plateau=(j, tol)): the search ends once the best objective improved by
    less than tol over j Jacobians' worth of evaluations, with a fit close to the full
    budget's and fewer evaluations; not a give-up (the fit is kept)."""
    tc, true, cloud, start, pose0 = _offset_table(3000, 2)
    full = refine_fit(cloud, "Table_3", tc.lows, tc.highs, standin_evaluate, start, pose0, max_evaluations=150)
    flat = refine_fit(cloud, "Table_3", tc.lows, tc.highs, standin_evaluate, start, pose0, max_evaluations=150,
                      plateau=(2, 0.003))
    assert flat.improved and not flat.gave_up
    assert flat.n_evaluations < full.n_evaluations
    assert flat.mean_after <= 1.1 * full.mean_after
    # A tolerance of 0 stops only where nothing improved at all over the window.
    none = refine_fit(cloud, "Table_3", tc.lows, tc.highs, standin_evaluate, start, pose0, max_evaluations=150,
                      plateau=(2, 0.0))
    assert flat.n_evaluations <= none.n_evaluations <= full.n_evaluations


def test_refine_with_the_linearised_jacobian_fits_as_closely():
    """held_jacobian=True (ReconstructSettings.refine_linearised): the Jacobian's columns from the
    distances linearised about the closest points, no distance query per column; the same
    budget, a fit as close and the observable parameters moved towards the truth."""
    tc, true, cloud, start, pose0 = _offset_table(3000, 2)
    fd = refine_fit(cloud, "Table_3", tc.lows, tc.highs, standin_evaluate, start, pose0, max_evaluations=150)
    held = refine_fit(cloud, "Table_3", tc.lows, tc.highs, standin_evaluate, start, pose0, max_evaluations=150,
                      held_jacobian=True)
    assert held.improved and held.mean_after <= 1.1 * fd.mean_after
    assert held.n_evaluations <= 152
    assert np.all(held.params >= tc.lows) and np.all(held.params <= tc.highs)
    assert np.abs(held.params - true)[[0, 2]].max() < np.abs(start - true)[[0, 2]].max()
    # the budget and its checks count each column as an evaluation, as the differences do
    far = (pose0[0], pose0[1] + 0.6, pose0[2])
    lost = refine_fit(cloud, "Table_3", tc.lows, tc.highs, standin_evaluate, start, far, max_evaluations=60,
                      give_up=[(8, 0.5), (12, 0.9)], held_jacobian=True)
    assert lost.gave_up and lost.n_evaluations <= 8 + 2
