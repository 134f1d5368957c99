"""Verdicts: which clusters and fits are kept. Size checks of clusters and of a cluster
against its template, and the final filters over all fitted objects (second fits of one
object, doubtful fits)."""
from __future__ import annotations

import math

import numpy as np

from ..fitting import MeshDistance, pose_matrix, to_template
from .settings import ReconstructSettings


def covers_template(cluster_size: np.ndarray, local: np.ndarray, mesh_extent: np.ndarray,
                    settings: ReconstructSettings, mesh_top: float | None = None,
                    height_ratio: float | None = None) -> bool:
    """Is the cluster big enough for its fitted template? Its box at least
    min_extent_ratio of the template's height and largest width, and in the template's
    own axes (local: the cluster's points in template space) at least min_depth_ratio
    of the template either way: a sliver (a shelf's side, a door frame) that a thin
    part of a template fits spans it one way only. A floating cluster (mesh_top given:
    the fitted template's highest point, template space) is the template's upper part:
    instead of the height, its top must lie within float_top_tolerance of the
    template's. height_ratio: another share of the template's height for a standing cluster
    (an approximate fit: a stool under a chair template's back)."""
    span = np.percentile(local, 99, axis=0) - np.percentile(local, 1, axis=0)
    if mesh_top is None:
        ratio = settings.min_extent_ratio if height_ratio is None else height_ratio
        tall = cluster_size[2] >= ratio * mesh_extent[2]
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
    table in its place). They are reported as unidentified instead; close fits are kept
    before approximate ones. fit_info: {id(object): (its cluster, V, F, pose, levelled
    points of its cluster)}."""
    radius = {id(o): float(np.linalg.norm(fit_info[id(o)][1][:, :2], axis=1).max()) for o in objects}
    kept: list = []
    dropped = set()
    for o in sorted(objects, key=lambda o: (o.fit != "close", -o.n_points)):  # close fits win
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
    fits roughly, or a piece of furniture no template fits closely (keep_approximate tells
    them apart). fit_info as for drop_duplicates."""
    kept = []
    for o in objects:
        trusted = o.named_by_network and o.confidence >= settings.trusted_confidence
        if o.fitness < settings.doubtful_fitness and not trusted:
            c = fit_info[id(o)][0]
            c.reason = "doubtful fit"
            c.fit_share = float(np.mean(o.deviations < settings.reject_distance)) if len(o.deviations) else 0.0
            o.fit, c.approximate = "approximate", o  # the furniture gate may yet keep it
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


def keep_approximate(objects: list, unidentified: list, fit_info: dict, gate, settings: ReconstructSettings
                     ) -> tuple[list, list]:
    """The unidentified clusters whose best fit missed the close-fit rules ("poor fit",
    "doubtful fit") but that the furniture gate takes for furniture (gate.furniture: P of
    at least furniture_threshold, and the network's group vote for the fitted template's
    group) become approximate fits: a real chair with arms gets the chair template nearest
    to it, its deviations showing where it departs. The rest stay unidentified with the
    gate's probability. Then the duplicate rules run again over all fitted objects.
    gate: None (no gate file: nothing is kept) or an object whose ``judge(cluster)`` gives
    (P(furniture), group vote)."""
    if gate is None:
        return objects, unidentified
    kept, rest = [], []
    for c in unidentified:
        o = c.approximate
        if o is None or c.reason not in ("poor fit", "doubtful fit", "smaller than the template"):
            rest.append(c)
            continue
        p, group = gate.judge(c)
        c.furniture_probability = o.furniture_probability = p
        if p >= settings.furniture_threshold and group == o.group:
            kept.append(o)
        else:
            rest.append(c)
    if not kept:
        return objects, rest
    objects, rest = drop_duplicates(objects + kept, rest, fit_info, settings)
    if not settings.approximate_fits:  # the user hides them: reported, not placed
        for o in [o for o in objects if o.fit == "approximate"]:
            c = fit_info[id(o)][0]
            c.reason = "approximate fit (hidden)"
            rest.append(c)
        objects = [o for o in objects if o.fit != "approximate"]
    return objects, rest


def why_empty(unidentified: list, dropped: dict, settings: ReconstructSettings) -> str:
    """One line saying why a scan with clusters got no fitted object: the reasons counted."""
    counts: dict[str, int] = {}
    for c in unidentified:
        key = c.reason if c.reason.startswith(("poor", "doubtful", "low", "smaller", "approximate")) else "other"
        if key in ("poor fit", "doubtful fit") and c.furniture_probability < settings.furniture_threshold:
            key += ", not furniture by the gate"  # the gate was asked and said no
        counts[key] = counts.get(key, 0) + 1
    parts = [f"{n} {k}" for k, n in sorted(counts.items(), key=lambda kv: -kv[1])]
    parts += [f"{n} {k.replace('_', ' ')}" for k, n in dropped.items() if n]
    return "Clusters were found but none was fitted: " + ", ".join(parts)


def unit_hint(extent: np.ndarray) -> str | None:
    """A message where a scan's size makes no sense in metres (a room in mm or cm)."""
    span = float(np.max(extent)) if len(extent) else 0.0
    if span > 100.0:
        return (f"The scan spans {span:.0f} m: if its coordinates are centimetres or millimetres, "
                "import it with the unit cm or mm")
    if 0.0 < span < 0.3:
        return f"The scan spans only {span * 100:.1f} cm: are its coordinates in metres?"
    return None
