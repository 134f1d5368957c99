"""Data sets (manifest.json + shard_*.npz, docs/DESIGN.md), targets and augmentation."""
from __future__ import annotations

import glob
import json
import os
from dataclasses import dataclass, field

import numpy as np

from scan_to_cad.addon.errors import ScanToCADError
from scan_to_cad.addon.preprocess import preprocess_batch, preprocess_points
from scan_to_cad.addon.registry import Registry, TemplateClass, load_registry


@dataclass
class Layout:
    """How a model's outputs are laid out: classes in registry order, each class's
    [start, stop) slice of the concatenated params vector, its group index."""
    classes: list[TemplateClass]
    groups: list[str]
    slices: list[tuple[int, int]] = field(default_factory=list)

    def __post_init__(self):
        start = 0
        for c in self.classes:
            self.slices.append((start, start + len(c.params)))
            start += len(c.params)

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.classes]

    @property
    def p_total(self) -> int:
        return self.slices[-1][1]

    @property
    def group_of_class(self) -> list[int]:
        return [self.groups.index(c.group) for c in self.classes]

    def group_slices(self) -> list[list[tuple[int, int]]]:
        return [[s for c, s in zip(self.classes, self.slices) if c.group == g] for g in self.groups]

    @property
    def lows(self) -> np.ndarray:
        return np.concatenate([c.lows for c in self.classes])

    @property
    def highs(self) -> np.ndarray:
        return np.concatenate([c.highs for c in self.classes])


def layout_for(which: str, registry: Registry | None = None) -> Layout:
    """Output layout of the "furniture" or "robot" model."""
    reg = registry or load_registry()
    classes = reg.subset(which)
    groups: list[str] = []
    for c in classes:
        if c.group not in groups:
            groups.append(c.group)
    return Layout(classes, groups)


@dataclass
class Samples:
    """points: list of (P_i, 3) float32; cls: (M,) int64 index into layout.classes;
    target: (M, P_total) float32 normalised params (0 outside the class slice);
    mask: (M, P_total) float32, 1 on the class slice; raw: (M, P_total) float64
    raw units (NaN outside); as_scanned: (M,) bool."""
    points: list
    cls: np.ndarray
    target: np.ndarray
    mask: np.ndarray
    raw: np.ndarray
    as_scanned: np.ndarray
    manifest: dict


def load_dataset(directory: str, layout: Layout, only_scanned: bool = False,
                 limit: int | None = None) -> Samples:
    """Read every shard of a data set, keeping samples of the layout's classes."""
    mpath = os.path.join(directory, "manifest.json")
    try:
        with open(mpath, encoding="utf-8") as fh:
            manifest = json.load(fh)
    except (OSError, json.JSONDecodeError) as exc:
        raise ScanToCADError(f"Cannot read data set manifest {mpath}: {exc}") from exc
    mclasses = list(manifest["classes"])
    mparams = manifest.get("params", {})
    if isinstance(mparams, list):
        mparams = dict(zip(mclasses, mparams))
    name_to_model = {n: i for i, n in enumerate(layout.names)}
    for c in layout.classes:
        if c.name in mclasses and c.name in mparams and list(mparams[c.name]) != c.param_names:
            raise ScanToCADError(f"Data set {directory}: {c.name} parameters {mparams[c.name]} "
                                 f"differ from the registry's {c.param_names}")
    remap = np.array([name_to_model.get(n, -1) for n in mclasses], dtype=np.int64)
    shards = [os.path.join(directory, s["file"] if isinstance(s, dict) else s)
              for s in manifest.get("shards", [])] or \
        sorted(glob.glob(os.path.join(directory, "shard_*.npz")))
    points, cls, raws, scanned = [], [], [], []
    lows, highs = layout.lows, layout.highs
    camera = manifest.get("settings", {}).get("coords") == "camera"
    for path in shards:
        with np.load(path) as z:
            pts = z["points"]
            if camera:  # single frames in camera axes: levelled back by their first sensor pose
                pose = z["sensor_poses"][:, 0].astype(np.float64)
                pts = np.einsum("mij,mpj->mpi", pose[:, :3, :3], pts) + pose[:, None, :3, 3]
            ci = remap[z["class_index"].astype(np.int64)]
            par = z["params"].astype(np.float64)
            asc = z["as_scanned"].astype(bool)
        keep = ci >= 0
        if only_scanned:
            keep &= asc
        for j in np.nonzero(keep)[0]:
            points.append(np.ascontiguousarray(pts[j], dtype=np.float32))
            c = ci[j]
            a, b = layout.slices[c]
            row = np.full(layout.p_total, np.nan)
            row[a:b] = par[j, :b - a]
            raws.append(row)
            cls.append(c)
            scanned.append(asc[j])
            if limit and len(points) >= limit:
                break
        if limit and len(points) >= limit:
            break
    if not points:
        raise ScanToCADError(f"Data set {directory} holds no samples of {layout.names}")
    raw = np.stack(raws)
    mask = np.isfinite(raw).astype(np.float32)
    target = np.where(mask > 0, (raw - lows) / (highs - lows), 0.0).astype(np.float32)
    return Samples(points, np.array(cls, dtype=np.int64), target, mask, raw,
                   np.array(scanned, dtype=bool), manifest)


def concat_samples(parts: list[Samples]) -> Samples:
    """Several data sets of one layout as one; the first one's manifest is kept."""
    if len(parts) == 1:
        return parts[0]
    return Samples([p for s in parts for p in s.points], np.concatenate([s.cls for s in parts]),
                   np.concatenate([s.target for s in parts]), np.concatenate([s.mask for s in parts]),
                   np.concatenate([s.raw for s in parts]), np.concatenate([s.as_scanned for s in parts]),
                   parts[0].manifest)


@dataclass
class Augment:
    """On-the-fly augmentation (paper Sect. 4): mirror in x with p = `flip`
    (templates are left/right symmetric, so parameters stay valid), a uniform
    random rotation about Z, Gaussian jitter of `jitter` metres, and a random
    subset of between `keep_min` and all of the points (density robustness); with
    p = `floor_cut` the points below a random height up to `floor_cut_max` metres are
    dropped, as a scan's floor removal cuts an object's lowest centimetres (a sled
    chair's runners, a base plate)."""
    flip: float = 0.5
    rotate: bool = True
    jitter: float = 0.003
    keep_min: float = 0.5
    floor_cut: float = 0.5
    floor_cut_max: float = 0.05

    def __call__(self, pts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        pts = pts[np.isfinite(pts).all(axis=1)]
        if self.keep_min < 1.0 and len(pts) > 64:
            n = max(64, int(len(pts) * rng.uniform(self.keep_min, 1.0)))
            pts = pts[rng.choice(len(pts), n, replace=False)]
        if self.floor_cut and rng.random() < self.floor_cut:
            above = pts[pts[:, 2] >= rng.uniform(0.0, self.floor_cut_max)]
            if len(above) >= 64:
                pts = above
        p = pts.astype(np.float64, copy=True)
        if self.flip and rng.random() < self.flip:
            p[:, 0] = -p[:, 0]
        if self.rotate:
            t = rng.uniform(0, 2 * np.pi)
            c, s = np.cos(t), np.sin(t)
            p[:, :2] = p[:, :2] @ np.array([[c, s], [-s, c]])
        if self.jitter:
            p += rng.normal(0.0, self.jitter, p.shape)
        return p


def augment_for(which: str) -> Augment:
    """Furniture: full augmentation. Robot: its angles include the base yaw and
    the arm is not mirror symmetric in general, so no rotation and no flip."""
    if which == "robot":
        return Augment(flip=0.0, rotate=False)
    return Augment()


def dataset_is_current(directory: str, classes: list[str], settings: dict, registry: Registry) -> bool:
    """Does `directory` hold a complete generated data set (addon.datagen manifest and
    every shard) of these classes, with these generation settings, for this registry?"""
    try:
        with open(os.path.join(directory, "manifest.json"), encoding="utf-8") as fh:
            m = json.load(fh)
        return (all(m["settings"].get(k) == v for k, v in settings.items()) and m["classes"] == list(classes)
                and m.get("registry_fingerprint") == registry.fingerprint(list(classes))
                and all(os.path.exists(os.path.join(directory, s["file"])) for s in m["shards"]))
    except (OSError, KeyError, TypeError, json.JSONDecodeError):
        return False


def make_inputs(clouds: list, kind: str, settings: dict, n_points: int = 1024):
    """Network inputs for a list of clouds: ("voxels" (B,C,G,G,G), size (B,7)) for
    SMA-Net, ("points" (B,n,3), size) for the point baseline."""
    if kind == "smanet":
        return preprocess_batch(clouds, settings)
    outs = [preprocess_points(c, n_points, settings) for c in clouds]
    return np.stack([o[0] for o in outs]), np.stack([o[1] for o in outs])


def write_synthetic_dataset(directory: str, layout: Layout, per_class: int, seed: int,
                            n_points: int = 512, scanned_fraction: float = 0.4) -> None:
    """A tiny stand-in data set in the real format, for tests: each class is a
    distinct primitive (box, cylinder, two boxes...) whose dimensions follow its
    first parameters, so a network can learn class and (some) parameters."""
    rng = np.random.default_rng(seed)
    os.makedirs(directory, exist_ok=True)
    kmax = max(len(c.params) for c in layout.classes)
    pts_all, cls_all, par_all, asc_all = [], [], [], []
    for ci, c in enumerate(layout.classes):
        for _ in range(per_class):
            par = c.sample(rng)
            u = rng.uniform(-0.5, 0.5, (n_points, 3))
            shape = ci % 3
            a = 0.3 + 0.5 * c.params[0].normalise(par[0])
            b = 0.3 + 0.3 * c.params[-1].normalise(par[-1])
            if shape == 0:      # box
                p = u * [a, b, 0.6] + [0, 0, 0.3]
            elif shape == 1:    # cylinder
                r = np.sqrt(u[:, 0] + 0.5) * a / 2
                th = u[:, 1] * 2 * np.pi
                p = np.stack([r * np.cos(th), r * np.sin(th), (u[:, 2] + 0.5) * b * 2], 1)
            else:               # L shape
                p = u * [a, b, 0.4] + [0, 0, 0.2]
                p[: n_points // 3, 2] += 0.4
                p[: n_points // 3, 1] = b / 2
            asc = rng.random() < scanned_fraction
            if asc:
                p = p[p[:, 1] < np.quantile(p[:, 1], 0.7)]
                p = p[rng.integers(0, len(p), n_points)]
            row = np.full(kmax, np.nan, dtype=np.float32)
            row[:len(par)] = par
            pts_all.append(p.astype(np.float32))
            cls_all.append(ci)
            par_all.append(row)
            asc_all.append(asc)
    order = rng.permutation(len(pts_all))
    np.savez(os.path.join(directory, "shard_00000.npz"),
             points=np.stack(pts_all)[order], class_index=np.array(cls_all, np.int16)[order],
             params=np.stack(par_all)[order], as_scanned=np.array(asc_all)[order],
             seed=np.arange(len(order), dtype=np.int64) + seed,
             sensor_poses=np.full((len(order), 1, 4, 4), np.nan, np.float32))
    manifest = {"classes": layout.names, "params": {c.name: c.param_names for c in layout.classes},
                "settings": {"synthetic": True, "seed": seed}, "shards": ["shard_00000.npz"]}
    with open(os.path.join(directory, "manifest.json"), "w", encoding="utf-8") as fh:
        json.dump(manifest, fh)
