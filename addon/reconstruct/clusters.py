"""Clusters: DBSCAN of the levelled voxels, re-clustering of oversized or poorly fitting
clusters, and the merging of fragments and floating parts into their objects."""
from __future__ import annotations

import numpy as np

from .common import _group_indices, _pcd
from .settings import ReconstructSettings
from .verdicts import size_verdict, within_max_size


def cluster_points(points: np.ndarray, settings: ReconstructSettings) -> np.ndarray:
    """DBSCAN labels (m,) int32 of levelled points (m, 3); -1 = noise."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int32)
    labels = np.asarray(_pcd(points).cluster_dbscan(settings.cluster_eps, settings.cluster_min_points))
    return labels.astype(np.int32)


def split_oversized(points: np.ndarray, labels: np.ndarray, settings: ReconstructSettings,
                    rounds: int = 2) -> np.ndarray:
    """Re-cluster, with a tighter DBSCAN, every cluster too large to be furniture: two
    pieces of furniture 30 cm apart are often bridged by a haze of flying pixels
    (grazing rays over a table top), which is sparser than a surface. points (m, 3)
    levelled, labels (m,) -> labels (m,) (new labels above the old ones)."""
    out = labels.copy()
    eps, min_pts = settings.cluster_eps, settings.cluster_min_points
    for _ in range(rounds):
        eps, min_pts = 0.6 * eps, 2 * min_pts
        nxt = int(out.max()) + 1 if len(out) else 0
        changed = False
        for lab, idx in _group_indices(out).items():
            p = points[idx]
            size = p.max(0) - p.min(0)
            if within_max_size(size, settings):
                continue
            sub = _tight_dbscan(p, eps, min_pts, settings)
            if sub.max() < 1:
                continue
            out[idx] = np.where(sub >= 0, nxt + sub, -1)
            nxt += int(sub.max()) + 1
            changed = True
        if not changed:
            break
    return out


def split_cluster(points: np.ndarray, settings: ReconstructSettings) -> np.ndarray:
    """Labels (m,) of one cluster's levelled voxels re-clustered tighter (DBSCAN at 0.6 x
    cluster_eps with twice the core neighbours, then 0.36 x / four times if that
    leaves it whole), noise within cluster_eps of a piece joining it; -1 = noise."""
    eps, min_pts = settings.cluster_eps, settings.cluster_min_points
    sub = np.zeros(len(points), dtype=np.int64)
    for _ in range(2):
        eps, min_pts = 0.6 * eps, 2 * min_pts
        sub = _tight_dbscan(points, eps, min_pts, settings)
        if sub.max() >= 1:
            break
    return sub


def split_pieces(points: np.ndarray, settings: ReconstructSettings,
                 split: np.ndarray | None = None) -> np.ndarray:
    """A poorly fitting cluster's pieces: split_cluster (or its labels `split`, where
    already computed), then merge_fragments. The tighter clustering breaks thin parts as
    well as bridges (a swivel chair pulled from the table it touched comes out as its
    star base and, floating over it, its seat); the first pass's fragment rules put such
    pieces together again. Labels (m,), -1 = noise."""
    return merge_fragments(points, split_cluster(points, settings) if split is None else split, settings)


def _tight_dbscan(points: np.ndarray, eps: float, min_pts: int, settings: ReconstructSettings) -> np.ndarray:
    """The re-clustering both splits use: DBSCAN at eps (never below 1.5 voxels), then
    the thin vertical parts it leaves as noise handed back (_reattach_noise)."""
    sub = np.asarray(_pcd(points).cluster_dbscan(max(eps, 1.5 * settings.voxel_size), min_pts))
    return _reattach_noise(points, sub, settings.cluster_eps)


def _reattach_noise(points: np.ndarray, labels: np.ndarray, reach: float, passes: int = 30) -> np.ndarray:
    """A tighter DBSCAN leaves the thin vertical parts of an object as noise (a chair's
    legs seen from above, a line of sparse voxels): a noise point whose nearest labelled
    point lies within `reach` (the first clustering's eps), more below or above it than
    beside it, takes its label, pass after pass down the leg. Haze between objects,
    spread sideways, stays noise."""
    from scipy.spatial import cKDTree

    out = labels.copy()
    for _ in range(passes):
        noise = out < 0
        if not noise.any() or noise.all():
            break
        lab_idx, noise_idx = np.nonzero(~noise)[0], np.nonzero(noise)[0]
        d, j = cKDTree(points[lab_idx]).query(points[noise_idx], distance_upper_bound=reach)
        ok = np.isfinite(d)
        if not ok.any():
            break
        off = points[noise_idx[ok]] - points[lab_idx[j[ok]]]
        vertical = np.abs(off[:, 2]) >= np.linalg.norm(off[:, :2], axis=1)
        if not vertical.any():
            break
        out[noise_idx[ok][vertical]] = out[lab_idx[j[ok][vertical]]]
    return out


def merge_fragments(points: np.ndarray, labels: np.ndarray, settings: ReconstructSettings) -> np.ndarray:
    """Join DBSCAN fragments (an occlusion shadow splits a chair's back from its seat) to
    their object: a cluster of fewer than fragment_points points whose bounding box lies
    within merge_gap (per axis, horizontally) of a larger cluster's box, overlapping it in
    height, takes that cluster's label (the largest such). points (m, 3) levelled,
    labels (m,) int32 -> new labels (m,)."""
    groups = _group_indices(labels)
    if len(groups) < 2:
        return labels
    keys = sorted(groups, key=lambda k: -len(groups[k]))
    lo = {k: points[groups[k]].min(0) for k in keys}
    hi = {k: points[groups[k]].max(0) for k in keys}
    anchors: list[int] = []
    target: dict[int, int] = {}
    g = settings.merge_gap
    run_lo, run_hi = dict(lo), dict(hi)  # an anchor's box with the fragments it took so far
    for k in keys:
        if len(groups[k]) < settings.fragment_points:
            for a in anchors:  # largest first
                gap = np.maximum(lo[k][:2] - hi[a][:2], lo[a][:2] - hi[k][:2]).max()
                if gap <= g and lo[k][2] <= hi[a][2] + g and lo[a][2] <= hi[k][2] + g:
                    # A fragment that would make its object too large to be furniture is
                    # not part of it (floor haze and a box beside a table and the chair
                    # pushed against it made one 2.7 m cluster, dropped unfitted).
                    lo_u, hi_u = np.minimum(run_lo[a], lo[k]), np.maximum(run_hi[a], hi[k])
                    if not within_max_size(hi_u - lo_u, settings) and \
                            within_max_size(run_hi[a] - run_lo[a], settings):
                        continue
                    target[k] = a
                    run_lo[a], run_hi[a] = lo_u, hi_u
                    break
        if k not in target:
            anchors.append(k)
    # A piece that does not reach the floor above (much of) the footprint of one that
    # does is the same object: a table top whose thin legs were cut off it, a seat
    # over its frame. It joins the floor-standing cluster it overlaps most.
    merged = {a: [a] + [k for k, t in target.items() if t == a] for a in anchors}
    lo2 = {a: np.min([lo[k] for k in ks], axis=0) for a, ks in merged.items()}
    hi2 = {a: np.max([hi[k] for k in ks], axis=0) for a, ks in merged.items()}
    standing = [a for a in anchors if lo2[a][2] < settings.floor_contact
                and (hi2[a][:2] - lo2[a][:2]).max() <= settings.max_extent]
    for a in anchors:
        if lo2[a][2] < settings.floor_contact:
            continue
        best, best_share = None, settings.float_merge_overlap
        area_a = np.prod(np.maximum(hi2[a][:2] - lo2[a][:2], 1e-3))
        for b in standing:
            ov = np.prod(np.maximum(np.minimum(hi2[a][:2], hi2[b][:2]) - np.maximum(lo2[a][:2], lo2[b][:2]), 0.0))
            share = ov / min(area_a, np.prod(np.maximum(hi2[b][:2] - lo2[b][:2], 1e-3)))
            union = np.maximum(hi2[a], hi2[b]) - np.minimum(lo2[a], lo2[b])
            if share > best_share and within_max_size(union, settings):
                best, best_share = b, share
        if best is not None:
            for k in merged[a]:
                target[k] = best
    if not target:
        return labels
    out = labels.copy()
    for k, a in target.items():
        out[groups[k]] = a
    return out


#: Heights (m, levelled) of the horizontal surfaces that seed one piece each: table tops
#: (the registry's leg heights 0.65-0.78 plus the top's thickness) and chair seats (0.38-0.52).
TOP_BAND, SEAT_BAND = (0.58, 0.90), (0.32, 0.58)
#: Smallest seen area (m^2) of a seeding top or seat; a seat slab longer than SEAT_SIDE (m)
#: is two or more seats side by side, cut along its length.
TOP_AREA, SEAT_AREA, SEAT_SIDE = 0.10, 0.035, 0.62
#: How far (m) past its seen outline a top's and a seat's territory reaches.
TOP_REACH, SEAT_REACH = 0.05, 0.03
#: The widest (m, seen from above) a chair is: a part no seed reached joins a seat's piece within it.
CHAIR_SIDE = 0.75


def horizontal_score(points: np.ndarray, settings: ReconstructSettings) -> np.ndarray:
    """Per voxel (m,) |n_z| of its local surface normal (3 voxels around it): 1 on a table
    top or a seat, 0 on a back, a leg side or a wall piece. points (m, 3) levelled."""
    import open3d as o3d

    pcd = _pcd(points)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3.0 * settings.voxel_size, max_nn=30))
    return np.abs(np.asarray(pcd.normals)[:, 2]) if len(points) else np.zeros(0)


def _components(points: np.ndarray, link: float) -> np.ndarray:
    """Connected-component labels (m,) of points linked within `link` (3-D)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pairs = cKDTree(points).query_pairs(link, output_type="ndarray")
    n = len(points)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def furniture_seeds(points: np.ndarray, settings: ReconstructSettings, min_horizontal: float = 0.85
                    ) -> tuple[np.ndarray, int]:
    """(seed labels (m,) of one cluster's levelled voxels, -1 elsewhere; how many of the seeds,
    numbered first, are table tops): each table top (a horizontal slab in TOP_BAND of at least
    TOP_AREA) and each chair seat (one in SEAT_BAND of at least SEAT_AREA; a slab longer than
    SEAT_SIDE cut into seat-long parts) one seed."""
    seeds = np.full(len(points), -1, dtype=np.int64)
    flat = horizontal_score(points, settings) >= min_horizontal
    cell = settings.voxel_size ** 2
    n, n_tops = 0, 0
    for (lo, hi), min_area, seat in ((TOP_BAND, TOP_AREA, False), (SEAT_BAND, SEAT_AREA, True)):
        idx = np.nonzero(flat & (points[:, 2] >= lo) & (points[:, 2] < hi))[0]
        if len(idx) >= 3:
            for members in _group_indices(_components(points[idx], 2.0 * settings.voxel_size)).values():
                if len(members) * cell < min_area:
                    continue
                part = idx[members]
                for sub in (_cut_seats(points[part]) if seat else [np.arange(len(part))]):
                    if len(sub) * cell >= min_area:
                        seeds[part[sub]] = n
                        n += 1
        n_tops = n if not seat else n_tops
    return seeds, n_tops


def _cut_seats(points: np.ndarray) -> list[np.ndarray]:
    """A seat-height slab (its points (k, 3)) cut into round(length / seat) parts along its
    longer horizontal axis: two chairs pushed together show one slab."""
    xy = points[:, :2] - points[:, :2].mean(axis=0)
    axis = np.linalg.svd(xy, full_matrices=False)[2][0] if len(xy) > 1 else np.array([1.0, 0.0])
    t = xy @ axis
    k = max(1, int(round((t.max() - t.min()) / (0.5 * SEAT_SIDE + 0.2)))) if t.max() - t.min() > SEAT_SIDE else 1
    if k == 1:
        return [np.arange(len(points))]
    cuts = np.quantile(t, np.arange(1, k) / k)
    part = np.searchsorted(cuts, t)
    return [np.nonzero(part == j)[0] for j in range(k)]


def _outside(points: np.ndarray, outline: np.ndarray) -> np.ndarray:
    """Per point (m,) how far (m, about; <= 0 inside) it lies outside the convex hull of the
    outline's points (k, 2), seen from above; a degenerate outline: the distance to its points."""
    from scipy.spatial import ConvexHull, QhullError, cKDTree

    try:
        eq = ConvexHull(outline).equations  # (k, 3) unit normals: a.x + b is the distance past an edge
        return np.max(points[:, :2] @ eq[:, :2].T + eq[:, 2], axis=1)
    except QhullError:
        return cKDTree(outline).query(points[:, :2])[0]


def _territories(points: np.ndarray, seeds: np.ndarray, n_tops: int, cell: float) -> list[np.ndarray]:
    """Per seed the voxels (m,) bool it may grow over. A top: not above it, and within its
    outline seen from above, or within TOP_REACH of it where nothing in the voxel's column (cells
    of `cell`) rises above the top (a leg the seen outline missed, not the back legs of a chair
    pushed against its edge). A seat: within its outline grown by SEAT_REACH, and by 0.15 m per
    metre above the seat (a back leaning out), not a table leg beside it."""
    keys = np.unique(np.floor(points[:, :2] / cell).astype(np.int64), axis=0, return_inverse=True)[1].reshape(-1)
    column_top = np.full(keys.max() + 1, -np.inf)
    np.maximum.at(column_top, keys, points[:, 2])
    out = []
    for k in range(int(seeds.max()) + 1):
        seed = points[seeds == k]
        off = _outside(points, seed[:, :2])
        z = seed[:, 2].max()
        if k < n_tops:
            z_top = z + 1.5 * cell  # the top's own noise, not what stands on it
            ok = (off <= 0.0) | ((off <= TOP_REACH) & (column_top[keys] <= z_top))
            out.append(ok & (points[:, 2] <= z_top))
        else:
            out.append(off <= SEAT_REACH + 0.15 * np.maximum(points[:, 2] - z, 0.0))
    return out


def furniture_pieces(points: np.ndarray, settings: ReconstructSettings) -> np.ndarray:
    """A cluster of touching furniture cut by what furniture is: the seeds (furniture_seeds:
    table tops, chair seats) grow over the voxels (links up to 2.5 voxels), each within its
    territory (_territories: what lies under a top, over or under a seat), each voxel taking
    the seed nearest along that graph (legs and backs hang from their top or seat; where two
    pieces touch, the cut runs where they meet). What no seed reaches (a chair whose seat the
    table hides) is placed by _place_rest. Labels (m,) int64; all 0 where that gives one piece."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra
    from scipy.spatial import cKDTree

    n = len(points)
    seeds, n_tops = furniture_seeds(points, settings)
    if seeds.max(initial=-1) < 0:
        return np.zeros(n, dtype=np.int64)
    pairs = cKDTree(points).query_pairs(2.5 * settings.voxel_size, output_type="ndarray")
    w = np.linalg.norm(points[pairs[:, 0]] - points[pairs[:, 1]], axis=1) + 1e-6
    best, labels = np.full(n, np.inf), np.full(n, -1, dtype=np.int64)
    for k, ok in enumerate(_territories(points, seeds, n_tops, settings.voxel_size)):
        keep = ok[pairs[:, 0]] & ok[pairs[:, 1]]
        graph = coo_matrix((w[keep], (pairs[keep, 0], pairs[keep, 1])), shape=(n, n)).tocsr()
        dist = dijkstra(graph, directed=False, indices=np.nonzero(seeds == k)[0], min_only=True)
        closer = ok & (dist < best)
        best[closer], labels[closer] = dist[closer], k
    if (labels < 0).any():
        labels = _place_rest(points, labels, n_tops, settings)
    if labels.max() < 1:
        return np.zeros(n, dtype=np.int64)
    return labels


def _place_rest(points: np.ndarray, labels: np.ndarray, n_tops: int, settings: ReconstructSettings
                ) -> np.ndarray:
    """The voxels no seed reached (labels -1), by connected part: a part near (within
    cluster_eps) or under a seat's piece joins it where the two stay chair-sized (a back cut off
    its seat by an occlusion shadow, a swivel chair's base); parts near each other join where
    they stay chair-sized (within half a chair: a chair whose seat the table hides, its back and
    legs); a part under
    a table top's height, near its piece and smaller than fragment_points joins it (a leg
    outside the top's seen outline); then a part of min_cluster_points voxels is a piece of its
    own, and what is left joins the nearest piece."""
    from scipy.spatial import cKDTree

    out = labels.copy()
    rest = np.nonzero(labels < 0)[0]
    parts = [rest[m] for m in _group_indices(_components(points[rest], 2.5 * settings.voxel_size)).values()]
    eps = settings.cluster_eps

    def near(a: np.ndarray, b: np.ndarray, reach: float = eps) -> bool:
        return bool(np.isfinite(cKDTree(points[b]).query(points[a], distance_upper_bound=reach)[0]).any())

    def chair_sized(a: np.ndarray, b: np.ndarray) -> bool:
        return bool(np.ptp(points[np.concatenate([a, b]), :2], axis=0).max() <= CHAIR_SIDE)

    def under(a: np.ndarray, b: np.ndarray) -> bool:
        lo, hi = points[b, :2].min(0), points[b, :2].max(0)
        return bool(np.all((points[a, :2] >= lo) & (points[a, :2] <= hi), axis=1).mean() > 0.5)

    pieces = _group_indices(labels)
    left = []
    for part in parts:
        for lab in [k for k in pieces if k >= n_tops]:
            if chair_sized(part, pieces[lab]) and (near(part, pieces[lab]) or under(part, pieces[lab])):
                out[part] = lab
                pieces[lab] = np.concatenate([pieces[lab], part])
                break
        else:
            left.append(part)
    merged = True
    while merged and len(left) > 1:
        merged = False
        for i in range(len(left)):
            for j in range(i + 1, len(left)):
                if chair_sized(left[i], left[j]) and near(left[i], left[j], 0.5 * CHAIR_SIDE):
                    left[i] = np.concatenate([left[i], left.pop(j)])
                    merged = True
                    break
            if merged:
                break
    nxt = int(labels.max()) + 1
    for part in left:
        tops = [k for k in pieces if k < n_tops and len(part) < settings.fragment_points
                and points[part, 2].max() <= points[pieces[k], 2].max() and near(part, pieces[k])]
        if tops:
            out[part] = tops[0]
        elif len(part) >= settings.min_cluster_points:
            out[part] = nxt
            nxt += 1
    lost, found = np.nonzero(out < 0)[0], np.nonzero(out >= 0)[0]
    if len(lost) and len(found):
        out[lost] = out[found[cKDTree(points[found]).query(points[lost])[1]]]
    return out


def oversized_pieces(points: np.ndarray, settings: ReconstructSettings) -> list[np.ndarray]:
    """A cluster too wide for furniture (a table and the chair pushed against it, 2.6 m) cut
    by furniture_pieces: the pieces (indices into points) that are furniture-sized, or []
    where it is not cut (split_furniture_extent inf, twice max_extent or more, too tall)."""
    size = np.ptp(points, axis=0)
    if not np.isfinite(settings.split_furniture_extent) or size[:2].max() >= 2 * settings.max_extent \
            or size[2] > settings.max_height:
        return []
    groups = _group_indices(furniture_pieces(points, settings))
    return [m for m in groups.values() if size_verdict(points[m], settings) is None] if len(groups) > 1 else []
