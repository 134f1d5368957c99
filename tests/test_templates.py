"""Templates: registry and .blend agree, parameters do what their names say, every
random parameter set gives a valid, connected piece, the committed .blend files are current."""
from __future__ import annotations

import math
import os
import subprocess
import sys

import bpy
import numpy as np
import open3d as o3d
import pytest

from scan_to_cad.addon.registry import load_registry
from scan_to_cad.operators import templates as T

REG = load_registry()
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CLASSES = [c.name for c in REG.classes]


@pytest.fixture(autouse=True)
def _fresh_scene():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    yield


@pytest.fixture
def ev():
    e = T.Evaluator()
    yield e
    e.close()


def _params(cls, **overrides):
    d = cls.as_dict(cls.defaults)
    d.update(overrides)
    return d


def _inputs(ng):
    return [i for i in ng.interface.items_tree if i.item_type == "SOCKET" and i.in_out == "INPUT"]


# ------------------------------------------------------------------ registry <-> .blend

@pytest.mark.parametrize("name", CLASSES)
def test_registry_and_blend_agree(name):
    cls = REG.get(name)
    ng = T.load_node_group(name)
    items = _inputs(ng)
    assert [i.name for i in items] == cls.param_names
    for item, p in zip(items, cls.params):
        conv = math.radians if p.kind == "angle" else float
        assert item.subtype == ("ANGLE" if p.kind == "angle" else "DISTANCE")
        assert item.default_value == pytest.approx(conv(p.default), rel=1e-6)
        assert item.min_value == pytest.approx(conv(p.min), rel=1e-6)
        assert item.max_value == pytest.approx(conv(p.max), rel=1e-6)
    assert ng.asset_data is not None, "template must be an asset for the Asset Browser"


def test_every_blend_group_is_in_the_registry():
    for blend in {c.blend for c in REG.classes}:
        path = os.path.join(os.path.dirname(REG.path), blend)
        with bpy.data.libraries.load(path) as (src, _dst):
            groups = list(src.node_groups)
        assert sorted(groups) == sorted(c.node_group for c in REG.classes if c.blend == blend)


def test_loading_twice_makes_no_duplicates():
    a = T.load_node_group("Chair_1")
    b = T.load_node_group("Chair_1")
    coll = bpy.data.collections.new("c")
    bpy.context.scene.collection.children.link(coll)
    T.instantiate("Chair_1", {}, coll)
    T.instantiate("Chair_1", {}, coll)
    assert a == b
    assert [g.name for g in bpy.data.node_groups if g.name.startswith("S2C_Chair_1")] == ["S2C_Chair_1"]


def test_instantiate_sets_inputs_and_units():
    coll = bpy.data.collections.new("fit")
    bpy.context.scene.collection.children.link(coll)
    obj = T.instantiate("Chair_3", {"leg_high": 0.47, "back_leg_angle": 15.0}, coll, name="c3")
    assert obj.name in coll.objects
    got = T.read_modifier_params(obj, "Chair_3")
    assert got["leg_high"] == pytest.approx(0.47)
    assert got["back_leg_angle"] == pytest.approx(15.0)
    dg = bpy.context.evaluated_depsgraph_get()
    mesh = obj.evaluated_get(dg).to_mesh()
    z = max(v.co.z for v in mesh.vertices)
    total = REG.get("Chair_3").as_dict({})["total_high"]
    assert z == pytest.approx(total, abs=0.006)  # the raked post's top edge rises by its tilt
    obj.evaluated_get(dg).to_mesh_clear()


def test_evaluate_leaves_nothing_behind():
    before = (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.scenes))
    V, F = T.evaluate("Table_3", {})
    assert len(V) > 0 and len(F) > 0
    assert (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.scenes)) == before


def test_committed_blends_are_up_to_date(tmp_path):
    """Rebuild from code into a temp folder and compare every group's tree and mesh."""
    subprocess.run([sys.executable, "-m", "tools.build_templates", "--out", str(tmp_path)],
                   cwd=ROOT, check=True, capture_output=True)
    bpy.ops.wm.read_factory_settings(use_empty=True)

    def signature(path, group):
        with bpy.data.libraries.load(path) as (src, dst):
            dst.node_groups = [group]
        ng = dst.node_groups[0]
        nodes = sorted((n.bl_idname, tuple(sorted(
            (s.identifier, repr(tuple(s.default_value) if hasattr(s.default_value, "__len__") else s.default_value))
            for s in n.inputs if hasattr(s, "default_value") and not s.is_linked
            and not isinstance(getattr(s, "default_value", None), bpy.types.ID))),
            getattr(n, "operation", "")) for n in ng.nodes)
        links = len(ng.links)
        iface = [(i.name, i.default_value, i.min_value, i.max_value) for i in _inputs(ng)]
        bpy.data.node_groups.remove(ng)
        return nodes, links, iface

    for cls in REG.classes:
        committed = signature(os.path.join(os.path.dirname(REG.path), cls.blend), cls.node_group)
        rebuilt = signature(os.path.join(str(tmp_path), cls.blend), cls.node_group)
        assert committed == rebuilt, f"templates_blend/{cls.blend} is out of date for {cls.name}: " \
                                     "run `.venv/bin/python -m tools.build_templates`"


# ------------------------------------------------------------------ parameters mean what they say

def _extent(V, axis):
    return V[:, axis].max() - V[:, axis].min()


# (class, param, measurement(V) that must equal expected(value) within tol)
SEMANTICS = [
    ("Chair_1", "p_seat", lambda V: _extent(V[V[:, 2] > 0.3], 0), lambda v: v, 0.002),
    ("Chair_1", "leg_high", lambda V: V[V[:, 1] < 0][:, 2].max(), lambda v: v, 0.002),
    ("Chair_2", "width", lambda V: _extent(V, 0), lambda v: v, 0.002),
    ("Chair_2", "seat_length", lambda V: _extent(V, 1), lambda v: v, 0.002),
    ("Chair_2", "backlegs_high", lambda V: V[:, 2].max(), lambda v: v, 0.002),
    ("Chair_2", "frontLegs_high", lambda V: V[V[:, 1] < -0.19][:, 2].max(), lambda v: v, 0.002),
    ("Chair_3", "total_high", lambda V: V[:, 2].max(), lambda v: v, 0.01),
    ("Chair_3", "width", lambda V: _extent(V, 0), lambda v: v, 0.002),
    ("Chair_3", "leg_high", lambda V: V[V[:, 1] < -0.1][:, 2].max(), lambda v: v, 0.002),
    ("Chair_4", "width_seat", lambda V: _extent(V[(V[:, 2] > 0.3) & (V[:, 1] < 0.1)], 0), lambda v: v, 0.002),
    ("Chair_4", "high", lambda V: V[V[:, 1] < 0.0][:, 2].max(), lambda v: v, 0.002),
    ("Table_1", "length", lambda V: _extent(V, 0), lambda v: v, 0.002),
    ("Table_1", "width", lambda V: _extent(V, 1), lambda v: v, 0.002),
    ("Table_1", "leg_high", lambda V: V[:, 2].max(), lambda v: v + 0.03, 0.002),
    ("Table_2", "upLength", lambda V: _extent(V, 0), lambda v: v, 0.002),
    ("Table_2", "legHigh", lambda V: V[:, 2].max(), lambda v: v + 0.04, 0.002),
    ("Table_2", "downWidth", lambda V: _extent(V[V[:, 2] < 0.04], 1), lambda v: v, 0.002),
    ("Table_3", "upLength", lambda V: _extent(V, 0), lambda v: v, 0.002),
    ("Table_3", "downLength", lambda V: _extent(V[V[:, 2] < 0.02], 0), lambda v: v, 0.002),
    ("Table_3", "legHigh", lambda V: V[:, 2].max(), lambda v: v + 0.04, 0.002),
    ("Table_3", "legDia", lambda V: _extent(V[(np.abs(V[:, 2] - 0.03) < 1e-3) & (np.linalg.norm(V[:, :2], axis=1) < 0.1)], 0),
     lambda v: v, 0.002),
    ("Table_4", "high", lambda V: V[:, 2].max(), lambda v: v, 0.002),
    ("Table_4", "dia", lambda V: _extent(V, 0), lambda v: v, 0.005),
    ("Table_4", "u_len", lambda V: _extent(V[V[:, 2] < 0.01], 0), lambda v: v, 0.002),
    ("Table_5", "length", lambda V: _extent(V, 0), lambda v: v, 0.002),
    ("Table_5", "width", lambda V: _extent(V, 1), lambda v: v, 0.002),
    ("Table_5", "high", lambda V: V[:, 2].max(), lambda v: v, 0.002),
    ("Table_6", "high", lambda V: V[:, 2].max(), lambda v: v, 0.002),
    ("Table_6", "dia", lambda V: _extent(V, 0), lambda v: v, 0.005),
]


@pytest.mark.parametrize("name,param,measure,expected,tol", SEMANTICS,
                         ids=[f"{s[0]}.{s[1]}" for s in SEMANTICS])
def test_parameter_semantics(ev, name, param, measure, expected, tol):
    cls = REG.get(name)
    p = cls.params[cls.param_names.index(param)]
    for value in np.linspace(p.min, p.max, 4):
        V, _ = ev(name, _params(cls, **{param: value}))
        assert measure(V) == pytest.approx(expected(value), abs=tol), f"{name}.{param}={value}"


@pytest.mark.parametrize("name", CLASSES)
def test_every_parameter_changes_the_mesh(ev, name):
    cls = REG.get(name)
    V0, F0 = ev(name, cls.defaults)
    for p in cls.params:
        for value in (p.min, p.max):
            V, F = ev(name, _params(cls, **{p.name: value}))
            if value == p.default:
                continue
            changed = V.shape != V0.shape or np.abs(V - V0).max() > 1e-3
            assert changed, f"{name}.{p.name}={value} does not change the mesh"


def test_specific_shape_semantics(ev):
    # leg_radius_1 is the top radius, leg_radius_2 the foot radius of Table_1's tapered legs
    cls = REG.get("Table_1")
    V, _ = ev("Table_1", _params(cls, leg_radius_2=0.012))
    feet = V[V[:, 2] < 1e-4]
    leg = feet[(feet[:, 0] > 0) & (feet[:, 1] > 0)]
    assert _extent(leg, 0) == pytest.approx(0.024, abs=0.002)
    # back_leg_angle rakes Chair_3's back: the top moves backwards (+Y) with the angle
    c3 = REG.get("Chair_3")
    tops = [ev("Chair_3", _params(c3, back_leg_angle=a))[0][:, 1].max() for a in (0.0, 10.0, 20.0)]
    assert tops[0] < tops[1] < tops[2]
    # leg_angle splays Table_6's feet outwards
    c6 = REG.get("Table_6")
    feet_r = []
    for a in (5.0, 20.0):
        V, _ = ev("Table_6", _params(c6, leg_angle=a, dia=0.6))
        low = V[V[:, 2] < 0.05]
        feet_r.append(np.linalg.norm(low[:, :2], axis=1).max())
    assert feet_r[1] > feet_r[0] + 0.1
    # fillet_seat rounds the seat corners of Chair_4: the corner is cut back
    c4 = REG.get("Chair_4")
    def corner(f):
        V, _ = ev("Chair_4", _params(c4, fillet_seat=f))
        seat = V[(V[:, 2] > 0.35) & (V[:, 1] < 0.2) & (V[:, 1] > -0.3)]
        return np.abs(seat[:, 0] + seat[:, 1]).max()
    assert corner(0.08) < corner(0.01) - 0.02


def _end_point(V):
    """Robot tool end: the vertex farthest from the base along the arm."""
    return V[np.argmax(np.linalg.norm(V - np.array([0, 0, 0.36]), axis=1))]


@pytest.mark.parametrize("angle", ["A1", "A2", "A3", "A4"])
def test_robot_angles_move_the_arm(ev, angle):
    cls = REG.get("Robot")
    ends = []
    for v in (10.0, 50.0, 80.0):
        V, _ = ev("Robot", _params(cls, **{angle: v}))
        ends.append(_end_point(V))
    moved = np.linalg.norm(ends[1] - ends[0]), np.linalg.norm(ends[2] - ends[1])
    assert min(moved) > 0.02, f"{angle}: end point moved only {moved}"
    if angle == "A1":  # turret yaw: the end point turns about Z at constant radius and height
        r = [np.linalg.norm(e[:2]) for e in ends]
        assert np.ptp(r) < 0.01 and np.ptp([e[2] for e in ends]) < 0.01


# ------------------------------------------------------------------ validity over the ranges

def _islands(F, n):
    parent = np.arange(n)

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i
    for a, b, c in F:
        ra, rb, rc = find(a), find(b), find(c)
        parent[rb] = ra
        parent[find(rc)] = ra
    roots = np.array([find(i) for i in range(n)])
    return roots


def _connected_parts(V, F, tol=0.002) -> bool:
    """Parts (mesh islands) must touch: union islands whose vertices come within tol of
    another island's surface or lie inside it."""
    roots = _islands(F, len(V))
    ids = np.unique(roots)
    if len(ids) == 1:
        return True
    face_root = roots[F[:, 0]]
    index = {r: i for i, r in enumerate(ids)}
    group = np.arange(len(ids))

    def find(i):
        while group[i] != i:
            i = group[i]
        return i
    for r in ids:
        tris = F[face_root == r]
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(tris.astype(np.uint32)))
        others = roots != r
        q = o3d.core.Tensor(V[others].astype(np.float32))
        d = scene.compute_distance(q).numpy()
        occ = scene.compute_occupancy(q).numpy() > 0.5
        touching = np.unique(roots[others][(d < tol) | occ])
        for t in touching:
            a, b = find(index[r]), find(index[t])
            group[a] = b
    return len({find(i) for i in range(len(ids))}) == 1


@pytest.mark.parametrize("name", CLASSES)
def test_random_parameter_sets_are_valid(ev, name):
    cls = REG.get(name)
    rng = np.random.default_rng(1234)
    for i in range(200):
        params = cls.sample(rng)
        V, F = ev(name, params)
        assert len(V) > 0 and len(F) > 0
        assert np.isfinite(V).all()
        assert V[:, 2].min() > -0.006, f"{name} sinks below the floor: {cls.as_dict(params)}"
        area = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
        assert (area > 1e-10).all(), f"{name}: degenerate faces for {cls.as_dict(params)}"
        if i < 25:
            assert _connected_parts(V, F), f"{name}: parts do not touch for {cls.as_dict(params)}"


# ------------------------------------------------------------------ the refinement's held Jacobian

@pytest.mark.parametrize("name", CLASSES)
def test_held_distances_follow_the_node_group(ev, name):
    """The refinement's Jacobian columns (fitting._held_distances: the distances linearised
    about each point's closest point on the mesh and each mesh sample's nearest scan point)
    against the node group's own meshes, over random parameter sets of the class: exact where
    the links were taken, and as the true distances one step away to second order (far closer
    to them than the first-order change itself)."""
    from scipy.spatial import cKDTree

    from scan_to_cad.addon.fitting import (MeshDistance, _closest_links, _coverage_distances, _held_distances,
                                           _same_vertices, pose_matrix, sample_surface, surface_recipe, to_template, triangle_areas)

    cls = REG.get(name)
    rng = np.random.default_rng(28)
    span = cls.highs - cls.lows
    pose, cap = (0.4, 0.3, -0.2), 0.05
    gaps, moves = [], []
    for _ in range(4):
        params = cls.sample(rng)
        V, F = ev(name, params)
        # A scan of a nearby parameter set, posed: points off the mesh by millimetres to centimetres.
        near = np.clip(params + rng.normal(0, 0.03, len(span)) * span, cls.lows, cls.highs)
        Vs, Fs = ev(name, near)
        pts_t, _ = sample_surface(Vs, Fs, 1500, seed=int(rng.integers(1 << 30)))
        lev = pose_matrix(*pose)
        pts = pts_t @ lev[:3, :3].T + lev[:3, 3]
        tree = cKDTree(pts)
        area = triangle_areas(V, F)
        tri, bary = surface_recipe(V, F, 800, seed=3)
        recipe = {"n_faces": len(F), "tri": tri, "bary": bary, "area0": np.maximum(area[tri], 1e-12)}
        mesh = {"V": V, "F": F, "dist": MeshDistance(V, F), "area": area}
        link = _closest_links(mesh, pose, pts, recipe, tree, cap)
        d_scan, d_mesh = _held_distances(V, F, area, pose, pts, link, recipe, cap)
        exact = MeshDistance(V, F)(to_template(pts, pose))
        assert np.allclose(d_scan, exact, atol=2e-5)
        assert np.allclose(d_mesh, _coverage_distances(V, F, area, pose, dict(recipe), tree, 800, 3, cap), atol=2e-5)
        for j in range(len(span)):
            step = params.copy()
            step[j] = params[j] + (0.002 if params[j] + 0.002 * span[j] <= cls.highs[j] else -0.002) * span[j]
            Vj, Fj = ev(name, step)
            if not _same_vertices(Vj, Fj, V, F):
                continue  # another topology: the refinement measures that column exactly
            # (the same vertices; Blender may split a quad along its other diagonal: F's triangles)
            held, _ = _held_distances(Vj, F, triangle_areas(Vj, F), pose, pts, link, recipe, cap)
            true = MeshDistance(Vj, Fj)(to_template(pts, pose))
            gaps.append(float(np.mean(np.abs(held - true))))
            moves.append(float(np.mean(np.abs(true - exact))))
    # the held distances' error is second order in the step: far below the first-order change
    assert gaps and float(np.mean(gaps)) <= 0.1 * float(np.mean(moves)) + 2e-5, (np.mean(gaps), np.mean(moves))
