"""The reconstruction: scan points in, fitted parametric templates out (no bpy).

``reconstruct(points, models, evaluate, settings)`` is the entry point (pipeline.py has
the order of the stages). The stages, one module each, read in this order:

    settings        ReconstructSettings: every knob, its range and its group
    results         Cluster, FittedObject, ReconstructResult (the report)
    segmentation    the first half (no model): preprocess, level, remove structure, cluster
      floor           up direction, floor plane, levelling, floor noise
      planes          RANSAC planes, walls, the structure mask
      clusters        DBSCAN, splitting, merging fragments
    identification  the models' predictions per cluster, candidate classes, the cascade
      footprint       frame-bound models (the robot): what a cluster stands on, its frames
    rounds          one round: identify, place candidates, refine, judge (Candidate, BestFit)
    verdicts        size checks and the final filters (second fits, doubtful fits)
    pipeline        reconstruct(): the rounds and retries, then the verdicts and the result

Every name callers use is re-exported here, so ``from scan_to_cad.addon.reconstruct
import X`` keeps working.
"""
from .clusters import (_reattach_noise, _tight_dbscan, cluster_points, merge_fragments, split_cluster,
                       split_oversized, split_pieces)
from .common import Cancel, Progress, _group_indices, _pcd, _Stages
from .floor import choose_floor, floor_band_map, floor_noise, level_scan, refit_plane, rotation_to_z, up_prior
from .footprint import (Frame, _central_piece, _footprint_clouds, base_size, footprint_matches, footprint_rect,
                        frame_hints)
from .identification import (IDENTIFY_CHUNK, _model_items, _n_classes, _turned, cascade_models, class_candidates,
                             identify_all, is_frame_bound)
from .pipeline import Reconstruction, _reconstruct, _single_thread_blas, reconstruct
from .planes import Plane, find_planes, find_walls, ransac_plane, structural_mask, under_objects
from .results import Cluster, FittedObject, ReconstructResult, _r
from .rounds import BestFit, Candidate, Pending, Round, Trial
from .segmentation import Segmentation, _low_parts, _segment, network_clouds, segment, validate_points, voxel_downsample
from .settings import _UP_PRIORS, REFINE_FIXED, ReconstructSettings, fixed_indices
from .verdicts import (covers_template, drop_doubtful, drop_duplicates, footprint_overlap, size_compatible,
                       size_verdict, within_max_size)

__all__ = [
    "BestFit", "Cancel", "Candidate", "Cluster", "FittedObject", "Frame", "IDENTIFY_CHUNK", "Pending", "Plane",
    "Progress", "REFINE_FIXED", "ReconstructResult", "ReconstructSettings", "Reconstruction", "Round",
    "Segmentation", "Trial", "base_size", "cascade_models", "choose_floor", "class_candidates",
    "cluster_points", "covers_template", "drop_doubtful", "drop_duplicates", "find_planes", "find_walls",
    "fixed_indices", "floor_band_map", "floor_noise", "footprint_matches", "footprint_overlap",
    "footprint_rect", "frame_hints", "identify_all", "is_frame_bound", "level_scan", "merge_fragments",
    "network_clouds", "ransac_plane", "reconstruct", "refit_plane", "rotation_to_z", "segment",
    "size_compatible", "size_verdict", "split_cluster", "split_oversized", "split_pieces", "structural_mask",
    "under_objects", "up_prior", "validate_points", "voxel_downsample", "within_max_size",
    # private, used by tools, training and tests
    "_Stages", "_UP_PRIORS", "_central_piece", "_footprint_clouds", "_group_indices", "_low_parts",
    "_model_items", "_n_classes", "_pcd", "_r", "_reattach_noise", "_reconstruct", "_segment",
    "_single_thread_blas", "_tight_dbscan", "_turned",
]
