"""tools/bench_real.py's pieces on tiny cases (no Blender, no models): the split, the
upright placement, the fused scan, the scoring; and the scanner helpers it added."""
from __future__ import annotations

import os
from types import SimpleNamespace

import numpy as np
import pytest

from scan_to_cad.addon import scanner
from scan_to_cad.tools import bench_real as br


def need_realdev():
    if not br.have_realdev():
        pytest.skip("../shared/realdev is not present")


# ---------------------------------------------------------------- split
def test_split_is_recorded_deterministic_and_disjoint():
    need_realdev()
    gt = br.load_gt()
    a, b = br.split_realdev(gt), br.split_realdev(gt)
    assert a == b
    assert a == {k: sorted(v) for k, v in br.SPLIT.items()}
    tun, rep = set(a["tuning"]), set(a["reporting"])
    assert not tun & rep
    meshes = {n for n in gt if n != "scan"}
    assert tun | rep == meshes
    for half in (tun, rep):  # both halves hold every stratum
        assert {br.stratum(gt[n]) for n in half} == {"armchairs", "chairs", "tables", "sofas"}


def test_split_constant_is_disjoint_without_data():
    assert not set(br.SPLIT["tuning"]) & set(br.SPLIT["reporting"])
    assert len(br.SPLIT["tuning"]) + len(br.SPLIT["reporting"]) == 27


# ---------------------------------------------------------------- placement
@pytest.mark.parametrize("up", ["z", "y", "x"])
def test_upright_puts_up_axis_on_z_and_the_lowest_point_on_the_floor(up):
    rng = np.random.default_rng(1)
    V = rng.uniform(-1, 1, (200, 3)) * np.array([0.3, 0.4, 0.5]) + 2.0
    k = "xyz".index(up)
    V[:, k] *= 3.0  # the tallest extent along the up axis
    W = br.upright(V, up, yaw_deg=33.0)
    assert abs(W[:, 2].min()) < 1e-9
    assert np.ptp(W[:, 2]) == pytest.approx(np.ptp(V[:, k]))
    lo, hi = W.min(axis=0), W.max(axis=0)
    assert abs(lo[0] + hi[0]) < 1e-9 and abs(lo[1] + hi[1]) < 1e-9


def test_upright_on_a_realdev_mesh():
    need_realdev()
    gt = br.load_gt()
    name = "polyhaven_painted_wooden_stool.ply"  # up y in gt.json
    V, _ = br.load_mesh(os.path.join(br.REALDEV, "meshes", name))
    W = br.upright(V, gt[name]["up"])
    assert abs(W[:, 2].min()) < 1e-9
    height = gt[name]["bbox_max"][1] - gt[name]["bbox_min"][1]
    assert np.ptp(W[:, 2]) == pytest.approx(height, abs=0.01)


# ---------------------------------------------------------------- scanners
def test_kinect_quantise_steps_grow_with_range():
    z = np.array([0.0, 1.0, 1.0005, 3.0, 3.004])
    q = scanner.kinect_quantise(z)
    assert q[0] == 0.0
    assert np.all(np.abs(q[1:] - z[1:]) < 0.02)
    zz = np.linspace(0.8, 3.5, 2000)
    steps = np.diff(np.unique(scanner.kinect_quantise(zz)))
    assert steps[-1] > 5 * steps[0]


def test_depth_image_of_a_wall():
    V, F = br.quad([-3, 2, -3], [3, 2, -3], [3, 2, 3], [-3, 2, 3])  # a wall at y = 2
    pose = scanner.look_at([0, 0, 0], [0, 1, 0])
    d = scanner.depth_image(V, F, pose, "kinect", np.random.default_rng(0), noise=False, grazing=False)
    assert d.shape == (480, 640)
    assert np.allclose(d[d > 0], 2.0, atol=1e-4) and (d > 0).mean() > 0.99


def test_fused_scan_points_lie_near_the_mesh_surface():
    import open3d as o3d

    box = br.box_mesh([-0.25, -0.25, 0.0], [0.25, 0.25, 0.7])
    V, F = br.merge([box] + br.room_shell(2.0, walls=False))
    rng = np.random.default_rng(3)
    poses = scanner.random_sensor_poses(rng, [0, 0, 0.35], n=4, distance=(1.4, 1.8), height=(1.0, 1.6))
    bounds = (np.array([-0.6, -0.6, -0.05]), np.array([0.6, 0.6, 0.9]))
    pts, info = scanner.fused_scan(V, F, poses, "kinect", rng, voxel=0.02, bounds=bounds)
    assert info["n_points"] == len(pts) > 1000
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    dist = scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
    assert np.median(dist) < 0.01 and np.percentile(dist, 95) < 0.03
    assert (pts[:, 2] > 0.3).sum() > 100  # the box, not only the floor


def test_scan_scene_is_seeded():
    box = br.box_mesh([-0.2, -0.2, 0.0], [0.2, 0.2, 0.5])
    V, F = br.merge([box] + br.room_shell(2.0))
    bounds = (np.array([-0.5, -0.5, -0.05]), np.array([0.5, 0.5, 0.7]))
    a = br.scan_scene(V, F, "kinect1", br.case_rng("x", "kinect1"), np.array([0, 0, 0.25]), 1.4, bounds, quick=True)
    b = br.scan_scene(V, F, "kinect1", br.case_rng("x", "kinect1"), np.array([0, 0, 0.25]), 1.4, bounds, quick=True)
    assert np.array_equal(a, b) and len(a) > 1000


# ---------------------------------------------------------------- scoring
class _Reg:
    groups = {"Chair_1": "chairs", "Table_1": "tables"}

    def get(self, name):
        return SimpleNamespace(group=self.groups[name])


def _obj(cls, group, xy):
    return SimpleNamespace(class_name=cls, group=group, position=np.array([xy[0], xy[1], 0.0]))


def _cluster(xy, reason, guess, share=0.6):
    return SimpleNamespace(center=np.array([xy[0], xy[1], 0.4]), reason=reason, best_class=guess,
                           best_confidence=0.9, fit_share=share, n_points=500, size=np.array([0.5, 0.5, 0.9]))


def _truth(name, group, xy, armchair=False, radius=br.RADIUS):
    return {"name": name, "group": group, "subtype": "", "armchair": armchair, "centre": [xy[0], xy[1], 0.45],
            "radius": radius, "up": [0.0, 0.0, 1.0]}


def test_score_counts_right_and_wrong_group_misses_and_false_fits():
    res = SimpleNamespace(
        objects=[_obj("Chair_1", "chairs", (0.1, 0.0)),      # right group, 10 cm off: hit
                 _obj("Chair_1", "chairs", (2.0, 0.05)),     # a chair on the table: wrong group
                 _obj("Table_1", "tables", (-3.0, -3.0))],   # nothing there: a false fit
        unidentified=[_cluster((4.0, 0.1), "poor fit", "Chair_1", 0.7)],
        dropped={})
    truths = [_truth("chair", "chairs", (0.0, 0.0), armchair=True), _truth("table", "tables", (2.0, 0.0)),
              _truth("armchair", "chairs", (4.0, 0.0), armchair=True), _truth("stool", "chairs", (6.0, 0.0))]
    s = br.score(res, truths, _Reg())
    t = s["truth"]
    assert t["chair"]["status"] == "hit" and t["chair"]["dist_cm"] == pytest.approx(10.0)
    assert t["table"]["status"] == "wrong group" and t["table"]["why"]["kind"] == "wrong group"
    assert t["armchair"]["status"] == "miss"
    why = t["armchair"]["why"]
    assert why["kind"] == "poor fit" and why["best_guess"] == "Chair_1" and why["guess_group_right"]
    assert why["fit_share"] == pytest.approx(0.7)
    assert t["stool"]["status"] == "miss" and t["stool"]["why"]["kind"] == "never clustered"
    assert [f["class"] for f in s["false_fits"]] == ["Table_1"]
    summary = br.summarise([{"half": "tuning", "kind": "mesh", "mode": "kinect1", **s}])["tuning/mesh/kinect1"]
    assert (summary["hits"], summary["total"]) == (1, 4)
    assert summary["armchairs"] == (1, 2)
    assert summary["wrong_group"] == 1 and summary["false_fits"] == 1
    assert summary["miss_reasons"] == {"wrong group": 1, "poor fit": 1, "never clustered": 1}


def test_score_right_group_is_preferred_and_one_to_one():
    res = SimpleNamespace(objects=[_obj("Table_1", "tables", (0.05, 0.0)), _obj("Chair_1", "chairs", (0.15, 0.0))],
                          unidentified=[], dropped={})
    s = br.score(res, [_truth("chair", "chairs", (0.0, 0.0))], _Reg())
    assert s["truth"]["chair"]["status"] == "hit" and s["truth"]["chair"]["fitted"] == "Chair_1"
    assert [f["class"] for f in s["false_fits"]] == ["Table_1"]


def test_score_sofa_chair_or_nothing_is_right_a_table_is_wrong():
    sofa = _truth("sofa", "sofas", (0.0, 0.0), radius=1.2)
    reg = _Reg()
    none = br.score(SimpleNamespace(objects=[], unidentified=[], dropped={}), [sofa], reg)
    chair = br.score(SimpleNamespace(objects=[_obj("Chair_1", "chairs", (0.5, 0.3))], unidentified=[], dropped={}),
                     [sofa], reg)
    table = br.score(SimpleNamespace(objects=[_obj("Table_1", "tables", (-0.6, 0.2))], unidentified=[], dropped={}),
                     [sofa], reg)
    assert none["truth"]["sofa"]["status"] == "nothing"
    assert chair["truth"]["sofa"]["status"] == "approximate chair" and not chair["false_fits"]
    assert table["truth"]["sofa"]["status"] == "wrong: table"
    s = br.summarise([{"half": "h", "kind": "mesh", "mode": m, **r} for m, r in
                      (("a", none), ("a", chair), ("a", table))])["h/mesh/a"]
    assert (s["sofas_ok"], s["sofas"]) == (2, 3)


def test_score_tilted_up_and_ignore_zones():
    """Realdata truths live in camera frames: the distance is taken across the truth's up."""
    up = np.array([0.0, -1.0, 0.0])  # y down is the camera's convention: up is -y
    res = SimpleNamespace(objects=[_obj("Chair_1", "chairs", (0.0, 0.0)), _obj("Table_1", "tables", (3.0, 0.0))],
                          unidentified=[], dropped={})
    res.objects[0].position = np.array([0.1, 0.9, 2.0])  # on the floor, 0.9 m below the camera
    res.objects[1].position = np.array([3.0, 0.9, 2.0])
    truth = {"name": "c", "group": "chairs", "subtype": "", "armchair": False, "centre": [0.0, 0.5, 2.05],
             "radius": 0.25, "up": up.tolist()}
    zone = {"centre": [3.0, 0.2, 2.0], "radius": 0.3, "label": "?", "up": up.tolist()}
    s = br.score(res, [truth], _Reg(), ignore=[zone])
    assert s["truth"]["c"]["status"] == "hit"
    assert not s["false_fits"] and [f["class"] for f in s["ignored"]] == ["Table_1"]


def test_realdata_truth_is_well_formed():
    for name, t in br.REALDATA_TRUTH.items():
        assert name.endswith(".pcd")
        assert abs(np.linalg.norm(t["up"]) - 1.0) < 0.01
        assert t["objects"], name
        for o in t["objects"]:
            assert o["group"] in ("chairs", "tables") and len(o["centre"]) == 3 and 0.1 <= o["radius"] <= 0.6


def test_markdown_section_replaces_only_its_markers(tmp_path):
    p = tmp_path / "results.md"
    p.write_text("# head\n\n<!-- other:start -->\nkeep\n<!-- other:end -->\n", encoding="utf-8")
    br.write_markdown("first", str(p))
    br.write_markdown("second", str(p))
    text = p.read_text(encoding="utf-8")
    assert "keep" in text and "second" in text and "first" not in text
    assert text.count(br.MARK_START) == 1 and text.count(br.MARK_END) == 1


def test_main_exits_cleanly_without_shared(monkeypatch, capsys):
    monkeypatch.setattr(br, "REALDEV", "/nonexistent/realdev")
    assert br.main(["--parts", "meshes"]) == 0
    assert "absent" in capsys.readouterr().out


def test_markdown_detail_goes_beside_the_summary(tmp_path):
    p = tmp_path / "results.md"
    p.write_text("# head\n", encoding="utf-8")
    br.write_markdown("| summary |\n\nPer mesh, tuning half:\n\n| detail |", str(p))
    text, detail = p.read_text(encoding="utf-8"), (tmp_path / "results_real.md").read_text(encoding="utf-8")
    assert "| summary |" in text and "| detail |" not in text and "(results_real.md)" in text
    assert "| summary |" in detail and "| detail |" in detail
    assert not list(tmp_path.glob("*.tmp"))
