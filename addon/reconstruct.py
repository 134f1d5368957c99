"""The reconstruction pipeline: scan points in, fitted parametric templates out (no bpy).

``reconstruct(points, models, evaluate, settings)`` runs, in order:
preprocess (voxel grid + statistical outliers) -> up direction and floor
(RANSAC planes; a camera-frame scan gets its up prior from the frame) ->
removal of the floor (a band that follows the local floor noise), of walls
(vertical planes found above furniture height, removed within 3 sigma of their
noise) and of ceilings -> sparse-point filter, DBSCAN, re-clustering of
oversized clusters, merging of fragments and floating parts -> size filters ->
one batched identification per model -> for each cluster, the candidate
classes (the network's choice and likely runners-up, from every model) placed
by point-to-plane ICP from several yaw starts, the best fit kept -> parameter
+ pose refinement inside the registry ranges (kept when it lowers the mean
deviation) -> rejection of poor fits (reported as unidentified, with the
reason) -> per-point deviations for every input point of each fitted cluster.

Frames: *scan* = the input points' own frame; *levelled* = ``R @ p + t``,
floor at z = 0, z up. Matrices reported map template space to the scan frame.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import numpy as np
import open3d as o3d
from scipy import ndimage

from .errors import Cancelled, ScanToCADError
from .fitting import (Evaluate, MeshDistance, check_mesh, coarse_placement, fit_quality, place_at_yaw,
                      pose_matrix, refine_fit, to_template)
from .inference import RUN_CHUNK
from .preprocess import SUBSET_POINTS, bounds
from .registry import Registry, load_registry

Progress = Callable[[float, str], None]
Cancel = Callable[[], bool]

# Likely up directions of the frames scans come in.
_UP_PRIORS = {"+z": (0.0, 0.0, 1.0), "-z": (0.0, 0.0, -1.0), "+y": (0.0, 1.0, 0.0),
              "-y": (0.0, -1.0, 0.0), "+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0)}


# Parameters the refinement's objective moved the wrong way on average on the 80 tuning rooms
# (seeds 240000.., 260000.., 270000.., 280000..: mean relative error before -> after, in
# both halves of them): parts under a top or seat that a scan sees in part.
REFINE_FIXED = {
    "Chair_4": ("rail_seat",),                 # 0.153 -> 0.200
    "Table_3": ("downLength",),                # 0.088 -> 0.145
    "Table_4": ("u_len", "u_dia"),             # 0.091 -> 0.112, 0.115 -> 0.132
    "Table_6": ("leg_angle",),                 # 0.054 -> 0.067
    # with the parameter stage of 2026-12-16 20:00 (seeds 47/51/53, rooms 300000/310000/330000):
    "Table_1": ("rail_high",),                 # 0.051 -> 0.062, 0.073 -> 0.122 (the two halves)
}


def fixed_indices(tc, settings: "ReconstructSettings") -> list[int]:
    """Indices of tc's parameters that settings.refine_fixed keeps at the estimate."""
    names = settings.refine_fixed.get(tc.name, ())
    unknown = [n for n in names if n not in tc.param_names]
    if unknown:
        raise ScanToCADError(f"Setting refine_fixed names {unknown} for {tc.name}, which has the "
                             f"parameters {tc.param_names}")
    return [tc.param_names.index(n) for n in names]


@dataclass
class ReconstructSettings:
    """Everything the pipeline can be told. Distances in metres."""
    voxel_size: float = 0.02            # processing grid (the user's points are never changed)
    outlier_neighbors: int = 16         # statistical outlier removal
    outlier_std_ratio: float = 2.5
    up_axis: str = "auto"               # "auto" or one of +z -z +y -y +x -x
    plane_voxel_size: float = 0.05      # coarser grid for RANSAC
    plane_distance: float = 0.025       # RANSAC inlier distance
    ransac_iterations: int = 1000       # planes tried per RANSAC plane (each scored on 4000 points)
    max_planes: int = 10
    min_plane_fraction: float = 0.02    # stop RANSAC when a plane holds less of the cloud
    wall_min_z: float = 1.2             # walls are searched among the points above this height
    max_walls: int = 8
    min_wall_fraction: float = 0.04     # of the points above wall_min_z
    min_wall_width: float = 0.7         # a wall piece reaching above wall_min_z this wide is structural
    max_wall_band: float = 0.12         # walls are removed within 3 sigma of their noise, at most this
    floor_band: float = 0.03            # points below this height count as floor (at least)
    max_floor_band: float = 0.08        # the band grows with the floor's local noise up to this
    floor_cell: float = 0.5             # cell size (m) of the local floor-noise estimate
    id_floor_cut: float = 0.015         # the network also sees a cluster's points down to this height
    id_floor_sigmas: float = 2.5        # (or this many local floor-noise sigmas, if higher)
    id_floor_reach: float = 0.05        # horizontally within this of the cluster's own points
    plane_axis_tolerance_deg: float = 10.0  # walls / floors / ceilings: vertical or horizontal within this
    low_plane_height: float = 0.15      # large horizontal planes below this are floor remnants
    # ... except under an object: points of such a plane within this (horizontally) of the
    # points above low_plane_height stay (a swivel chair's star feet at 6-9 cm, seen with
    # the noisy floor's upper tail, made a "floor remnant" plane and were cut away).
    low_plane_keep_reach: float = 0.12
    sparse_neighbors: int = 3           # before DBSCAN, drop points with fewer neighbours within 2.5 voxels
    cluster_eps: float = 0.08           # DBSCAN neighbourhood (m)
    cluster_min_points: int = 6         # DBSCAN core-point neighbours (a thin leg is a line of voxels)
    merge_gap: float = 0.10             # a small cluster this close (box to box, m) to a larger one joins it
    fragment_points: int = 400          # processing points; clusters below this may be merged as fragments
    # A cluster that does not reach the floor joins the floor-standing one whose box overlaps
    # more than this share of the smaller box (horizontally): a seat seen from the side over
    # its star base overlaps it by 0.4 (0.5 lost one such chair in the 20 tuning rooms).
    float_merge_overlap: float = 0.3
    min_cluster_points: int = 120       # processing points; fewer = clutter
    min_extent: float = 0.15            # largest side of a cluster's box, below = too small
    max_extent: float = 2.5             # above = too large to be furniture (walls, rooms)
    max_height: float = 2.0
    floor_contact: float = 0.15         # a cluster whose lowest point is higher is flagged
    # Flagged ("floating") clusters are fitted as a template standing on the floor whose
    # lower part went unseen (a swivel chair's base in the shadow of its seat, a pedestal
    # table's column behind a chair), its top within float_top_tolerance of the
    # cluster's; True: they are reported, never fitted.
    require_floor_contact: bool = False
    float_top_tolerance: float = 0.08
    # The network never saw such partial objects in training (it names a swivel chair's
    # seat and back a pedestal table): every class of the model is tried on a floating
    # cluster, and on a standing one that no likely class fits (poor_fit_every_class);
    # the fit must then be the closer (fitness, the share of points within
    # icp_inlier_distance, at least this): the network's word is missing.
    poor_fit_every_class: bool = True
    every_class_min_fitness: float = 0.9
    # The every-class retry runs each class's ICP yaw starts coarsely and finishes (the
    # fine ICP) only the classes whose coarse score ranks among this many best; 0 = every
    # class. On 59 clusters of 20 tuning rooms (240000-, 270000-) the class that fitted best
    # finished was always among the two best coarse ones; the fine ICP was 60% of the
    # retry's placement time.
    every_class_polish: int = 2
    confidence_threshold: float = 0.5  # (summed over the candidate classes)
    max_class_candidates: int = 4       # classes tried by ICP per cluster; the best fit wins
    # A runner-up class is tried from this probability on. With the 7-epoch model 0.01 was
    # best (benchmark rooms: 0.05 -> recall 0.940, class accuracy 0.857; 0.01 -> 0.955,
    # 0.867); the shipped model is surer, and on 40 tuning rooms the runners-up below 0.1
    # that won were 5 clutter fits and 2 wrong classes against 1 right class (0.01 -> 0.1:
    # precision 0.957 -> 0.969, recall 0.961 = 0.961, class accuracy 0.932 = 0.932).
    candidate_probability: float = 0.1
    class_switch_margin: float = 0.2    # a runner-up replaces the network's class if its fit is this much better
    # ... and a class of another model (model "auto": the robot for a cluster the furniture
    # network named) if its fit is this much better (a box stack had been placed as a robot)
    model_switch_margin: float = 0.5
    min_extent_ratio: float = 0.5       # a cluster lower or narrower than this x its fitted template is rejected
    min_depth_ratio: float = 0.25       # ... or, in the template's axes, spanning less than this of it either way
    reject_distance: float = 0.05       # a fit leaving fewer than min_fitness of the cluster's points
    min_fitness: float = 0.85           # within reject_distance of the mesh is reported as unidentified
    # ... as is one with fewer than this within icp_inlier_distance (fitness). Off (0): on 80
    # tuning rooms 0.82 took 5 of the 13 false positives and 2 of the 462 true fits, but it
    # also rejected the real Kinect scan's right Chair_4 (fitness below 0.82 at 20 mm noise)
    # and sent more clusters into the retries (1M-point room 8.6 -> 11.3 s end to end).
    min_inlier_fitness: float = 0.0
    # After every retry: a fitted object with fewer than doubtful_fitness of its points
    # within icp_inlier_distance is reported unidentified ("doubtful fit") unless it is the
    # network's own first choice at trusted_confidence or more. On the 80 tuning rooms
    # (0.83, 0.9) took 4 of the 13 false positives and 2 of the 462 true fits (both poor:
    # fitness 0.67 and 0.72), while the real Kinect Chair_4 (fitness 0.76, the network's
    # choice at 1.00) stays. Applied at the end, it sends nothing into the retries.
    doubtful_fitness: float = 0.83
    trusted_confidence: float = 0.9
    # An object whose cluster lies this much (share of its points within reject_distance)
    # on the mesh of a larger fitted object is a second fit of a piece of that object.
    duplicate_share: float = 0.5
    # Two pieces of the same group (two tables, two chairs) cannot stand in one place: of two
    # fits whose footprints (the xy box of the fitted mesh) overlap by this share of the
    # smaller one's, the one with fewer points is reported unidentified. A chair under a table
    # is another group and stays.
    same_group_overlap: float = 0.5
    model: str = "auto"                 # "auto" = every given model (see cascade_score), the best fit wins
    # Model "auto": a frame-bound model (the robot) is run on a cluster only where none of the
    # other models' placed candidates scored this or better (ICP mean truncated distance, m);
    # 0 = every model on every cluster. On 20 robot tuning rooms (seeds 211000..) the best
    # furniture placement on the robot's own cluster scored 0.065 to 0.164; fitted furniture
    # scores about 0.005 to 0.02.
    cascade_score: float = 0.04
    max_points_per_cluster: int = 4096  # points handed to the network per cluster
    # Models whose test-time variants are disjoint subsets of a large cluster
    # (preprocess.preprocess_variants with subsets): they get up to test_time_variants x
    # preprocess.SUBSET_POINTS points per cluster (at least max_points_per_cluster). None
    # by default (tools/bench_subsets): on isolated clouds of 8192 points it gained much
    # (furniture Erm 0.0526 -> 0.0437, robot 2.81 -> 1.92 deg against this reading of 4096),
    # on room clusters nothing: 178 furniture clusters of 30 tuning rooms (240000-29) Erm
    # 0.0982 -> 0.1011 and two more misclassified; 12 tuning rooms reconstructed, Erm before
    # refinement 0.0904 -> 0.0980; 20 tuning robot rooms (211000-9, 212000-9) A4 after
    # refinement 3.74 -> 4.49 deg (docs/results.md, "Test-time variants from disjoint
    # subsets"). An option for scans of single, densely scanned objects.
    subset_models: list = field(default_factory=list)
    # Network passes per cluster, averaged: the cluster and its test-time variants
    # (preprocess.preprocess_variants; 4 passes: furniture Erm 0.0543 -> 0.0514 on the test
    # set of seed 777000, robot 1.89 -> 1.77 deg). 1 = the cluster alone.
    test_time_variants: int = 4
    icp_yaw_starts: int = 6
    split_poor_fit_extent: float = 1.0  # a poorly fitting cluster this wide is split and tried again
    footprint_band: float = 0.08        # frame-bound models (the robot): the lowest slab that shows the base
    footprint_reach: float = 0.3        # ... found this far (horizontally) around the cluster's
    footprint_anchor_height: float = 0.3  # ... points below this (the robot's turret), not its arm
    footprint_neighbors: int = 4        # ... among dense voxels (floor noise is sparse)
    frame_yaw_tolerance_deg: float = 3.0  # ... and how far the refinement may turn it from the measured yaw
    footprint_size_tolerance: float = 0.5  # ... and a footprint outside 1/1.5-1.5x the template's base is not it
    # ... and where its smallest rectangle is longer than 1.2x the base but at another yaw it fits
    # within that, it is the base seen in part: the yaw of the shortest longer side is taken
    # (footprint_rect; tuning robot rooms 211000-19, 212000-19: 3 bases turned 31-44 deg put right)
    footprint_fit_tolerance: float = 0.2
    icp_inlier_distance: float = 0.03
    refine: bool = True
    refine_evaluations: int = 80        # objective evaluations per object (the speed/quality knob)
    # Articulated templates need more (the robot: 200 finds 70% of robots in clutter, 80 finds 50%).
    refine_evaluations_by_group: dict = field(default_factory=lambda: {"robot": 200})
    # Cluster points in the refinement's objective (a random draw from the compare_points
    # subset; the fit is kept by its mean deviation over all of that subset). On 24 tuning
    # rooms (240000-11, 260000-11; 2026-12-19, paired) 800 / 2000 / 4000 / 6000 / 8000 points
    # gave Erm after refinement 0.0577 / 0.0547 / 0.0533 / 0.0536 / 0.0506 and 0.0807 / - /
    # 0.0794 / 0.0752 / 0.0739 (6000 found the same objects as 800; 4000 and 8000 one false
    # positive more); a draw even over the surface (one point per 1 or 2 cm cell) was worse than
    # a random one. Each point costs distance queries at every evaluation: 6000 add about a
    # quarter to one (the template's 7 ms plus 1 ms of distances at 800, 3 ms at 6000), about
    # 1 s to the 1M-point benchmark room (docs/results.md).
    refine_points: int = 6000
    # Parameters the refinement leaves at the estimate, by class: on the 80 tuning rooms its
    # objective moved each of these the wrong way on average (relative error before -> after,
    # 2026-12-16; a table's base under its top, a seat rail under the seat). Classes the
    # registry lacks are ignored; an unknown parameter name of a known class is an error.
    refine_fixed: dict = field(default_factory=lambda: {k: list(v) for k, v in REFINE_FIXED.items()})
    # A placed fit with fewer than this share of its points within reject_distance is not
    # refined (0: all are): on 20 tuning rooms (240000-, 280000-; 2026-12-17) none of the 62
    # refinements starting below 0.4 ended with min_fitness (needed to keep a fit); the lowest
    # start of one that did was 0.55.
    min_fitness_to_refine: float = 0.4
    # The refinement stops early where, after n evaluations, none of them had the share s of its
    # points within reject_distance ([n, s] pairs; [] = never): on the 40 tuning rooms of seeds
    # 240000 and 260000 (2026-12-17), 346 of 575 refinements ended in fits that were not kept;
    # these two checks stopped 238 of them and none that was kept (the lowest share of a kept
    # one was 0.84 by 20 evaluations, 0.92 by 30), saving 30% of the refinement time.
    refine_give_up: list = field(default_factory=lambda: [[20, 0.6], [30, 0.75]])
    # The refinement stops where its objective has levelled off: [j, tol], less than the
    # share tol of improvement over the last j Jacobians' worth of evaluations ([] = never).
    # On 89 refinements of 8 tuning rooms (260000-7) [2, 0.003] left 28% of the evaluations
    # unspent, the objective 0.18% higher on average; on 40 tuning rooms (240000-, 270000-,
    # 260000-, 280000-; paired runs) the same objects found, Erm 0.0690 -> 0.0682 and
    # 0.0623 -> 0.0619, the refinement time 20% and 22% lower ([1, 0.003]: a third lower, but
    # Erm 0.0638 on the second 20 and other objects found).
    refine_plateau: list = field(default_factory=lambda: [2, 0.003])
    compare_points: int = 20000         # points for the before/after mean deviation
    seed: int = 0

    def validate(self) -> None:
        for name in ("voxel_size", "plane_voxel_size", "plane_distance", "cluster_eps",
                     "min_extent", "max_extent", "max_height", "icp_inlier_distance", "footprint_fit_tolerance"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ScanToCADError(f"Setting {name} must be a positive number, got {v!r}")
        if self.up_axis != "auto" and self.up_axis not in _UP_PRIORS:
            raise ScanToCADError(f"Setting up_axis must be 'auto' or one of {list(_UP_PRIORS)}")
        if not (0.0 <= self.class_switch_margin < 1.0 and 0.0 <= self.model_switch_margin < 1.0):
            raise ScanToCADError("Settings class_switch_margin and model_switch_margin must lie in [0, 1)")
        c = self.cascade_score
        if isinstance(c, bool) or not isinstance(c, (int, float)) or not (math.isfinite(c) and c >= 0):
            raise ScanToCADError(f"Setting cascade_score must be a number >= 0 (0: off), got {c!r}")
        if not 0.0 <= self.confidence_threshold <= 1.0:
            raise ScanToCADError("Setting confidence_threshold must lie in [0, 1]")
        for name in ("float_merge_overlap", "min_fitness", "min_inlier_fitness", "every_class_min_fitness",
                     "min_fitness_to_refine",
                     "duplicate_share", "same_group_overlap", "candidate_probability", "doubtful_fitness",
                     "trusted_confidence"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ScanToCADError(f"Setting {name} must lie in [0, 1], got {v!r}")
        if not isinstance(self.refine_evaluations_by_group, Mapping) or not all(
                isinstance(v, int) and v >= 1 for v in self.refine_evaluations_by_group.values()):
            raise ScanToCADError("Setting refine_evaluations_by_group must map group names to positive integers")
        if not isinstance(self.refine_fixed, Mapping) or not all(
                isinstance(v, (list, tuple)) and all(isinstance(n, str) for n in v)
                for v in self.refine_fixed.values()):
            raise ScanToCADError("Setting refine_fixed must map class names to lists of parameter names")
        g = self.refine_give_up
        if not isinstance(g, (list, tuple)) or not all(
                isinstance(p, (list, tuple)) and len(p) == 2 and isinstance(p[0], int) and not isinstance(p[0], bool)
                and p[0] >= 1 and isinstance(p[1], (int, float)) and not isinstance(p[1], bool) and 0.0 <= p[1] <= 1.0
                for p in g):
            raise ScanToCADError("Setting refine_give_up must be a list of [evaluations (a positive whole number), "
                                 f"share (0 to 1)] pairs, got {g!r}")
        pl = self.refine_plateau
        if not isinstance(pl, (list, tuple)) or (len(pl) and not (
                len(pl) == 2 and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in pl)
                and pl[0] > 0 and 0.0 <= pl[1] < 1.0)):
            raise ScanToCADError("Setting refine_plateau must be [] or [Jacobians (> 0), share (0 to 1)], "
                                 f"got {pl!r}")
        if not isinstance(self.ransac_iterations, int) or self.ransac_iterations < 1:
            raise ScanToCADError("Setting ransac_iterations must be a positive integer")
        if self.cluster_min_points < 1 or self.icp_yaw_starts < 1:
            raise ScanToCADError("cluster_min_points and icp_yaw_starts must be at least 1")
        n = self.every_class_polish
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ScanToCADError(f"Setting every_class_polish must be a whole number >= 0, got {n!r}")
        v = self.test_time_variants
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 16:
            raise ScanToCADError(f"Setting test_time_variants must be a whole number from 1 to 16, got {v!r}")
        m = self.subset_models
        if not isinstance(m, (list, tuple)) or not all(isinstance(x, str) for x in m):
            raise ScanToCADError(f"Setting subset_models must be a list of model names, got {m!r}")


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

    def to_report_dict(self) -> dict:
        out = {"center": _r(self.center), "size": _r(self.size), "n_points": int(self.n_points),
               "touches_floor": bool(self.touches_floor), "best_guess": self.best_class,
               "confidence": round(float(self.best_confidence), 4), "reason": self.reason}
        if math.isfinite(self.fit_share):
            out["fit_share"] = round(float(self.fit_share), 4)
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
                "touches_floor": bool(self.touches_floor)}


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

    def point_labels(self) -> np.ndarray:
        """(N,) int32: i for points of objects[i], -2 - j for unidentified[j], -1 otherwise."""
        out = np.full(self.n_points, -1, dtype=np.int32)
        for i, obj in enumerate(self.objects):
            out[obj.point_indices] = i
        for j, c in enumerate(self.unidentified):
            out[c.point_indices] = -2 - j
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


class _Stages:
    """Progress, cancel and per-stage timing in one place."""

    def __init__(self, progress: Progress | None, cancel: Cancel | None):
        self.progress, self.cancel_cb = progress, cancel
        self.timings: dict[str, float] = {}
        self._t0 = self._t = time.perf_counter()

    def check(self) -> None:
        if self.cancel_cb is not None and self.cancel_cb():
            raise Cancelled()

    def report(self, fraction: float, text: str) -> None:
        self.check()
        if self.progress is not None:
            self.progress(min(max(fraction, 0.0), 1.0), text)

    def done(self, stage: str) -> None:
        now = time.perf_counter()
        self.timings[stage] = self.timings.get(stage, 0.0) + now - self._t
        self._t = now

    def total(self) -> None:
        self.timings["total"] = time.perf_counter() - self._t0


# ---------------------------------------------------------------- preprocess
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


def _pcd(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


# ---------------------------------------------------------------- floor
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


def covers_template(cluster_size: np.ndarray, local: np.ndarray, mesh_extent: np.ndarray,
                    settings: ReconstructSettings, mesh_top: float | None = None) -> bool:
    """Is the cluster big enough for its fitted template? Its box at least
    min_extent_ratio of the template's height and largest width, and in the template's
    own axes (local: the cluster's points in template space) at least min_depth_ratio
    of the template either way: a sliver (a shelf's side, a door frame) that a thin
    part of a template fits spans it one way only. A floating cluster (mesh_top given:
    the fitted template's highest point, template space) is the template's upper part:
    instead of the height, its top must lie within float_top_tolerance of the
    template's."""
    span = np.percentile(local, 99, axis=0) - np.percentile(local, 1, axis=0)
    if mesh_top is None:
        tall = cluster_size[2] >= settings.min_extent_ratio * mesh_extent[2]
    else:
        tall = abs(float(np.percentile(local[:, 2], 99)) - mesh_top) <= settings.float_top_tolerance
    return bool(tall and cluster_size[:2].max() >= settings.min_extent_ratio * mesh_extent[:2].max()
                and np.all(span[:2] >= settings.min_depth_ratio * mesh_extent[:2]))


def size_compatible(cluster_size: np.ndarray, V: np.ndarray, settings: ReconstructSettings,
                    standing: bool = True) -> bool:
    """A quick test before placing a class that the network did not find likely: the
    template's box (V, at its estimated parameters) against the cluster's box. The
    lower bounds are covers_template's (a standing cluster at least min_extent_ratio of
    the template's height and largest width); above, a cluster more than 1.5 x (+ 10
    cm) the template's height or largest width is not one of it."""
    ext = V.max(axis=0) - V.min(axis=0)
    wide, tall = float(cluster_size[:2].max()), float(cluster_size[2])
    if wide < settings.min_extent_ratio * ext[:2].max() or wide > 1.5 * ext[:2].max() + 0.1:
        return False
    return tall <= 1.5 * ext[2] + 0.1 and (not standing or tall >= settings.min_extent_ratio * ext[2])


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


# ---------------------------------------------------------------- clusters
def cluster_points(points: np.ndarray, settings: ReconstructSettings) -> np.ndarray:
    """DBSCAN labels (m,) int32 of levelled points (m, 3); -1 = noise."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int32)
    labels = np.asarray(_pcd(points).cluster_dbscan(settings.cluster_eps, settings.cluster_min_points))
    return labels.astype(np.int32)


def split_oversized(points: np.ndarray, labels: np.ndarray, settings: ReconstructSettings,
                    rounds: int = 2) -> np.ndarray:
    """Re-cluster, with a tighter DBSCAN, every cluster too large to be furniture: two
    pieces of furniture 30 cm apart are often bridged by a haze of flying pixels
    (grazing rays over a table top), which is sparser than a surface. points (m, 3)
    levelled, labels (m,) -> labels (m,) (new labels above the old ones)."""
    out = labels.copy()
    eps, min_pts = settings.cluster_eps, settings.cluster_min_points
    for _ in range(rounds):
        eps, min_pts = 0.6 * eps, 2 * min_pts
        nxt = int(out.max()) + 1 if len(out) else 0
        changed = False
        for lab, idx in _group_indices(out).items():
            p = points[idx]
            size = p.max(0) - p.min(0)
            if within_max_size(size, settings):
                continue
            sub = _tight_dbscan(p, eps, min_pts, settings)
            if sub.max() < 1:
                continue
            out[idx] = np.where(sub >= 0, nxt + sub, -1)
            nxt += int(sub.max()) + 1
            changed = True
        if not changed:
            break
    return out


def split_cluster(points: np.ndarray, settings: ReconstructSettings) -> np.ndarray:
    """Labels (m,) of one cluster's levelled voxels re-clustered tighter (DBSCAN at 0.6 x
    cluster_eps with twice the core neighbours, then 0.36 x / four times if that
    leaves it whole), noise within cluster_eps of a piece joining it; -1 = noise."""
    eps, min_pts = settings.cluster_eps, settings.cluster_min_points
    sub = np.zeros(len(points), dtype=np.int64)
    for _ in range(2):
        eps, min_pts = 0.6 * eps, 2 * min_pts
        sub = _tight_dbscan(points, eps, min_pts, settings)
        if sub.max() >= 1:
            break
    return sub


def split_pieces(points: np.ndarray, settings: ReconstructSettings,
                 split: np.ndarray | None = None) -> np.ndarray:
    """A poorly fitting cluster's pieces: split_cluster (or its labels `split`, where
    already computed), then merge_fragments. The tighter clustering breaks thin parts as
    well as bridges (a swivel chair pulled from the table it touched comes out as its
    star base and, floating over it, its seat); the first pass's fragment rules put such
    pieces together again. Labels (m,), -1 = noise."""
    return merge_fragments(points, split_cluster(points, settings) if split is None else split, settings)


def _tight_dbscan(points: np.ndarray, eps: float, min_pts: int, settings: ReconstructSettings) -> np.ndarray:
    """The re-clustering both splits use: DBSCAN at eps (never below 1.5 voxels), then
    the thin vertical parts it leaves as noise handed back (_reattach_noise)."""
    sub = np.asarray(_pcd(points).cluster_dbscan(max(eps, 1.5 * settings.voxel_size), min_pts))
    return _reattach_noise(points, sub, settings.cluster_eps)


def _reattach_noise(points: np.ndarray, labels: np.ndarray, reach: float, passes: int = 30) -> np.ndarray:
    """A tighter DBSCAN leaves the thin vertical parts of an object as noise (a chair's
    legs seen from above, a line of sparse voxels): a noise point whose nearest labelled
    point lies within `reach` (the first clustering's eps), more below or above it than
    beside it, takes its label, pass after pass down the leg. Haze between objects,
    spread sideways, stays noise."""
    from scipy.spatial import cKDTree

    out = labels.copy()
    for _ in range(passes):
        noise = out < 0
        if not noise.any() or noise.all():
            break
        lab_idx, noise_idx = np.nonzero(~noise)[0], np.nonzero(noise)[0]
        d, j = cKDTree(points[lab_idx]).query(points[noise_idx], distance_upper_bound=reach)
        ok = np.isfinite(d)
        if not ok.any():
            break
        off = points[noise_idx[ok]] - points[lab_idx[j[ok]]]
        vertical = np.abs(off[:, 2]) >= np.linalg.norm(off[:, :2], axis=1)
        if not vertical.any():
            break
        out[noise_idx[ok][vertical]] = out[lab_idx[j[ok][vertical]]]
    return out


def merge_fragments(points: np.ndarray, labels: np.ndarray, settings: ReconstructSettings) -> np.ndarray:
    """Join DBSCAN fragments (an occlusion shadow splits a chair's back from its seat) to
    their object: a cluster of fewer than fragment_points points whose bounding box lies
    within merge_gap (per axis, horizontally) of a larger cluster's box, overlapping it in
    height, takes that cluster's label (the largest such). points (m, 3) levelled,
    labels (m,) int32 -> new labels (m,)."""
    groups = _group_indices(labels)
    if len(groups) < 2:
        return labels
    keys = sorted(groups, key=lambda k: -len(groups[k]))
    lo = {k: points[groups[k]].min(0) for k in keys}
    hi = {k: points[groups[k]].max(0) for k in keys}
    anchors: list[int] = []
    target: dict[int, int] = {}
    g = settings.merge_gap
    run_lo, run_hi = dict(lo), dict(hi)  # an anchor's box with the fragments it took so far
    for k in keys:
        if len(groups[k]) < settings.fragment_points:
            for a in anchors:  # largest first
                gap = np.maximum(lo[k][:2] - hi[a][:2], lo[a][:2] - hi[k][:2]).max()
                if gap <= g and lo[k][2] <= hi[a][2] + g and lo[a][2] <= hi[k][2] + g:
                    # A fragment that would make its object too large to be furniture is
                    # not part of it (floor haze and a box beside a table and the chair
                    # pushed against it made one 2.7 m cluster, dropped unfitted).
                    lo_u, hi_u = np.minimum(run_lo[a], lo[k]), np.maximum(run_hi[a], hi[k])
                    if not within_max_size(hi_u - lo_u, settings) and \
                            within_max_size(run_hi[a] - run_lo[a], settings):
                        continue
                    target[k] = a
                    run_lo[a], run_hi[a] = lo_u, hi_u
                    break
        if k not in target:
            anchors.append(k)
    # A piece that does not reach the floor above (much of) the footprint of one that
    # does is the same object: a table top whose thin legs were cut off it, a seat
    # over its frame. It joins the floor-standing cluster it overlaps most.
    merged = {a: [a] + [k for k, t in target.items() if t == a] for a in anchors}
    lo2 = {a: np.min([lo[k] for k in ks], axis=0) for a, ks in merged.items()}
    hi2 = {a: np.max([hi[k] for k in ks], axis=0) for a, ks in merged.items()}
    standing = [a for a in anchors if lo2[a][2] < settings.floor_contact
                and (hi2[a][:2] - lo2[a][:2]).max() <= settings.max_extent]
    for a in anchors:
        if lo2[a][2] < settings.floor_contact:
            continue
        best, best_share = None, settings.float_merge_overlap
        area_a = np.prod(np.maximum(hi2[a][:2] - lo2[a][:2], 1e-3))
        for b in standing:
            ov = np.prod(np.maximum(np.minimum(hi2[a][:2], hi2[b][:2]) - np.maximum(lo2[a][:2], lo2[b][:2]), 0.0))
            share = ov / min(area_a, np.prod(np.maximum(hi2[b][:2] - lo2[b][:2], 1e-3)))
            union = np.maximum(hi2[a], hi2[b]) - np.minimum(lo2[a], lo2[b])
            if share > best_share and within_max_size(union, settings):
                best, best_share = b, share
        if best is not None:
            for k in merged[a]:
                target[k] = best
    if not target:
        return labels
    out = labels.copy()
    for k, a in target.items():
        out[groups[k]] = a
    return out


def footprint_overlap(V: np.ndarray, pose, V_other: np.ndarray, pose_other, n: int = 16) -> float:
    """Share of a fit's footprint (the xy box of its mesh V, template frame, placed at pose
    (yaw, tx, ty) in the levelled frame) that lies in another fit's footprint (n x n grid)."""
    lo, hi = V[:, :2].min(axis=0), V[:, :2].max(axis=0)
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n))
    grid = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(n * n), np.ones(n * n)])
    levelled = (grid @ pose_matrix(*pose).T)[:, :3]
    inside = to_template(levelled, pose_other)[:, :2]
    lo_o, hi_o = V_other[:, :2].min(axis=0), V_other[:, :2].max(axis=0)
    return float(np.mean(np.all((inside >= lo_o) & (inside <= hi_o), axis=1)))


def drop_duplicates(objects: list, unidentified: list, fit_info: dict, settings: ReconstructSettings
                    ) -> tuple[list, list]:
    """Objects whose cluster lies (duplicate_share of its points within reject_distance)
    on the fitted mesh of an object with more points are second fits of a piece of it (a
    trestle table split in two, its smaller part fitted as a pedestal table beside it);
    so are objects whose footprint lies (same_group_overlap of it) in the footprint of an
    object of the same group with more points (a table's base fitted as a second, smaller
    table in its place). They are reported as unidentified instead. fit_info: {id(object):
    (its cluster, V, F, pose, levelled points of its cluster)}."""
    radius = {id(o): float(np.linalg.norm(fit_info[id(o)][1][:, :2], axis=1).max()) for o in objects}
    kept: list = []
    dropped = set()
    for o in sorted(objects, key=lambda o: -o.n_points):
        c, V, _, pose, pts = fit_info[id(o)]
        for k in kept:
            _, Vk, Fk, pose_k, _ = fit_info[id(k)]
            if math.hypot(pose[1] - pose_k[1], pose[2] - pose_k[2]) > radius[id(o)] + radius[id(k)]:
                continue  # too far apart to overlap
            share = float(np.mean(MeshDistance(Vk, Fk)(to_template(pts, pose_k)) < settings.reject_distance))
            on_mesh = share >= settings.duplicate_share
            in_place = not on_mesh and k.group == o.group and \
                footprint_overlap(V, pose, Vk, pose_k) >= settings.same_group_overlap
            if on_mesh or in_place:
                c.reason = f"on the fitted {k.class_name}" if on_mesh else f"in the place of the fitted {k.class_name}"
                c.fit_share = share
                unidentified.append(c)
                dropped.add(id(o))
                break
        else:
            kept.append(o)
    return [o for o in objects if id(o) not in dropped], unidentified


def drop_doubtful(objects: list, unidentified: list, fit_info: dict, settings: ReconstructSettings
                  ) -> tuple[list, list]:
    """Objects whose fit leaves fewer than doubtful_fitness of their points within
    icp_inlier_distance, and that are not the network's own first choice at
    trusted_confidence or more (a runner-up, a class chosen by its fit, another model's
    template), are reported as unidentified ("doubtful fit"): clutter that some template
    fits roughly. fit_info as for drop_duplicates."""
    kept = []
    for o in objects:
        trusted = o.named_by_network and o.confidence >= settings.trusted_confidence
        if o.fitness < settings.doubtful_fitness and not trusted:
            c = fit_info[id(o)][0]
            c.reason = "doubtful fit"
            c.fit_share = float(np.mean(o.deviations < settings.reject_distance)) if len(o.deviations) else 0.0
            unidentified.append(c)
        else:
            kept.append(o)
    return kept, unidentified


def within_max_size(extent: np.ndarray, settings: ReconstructSettings) -> bool:
    """Is a box of this extent (3,) no wider than max_extent and no taller than max_height?"""
    return bool(extent[:2].max() <= settings.max_extent and extent[2] <= settings.max_height)


def size_verdict(points: np.ndarray, settings: ReconstructSettings) -> str | None:
    """Why a cluster (its processing points) is not furniture-sized, or None when it is."""
    size = points.max(0) - points.min(0)
    if len(points) < settings.min_cluster_points:
        return "too_few_points"
    if size.max() < settings.min_extent:
        return "too_small"
    if not within_max_size(size, settings):
        return "too_large"
    return None


def _group_indices(labels: np.ndarray) -> dict[int, np.ndarray]:
    """{label: indices} for labels >= 0, vectorised grouping."""
    order = np.argsort(labels, kind="stable")
    sl = labels[order]
    start = np.searchsorted(sl, 0)
    order, sl = order[start:], sl[start:]
    if len(sl) == 0:
        return {}
    cuts = np.nonzero(np.diff(sl))[0] + 1
    return {int(sl[g[0]]): g_idx for g, g_idx in
            zip(np.split(np.arange(len(sl)), cuts), np.split(order, cuts))}


# ---------------------------------------------------------------- models
def _model_items(models, selected: str) -> list[tuple[str, Any]]:
    if models is None:
        raise ScanToCADError("No identification model was given")
    if isinstance(models, Mapping):
        items = list(models.items())
    elif hasattr(models, "predict"):
        items = [(getattr(models, "name", "model"), models)]
    else:
        items = [(getattr(m, "name", f"model{i}"), m) for i, m in enumerate(models)]
    if not items:
        raise ScanToCADError("No identification model was given")
    if selected != "auto":
        items = [(n, m) for n, m in items if n == selected]
        if not items:
            raise ScanToCADError(f"The model '{selected}' is not loaded")
    return items


def class_candidates(pred, settings: ReconstructSettings, registry: Registry) -> list[tuple[str, float, np.ndarray]]:
    """[(class, probability, params)] to try on a cluster: the network's choice, then up
    to max_class_candidates - 1 runners-up with probability >= candidate_probability
    (when the prediction carries every class's parameters, Prediction.all_params)."""
    out = [(str(pred.class_name), float(pred.confidence), np.asarray(pred.params, dtype=np.float64))]
    every = getattr(pred, "all_params", None)
    probs = getattr(pred, "probabilities", None)
    if every is None or probs is None or len(every) != len(probs) or settings.max_class_candidates < 2:
        return out
    ranked = sorted(zip(every, probs), key=lambda kv: -float(kv[1]))
    for name, p in ranked:
        if len(out) >= settings.max_class_candidates or float(p) < settings.candidate_probability:
            break
        if name != out[0][0] and name in registry.by_name:
            out.append((name, float(p), np.asarray(every[name], dtype=np.float64)))
    return out


def _n_classes(pred) -> int:
    probs = getattr(pred, "probabilities", None)
    return len(probs) if probs is not None else 1


def is_frame_bound(model) -> bool:
    """A model trained in its template's own frame (no canonical yaw: the robot, whose A1
    is a rotation about Z) must see a cluster turned into that frame."""
    return not bool(getattr(model, "settings", {}).get("canonical_yaw", True))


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


def cascade_models(items: list[tuple[str, Any]], settings: "ReconstructSettings"
                   ) -> tuple[list[tuple[str, Any]], list[tuple[str, Any]]]:
    """(first, later) of the models: with cascade_score > 0 and models of both kinds, the
    frame-bound ones (the robot) come later, run only on the clusters the others do not
    fit; otherwise every model is first."""
    if settings.cascade_score <= 0:
        return items, []
    first = [(n, m) for n, m in items if not is_frame_bound(m)]
    later = [(n, m) for n, m in items if is_frame_bound(m)]
    return (first, later) if first and later else (items, [])


def _turned(cloud: np.ndarray, yaw: float) -> np.ndarray:
    """cloud (levelled) expressed in a frame turned by `yaw` about Z (template = Rz(-yaw) levelled)."""
    c, s = math.cos(yaw), math.sin(yaw)
    out = cloud.copy()
    out[:, 0] = c * cloud[:, 0] + s * cloud[:, 1]
    out[:, 1] = -s * cloud[:, 0] + c * cloud[:, 1]
    return out


#: Network rows (clouds x test-time variants) per predict call in identify_all: the
#: onnxruntime chunk, so the rows meet the network in the same batches as in one call.
IDENTIFY_CHUNK = RUN_CHUNK


def identify_all(clouds: list[np.ndarray], models, selected: str, footprint_band: float = 0.08,
                 footprints: list[np.ndarray] | None = None,
                 frame_ok: Callable[[str, Frame], bool] | None = None,
                 variants: int = 1, cancel: Cancel | None = None,
                 bases: Mapping[str, Sequence[np.ndarray]] | None = None,
                 fit_tolerance: float = 0.2, subset_clouds: Sequence[np.ndarray] | None = None,
                 subset_models: Sequence[str] = ()) -> list[list[tuple[Any, str, Any]]]:
    """Every model's predictions per cloud, [(prediction, model name, frame hint)], in
    batched predict calls per model of IDENTIFY_CHUNK rows (clouds x variants; cancel() is
    asked between them, so Esc does not wait for a whole scene's inference). A frame-bound
    model sees each cloud turned into its four candidate template frames (frame_hints) and
    gives one prediction per frame, with that frame (yaw, x, y) as the hint for the
    placement; other models give one prediction (hint None). footprints: per cloud, the
    points whose outline gives its frame (_footprint_clouds); where one has fewer than 20,
    the cloud's lowest footprint_band metres are used. frame_ok(model name, frame): where
    given, only the frames it accepts are run through the network (the footprint check the
    placement makes anyway, made before the inference it saves); a cloud with none
    accepted keeps its first frame, for its report. variants: the network passes per cloud
    (inference.Model.outputs: the cloud and its test-time variants, averaged). bases: per
    frame-bound model, its templates' base sides, for the footprint's yaw (footprint_rect,
    with fit_tolerance). subset_models: the models whose variants are disjoint subsets
    (Model.predict with subsets): they read subset_clouds (the same clusters, more points)
    where given."""
    out: list[list[tuple[Any, str, Any]]] = [[] for _ in clouds]

    def hints(i, base):
        if footprints is not None and len(footprints[i]) >= 20:
            return frame_hints(footprints[i], math.inf, base, fit_tolerance)
        return frame_hints(clouds[i], footprint_band, base, fit_tolerance)

    for name, model in _model_items(models, selected):
        subsets = name in subset_models
        source = subset_clouds if subsets and subset_clouds is not None else clouds
        kw = {"subsets": True} if subsets else {}  # asked of a subset model's predict only
        if is_frame_bound(model):
            base = (bases or {}).get(name) or ()
            frames = [hints(i, base) for i in range(len(clouds))]
            if frame_ok is not None:
                frames = [[h for h in hs if frame_ok(name, h)] or hs[:1] for hs in frames]
            batch = [_turned(c, h[0]) for c, hs in zip(source, frames) for h in hs]
            owner = [(i, h) for i, hs in enumerate(frames) for h in hs]
        else:
            batch, owner = list(source), [(i, None) for i in range(len(clouds))]
        step = max(1, IDENTIFY_CHUNK // variants)
        preds = []
        for a in range(0, len(batch), step):
            if cancel is not None and cancel():
                raise Cancelled()
            preds += model.predict(batch[a:a + step], variants=variants, **kw)
        if len(preds) != len(batch):
            raise ScanToCADError(f"Model '{name}' returned {len(preds)} predictions for {len(batch)} clusters")
        for (i, hint), p in zip(owner, preds):
            out[i].append((p, name, hint))
    return out


# ---------------------------------------------------------------- pipeline
def reconstruct(points: np.ndarray, models, evaluate: Evaluate,
                settings: ReconstructSettings | None = None,
                progress: Progress | None = None, cancel: Cancel | None = None,
                registry: Registry | None = None) -> ReconstructResult:
    """Reconstruct a scanned scene into fitted parametric templates.

    points: (N, 3) scan points in any frame (never modified; NaN rows ignored).
    models: a Model, a list of them or {name: Model}; each has
        ``predict(list of (n, 3) levelled clouds, variants=n) -> list of Prediction``
        (and, for the models named in settings.subset_models, a ``subsets=True`` keyword)
        (class_name, confidence, params (k,) raw units).
    evaluate: ``evaluate(class_name, params (k,)) -> (V (n, 3), F (m, 3))`` in template space.
    Raises ScanToCADError for unusable input (too few points, bad settings) and
    Cancelled when `cancel()` returns True. A scene where nothing is found gives
    an empty result with a message.
    """
    # The fitting does many tiny linear-algebra calls (least-squares SVDs of ~2000 x 12
    # Jacobians); a multi-threaded BLAS spends far longer synchronising its threads on
    # those than computing (150 ms instead of 0.3 ms per SVD on a busy 2-core machine).
    with _single_thread_blas():
        return _reconstruct(points, models, evaluate, settings, progress, cancel, registry)


def _single_thread_blas():
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional: only speed depends on it
        import contextlib
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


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
        if verdict:
            dropped[verdict] += 1
            continue
        voxel_label[vidx] = len(accepted)
        accepted.append(vidx)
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


def _reconstruct(points, models, evaluate, settings, progress, cancel, registry) -> ReconstructResult:
    settings = settings or ReconstructSettings()
    settings.validate()
    registry = registry or load_registry()
    for name in settings.refine_fixed:  # an unknown parameter name fails before any work
        if name in registry.names:
            fixed_indices(registry.get(name), settings)
    st = _Stages(progress, cancel)
    messages: list[str] = []
    seg = _segment(points, settings, st, messages)
    pts, keep, R, t, lev, band, floor_sigma = seg.pts, seg.keep, seg.R, seg.t, seg.lev, seg.band, seg.floor_sigma
    floor_height, floor_found, built, dropped, make_cluster = \
        seg.floor_height, seg.floor_found, seg.built, seg.dropped, seg.make_cluster
    n_input = seg.n_input
    if not built:
        messages.append("No object-sized clusters were found in the scan")
        st.total()
        return ReconstructResult([], [], st.timings, R, t, floor_height, floor_found, n_input,
                                 settings, messages, dropped)

    rng = np.random.default_rng(settings.seed)
    L_inv = np.eye(4)
    L_inv[:3, :3], L_inv[:3, 3] = R.T, -R.T @ t

    # The bases of the frame-bound models' templates (the robot's does not depend on its
    # angles): a frame whose footprint is unlike all of them is not worth an inference.
    bases: dict[str, list[np.ndarray]] = {}
    for name, model in _model_items(models, settings.model):
        if is_frame_bound(model):
            bases[name] = [base_size(check_mesh(*evaluate(tc.name, tc.defaults), tc.name)[0],
                                     settings.footprint_band)
                           for tc in getattr(model, "classes", []) if tc.name in registry.by_name]

    def frame_ok(name: str, frame: Frame) -> bool:
        if not bases.get(name):
            return True
        return any(footprint_matches(frame, None, settings.footprint_band, settings.footprint_size_tolerance,
                                     base=b) for b in bases[name])

    fit_info: dict = {}  # id(fitted object): (cluster, V, F, pose, some of its levelled points)
    every_class = replace(settings, candidate_probability=0.0, max_class_candidates=1 << 30)

    predictions_of: dict = {}  # id(cluster): its predictions [(prediction, model name, frame hint)]

    def identify_and_fit(built, f0, f1, every: bool = False, prior: dict | None = None,
                         known: list | None = None):
        """Identify the clusters (batched calls per model; the frame-bound models only on
        the clusters the others do not fit, cascade_models), place and refine the
        candidates, keep the best fit: (objects, unidentified). every: try every class
        of each model on every cluster (as on a floating one); prior: {id(cluster):
        {class: ICP score}} of classes placed on it before, not placed again: a new
        class must rank ahead of them to win. known: per cluster, its predictions from an
        earlier round (the same points): no network is run again."""
        st.report(f0, f"Identifying {len(built)} clusters")
        big: list = []  # the clusters with more points, for subset_models (made when one runs)
        if known is None:
            clouds, _ = network_clouds(seg, built, rng)
            first, later = cascade_models(_model_items(models, settings.model), settings)
        else:
            first, later = [], []
        later_names = {n for n, _ in later}
        later_classes = {tc.name for _, m in later for tc in getattr(m, "classes", [])}

        def identify(idx: list[int], items) -> list[list]:
            if not idx or not items:
                return [[] for _ in idx]
            footprints = None
            if any(is_frame_bound(m) for _, m in items):
                footprints = _footprint_clouds(lev, keep, band, floor_sigma, [built[i][1] for i in idx], settings)
            cap = settings.test_time_variants * SUBSET_POINTS
            if not big and cap > settings.max_points_per_cluster and any(
                    n in settings.subset_models for n, _ in items):
                # Their own draw, so the other models' clouds and rng stay as they were.
                big[:] = network_clouds(seg, built, np.random.default_rng([settings.seed, 1]), cap)[0]
            return identify_all([clouds[i] for i in idx], dict(items), "auto", settings.footprint_band,
                                footprints, frame_ok, settings.test_time_variants, cancel=st.cancel_cb,
                                bases=bases, fit_tolerance=settings.footprint_fit_tolerance,
                                subset_clouds=[big[i] for i in idx] if big else None,
                                subset_models=settings.subset_models)

        def judge(c, per_model) -> tuple[str, list]:
            """Names the cluster's best guess from the predictions so far; (the reason it
            stays unidentified or "", the candidates to place)."""
            # A one-class model (the robot) is always certain; a multi-class model's own
            # confidence names the cluster's best guess.
            pred, model_name, _ = max(per_model, key=lambda pm: (_n_classes(pm[0]) > 1, float(pm[0].confidence)))
            c.best_class, c.best_confidence, c.model = str(pred.class_name), float(pred.confidence), model_name
            per_model_cands = [class_candidates(pr, settings, registry) for pr, _, _ in per_model]
            try_cands = [class_candidates(pr, every_class, registry) for pr, _, _ in per_model] \
                if every or not c.touches_floor else per_model_cands
            cands = [(n, p, v, m, hint) for (_, m, hint), cc in zip(per_model, try_cands)
                     for n, p, v in cc]
            if c.best_class not in registry.by_name:
                return "unknown class", cands
            if max(sum(p for _, p, _ in cc) for cc in per_model_cands) < settings.confidence_threshold:
                return "low confidence", cands
            if settings.require_floor_contact and not c.touches_floor:
                return "does not touch the floor", cands
            return "", cands

        def place_candidates(c, proc, cands, best, floor):
            """Places each candidate class (the network's choice and runners-up it finds
            likely, with their own estimated parameters) by ICP: (best, floor), the best
            fit so far (rank, placement, class, parameters, mesh, probability, model,
            hint) and the rank a new class must beat (classes placed on it before).
            In the every-class retry each class's yaw starts are run coarsely first and
            only the every_class_polish classes ranked best are finished; the others are
            recorded on the cluster with their coarse score."""
            any_class = every or not c.touches_floor  # every class tried: the network's word is missing
            screen = every and settings.every_class_polish > 0
            before = (prior or {}).get(id(c), {})
            ranked = []  # screened: (coarse rank, order, CoarsePlacement, candidate)

            def keep(best, pl_k, cand):
                name, prob, tc_k, params_k, V_k, F_k, model_k, hint, margin = cand
                c.tried.append((name, prob, pl_k.score))
                rank = pl_k.score / (1.0 - margin)
                if best is None or rank < best[0]:
                    best = (rank, pl_k, tc_k, params_k, V_k, F_k, prob, model_k, hint)
                return best

            for name, prob, p0, model_k, hint in cands:  # the candidates of every model
                if name not in registry.by_name:
                    continue
                # Another class than the network's choice must fit clearly better to win:
                # similar templates (a sled chair without its runners and a four-legged
                # one) fit within a few per cent of each other.
                margin = 0.0 if name == c.best_class else \
                    settings.class_switch_margin if model_k == c.model else settings.model_switch_margin
                if name in before:
                    floor = min(floor, before[name] / (1.0 - margin))
                    continue
                tc_k = registry.get(name)
                params_k = tc_k.clip(np.asarray(p0, dtype=np.float64))
                V_k, F_k = check_mesh(*evaluate(tc_k.name, params_k), tc_k.name)
                if hint is not None and not footprint_matches(hint, V_k, settings.footprint_band,
                                                              settings.footprint_size_tolerance):
                    continue  # what it stands on is not the template's base (a sliver, a box)
                if any_class and not size_compatible(c.size, V_k, settings, c.touches_floor):
                    continue  # covers_template would refuse it, or it cannot hold the cluster
                cand = (name, prob, tc_k, params_k, V_k, F_k, model_k, hint, margin)
                if hint is None:
                    coarse = coarse_placement(proc, V_k, F_k, tc_k.yaw_symmetry, settings.icp_yaw_starts,
                                              inlier_distance=settings.icp_inlier_distance, seed=settings.seed,
                                              cancel=st.check)
                    if screen:  # finished below if it ranks among the best
                        ranked.append((coarse.score / (1.0 - margin), len(ranked), coarse, cand))
                        continue
                    pl_k = coarse.polish()
                else:  # a frame-bound candidate stands in its measured frame: only x, y are solved
                    st.check()
                    pl_k = place_at_yaw(proc, V_k, F_k, hint.yaw, (hint.x, hint.y),
                                        inlier_distance=settings.icp_inlier_distance, seed=settings.seed)
                best = keep(best, pl_k, cand)
            chosen = {order for _, order, _, _ in sorted(ranked, key=lambda r: r[:2])[:settings.every_class_polish]}
            for _, order, coarse, cand in ranked:  # in candidate order
                if order in chosen:
                    best = keep(best, coarse.polish(), cand)
                else:
                    c.tried.append((cand[0], cand[1], coarse.score))
            return best, floor

        # The first round: the models that are not frame-bound (furniture) on every
        # cluster, and their candidates placed. A frame-bound model (the robot) is run
        # afterwards, on the clusters none of whose placed candidates scored within
        # cascade_score (ReconstructSettings): where furniture fits, no robot is tried.
        preds = identify(list(range(len(built))), first) if known is None else list(known)
        st.done("identify")
        mid = f0 + 0.2 * (f1 - f0)  # progress: identify and place up to here, then fit
        # per cluster: (reason, candidates, best, floor, the class and model its margins
        # used, or None where nothing was placed)
        state: list = []
        needy: list[int] = []
        for i, ((c, vidx, local), per_model) in enumerate(zip(built, preds)):
            reason, cands = judge(c, per_model)
            best, floor, placed = None, math.inf, None
            if not reason and later:
                st.report(f0 + (mid - f0) * i / len(built), f"Placing {c.best_class} ({i + 1}/{len(built)})")
                best, floor = place_candidates(c, lev[vidx], cands, None, math.inf)
                placed = (c.best_class, c.model)
            state.append((reason, cands, best, floor, placed))
            scores = [s for n, _, s in c.tried] + [s for n, s in (prior or {}).get(id(c), {}).items()
                                                   if n not in later_classes]
            if later and (reason or not scores or min(scores) > settings.cascade_score):
                needy.append(i)
        st.done("place")
        preds_later = dict(zip(needy, identify(needy, later)))
        if needy:
            st.done("identify")

        objects: list[FittedObject] = []
        unidentified: list[Cluster] = []
        todo = []
        for i, (c, vidx, local) in enumerate(built):
            predictions_of[id(c)] = preds[i] + preds_later.get(i, [])
            reason, cands = judge(c, predictions_of[id(c)]) if i in preds_later else state[i][:2]
            if reason:
                c.reason, c.tried = reason, []
                unidentified.append(c)
            else:
                todo.append((i, c, vidx, local, cands))
        for k, (i, c, vidx, local, cands) in enumerate(todo):
            frac = mid + (f1 - mid) * k / len(todo)
            st.report(frac, f"Fitting {c.best_class} ({k + 1}/{len(todo)})")
            any_class = every or not c.touches_floor  # every class tried: the network's word is missing
            _, _, best, floor, placed = state[i]
            if placed == (c.best_class, c.model):  # the first round's placements stand: add the rest
                best, floor = place_candidates(c, lev[vidx], [cand for cand in cands if cand[3] in later_names],
                                               best, floor)
            else:  # placed with other margins, or not at all
                c.tried = []
                best, floor = place_candidates(c, lev[vidx], cands, None, math.inf)
            if best is None or best[0] >= floor:
                c.reason = "footprint unlike the template's" if best is None and not (prior or {}).get(id(c)) \
                    else "poor fit"
                unidentified.append(c)
                st.done("place")
                continue
            _, place, tc, params0, V, F, prob, model_used, hint = best
            st.done("place")
            p_lev = pts[local] @ R.T + t
            # Before/after comparisons on a fixed random subset (the mean of 20k distances is
            # within a fraction of a percent of the full cluster's); the per-point
            # deviations of the final fit are computed for every point below.
            sub = p_lev if len(p_lev) <= settings.compare_points else \
                p_lev[rng.choice(len(p_lev), settings.compare_points, replace=False)]
            d_sub = MeshDistance(V, F)(to_template(sub, place.pose))
            d_before = float(d_sub.mean())
            params, pose, V_fit, F_fit, refined = params0, place.pose, V, F, False
            hopeless = float(np.mean(d_sub < settings.reject_distance)) < settings.min_fitness_to_refine
            if settings.refine and not hopeless:
                ref = refine_fit(sub, tc.name, tc.lows, tc.highs, evaluate, params0, place.pose,
                                 max_evaluations=int(settings.refine_evaluations_by_group.get(
                                     tc.group, settings.refine_evaluations)), n_points=settings.refine_points,
                                 seed=settings.seed, cancel=st.check, fixed=fixed_indices(tc, settings),
                                 yaw_tolerance=None if hint is None else math.radians(settings.frame_yaw_tolerance_deg),
                                 mean_before=d_before, give_up=settings.refine_give_up,
                                 plateau=tuple(settings.refine_plateau) or None,
                                 give_up_distance=settings.reject_distance)
                if ref.improved:  # its mean deviation over `sub` is below d_before
                    params, pose, V_fit, F_fit, refined = ref.params, ref.pose, ref.V, ref.F, True
                st.done("refine")
            p_tpl = to_template(p_lev, pose)
            d_fit = MeshDistance(V_fit, F_fit)(p_tpl)
            rmse, fitness, _ = fit_quality(d_fit, settings.icp_inlier_distance, 1.0)
            share = float(np.mean(d_fit < settings.reject_distance)) if len(d_fit) else 0.0
            ext = V_fit.max(axis=0) - V_fit.min(axis=0)
            covers = covers_template(c.size, p_tpl, ext, settings,
                                     None if c.touches_floor else float(V_fit[:, 2].max()))
            poor = share < settings.min_fitness or fitness < settings.min_inlier_fitness or \
                (any_class and fitness < settings.every_class_min_fitness)
            if poor or not covers:
                # The best fit of the named template leaves much of the cluster far from it,
                # or the cluster is a small piece of the template's size: not that template
                # (clutter, or a misidentification); report, do not place.
                c.reason = "poor fit" if poor else "smaller than the template"
                c.fit_share = share
                unidentified.append(c)
                st.done("deviations")
                continue
            M = L_inv @ pose_matrix(*pose)
            objects.append(FittedObject(
                class_name=tc.name, group=tc.group, confidence=prob, network_class=c.best_class,
                classes_tried=list(c.tried),
                params=tc.as_dict(params), matrix=M, position=M[:3, 3].copy(),
                yaw_deg=math.degrees(pose[0]) % 360.0, rmse=rmse, fitness=fitness,
                mean_dev=float(d_fit.mean()), max_dev=float(d_fit.max()), std_dev=float(d_fit.std()),
                mean_dev_before_refine=float(d_before), refined=refined,
                n_points=c.n_points, point_indices=c.point_indices, deviations=d_fit.astype(np.float32),
                network_params=tc.as_dict(params0), model=model_used or "", touches_floor=c.touches_floor))
            fit_info[id(objects[-1])] = (c, V_fit, F_fit, pose, sub[::max(1, len(sub) // 2000)])
            st.done("deviations")
        return objects, unidentified

    objects, unidentified = identify_and_fit(built, 0.4, 0.9)
    # A poor fit of a large cluster is often two pieces of furniture joined (a chair
    # pushed up to a table, a bridge of flying pixels): its voxels are clustered again,
    # tighter, and the pieces identified and fitted; where a piece fits, the pieces
    # replace the cluster. First the pieces after the fragment rules (split_pieces: a
    # swivel chair's base and seat stay one); for a cluster none of whose pieces fits,
    # the bare pieces (split_cluster: the fragment rules had joined what stood under a
    # table to the table).
    entries = {id(c): (vidx, local) for c, vidx, local in built}  # every cluster made
    retry = [c for c in unidentified
             if c.reason == "poor fit" and c.size[:2].max() >= settings.split_poor_fit_extent]
    bare: dict[int, np.ndarray] = {}  # split_cluster labels per cluster, for both rounds
    for k in range(2):
        if not retry:
            break
        f0 = 0.9 + 0.045 * k
        st.report(f0, f"Splitting {len(retry)} poorly fitting cluster(s)")
        pieces, owner = [], []
        for c in retry:
            vidx = entries[id(c)][0]
            if id(c) not in bare:
                bare[id(c)] = split_cluster(lev[vidx], settings)
            labels = split_pieces(lev[vidx], settings, bare[id(c)]) if k == 0 else bare[id(c)]
            for members in _group_indices(labels).values():
                if len(members) == len(vidx):
                    continue  # the cluster again, whole
                piece = vidx[members]
                if size_verdict(lev[piece], settings) is None:
                    pieces.append(make_cluster(piece))
                    owner.append(id(c))
                    entries[id(pieces[-1][0])] = pieces[-1][1:]
        st.done("cluster")
        if not pieces:
            continue
        objs2, unid2 = identify_and_fit(pieces, f0, f0 + 0.045)
        fitted = {id(o.point_indices) for o in objs2}
        solved = {ow for (pc, _, _), ow in zip(pieces, owner) if id(pc.point_indices) in fitted}
        left = {id(u) for u in unid2}
        objects += objs2
        unidentified = [c for c in unidentified if id(c) not in solved] + \
            [pc for (pc, _, _), ow in zip(pieces, owner) if ow in solved and id(pc) in left]
        retry = [c for c in retry if id(c) not in solved]
    # A standing cluster that no likely class fits may be one the network misnamed with
    # confidence (a swivel chair called a pedestal table): every class is tried on it.
    # Where one fits, it replaces the unidentified cluster.
    again = [c for c in unidentified if c.reason == "poor fit" and c.touches_floor] \
        if settings.poor_fit_every_class else []
    if again:
        fresh = [make_cluster(*entries[id(c)]) for c in again]
        prior: dict[int, dict[str, float]] = {}  # the best score of each class placed on it
        for c, (pc, _, _) in zip(again, fresh):
            scores = prior.setdefault(id(pc), {})
            for name, _, score in c.tried:
                scores[name] = min(score, scores.get(name, math.inf))
        # The same clusters as before: their predictions are reused (the networks would
        # see the same points again), and the classes placed on them are not placed again.
        known = [predictions_of.get(id(c)) for c in again]
        objs2, _ = identify_and_fit(fresh, 0.985, 0.99, every=True, prior=prior,
                                    known=None if any(k is None for k in known) else known)
        fitted = {id(o.point_indices) for o in objs2}
        solved = {id(c) for c, (pc, _, _) in zip(again, fresh) if id(pc.point_indices) in fitted}
        objects += objs2
        unidentified = [c for c in unidentified if id(c) not in solved]
    objects, unidentified = drop_duplicates(objects, unidentified, fit_info, settings)
    objects, unidentified = drop_doubtful(objects, unidentified, fit_info, settings)
    if not objects:
        messages.append("Clusters were found but none was identified above the confidence threshold")
    st.report(1.0, f"Done: {len(objects)} objects, {len(unidentified)} unidentified")
    st.total()
    return ReconstructResult(objects, unidentified, st.timings, R, t, floor_height, floor_found,
                             n_input, settings, messages, dropped)
