"""What a reconstruction returns: fitted objects, unidentified clusters, the report."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from .settings import ReconstructSettings


@dataclass
class Cluster:
    """A group of scan points that could be an object (identified or not)."""
    center: np.ndarray          # (3,) bounding-box centre, scan frame
    center_levelled: np.ndarray  # (3,) levelled frame
    size: np.ndarray            # (3,) bounding-box extents in the levelled frame (m)
    n_points: int               # input points in the cluster
    point_indices: np.ndarray   # (n,) int64 into the input points
    touches_floor: bool
    best_class: str | None = None
    best_confidence: float = 0.0
    model: str | None = None
    reason: str = ""            # why it stayed unidentified: low confidence, floating, poor fit
    fit_share: float = float("nan")  # for "poor fit": share of points within reject_distance
    tried: list = field(default_factory=list)  # [(class, probability, ICP mean truncated distance m)]
    # The best fit that missed the close-fit rules, kept as an approximate fit where the
    # furniture gate finds the cluster to be furniture (Reconstruction.keep_approximate).
    approximate: Any = field(default=None, repr=False)
    furniture_probability: float = float("nan")  # the gate's P(furniture), where it was asked

    def to_report_dict(self) -> dict:
        out = {"center": _r(self.center), "size": _r(self.size), "n_points": int(self.n_points),
               "touches_floor": bool(self.touches_floor), "best_guess": self.best_class,
               "confidence": round(float(self.best_confidence), 4), "reason": self.reason}
        if math.isfinite(self.fit_share):
            out["fit_share"] = round(float(self.fit_share), 4)
        if math.isfinite(self.furniture_probability):
            out["furniture_probability"] = round(float(self.furniture_probability), 4)
        if self.tried:
            out["classes_tried"] = [{"class": n, "probability": round(float(p), 4), "icp_score": round(float(sc), 5)}
                                    for n, p, sc in self.tried]
        return out


@dataclass
class FittedObject:
    class_name: str
    group: str
    confidence: float
    params: dict[str, float]      # registry names, m / deg
    matrix: np.ndarray            # (4, 4) template -> scan frame
    position: np.ndarray          # (3,) template origin in the scan frame
    yaw_deg: float                # about the levelled up axis
    rmse: float
    fitness: float
    mean_dev: float
    max_dev: float
    std_dev: float
    mean_dev_before_refine: float
    refined: bool
    n_points: int
    point_indices: np.ndarray     # (n,) int64 into the input points
    deviations: np.ndarray        # (n,) float32 unsigned distance to the fitted mesh (m)
    network_params: dict[str, float] = field(default_factory=dict)
    model: str = ""
    touches_floor: bool = True
    network_class: str = ""       # the network's first choice (class_name may be a runner-up that fits better)
    classes_tried: list = field(default_factory=list)  # [(class, probability, ICP score m)]
    fit: str = "close"            # "close": passes the close-fit rules; "approximate": furniture, roughly fitted
    fit_share: float = float("nan")  # share of its points within reject_distance of the fitted mesh
    furniture_probability: float = float("nan")  # the gate's P(furniture), where it was asked

    @property
    def named_by_network(self) -> bool:
        """Is the class the network's own first choice (not a runner-up or another model's
        template chosen by its fit)?"""
        return self.class_name == (self.network_class or self.class_name)

    def to_report_dict(self) -> dict:
        return {"class": self.class_name, "group": self.group, "model": self.model,
                "confidence": round(float(self.confidence), 4),
                "parameters": {k: round(v, 5) for k, v in self.params.items()},
                "network_parameters": {k: round(v, 5) for k, v in self.network_params.items()},
                "position": _r(self.position), "yaw_deg": round(float(self.yaw_deg), 3),
                "rmse": round(float(self.rmse), 5), "fitness": round(float(self.fitness), 4),
                "mean_deviation": round(float(self.mean_dev), 5),
                "max_deviation": round(float(self.max_dev), 5),
                "std_deviation": round(float(self.std_dev), 5),
                "mean_deviation_before_refine": round(float(self.mean_dev_before_refine), 5),
                "refined": bool(self.refined), "n_points": int(self.n_points),
                "network_class": self.network_class or self.class_name,
                "classes_tried": [{"class": n, "probability": round(float(p), 4), "icp_score": round(float(sc), 5)}
                                  for n, p, sc in self.classes_tried],
                "touches_floor": bool(self.touches_floor), "fit": self.fit,
                **({"fit_share": round(float(self.fit_share), 4)} if math.isfinite(self.fit_share) else {}),
                **({"furniture_probability": round(float(self.furniture_probability), 4)}
                   if math.isfinite(self.furniture_probability) else {})}


@dataclass
class ReconstructResult:
    objects: list[FittedObject]
    unidentified: list[Cluster]
    timings: dict[str, float]
    up_rotation: np.ndarray       # (3, 3) scan -> levelled rotation R
    up_translation: np.ndarray    # (3,) levelled = R @ p + t
    floor_height: float           # floor offset along the up axis in the scan frame
    floor_found: bool
    n_points: int
    settings: ReconstructSettings
    messages: list[str] = field(default_factory=list)
    dropped: dict[str, int] = field(default_factory=dict)

    @property
    def up(self) -> np.ndarray:
        """(4, 4) scan -> levelled transform."""
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = self.up_rotation, self.up_translation
        return m

    def point_deviations(self) -> np.ndarray:
        """(N,) float32 deviation of every input point; NaN where no object was fitted."""
        out = np.full(self.n_points, np.nan, dtype=np.float32)
        for obj in self.objects:
            out[obj.point_indices] = obj.deviations
        return out

    def point_labels(self, rows: bool = False) -> np.ndarray:
        """(N,) int32: i for points of objects[i], -1 for points in no cluster, and for
        unidentified[j] -2 - j, or with `rows` len(objects) + j: the row of the results
        list (objects first, then unidentified clusters), the scan's s2c_cluster attribute."""
        out = np.full(self.n_points, -1, dtype=np.int32)
        for i, obj in enumerate(self.objects):
            out[obj.point_indices] = i
        for j, c in enumerate(self.unidentified):
            out[c.point_indices] = len(self.objects) + j if rows else -2 - j
        return out

    def to_report_dict(self) -> dict:
        return {"n_points": int(self.n_points),
                "floor_found": bool(self.floor_found),
                "floor_height": round(float(self.floor_height), 5),
                "up_rotation": np.round(self.up_rotation, 6).tolist(),
                "objects": [o.to_report_dict() for o in self.objects],
                "unidentified": [c.to_report_dict() for c in self.unidentified],
                "dropped_clusters": dict(self.dropped),
                "timings_s": {k: round(v, 4) for k, v in self.timings.items()},
                "messages": list(self.messages),
                "settings": asdict(self.settings)}


def _r(v) -> list[float]:
    return [round(float(x), 5) for x in np.asarray(v).reshape(-1)]
