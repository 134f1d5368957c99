"""Footprints of frame-bound models (the robot): what a cluster stands on, the smallest
rectangle around it, the template frames it suggests and whether it can be a template's
base."""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np

from .settings import ReconstructSettings


def _footprint_clouds(lev: np.ndarray, keep: np.ndarray, band: np.ndarray, sigma: np.ndarray,
                      clusters: list[np.ndarray], settings: ReconstructSettings) -> list[np.ndarray]:
    """Per cluster, the levelled voxels of what it stands on: dense voxels between the
    floor noise (id_floor_sigmas x sigma, at least id_floor_cut) and footprint_band,
    within footprint_reach (horizontally) of the cluster's voxels below
    footprint_anchor_height (all of them if it has hardly any). The robot's 5 cm base plate lies inside the floor band,
    so the cluster itself hardly shows it; its outline gives the template frame.
    Sparse voxels (floor noise above the cut) are left out: a surface voxel has
    footprint_neighbors others within 1.5 voxels."""
    from scipy.spatial import cKDTree

    # A base in a floor cell inflates that cell's noise estimate (and its band) to the
    # base's height: the local sigma counts up to twice the scan's median only.
    sig = np.minimum(sigma, 2.0 * float(np.median(sigma)))
    cut = np.clip(settings.id_floor_sigmas * sig, settings.id_floor_cut, settings.footprint_band)
    low = np.nonzero(keep & (lev[:, 2] > cut) & (lev[:, 2] <= settings.footprint_band))[0]
    out = [np.zeros((0, 3)) for _ in clusters]
    if len(low) == 0 or not clusters:
        return out
    n_near = cKDTree(lev[low]).query_ball_point(lev[low], 1.5 * settings.voxel_size, return_length=True) - 1
    low = low[n_near >= settings.footprint_neighbors]
    if len(low) == 0:
        return out
    low_xy = lev[low, :2]
    reach = settings.footprint_reach
    for i, vidx in enumerate(clusters):
        # Around the cluster's lowest part: an arm stretched over the floor would gather
        # the low voxels of clutter or another object into the outline.
        anchor = vidx[lev[vidx, 2] <= settings.footprint_anchor_height]
        if len(anchor) < 10:
            anchor = vidx
        a_xy = lev[anchor, :2]
        # The low voxels within `reach` of an anchor voxel (those of the anchors' box
        # grown by reach, asked of a tree of the anchors), in ascending order.
        box = np.all((low_xy >= a_xy.min(axis=0) - reach) & (low_xy <= a_xy.max(axis=0) + reach), axis=1)
        rows = np.nonzero(box)[0]
        if len(rows):
            d, _ = cKDTree(a_xy).query(low_xy[rows], distance_upper_bound=reach * (1 + 1e-9))
            rows = rows[np.isfinite(d)]
        out[i] = _central_piece(lev[low[rows]], np.median(a_xy, axis=0), 2.5 * settings.voxel_size)
    return out


def _central_piece(points: np.ndarray, centre: np.ndarray, link: float) -> np.ndarray:
    """The connected piece (links up to `link`, horizontally) of `points` with the most
    points within 0.25 m of `centre`: the base under a turret, not the low parts of
    the clutter beside it."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    if len(points) < 2:
        return points
    pairs = cKDTree(points[:, :2]).query_pairs(link, output_type="ndarray")
    n = len(points)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    central = np.linalg.norm(points[:, :2] - centre, axis=1) < 0.25
    if not central.any():
        return points
    best = np.bincount(comp[central]).argmax()
    return points[comp == best]


def footprint_rect(points: np.ndarray, band: float = 0.08, bases: Sequence[np.ndarray] = (),
                   tolerance: float = 0.2) -> tuple[float, np.ndarray, np.ndarray]:
    """(yaw, centre, size) of the smallest rectangle around the lowest `band` metres of a
    levelled cluster (a base plate, a table's feet): yaw in [0, pi/2) rad by 1 degree
    steps, then 0.1 degree, on the 1-99 percentile box so stray points do not pull it;
    centre (2,) the rectangle's centre, size (2,) its sides along the turned x and y.
    Turning the cluster by -yaw about Z lines the rectangle up with the axes.

    bases: the sides (2,) of the template bases the footprint may be. Where the smallest
    rectangle's longer side is more than 1 + tolerance times every base's, but at another
    yaw the box's longer side is within that of one of them, the footprint is a base seen in
    part (the turret's shadow hides all but two sides: an L, whose smallest rectangle lies
    along its diagonal, 45 degrees off): the yaw is then the one of the shortest longer
    side, where the L lines up. A strip (one side seen) keeps the smallest rectangle."""
    low = points[points[:, 2] < points[:, 2].min() + band]
    if len(low) < 20:
        low = points
    mean = low[:, :2].mean(axis=0)
    xy = low[:, :2] - mean

    def boxes(angles):
        c, s = np.cos(angles), np.sin(angles)
        X = xy[:, :1] * c + xy[:, 1:2] * s
        Y = -xy[:, :1] * s + xy[:, 1:2] * c
        lo_x, hi_x = np.percentile(X, 1, axis=0), np.percentile(X, 99, axis=0)
        lo_y, hi_y = np.percentile(Y, 1, axis=0), np.percentile(Y, 99, axis=0)
        return (hi_x - lo_x) * (hi_y - lo_y), 0.5 * (lo_x + hi_x), 0.5 * (lo_y + hi_y), hi_x - lo_x, hi_y - lo_y

    def fits(longer: float) -> bool:
        return any(longer <= (1.0 + tolerance) * float(np.max(b)) for b in bases)

    def area(box):
        return box[0]

    def longer_side(box):
        return np.maximum(box[3], box[4])

    coarse = np.deg2rad(np.arange(0.0, 90.0, 1.0))
    box = boxes(coarse)
    criterion = area
    k = int(np.argmin(area(box)))
    if len(bases) and not fits(float(longer_side(box)[k])) and fits(float(np.min(longer_side(box)))):
        criterion = longer_side
    a0 = coarse[int(np.argmin(criterion(box)))]
    fine = a0 + np.deg2rad(np.arange(-1.0, 1.01, 0.1))
    box = boxes(fine)
    _, cx, cy, sx, sy = box
    k = int(np.argmin(criterion(box)))
    yaw = float(fine[k])
    c, s = math.cos(yaw), math.sin(yaw)
    centre = mean + np.array([c * cx[k] - s * cy[k], s * cx[k] + c * cy[k]])
    size = np.array([sx[k], sy[k]])
    if not 0.0 <= yaw < math.pi / 2:  # yaw % (pi/2) turns the rectangle a quarter: its sides swap
        size = size[::-1]
    return yaw % (math.pi / 2), centre, size


class Frame(NamedTuple):
    """A candidate template frame of a cluster: yaw (rad), centre x, y (m), and the
    footprint's sides along the frame's x and y (m)."""
    yaw: float
    x: float
    y: float
    size_x: float
    size_y: float


def frame_hints(points: np.ndarray, band: float = 0.08, bases: Sequence[np.ndarray] = (),
                tolerance: float = 0.2) -> list[Frame]:
    """The four candidate template frames of a cluster: its footprint's yaw + k quarter
    turns, at the footprint's centre (footprint_rect: bases, tolerance)."""
    yaw, centre, size = footprint_rect(points, band, bases, tolerance)
    return [Frame(yaw + k * math.pi / 2, float(centre[0]), float(centre[1]),
                  float(size[k % 2]), float(size[(k + 1) % 2])) for k in range(4)]


def base_size(V: np.ndarray, band: float) -> np.ndarray:
    """(2,) extents along the template's x and y of a mesh's lowest `band` metres: its base."""
    low = V[V[:, 2] <= V[:, 2].min() + band]
    return np.maximum(low[:, :2].max(axis=0) - low[:, :2].min(axis=0), 1e-3)


def footprint_matches(frame: Frame, V: np.ndarray | None, band: float, tolerance: float,
                      base: np.ndarray | None = None) -> bool:
    """Could the cluster's footprint be the template's base (the extents of the mesh's
    lowest `band` metres, in its own axes; or `base`, those extents given)? Its longer side
    within a factor 1 + tolerance of the base's side along it, its shorter side no longer
    than 1 + tolerance times the base's: a base seen edge-on shows one side only (a strip),
    a box or a shelf stands on something of another size."""
    want = base_size(V, band) if base is None else np.asarray(base, dtype=np.float64)
    got = np.array([frame.size_x, frame.size_y])
    i = int(np.argmax(got))
    r_long = got[i] / want[i]
    return bool(1.0 / (1.0 + tolerance) <= r_long <= 1.0 + tolerance
                and got[1 - i] <= (1.0 + tolerance) * want[1 - i])
