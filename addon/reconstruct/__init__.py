"""The reconstruction: scan points in, fitted parametric templates out (no bpy).

``reconstruct(points, models, evaluate, settings)`` is the entry point (pipeline.py has
the order of the stages). The stages, one module each, read in this order:

    settings        ReconstructSettings: every knob, its range and its group (knobs: how a
                    knob is declared and checked)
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
import X`` keeps working. The stage modules load when one of their names is first asked
for: the settings alone (the sidebar, the CLI's flags) do not load open3d.
"""
from __future__ import annotations

import importlib

#: {module: the names it gives the package}
_EXPORTS = {
    "clusters": ("_reattach_noise", "_tight_dbscan", "cluster_points", "merge_fragments", "split_cluster",
                 "split_oversized", "split_pieces"),
    "common": ("Cancel", "Progress", "_group_indices", "_pcd", "_Stages"),
    "floor": ("choose_floor", "floor_band_map", "floor_noise", "level_scan", "refit_plane", "rotation_to_z",
              "up_prior"),
    "footprint": ("Frame", "_central_piece", "_footprint_clouds", "base_size", "footprint_matches",
                  "footprint_rect", "frame_hints"),
    "identification": ("IDENTIFY_CHUNK", "_model_items", "_n_classes", "_turned", "cascade_models",
                       "class_candidates", "identify_all", "is_frame_bound"),
    "pipeline": ("Reconstruction", "_reconstruct", "_single_thread_blas", "reconstruct"),
    "planes": ("Plane", "find_planes", "find_walls", "ransac_plane", "structural_mask", "under_objects"),
    "results": ("Cluster", "FittedObject", "ReconstructResult", "_r"),
    "rounds": ("BestFit", "Candidate", "Pending", "Round", "Trial"),
    "segmentation": ("Segmentation", "_low_parts", "_segment", "network_clouds", "segment", "validate_points",
                     "voxel_downsample"),
    "settings": ("GROUPS", "REFINE_FIXED", "ReconstructSettings", "_UP_PRIORS", "fixed_indices", "knobs",
                 "override_settings", "parse_overrides", "setting_items", "user_knobs"),
    "verdicts": ("covers_template", "drop_doubtful", "drop_duplicates", "footprint_overlap", "size_compatible",
                 "size_verdict", "within_max_size"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}
__all__ = sorted(_MODULE_OF)


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # asked once
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_MODULE_OF))
