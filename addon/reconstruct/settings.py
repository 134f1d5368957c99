"""Everything the pipeline can be told: ReconstructSettings, one declaration per knob.

Each field is declared once with `knob`: its default, its range, a label and a one-line
description, its stage (GROUPS) and whether the sidebar shows it (`user`, its place
there; the rest are reached through the Advanced field and ``--setting NAME=VALUE``).
Validation, the sidebar's properties, the CLI's flags and the ``--setting`` names are all
derived from that metadata. Why each default is what it is: docs/tuning.md.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, fields

from ..errors import ScanToCADError
from .knobs import GROUPS, check_knob, counts_by_group, give_up_pairs, knob, name_list, parameter_lists, plateau_pair

# Likely up directions of the frames scans come in.
_UP_PRIORS = {"+z": (0.0, 0.0, 1.0), "-z": (0.0, 0.0, -1.0), "+y": (0.0, 1.0, 0.0),
              "-y": (0.0, -1.0, 0.0), "+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0)}

# Parameters the refinement leaves at the estimate by default (docs/tuning.md, refine_fixed).
REFINE_FIXED = {
    "Chair_4": ("rail_seat",),
    "Table_3": ("downLength",),
    "Table_4": ("u_len", "u_dia"),
    "Table_6": ("leg_angle",),
    "Table_1": ("rail_high",),
}

# Parameters searched over their range before the refinement where refine_search_evaluations > 0
# (docs/tuning.md, refine_search): of the network's worst, those the search brought closer on tuning rooms.
REFINE_SEARCH = {
    "Chair_3": ("back_leg_angle",),
    "Table_5": ("radius",),
    "Table_1": ("side_railgap",),
}

_MODELS = (("auto", "Auto", "Every installed model: furniture first, the robot where no furniture fits; "
                            "the best fit wins"),
           ("furniture", "Furniture", "Chairs and tables"),
           ("robot", "Robot", "The 4-axis robot"))
_UP_AXES = (("auto", "Auto", "From the scan: the floor plane, a depth camera's frame"),
            *((k, k, f"The scan's {k} axis points up") for k in _UP_PRIORS))


M, DEG, SHARE = "m", "deg", "share"
SEG, ID, FIT, REF, FILT = GROUPS


@dataclass
class ReconstructSettings:
    """Everything the pipeline can be told. Distances in metres."""
    voxel_size: float = knob(0.02, 0, 1, open_lo=True, unit=M, soft=(0.002, 0.1), user=2, cli="--voxel",
                             label="Voxel Size", group=SEG,
                             doc="Processing grid (the scan's points are never changed)")
    outlier_neighbors: int = knob(16, 1, 1000, label="Outlier Neighbours", group=SEG,
                                  doc="Statistical outlier removal: neighbours per voxel")
    outlier_std_ratio: float = knob(2.5, 0, 100, open_lo=True, label="Outlier Ratio", group=SEG,
                                    doc="Statistical outlier removal: standard deviations kept")
    up_axis: str = knob("auto", options=_UP_AXES, strict=True, user=9, cli="--up-axis", label="Up Axis",
                        group=SEG, doc="Up direction of the scan")
    plane_voxel_size: float = knob(0.05, 0, 1, open_lo=True, unit=M, label="Plane Voxel Size", group=SEG,
                                   doc="Coarser grid for RANSAC")
    plane_distance: float = knob(0.025, 0, 1, open_lo=True, unit=M, label="Plane Distance", group=SEG,
                                 doc="RANSAC inlier distance")
    ransac_iterations: int = knob(1000, 1, 10000, label="RANSAC Iterations", group=SEG,
                                  doc="Planes tried per RANSAC plane (each scored on 4000 points)")
    max_planes: int = knob(10, 0, 100, label="Max Planes", group=SEG, doc="RANSAC planes of the whole scan")
    min_plane_fraction: float = knob(0.02, 0, 1, unit=SHARE, label="Min Plane Share", group=SEG,
                                     doc="Stop RANSAC when a plane holds less of the cloud")
    wall_min_z: float = knob(1.2, 0, 100, unit=M, label="Wall Height", group=SEG,
                             doc="Walls are searched among the points above this height")
    max_walls: int = knob(8, 0, 100, label="Max Walls", group=SEG, doc="Walls searched above wall_min_z")
    min_wall_fraction: float = knob(0.04, 0, 1, unit=SHARE, label="Min Wall Share", group=SEG,
                                    doc="A wall holds at least this share of the points above wall_min_z")
    min_wall_width: float = knob(0.7, 0, 100, unit=M, label="Min Wall Width", group=SEG,
                                 doc="A wall piece reaching above wall_min_z this wide is structural")
    max_wall_band: float = knob(0.12, 0, 1, unit=M, label="Max Wall Band", group=SEG,
                                doc="Walls are removed within 3 sigma of their noise, at most this")
    floor_band: float = knob(0.03, 0, 1, unit=M, label="Floor Band", group=SEG,
                             doc="Points below this height count as floor (at least)")
    max_floor_band: float = knob(0.08, 0, 1, unit=M, label="Max Floor Band", group=SEG,
                                 doc="The floor band grows with the floor's local noise up to this")
    floor_cell: float = knob(0.5, 0, 100, open_lo=True, unit=M, label="Floor Cell", group=SEG,
                             doc="Cell size of the local floor-noise estimate")
    id_floor_cut: float = knob(0.015, 0, 1, unit=M, label="Network Floor Cut", group=ID,
                               doc="The network also sees a cluster's points down to this height")
    id_floor_sigmas: float = knob(2.5, 0, 100, label="Network Floor Sigmas", group=ID,
                                  doc="The same in local floor-noise sigmas, where higher")
    id_floor_reach: float = knob(0.05, 0, 10, unit=M, label="Network Floor Reach", group=ID,
                                 doc="Those low points within this (horizontally) of the cluster's own")
    plane_axis_tolerance_deg: float = knob(10.0, 0, 90, unit=DEG, label="Plane Axis Tolerance", group=SEG,
                                           doc="Walls, floors, ceilings: vertical or horizontal within this")
    low_plane_height: float = knob(0.15, 0, 10, unit=M, label="Low Plane Height", group=SEG,
                                   doc="Large horizontal planes below this are floor remnants")
    low_plane_keep_reach: float = knob(0.12, 0, 10, unit=M, label="Low Plane Keep Reach", group=SEG,
                                       doc="A low plane's points within this (horizontally) of points above it stay")
    sparse_neighbors: int = knob(3, 0, 1000, label="Sparse Neighbours", group=SEG,
                                 doc="Before DBSCAN, drop points with fewer neighbours within 2.5 voxels")
    cluster_eps: float = knob(0.08, 0, 10, open_lo=True, unit=M, soft=(0.005, 0.3), user=3, cli="--cluster-eps",
                              label="Cluster Distance", group=SEG,
                              doc="DBSCAN neighbourhood: points closer than this join one object")
    cluster_min_points: int = knob(6, 1, 10000, soft=(1, 100), user=5, label="Min Neighbours", group=SEG,
                                   doc="DBSCAN core-point neighbours (a thin leg is a line of voxels)")
    merge_gap: float = knob(0.10, 0, 10, unit=M, label="Merge Gap", group=SEG,
                            doc="A small cluster this close (box to box) to a larger one joins it")
    fragment_points: int = knob(400, 0, 10 ** 7, label="Fragment Points", group=SEG,
                                doc="Clusters with fewer processing points may be merged as fragments")
    float_merge_overlap: float = knob(0.3, 0, 1, unit=SHARE, label="Float Merge Overlap", group=SEG,
                                      doc="A floating cluster joins the standing one whose box it overlaps more")
    min_cluster_points: int = knob(120, 0, 10 ** 7, soft=(1, 5000), user=4, cli="--min-points",
                                   label="Min Points", group=FILT,
                                   doc="Clusters with fewer processing points are clutter")
    min_extent: float = knob(0.15, 0, 100, open_lo=True, unit=M, label="Min Extent", group=FILT,
                             doc="A cluster whose box's largest side is below this is too small")
    max_extent: float = knob(2.5, 0, 100, open_lo=True, unit=M, label="Max Extent", group=FILT,
                             doc="Wider is too large to be furniture (walls, rooms)")
    max_height: float = knob(2.0, 0, 100, open_lo=True, unit=M, label="Max Height", group=FILT,
                             doc="Taller is too tall to be furniture")
    floor_contact: float = knob(0.15, 0, 10, unit=M, label="Floor Contact", group=SEG,
                                doc="A cluster whose lowest point is higher does not touch the floor")
    require_floor_contact: bool = knob(False, label="Require Floor Contact", group=FIT,
                                       doc="Report floating clusters instead of fitting them as standing")
    float_top_tolerance: float = knob(0.08, 0, 10, unit=M, label="Float Top Tolerance", group=FIT,
                                      doc="A floating cluster's top lies within this of its template's")
    poor_fit_every_class: bool = knob(True, label="Poor Fit: Every Class", group=FIT,
                                      doc="Try every class on a standing cluster that no likely class fits")
    every_class_min_fitness: float = knob(0.9, 0, 1, unit=SHARE, label="Every-Class Min Fitness", group=FIT,
                                          doc="Fitness an every-class fit needs (the network's word is missing)")
    every_class_polish: int = knob(2, 0, 1000, label="Every-Class Polish", group=FIT,
                                   doc="Classes of the every-class retry finished by fine ICP (0: all)")
    confidence_threshold: float = knob(0.5, 0, 1, unit=SHARE, user=6, cli="--confidence",
                                       label="Confidence", group=ID,
                                       doc="Below this (summed over the candidate classes) a cluster stays "
                                           "unidentified")
    max_class_candidates: int = knob(4, 1, 1000, label="Max Class Candidates", group=ID,
                                     doc="Classes tried by ICP per cluster; the best fit wins")
    candidate_probability: float = knob(0.1, 0, 1, unit=SHARE, label="Candidate Probability", group=ID,
                                        doc="A runner-up class is tried from this probability on")
    class_switch_margin: float = knob(0.2, 0, 1, open_hi=True, unit=SHARE, label="Class Switch Margin",
                                      group=FIT, doc="A runner-up replaces the network's class if it fits "
                                                     "this much better")
    model_switch_margin: float = knob(0.5, 0, 1, open_hi=True, unit=SHARE, label="Model Switch Margin",
                                      group=FIT, doc="A class of another model replaces the network's if it fits this "
                                                     "much better")
    min_extent_ratio: float = knob(0.5, 0, 10, label="Min Extent Ratio", group=FILT,
                                   doc="A cluster lower or narrower than this x its fitted template is rejected")
    min_depth_ratio: float = knob(0.25, 0, 10, label="Min Depth Ratio", group=FILT,
                                  doc="A cluster spanning less than this of its template either way is rejected")
    reject_distance: float = knob(0.05, 0, 1, unit=M, label="Reject Distance", group=FILT,
                                  doc="A fit leaving fewer than min_fitness of the points within this is rejected")
    min_fitness: float = knob(0.85, 0, 1, unit=SHARE, label="Min Fitness", group=FILT,
                              doc="Share of the points a kept fit has within reject_distance")
    min_inlier_fitness: float = knob(0.0, 0, 1, unit=SHARE, label="Min Inlier Fitness", group=FILT,
                                     doc="Share a kept fit has within icp_inlier_distance (0: off)")
    doubtful_fitness: float = knob(0.83, 0, 1, unit=SHARE, label="Doubtful Fitness", group=FILT,
                                   doc="A final fit below this fitness is doubtful unless trusted")
    trusted_confidence: float = knob(0.9, 0, 1, unit=SHARE, label="Trusted Confidence", group=FILT,
                                     doc="The network's own first choice at this confidence is trusted")
    duplicate_share: float = knob(0.5, 0, 1, unit=SHARE, label="Duplicate Share", group=FILT,
                                  doc="A cluster this much on a larger fitted object's mesh is a second fit")
    same_group_overlap: float = knob(0.5, 0, 1, unit=SHARE, label="Same Group Overlap", group=FILT,
                                     doc="Of two same-group fits overlapping this much, the smaller is dropped")
    approximate_fits: bool = knob(True, user=10, cli="--hide-approximate", label="Approximate Fits", group=FILT,
                                  doc="Show furniture that no template fits closely with its nearest template")
    approximate_min_share: float = knob(0.15, 0, 1, unit=SHARE, label="Approximate Min Share", group=FILT,
                                        doc="Share of the points an approximate fit has within reject_distance")
    regroup_chair_probability: float = knob(0.6, 0, 1.01, label="Regroup Chair Probability", group=FILT,
                                            doc="A table fit whose gate P(chairs) is this high is fitted "
                                                "again as a chair (above 1: never)")
    regroup_table_probability: float = knob(0.95, 0, 1.01, label="Regroup Table Probability", group=FILT,
                                            doc="A chair fit whose gate P(tables) is this high is fitted "
                                                "again as a table (above 1: never)")
    regroup_poor_fits: bool = knob(True, label="Regroup Poor Fits", group=FILT,
                                   doc="The regroup rules apply to poor fits too (kept as approximate where they fit)")
    approximate_min_height_ratio: float = knob(0.3, 0, 10, label="Approximate Min Height Ratio", group=FILT,
                                               doc="A standing cluster this share of its template's height "
                                                   "may be an approximate fit of it")
    furniture_threshold: float = knob(0.5, 0, 1, unit=SHARE, label="Furniture Threshold", group=FILT,
                                      doc="The furniture gate's P(furniture) an approximate fit needs")
    model: str = knob("auto", options=_MODELS, user=1, cli="--model", label="Model", group=ID,
                      doc="Identification model: auto (every given model, the best fit wins) or a name")
    cascade_score: float = knob(0.04, 0, 10, unit=M, label="Cascade Score", group=ID,
                                doc="Frame-bound models run only where no other model's placement scored "
                                    "this (0: all)")
    max_points_per_cluster: int = knob(4096, 1, 10 ** 6, label="Max Points per Cluster", group=ID,
                                       doc="Points handed to the network per cluster")
    subset_models: list = knob([], check=name_list, label="Subset Models", group=ID,
                               doc="Models whose test-time variants are disjoint subsets of a large cluster")
    test_time_variants: int = knob(4, 1, 16, user=7, label="Network Passes", group=ID,
                                   doc="Passes of the network per cluster, averaged: the cluster and variants "
                                       "of it (mirrored, subsets); 1 is fastest, 4 estimates better")
    icp_yaw_starts: int = knob(6, 1, 360, label="ICP Yaw Starts", group=FIT, doc="ICP starts per class")
    split_poor_fit_extent: float = knob(1.0, 0, None, inf_ok=True, unit=M, label="Split Poor Fit Extent",
                                        group=FIT, doc="A poorly fitting cluster this wide is split and tried "
                                                       "again (inf: never)")
    split_furniture_extent: float = knob(0.7, 0, None, inf_ok=True, unit=M, label="Split Furniture Extent", group=FIT, doc="A poor fit this wide is cut at its tops and seats (inf: never)")
    footprint_band: float = knob(0.08, 0, 1, unit=M, label="Footprint Band", group=ID,
                                 doc="Frame-bound models (the robot): the lowest slab that shows the base")
    footprint_reach: float = knob(0.3, 0, 10, unit=M, label="Footprint Reach", group=ID,
                                  doc="The base is looked for this far (horizontally) around the cluster")
    footprint_anchor_height: float = knob(0.3, 0, 10, unit=M, label="Footprint Anchor Height", group=ID,
                                          doc="The base is looked for around the points below this (the turret), not the arm")
    footprint_neighbors: int = knob(4, 0, 1000, label="Footprint Neighbours", group=ID,
                                    doc="A base voxel has this many neighbours (floor noise is sparse)")
    frame_yaw_tolerance_deg: float = knob(3.0, 0, 180, unit=DEG, label="Frame Yaw Tolerance", group=REF,
                                          doc="How far the refinement may turn a frame-bound fit from its "
                                              "measured yaw")
    footprint_size_tolerance: float = knob(0.5, 0, 10, label="Footprint Size Tolerance", group=ID,
                                           doc="A footprint outside 1/(1+x) to 1+x times the template's base "
                                               "is not it")
    footprint_fit_tolerance: float = knob(0.2, 0, 10, open_lo=True, label="Footprint Fit Tolerance", group=ID,
                                          doc="A footprint longer than 1+x times the base that fits at "
                                              "another yaw is the base seen in part")
    icp_inlier_distance: float = knob(0.03, 0, 1, open_lo=True, unit=M, label="ICP Inlier Distance", group=FIT,
                                      doc="Fitness: the share of points within this of the mesh")
    refine: bool = knob(True, user=8, cli="--no-refine", label="Refine", group=REF,
                        doc="Adjust parameters and pose to minimise the point-to-mesh distance after the "
                            "network's estimate")
    refine_evaluations: int = knob(80, 0, 100000, label="Refine Evaluations", group=REF,
                                   doc="Objective evaluations per object (the speed/quality knob)")
    refine_evaluations_by_group: dict = knob({"robot": 200}, check=counts_by_group,
                                             label="Refine Evaluations by Group", group=REF,
                                             doc="Evaluations for the templates of these groups instead")
    refine_points: int = knob(6000, 1, 10 ** 6, label="Refine Points", group=REF,
                              doc="Cluster points in the refinement's objective (a random draw)")
    refine_fixed: dict = knob({k: list(v) for k, v in REFINE_FIXED.items()}, check=parameter_lists,
                              label="Fixed Parameters", group=REF,
                              doc="Parameters the refinement leaves at the estimate, by class")
    min_fitness_to_refine: float = knob(0.4, 0, 1, unit=SHARE, label="Min Fitness to Refine", group=REF,
                                        doc="A placed fit with less of its points within reject_distance is "
                                            "not refined")
    refine_give_up: list = knob([[20, 0.6], [30, 0.75]], check=give_up_pairs, label="Refine Give Up", group=REF,
                                doc="[n, s] pairs: stop where no evaluation of the first n had the share s "
                                    "within reject_distance")
    refine_plateau: list = knob([2, 0.003], check=plateau_pair, label="Refine Plateau", group=REF,
                                doc="[j, tol]: stop below tol improvement over the last j Jacobians' worth "
                                    "([]: never)")
    refine_linearised: bool = knob(False, label="Linearised Jacobian", group=REF,
                                   doc="Jacobian columns from the distances linearised about the closest points")
    refine_search: dict = knob({k: list(v) for k, v in REFINE_SEARCH.items()}, check=parameter_lists,
                               label="Searched Parameters", group=REF,
                               doc="Parameters searched over their range before the refinement, by class")
    refine_search_evaluations: int = knob(0, 0, 10000, label="Search Evaluations", group=REF,
                                          doc="Objective evaluations of that global search per object (0: off)")
    refine_search_values: int = knob(9, 2, 101, label="Search Values", group=REF,
                                     doc="Values tried across each searched parameter's range")
    refine_search_starts: int = knob(1, 1, 10, label="Search Starts", group=REF,
                                     doc="The best points of the search each refined; the lowest objective wins")
    refine_search_margin: float = knob(0.0, 0, 1, open_hi=True, unit=SHARE, label="Search Margin", group=REF,
                                       doc="A searched point replaces the start only with this much lower objective")
    compare_points: int = knob(20000, 1, 10 ** 7, label="Compare Points", group=REF,
                               doc="Points for the before/after mean deviation")
    seed: int = knob(0, 0, 2 ** 63 - 2, label="Seed", group=SEG, doc="Every random draw of the pipeline")

    def validate(self) -> None:
        """Raises ScanToCADError naming the first setting outside its range."""
        for f in fields(self):
            check_knob(f, getattr(self, f.name))


def knobs(group: str | None = None) -> list:
    """The fields of ReconstructSettings (of one group), in declaration order."""
    return [f for f in fields(ReconstructSettings) if group is None or f.metadata["group"] == group]


def user_knobs() -> list:
    """The fields the sidebar shows, in its order."""
    return sorted((f for f in knobs() if f.metadata["user"]), key=lambda f: f.metadata["user"])


def fixed_indices(tc, settings: ReconstructSettings, knob_name: str = "refine_fixed") -> list[int]:
    """Indices of tc's parameters that settings.refine_fixed keeps at the estimate (or that
    another such per-class list, knob_name, names: refine_search)."""
    names = getattr(settings, knob_name).get(tc.name, ())
    unknown = [n for n in names if n not in tc.param_names]
    if unknown:
        raise ScanToCADError(f"Setting {knob_name} names {unknown} for {tc.name}, which has the "
                             f"parameters {tc.param_names}")
    return [tc.param_names.index(n) for n in names]


# ---------------------------------------------------------------- settings from text
def setting_items(items) -> dict:
    """["NAME=VALUE", ...] (the CLI's and the benchmark's --setting) -> {name: value} for
    override_settings."""
    overrides = {}
    for item in items or ():
        name, sep, value = item.partition("=")
        if not sep:
            raise ScanToCADError(f"--setting needs NAME=VALUE, got '{item}'.")
        overrides[name.strip()] = value.strip()
    return overrides


def override_settings(settings: ReconstructSettings, overrides) -> ReconstructSettings:
    """Set ReconstructSettings fields from a mapping {name: value} (scripts, the
    operator's Advanced field, the CLI's --setting), type-checked; returns settings."""
    by_name = {f.name: f for f in knobs()}
    for name, value in dict(overrides or {}).items():
        if name not in by_name:
            raise ScanToCADError(f"Unknown setting '{name}'. Known: {', '.join(by_name)}.")
        kind = by_name[name].metadata["kind"]
        try:
            if kind is bool and isinstance(value, str):
                if value.lower() not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
                    raise ValueError(value)
                value = value.lower() in ("true", "1", "yes", "on")
            elif kind is int and isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            elif kind in (list, dict) and isinstance(value, str):  # --setting NAME=[]
                value = json.loads(value)
                if not isinstance(value, kind):
                    raise ValueError(value)
            value = kind(value)
        except (TypeError, ValueError):
            raise ScanToCADError(f"Setting {name} needs a {kind.__name__}, got {value!r}.") from None
        setattr(settings, name, value)
    return settings


def example_override() -> str:
    """A JSON object setting one advanced knob (at its default), for help texts."""
    f = next(f for f in knobs(REF) if not f.metadata["user"] and f.metadata["kind"] in (int, float))
    return json.dumps({f.name: f.default})


def parse_overrides(text: str) -> dict:
    """The operator's Advanced field: a JSON object, or empty."""
    if not text or not text.strip():
        return {}
    try:
        out = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ScanToCADError(f"Advanced settings must be a JSON object like {example_override()}: {exc}") from None
    if not isinstance(out, dict):
        raise ScanToCADError(f"Advanced settings must be a JSON object like {example_override()}.")
    return out
