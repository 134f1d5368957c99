"""End-to-end tests of the bpy-free reconstruction pipeline (addon/reconstruct.py).

The scene is real geometry (open3d box meshes, see helpers.standin_evaluate)
sampled into points with noise; the stand-in predictor identifies clusters by
measuring them (height) and answers with perturbed true parameters. Every stage
of the pipeline itself (levelling, plane removal, DBSCAN, ICP, refinement,
deviations) runs for real.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import pytest

from scan_to_cad.addon.errors import Cancelled, ScanToCADError
from scan_to_cad.addon.reconstruct import ReconstructSettings, network_clouds, reconstruct, segment, up_prior
from scan_to_cad.addon.registry import load_registry

from helpers import REALDATA, box, mesh, scan_mesh, standin_evaluate, yaw_error_deg

# Ground truth: class, params, pose (yaw rad, x, y).
TRUTH = [
    ("Table_3", np.array([0.9, 0.5, 0.72, 0.08]), (0.3, 0.8, 0.6)),
    ("Chair_2", np.array([0.33, 0.44, 0.46, 0.95, 0.46]), (2.0, -0.9, 0.2)),
    ("Chair_2", np.array([0.30, 0.42, 0.44, 0.82, 0.42]), (4.5, 0.5, -1.1)),
]
CLUTTER = (-1.2, -1.3)  # a 0.3 m box: not furniture


@dataclass
class Prediction:
    class_name: str
    confidence: float
    params: np.ndarray
    probabilities: np.ndarray | None = None
    all_params: dict | None = None


class HeightPredictor:
    """Stand-in for addon.inference.Model: matches each levelled cloud to the ground
    truth object of the nearest height and returns its class with perturbed
    parameters (5% of each range), or a low-confidence guess when nothing is close."""
    name = "furniture"

    def __init__(self, truth, perturb=0.05):
        self.truth, self.perturb, self.calls = truth, perturb, 0
        self.registry = load_registry()
        self.variants = []

    def predict(self, clouds, variants=1):
        self.calls += 1
        self.variants.append(variants)
        out = []
        for c in clouds:
            assert c.ndim == 2 and c.shape[1] == 3 and abs(c[:, 2].min()) < 0.1  # levelled, on the floor
            h = c[:, 2].max()
            heights = [standin_evaluate(n, p)[0][:, 2].max() for n, p, _ in self.truth]
            i = int(np.argmin(np.abs(np.array(heights) - h)))
            name, params, _ = self.truth[i]
            if abs(heights[i] - h) > 0.05:
                out.append(Prediction(name, 0.2, params))
                continue
            tc = self.registry.get(name)
            sign = np.where(np.arange(len(params)) % 2 == 0, 1.0, -1.0)
            out.append(Prediction(name, 0.97, tc.clip(params + sign * self.perturb * (tc.highs - tc.lows))))
        return out


def make_scene(seed=0, noise=0.002):
    """Floor 5 x 5 m, two walls, three objects and a clutter box, z up: (N, 3)."""
    rng = np.random.default_rng(seed)
    parts = []
    fl = rng.uniform([-2.5, -2.5], [2.5, 2.5], (60000, 2))
    parts.append(np.column_stack([fl, rng.normal(0, noise, len(fl))]))
    wall = rng.uniform([-2.5, 0.0], [2.5, 2.5], (30000, 2))
    parts.append(np.column_stack([np.full(len(wall), -2.5) + rng.normal(0, noise, len(wall)), wall]))
    parts.append(np.column_stack([wall[:, 0], np.full(len(wall), 2.5) + rng.normal(0, noise, len(wall)), wall[:, 1]]))
    for k, (name, params, pose) in enumerate(TRUTH):
        V, F = standin_evaluate(name, params)
        parts.append(scan_mesh(V, F, pose, seed=seed + k, noise=noise))
    V, F = mesh([box(-0.15, 0.15, -0.15, 0.15, 0.0, 0.3)])
    parts.append(scan_mesh(V, F, (0.0, *CLUTTER), seed=seed + 9, noise=noise))
    return np.concatenate(parts)


def camera_transform():
    """(4, 4) z-up world -> Kinect-like camera frame (x right, y down, z forward),
    camera at (0.3, -5.5, 1.6) looking towards (0, 0, 0.4)."""
    eye, target = np.array([0.3, -5.5, 1.6]), np.array([0.0, 0.0, 0.4])
    f = target - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, [0, 0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)  # down
    Rw2c = np.stack([r, d, f])
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = Rw2c, -Rw2c @ eye
    return M


def check_objects(result, to_scan=np.eye(4)):
    reg = load_registry()
    assert len(result.objects) == len(TRUTH)
    for name, params, pose in TRUTH:
        truth_pos = to_scan[:3, :3] @ np.array([pose[1], pose[2], 0.0]) + to_scan[:3, 3]
        obj = min(result.objects, key=lambda o: np.linalg.norm(o.position - truth_pos))
        assert obj.class_name == name
        assert np.linalg.norm(obj.position - truth_pos) < 0.05, (name, obj.position, truth_pos)
        # The template's x axis in the scan frame, back in the world frame, gives the yaw.
        x_world = np.linalg.inv(to_scan)[:3, :3] @ obj.matrix[:3, 0]
        yaw = math.atan2(x_world[1], x_world[0])
        assert yaw_error_deg(yaw, pose[0], reg.get(name).yaw_symmetry) < 5.0
        assert np.all(obj.deviations >= 0) and len(obj.deviations) == obj.n_points == len(obj.point_indices)
        assert obj.mean_dev < 0.01 and obj.mean_dev <= obj.mean_dev_before_refine
    assert len(result.unidentified) == 1
    clutter = to_scan[:3, :3] @ np.array([*CLUTTER, 0.15]) + to_scan[:3, 3]
    assert np.linalg.norm(result.unidentified[0].center - clutter) < 0.1


@pytest.fixture(scope="module")
def scene():
    return make_scene()


@pytest.fixture(scope="module")
def zup_result(scene):
    pts = scene.copy()
    model = HeightPredictor(TRUTH, perturb=0.1)
    stages = []
    res = reconstruct(pts, {"furniture": model}, standin_evaluate, ReconstructSettings(),
                      progress=lambda f, t: stages.append((f, t)))
    return pts, res, model, stages


def test_zup_scene_is_reconstructed(scene, zup_result):
    pts, res, model, stages = zup_result
    assert np.array_equal(pts, scene)  # the input is never modified
    assert res.floor_found and abs(res.floor_height) < 0.01
    assert np.allclose(res.up_rotation, np.eye(3), atol=0.01)
    assert model.calls == 1  # one batched call for all clusters (up to IDENTIFY_CHUNK // variants)
    assert model.variants == [ReconstructSettings().test_time_variants] and model.variants[0] > 1
    check_objects(res)
    fr = [f for f, _ in stages]
    assert fr == sorted(fr) and fr[-1] == 1.0
    for key in ("preprocess", "floor", "planes", "cluster", "identify", "place", "refine", "total"):
        assert key in res.timings


def test_refinement_reduces_deviation(zup_result):
    _, res, _, _ = zup_result
    assert all(o.refined for o in res.objects)
    assert np.mean([o.mean_dev for o in res.objects]) < 0.6 * np.mean([o.mean_dev_before_refine for o in res.objects])
    reg = load_registry()
    for o in res.objects:  # parameters move towards the truth
        tc = reg.get(o.class_name)
        truth = min(TRUTH, key=lambda t: np.hypot(t[2][1] - o.position[0], t[2][2] - o.position[1]))[1]
        err = lambda p: np.mean(np.abs(tc.as_vector(p) - truth) / (tc.highs - tc.lows))
        assert err(o.params) < 0.6 * err(o.network_params)


def test_point_attributes_and_report(zup_result):
    pts, res, _, _ = zup_result
    dev, lab = res.point_deviations(), res.point_labels()
    assert dev.shape == lab.shape == (len(pts),)
    assert np.isnan(dev[lab < 0]).all() and (dev[lab >= 0] >= 0).all()
    # Every point of an object is labelled (the voxel map misses nothing of a cluster).
    for i, o in enumerate(res.objects):
        assert (lab[o.point_indices] == i).all()
    report = json.loads(json.dumps(res.to_report_dict()))
    assert len(report["objects"]) == 3 and len(report["unidentified"]) == 1
    o = report["objects"][0]
    assert set(o["parameters"]) == set(load_registry().get(o["class"]).param_names)
    for key in ("position", "yaw_deg", "rmse", "mean_deviation", "max_deviation", "n_points", "group"):
        assert key in o


def test_a_subset_model_gets_larger_clouds_and_the_others_the_usual_ones(scene):
    class Recording(HeightPredictor):
        def predict(self, clouds, variants=1, subsets=False):
            self.seen.append((subsets, max(len(c) for c in clouds)))
            return super().predict(clouds, variants)

    def run(**kw):
        m = Recording(TRUTH)
        m.seen = []
        res = reconstruct(scene.copy(), {"furniture": m}, standin_evaluate,
                          ReconstructSettings(max_points_per_cluster=1000, test_time_variants=3, **kw))
        return m.seen, res

    seen, res = run()
    assert seen and all(not sub and n <= 1000 for sub, n in seen)
    seen_sub, res_sub = run(subset_models=["furniture"])
    assert seen_sub and all(sub for sub, _ in seen_sub)
    assert max(n for _, n in seen_sub) > 1000  # up to 3 x 2048 points
    assert max(n for _, n in seen_sub) <= 3 * 2048
    assert [o.class_name for o in res_sub.objects] == [o.class_name for o in res.objects]


def test_camera_frame_scene_is_levelled(scene):
    M = camera_transform()
    pts = scene @ M[:3, :3].T + M[:3, 3]
    assert np.allclose(up_prior(pts), [0, -1, 0])
    res = reconstruct(pts, HeightPredictor(TRUTH), standin_evaluate,
                      ReconstructSettings(refine=False))
    assert res.floor_found
    up_scan = res.up_rotation.T @ np.array([0, 0, 1.0])
    assert np.degrees(np.arccos(np.clip(up_scan @ (M[:3, :3] @ [0, 0, 1.0]), -1, 1))) < 1.0
    check_objects(res, M)


def test_exact_parameters_give_near_zero_deviation():
    pts = make_scene(seed=5, noise=0.0)
    res = reconstruct(pts, HeightPredictor(TRUTH, perturb=0.0), standin_evaluate,
                      ReconstructSettings(refine=False))
    assert len(res.objects) == 3
    for o in res.objects:
        assert o.mean_dev < 0.003 and o.fitness > 0.98


def test_cancel_raises_and_leaves_points(scene):
    pts = scene.copy()
    calls = {"n": 0}

    def cancel():
        calls["n"] += 1
        return calls["n"] > 5

    with pytest.raises(Cancelled):
        reconstruct(pts, HeightPredictor(TRUTH), standin_evaluate, cancel=cancel)
    assert np.array_equal(pts, scene)


def test_floor_only_gives_an_empty_result_with_a_message():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-2, 2, (20000, 2)), rng.normal(0, 0.002, 20000)])
    res = reconstruct(pts, HeightPredictor(TRUTH), standin_evaluate)
    assert res.objects == [] and res.unidentified == [] and res.floor_found
    assert any("No object" in m for m in res.messages)


@pytest.mark.parametrize("bad", [np.zeros((0, 3)), np.zeros((500, 2)), np.full((500, 3), np.nan),
                                 [["a", "b", "c"]] * 200, np.zeros((50, 3))])
def test_bad_input_is_a_clear_error(bad):
    with pytest.raises(ScanToCADError):
        reconstruct(bad, HeightPredictor(TRUTH), standin_evaluate)


@pytest.mark.parametrize("field,value", [("voxel_size", 0.0), ("cluster_eps", -1.0),
                                         ("up_axis", "sideways"), ("confidence_threshold", 2.0),
                                         ("min_inlier_fitness", 1.5), ("every_class_min_fitness", -0.1),
                                         ("doubtful_fitness", 1.2), ("trusted_confidence", -0.5),
                                         ("same_group_overlap", 1.5), ("refine_fixed", {"Table_3": "legDia"}),
                                         ("refine_fixed", {"Table_3": ["no_such_parameter"]}),
                                         ("test_time_variants", 0), ("test_time_variants", 2.5),
                                         ("test_time_variants", True), ("refine_give_up", [[20]]),
                                         ("refine_give_up", [[0, 0.5]]), ("refine_give_up", [[20, 1.5]]),
                                         ("refine_give_up", "20,0.6"), ("cascade_score", -0.1), ("min_fitness_to_refine", 1.5),
                                         ("cascade_score", True), ("cascade_score", math.nan),
                                         ("every_class_polish", -1), ("every_class_polish", 1.5),
                                         ("refine_plateau", [2]), ("refine_plateau", [0, 0.01]),
                                         ("refine_plateau", [2, 1.5]), ("refine_plateau", "2,0.01"),
                                         ("subset_models", "robot"), ("subset_models", [1])])
def test_bad_settings_are_a_clear_error(scene, field, value):
    s = ReconstructSettings(**{field: value})
    with pytest.raises(ScanToCADError):
        reconstruct(scene, HeightPredictor(TRUTH), standin_evaluate, s)


def test_unknown_model_name_is_a_clear_error(scene):
    with pytest.raises(ScanToCADError, match="robot"):
        reconstruct(scene, {"furniture": HeightPredictor(TRUTH)}, standin_evaluate,
                    ReconstructSettings(model="robot"))


class NobodyPredictor:
    name = "furniture"

    def predict(self, clouds, variants=1):
        return [Prediction("Table_3", 0.01, np.array([0.8, 0.5, 0.7, 0.1])) for _ in clouds]


def _read_real(name):
    path = os.path.join(REALDATA, name)
    if not os.path.isfile(path):
        pytest.skip("../shared/realdata is not present")
    P = np.asarray(o3d.io.read_point_cloud(path).points)
    return P[np.isfinite(P).all(axis=1)]


def test_real_kinect_office_is_levelled_and_clustered():
    pts = _read_real("office1.pcd")
    res = reconstruct(pts, NobodyPredictor(), standin_evaluate)
    assert res.floor_found
    up_scan = res.up_rotation.T @ np.array([0, 0, 1.0])
    assert up_scan @ np.array([0, -1.0, 0]) > 0.95  # Kinect frame: y down
    assert len(res.unidentified) >= 1  # chairs and the desk are clusters
    assert res.objects == []


def test_real_laser_table_is_levelled_and_clustered():
    pts = _read_real("table_scene_lms400_downsampled.pcd")
    res = reconstruct(pts, NobodyPredictor(), standin_evaluate)
    assert res.floor_found
    up_scan = res.up_rotation.T @ np.array([0, 0, 1.0])
    assert up_scan @ np.array([0.0, 0.876, 0.482]) > 0.99  # the floor plane's normal
    # The table (about 0.68 m above the floor) is one of the clusters.
    assert any(0.5 < c.size[2] < 0.9 for c in res.unidentified)


@pytest.mark.blender
def test_real_templates_are_placed_and_refined():
    """The real geometry-node templates (operators/templates.py) as evaluate."""
    from scan_to_cad.operators.templates import Evaluator

    reg = load_registry()
    truth = [("Table_5", reg.get("Table_5").defaults, (0.4, 0.9, 0.5)),
             ("Chair_3", reg.get("Chair_3").defaults, (2.5, -0.8, -0.6))]
    with Evaluator() as ev:
        rng = np.random.default_rng(1)
        fl = rng.uniform(-2, 2, (40000, 2))
        parts = [np.column_stack([fl, rng.normal(0, 0.002, len(fl))])]
        for k, (name, params, pose) in enumerate(truth):
            parts.append(scan_mesh(*ev(name, params), pose, seed=k))
        pts = np.concatenate(parts)

        class Predictor:
            def predict(self, clouds, variants=1):
                out = []
                for c in clouds:
                    h = c[:, 2].max()
                    name, params, _ = min(truth, key=lambda t: abs(ev(t[0], t[1])[0][:, 2].max() - h))
                    tc = reg.get(name)
                    out.append(Prediction(name, 0.9, tc.clip(params + 0.06 * (tc.highs - tc.lows))))
                return out

        res = reconstruct(pts, Predictor(), ev, ReconstructSettings(refine_evaluations=60))
    assert sorted(o.class_name for o in res.objects) == ["Chair_3", "Table_5"]
    for name, params, pose in truth:
        o = next(o for o in res.objects if o.class_name == name)
        assert np.hypot(o.position[0] - pose[1], o.position[1] - pose[2]) < 0.05
        assert yaw_error_deg(math.radians(o.yaw_deg), pose[0], reg.get(name).yaw_symmetry) < 5.0
        assert o.mean_dev <= o.mean_dev_before_refine and o.mean_dev < 0.01


# ---------------------------------------------------------------- segmentation details
from scan_to_cad.addon.reconstruct import (class_candidates, find_walls, floor_band_map,  # noqa: E402
                                           merge_fragments, size_verdict, split_oversized,
                                           structural_mask, Plane)


def _slab(rng, lo, hi, n):
    return rng.uniform(lo, hi, (n, 3))


def test_floating_part_and_fragment_join_their_object():
    rng = np.random.default_rng(0)
    legs = _slab(rng, [0, 0, 0], [0.05, 0.05, 0.3], 300)          # standing, cut short
    seat = _slab(rng, [-0.2, -0.2, 0.42], [0.25, 0.25, 0.45], 900)  # floating above it
    frag = _slab(rng, [0.3, 0.0, 0.5], [0.33, 0.1, 0.7], 100)      # small, 5 cm beside the seat
    other = _slab(rng, [1.5, 1.5, 0], [1.9, 1.9, 0.7], 900)         # another object, far
    pts = np.concatenate([legs, seat, frag, other])
    labels = np.repeat(np.arange(4, dtype=np.int32), [300, 900, 100, 900])
    out = merge_fragments(pts, labels, ReconstructSettings())
    assert len(set(out[:1300])) == 1 and out[1300] != out[0]


def test_fragments_never_make_an_object_too_large():
    """A 2.4 m cluster (a table and the chair pushed against it) takes the fragment 5 cm
    beside it, but not the one 5 cm beyond that, which would stretch it past max_extent
    (the 2.7 m result was dropped as too large, losing both pieces of furniture)."""
    rng = np.random.default_rng(5)
    s = ReconstructSettings()
    big = _slab(rng, [0, 0, 0], [2.4, 0.8, 0.8], 9000)
    near = _slab(rng, [2.45, 0.2, 0.0], [2.48, 0.3, 0.1], 100)   # box stays within 2.5 m
    far = _slab(rng, [2.49, 0.5, 0.0], [2.6, 0.6, 0.1], 100)      # would stretch it to 2.6 m
    pts = np.concatenate([big, near, far])
    labels = np.repeat(np.arange(3, dtype=np.int32), [9000, 100, 100])
    out = merge_fragments(pts, labels, s)
    assert out[9000] == out[0] and out[9100] != out[0]
    assert size_verdict(pts[out == out[0]], s) is None
    # Before the cap the same fragments joined it and the whole was too large.
    wide = s.max_extent
    s.max_extent = 10.0
    out = merge_fragments(pts, labels, s)
    s.max_extent = wide
    assert out[9100] == out[0] and size_verdict(pts[out == out[0]], s) == "too_large"


def test_floor_band_grows_with_local_noise():
    rng = np.random.default_rng(1)
    near = np.column_stack([rng.uniform(0, 2, (20000, 2)), rng.normal(0, 0.003, 20000)])
    far = np.column_stack([rng.uniform(4, 6, (20000, 2)), rng.normal(0, 0.02, 20000)])
    pts = np.concatenate([near, far])
    s = ReconstructSettings()
    band = floor_band_map(pts, np.ones(len(pts), bool), s)
    assert np.allclose(band[:20000], s.floor_band)               # quiet floor: the minimum
    assert 0.05 < np.median(band[20000:]) <= s.max_floor_band     # noisy floor: ~3 sigma


def test_walls_are_removed_and_a_long_desk_top_stays():
    rng = np.random.default_rng(2)
    s = ReconstructSettings()
    wall = np.column_stack([rng.uniform(-3, 3, 60000), rng.normal(3.0, 0.01, 60000), rng.uniform(0, 2.5, 60000)])
    top = np.column_stack([rng.uniform(-1.4, 1.4, 30000), rng.uniform(0, 0.8, 30000), rng.normal(0.72, 0.003, 30000)])
    pts = np.concatenate([wall, top])
    walls = find_walls(pts, s)
    assert walls and all(abs(w.normal[2]) < 1e-9 for w in walls)
    assert any(abs(abs(w.offset) - 3.0) < 0.02 for w in walls)
    # The first RANSAC pass finds the table top as a plane too: it must not be removed.
    planes = [Plane(np.array([0, 0, 1.0]), -0.72, 30000)] + walls
    mask = structural_mask(pts, planes, np.eye(3), np.zeros(3), s)
    assert mask[:60000].mean() > 0.95 and mask[60000:].mean() < 0.01


def test_low_floor_remnant_plane_leaves_what_stands_under_an_object():
    # A noisy floor's upper tail makes RANSAC find a "floor remnant" plane at 6.5 cm; a
    # swivel chair's star feet (6-9 cm) lie in it. The remnant goes, the feet stay.
    rng = np.random.default_rng(7)
    s = ReconstructSettings()
    remnant = np.column_stack([rng.uniform(-3, 3, (40000, 2)), rng.normal(0.065, 0.008, 40000)])
    remnant = remnant[np.linalg.norm(remnant[:, :2], axis=1) > 0.3]  # touching the feet
    ang = rng.uniform(0, 2 * np.pi, 3000)
    rad = rng.uniform(0.0, 0.33, 3000)
    feet = np.column_stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(0.06, 0.09, 3000)])
    seat = np.column_stack([rng.uniform(-0.24, 0.24, (4000, 2)), rng.normal(0.45, 0.003, 4000)])
    pts = np.concatenate([remnant, feet, seat])
    planes = [Plane(np.array([0, 0, 1.0]), -0.065, len(remnant))]
    mask = structural_mask(pts, planes, np.eye(3), np.zeros(3), s)
    n_r = len(remnant)
    away = np.abs(remnant[:, :2]).max(axis=1) > 0.24 + s.low_plane_keep_reach + 0.03
    assert mask[:n_r][away].mean() > 0.99
    assert mask[n_r:n_r + 3000].mean() < 0.02 and not mask[n_r + 3000:].any()
    # Without the protection (reach 0) the feet would go with the remnant.
    s.low_plane_keep_reach = 0.0
    mask = structural_mask(pts, planes, np.eye(3), np.zeros(3), s)
    assert mask[n_r:n_r + 3000].mean() > 0.9


def test_haze_bridge_between_two_objects_is_split():
    rng = np.random.default_rng(3)
    a = _slab(rng, [0, 0, 0], [0.3, 0.3, 0.3], 6000)
    b = _slab(rng, [2.7, 0, 0], [3.0, 0.3, 0.3], 6000)
    haze = _slab(rng, [0.3, 0.1, 0.15], [2.7, 0.2, 0.25], 500)   # 20x sparser than the objects
    pts = np.concatenate([a, b, haze])
    s = ReconstructSettings()
    labels = np.zeros(len(pts), np.int32)  # as if DBSCAN had joined everything
    out = split_oversized(pts, labels, s)
    assert out[0] >= 0 and out[6000] >= 0 and out[0] != out[6000]
    assert len(set(out[:6000][out[:6000] >= 0])) == 1


def test_split_keeps_the_sparse_legs_with_their_object():
    """The tighter DBSCAN of a split leaves a thin leg seen edge-on (points 3.5 cm apart)
    as noise; it is handed back to the object it hangs from, so the object still
    stands on the floor. Haze far from both objects stays noise."""
    rng = np.random.default_rng(4)
    a = _slab(rng, [0, 0, 0.4], [0.4, 0.4, 0.45], 6000)            # a seat ...
    leg = np.column_stack([np.full(12, 0.02), np.full(12, 0.02), np.arange(12) * 0.035])  # ... its leg
    b = _slab(rng, [2.7, 0, 0], [3.0, 0.3, 0.3], 6000)
    haze = _slab(rng, [0.6, 0.1, 0.15], [2.5, 0.2, 0.25], 400)
    pts = np.concatenate([a, leg, b, haze])
    out = split_oversized(pts, np.zeros(len(pts), np.int32), ReconstructSettings())
    seat, legs = out[0], out[6000:6012]
    assert seat >= 0 and np.all(legs == seat) and out[6012] != seat
    far = np.abs(haze[:, 0] - 1.55) < 0.5
    assert not np.isin(out[6012 + 6000:][far], [seat, out[6012]]).any()


class RunnerUpPredictor:
    """Names the chair a table (wrong) with the chair second: geometry must pick the chair."""
    name = "furniture"

    def __init__(self):
        self.reg = load_registry()
        self.names = ["Table_3", "Chair_2"]  # the classes standin_evaluate can build

    def predict(self, clouds, variants=1):
        out = []
        for c in clouds:
            h = c[:, 2].max()
            truth = min(TRUTH, key=lambda t: abs(standin_evaluate(t[0], t[1])[0][:, 2].max() - h))
            probs = np.full(len(self.names), 0.005)  # below candidate_probability
            every = {n: self.reg.get(n).defaults for n in self.names}
            every.update({n: p for n, p, _ in TRUTH})
            every[truth[0]] = truth[1]  # the chair of that height's parameters
            if truth[0] == "Chair_2":
                probs[self.names.index("Table_3")], probs[self.names.index("Chair_2")] = 0.55, 0.35
                top = "Table_3"
            else:
                probs[self.names.index(truth[0])] = 0.9
                top = truth[0]
            out.append(Prediction(top, float(probs.max()), every[top], probs, every))
        return out


def test_runner_up_class_that_fits_better_wins(scene):
    res = reconstruct(scene, RunnerUpPredictor(), standin_evaluate, ReconstructSettings(refine=False))
    chairs = [o for o in res.objects if o.class_name == "Chair_2"]
    assert len(chairs) == 2 and all(o.network_class == "Table_3" for o in chairs)
    assert all(abs(o.confidence - 0.35) < 1e-9 for o in chairs)
    # The runner-up must fit better by class_switch_margin: asked for a 1000x better fit,
    # the network's (wrong) Table_3 stays, fits the chairs poorly and is not placed.
    strict = reconstruct(scene, RunnerUpPredictor(), standin_evaluate,
                         ReconstructSettings(refine=False, class_switch_margin=0.999))
    assert not [o for o in strict.objects if o.class_name == "Chair_2"]
    assert sum(c.reason == "poor fit" and c.best_class == "Table_3" for c in strict.unidentified) >= 2


class ChairOnlyModel:
    """A one-class stand-in (like the robot model): every cluster is Chair_2, its
    parameters those of the nearest-height truth chair."""
    def predict(self, clouds, variants=1):
        chairs = [t for t in TRUTH if t[0] == "Chair_2"]
        out = []
        for c in clouds:
            h = c[:, 2].max()
            p = min(chairs, key=lambda t: abs(standin_evaluate(t[0], t[1])[0][:, 2].max() - h))[1]
            out.append(Prediction("Chair_2", 1.0, p))
        return out


def test_another_models_class_must_fit_much_better(scene):
    # The furniture network names every cluster Table_3 (the chairs wrongly, the chair
    # not among its candidates); a second, one-class model offers Chair_2. Its fit of the
    # chairs is far better: it wins at the default model_switch_margin ...
    class TableOnly(RunnerUpPredictor):
        def predict(self, clouds, variants=1):
            out = []
            for p in super().predict(clouds):
                probs = np.full(len(self.names), 0.005)
                probs[self.names.index("Table_3")] = 0.95
                out.append(Prediction("Table_3", 0.95, p.all_params["Table_3"], probs, p.all_params))
            return out

    models = {"furniture": TableOnly(), "chairs": ChairOnlyModel()}
    res = reconstruct(scene, models, standin_evaluate, ReconstructSettings(refine=False))
    chairs = [o for o in res.objects if o.class_name == "Chair_2"]
    assert len(chairs) == 2 and all(o.network_class == "Table_3" and o.model == "chairs" for o in chairs)
    # ... and stays out when asked for a 1000x better fit (and the furniture network's
    # own Chair_2 is not tried on the poor fits either).
    strict = reconstruct(scene, models, standin_evaluate,
                         ReconstructSettings(refine=False, model_switch_margin=0.999,
                                             poor_fit_every_class=False))
    assert not [o for o in strict.objects if o.class_name == "Chair_2"]


def test_confident_wrong_template_is_a_poor_fit():
    class AlwaysTable:
        name = "furniture"

        def predict(self, clouds, variants=1):
            return [Prediction("Table_3", 0.99, np.array([0.6, 0.4, 0.65, 0.06])) for _ in clouds]

    res = reconstruct(make_scene(seed=1), AlwaysTable(), standin_evaluate, ReconstructSettings(refine=False))
    reasons = {c.reason for c in res.unidentified}
    assert res.objects == [] or all(o.class_name == "Table_3" for o in res.objects)
    assert reasons & {"poor fit", "smaller than the template"}
    assert all("reason" in c for c in res.to_report_dict()["unidentified"])


class _Recorder:
    """A furniture model that keeps the clouds it is handed and calls each a doubtful Table_3."""
    name = "furniture"

    def __init__(self):
        self.seen = []

    def predict(self, clouds, variants=1):
        self.seen.extend(clouds)
        return [Prediction("Table_3", 0.01, np.array([0.8, 0.5, 0.7, 0.1])) for _ in clouds]


def test_network_sees_the_low_parts_the_floor_band_cut():
    """A runner lying on the floor (2.5 cm tall) is cut by the floor band, but the
    identification cloud gets it back; the floor around it stays out."""
    rng = np.random.default_rng(4)
    floor = np.column_stack([rng.uniform(-2, 2, (60000, 2)), rng.normal(0, 0.002, 60000)])
    runner = np.column_stack([rng.uniform(-0.2, 0.2, 3000), rng.uniform(-0.02, 0.02, 3000), rng.uniform(0.0, 0.025, 3000)])
    body = _slab(rng, [-0.2, -0.2, 0.03], [0.2, 0.2, 0.8], 20000)
    pts = np.concatenate([floor, runner, body])
    rec = _Recorder()
    reconstruct(pts, rec, standin_evaluate, ReconstructSettings(max_points_per_cluster=100000))
    c = max(rec.seen, key=len)
    low = c[c[:, 2] < 0.03]
    assert len(low) > 500                          # the runner's top is back
    assert np.abs(low[:, 0]).max() < 0.35         # and nothing of the floor far from the object


@pytest.mark.parametrize("split", [True, False])
def test_poorly_fitting_joined_cluster_is_split_and_both_are_fitted(split):
    """A chair 7 cm from a table is one DBSCAN cluster (eps 8 cm) that no template fits;
    clustered again tighter, both pieces are identified and fitted."""
    truth = [("Table_3", np.array([0.9, 0.5, 0.72, 0.08]), (0.0, 0.0, 0.0)),
             ("Chair_2", np.array([0.33, 0.44, 0.46, 0.95, 0.46]), (0.0, 0.45 + 0.07 + 0.23, 0.0))]
    rng = np.random.default_rng(7)
    fl = rng.uniform(-2.0, 2.0, (40000, 2))
    parts = [np.column_stack([fl, rng.normal(0, 0.002, len(fl))])]
    for k, (name, params, pose) in enumerate(truth):
        parts.append(scan_mesh(*standin_evaluate(name, params), pose, seed=20 + k))
    settings = ReconstructSettings(refine_evaluations=30, split_furniture_extent=math.inf,  # the DBSCAN split alone
                                   split_poor_fit_extent=1.0 if split else math.inf)
    stages = []
    res = reconstruct(np.concatenate(parts), HeightPredictor(truth), standin_evaluate, settings,
                      progress=lambda f, t: stages.append((f, t)))
    if not split:
        assert res.objects == [] and [c.reason for c in res.unidentified] == ["poor fit"]
        return
    # The progress bar never runs backwards through the retries.
    fr = [f for f, _ in stages]
    assert any(t.startswith("Splitting") for _, t in stages) and fr == sorted(fr) and fr[-1] == 1.0
    assert sorted(o.class_name for o in res.objects) == ["Chair_2", "Table_3"]
    for name, _, pose in truth:
        o = next(o for o in res.objects if o.class_name == name)
        assert np.hypot(o.position[0] - pose[1], o.position[1] - pose[2]) < 0.05
    assert all(c.reason != "poor fit" for c in res.unidentified)


def test_a_sliver_does_not_cover_its_template():
    from scan_to_cad.addon.reconstruct import covers_template

    s = ReconstructSettings()
    rng = np.random.default_rng(3)
    mesh_ext = np.array([0.45, 0.45, 1.2])             # a robot-sized template
    body = rng.uniform([-0.2, -0.2, 0.0], [0.2, 0.2, 1.1], (2000, 3))
    assert covers_template(body.max(0) - body.min(0), body, mesh_ext, s)
    sliver = rng.uniform([-0.02, -0.2, 0.0], [0.02, 0.2, 1.1], (2000, 3))   # a shelf's side
    assert not covers_template(sliver.max(0) - sliver.min(0), sliver, mesh_ext, s)
    # Turned 45 deg in the scan, its box is square, yet in the template's axes it is thin.
    c = math.cos(math.pi / 4)
    turned = sliver @ np.array([[c, -c, 0], [c, c, 0], [0, 0, 1]]).T
    assert not covers_template(turned.max(0) - turned.min(0), sliver, mesh_ext, s)
    low = body * np.array([1, 1, 0.3])                  # a third of its height
    assert not covers_template(low.max(0) - low.min(0), low, mesh_ext, s)
    # An approximate fit's own height share (a stool under a chair's back): low covers, a sliver still not.
    stool = body * np.array([1, 1, 0.4])                # 0.37 of its height
    assert not covers_template(stool.max(0) - stool.min(0), stool, mesh_ext, s)
    assert covers_template(stool.max(0) - stool.min(0), stool, mesh_ext, s, height_ratio=s.approximate_min_height_ratio)
    assert not covers_template(low.max(0) - low.min(0), low, mesh_ext, s, height_ratio=s.approximate_min_height_ratio)
    assert not covers_template(sliver.max(0) - sliver.min(0), sliver, mesh_ext, s, height_ratio=0.0)


def test_split_of_a_joined_cluster_keeps_a_floating_seat_with_its_base():
    """A table and a swivel chair touching it are one cluster; split tighter, the table
    comes apart from the chair, and so do the chair's star base and its seat (the thin
    column between them unseen). The seat floats over the base: they stay one piece."""
    from scan_to_cad.addon.reconstruct import _group_indices, split_cluster, split_pieces

    def box(lo, hi, step=0.02):
        axes = [np.arange(a, b + 1e-9, step) if b - a > step else np.array([(a + b) / 2]) for a, b in zip(lo, hi)]
        g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        return g

    table = [box((-0.5, -0.3, 0.72), (0.5, 0.3, 0.74))]
    table += [box((x - 0.02, y - 0.02, 0.0), (x + 0.02, y + 0.02, 0.72))
              for x in (-0.46, 0.46) for y in (-0.26, 0.26)]
    base = box((0.56, -0.25, 0.02), (1.06, 0.25, 0.06))     # 2 cm from the table's legs
    seat = box((0.6, -0.22, 0.44), (1.02, 0.22, 0.48))      # over the base, no column
    back = box((1.0, -0.22, 0.5), (1.02, 0.22, 0.9))
    pts = np.concatenate(table + [base, seat, back])
    s = ReconstructSettings()
    n_table = sum(len(t) for t in table)
    whole = _group_indices(split_cluster(pts, s))
    assert len(whole) >= 3                                  # table, base, seat + back apart
    pieces = _group_indices(split_pieces(pts, s))
    assert len(pieces) == 2
    chair = max(pieces.values(), key=lambda idx: pts[idx, 0].mean())
    assert len(chair) == len(pts) - n_table and pts[chair, 0].min() > 0.5


def test_a_seat_seen_off_centre_over_its_base_joins_it():
    """A swivel chair seen from afar: the seat (its column unseen) floats over a corner of
    its star base; their boxes overlap by 0.47 of the seat's. It joins the base (the
    float_merge_overlap rule); a piece beside the base, overlapping it by less, does not."""
    from scan_to_cad.addon.reconstruct import merge_fragments

    rng = np.random.default_rng(5)
    base = rng.uniform([0.0, 0.0, 0.0], [0.5, 0.5, 0.08], (600, 3))
    seat = rng.uniform([0.25, 0.2, 0.45], [0.65, 0.6, 0.85], (600, 3))    # 0.25 x 0.3 of its 0.4 x 0.4 over it
    other = rng.uniform([0.45, -0.5, 0.45], [0.85, -0.03, 0.85], (600, 3))  # no overlap
    pts = np.concatenate([base, seat, other])
    labels = np.repeat(np.arange(3), 600).astype(np.int32)
    out = merge_fragments(pts, labels, ReconstructSettings())
    assert len(set(out[:1200])) == 1 and out[1200] != out[0]
    strict = merge_fragments(pts, labels, ReconstructSettings(float_merge_overlap=0.5))
    assert len(set(strict[:1200])) == 2


def test_ransac_planes_are_found_and_the_same_every_run():
    """The floor and walls come from our own RANSAC: open3d's segment_plane runs its
    iterations on several threads and, with one seed, returns different planes from run
    to run (3 distinct planes in 20 runs on this cloud), and with them different clusters."""
    from scan_to_cad.addon.reconstruct import find_planes, ransac_plane

    rng = np.random.default_rng(0)
    tilt = np.array([0.05, -0.03, 1.0]) / np.linalg.norm([0.05, -0.03, 1.0])
    floor = np.c_[rng.uniform(-3, 3, (60000, 2)), np.zeros(60000)]
    floor[:, 2] = -(floor[:, :2] @ tilt[:2]) / tilt[2] + rng.normal(0, 0.008, len(floor)) + 0.4
    wall = np.c_[np.full(20000, 2.5), rng.uniform(-3, 3, 20000), rng.uniform(0, 2.5, 20000)]
    wall[:, 0] += rng.normal(0, 0.01, len(wall))
    pts = np.concatenate([floor, wall, rng.uniform(-3, 3, (30000, 3))])
    n, off, inl = ransac_plane(pts, 0.025, 1000, np.random.default_rng(1))
    assert abs(n @ tilt) > 0.9995 and abs(abs(off) - 0.4 * tilt[2]) < 0.01
    assert len(inl) > 0.95 * 60000
    runs = [find_planes(pts, ReconstructSettings()) for _ in range(3)]
    assert len(runs[0]) >= 2
    for r in runs[1:]:
        assert [(p.n_inliers, p.offset, *p.normal) for p in r] == [(p.n_inliers, p.offset, *p.normal) for p in runs[0]]
    walls = [p for p in runs[0] if abs(p.normal[0]) > 0.999]
    assert walls and abs(abs(walls[0].offset) - 2.5) < 0.01


class FloorOnlyPredictor(HeightPredictor):
    """HeightPredictor that names a floating cloud (a piece of a split) a doubtful guess."""
    def predict(self, clouds, variants=1):
        out = [None] * len(clouds)
        standing = [i for i, c in enumerate(clouds) if c[:, 2].min() < 0.1]
        for i, p in zip(standing, super().predict([clouds[i] for i in standing])):
            out[i] = p
        name, params, _ = self.truth[0]
        return [p if p is not None else Prediction(name, 0.2, params) for p in out]


def test_table_comes_free_of_a_box_the_fragment_rules_glued_to_it():
    """A box held 30 cm above the floor beside a table, partly under its top, joins the
    table by the floating-piece rule; together they fit poorly. The split's pieces go
    through the same rule and come out whole again, so the bare pieces are tried too:
    the table is fitted (the laser table scan of ../shared lost its table this way)."""
    table = ("Table_3", np.array([0.9, 0.5, 0.72, 0.08]), (0.0, 0.0, 0.0))
    rng = np.random.default_rng(11)
    fl = rng.uniform(-2.0, 2.0, (40000, 2))
    box_v, box_f = mesh([box(0.32, 0.72, -0.2, 0.2, 0.3, 0.6)])
    parts = [np.column_stack([fl, rng.normal(0, 0.002, len(fl))]),
             scan_mesh(*standin_evaluate(*table[:2]), table[2], seed=3),
             scan_mesh(box_v, box_f, (0.0, 0.0, 0.0), seed=4)]
    res = reconstruct(np.concatenate(parts), FloorOnlyPredictor([table]), standin_evaluate,
                      ReconstructSettings(refine_evaluations=30))
    assert [o.class_name for o in res.objects] == ["Table_3"]
    assert np.hypot(*res.objects[0].position[:2]) < 0.05


def test_second_fit_on_a_piece_of_a_fitted_object_is_dropped():
    """A piece of a table, clustered apart from it, fitted as a table of its own beside it:
    its points lie on the big table's mesh, so it is reported, not placed twice."""
    from types import SimpleNamespace

    from scan_to_cad.addon.reconstruct import Cluster, drop_duplicates

    V, F = standin_evaluate("Table_3", np.array([0.9, 0.5, 0.72, 0.08]))
    big = scan_mesh(V, F, (0.0, 0.0, 0.0), seed=1)
    piece = big[big[:, 0] > 0.25]                              # its right edge
    small_V, small_F = standin_evaluate("Table_3", np.array([0.6, 0.4, 0.72, 0.06]))
    other = scan_mesh(small_V, small_F, (0.0, 2.0, 0.0), seed=2)  # a table of its own, 2 m away

    def obj(n, x, y):
        return SimpleNamespace(n_points=n, position=np.array([x, y, 0.0]), class_name="Table_3", group="tables", fit="close")

    def clus(n):
        return Cluster(np.zeros(3), np.zeros(3), np.ones(3), n, np.arange(n), True)

    objects = [obj(len(big), 0.0, 0.0), obj(len(piece), 0.45, 0.0), obj(len(other), 2.0, 0.0)]
    clusters = [clus(len(big)), clus(len(piece)), clus(len(other))]
    info = [(clusters[0], V, F, (0.0, 0.0, 0.0), big), (clusters[1], small_V, small_F, (0.0, 0.45, 0.0), piece),
            (clusters[2], small_V, small_F, (0.0, 2.0, 0.0), other)]
    kept, unid = drop_duplicates(objects, [], {id(o): i for o, i in zip(objects, info)}, ReconstructSettings())
    assert kept == [objects[0], objects[2]]
    assert unid == [clusters[1]] and clusters[1].reason == "on the fitted Table_3"


def test_second_piece_of_a_group_in_the_place_of_another_is_dropped_a_chair_under_a_table_stays():
    """Two tables cannot stand in one place: a small table fitted at the centre of a fitted
    big one (its base clustered apart, fitted as a table of its own; its points are not on
    the big table's mesh, which put the legs elsewhere) is reported; a chair standing under
    the big table is another group and stays, as does a table half a metre beside it."""
    from types import SimpleNamespace

    from scan_to_cad.addon.reconstruct import Cluster, drop_duplicates, footprint_overlap

    big_V, big_F = standin_evaluate("Table_3", np.array([1.4, 1.3, 0.75, 0.08]))
    big = scan_mesh(big_V, big_F, (0.0, 0.0, 0.0), seed=1)
    small_V, small_F = standin_evaluate("Table_3", np.array([0.6, 0.5, 0.55, 0.06]))
    base = scan_mesh(small_V, small_F, (0.3, 0.02, 0.01), seed=2)
    chair_V, chair_F = standin_evaluate("Chair_2", load_registry().get("Chair_2").defaults)
    chair = scan_mesh(chair_V, chair_F, (0.0, 0.1, 0.0), seed=3)
    beside = scan_mesh(small_V, small_F, (0.0, 1.3, 0.0), seed=4)
    assert footprint_overlap(small_V, (0.3, 0.02, 0.01), big_V, (0.0, 0.0, 0.0)) == 1.0
    assert footprint_overlap(small_V, (0.0, 1.3, 0.0), big_V, (0.0, 0.0, 0.0)) < 0.5

    def obj(n, x, y, name, group):
        return SimpleNamespace(n_points=n, position=np.array([x, y, 0.0]), class_name=name, group=group, fit="close")

    def clus(n):
        return Cluster(np.zeros(3), np.zeros(3), np.ones(3), n, np.arange(n), True)

    objects = [obj(len(big), 0, 0, "Table_3", "tables"), obj(len(base), 0.02, 0.01, "Table_3", "tables"),
               obj(len(chair), 0.1, 0, "Chair_2", "chairs"), obj(len(beside), 1.3, 0, "Table_3", "tables")]
    clusters = [clus(o.n_points) for o in objects]
    info = [(clusters[0], big_V, big_F, (0.0, 0.0, 0.0), big),
            (clusters[1], small_V, small_F, (0.3, 0.02, 0.01), base),
            (clusters[2], chair_V, chair_F, (0.0, 0.1, 0.0), chair),
            (clusters[3], small_V, small_F, (0.0, 1.3, 0.0), beside)]
    kept, unid = drop_duplicates(objects, [], {id(o): i for o, i in zip(objects, info)}, ReconstructSettings())
    assert kept == [objects[0], objects[2], objects[3]]
    assert unid == [clusters[1]] and clusters[1].reason == "in the place of the fitted Table_3"


def test_doubtful_fits_are_reported_unless_the_network_chose_them_confidently():
    """A rough fit (few points within icp_inlier_distance) of a class the network did
    not name with confidence is clutter that some template happens to fit: reported,
    not placed. The network's own confident choice stays even when it fits roughly (a
    real Kinect chair at 20 mm noise)."""
    from types import SimpleNamespace

    from scan_to_cad.addon.reconstruct import Cluster, FittedObject, drop_doubtful

    def obj(fitness, cls, net, conf):
        o = SimpleNamespace(fitness=fitness, class_name=cls, network_class=net, confidence=conf,
                            deviations=np.array([0.01, 0.02, 0.04, 0.08], np.float32))
        o.named_by_network = FittedObject.named_by_network.fget(o)  # the real predicate
        return o

    objects = [obj(0.78, "Chair_4", "Table_5", 0.12),   # chosen by its fit over the network's word
               obj(0.76, "Chair_4", "Chair_4", 1.00),   # the network's confident choice
               obj(0.95, "Chair_2", "Chair_1", 0.30),   # a runner-up, but a close fit
               obj(0.70, "Chair_2", "Chair_2", 0.55),   # the network's choice, unsure
               obj(0.80, "Robot", "Chair_2", 1.00)]     # another model's template
    clusters = [Cluster(np.zeros(3), np.zeros(3), np.ones(3), 4, np.arange(4), True) for _ in objects]
    info = {id(o): (c, None, None, None, None) for o, c in zip(objects, clusters)}
    kept, unid = drop_doubtful(objects, [], info, ReconstructSettings())
    assert kept == [objects[1], objects[2]]
    assert unid == [clusters[0], clusters[3], clusters[4]]
    assert all(c.reason == "doubtful fit" and c.fit_share == 0.75 for c in unid)
    kept, unid = drop_doubtful(objects, [], info, ReconstructSettings(doubtful_fitness=0.0))
    assert kept == objects and unid == []


class PartialPredictor:
    """Names every cluster a pedestal table (Table_3, 0.9), the chair a far second, with
    every class's true parameters: what the network says of a chair's seat and back
    without the legs under them."""
    name = "furniture"
    seen = 0  # clouds asked about

    def predict(self, clouds, variants=1):
        self.seen += len(clouds)
        out = []
        for c in clouds:  # the chair's parameters: those of the chair of that height
            chair = min(TRUTH[1:], key=lambda t: abs(standin_evaluate(*t[:2])[0][:, 2].max() - c[:, 2].max()))
            every = {"Table_3": TRUTH[0][1], "Chair_2": chair[1]}
            out.append(Prediction("Table_3", 0.9, TRUTH[0][1], np.array([0.9, 0.005]), every))
        return out


def _floating_scene(seed=0, noise=0.002):
    """Floor, a wall, TRUTH's table standing, its first chair seen only above 0.3 m (the
    legs in the shadow of the seat) and a 0.3 m box held 0.5 m up (on a wall shelf that
    was not scanned)."""
    rng = np.random.default_rng(seed)
    fl = rng.uniform([-2.5, -2.5], [2.5, 2.5], (60000, 2))
    wall = rng.uniform([-2.5, 0.0], [2.5, 2.5], (30000, 2))
    parts = [np.column_stack([fl, rng.normal(0, noise, len(fl))]),
             np.column_stack([np.full(len(wall), -2.5) + rng.normal(0, noise, len(wall)), wall])]
    for k, (name, params, pose) in enumerate(TRUTH[:2]):
        pts = scan_mesh(*standin_evaluate(name, params), pose, seed=seed + k, noise=noise)
        parts.append(pts if name == "Table_3" else pts[pts[:, 2] > 0.3])
    V, F = mesh([box(-0.15, 0.15, -0.15, 0.15, 0.5, 0.8)])
    parts.append(scan_mesh(V, F, (0.0, *CLUTTER), seed=seed + 9, noise=noise))
    return np.concatenate(parts)


def test_floating_chair_is_fitted_standing_on_the_floor():
    """A cluster that does not reach the floor is fitted as a template standing on it whose
    lower part went unseen: every class is tried (the network calls it a table), the
    chair's seat and back fit the chair, placed on the floor where it stands. The box
    held up fits nothing that well and stays unidentified."""
    pts = _floating_scene()
    res = reconstruct(pts, PartialPredictor(), standin_evaluate, ReconstructSettings(refine=False))
    by_class = {o.class_name: o for o in res.objects}
    assert sorted(by_class) == ["Chair_2", "Table_3"], [(o.class_name, o.position) for o in res.objects]
    chair, (_, _, pose) = by_class["Chair_2"], TRUTH[1]
    assert not chair.touches_floor and chair.network_class == "Table_3"
    assert np.linalg.norm(chair.position - [pose[1], pose[2], 0.0]) < 0.05
    assert yaw_error_deg(math.radians(chair.yaw_deg), pose[0], 1) < 5.0
    assert by_class["Table_3"].touches_floor
    box = [u for u in res.unidentified if np.linalg.norm(u.center[:2] - CLUTTER) < 0.2]
    assert len(box) == 1 and not box[0].touches_floor and box[0].reason
    # Asked to fit standing clusters only, the chair is reported, not fitted.
    res = reconstruct(pts, PartialPredictor(), standin_evaluate,
                      ReconstructSettings(refine=False, require_floor_contact=True))
    assert [o.class_name for o in res.objects] == ["Table_3"]
    assert sum(u.reason == "does not touch the floor" for u in res.unidentified) == 2


def test_standing_cluster_no_likely_class_fits_tries_every_class():
    """The network names the chairs pedestal tables with confidence, the chair below
    candidate_probability: the table fits them poorly, so every class is tried on them
    and the chair wins. Without the retry they stay unidentified as poor fits."""
    pts = make_scene()
    settings = ReconstructSettings(refine=False)
    model = PartialPredictor()
    res = reconstruct(pts, model, standin_evaluate, settings)
    chairs = [o for o in res.objects if o.class_name == "Chair_2"]
    assert len(chairs) == 2 and all(o.network_class == "Table_3" for o in chairs)
    # The retry reuses the first round's predictions: the network saw each cluster once.
    assert model.seen == len(res.objects) + len(res.unidentified)
    assert all(o.fitness >= settings.every_class_min_fitness for o in chairs)
    for _, _, pose in TRUTH[1:]:
        assert min(np.linalg.norm(o.position[:2] - pose[1:]) for o in chairs) < 0.05
    assert not any(np.linalg.norm(o.position[:2] - CLUTTER) < 0.3 for o in res.objects)
    settings.poor_fit_every_class = False
    res = reconstruct(pts, PartialPredictor(), standin_evaluate, settings)
    assert [o.class_name for o in res.objects] == ["Table_3"]


class PartialPredictor3(PartialPredictor):
    """PartialPredictor with a third class among the parameter sets: a low-backed chair."""

    def predict(self, clouds, variants=1):
        out = super().predict(clouds, variants)
        tc = load_registry().get("Chair_1")
        for p in out:
            p.all_params["Chair_1"] = tc.lows + 0.5 * (tc.highs - tc.lows)
            p.probabilities = np.array([0.9, 0.005, 0.002])
        return out


def test_every_class_retry_finishes_only_the_best_coarse_classes(monkeypatch):
    """With two classes new to a chair in the every-class retry (it and a low-backed
    chair), every_class_polish = 1 finishes only the one whose coarse starts rank
    first: the chair. The objects are those of finishing every class (0), with fewer
    fine ICP runs, and the unfinished class is listed at its coarse score."""
    from scan_to_cad.addon import fitting

    polished = []
    orig = fitting.CoarsePlacement.polish
    monkeypatch.setattr(fitting.CoarsePlacement, "polish", lambda self: polished.append(self) or orig(self))
    pts = make_scene()
    runs = {}
    for n in (0, 1):
        polished.clear()
        res = reconstruct(pts, PartialPredictor3(), standin_evaluate,
                          ReconstructSettings(refine=False, every_class_polish=n))
        runs[n] = (res, len(polished))
    (all_, n_all), (one, n_one) = runs[0], runs[1]
    assert _placed(all_) == _placed(one)
    chairs = [o for o in one.objects if o.class_name == "Chair_2"]
    assert len(chairs) == 2 and all(o.network_class == "Table_3" for o in chairs)
    assert n_one <= n_all - 2  # the low-backed chair left unfinished on both chairs
    for o in chairs:
        tried = {n: s for n, _, s in o.classes_tried}
        assert set(tried) == {"Chair_2", "Chair_1"} and tried["Chair_2"] < tried["Chair_1"]


def test_size_compatible_screens_classes_before_placing():
    from scan_to_cad.addon.reconstruct import size_compatible
    s = ReconstructSettings()
    chair = standin_evaluate(*TRUTH[1][:2])[0]           # 0.46 x 0.44 x 0.95 m
    ext = chair.max(0) - chair.min(0)
    assert size_compatible(ext.copy(), chair, s)
    assert not size_compatible(np.array([2.0, 0.8, 0.9]), chair, s)     # far wider
    assert not size_compatible(np.array([ext[0], ext[1], 0.3]), chair, s)  # too low, standing ...
    assert size_compatible(np.array([ext[0], ext[1], 0.3]), chair, s, standing=False)  # ... not floating
    assert not size_compatible(np.array([ext[0], ext[1], 1.8]), chair, s, standing=False)


def test_segment_is_the_first_half_of_reconstruct(scene):
    """segment() cuts the scene into the clusters reconstruct() fits, and network_clouds()
    gives the very clouds the network is handed, with their rows of the points."""
    pts = scene.copy()
    settings = ReconstructSettings()
    seg = segment(pts, settings)
    assert np.array_equal(pts, scene)  # the points are left alone
    rec = _Recorder()
    res = reconstruct(pts, rec, standin_evaluate, settings)
    assert len(seg.built) == len(TRUTH) + 1  # two objects and the clutter box
    clouds, rows = network_clouds(seg, seg.built, np.random.default_rng(settings.seed))
    assert len(clouds) == len(rows) == len(seg.built) and len(rec.seen) >= len(clouds)
    for c, r, s, (cl, _, local) in zip(clouds, rows, rec.seen, seg.built):
        assert np.array_equal(c, s)                                   # what reconstruct() handed on
        assert np.allclose(c, pts[seg.valid_idx[r]] @ seg.R.T + seg.t)  # levelled rows of the input
        assert len(c) <= settings.max_points_per_cluster
        assert np.array_equal(cl.point_indices, seg.valid_idx[local])
    assert res.timings.keys() >= {"preprocess", "floor", "planes", "cluster"}


def _placed(res) -> list:
    """The fitted objects' classes and positions, to compare two reconstructions."""
    return sorted((o.class_name, tuple(np.round(o.position, 6))) for o in res.objects)


class FrameBoundChair:
    """A one-class, frame-bound stand-in (like the robot model: no canonical yaw, so it
    sees each cluster in its footprint frames): records the height of every cloud it is
    asked about and answers Chair_2 at its defaults."""
    name = "framebound"
    settings = {"canonical_yaw": False}

    def __init__(self):
        self.heights: list[float] = []
        self.defaults = load_registry().get("Chair_2").defaults

    def predict(self, clouds, variants=1):
        self.heights += [float(c[:, 2].max()) for c in clouds]
        return [Prediction("Chair_2", 1.0, self.defaults) for _ in clouds]


def test_frame_bound_model_runs_only_where_the_others_fit_poorly(scene):
    # cascade_score: the frame-bound model (the robot) sees only the clusters none of
    # the furniture model's candidates fits within it: here the clutter box (0.3 m tall,
    # a low-confidence guess of the stand-in), not the three pieces the furniture fits.
    runs = {}
    for cascade in (0.0, ReconstructSettings().cascade_score):
        fb = FrameBoundChair()
        res = reconstruct(scene, {"furniture": HeightPredictor(TRUTH), "framebound": fb}, standin_evaluate,
                          ReconstructSettings(cascade_score=cascade))
        runs[cascade] = (fb.heights, res)
    every, cascaded = runs[0.0], runs[ReconstructSettings().cascade_score]
    assert max(every[0]) > 0.7 and min(every[0]) < 0.35  # off: every cluster, the table too
    assert cascaded[0] and max(cascaded[0]) < 0.35 and len(cascaded[0]) < len(every[0])
    # The same objects either way (the frame-bound model's chair loses where furniture fits).
    for res in (every[1], cascaded[1]):
        check_objects(res)
    assert _placed(every[1]) == _placed(cascaded[1])
    # The clutter box got the frame-bound model's chair tried on it, as before.
    assert any(n == "Chair_2" for n, _, _ in cascaded[1].unidentified[0].tried)


def test_a_hopeless_placement_is_not_refined(monkeypatch):
    """min_fitness_to_refine: a placed fit with fewer than that share of its points within
    reject_distance is reported as a poor fit without a refinement (none such was kept in
    the tuning rooms); the fits worth keeping are refined and kept as before."""
    import scan_to_cad.addon.reconstruct.rounds as rc  # where the rounds look refine_fit up

    class AlwaysTable:  # names every cluster a table: the chairs and the box fit it poorly
        name = "furniture"

        def predict(self, clouds, variants=1):
            return [Prediction("Table_3", 0.99, TRUTH[0][1]) for _ in clouds]

    starts = []
    real = rc.refine_fit

    def counting(*args, **kw):
        starts.append(args[1])
        return real(*args, **kw)

    monkeypatch.setattr(rc, "refine_fit", counting)
    pts = make_scene()
    runs = {}
    for share in (0.0, 0.4):
        starts.clear()
        res = reconstruct(pts, AlwaysTable(), standin_evaluate,
                          ReconstructSettings(min_fitness_to_refine=share, poor_fit_every_class=False))
        runs[share] = (len(starts), res)
    assert runs[0.4][0] < runs[0.0][0]
    assert _placed(runs[0.4][1]) == _placed(runs[0.0][1]) and [o.class_name for o in runs[0.4][1].objects] == ["Table_3"]
    assert [o.mean_dev for o in runs[0.4][1].objects] == [o.mean_dev for o in runs[0.0][1].objects]
    assert sum(c.reason == "poor fit" for c in runs[0.4][1].unidentified) >= 2


def test_a_scan_in_millimetres_gets_a_unit_hint_and_an_empty_scene_says_why():
    """A room in millimetres is 1000x too large: nothing is fitted, and the messages say why
    and suggest the unit."""
    from scan_to_cad.addon.reconstruct import Cluster
    from scan_to_cad.addon.reconstruct.verdicts import unit_hint, why_empty

    assert "import it with the unit cm or mm" in unit_hint(np.array([5000.0, 4000.0, 2500.0]))
    assert unit_hint(np.array([5.0, 4.0, 2.5])) is None
    assert "in metres" in unit_hint(np.array([0.005, 0.004, 0.003]))
    pts = make_scene()
    res = reconstruct(pts * 1000.0, HeightPredictor(TRUTH), standin_evaluate)
    assert not res.objects
    assert any("import it with the unit cm or mm" in m for m in res.messages), res.messages
    c = Cluster(np.zeros(3), np.zeros(3), np.ones(3), 10, np.arange(10), True, reason="poor fit",
                furniture_probability=0.1)
    line = why_empty([c, c, Cluster(np.zeros(3), np.zeros(3), np.ones(3), 5, np.arange(5), True,
                                    reason="low confidence")], {"too_small": 2}, ReconstructSettings())
    assert line == ("Clusters were found but none was fitted: 2 poor fit, not furniture by the gate, "
                    "1 low confidence, 2 too small")


@pytest.mark.parametrize("roll_deg", [0.0, 60.0, 180.0])
def test_a_rolled_camera_frame_is_levelled_upright(roll_deg):
    """A frame in its camera's own coordinates (x right, y down, z forward), the camera
    rolled about its viewing axis: the floor found is the true floor (up within 3 deg)."""
    from scan_to_cad.addon.reconstruct import voxel_downsample
    from scan_to_cad.addon.reconstruct.floor import level_scan
    from scan_to_cad.addon.scanner import look_at

    world = make_scene()
    to_cam = np.linalg.inv(look_at(np.array([0.3, -2.6, 1.4]), np.array([0.0, 0.2, 0.3])))
    cam = world @ to_cam[:3, :3].T + to_cam[:3, 3]
    cam = cam[(cam[:, 2] > 0.3) & (np.hypot(cam[:, 0], cam[:, 1]) < 0.7 * cam[:, 2])]  # the view cone
    a = np.radians(roll_deg)
    Rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    vox, _ = voxel_downsample(cam @ Rz.T, 0.02)
    R, _, _, found, _ = level_scan(vox, ReconstructSettings())
    up_true = Rz @ to_cam[:3, :3] @ np.array([0.0, 0.0, 1.0])
    assert found
    assert np.degrees(np.arccos(np.clip(up_true @ R.T[:, 2], -1, 1))) < 3.0
