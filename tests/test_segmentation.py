"""Segmentation of furniture that touches (issue 27 item 3): a table and two chairs pushed
against it and against each other, 1 cm apart, are one DBSCAN cluster; cut at the table
top and the chair seats (reconstruct.clusters.furniture_pieces) they come apart, and the
pipeline keeps the cut only where the pieces fit better than the whole.

The scene is real geometry (the box-built stand-in templates of helpers.standin_evaluate,
sampled with noise); every stage of the pipeline runs for real.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from scan_to_cad.addon.reconstruct import ReconstructSettings, reconstruct

from helpers import scan_mesh, standin_evaluate
from test_reconstruct_core import HeightPredictor

GAP = 0.01  # m between the pieces that touch
TABLE = ("Table_3", np.array([0.9, 0.58, 0.72, 0.06]), (0.0, 0.0, 0.0))  # legs 0.46 m apart inside
# Chair_2 stand-ins 0.38 wide (between the table's legs, 4 cm from them), seat 0.46 deep, back legs 0.04 deep;
# yaw 0 faces -Y. Pushed under the table from both sides until their back legs are GAP from
# its top's edge (y = 0.45): their seats 8 cm apart under it.
_CHAIR = np.array([0.33, 0.46, 0.38, 0.95, 0.46])
CHAIRS = [("Chair_2", _CHAIR, (0.0, 0.0, 0.45 + GAP - 0.19)), ("Chair_2", _CHAIR, (math.pi, 0.0, -0.45 - GAP + 0.19))]
# Two chairs side by side, GAP apart, no table.
PAIR = [("Chair_2", _CHAIR, (0.0, sx * (0.19 + GAP / 2), 0.0)) for sx in (-1, 1)]


def scene(truth, seed=3) -> tuple[np.ndarray, np.ndarray]:
    """A floor and the pieces, z up: (points (N, 3), the piece of each point (N,), -1 floor)."""
    rng = np.random.default_rng(seed)
    fl = rng.uniform(-2.0, 2.0, (40000, 2))
    parts, labels = [np.column_stack([fl, rng.normal(0, 0.002, len(fl))])], [np.full(len(fl), -1)]
    for k, (name, params, pose) in enumerate(truth):
        parts.append(scan_mesh(*standin_evaluate(name, params), pose, seed=seed + 10 + k))
        labels.append(np.full(len(parts[-1]), k))
    return np.concatenate(parts), np.concatenate(labels)


def cluster_of(points, labels, settings):
    """The levelled voxels of the largest cluster and the piece each voxel's points hold most of."""
    from scan_to_cad.addon.reconstruct import segment

    seg = segment(points, settings)
    c, vidx, local = max(seg.built, key=lambda b: len(b[1]))
    n_pieces = int(labels.max()) + 2
    votes = np.zeros((len(seg.vox), n_pieces), dtype=np.int64)  # per voxel, its points per piece (+1)
    np.add.at(votes, (seg.inverse[local], labels[seg.valid_idx[local]] + 1), 1)
    owner = votes.argmax(axis=1) - 1
    return seg.lev[vidx], owner[vidx]


def test_touching_table_and_chairs_are_one_cluster_and_the_cut_separates_them():
    from scan_to_cad.addon.reconstruct import _group_indices, split_pieces
    from scan_to_cad.addon.reconstruct.clusters import furniture_pieces

    truth = [TABLE] + CHAIRS
    points, labels = scene(truth)
    s = ReconstructSettings()
    lev, owner = cluster_of(points, labels, s)
    assert set(np.unique(owner)) >= {0, 1, 2}              # all three in one cluster
    assert len(_group_indices(split_pieces(lev, s))) <= 1   # the tighter DBSCAN cannot part them
    pieces = _group_indices(furniture_pieces(lev, s))
    assert len(pieces) == 3
    for k in range(3):  # each piece is one piece of furniture, nearly all of it
        best = max(pieces.values(), key=lambda m: np.sum(owner[m] == k))
        assert np.mean(owner[best] == k) > 0.9 and np.sum(owner[best] == k) > 0.9 * np.sum(owner == k)


def test_two_chairs_side_by_side_are_cut_at_their_seats():
    """Their seats make one slab 0.77 m long, too long for one seat: cut in two."""
    from scan_to_cad.addon.reconstruct import _group_indices
    from scan_to_cad.addon.reconstruct.clusters import furniture_pieces

    points, labels = scene(PAIR, seed=4)
    s = ReconstructSettings()
    lev, owner = cluster_of(points, labels, s)
    assert set(np.unique(owner)) >= {0, 1}
    pieces = _group_indices(furniture_pieces(lev, s))
    assert len(pieces) == 2
    for m in pieces.values():
        k = np.bincount(owner[m][owner[m] >= 0]).argmax()
        assert np.mean(owner[m] == k) > 0.9 and np.sum(owner[m] == k) > 0.9 * np.sum(owner == k)


@pytest.mark.parametrize("name", ["Table_3", "Chair_2"])
def test_a_piece_alone_is_not_cut(name):
    from scan_to_cad.addon.reconstruct.clusters import furniture_pieces

    piece = TABLE if name == "Table_3" else PAIR[0]
    points, labels = scene([piece], seed=5)
    s = ReconstructSettings()
    lev, _ = cluster_of(points, labels, s)
    assert np.all(furniture_pieces(lev, s) == 0)


@pytest.mark.parametrize("cut", [True, False])
def test_touching_pieces_are_all_fitted_where_the_cut_is_on(cut):
    """Whole, the cluster fits no template (the stand-in network names it by its height:
    the chairs' backs); cut, the table and both chairs are fitted where they stand."""
    truth = [TABLE] + CHAIRS
    points, _ = scene(truth)
    settings = ReconstructSettings(refine_evaluations=30, split_furniture_extent=0.7 if cut else math.inf)
    stages = []
    res = reconstruct(points, HeightPredictor(truth), standin_evaluate, settings,
                      progress=lambda f, t: stages.append((f, t)))
    if not cut:
        assert len(res.objects) < 3 and not any(t.startswith("Cutting") for _, t in stages)
        return
    fr = [f for f, _ in stages]  # the progress bar never runs backwards through the retries
    assert any(t.startswith("Cutting") for _, t in stages) and fr == sorted(fr) and fr[-1] == 1.0
    assert sorted(o.class_name for o in res.objects) == ["Chair_2", "Chair_2", "Table_3"]
    for name, _, pose in truth:
        d = min(np.hypot(o.position[0] - pose[1], o.position[1] - pose[2]) for o in res.objects
                if o.class_name == name)
        assert d < 0.05


def test_bench_touching_counts_the_pieces_that_touch():
    """tools/bench_touching's measure: a piece touches another where a point of it lies
    within 3 cm of the other's (two chairs 1 cm apart do, a table 0.5 m off does not)."""
    from types import SimpleNamespace

    from scan_to_cad.tools.bench_touching import touching

    points, labels = scene(PAIR + [("Table_3", TABLE[1], (0.0, 0.0, 1.2))], seed=6)
    room = SimpleNamespace(points=points.astype(np.float32), labels=labels, instances=[None] * 3)
    assert touching(room).tolist() == [True, True, False]
