"""The furniture gate (addon/gate.py) shipped beside onnx/furniture.onnx, and what the
reconstruction does with it: furniture that no template fits closely gets its nearest
template as an approximate fit; things that are not furniture stay unidentified."""
from __future__ import annotations

import os
import shutil

import numpy as np
import pytest

from scan_to_cad.addon import gate as gate_mod
from scan_to_cad.addon import scanner, variation
from scan_to_cad.addon.errors import ScanToCADError
from scan_to_cad.addon.inference import load_model
from scan_to_cad.addon.reconstruct import ReconstructSettings, network_clouds, reconstruct, segment
from scan_to_cad.addon.registry import load_registry

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODEL = os.path.join(ROOT, "onnx", "furniture.onnx")
pytestmark = pytest.mark.blender


@pytest.fixture
def ev():
    from scan_to_cad.operators.templates import Evaluator

    return Evaluator(load_registry())


@pytest.fixture(scope="module")
def model():
    return load_model(MODEL, load_registry())


def _on_floor(V, F):
    """The mesh on a 4 x 4 m floor (two triangles)."""
    fV = np.array([[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0]], float)
    fF = np.array([[0, 1, 2], [0, 2, 3]])
    return np.vstack([V, fV]), np.vstack([F, fF + len(V)])


def _scan(V, F, seed: int, views: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centre = 0.5 * (V.min(0) + V.max(0))
    poses = scanner.random_sensor_poses(rng, centre, views, distance=(1.5, 2.5), height=(1.0, 1.8))
    pts, _ = scanner.scan_mesh(*_on_floor(V, F), poses, "kinect", rng)
    return pts


def _armchair(ev, name: str, seed: int):
    """A chair template with armrests and a cushion (always both), as no template is."""
    reg = load_registry()
    V, F = ev(name, reg.get(name).defaults)
    rng = np.random.default_rng(seed)
    V, F = np.asarray(V, float), np.asarray(F)
    zs = variation.seat_height(V, F)
    near = V[np.abs(V[:, 2] - zs) < 0.03]
    lo, hi = near.min(0), near.max(0)
    parts = [(V, F), variation._box([lo[0], lo[1], zs], [hi[0], hi[1] - 0.05, zs + 0.08])]
    for sx in (-1, 1):
        x = hi[0] if sx > 0 else lo[0]
        parts.append(variation._box([min(x, x + sx * 0.07), lo[1], zs + 0.2], [max(x, x + sx * 0.07), hi[1], zs + 0.25]))
        parts.append(variation._box([min(x, x + sx * 0.07), lo[1], zs], [max(x, x + sx * 0.07), lo[1] + 0.05, zs + 0.2]))
    return variation._merge(parts)


def test_shipped_gate_belongs_to_the_shipped_model():
    gate = gate_mod.load_gate(MODEL)
    assert gate is not None and 0.0 < gate.threshold < 1.0
    assert gate.meta["features"] == list(gate_mod.FEATURE_NAMES)
    p = gate.probability(np.zeros((3, len(gate_mod.FEATURE_NAMES))))
    assert p.shape == (3,) and ((p >= 0) & (p <= 1)).all()
    g = gate.chair_probability(np.zeros((3, len(gate_mod.FEATURE_NAMES))))  # the group of furniture
    assert g is not None and g.shape == (3,) and ((g >= 0) & (g <= 1)).all()


def test_a_gate_beside_another_model_is_refused(tmp_path):
    other = tmp_path / "furniture.onnx"
    shutil.copy(MODEL, other)
    with open(other, "ab") as fh:
        fh.write(b"\0")
    shutil.copy(gate_mod.gate_path(MODEL), gate_mod.gate_path(str(other)))
    with pytest.raises(ScanToCADError, match="trained for another"):
        gate_mod.load_gate(str(other))


def test_gate_tells_scanned_furniture_from_other_things(ev, model):
    gate = gate_mod.load_gate(MODEL)
    groups = [c.group for c in model.classes]

    def p_furniture(V, F, seed):
        """The gate's answer on the largest cluster the pipeline's segmentation cuts."""
        seg = segment(_scan(V, F, seed))
        c, _, local = max(seg.built, key=lambda b: b[0].n_points)
        lev = seg.pts[local] @ seg.R.T + seg.t
        probs = model.predict(network_clouds(seg, [(c, _, local)], np.random.default_rng(0))[0])[0].probabilities
        X = gate_mod.cluster_features(lev, probs, groups, c.touches_floor)[0]
        return float(gate.probability(X)[0]), float(gate.chair_probability(X)[0])

    chairs = [p_furniture(*_armchair(ev, n, k), 4200 + k) for k, n in enumerate(["Chair_1", "Chair_2", "Chair_3"])]
    others = [p_furniture(*variation.other_shape(s, np.random.default_rng(k)), 4300 + k)
              for k, s in enumerate(["bin", "plant", "person", "door"])]
    assert min(p for p, _ in chairs) >= gate.threshold, chairs
    assert min(g for _, g in chairs) >= 0.5, chairs  # furniture of the chairs group
    assert max(p for p, _ in others) < gate.threshold, others


@pytest.mark.slow
def test_armchair_gets_its_nearest_chair_template(ev, model):
    V, F = _armchair(ev, "Chair_2", 7)
    pts = _scan(V, F, 4207)
    res = reconstruct(pts, {"furniture": model}, ev, ReconstructSettings())
    chairs = [o for o in res.objects if o.group == "chairs" and np.hypot(*o.position[:2]) < 0.25]
    assert len(res.objects) == 1 and len(chairs) == 1, [(o.class_name, o.fit, o.position) for o in res.objects]
    report = chairs[0].to_report_dict()
    assert report["fit"] in ("close", "approximate") and 0.0 < report["fit_share"] <= 1.0
    if chairs[0].fit == "approximate":  # the user can hide approximate fits: reported, not placed
        hidden = reconstruct(pts, {"furniture": model}, ev, ReconstructSettings(approximate_fits=False))
        assert not hidden.objects
        assert [c.reason for c in hidden.unidentified].count("approximate fit (hidden)") == 1


def test_piece_scenes_are_seeded_and_labelled(ev):
    """train_gate.piece_scene (stools, low tables, boxy armchairs, child-scale templates, and
    boxes and bins of their sizes): a pure function of the seed, its object labelled, its group
    the piece's (a stool is a chair); object_scene's draws are apart from it."""
    from scan_to_cad.training import train_gate as tg

    reg = load_registry()
    kinds = {}
    for seed in range(tg.PIECE_SEED, tg.PIECE_SEED + 12):
        pts, on_object, furniture, group, kind = tg.piece_scene(seed, ev, reg)
        again = tg.piece_scene(seed, ev, reg)
        assert np.array_equal(pts, again[0]) and np.array_equal(on_object, again[1])
        assert again[2:] == (furniture, group, kind)
        assert pts.shape == (len(on_object), 3) and 200 < int(on_object.sum()) < len(on_object)
        assert (kind == "object") == (not furniture) and (group == "") == (not furniture)
        if kind in variation.GATE_PIECES:
            assert group == variation.GATE_PIECES[kind]
        obj = pts[on_object == 1]
        assert obj[:, 2].min() > -0.05
        assert obj[:, 2].max() < (0.81 if kind == "child" else 1.0)  # child-scale: at most 0.8 x 1 m
        kinds[kind] = group
    assert len(kinds) >= 4, kinds
    assert set(kinds) <= set(tg.PIECE_KINDS) | {"object"} and set(tg.PIECE_KINDS[:-1]) == set(variation.GATE_PIECES)


def test_gate_cache_is_refused_for_another_model(tmp_path):
    from scan_to_cad.training import train_gate as tg

    other = tmp_path / "other.onnx"
    other.write_bytes(b"not the shipped model")
    tg._check_cache(str(tmp_path / "rows"), MODEL)  # stamps an empty folder
    tg._check_cache(str(tmp_path / "rows"), MODEL)  # and takes it again for the same model
    with pytest.raises(SystemExit, match="another model"):
        tg._check_cache(str(tmp_path / "rows"), str(other))


@pytest.mark.parametrize("kind, seed, path", [("bar_stool", 0, "close table fit"), ("stool", 0, "poor table fit"),
                                              ("coffee_table", 6, "poor chair fit")])
def test_a_piece_the_gate_puts_in_the_other_group_is_fitted_with_that_groups_templates(ev, model, kind, seed, path):
    """A stool fits a small table's top (closely, or poorly) and the network calls it a table;
    the gate's group says chairs: the cluster is fitted again with the chair classes only
    (Reconstruction.regroup). A coffee table lower than any table template fits a swivel
    chair poorly; the gate is sure it is a table: it gets its nearest table. Each through its
    rule alone (a group's threshold; the poor fits' switch); with the rules off it gets the
    other group or nothing."""
    V, F = variation.gate_piece(kind, np.random.default_rng(seed))
    pts = _scan(np.asarray(V, float), np.asarray(F), 5000 + seed)
    want = "tables" if path == "poor chair fit" else "chairs"
    only = {"close table fit": dict(regroup_poor_fits=False, regroup_table_probability=1.01),
            "poor table fit": dict(regroup_table_probability=1.01),
            "poor chair fit": dict(regroup_chair_probability=1.01)}[path]
    off = dict(regroup_chair_probability=1.01, regroup_table_probability=1.01, regroup_poor_fits=False)

    def fitted(**kw):
        res = reconstruct(pts, {"furniture": model}, ev, ReconstructSettings(**kw))
        return [(o.group, o.fit) for o in res.objects if np.hypot(*o.position[:2]) < 0.25]

    assert fitted(**only) == [(want, "approximate")]
    assert fitted(**off) == ([("tables", "close")] if path == "close table fit" else [])
    if path.startswith("poor"):  # the rule for poor fits is what fits it
        assert fitted(**dict(only, regroup_poor_fits=False)) == []


def test_cut_scenes_give_the_pieces_split_furniture_cuts(model):
    """train_gate.cut_scene / cut_rows: a pure function of the seed; a sofa's wide cluster cut at
    its seats gives pieces labelled furniture of the chairs group, a wide block's pieces are not."""
    from scan_to_cad.training import train_gate as tg

    sofa, block = tg.CUT_SEED + 2, tg.CUT_SEED + 1
    a, b = tg.cut_scene(sofa), tg.cut_scene(sofa)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] is True
    assert tg.cut_scene(block)[2] is False
    rows = tg.cut_rows(sofa, model, ReconstructSettings())
    assert rows["X"].shape == (len(rows["y"]), len(gate_mod.FEATURE_NAMES)) and np.isfinite(rows["X"]).all()
    assert (rows["y"] == 1).sum() >= 2 and set(rows["group"][rows["y"] == 1]) == {"chairs"}
    assert set(rows["kind"][rows["y"] == 1]) == {"cut"}
    assert not tg.cut_rows(block, model, ReconstructSettings())["y"].any()
