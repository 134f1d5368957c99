"""THE preprocessing shared by training and inference (numpy only).

A levelled cloud (z up, the floor at z = 0) is centred (x, y by the bounding-box
centre; z stays measured from the floor, or from the cloud's lowest point where
that lies below the floor, setting z_reference), optionally turned about Z into a canonical
yaw (PCA of the horizontal coordinates, deterministic sign), measured into the
7-value size vector G_r = (X_max, X_min, diagonal) in metres, scaled
isotropically into a G^3 grid and voxelised into C channels.

Whatever the network sees in training is produced by this module, and the
settings used are stored in the model metadata, so Blender sees the same.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from .errors import ScanToCADError

#: Default settings; stored verbatim in every model's metadata JSON.
DEFAULT_SETTINGS: dict = {
    "grid": 24,            # G: voxels per side (docs/tuning.md)
    "canonical_yaw": True,  # rotate about Z so the major horizontal axis is +X
    "channels": ["occupancy", "density", "height"],
    "min_points": 16,
    # "floor": heights stay measured from z = 0 (the floor of a levelled scan, the
    # ground of a template), or from the lowest point if that is below it: a cluster
    # whose lowest centimetres the floor removal cut keeps its true height.
    # "min": heights from the lowest point.
    "z_reference": "floor",
    # Statistical outlier removal before anything is measured: a point whose mean
    # distance to its k nearest neighbours exceeds mean + ratio * std of those means
    # is dropped, so flying pixels and stray points do not stretch the bounding box
    # (and with it G_r and the grid scale). 0 neighbours = off.
    "outlier_neighbors": 8,
    "outlier_std_ratio": 2.0,
}

CHANNELS = ("occupancy", "density", "height")


@dataclass
class Prepared:
    """One preprocessed cloud.

    voxels: (C, G, G, G) float32, axes (channel, x, y, z).
    size: (7,) float32, G_r = (X_max (3), X_min (3), bbox diagonal) in metres,
        computed after centring and canonical rotation, before scaling.
    center: (3,) float64, the offset subtracted from the input points.
    rotation: (3, 3) float64, canonical = (points - center) @ rotation.T.
    scale: float, metres per unit grid side (the largest extent).
    local: (N, 3) float64, the cleaned points in that canonical frame (metres; z from
        the floor), what the detail stage (addon/detail.py) measures.
    variant: what the points are (`preprocess_variants`): "cloud" (the cleaned cloud),
        "subset" (one of its disjoint subsets) or "copy" (a mirrored or jittered copy).
        The detail stages measure the first two kinds and not copies.
    """
    voxels: np.ndarray
    size: np.ndarray
    center: np.ndarray
    rotation: np.ndarray
    scale: float
    local: np.ndarray | None = None
    variant: str = "cloud"


def resolve_settings(settings: Mapping | None = None) -> dict:
    """Defaults overlaid with `settings`; unknown keys or channels are an error."""
    out = dict(DEFAULT_SETTINGS)
    if settings:
        unknown = set(settings) - set(DEFAULT_SETTINGS)
        if unknown:
            raise ScanToCADError(f"Unknown preprocessing setting(s): {sorted(unknown)}")
        out.update(settings)
    out["channels"] = list(out["channels"])
    bad = [c for c in out["channels"] if c not in CHANNELS]
    if bad or not out["channels"]:
        raise ScanToCADError(f"Preprocessing channels must be among {CHANNELS}, got {out['channels']}")
    if out["z_reference"] not in ("floor", "min"):
        raise ScanToCADError(f"Preprocessing z_reference must be 'floor' or 'min', got {out['z_reference']!r}")
    if int(out["grid"]) < 4:
        raise ScanToCADError("Preprocessing grid must be at least 4")
    out["grid"] = int(out["grid"])
    return out


def canonical_rotation(xy: np.ndarray) -> np.ndarray:
    """Rotation about Z (3, 3) that turns the major horizontal axis of `xy` (N, 2) onto +X.

    Sign rule (deterministic, independent of the input yaw): the 180-degree
    ambiguity of the eigenvector is resolved by making the third moment (skew)
    along the new X non-negative; if X carries no skew, along the new Y; if
    neither does (symmetric shapes), by the input direction. Always a proper
    rotation (Y = Z x X), never a reflection."""
    c = xy - xy.mean(axis=0)
    cov = c.T @ c / max(len(c), 1)
    _, evecs = np.linalg.eigh(cov)
    major = evecs[:, 1]
    minor = np.array([-major[1], major[0]])
    for axis in (major, minor):
        proj = c @ axis
        skew = float(np.mean(proj ** 3)) / (float(np.mean(np.abs(proj))) ** 3 + 1e-12)
        if abs(skew) > 1e-2:
            if skew < 0:
                major, minor = -major, -minor
            break
    else:
        if major[0] < 0 or (major[0] == 0 and major[1] < 0):
            major, minor = -major, -minor
    rot = np.eye(3)
    rot[0, :2] = major
    rot[1, :2] = minor
    return rot


def _finite_points(points: np.ndarray, s: dict) -> np.ndarray:
    """The finite rows of an (N, 3) cloud as float64; at least `min_points` of them or an error."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ScanToCADError(f"A point cloud must be an (N, 3) array, got shape {pts.shape}")
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        pts = pts[finite]
    if len(pts) < int(s["min_points"]):
        raise ScanToCADError(f"A cluster has {len(pts)} valid points; at least {s['min_points']} are needed")
    return pts


def _clean(pts: np.ndarray, s: dict) -> np.ndarray:
    """Statistical outlier removal of finite points (a cloud that would lose too many keeps all)."""
    kept = remove_outliers(pts, int(s["outlier_neighbors"]), float(s["outlier_std_ratio"]))
    # A degenerate cloud (every point the same: zero spread) can lose all its points.
    return kept if len(kept) >= int(s["min_points"]) else pts


def _valid_points(points: np.ndarray, s: dict) -> np.ndarray:
    """The finite points of a cloud, cleaned of outliers (`_finite_points`, `_clean`)."""
    return _clean(_finite_points(points, s), s)


def remove_outliers(pts: np.ndarray, k: int, std_ratio: float) -> np.ndarray:
    """Statistical outlier removal (open3d, deterministic): keep the points whose mean
    distance to their k nearest neighbours is at most mean + std_ratio * std over the cloud."""
    if k <= 0 or len(pts) <= 2 * k:
        return pts
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    _, keep = pcd.remove_statistical_outlier(k, std_ratio)
    return pts[np.asarray(keep, dtype=np.int64)]


def bounds(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """a.min(axis=0), a.max(axis=0) of an (N, k) array, the same values, column by column:
    on a row-major array numpy's axis-0 reduction is several times slower (on 1M points,
    43 ms against 5 ms for the minimum)."""
    cols = range(a.shape[1])
    return np.array([a[:, i].min() for i in cols]), np.array([a[:, i].max() for i in cols])


def _canonicalise(pts: np.ndarray, s: dict):
    """(N, 3) float64 -> local (N, 3), center (3,), rotation (3, 3), size (7,) float32, extent."""
    lo, hi = bounds(pts)
    z0 = min(lo[2], 0.0) if s["z_reference"] == "floor" else lo[2]
    center = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, z0])
    local = pts - center
    if s["canonical_yaw"]:
        rot = canonical_rotation(local[:, :2])
        local = local @ rot.T
        lo2, hi2 = bounds(local)
        # Re-centre the footprint in the rotated frame so the grid is filled symmetrically.
        shift = np.array([(lo2[0] + hi2[0]) / 2, (lo2[1] + hi2[1]) / 2, 0.0])
        local -= shift
        center = center + rot.T @ shift
    else:
        rot = np.eye(3)
    xmin, xmax = bounds(local)
    diag = float(np.linalg.norm(xmax - xmin))
    size = np.concatenate([xmax, xmin, [diag]]).astype(np.float32)
    extent = float(max((xmax - xmin).max(), 1e-6))
    return local, center, rot, size, extent


def preprocess_points(points: np.ndarray, n_points: int, settings: Mapping | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """The point-based baseline's input: the same centring, rotation and scaling
    as `preprocess`, resampled to `n_points` -> ((n_points, 3) float32 in units of
    the largest extent, size (7,) float32). The resampling is deterministic
    (fixed seed), with repetition when the cloud is smaller."""
    s = resolve_settings(settings)
    pts = _valid_points(points, s)
    local, _, _, size, extent = _canonicalise(pts, s)
    rng = np.random.default_rng(0)
    idx = rng.permutation(len(local))[:n_points] if len(local) >= n_points else \
        rng.integers(0, len(local), n_points)
    return (local[idx] / extent).astype(np.float32), size


def preprocess(points: np.ndarray, settings: Mapping | None = None) -> Prepared:
    """Centre, orient, measure, scale and voxelise one levelled cloud.

    points: (N, 3) float, metres, z up. Non-finite rows are ignored; the input
    array is never modified. Raises ScanToCADError if fewer than
    `min_points` finite points remain."""
    s = resolve_settings(settings)
    return _prepare_clean(_valid_points(points, s), s)


#: Test-time variants (`preprocess_variants`): variant k > 0 is the cleaned cloud mirrored
#: in Y where k is odd (the furniture model trained with mirrored clouds), and from k = 2 a
#: random VARIANT_KEEP of its points with Gaussian jitter of VARIANT_JITTER metres (both within
#: the training augmentation), drawn with seed k: the same cloud always gives the same variants.
VARIANT_KEEP = 0.8
VARIANT_JITTER = 0.002


def variant_points(pts: np.ndarray, k: int, mirror: bool = True) -> np.ndarray:
    """Variant k of a cleaned (N, 3) cloud (see VARIANT_KEEP); k = 0 is the cloud itself.
    Without `mirror` (a model not trained on mirrored clouds: the robot) every k > 0 is a
    subset with jitter."""
    if k == 0:
        return pts
    q = np.array(pts, dtype=np.float64)
    if mirror and k % 2 == 1:
        q[:, 1] = -q[:, 1]
    if k >= 2 or not mirror:
        rng = np.random.default_rng(k)
        n = max(min(len(q), 16), int(round(len(q) * VARIANT_KEEP)))
        q = q[np.sort(rng.choice(len(q), n, replace=False))]
        q += rng.normal(0.0, VARIANT_JITTER, q.shape)
    return q


#: With `subsets` (`preprocess_variants`), a cloud of at least 2 x SUBSET_POINTS finite
#: points has as its test-time variants disjoint random subsets of SUBSET_POINTS points
#: each, as many as it holds up to the number asked for, each cleaned of outliers on its
#: own: each is a cloud like the 2048-point clouds the networks were trained on, and their
#: sampling errors are independent (for densely scanned single objects; what it gains:
#: docs/tuning.md, ReconstructSettings.subset_models).
SUBSET_POINTS = 2048


def subset_count(n_points: int, n: int) -> int:
    """How many disjoint subsets `preprocess_variants` with `subsets` makes of a cloud of
    n_points finite points when n variants are asked for (0: the cloud and its copies)."""
    return min(n, n_points // SUBSET_POINTS) if n > 1 and n_points >= 2 * SUBSET_POINTS else 0


def preprocess_variants(points: np.ndarray, n: int, settings: Mapping | None = None,
                        mirror: bool = True, subsets: bool = False) -> list[Prepared]:
    """`preprocess` of the cloud's test-time variants: the cloud cleaned once and its
    n - 1 copies (`variant_points`; variant "copy"), the first being exactly
    `preprocess(points, settings)`. With `subsets`, a cloud of at least 2 x SUBSET_POINTS
    finite points gives instead min(n, N // SUBSET_POINTS) disjoint subsets of
    SUBSET_POINTS points (drawn with a fixed seed, each in the cloud's order, each cleaned
    and then prepared as `preprocess` does; variant "subset")."""
    if n < 1:
        raise ScanToCADError(f"The number of test-time variants must be at least 1, got {n}")
    s = resolve_settings(settings)
    pts = _finite_points(points, s)
    m = subset_count(len(pts), n) if subsets else 0
    if m:
        order = np.random.default_rng(0).permutation(len(pts))
        parts = [pts[np.sort(order[k * SUBSET_POINTS:(k + 1) * SUBSET_POINTS])] for k in range(m)]
        preps = [_prepare_clean(_clean(q, s), s) for q in parts]
        for p in preps:
            p.variant = "subset"
        return preps
    pts = _clean(pts, s)
    preps = [_prepare_clean(variant_points(pts, k, mirror), s) for k in range(n)]
    for p in preps[1:]:
        p.variant = "copy"
    return preps


_GRID_SHIFT = np.array([0.5, 0.5, 0.0])


def _prepare_clean(pts: np.ndarray, s: dict) -> Prepared:
    """Canonicalise and voxelise a cleaned cloud (the body of `preprocess`)."""
    local, center, rot, size, extent = _canonicalise(pts, s)
    g = s["grid"]
    # Grid unit cube: x, y in [-0.5, 0.5] * extent, z in [0, 1] * extent.
    u = local / extent + _GRID_SHIFT
    idx = np.floor(u * g).astype(np.int64)
    np.clip(idx, 0, g - 1, out=idx)
    flat = (idx[:, 0] * g + idx[:, 1]) * g + idx[:, 2]
    counts = np.bincount(flat, minlength=g ** 3).astype(np.float32)
    chans = []
    occupied = counts > 0
    for name in s["channels"]:
        if name == "occupancy":
            chans.append(occupied.astype(np.float32))
        elif name == "density":
            # Count relative to the mean count of occupied voxels, squashed to [0, 1).
            mean = counts[occupied].mean()
            rel = counts / mean
            chans.append((rel / (1.0 + rel)).astype(np.float32))
        elif name == "height":
            # Mean offset of the points within their voxel along z, in [0, 1].
            frac = (u[:, 2] * g - idx[:, 2]).clip(0.0, 1.0)
            sums = np.bincount(flat, weights=frac, minlength=g ** 3)
            chans.append(np.where(occupied, sums / np.maximum(counts, 1), 0.0).astype(np.float32))
    voxels = np.stack(chans).reshape(len(chans), g, g, g)
    return Prepared(voxels=voxels, size=size, center=center, rotation=rot, scale=extent, local=local)


def preprocess_batch(clouds: Sequence[np.ndarray], settings: Mapping | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Preprocess several clouds -> voxels (B, C, G, G, G) float32, size (B, 7) float32."""
    return stack_prepared(preprocess_all(clouds, settings))


def preprocess_all(clouds: Sequence[np.ndarray], settings: Mapping | None = None) -> list[Prepared]:
    """`preprocess` of each cloud; ScanToCADError for an empty list."""
    if len(clouds) == 0:
        raise ScanToCADError("No point clouds to preprocess")
    return [preprocess(c, settings) for c in clouds]


def stack_prepared(preps: Sequence[Prepared]) -> tuple[np.ndarray, np.ndarray]:
    """Prepared clouds -> the network's batch: voxels (B, C, G, G, G), size (B, 7), float32."""
    return (np.stack([p.voxels for p in preps]).astype(np.float32, copy=False),
            np.stack([p.size for p in preps]).astype(np.float32, copy=False))
