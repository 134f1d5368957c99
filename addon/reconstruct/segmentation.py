"""Segmentation, the first half of the pipeline (no model): preprocess, level, remove
floor and walls, cluster; and the clouds handed to the networks."""
from __future__ import annotations

import numpy as np

from ..errors import ScanToCADError
from ..preprocess import bounds
from .clusters import cluster_points, merge_fragments, oversized_pieces, split_oversized
from .common import Cancel, Progress, _group_indices, _pcd, _Stages
from .floor import floor_noise, level_scan
from .planes import Plane, find_walls, structural_mask
from .results import Cluster
from .settings import ReconstructSettings
from .verdicts import size_verdict
from dataclasses import dataclass


def validate_points(points) -> tuple[np.ndarray, np.ndarray]:
    """points (N, 3) -> (finite points (n, 3) float64 copy, their indices (n,) int64)."""
    try:
        pts = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ScanToCADError(f"The scan points are not numbers: {exc}") from exc
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ScanToCADError(f"The scan points must be an (N, 3) array, got shape {pts.shape}")
    finite = np.isfinite(pts).all(axis=1)
    idx = np.nonzero(finite)[0]
    if len(idx) < 100:
        raise ScanToCADError(f"The scan has {len(idx)} valid points; at least 100 are needed to "
                             "reconstruct anything")
    return pts[idx], idx


def voxel_downsample(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean point per occupied voxel.

    points (n, 3) -> (centres (m, 3), inverse (n,) int64: voxel of each input point)."""
    keys = np.floor((points - bounds(points)[0]) / voxel).astype(np.int64)
    dims = bounds(keys)[1] + 1
    if np.prod(dims.astype(np.float64)) > 2 ** 62:
        raise ScanToCADError("The scan is too large for the processing voxel size; increase it")
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    centres = np.empty((len(counts), 3))
    for c in range(3):
        centres[:, c] = np.bincount(inverse, weights=points[:, c], minlength=len(counts)) / counts
    return centres, inverse



def _low_parts(lev: np.ndarray, keep: np.ndarray, band: np.ndarray, sigma: np.ndarray,
               inverse: np.ndarray, clusters: list[np.ndarray], settings: ReconstructSettings) -> dict:
    """{cluster: rows of the input points} just above the floor under each cluster, for the
    network's input only: what the floor band cut off (a chair's U-shaped runner is 2-3 cm
    tall; without it the network takes Chair_1 for Chair_3). Voxels between
    id_floor_sigmas x the local floor noise (at least id_floor_cut) and the band, within
    id_floor_reach (horizontally) of a cluster's voxels."""
    from scipy.spatial import cKDTree

    if not clusters or settings.id_floor_reach <= 0:
        return {}
    cut = np.clip(settings.id_floor_sigmas * sigma, settings.id_floor_cut, band)
    low = np.nonzero(keep & (lev[:, 2] > cut) & (lev[:, 2] <= band))[0]
    if len(low) == 0:
        return {}
    all_v = np.concatenate(clusters)
    owner = np.repeat(np.arange(len(clusters)), [len(c) for c in clusters])
    d, j = cKDTree(lev[all_v, :2]).query(lev[low, :2], distance_upper_bound=settings.id_floor_reach)
    ok = np.isfinite(d)
    if not ok.any():
        return {}
    vox_owner = np.full(len(lev), -1, dtype=np.int64)
    vox_owner[low[ok]] = owner[j[ok]]
    return _group_indices(vox_owner[inverse])



@dataclass
class Segmentation:
    """The scan cut into object clusters (the first half of the pipeline, before any model).

    pts: (n_valid, 3) finite input points, valid_idx: their rows in the input; vox:
    processing voxels, inverse: the voxel of each of pts, keep: voxels left by the outlier
    filter; R, t: scan -> levelled (``R @ p + t``), lev: the voxels levelled; band,
    floor_sigma: the floor band's height and the floor noise per voxel; built: per kept
    cluster (Cluster, its voxel indices, its rows of pts); n_input: rows of the input."""
    pts: np.ndarray
    valid_idx: np.ndarray
    vox: np.ndarray
    inverse: np.ndarray
    keep: np.ndarray
    R: np.ndarray
    t: np.ndarray
    floor_height: float
    floor_found: bool
    lev: np.ndarray
    band: np.ndarray
    floor_sigma: np.ndarray
    built: list
    dropped: dict
    messages: list
    settings: "ReconstructSettings"
    n_input: int

    def make_cluster(self, vidx: np.ndarray, local: np.ndarray | None = None):
        """(Cluster, its processing voxels, its rows of pts)."""
        settings, R, t = self.settings, self.R, self.t
        if local is None:
            member = np.zeros(len(self.vox), dtype=bool)
            member[vidx] = True
            local = np.nonzero(member[self.inverse])[0]
        p_lev = self.pts[local] @ R.T + t
        lo, hi = p_lev.min(0), p_lev.max(0)
        c_lev = 0.5 * (lo + hi)
        c = Cluster(center=R.T @ (c_lev - t), center_levelled=c_lev, size=hi - lo,
                    n_points=len(local), point_indices=self.valid_idx[local],
                    touches_floor=bool(lo[2] < settings.floor_contact))
        return c, vidx, local


def segment(points: np.ndarray, settings: ReconstructSettings | None = None,
            progress: Progress | None = None, cancel: Cancel | None = None) -> Segmentation:
    """The first half of `reconstruct` alone: preprocess, level, remove floor and walls,
    cluster (no model, no template). What reconstruct() runs; also used to make
    training clouds the way the pipeline cuts them (training.room_clusters --pipeline)."""
    settings = settings or ReconstructSettings()
    settings.validate()
    return _segment(points, settings, _Stages(progress, cancel), [])


def network_clouds(seg: Segmentation, built: list, rng: np.random.Generator,
                   max_points: int | None = None) -> tuple[list, list]:
    """The levelled clouds handed to the networks for clusters `built` (their points and
    the floor-band points under them, at most max_points (default max_points_per_cluster),
    drawn from rng), and each cloud's rows of seg.pts."""
    settings = seg.settings
    cap = int(max_points or settings.max_points_per_cluster)
    id_extra = _low_parts(seg.lev, seg.keep, seg.band, seg.floor_sigma, seg.inverse,
                          [vidx for _, vidx, _ in built], settings)
    clouds, rows = [], []
    for ci, (_, _, local) in enumerate(built):
        idx = local if ci not in id_extra else np.concatenate([local, id_extra[ci]])
        if len(idx) > cap:
            idx = idx[np.sort(rng.choice(len(idx), cap, replace=False))]
        clouds.append(seg.pts[idx] @ seg.R.T + seg.t)
        rows.append(idx)
    return clouds, rows


def _segment(points, settings: ReconstructSettings, st: _Stages, messages: list) -> Segmentation:
    st.report(0.0, "Preprocessing the scan")
    n_input = int(np.asarray(points).shape[0]) if np.ndim(points) == 2 else 0
    pts, valid_idx = validate_points(points)
    if len(valid_idx) < n_input:
        messages.append(f"{n_input - len(valid_idx)} points with NaN/inf coordinates were ignored")
    vox, inverse = voxel_downsample(pts, settings.voxel_size)
    keep = np.zeros(len(vox), dtype=bool)
    if len(vox) > settings.outlier_neighbors + 1:
        _, ok = _pcd(vox).remove_statistical_outlier(settings.outlier_neighbors, settings.outlier_std_ratio)
        keep[np.asarray(ok, dtype=np.int64)] = True
    else:
        keep[:] = True
    st.done("preprocess")

    st.report(0.1, "Finding the floor")
    R, t, floor_height, floor_found, planes = level_scan(vox[keep], settings)
    if not floor_found:
        messages.append("No floor plane was found; the scan was stood on its lowest points")
    lev = vox @ R.T + t
    st.done("floor")

    st.report(0.2, "Removing floor and walls")
    band, floor_sigma = floor_noise(lev, keep, settings)
    candidate = keep & (lev[:, 2] > band)
    structural = np.zeros(len(vox), dtype=bool)
    cand_idx = np.nonzero(candidate)[0]
    walls = []
    for w in find_walls(lev[keep], settings):  # levelled frame -> scan frame
        walls.append(Plane(R.T @ w.normal, float(w.normal @ t + w.offset), w.n_inliers, wall=True, band=w.band))
    structural[cand_idx] = structural_mask(lev[cand_idx], list(planes) + walls, R, t, settings)
    candidate &= ~structural
    st.done("planes")

    st.report(0.3, "Clustering")
    cand_idx = np.nonzero(candidate)[0]
    if settings.sparse_neighbors > 0 and len(cand_idx) > settings.sparse_neighbors:
        # Flying pixels and scattered outliers hang on the edge of every cluster (DBSCAN
        # border points), inflating its box and feeding junk to the network. A surface,
        # and a thin leg (a line of voxels), has neighbours within 2.5 voxels; they do not.
        _, ok = _pcd(lev[cand_idx]).remove_radius_outlier(settings.sparse_neighbors,
                                                          2.5 * settings.voxel_size)
        cand_idx = cand_idx[np.asarray(ok, dtype=np.int64)]
    labels = cluster_points(lev[cand_idx], settings)
    labels = merge_fragments(lev[cand_idx], split_oversized(lev[cand_idx], labels, settings), settings)
    voxel_label = np.full(len(vox), -1, dtype=np.int64)
    dropped = {"too_few_points": 0, "too_small": 0, "too_large": 0}
    accepted: list[np.ndarray] = []  # processing voxel indices per kept cluster
    for lab, members in _group_indices(labels).items():
        vidx = cand_idx[members]
        verdict = size_verdict(lev[vidx], settings)
        pieces = oversized_pieces(lev[vidx], settings) if verdict == "too_large" else []
        if verdict and not pieces:
            dropped[verdict] += 1
            continue
        for piece in pieces or [np.arange(len(vidx))]:  # too large for one: its tops and seats apart
            voxel_label[vidx[piece]] = len(accepted)
            accepted.append(vidx[piece])
    point_cluster = voxel_label[inverse]  # (n_valid,)
    groups = _group_indices(point_cluster)

    seg = Segmentation(pts, valid_idx, vox, inverse, keep, R, t, floor_height, floor_found, lev, band,
                       floor_sigma, [], dropped, messages, settings, n_input)
    seg.built = built = [seg.make_cluster(vidx, groups.get(ci, np.zeros(0, dtype=np.int64)))
                         for ci, vidx in enumerate(accepted)]
    floating = sum(not c.touches_floor for c, _, _ in built)
    if floating:
        messages.append(f"{floating} cluster(s) do not touch the floor (lowest point above "
                        f"{settings.floor_contact} m)" + (" and are reported as unidentified"
                                                          if settings.require_floor_contact else
                                                          "; they are fitted as standing on the floor, "
                                                          "their lower part unseen"))
    st.done("cluster")
    return seg
