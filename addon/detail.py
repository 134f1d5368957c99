"""Detail stages: measured details the voxel network cannot resolve (numpy only).

Two stages read the points themselves, beside the network's output:

* the pair stage (`DetailStage`, `onnx/<model>.detail.json`) tells apart two
  classes the network confuses;
* the parameter stage (`ParamStage`, `onnx/<model>.params.npz`) corrects the
  network's parameter estimate of the identified class.

The pair stage:

The furniture network sees a cloud on a 24^3 grid, about 8 cm a voxel for a 2 m
table. Table_1 (tapered round legs, rails of 6-15 cm) and Table_5 (rounded
corners, square 5 cm legs, 8 cm rails) differ in details of 2-6 cm, so the
network confuses them (docs/results.md). This stage measures those details on
the points themselves (corner rounding of the top, leg widths low and high, the
depth of the rail band below the top, the leg set-back) and a small boosted-tree
classifier, trained by `training.train_detail` on virtual scans of the two
classes, splits the network's probability of the pair between them.

A model may have several such stages, one per confused pair (`DetailStages`; the
file then lists them under "stages"). Chair_1 (tube frame) and Chair_3 (wooden legs)
are the second furniture pair: the network tells them apart on isolated scans, but
not as well on the clusters the reconstruction cuts out of a room (occlusion, the
floor cut, neighbours), so that stage is learnt on such clusters
(`training.train_detail --pair Chair_1,Chair_3`) from the whole `measure` vector.

The classifier is plain data (`onnx/<model>.detail.json`: feature names, trees
as node arrays), evaluated here in numpy, so nothing is unpickled and the
add-on needs no extra package. One function computes the features for training
and for inference (`features`).
"""
from __future__ import annotations

import os

import numpy as np

from . import model_files
from .errors import ScanToCADError
from .preprocess import _canonicalise, _valid_points, resolve_settings

FORMAT = "scan_to_cad.detail/1"
#: The features see at most this many points (a deterministic subset): the
#: training clouds have 2048, so a dense cluster is measured like them.
N_POINTS = 2048

FEATURE_NAMES = (
    "top_length", "top_width", "top_height", "top_spacing",
    "corner_ratio_3cm_mean", "corner_ratio_3cm_min", "corner_ratio_3cm_n",
    "corner_ratio_6cm_mean", "corner_ratio_6cm_min", "corner_ratio_6cm_n",
    "corner_ratio_10cm_mean", "corner_ratio_10cm_min", "corner_ratio_10cm_n",
    "corner_gap_mean", "corner_gap_max", "corner_gap_n",
    "leg_low_major", "leg_low_minor", "leg_high_major", "leg_taper", "leg_low_n", "leg_both_n",
    "leg_setback_x", "leg_setback_y",
    "rail_x_depth_p5", "rail_x_depth_p50", "rail_x_share",
    "rail_y_depth_p5", "rail_y_depth_p50", "rail_y_share",
    "top_share", "below_share",
)


SHAPE_FEATURE_NAMES = (
    ("height", "length", "width", "z_low", "point_share")
    + tuple(f"z_hist_{i:02d}" for i in range(24))
    + tuple(f"band{b}_{k}" for b in range(8) for k in
            ("share", "ax_p50", "ax_p90", "ax_p99", "ay_p50", "ay_p90", "ay_p99", "r_p10", "r_p50", "r_p90"))
    + tuple(f"{view}_{i}_{j}" for view in ("top_xy", "below_xy", "side_xz", "side_yz")
            for i in range(8) for j in range(8)))
_Q_AXIS = np.array([0.5, 0.9, 0.99])
_Q_RADIAL = np.array([0.1, 0.5, 0.9])


def _quantiles(v: np.ndarray, qs: np.ndarray) -> np.ndarray:
    """Nearest-rank quantiles: the values of ranks round(q (n - 1)) (a partition, not a sort)."""
    k = np.round(qs * (len(v) - 1)).astype(np.int64)
    return np.partition(v, k)[k]


def _percentiles(v: np.ndarray, percents) -> np.ndarray:
    """np.percentile(v, percents) (linear interpolation), value for value the same, at a
    fraction of its cost on these small arrays (a partition at the ranks it reads, numpy's
    own interpolation)."""
    q = np.true_divide(np.asarray(percents, dtype=np.float64), 100)
    v = np.asarray(v, dtype=np.float64)
    vi = (len(v) - 1) * q
    lo_f = np.floor(vi)
    lo = lo_f.astype(np.intp)
    hi = np.minimum(lo + 1, len(v) - 1)
    s = np.partition(v, np.concatenate([lo, hi]))
    a, b = s[lo], s[hi]
    g = vi - lo_f
    diff = b - a
    # numpy's _lerp: from the upper neighbour where the fraction is at least one half.
    return np.where(g >= 0.5, b - diff * (1 - g), a + diff * g)


def _subset(local: np.ndarray) -> np.ndarray:
    local = np.asarray(local, dtype=np.float64)
    if len(local) > N_POINTS:
        local = local[np.random.default_rng(0).permutation(len(local))[:N_POINTS]]
    return local


def shape_features(local: np.ndarray) -> np.ndarray:
    """Generic shape measurements of a cleaned canonical cloud (`Prepared.local`), finer than
    the network's voxels: overall size, a 24-bin height histogram, per height band (eighths of
    the height) the spread of |x|, |y| and the radius, and 8 x 8 occupancy maps of the top
    slab and of the rest seen from above and of the two side views (each normalised to the
    cloud's extent). (len(SHAPE_FEATURE_NAMES),) float64; at most N_POINTS points are used."""
    local = _subset(local)
    x, y, z = local[:, 0], local[:, 1], local[:, 2]
    n = len(local)
    zq = _quantiles(z, np.array([0.005, 0.995]))
    H = max(float(zq[1]), 1e-3)
    x0, x1 = _quantiles(x, np.array([0.005, 0.995]))
    y0, y1 = _quantiles(y, np.array([0.005, 0.995]))
    hx, hy = max((x1 - x0) / 2, 1e-3), max((y1 - y0) / 2, 1e-3)
    zn = z / H
    hist = np.bincount(np.clip((zn * (24 / 1.02)).astype(np.int64), 0, 23), minlength=24) / n
    # Per height band: nearest-rank quantiles of |x|, |y| and the radius of the band's
    # points (one sort per quantity: by value, then stably by band).
    band = np.clip((zn * 8).astype(np.int64), 0, 7)
    band8 = band.astype(np.int8)  # a stable sort of small integers is a radix sort
    counts = np.bincount(band, minlength=8)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    bands = np.empty((8, 10))
    bands[:, 0] = counts / n
    for k, (v, qs) in enumerate(((np.abs(x), _Q_AXIS), (np.abs(y), _Q_AXIS), (np.hypot(x, y), _Q_RADIAL))):
        o = np.argsort(v)
        s = v[o[np.argsort(band8[o], kind="stable")]]  # by band, by value within it
        at = starts[:, None] + np.round(qs[None, :] * (counts[:, None] - 1)).astype(np.int64)
        bands[:, 1 + 3 * k:4 + 3 * k] = s[np.clip(at, 0, n - 1)]
    bands[counts < 4, 1:] = -1.0
    xi = np.clip(((x / hx + 1.02) * (8 / 2.04)).astype(np.int64), 0, 7)
    yi = np.clip(((y / hy + 1.02) * (8 / 2.04)).astype(np.int64), 0, 7)
    zi = np.clip((zn * (8 / 1.02)).astype(np.int64), 0, 7)
    top = zn > 1 - 0.05 / H
    n_top = int(top.sum())
    cell = xi * 8 + yi
    out = np.concatenate([
        [H, 2 * hx, 2 * hy, float(zq[0]), n / N_POINTS], hist, bands.ravel(),
        np.bincount(cell[top], minlength=64) / max(n_top, 1),
        np.bincount(cell[~top], minlength=64) / max(n - n_top, 1),
        np.bincount(xi * 8 + zi, minlength=64) / n,
        np.bincount(yi * 8 + zi, minlength=64) / n]).astype(np.float64)
    assert len(out) == len(SHAPE_FEATURE_NAMES)
    return out


def measure(local: np.ndarray) -> np.ndarray:
    """Everything the stages read from one cloud: shape_features, features_local, then
    seat_features (len(MEASURED_NAMES),). The one function training and inference both call."""
    local = _subset(local)  # once: the three then find it within N_POINTS and keep it whole
    return np.concatenate([shape_features(local), features_local(local), seat_features(local)])


def features(points: np.ndarray, settings=None) -> np.ndarray:
    """(N, 3) levelled cloud, metres, z up (floor at z = 0) -> (len(FEATURE_NAMES),) float64.

    The cloud is cleaned and oriented exactly as the network's preprocessing does
    (outlier removal, canonical yaw), then measured by `features_local`."""
    s = resolve_settings(settings)
    return features_local(_canonicalise(_valid_points(points, s), s)[0])


def features_local(local: np.ndarray) -> np.ndarray:
    """Features of a cleaned cloud in the preprocessing's canonical frame
    (`Prepared.local`: metres, major axis along x, z from the floor). At most
    N_POINTS of its points are used (a fixed subset); missing measurements are -1."""
    local = _subset(local)
    z = local[:, 2]
    H = float(_percentiles(z, [99.5])[0])
    top = local[z > H - 0.045]
    if len(top) < 10:
        top = local[z > H - 0.1]
    tx0, tx1 = _percentiles(top[:, 0], [0.5, 99.5])
    ty0, ty1 = _percentiles(top[:, 1], [0.5, 99.5])
    L, W = tx1 - tx0, ty1 - ty0
    spacing = float(np.sqrt(max(L * W, 1e-4) / max(len(top), 1)))
    f = [L, W, H, spacing]
    f += _corner_features(top, tx0, tx1, ty0, ty1, spacing)
    # Legs: horizontal spread of each quadrant's points in a low and a high band.
    below = local[(z > 0.02) & (z < H - 0.2)]
    lows, highs, ratios = [], [], []
    bsx, bsy, bz = np.sign(below[:, 0]), np.sign(below[:, 1]), below[:, 2]
    bands = [(bz >= z0) & (bz < z1) for z0, z1 in ((0.02, 0.2), (H - 0.4, H - 0.2))]
    for qx in (-1, 1):
        for qy in (-1, 1):
            quad = (bsx == qx) & (bsy == qy)
            res = []
            for in_band in bands:
                b = below[quad & in_band]
                if len(b) >= 6:
                    res.append(_principal_spreads(b[:, :2]))
                else:
                    res.append(None)
            if res[0] is not None:
                lows.append(res[0])
            if res[1] is not None:
                highs.append(res[1])
            if res[0] is not None and res[1] is not None:
                ratios.append(res[0][0] / max(res[1][0], 1e-4))
    f += [_median([a[0] for a in lows]) if lows else -1.0, _median([a[1] for a in lows]) if lows else -1.0,
          _median([a[0] for a in highs]) if highs else -1.0, _median(ratios) if ratios else -1.0,
          len(lows), len(ratios)]
    if len(below) > 10:
        f += [L / 2 - _percentiles(np.abs(below[:, 0]), [90])[0], W / 2 - _percentiles(np.abs(below[:, 1]), [90])[0]]
    else:
        f += [-1.0, -1.0]
    # Rail band: the points just below the top, away from the legs, along each axis.
    for axis, half in ((0, L / 2), (1, W / 2)):
        band = local[(z < H - 0.035) & (z > H - 0.25) & (np.abs(local[:, axis]) < half - 0.15)]
        if len(band) >= 5:
            p5, p50 = _percentiles(band[:, 2], [5, 50])
            f += [H - p5, H - p50, len(band) / len(local)]
        else:
            f += [-1.0, -1.0, 0.0]
    f += [len(top) / len(local), len(below) / len(local)]
    out = np.asarray(f, dtype=np.float64)
    assert len(out) == len(FEATURE_NAMES)
    return out


_CORNER_SIZES = np.array([0.03, 0.06, 0.10])[:, None, None]


def _corner_features(top: np.ndarray, tx0: float, tx1: float, ty0: float, ty1: float,
                     spacing: float) -> list:
    """Corner rounding of a horizontal slab's points `top` inside its box [tx0, tx1] x
    [ty0, ty1]: per square size d (3, 6, 10 cm) the mean and least corner ratio and how
    many corners were measured, then the corner gap's mean, largest and count."""
    corners = [(cx, sx, cy, sy) for cx, sx in ((tx0, 1), (tx1, -1)) for cy, sy in ((ty0, 1), (ty1, -1))]
    # (4 corners, points): each top point's offsets from each corner, inwards. A corner reads
    # only its points within 0.31 m along both edges: the largest squares' neighbours end at
    # 0.3 m, and a gap is measured only where an edge point lies within hypot(0.03, 0.3) < 0.31 m
    # of the corner, so no point left out can be the nearest.
    U = (top[:, 0][None, :] - np.array([c[0] for c in corners])[:, None]) * np.array([c[1] for c in corners])[:, None]
    V = (top[:, 1][None, :] - np.array([c[2] for c in corners])[:, None]) * np.array([c[3] for c in corners])[:, None]
    near = (U < 0.31) & (V < 0.31)
    counts = near.sum(axis=1)
    # The corners' points side by side, padded with NaN (no comparison holds for it).
    width = int(counts.max())
    pad_u, pad_v = np.full((4, width), np.nan), np.full((4, width), np.nan)
    for i in range(4):
        pad_u[i, :counts[i]], pad_v[i, :counts[i]] = U[i, near[i]], V[i, near[i]]
    U, V = pad_u, pad_v
    # Corner rounding: points in a d x d square at each corner against the mean of
    # the two squares beside it along the edges (1 for a sharp corner); (3 sizes, 4 corners).
    d = _CORNER_SIZES
    in_u, in_v = (U >= 0) & (U < d), (V >= 0) & (V < d)
    corner = np.count_nonzero(in_u & in_v, axis=2).tolist()
    ref = (0.5 * (np.count_nonzero((U >= 2 * d) & (U < 3 * d) & in_v, axis=2)
                  + np.count_nonzero(in_u & (V >= 2 * d) & (V < 3 * d), axis=2))).tolist()
    f: list = []
    for c_d, r_d in zip(corner, ref):
        ratios = [c / r for c, r in zip(c_d, r_d) if r >= 3]
        f += [sum(ratios) / len(ratios), min(ratios), len(ratios)] if ratios else [-1.0, -1.0, 0]
    # Corner gap: distance from the corner of the top's box to its nearest top point,
    # in units of the point spacing, where both edges near that corner were seen.
    near_u = np.count_nonzero((U < 0.03) & (V > 0.15) & (V < 0.3), axis=1)
    near_v = np.count_nonzero((V < 0.03) & (U > 0.15) & (U < 0.3), axis=1)
    seen = np.nonzero((near_u >= 2) & (near_v >= 2))[0]
    gaps = (np.fmin.reduce(np.hypot(np.maximum(U[seen], 0), np.maximum(V[seen], 0)), axis=1) / spacing).tolist() \
        if len(seen) else []
    f += [sum(gaps) / len(gaps), max(gaps), len(gaps)] if gaps else [-1.0, -1.0, 0]
    return f


def _principal_spreads(xy: np.ndarray) -> tuple[float, float]:
    """Standard deviations along the two principal axes of (n, 2) points (the square
    roots of the sample covariance's eigenvalues, major first), in closed form."""
    d = xy - np.add.reduce(xy, axis=0) / len(xy)  # = xy.mean(axis=0), without its overhead
    n1 = len(d) - 1
    sxx, syy, sxy = float(d[:, 0] @ d[:, 0]) / n1, float(d[:, 1] @ d[:, 1]) / n1, float(d[:, 0] @ d[:, 1]) / n1
    mid, half = (sxx + syy) / 2, float(np.hypot((sxx - syy) / 2, sxy))
    return float(np.sqrt(max(mid + half, 0.0))), float(np.sqrt(max(mid - half, 0.0)))


def _median(values: list) -> float:
    v = sorted(values)
    k = len(v) // 2
    return float(v[k]) if len(v) % 2 else (v[k - 1] + v[k]) / 2


_CORNER_NAMES = tuple(f"corner_ratio_{d}cm_{k}" for d in (3, 6, 10) for k in ("mean", "min", "n")) \
    + ("corner_gap_mean", "corner_gap_max", "corner_gap_n")
SEAT_FEATURE_NAMES = ("seat_z", "seat_z_rel", "seat_share", "seat_length", "seat_width", "seat_spacing") \
    + tuple("seat_" + n for n in _CORNER_NAMES)


def seat_features(local: np.ndarray) -> np.ndarray:
    """The largest horizontal slab below the top (a chair's seat, a table's shelf): the
    1 cm height bin between a quarter and four fifths of the height with the most points
    within 1 cm of it, then the points within 2 cm of that height measured as the top is
    (box, point spacing, corner rounding: a swivel chair's seat fillet, which the top,
    its back rest, does not show). (len(SEAT_FEATURE_NAMES),) float64, -1 where missing."""
    local = _subset(local)
    z = local[:, 2]
    H = float(_percentiles(z, [99.5])[0])
    lo, n_bins = 0.25 * H, max(int((0.8 - 0.25) * H / 0.01), 1)
    k = np.floor((z - lo) / 0.01).astype(np.int64)
    inside = (k >= 0) & (k < n_bins)
    counts = np.bincount(k[inside], minlength=n_bins)[:n_bins]
    window = np.convolve(counts, np.ones(3), mode="same")
    if not len(window) or window.max() < 10:
        return np.full(len(SEAT_FEATURE_NAMES), -1.0)
    zs = lo + (int(np.argmax(window)) + 0.5) * 0.01
    slab = local[np.abs(z - zs) < 0.02]
    tx0, tx1 = _percentiles(slab[:, 0], [0.5, 99.5])
    ty0, ty1 = _percentiles(slab[:, 1], [0.5, 99.5])
    L, W = tx1 - tx0, ty1 - ty0
    spacing = float(np.sqrt(max(L * W, 1e-4) / len(slab)))
    f = [zs, zs / max(H, 1e-3), len(slab) / len(local), L, W, spacing]
    f += _corner_features(slab, tx0, tx1, ty0, ty1, spacing)
    out = np.asarray(f, dtype=np.float64)
    assert len(out) == len(SEAT_FEATURE_NAMES)
    return out


MEASURED_NAMES = SHAPE_FEATURE_NAMES + FEATURE_NAMES + SEAT_FEATURE_NAMES
_N_SHAPE = len(SHAPE_FEATURE_NAMES)
_N_PAIR = len(FEATURE_NAMES)


# --------------------------------------------------------------------------- classifier

#: Deepest tree read (the shipped trees, of at most 15 leaves, have at most 14 levels).
MAX_TREE_DEPTH = 64


class Trees:
    """Boosted regression trees stored as node arrays, for one or several outputs.

    raw(X) = baseline[output] + the sum of the leaf values of that output's trees;
    for the binary classifier (one output) P(first class) = sigmoid(raw). The trees are
    packed into (n_trees, max_nodes) arrays and walked level by level for all trees at
    once, so one cloud costs a few dozen numpy calls."""

    def __init__(self, baseline, trees: list[dict], output=None, n_outputs: int = 1):
        trees = [{k: np.asarray(v) for k, v in t.items()} for t in trees]
        n = max((len(t["is_leaf"]) for t in trees), default=1)
        shape = (len(trees), n)
        packed = {"feature": np.zeros(shape, np.int64), "threshold": np.zeros(shape),
                  "missing_left": np.zeros(shape, bool), "left": np.zeros(shape, np.int64),
                  "right": np.zeros(shape, np.int64), "is_leaf": np.ones(shape, bool), "value": np.zeros(shape)}
        for i, t in enumerate(trees):
            k = len(t["is_leaf"])
            for key, arr in packed.items():
                arr[i, :k] = t[key].astype(arr.dtype)
        self._setup(baseline, packed, np.zeros(len(trees), np.int64) if output is None else output, n_outputs)

    @classmethod
    def from_packed(cls, baseline, packed: dict, output, n_outputs: int) -> "Trees":
        """From the (n_trees, max_nodes) arrays themselves (the parameter stage's file)."""
        self = cls.__new__(cls)
        self._setup(baseline, packed, output, n_outputs)
        return self

    def _setup(self, baseline, packed: dict, output, n_outputs: int) -> None:
        self.baseline = np.broadcast_to(np.asarray(baseline, np.float64), (n_outputs,)).copy()
        self.feature = np.asarray(packed["feature"], np.int64)
        self.threshold = np.asarray(packed["threshold"], np.float64)
        self.missing_left = np.asarray(packed["missing_left"]).astype(bool)
        self.left = np.asarray(packed["left"], np.int64)
        self.right = np.asarray(packed["right"], np.int64)
        self.is_leaf = np.asarray(packed["is_leaf"]).astype(bool)
        self.value = np.asarray(packed["value"], np.float64)
        self.output = np.asarray(output, np.int64)
        T, n = self.is_leaf.shape
        for name in ("feature", "threshold", "missing_left", "left", "right", "value"):
            if getattr(self, name).shape != (T, n):
                raise ValueError(f"tree array {name} has shape {getattr(self, name).shape}, expected {(T, n)}")
        inner = ~self.is_leaf
        if (self.output.shape != (T,) or (T and (self.output.min() < 0 or self.output.max() >= n_outputs))
                or (inner & ((self.left <= 0) | (self.left >= n) | (self.right <= 0) | (self.right >= n)
                             | (self.feature < 0))).any()):
            raise ValueError("tree arrays are inconsistent (child, feature or output index out of range)")
        self.n_features = int(self.feature[inner].max()) + 1 if inner.any() else 0
        # Per output, a (n_trees, n_outputs) 0/1 matrix sums each output's leaf values.
        self._onehot = np.zeros((T, n_outputs))
        self._onehot[np.arange(T), self.output] = 1.0
        # Longest root-to-leaf path bounds the walk (each step moves every unfinished tree one level).
        self.depth = self._max_depth()
        self._flatten()

    def _max_depth(self) -> int:
        """Levels of the deepest tree, walking each tree's set of nodes level by level."""
        T, n = self.is_leaf.shape
        level = np.zeros((T, n), bool)
        level[:, 0] = True
        depth = 0
        while True:
            inner = level & ~self.is_leaf
            if not inner.any():
                return depth
            if depth >= n:
                raise ValueError("tree arrays are inconsistent (a cycle)")
            if depth >= MAX_TREE_DEPTH:  # the walk costs a pass over every node per level
                raise ValueError(f"a tree is deeper than {MAX_TREE_DEPTH} levels")
            t, k = np.nonzero(inner)
            level = np.zeros((T, n), bool)
            level[t, self.left[t, k]] = True
            level[t, self.right[t, k]] = True
            depth += 1

    def _flatten(self) -> None:
        """Flat (n_trees * max_nodes) arrays with global node indices. The walk reads a
        node's feature, threshold and children only while it is not a leaf."""
        T, n = self.is_leaf.shape
        offset = np.repeat(np.arange(T) * n, n)
        self._f_feature = self.feature.ravel()
        self._f_threshold = self.threshold.ravel()
        self._f_left = self.left.ravel() + offset
        self._f_right = self.right.ravel() + offset
        self._f_missing_left = self.missing_left.ravel()
        self._f_value = self.value.ravel()
        self._f_leaf = self.is_leaf.ravel()
        self._roots = np.arange(T) * n

    def _leaf_values(self, X: np.ndarray) -> np.ndarray:
        X = np.atleast_2d(np.asarray(X, dtype=np.float64))
        if X.shape[1] < self.n_features:
            raise ValueError(f"the trees read {self.n_features} features, got {X.shape[1]}")
        B, T = len(X), len(self._roots)
        node = np.tile(self._roots, B)  # (B * T,): each cloud's node in each tree
        rows = np.repeat(np.arange(B) * X.shape[1], T)
        flat_x = X.ravel()
        missing = bool(np.isnan(flat_x).any())
        # Each level moves only the walks not yet at a leaf (most trees end well above
        # the deepest one's depth).
        active = np.nonzero(~self._f_leaf[node])[0]
        for _ in range(self.depth):
            if not len(active):
                break
            n = node[active]
            x = flat_x[rows[active] + self._f_feature[n]]
            go_left = x <= self._f_threshold[n]
            if missing:
                go_left = np.where(np.isnan(x), self._f_missing_left[n], go_left)
            n = np.where(go_left, self._f_left[n], self._f_right[n])
            node[active] = n
            active = active[~self._f_leaf[n]]
        return self._f_value[node].reshape(B, T)

    def raw_outputs(self, X: np.ndarray) -> np.ndarray:
        """(B, n_outputs)."""
        return self.baseline + self._leaf_values(X) @ self._onehot

    def raw(self, X: np.ndarray) -> np.ndarray:
        """(B,) of the first output (the classifier's only one)."""
        return self.raw_outputs(X)[:, 0]

    def proba(self, X: np.ndarray) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-self.raw(X)))


def _check_stage(meta: dict, fmt: str, kind: str, names: tuple, source: str, retrain: str) -> None:
    """A stage file's format and feature list must be those this add-on computes."""
    if meta.get("format") != fmt:
        raise ScanToCADError(f"{source} is not a {kind} file ({meta.get('format')!r})")
    if list(meta["features"]) != list(names):
        raise ScanToCADError(f"{source} was trained on other features than this add-on computes; "
                             f"retrain it ({retrain})")


class DetailStage:
    """Splits the network's probability of `pair` (first, second) by the trees' verdict.

    Its trees read either `features_local` (FEATURE_NAMES: the details of a table) or the
    whole `measure` vector (MEASURED_NAMES), as the stage's "features" list says, then
    (where "uses_logit_difference") the pair's logit difference."""

    def __init__(self, meta: dict, class_names: list[str], source: str):
        try:
            self.measured = list(meta.get("features", ())) == list(MEASURED_NAMES)
            _check_stage(meta, FORMAT, "detail-stage", MEASURED_NAMES if self.measured else FEATURE_NAMES, source,
                         "python -m training.train_detail")
            self.pair = tuple(meta["pair"])
            self.index = tuple(class_names.index(c) for c in self.pair)
            self.uses_logit = bool(meta.get("uses_logit_difference", True))
            self.trees = Trees(meta["baseline"], meta["trees"])
            n_inputs = len(MEASURED_NAMES if self.measured else FEATURE_NAMES) + int(self.uses_logit)
            if self.trees.n_features > n_inputs:  # else the walk would index past a row when it runs
                raise ValueError(f"its trees read feature {self.trees.n_features - 1} of {n_inputs} inputs")
        except ScanToCADError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise ScanToCADError(f"Detail-stage file {source} is incomplete or does not fit the model: {exc}") from None
        self.meta, self.source = meta, source

    def inputs(self, local: np.ndarray, logits: np.ndarray, measured: np.ndarray | None = None) -> np.ndarray:
        """The classifier's input for one cloud: `features_local(local)` or `measure(local)`
        (+ the pair's logit difference); `measured` (that cloud's `measure(local)`) saves
        measuring it again."""
        if self.measured:
            f = measure(local) if measured is None else measured
        else:
            f = features_local(local) if measured is None else measured[_N_SHAPE:_N_SHAPE + _N_PAIR]
        if self.uses_logit:
            f = np.append(f, float(logits[self.index[0]] - logits[self.index[1]]))
        return f

    def apply(self, locals_, logits: np.ndarray, probs: np.ndarray, measured: list | None = None) -> np.ndarray:
        """locals_: each cloud's `Prepared.local`; probs (B, C) -> a copy where, for clouds
        whose top class is one of the pair, the pair's summed probability is split by
        the trees' P(first). measured: each cloud's `measure(local)` where already known."""
        out = probs.copy()
        a, b = self.index
        todo = [i for i in range(len(probs)) if int(probs[i].argmax()) in (a, b)]
        if not todo:
            return out
        X = np.stack([self.inputs(locals_[i], logits[i], None if measured is None else measured[i]) for i in todo])
        p = self.trees.proba(X)
        for i, pa in zip(todo, p):
            total = probs[i, a] + probs[i, b]
            out[i, a], out[i, b] = total * pa, total * (1.0 - pa)
        return out


class DetailStages:
    """The pair stages of one model, applied one after the other (their pairs share no
    class). A detail file holds one stage (its fields at the top level) or several
    ({"format", "model_sha256", "stages": [stage, ...]})."""

    def __init__(self, meta: dict, class_names: list[str], source: str):
        metas = meta.get("stages") if "stages" in meta else [meta]
        if not isinstance(metas, list) or not metas or not all(isinstance(m, dict) for m in metas):
            raise ScanToCADError(f"Detail-stage file {source} has no valid list of stages")
        self.stages = [DetailStage(m if "stages" not in meta else dict(m, format=meta.get("format")), class_names,
                                   source) for m in metas]
        seen = [c for st in self.stages for c in st.pair]
        if len(set(seen)) != len(seen):
            raise ScanToCADError(f"Detail-stage file {source}: a class is in more than one pair ({seen})")
        self.meta, self.source = meta, source

    @property
    def pairs(self) -> list[tuple[str, str]]:
        return [st.pair for st in self.stages]

    @property
    def needs_measure(self) -> bool:
        return any(st.measured for st in self.stages)

    def apply(self, locals_, logits: np.ndarray, probs: np.ndarray, measured: list | None = None) -> np.ndarray:
        for st in self.stages:
            probs = st.apply(locals_, logits, probs, measured)
        return probs


PARAMS_FORMAT = "scan_to_cad.params/1"
_TREE_KEYS = ("feature", "threshold", "missing_left", "left", "right", "is_leaf", "value", "output", "baseline")


class ParamStage:
    """Corrects the network's parameter estimate of each cloud's identified class.

    Per class, boosted regression trees (one output per parameter) read the measured
    features (`measure`), the network's normalised estimate of that class's parameters
    and its logit for the class, and give a correction in normalised units (0..1 over
    the registry range); the result is clipped to [0, 1]. Trained by
    `training.train_detail --params` on virtual scans the network never saw."""

    def __init__(self, meta: dict, arrays, class_names: list[str], slices: list[tuple[int, int]], source: str):
        try:
            _check_stage(meta, PARAMS_FORMAT, "parameter-stage", MEASURED_NAMES, source,
                         "python -m training.train_detail --params")
            self.trees: dict[int, Trees] = {}
            for name, k in meta["classes"].items():
                ci = class_names.index(name)
                if slices[ci][1] - slices[ci][0] != int(k):
                    raise ValueError(f"{name} has {slices[ci][1] - slices[ci][0]} parameters, the stage {k}")
                arr = {key: arrays[f"{name}/{key}"] for key in _TREE_KEYS}
                trees = Trees.from_packed(arr["baseline"], arr, arr["output"], int(k))
                if trees.n_features > len(MEASURED_NAMES) + int(k) + 1:
                    raise ValueError(f"{name}'s trees read feature {trees.n_features - 1}, beyond the inputs")
                self.trees[ci] = trees
        except ScanToCADError:
            raise
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise ScanToCADError(f"Parameter-stage file {source} is incomplete or does not fit the model: "
                                 f"{exc}") from None
        self.slices, self.meta, self.source = slices, meta, source

    @staticmethod
    def inputs(measured: np.ndarray, net_params: np.ndarray, logit: float) -> np.ndarray:
        """One cloud's input row for a class: measure(local), the network's normalised estimate
        of the class's parameters (clipped to [0, 1]) and its logit for the class."""
        return np.concatenate([measured, np.clip(np.asarray(net_params, np.float64), 0.0, 1.0), [float(logit)]])

    def apply(self, measured: list, logits: np.ndarray, params: np.ndarray, classes: np.ndarray) -> np.ndarray:
        """params (B, P_total) normalised -> a copy in which each cloud's slice of its class
        `classes[b]` (where the stage has trees for it) is corrected; other slices unchanged."""
        out = np.array(params, dtype=np.float64, copy=True)
        for ci, trees in self.trees.items():
            rows = np.nonzero(np.asarray(classes) == ci)[0]
            if not len(rows):
                continue
            a, b = self.slices[ci]
            X = np.stack([self.inputs(measured[r], params[r, a:b], logits[r, ci]) for r in rows])
            out[rows, a:b] = np.clip(X[:, len(MEASURED_NAMES):len(MEASURED_NAMES) + b - a]
                                     + trees.raw_outputs(X), 0.0, 1.0)
        return out


def params_path(model_path: str) -> str:
    return os.path.splitext(model_path)[0] + ".params.npz"


def load_params_stage(model_path: str, class_names: list[str], slices: list[tuple[int, int]]) -> ParamStage | None:
    """The parameter stage beside a model (`<model>.params.npz`: node arrays plus a JSON
    "meta" entry, read without pickle, each array's header checked before it is read:
    model_files.read_params_file), or None when there is none."""
    path = params_path(model_path)
    if not os.path.isfile(path):
        return None
    meta, arrays = model_files.read_params_file(path)
    _check_owner(meta, "Parameter-stage", path, model_path, "python -m training.train_detail --params")
    return ParamStage(meta, arrays, class_names, slices, path)


def detail_path(model_path: str) -> str:
    return os.path.splitext(model_path)[0] + ".detail.json"


def load_detail(model_path: str, class_names: list[str]) -> DetailStages | None:
    """The pair stages beside a model (`<model>.detail.json`), or None when there are none."""
    path = detail_path(model_path)
    if not os.path.isfile(path):
        return None
    meta = model_files.read_json(path, "Detail-stage")
    model_files.check_detail_file(meta, path)
    _check_owner(meta, "Detail-stage", path, model_path, "python -m training.train_detail")
    return DetailStages(meta, class_names, path)


def _check_owner(meta, kind: str, path: str, model_path: str, retrain: str) -> None:
    """A stage's metadata must be an object naming the model file beside it: the trees read
    that network's outputs, so a stage trained beside another network would be wrong
    without a sign."""
    if not isinstance(meta, dict):
        raise ScanToCADError(f"{kind} file {path} is not a JSON object")
    if meta.get("model_sha256") != model_sha256(model_path):
        raise ScanToCADError(f"{kind} file {path} was trained for another {os.path.basename(model_path)}; "
                             f"retrain it ({retrain}) or remove it")


def model_sha256(model_path: str) -> str | None:
    """SHA-256 of a model file (hex), or None when it cannot be read; hashed once per
    file version (model_files.file_sha256), however many files beside it ask."""
    return model_files.file_sha256(model_path)
