"""The floor: the scan's up direction, the floor plane, the levelling transform and the
floor's local noise (the band under which points count as floor)."""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from ..preprocess import bounds
from .planes import Plane, find_planes
from .settings import _UP_PRIORS, ReconstructSettings


def up_prior(points: np.ndarray) -> np.ndarray:
    """The likely up direction of a scan from its frame: a depth camera's own frame
    (every point in a cone ahead of the origin) has y down (OpenCV, +z forward)
    or y up (OpenGL, -z forward); anything else is taken as z-up."""
    r = np.linalg.norm(points, axis=1)
    r = np.maximum(r, 1e-9)
    for sign, up in ((1.0, "-y"), (-1.0, "+y")):
        ahead = sign * points[:, 2] / r
        if np.mean(ahead > math.cos(math.radians(65))) > 0.99:
            return np.array(_UP_PRIORS[up])
    return np.array(_UP_PRIORS["+z"])


def choose_floor(points: np.ndarray, planes: Sequence[Plane], prior: np.ndarray,
                 max_tilt_deg: float = 50.0, max_below: float = 0.05,
                 margin: float = 0.05) -> tuple[np.ndarray, float] | None:
    """The floor among the planes: normal within max_tilt_deg of the prior up, oriented
    towards the bulk of the scan, with (almost) nothing below it; the largest such.

    points (m, 3). Returns (up (3,), offset) with up . p + offset = height above floor,
    or None when no plane qualifies."""
    best = None
    for pl in planes:
        n, d = pl.normal, pl.offset
        h = points @ n + d
        above, below = np.mean(h > margin), np.mean(h < -margin)
        if below > above or (below == above and n @ prior < 0):
            n, d, h = -n, -d, -h
        if n @ prior < math.cos(math.radians(max_tilt_deg)):
            continue
        if np.mean(h < -margin) > max_below:
            continue
        if best is None or pl.n_inliers > best[2]:
            best = (n, d, pl.n_inliers)
    return None if best is None else (best[0], best[1])


def rolled_camera_floor(points: np.ndarray, planes: Sequence[Plane], prior: np.ndarray,
                        camera_height=(0.2, 3.0)) -> tuple[np.ndarray, float] | None:
    """A camera frame whose floor is not near its -y (+y) axis was taken with the camera
    rolled about its viewing axis (held in portrait, or at a slant): the floor is sought
    near the prior turned by a quarter, a half and three quarters of a turn about z, and of
    those found, the one with the camera origin a plausible height above it and the most
    inliers is taken."""
    best = None
    for k in (1, 2, 3):
        a = 0.5 * math.pi * k
        turned = np.array([prior[0] * math.cos(a) - prior[1] * math.sin(a),
                           prior[0] * math.sin(a) + prior[1] * math.cos(a), prior[2]])
        floor = choose_floor(points, planes, turned)
        if floor is None or not camera_height[0] <= floor[1] <= camera_height[1]:
            continue  # up . 0 + offset: the camera's height above that floor
        n_in = next(pl.n_inliers for pl in planes  # the plane choose_floor took (its normal and offset, signed)
                    if abs(abs(pl.normal @ floor[0]) - 1.0) < 1e-9 and abs(abs(pl.offset) - abs(floor[1])) < 1e-9)
        if best is None or n_in > best[1]:
            best = (floor, n_in)
    return None if best is None else best[0]


def refit_plane(points: np.ndarray, up: np.ndarray, offset: float, band: float) -> tuple[np.ndarray, float]:
    """Least-squares refit of the floor from the points (m, 3) within `band` of it."""
    h = points @ up + offset
    sel = points[np.abs(h) < band]
    if len(sel) < 10:
        return up, offset
    c = sel.mean(axis=0)
    _, _, vt = np.linalg.svd(sel - c, full_matrices=False)
    n = vt[2]
    if n @ up < 0:
        n = -n
    if n @ up < math.cos(math.radians(10)):
        return up, offset
    return n, float(-n @ c)


def rotation_to_z(up: np.ndarray) -> np.ndarray:
    """(3, 3) rotation taking unit vector `up` to +z (smallest rotation)."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(up, z)
    s, c = np.linalg.norm(v), float(up @ z)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = v / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * K @ K


def level_scan(points: np.ndarray, settings: ReconstructSettings) -> tuple[np.ndarray, np.ndarray, float, bool, list[Plane]]:
    """Find the floor of points (m, 3).

    Returns (R (3, 3), t (3,), floor_height, found, planes in the scan frame):
    levelled = R @ p + t has the floor at z = 0 and z up."""
    planes = find_planes(points, settings)
    prior = np.array(_UP_PRIORS[settings.up_axis]) if settings.up_axis != "auto" else up_prior(points)
    floor = choose_floor(points, planes, prior)
    if floor is None and settings.up_axis == "auto" and abs(prior[1]) == 1.0:
        floor = rolled_camera_floor(points, planes, prior)
    found = floor is not None
    if found:
        up, offset = refit_plane(points, floor[0], floor[1], settings.plane_distance)
    else:
        # No floor plane: stand the scan on its lowest points along the prior up.
        up = prior
        offset = -float(np.percentile(points @ up, 0.5))
    R = rotation_to_z(up)
    t = np.array([0.0, 0.0, offset])
    return R, t, -offset, found, planes


def floor_band_map(levelled: np.ndarray, keep: np.ndarray, settings: ReconstructSettings) -> np.ndarray:
    """(m,) height below which each levelled point counts as floor.

    A depth camera's noise grows with range (1.5 mm at 1 m, 2.5 cm at 5 m for a
    Kinect), so a fixed band leaves a far floor's noisy upper tail standing, and
    DBSCAN chains the furniture together through it. The band is 3 x the robust
    sigma of the floor points (|z| < 0.1 m) in each floor_cell x floor_cell cell,
    clamped to [floor_band, max_floor_band]; cells without floor points take the
    median band."""
    band, _ = floor_noise(levelled, keep, settings)
    return band


def floor_noise(levelled: np.ndarray, keep: np.ndarray, settings: ReconstructSettings) -> tuple[np.ndarray, np.ndarray]:
    """(band (m,), sigma (m,)): floor_band_map's band and the local floor-noise RMS it came from."""
    lo_b, hi_b = settings.floor_band, max(settings.max_floor_band, settings.floor_band)
    near = keep & (np.abs(levelled[:, 2]) < 0.1)
    if near.sum() < 50 or hi_b <= lo_b:
        return np.full(len(levelled), lo_b), np.full(len(levelled), lo_b / 3.0)
    xy0 = bounds(levelled[:, :2])[0]
    ij = np.floor((levelled[:, :2] - xy0) / settings.floor_cell).astype(np.int64)
    nj = int(ij[:, 1].max()) + 1
    cell = ij[:, 0] * nj + ij[:, 1]
    n_cells = int(cell.max()) + 1
    # Robust per-cell sigma, 1.4826 x the median |height| of the points near the floor:
    # the legs and runners of an object in the cell do not inflate it.
    c_near = cell[near]
    a_near = np.abs(levelled[near, 2])
    order = np.lexsort((a_near, c_near))
    cnt = np.bincount(c_near, minlength=n_cells)
    start = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    ok = cnt >= 20
    sig_cell = np.full(n_cells, np.nan)
    sig_cell[ok] = 1.4826 * a_near[order[start[ok] + cnt[ok] // 2]]
    sig_cell[~ok] = float(np.median(sig_cell[ok])) if ok.any() else lo_b / 3.0
    band_cell = np.clip(3.0 * sig_cell, lo_b, hi_b)
    return band_cell[cell], sig_cell[cell]
