"""Detail stage: tells apart two classes the voxel network confuses (numpy only).

The furniture network sees a cloud on a 24^3 grid, about 8 cm a voxel for a 2 m
table. Table_1 (tapered round legs, rails of 6-15 cm) and Table_5 (rounded
corners, square 5 cm legs, 8 cm rails) differ in details of 2-6 cm, so the
network confuses them (docs/results.md). This stage measures those details on
the points themselves (corner rounding of the top, leg widths low and high, the
depth of the rail band below the top, the leg set-back) and a small boosted-tree
classifier, trained by `training.train_detail` on virtual scans of the two
classes, splits the network's probability of the pair between them.

The classifier is plain data (`onnx/<model>.detail.json`: feature names, trees
as node arrays), evaluated here in numpy, so nothing is unpickled and the
add-on needs no extra package. One function computes the features for training
and for inference (`features`).
"""
from __future__ import annotations

import json
import os

import numpy as np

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
    local = np.asarray(local, dtype=np.float64)
    if len(local) > N_POINTS:
        local = local[np.random.default_rng(0).permutation(len(local))[:N_POINTS]]
    z = local[:, 2]
    H = float(np.percentile(z, 99.5))
    top = local[z > H - 0.045]
    if len(top) < 10:
        top = local[z > H - 0.1]
    tx0, tx1 = np.percentile(top[:, 0], [0.5, 99.5])
    ty0, ty1 = np.percentile(top[:, 1], [0.5, 99.5])
    L, W = tx1 - tx0, ty1 - ty0
    spacing = float(np.sqrt(max(L * W, 1e-4) / max(len(top), 1)))
    f = [L, W, H, spacing]
    corners = [(cx, sx, cy, sy) for cx, sx in ((tx0, 1), (tx1, -1)) for cy, sy in ((ty0, 1), (ty1, -1))]
    # Corner rounding: points in a d x d square at each corner against the mean of
    # the two squares beside it along the edges (1 for a sharp corner).
    for d in (0.03, 0.06, 0.10):
        ratios = []
        for cx, sx, cy, sy in corners:
            u, v = (top[:, 0] - cx) * sx, (top[:, 1] - cy) * sy
            corner = np.sum((u >= 0) & (u < d) & (v >= 0) & (v < d))
            ref = 0.5 * (np.sum((u >= 2 * d) & (u < 3 * d) & (v >= 0) & (v < d))
                         + np.sum((u >= 0) & (u < d) & (v >= 2 * d) & (v < 3 * d)))
            if ref >= 3:
                ratios.append(corner / ref)
        f += [np.mean(ratios) if ratios else -1.0, np.min(ratios) if ratios else -1.0, len(ratios)]
    # Corner gap: distance from the corner of the top's box to its nearest top point,
    # in units of the point spacing, where both edges near that corner were seen.
    gaps = []
    for cx, sx, cy, sy in corners:
        u, v = (top[:, 0] - cx) * sx, (top[:, 1] - cy) * sy
        near_u = np.sum((u < 0.03) & (v > 0.15) & (v < 0.3))
        near_v = np.sum((v < 0.03) & (u > 0.15) & (u < 0.3))
        if near_u >= 2 and near_v >= 2:
            gaps.append(float(np.min(np.hypot(np.maximum(u, 0), np.maximum(v, 0)))) / spacing)
    f += [np.mean(gaps) if gaps else -1.0, np.max(gaps) if gaps else -1.0, len(gaps)]
    # Legs: horizontal spread of each quadrant's points in a low and a high band.
    below = local[(z > 0.02) & (z < H - 0.2)]
    lows, highs, ratios = [], [], []
    for qx in (-1, 1):
        for qy in (-1, 1):
            q = below[(np.sign(below[:, 0]) == qx) & (np.sign(below[:, 1]) == qy)]
            res = []
            for z0, z1 in ((0.02, 0.2), (H - 0.4, H - 0.2)):
                b = q[(q[:, 2] >= z0) & (q[:, 2] < z1)]
                if len(b) >= 6:
                    c = b[:, :2] - np.median(b[:, :2], axis=0)
                    ev = np.linalg.eigvalsh(np.cov(c.T))
                    res.append((float(np.sqrt(max(ev[1], 0))), float(np.sqrt(max(ev[0], 0)))))
                else:
                    res.append(None)
            if res[0] is not None:
                lows.append(res[0])
            if res[1] is not None:
                highs.append(res[1])
            if res[0] is not None and res[1] is not None:
                ratios.append(res[0][0] / max(res[1][0], 1e-4))
    f += [np.median([a[0] for a in lows]) if lows else -1.0, np.median([a[1] for a in lows]) if lows else -1.0,
          np.median([a[0] for a in highs]) if highs else -1.0, np.median(ratios) if ratios else -1.0,
          len(lows), len(ratios)]
    if len(below) > 10:
        f += [L / 2 - np.percentile(np.abs(below[:, 0]), 90), W / 2 - np.percentile(np.abs(below[:, 1]), 90)]
    else:
        f += [-1.0, -1.0]
    # Rail band: the points just below the top, away from the legs, along each axis.
    for axis, half in ((0, L / 2), (1, W / 2)):
        band = local[(z < H - 0.035) & (z > H - 0.25) & (np.abs(local[:, axis]) < half - 0.15)]
        if len(band) >= 5:
            f += [H - np.percentile(band[:, 2], 5), H - np.percentile(band[:, 2], 50), len(band) / len(local)]
        else:
            f += [-1.0, -1.0, 0.0]
    f += [len(top) / len(local), len(below) / len(local)]
    out = np.asarray(f, dtype=np.float64)
    assert len(out) == len(FEATURE_NAMES)
    return out


# --------------------------------------------------------------------------- classifier

class Trees:
    """A boosted-tree binary classifier stored as node arrays: P(first class) = sigmoid(raw).

    The trees are packed into (n_trees, max_nodes) arrays and walked level by
    level for all trees at once, so one cloud costs a few dozen numpy calls."""

    def __init__(self, baseline: float, trees: list[dict]):
        self.baseline = float(baseline)
        self.trees = [{k: np.asarray(v) for k, v in t.items()} for t in trees]
        n = max((len(t["is_leaf"]) for t in self.trees), default=1)
        shape = (len(self.trees), n)
        self.feature = np.zeros(shape, np.int64)
        self.threshold = np.zeros(shape)
        self.missing_left = np.zeros(shape, bool)
        self.left = np.zeros(shape, np.int64)
        self.right = np.zeros(shape, np.int64)
        self.is_leaf = np.ones(shape, bool)
        self.value = np.zeros(shape)
        for i, t in enumerate(self.trees):
            k = len(t["is_leaf"])
            self.feature[i, :k] = t["feature"]
            self.threshold[i, :k] = t["threshold"]
            self.missing_left[i, :k] = np.asarray(t["missing_left"]).astype(bool)
            self.left[i, :k] = t["left"]
            self.right[i, :k] = t["right"]
            self.is_leaf[i, :k] = np.asarray(t["is_leaf"]).astype(bool)
            self.value[i, :k] = t["value"]
        # Longest root-to-leaf path bounds the walk (each step moves every unfinished tree one level).
        self.depth = max((self._tree_depth(i) for i in range(len(self.trees))), default=0)

    def _tree_depth(self, i: int) -> int:
        depth, frontier = 0, [0]
        while True:
            inner = [n for n in frontier if not self.is_leaf[i, n]]
            if not inner:
                return depth
            frontier = [c for n in inner for c in (self.left[i, n], self.right[i, n])]
            depth += 1

    def raw(self, X: np.ndarray) -> np.ndarray:
        X = np.atleast_2d(np.asarray(X, dtype=np.float64))
        B, T = len(X), len(self.trees)
        trees = np.arange(T)[None, :]
        node = np.zeros((B, T), np.int64)
        rows = np.arange(B)[:, None]
        for _ in range(self.depth):
            x = X[rows, self.feature[trees, node]]
            go_left = np.where(np.isnan(x), self.missing_left[trees, node], x <= self.threshold[trees, node])
            nxt = np.where(go_left, self.left[trees, node], self.right[trees, node])
            node = np.where(self.is_leaf[trees, node], node, nxt)
        return self.baseline + self.value[trees, node].sum(axis=1)

    def proba(self, X: np.ndarray) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-self.raw(X)))


class DetailStage:
    """Splits the network's probability of `pair` (first, second) by the trees' verdict."""

    def __init__(self, meta: dict, class_names: list[str], source: str):
        try:
            if meta.get("format") != FORMAT:
                raise ScanToCADError(f"{source} is not a detail-stage file ({meta.get('format')!r})")
            if list(meta["features"]) != list(FEATURE_NAMES):
                raise ScanToCADError(f"{source} was trained on other features than this add-on computes; "
                                     "retrain it (python -m training.train_detail)")
            self.pair = tuple(meta["pair"])
            self.index = tuple(class_names.index(c) for c in self.pair)
            self.uses_logit = bool(meta.get("uses_logit_difference", True))
            self.trees = Trees(meta["baseline"], meta["trees"])
        except ScanToCADError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise ScanToCADError(f"Detail-stage file {source} is incomplete or does not fit the model: {exc}") from None
        self.meta, self.source = meta, source

    def inputs(self, local: np.ndarray, logits: np.ndarray) -> np.ndarray:
        """The classifier's input for one cloud: `features_local(local)` (+ the pair's logit difference)."""
        f = features_local(local)
        if self.uses_logit:
            f = np.append(f, float(logits[self.index[0]] - logits[self.index[1]]))
        return f

    def apply(self, locals_, logits: np.ndarray, probs: np.ndarray) -> np.ndarray:
        """locals_: each cloud's `Prepared.local`; probs (B, C) -> a copy where, for clouds
        whose top class is one of the pair, the pair's summed probability is split by
        the trees' P(first)."""
        out = probs.copy()
        a, b = self.index
        todo = [i for i in range(len(probs)) if int(probs[i].argmax()) in (a, b)]
        if not todo:
            return out
        X = np.stack([self.inputs(locals_[i], logits[i]) for i in todo])
        p = self.trees.proba(X)
        for i, pa in zip(todo, p):
            total = probs[i, a] + probs[i, b]
            out[i, a], out[i, b] = total * pa, total * (1.0 - pa)
        return out


def detail_path(model_path: str) -> str:
    return os.path.splitext(model_path)[0] + ".detail.json"


def load_detail(model_path: str, class_names: list[str]) -> DetailStage | None:
    """The detail stage beside a model (`<model>.detail.json`), or None when there is none."""
    path = detail_path(model_path)
    if not os.path.isfile(path):
        return None
    try:
        with open(path, encoding="utf-8") as fh:
            meta = json.load(fh)
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ScanToCADError(f"Detail-stage file {path} is unreadable: {exc}") from exc
    if not isinstance(meta, dict):
        raise ScanToCADError(f"Detail-stage file {path} is not a JSON object")
    # The trees read the network's logits: a stage trained beside another network
    # would split the pair wrongly without a sign, so it must name this model file.
    if meta.get("model_sha256") != model_sha256(model_path):
        raise ScanToCADError(f"Detail-stage file {path} was trained for another {os.path.basename(model_path)}; "
                             "retrain it (python -m training.train_detail) or remove it")
    return DetailStage(meta, class_names, path)


def model_sha256(model_path: str) -> str | None:
    """SHA-256 of a model file (hex), or None when it cannot be read."""
    import hashlib

    try:
        with open(model_path, "rb") as fh:
            return hashlib.sha256(fh.read()).hexdigest()
    except OSError:
        return None
