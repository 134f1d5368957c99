"""addon.variation: varied furniture and non-furniture meshes for training data (no bpy here:
the templates come from a stand-in mesh where a test needs one, the real templates in
test_gate.py)."""
from __future__ import annotations

import numpy as np
import pytest

from scan_to_cad.addon import variation as va


def _chair():
    """A four-legged stand-in chair: legs, a seat at 0.45 m, a back towards +y."""
    parts = [va._box([x - 0.02, y - 0.02, 0.0], [x + 0.02, y + 0.02, 0.43])
             for x in (-0.2, 0.2) for y in (-0.2, 0.2)]
    parts.append(va._box([-0.22, -0.22, 0.43], [0.22, 0.22, 0.45]))
    parts.append(va._box([-0.22, 0.18, 0.45], [0.22, 0.22, 0.9]))
    return va._merge(parts)


def test_seat_height_finds_the_seat():
    V, F = _chair()
    assert va.seat_height(V, F) == pytest.approx(0.45, abs=0.011)
    assert va.seat_height(V, F, lo=0.6, hi=0.65) is None


@pytest.mark.parametrize("seed", range(6))
def test_varied_chair_keeps_the_chair_and_adds_parts(seed):
    V, F = _chair()
    V2, F2 = va.vary_chair(V, F, np.random.default_rng(seed))
    assert len(F2) > len(F) and np.isfinite(V2).all()
    assert V2[:, 2].min() == pytest.approx(0.0, abs=1e-9)  # still stands on the floor
    assert F2.max() < len(V2) and F2.min() >= 0
    ext, ext2 = np.ptp(V, axis=0), np.ptp(V2, axis=0)
    assert (ext2 >= ext - 1e-9).all() and (ext2 < ext + 0.5).all()


@pytest.mark.parametrize("shape", va.OTHER_SHAPES)
def test_other_shapes_stand_on_the_floor(shape):
    V, F = va.other_shape(shape, np.random.default_rng(3))
    assert np.isfinite(V).all() and F.max() < len(V)
    assert V[:, 2].min() == pytest.approx(0.0, abs=1e-6)
    assert 0.2 < V[:, 2].max() < 2.0
    assert np.abs(V[:, :2]).max() < 1.0


def test_varied_evaluate_is_a_function_of_its_call():
    calls = []

    def evaluate(name, params):
        calls.append(name)
        return _chair()

    groups = {"Chair_1": "chairs", "Robot": "robot"}
    ve = va.VariedEvaluate(evaluate, groups, seed=5)
    kinds = []
    for k in range(60):
        p = np.array([0.1 * k, 0.2])
        a, b = ve("Chair_1", p), ve("Chair_1", p)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
        kinds.append(ve.kind_of("Chair_1", p))
        if kinds[-1] == "template":
            assert np.array_equal(a[0], _chair()[0])
        elif kinds[-1] == "varied":
            assert len(a[1]) > len(_chair()[1])
    assert set(kinds) == set(va.KINDS)  # 60 draws at 0.25 / 0.35 / 0.4 give all three
    assert va.VariedEvaluate(evaluate, groups, seed=6).kind_of("Chair_1", np.array([0.0, 0.2])) in va.KINDS
    # Other groups (the robot) are never replaced.
    assert all(ve.kind_of("Robot", np.array([float(k)])) == "template" for k in range(30))


@pytest.mark.parametrize("sofa", [False, True])
def test_upholstered_chairs_stand_on_the_floor_with_a_seat_below_the_back(sofa):
    for seed in range(5):
        V, F = va.upholstered_chair(np.random.default_rng(seed), sofa=sofa)
        assert np.isfinite(V).all() and F.max() < len(V) and V[:, 2].min() == pytest.approx(0.0)
        zs = va.seat_height(V, F)
        assert zs is not None and 0.3 < zs < V[:, 2].max() - 0.2
        width = np.ptp(V[:, 0])
        assert (1.3 < width < 2.3) if sofa else (0.6 < width < 1.05)


def _table():
    """A four-legged stand-in table: legs, a top at 0.75 m, a rail between the front legs."""
    parts = [va._box([x - 0.03, y - 0.03, 0.0], [x + 0.03, y + 0.03, 0.72])
             for x in (-0.7, 0.7) for y in (-0.35, 0.35)]
    parts.append(va._box([-0.75, -0.4, 0.72], [0.75, 0.4, 0.75]))
    parts.append(va._box([-0.67, -0.37, 0.2], [0.67, -0.33, 0.24]))
    return va._merge(parts)


def _railed_chair():
    """The stand-in chair with a side rail between its left legs."""
    return va._merge([_chair(), va._box([-0.21, -0.18, 0.15], [-0.19, 0.18, 0.18])])


def test_parts_of_finds_the_connected_parts():
    V, F = _chair()
    parts = va.parts_of(V, F)
    assert len(parts) == 6 and sorted(len(p) for p in parts) == [12] * 6
    assert np.array_equal(np.sort(np.concatenate(parts)), np.arange(len(F)))


@pytest.mark.parametrize("group, make", [("chairs", _railed_chair), ("tables", _table)])
def test_vary_piece_keeps_the_piece_and_is_seeded(group, make):
    V, F = make()
    seen = set()
    for seed in range(40):
        V2, F2, applied = va.vary_piece(V, F, group, np.random.default_rng(seed))
        again = va.vary_piece(V, F, group, np.random.default_rng(seed))
        assert np.array_equal(V2, again[0]) and np.array_equal(F2, again[1]) and applied == again[2]
        assert applied and set(applied) <= set(va.CHAIR_CHANGES if group == "chairs" else va.TABLE_CHANGES)
        assert np.isfinite(V2).all() and F2.min() >= 0 and F2.max() < len(V2)
        assert V2[:, 2].min() == pytest.approx(0.0, abs=1e-9)  # stands on the floor
        lo, hi = V2.min(0), V2.max(0)
        # the same footprint give or take arms and a swivel base; above it, things on the top
        assert (lo[:2] > V.min(0)[:2] - 0.2).all() and (hi[:2] < V.max(0)[:2] + 0.2).all()
        assert V.max(0)[2] - 0.05 < hi[2] < V.max(0)[2] + 0.5
        seen.update(applied)
        if "missing_rail" in applied and group == "tables":
            assert not ((V2[:, 2] > 0.19) & (V2[:, 2] < 0.25) & (V2[:, 1] < -0.32)
                        & (np.abs(V2[:, 0]) < 0.6)).any()  # the front rail is gone
    changes = va.CHAIR_CHANGES if group == "chairs" else va.TABLE_CHANGES
    assert seen == set(changes), set(changes) - seen  # 40 seeds reach every change


def test_swivel_base_replaces_the_legs_with_five_castors():
    V, F = _chair()
    for seed in range(200):
        rng = np.random.default_rng(seed)
        V2, F2, applied = va.vary_piece(V, F, "chairs", rng)
        if applied == ["swivel_base"]:
            break
    else:
        pytest.fail("no seed gave the swivel base alone")
    low = V2[V2[:, 2] < 0.061]
    r = np.hypot(low[:, 0], low[:, 1])
    assert r.max() == pytest.approx(0.3, abs=0.08)  # the castors' ring
    legs_left = V2[(V2[:, 2] > 0.1) & (V2[:, 2] < 0.38) & (np.hypot(V2[:, 0], V2[:, 1]) > 0.1)]
    assert len(legs_left) == 0  # only the column stands between the base and the seat


@pytest.mark.parametrize("name", sorted(va.GATE_PIECES))
def test_gate_pieces_are_seeded_and_of_their_size(name):
    """Stools, low tables and boxy armchairs (the gate's training, beyond the templates): a pure
    function of the seed, on z = 0, centred, and of the sizes the shape promises."""
    heights = {"stool": (0.42, 0.55), "bar_stool": (0.6, 0.8), "step_stool": (0.3, 0.45),
               "boxy_armchair": (0.62, 0.9), "coffee_table": (0.3, 0.45), "side_table": (0.45, 0.7)}[name]
    widths = {"stool": (0.2, 0.6), "bar_stool": (0.2, 0.7), "step_stool": (0.2, 0.5), "boxy_armchair": (0.6, 0.95),
              "coffee_table": (0.6, 1.4), "side_table": (0.35, 0.6)}[name]
    shapes = set()
    for seed in range(25):
        V, F = va.gate_piece(name, np.random.default_rng(seed))
        V2, F2 = va.gate_piece(name, np.random.default_rng(seed))
        assert np.array_equal(V, V2) and np.array_equal(F, F2)
        assert np.isfinite(V).all() and F.min() >= 0 and F.max() < len(V)
        assert V[:, 2].min() == pytest.approx(0.0, abs=1e-9)
        lo, hi = V.min(0), V.max(0)
        assert heights[0] - 1e-6 <= hi[2] <= heights[1] + 1e-6, (seed, hi[2])
        assert widths[0] - 1e-6 <= (hi - lo)[:2].max() <= widths[1] + 1e-6, (seed, hi - lo)
        assert np.abs(0.5 * (lo + hi)[:2]).max() < 0.05  # centred on the origin
        shapes.add(len(F))
        tri = V[F]
        top = tri[:, :, 2].min(axis=1) > hi[2] - 0.07  # something flat to sit on or put things on
        assert top.any()
    assert len(shapes) >= 2  # the draws differ in their parts, not only in their sizes
    with pytest.raises(ValueError, match="unknown"):
        va.gate_piece("sofa_bed", np.random.default_rng(0))


def test_bar_stools_have_a_foot_ring_or_rungs_and_step_stools_a_lower_step():
    def struts_between(V, z0, z1):  # vertices of horizontal parts off the floor, under the seat
        return int(((V[:, 2] > z0) & (V[:, 2] < z1)).sum())

    rings = steps = 0
    for seed in range(30):
        V, _ = va.stool(np.random.default_rng(seed), "bar_stool")
        rings += struts_between(V, 0.2, 0.37) > 40  # more than the legs' own vertices there: a ring or rungs
        V, _ = va.stool(np.random.default_rng(seed), "step_stool")
        h = V[:, 2].max()
        lower = (V[:, 2] > 0.3 * h) & (V[:, 2] < 0.6 * h) & (V[:, 1] < V[:, 1].min() + 0.16)
        steps += int(lower.sum() >= 8 and np.ptp(V[lower, 0]) > 0.1)
    assert 10 <= rings <= 28 and 5 <= steps <= 25, (rings, steps)


def test_child_scale_shrinks_a_template_about_its_footprint():
    V, F = _chair()
    for seed in range(10):
        Vc, Fc, s = va.child_scale(V, F, np.random.default_rng(seed))
        assert va.CHILD_SCALE[0] <= s <= va.CHILD_SCALE[1] and np.array_equal(Fc, F)
        assert np.allclose(np.ptp(Vc, axis=0), s * np.ptp(V, axis=0))
        assert Vc[:, 2].min() == pytest.approx(0.0) and np.abs(Vc.min(0)[:2] + Vc.max(0)[:2]).max() < 1e-9
        assert va.seat_height(Vc, F, 0.1, 0.5) == pytest.approx(s * 0.45, abs=0.011)


def test_strut_joins_its_two_points():
    for p0, p1 in [((0, 0, 0), (0, 0, 1)), ((0, 0, 1), (0, 0, 0)), ((0.1, -0.2, 0.0), (0.3, 0.1, 0.7))]:
        V, F = va._strut(p0, p1, 0.02)
        axis = np.subtract(p1, p0) / np.linalg.norm(np.subtract(p1, p0))
        t = (V - p0) @ axis
        assert t.min() == pytest.approx(0.0, abs=1e-9) and t.max() == pytest.approx(np.linalg.norm(np.subtract(p1, p0)))
        radial = np.linalg.norm((V - p0) - np.outer(t, axis), axis=1)
        assert radial.max() == pytest.approx(0.02)
