"""Is a cluster a piece of furniture at all? A learnt answer, apart from how well a template fits.

A real chair has arms, cushions, castors and a back no template has: its best template
leaves many points far away, yet it is plainly a chair. A box or a bin can be fitted by a
template quite closely, yet it is not furniture. So the reconstruction asks two questions:
the fit (share of points within reject_distance) says *how close* a template comes, and
this gate says *what it is*: P(furniture) from the cluster's shape alone (the measurements
of addon.detail, in the preprocessing's canonical frame) and the furniture network's group
probabilities. It is trained by training/train_gate.py on clusters that the pipeline's own
segmentation cuts from generated rooms, with varied furniture and non-furniture objects
(addon.variation), and stored beside the model it reads as ``<model>.gate.json``:
boosted trees evaluated in numpy (addon.detail.Trees), no scikit-learn at run time.
"""
from __future__ import annotations

import functools
import os

import numpy as np

from . import model_files
from .detail import MEASURED_NAMES, Trees, _check_owner, measure
from .errors import ScanToCADError
from .preprocess import _canonicalise, _valid_points, resolve_settings

FORMAT = "scan_to_cad.gate/1"
#: Points of a cluster the gate measures (a seeded draw; measure() reads at most 2048).
GATE_POINTS = 4096
GROUPS = ("chairs", "tables")
EXTRA_NAMES = ("box_long", "box_short", "box_height", "touches_floor") + \
    tuple(f"p_{g}" for g in GROUPS) + ("p_max",)
FEATURE_NAMES = MEASURED_NAMES + EXTRA_NAMES


def gate_cloud(levelled: np.ndarray, seed: int = 0) -> np.ndarray:
    """At most GATE_POINTS of a cluster's levelled points, a draw fixed by seed."""
    levelled = np.asarray(levelled, np.float64)
    if len(levelled) <= GATE_POINTS:
        return levelled
    idx = np.random.default_rng(seed).choice(len(levelled), GATE_POINTS, replace=False)
    return levelled[np.sort(idx)]


def group_probabilities(probabilities, class_groups: list[str]) -> np.ndarray:
    """(P(chairs), P(tables), max class probability) from one network's class probabilities."""
    p = np.asarray(probabilities, np.float64).reshape(-1)
    g = np.asarray(class_groups)
    return np.array([p[g == name].sum() for name in GROUPS] + [p.max() if len(p) else 0.0])


def gate_features(levelled: np.ndarray, group_probs: np.ndarray, touches_floor: bool) -> np.ndarray:
    """(len(FEATURE_NAMES),) float64 for one cluster: its shape measured as the detail stages
    measure a cloud (cleaned, canonical yaw), its box and floor contact, and the network's
    group probabilities (group_probabilities). The one function training and inference call."""
    s = resolve_settings(None)
    pts = _valid_points(np.asarray(levelled, np.float64), s)
    if len(pts) < 8:
        raise ScanToCADError("A cluster of fewer than 8 valid points cannot be measured")
    local = _canonicalise(pts, s)[0]
    ext = local.max(0) - local.min(0)
    extra = [max(ext[0], ext[1]), min(ext[0], ext[1]), ext[2], float(bool(touches_floor))]
    return np.concatenate([measure(local), extra, np.asarray(group_probs, np.float64)])


def cluster_features(levelled: np.ndarray, probabilities, class_groups: list[str], touches_floor: bool,
                     seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(gate_features row, group_probabilities) of one cluster from its levelled points and
    one network's class probabilities: what the pipeline and train_gate both measure."""
    gp = group_probabilities(probabilities, class_groups)
    return gate_features(gate_cloud(levelled, seed), gp, touches_floor), gp


class Gate:
    """P(furniture) of clusters, from a gate file's trees."""

    def __init__(self, meta: dict, source: str):
        if meta.get("format") != FORMAT:
            raise ScanToCADError(f"{source} is not a furniture-gate file ({meta.get('format')!r})")
        if list(meta.get("features", ())) != list(FEATURE_NAMES):
            raise ScanToCADError(f"{source} was trained on other features than this add-on computes; "
                                 "retrain it (python -m training.train_gate)")
        try:
            self.trees = Trees(meta["baseline"], meta["trees"])
            # P(chairs) of a cluster that is furniture (optional): the group an approximate
            # fit must have, learnt from the same shapes (the network never saw an armchair).
            group = meta.get("group")
            self.group_trees = None if group is None else Trees(group["baseline"], group["trees"])
            for trees in (self.trees, self.group_trees):
                if trees is not None and trees.n_features > len(FEATURE_NAMES):
                    raise ValueError(f"its trees read feature {trees.n_features - 1} of {len(FEATURE_NAMES)}")
        except (KeyError, TypeError, ValueError) as exc:
            raise ScanToCADError(f"Furniture-gate file {source} is malformed: {exc}") from None
        self.threshold = float(meta.get("threshold", 0.5))
        self.meta, self.source = meta, source

    def probability(self, X: np.ndarray) -> np.ndarray:
        """(B,) P(furniture) for rows of gate_features."""
        return self.trees.proba(np.atleast_2d(X))

    def chair_probability(self, X: np.ndarray) -> np.ndarray | None:
        """(B,) P(chairs) of furniture for rows of gate_features, or None without group trees."""
        return None if self.group_trees is None else self.group_trees.proba(np.atleast_2d(X))


def gate_path(model_path: str) -> str:
    return os.path.splitext(model_path)[0] + ".gate.json"


def load_gate(model_path: str) -> Gate | None:
    """The gate beside a model, or None when there is none (cached per file version)."""
    path = gate_path(model_path)
    try:
        st = os.stat(path)
    except OSError:
        return None
    return _load(os.path.abspath(path), os.path.abspath(model_path), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=4)
def _load(path: str, model_path: str, _mtime_ns: int, _size: int) -> Gate:
    meta = model_files.read_json(path, "Furniture-gate")
    model_files.check_gate_file(meta, path)
    _check_owner(meta, "Furniture-gate", path, model_path, "python -m training.train_gate")
    return Gate(meta, path)
