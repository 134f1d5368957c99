"""Clusters: DBSCAN of the levelled voxels, re-clustering of oversized or poorly fitting
clusters, and the merging of fragments and floating parts into their objects."""
from __future__ import annotations

import numpy as np

from .common import _group_indices, _pcd
from .settings import ReconstructSettings
from .verdicts import within_max_size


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
