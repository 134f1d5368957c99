"""Planes: RANSAC planes of the scan, the walls above furniture height, and the mask of
structure (walls, ceilings, floor remnants) removed before clustering."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy import ndimage

from .common import _pcd
from .settings import ReconstructSettings


@dataclass
class Plane:
    normal: np.ndarray  # (3,) unit
    offset: float       # plane: normal . p + offset = 0
    n_inliers: int
    wall: bool = False  # found among the points above furniture height (find_walls)
    band: float = 0.0   # inlier distance for removal (0 = settings.plane_distance)


def ransac_plane(points: np.ndarray, distance: float, iterations: int, rng: np.random.Generator,
                 n_score: int = 4000) -> tuple[np.ndarray, float, np.ndarray]:
    """The plane with the most points within `distance` of it, by RANSAC: `iterations`
    planes through random point triples, each scored on one fixed random subset of
    `n_score` points, the best refitted by least squares to its inliers among all points.
    points (m, 3) -> (unit normal (3,), offset, inlier indices); normal . p + offset = 0.

    Deterministic for a given rng (open3d's segment_plane runs its iterations on
    several threads and, with the same seed, finds slightly different planes from run
    to run, and with them different floors, clusters and fits)."""
    m = len(points)
    tri = rng.integers(0, m, (iterations, 3))
    a = points[tri[:, 0]]
    nrm = np.cross(points[tri[:, 1]] - a, points[tri[:, 2]] - a)
    length = np.linalg.norm(nrm, axis=1)
    ok = length > 1e-12
    if not ok.any():
        return np.array([0.0, 0.0, 1.0]), 0.0, np.zeros(0, dtype=np.int64)
    nrm = nrm[ok] / length[ok, None]
    off = -np.einsum("ij,ij->i", nrm, a[ok])
    sub = points if m <= n_score else points[rng.choice(m, n_score, replace=False)]
    best = int(np.argmax((np.abs(sub @ nrm.T + off) < distance).sum(axis=0)))
    normal, offset = nrm[best], float(off[best])
    inl = np.nonzero(np.abs(points @ normal + offset) < distance)[0]
    if len(inl) >= 3:
        c = points[inl].mean(axis=0)
        q = points[inl] - c
        n2 = np.linalg.eigh(q.T @ q)[1][:, 0]  # the direction of least spread
        normal = n2 if n2 @ normal >= 0 else -n2
        offset = -float(normal @ c)
        inl = np.nonzero(np.abs(points @ normal + offset) < distance)[0]
    return normal, offset, inl


def find_planes(points: np.ndarray, settings: ReconstructSettings) -> list[Plane]:
    """Iterative RANSAC planes on a coarse copy of points (m, 3), largest first."""
    rest = np.asarray(_pcd(points).voxel_down_sample(settings.plane_voxel_size).points)
    n_total = len(rest)
    rng = np.random.default_rng(settings.seed)
    planes: list[Plane] = []
    for _ in range(settings.max_planes):
        if len(rest) < max(50, settings.min_plane_fraction * n_total):
            break
        normal, offset, idx = ransac_plane(rest, settings.plane_distance, settings.ransac_iterations, rng)
        if len(idx) < settings.min_plane_fraction * n_total:
            break
        planes.append(Plane(normal, offset, len(idx)))
        rest = np.delete(rest, idx, axis=0)
    return planes


def find_walls(levelled: np.ndarray, settings: ReconstructSettings) -> list[Plane]:
    """Vertical planes through the points above furniture height (wall_min_z): walls.

    The first RANSAC pass on the whole scan spends its planes on the floor, its noisy
    remnants and table tops; above wall_min_z only walls, tall cupboards and shelves
    remain, so every wall of the room is found. levelled (m, 3) -> planes in the
    levelled frame."""
    high = levelled[levelled[:, 2] > settings.wall_min_z]
    if len(high) < 100:
        return []
    rest = np.asarray(_pcd(high).voxel_down_sample(settings.plane_voxel_size).points)
    n_total = len(rest)
    need = max(50, settings.min_wall_fraction * n_total)
    sin_tol = math.sin(math.radians(settings.plane_axis_tolerance_deg))
    walls: list[Plane] = []
    rng = np.random.default_rng(settings.seed + 1)
    for _ in range(settings.max_walls):
        if len(rest) < need:
            break
        n, _, idx = ransac_plane(rest, settings.plane_distance, settings.ransac_iterations, rng)
        if len(idx) < need:
            break
        if abs(n[2]) >= sin_tol:  # a ceiling or something slanted: not a wall
            rest = np.delete(rest, np.asarray(idx, dtype=np.int64), axis=0)
            continue
        # The band above wall_min_z constrains a wall's tilt poorly: refit it as an
        # exactly vertical plane (a line through the inliers' xy), then take its inliers.
        xy = rest[np.asarray(idx, dtype=np.int64), :2]
        c = xy.mean(axis=0)
        _, _, vt = np.linalg.svd(xy - c, full_matrices=False)
        nv = np.array([vt[1, 0], vt[1, 1], 0.0])
        off = -float(nv[:2] @ c)
        # A far wall is thick with noise (a Kinect's sigma is 4 cm at 6 m): the removal
        # band is 3 robust sigmas of the wall's own points above furniture height.
        r_all = high[:, :2] @ nv[:2] + off
        r = r_all[np.abs(r_all) < 0.15]
        sigma = 1.4826 * float(np.median(np.abs(r - np.median(r)))) if len(r) > 20 else 0.0
        band = float(np.clip(3.0 * sigma, settings.plane_distance, settings.max_wall_band))
        near = np.abs(rest[:, :2] @ nv[:2] + off) < band
        walls.append(Plane(nv, off, int(near.sum()), wall=True, band=band))
        rest = rest[~near]
    return walls


def under_objects(levelled: np.ndarray, settings: ReconstructSettings) -> np.ndarray:
    """(m,) bool: points below low_plane_height within low_plane_keep_reach (horizontally)
    of a point above it: what stands under a chair, a table or the robot's arm."""
    low = levelled[:, 2] <= settings.low_plane_height
    out = np.zeros(len(levelled), dtype=bool)
    if settings.low_plane_keep_reach <= 0 or low.all() or not low.any():
        return out
    from scipy.spatial import cKDTree

    # Cells of 2 x 2 voxels holding at least 3 points above: a surface or a leg, not the
    # scattered flying pixels of haze (which would shelter the floor tail under them).
    # Only the occupied cells are kept (a laser scan may span hundreds of metres).
    cell = 2.0 * max(settings.voxel_size, 0.01)
    ij = np.floor(levelled[~low, :2] / cell).astype(np.int64)
    cells, counts = np.unique(ij, axis=0, return_counts=True)
    dense = (cells[counts >= 3] + 0.5) * cell
    if len(dense) == 0:
        return out
    # Within the reach of the cell (its centre plus half its diagonal).
    d, _ = cKDTree(dense).query(levelled[low, :2],
                                distance_upper_bound=settings.low_plane_keep_reach + cell / math.sqrt(2.0))
    out[low] = np.isfinite(d)
    return out


def structural_mask(levelled: np.ndarray, planes: Sequence[Plane], R: np.ndarray, t: np.ndarray,
                    settings: ReconstructSettings) -> np.ndarray:
    """(m,) bool: points of walls, ceilings and other planes too large for furniture.

    Only (nearly) vertical planes (walls, wall cupboards) and (nearly) horizontal
    ones (floor remnants, ceilings) are considered; RANSAC's tilted planes that
    cut through several objects are not structure. Each plane's inliers are
    split into connected pieces on a 2D grid in the plane; a vertical piece is
    structural when wider than furniture (max_extent) or taller than max_height,
    a horizontal one when it is wider than max_extent and lies within
    low_plane_height of the floor or above max_height: a large table top, a
    desk run or a bench at furniture height stays. A low plane leaves what
    stands under an object (under_objects)."""
    mask = np.zeros(len(levelled), dtype=bool)
    protect = None
    cell = max(2 * settings.plane_voxel_size, 0.08)
    sin_tol = math.sin(math.radians(settings.plane_axis_tolerance_deg))
    for pl in planes:
        n = R @ pl.normal
        d = pl.offset - n @ t
        vertical = abs(n[2]) < sin_tol
        horizontal = math.sqrt(max(0.0, 1.0 - n[2] ** 2)) < sin_tol
        if not (vertical or horizontal):
            continue
        height = -d / n[2] if horizontal else math.nan
        if horizontal:
            if settings.low_plane_height < height < settings.max_height:
                continue
        h = levelled @ n + d
        near = np.abs(h) < (pl.band or settings.plane_distance)
        if horizontal and height <= settings.low_plane_height:
            if protect is None:
                protect = under_objects(levelled, settings)
            near &= ~protect
        inl = np.nonzero(near)[0]
        if len(inl) < 10:
            continue
        # Orthonormal basis of the plane.
        a = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        e1 = np.cross(n, a)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        uv = np.column_stack((levelled[inl] @ e1, levelled[inl] @ e2))
        ij = np.floor((uv - uv.min(0)) / cell).astype(np.int64)
        grid = np.zeros(ij.max(0) + 1, dtype=bool)
        grid[ij[:, 0], ij[:, 1]] = True
        lab, n_lab = ndimage.label(grid, structure=np.ones((3, 3)))
        point_lab = lab[ij[:, 0], ij[:, 1]]
        for obj, sl in enumerate(ndimage.find_objects(lab), start=1):
            if sl is None:
                continue
            ext = max(sl[0].stop - sl[0].start, sl[1].stop - sl[1].start) * cell
            sel = inl[point_lab == obj]
            z = levelled[sel, 2]
            tall = vertical and (z.max() - z.min()) > settings.max_height
            # A piece of a wall that reaches above furniture height and is wider than a
            # chair back (a wall between a door and a corner, seen only up to 1.9 m).
            wall_piece = pl.wall and z.max() > settings.wall_min_z and \
                (sl[0].stop - sl[0].start) * cell > settings.min_wall_width
            if ext > settings.max_extent or tall or wall_piece:
                mask[sel] = True
    return mask
