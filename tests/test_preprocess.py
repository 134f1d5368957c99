"""The shared preprocessing: shapes, invariances, determinism, failures."""
import numpy as np
import pytest

from scan_to_cad.addon.errors import ScanToCADError
from scan_to_cad.addon.preprocess import (DEFAULT_SETTINGS, SUBSET_POINTS, VARIANT_KEEP, canonical_rotation,
                                          preprocess, preprocess_batch, preprocess_points, preprocess_variants,
                                          resolve_settings, subset_count, variant_points)


def chair_like(seed: int = 0, n: int = 3000) -> np.ndarray:
    """An asymmetric object: a 0.9 x 0.5 seat slab plus a back at +y, (n, 3)."""
    rng = np.random.default_rng(seed)
    seat = rng.uniform([-0.45, -0.25, 0.40], [0.45, 0.25, 0.45], (n * 2 // 3, 3))
    back = rng.uniform([-0.45, 0.20, 0.45], [0.45, 0.25, 0.95], (n - len(seat), 3))
    return np.concatenate([seat, back])


def yaw(points: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return points @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T


def test_shapes_and_dtypes():
    p = preprocess(chair_like())
    g, ch = DEFAULT_SETTINGS["grid"], len(DEFAULT_SETTINGS["channels"])
    assert p.voxels.shape == (ch, g, g, g) and p.voxels.dtype == np.float32
    assert p.size.shape == (7,) and p.size.dtype == np.float32
    assert p.center.shape == (3,) and p.rotation.shape == (3, 3)
    assert 0.0 <= p.voxels.min() and p.voxels.max() <= 1.0
    assert p.voxels[0].sum() > 50  # occupancy
    v, s = preprocess_batch([chair_like(1), chair_like(2, 500)])
    assert v.shape == (2, ch, g, g, g) and s.shape == (2, 7)
    pts, size = preprocess_points(chair_like(), 256)
    assert pts.shape == (256, 3) and pts.dtype == np.float32 and size.shape == (7,)


def test_size_vector_is_metric_extent():
    p = preprocess(chair_like(), {"z_reference": "min"})
    xmax, xmin, d = p.size[:3], p.size[3:6], p.size[6]
    # major horizontal axis (0.9 m) onto x, floor at z = 0, footprint centred
    np.testing.assert_allclose(xmax - xmin, [0.9, 0.5, 0.55], atol=0.01)
    assert abs(xmin[2] - 0.0) < 1e-6
    np.testing.assert_allclose(xmax[:2], -xmin[:2], atol=1e-6)
    assert abs(d - np.linalg.norm(xmax - xmin)) < 1e-5


@pytest.mark.parametrize("angle", [0.3, 1.7, np.pi, -2.5])
@pytest.mark.parametrize("z_reference,dz", [("floor", 0.0), ("min", 0.7)])
def test_invariant_to_translation_and_yaw(angle, z_reference, dz):
    base = chair_like()
    s = {"z_reference": z_reference}
    a = preprocess(base, s)
    b = preprocess(yaw(base, angle) + [3.0, -2.0, dz], s)
    np.testing.assert_allclose(b.size, a.size, atol=1e-5)
    # voxel boundaries may move by float rounding for a few points only
    assert np.abs(b.voxels - a.voxels).sum() < 1e-3 * a.voxels.size
    # the recovered transform maps the input onto the canonical frame
    canon = (yaw(base, angle) + [3.0, -2.0, dz] - b.center) @ b.rotation.T
    canon0 = (base - a.center) @ a.rotation.T
    np.testing.assert_allclose(canon, canon0, atol=1e-6)


def test_floor_reference_keeps_the_height_of_a_cut_cloud():
    """A cluster whose lowest 3 cm the floor removal cut keeps its height above the floor
    (z_reference "floor"); measured from its lowest point ("min") it shrinks by 3 cm."""
    base = chair_like() - [0.0, 0.0, 0.40]  # standing on the floor
    cut = base[base[:, 2] >= 0.03]
    full = preprocess(base)
    floor, low = preprocess(cut), preprocess(cut, {"z_reference": "min"})
    assert abs(floor.size[2] - full.size[2]) < 1e-6 and abs(floor.center[2]) < 1e-12
    assert abs(low.size[2] - (full.size[2] - 0.03)) < 0.01
    # a cloud reaching below the floor (noise) is measured from its lowest point
    sunk = preprocess(base - [0.0, 0.0, 0.01])
    assert abs(sunk.center[2] - (base[:, 2].min() - 0.01)) < 1e-9 and abs(sunk.size[5]) < 1e-6
    with pytest.raises(ScanToCADError, match="z_reference"):
        preprocess(base, {"z_reference": "lowest"})


def test_rotation_is_proper_and_about_z():
    rng = np.random.default_rng(3)
    for _ in range(20):
        r = canonical_rotation(rng.normal(size=(200, 2)) * [2.0, 0.5])
        assert abs(np.linalg.det(r) - 1.0) < 1e-9
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
        np.testing.assert_allclose(r[2], [0, 0, 1])


def test_without_canonical_yaw_orientation_is_kept():
    base = chair_like()
    a = preprocess(base, {"canonical_yaw": False})
    b = preprocess(yaw(base, np.pi / 2), {"canonical_yaw": False})
    np.testing.assert_allclose(a.rotation, np.eye(3))
    np.testing.assert_allclose(a.size[0] - a.size[3], 0.9, atol=0.01)
    np.testing.assert_allclose(b.size[0] - b.size[3], 0.5, atol=0.01)
    assert np.abs(a.voxels - b.voxels).sum() > 10


def test_deterministic_and_input_untouched():
    pts = chair_like()
    keep = pts.copy()
    a, b = preprocess(pts), preprocess(pts)
    np.testing.assert_array_equal(a.voxels, b.voxels)
    np.testing.assert_array_equal(pts, keep)
    p1, _ = preprocess_points(pts, 100)
    p2, _ = preprocess_points(pts, 100)
    np.testing.assert_array_equal(p1, p2)


def test_non_finite_rows_ignored():
    pts = chair_like()
    bad = np.concatenate([pts, [[np.nan, 0, 0], [np.inf, 1, 1]]])
    np.testing.assert_array_equal(preprocess(bad).voxels, preprocess(pts).voxels)


def test_density_invariant_to_uniform_resampling():
    # occupancy of a dense cloud barely changes when half of the points are dropped
    pts = chair_like(n=20000)
    half = pts[::2]
    a, b = preprocess(pts), preprocess(half)
    occ_a, occ_b = a.voxels[0], b.voxels[0]
    assert (occ_a != occ_b).sum() < 0.05 * occ_a.sum()


@pytest.mark.parametrize("bad", [np.zeros((5, 3)), np.zeros((100, 2)), np.zeros(300),
                                 np.full((100, 3), np.nan)])
def test_bad_clouds_raise_user_error(bad):
    with pytest.raises(ScanToCADError):
        preprocess(bad)


def test_settings_validated():
    with pytest.raises(ScanToCADError):
        resolve_settings({"gird": 32})
    with pytest.raises(ScanToCADError):
        resolve_settings({"channels": ["colour"]})
    with pytest.raises(ScanToCADError):
        preprocess_batch([])
    p = preprocess(chair_like(), {"grid": 16, "channels": ["occupancy"]})
    assert p.voxels.shape == (1, 16, 16, 16)


def test_stray_points_do_not_stretch_the_size_vector():
    """Flying pixels metres away (as real and virtual depth scans have) are removed
    before G_r and the grid scale are measured; without the filter they would not be."""
    clean = chair_like(3)
    rng = np.random.default_rng(4)
    stray = rng.uniform([-2.0, -2.0, 0.0], [2.0, 2.0, 2.0], (40, 3))  # ~1.3% of the points
    noisy = np.concatenate([clean, stray])
    ref = preprocess(clean).size
    np.testing.assert_allclose(preprocess(noisy).size, ref, atol=0.02)
    raw = preprocess(noisy, {"outlier_neighbors": 0}).size
    assert np.abs(raw - ref).max() > 0.5


def test_variants_of_a_large_cloud_can_be_disjoint_subsets_each_cleaned_on_its_own():
    pts = chair_like(n=9000)
    pts[5] = np.nan  # ignored before anything is counted or drawn
    finite = pts[np.isfinite(pts).all(axis=1)]
    vs = preprocess_variants(pts, 4, subsets=True)
    assert [v.variant for v in vs] == ["subset"] * 4
    order = np.random.default_rng(0).permutation(len(finite))
    used = []
    for k, v in enumerate(vs):
        rows = np.sort(order[k * SUBSET_POINTS:(k + 1) * SUBSET_POINTS])
        used.append(rows)
        ref = preprocess(finite[rows])  # the subset, cleaned and prepared as one cloud
        np.testing.assert_array_equal(v.voxels, ref.voxels)
        np.testing.assert_array_equal(v.local, ref.local)
        assert SUBSET_POINTS * 0.9 < len(v.local) <= SUBSET_POINTS
    assert len(np.unique(np.concatenate(used))) == 4 * SUBSET_POINTS  # disjoint
    again = preprocess_variants(pts, 4, subsets=True)
    assert all(np.array_equal(a.voxels, b.voxels) for a, b in zip(vs, again))
    # as many as the cloud holds; below two subsets' worth, and without `subsets`, the copies
    assert [subset_count(n, 4) for n in (4095, 4096, 6500, 9000, 100000)] == [0, 2, 3, 4, 4]
    assert len(preprocess_variants(chair_like(n=6500), 4, subsets=True)) == 3
    small = preprocess_variants(chair_like(n=4000), 4, subsets=True)
    assert [v.variant for v in small] == ["cloud", "copy", "copy", "copy"]
    plain = preprocess_variants(pts, 4)
    assert [v.variant for v in plain] == ["cloud", "copy", "copy", "copy"]
    np.testing.assert_array_equal(plain[0].voxels, preprocess(pts).voxels)
    # one variant is the whole cloud, subsets or not
    one = preprocess_variants(pts, 1, subsets=True)
    assert len(one) == 1 and one[0].variant == "cloud"
    np.testing.assert_array_equal(one[0].voxels, preprocess(pts).voxels)


def test_variants_are_the_cloud_its_mirror_and_seeded_subsets():
    pts = chair_like()
    vs = preprocess_variants(pts, 4)
    assert len(vs) == 4
    first = preprocess(pts)
    np.testing.assert_array_equal(vs[0].voxels, first.voxels)
    np.testing.assert_array_equal(vs[0].size, first.size)
    # 1: the mirror in Y (exactly, so its canonical frame is the mirror of the cloud's)
    mirrored = pts * [1.0, -1.0, 1.0]
    np.testing.assert_array_equal(variant_points(pts, 1), mirrored)
    np.testing.assert_array_equal(vs[1].voxels, preprocess(mirrored).voxels)
    # 2 (not mirrored), 3 (mirrored): 80% of the points, jittered by millimetres, the same every time
    for k, src in ((2, pts), (3, mirrored)):
        q = variant_points(pts, k)
        assert len(q) == round(len(pts) * VARIANT_KEEP)
        nearest = np.sort(np.linalg.norm(q[:200, None, :] - src[None, :, :], axis=2), axis=1)[:, 0]
        assert nearest.max() < 0.012 and nearest.mean() > 1e-4
        np.testing.assert_array_equal(q, variant_points(pts, k))
    # the variants differ from the cloud, and from each other
    assert all(not np.array_equal(vs[0].voxels, v.voxels) for v in vs[1:])
    # without mirroring (a model not trained on mirrored clouds) every variant is a subset
    plain = variant_points(pts, 1, mirror=False)
    assert len(plain) == round(len(pts) * VARIANT_KEEP)
    assert np.sort(np.linalg.norm(plain[:200, None, :] - pts[None], axis=2), axis=1)[:, 0].max() < 0.012
    with pytest.raises(ScanToCADError):
        preprocess_variants(pts, 0)
