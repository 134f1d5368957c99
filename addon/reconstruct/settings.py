"""Everything the pipeline can be told (ReconstructSettings) and its validation."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

from ..errors import ScanToCADError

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
