"""Synthetic rooms with ground truth: furnished rooms scanned by virtual sensors.

A room is a floor, two to four walls (one may have a doorway), 2-10 template
instances at random non-overlapping positions and yaw, all standing on the floor
(z = 0), and clutter (stacks of boxes, a shelf with books against a wall, a
cabinet), ray-cast from 1-5 sensor poses inside the room (`scanner.scan_mesh`,
Kinect-like or laser noise, outliers, grazing dropout) into one cloud with a
per-point instance label taken from the ray-cast primitive ids.

Never imports bpy: template meshes come from an `evaluate(class_name, params)
-> (V, F)` callable (operators.templates.Evaluator on the Blender side).

Conventions (docs/DESIGN.md): metres, Z up, floor z = 0; templates stand on z = 0
with their footprint centred on the origin, a chair's front faces -Y; an
instance's `position` is where the template origin goes, `yaw_deg` its rotation
about Z (template -> room: p_room = Rz(yaw) p + position).

Seeds: rooms for tests, benchmarks and samples use seeds >= 100000 (training
object data uses small seeds and never rooms). Same seed and arguments give the
same room, byte for byte.

The package, one module per job (this module holds make_room and re-exports every
name, so ``from scan_to_cad.addon.rooms import X`` keeps working):

    common      constants, materials, Instance, Room, pose_matrix
    layout      _Layout, footprint rectangles and polygon helpers, boxes, walls, floor
    clutter     shelf with books, cabinet, box stacks
    placement   class choice (check_room_args), _Placer, the pieces' materials
    sensing     sensor poses (visibility), outliers, shading
    files       room_to_json, save_room, load_room, generate_rooms
"""
from __future__ import annotations

import json  # noqa: F401 (re-exported: the names rooms.py had)
import os  # noqa: F401
from dataclasses import dataclass, field  # noqa: F401
from typing import Callable, Sequence  # noqa: F401

import numpy as np

from .. import scanner
from ..errors import Cancel, Cancelled, Progress, ScanToCADError  # noqa: F401
from ..registry import Registry, TemplateClass, load_registry  # noqa: F401
from .clutter import _add_box_stack, _add_cabinet, _add_shelf, _against_wall  # noqa: F401
from .common import (_CANDIDATES, _FURNITURE_MATERIALS, _LEG_MATERIALS, _SIDES, _VIS_SAMPLES,  # noqa: F401
                     FORMAT, MANIFEST_FORMAT, MARGIN, MATERIALS, MAX_INSTANCES, MAX_POINTS, MAX_SENSORS,
                     MIN_POINTS, ROOM_SEED_MIN, WALL_CLEARANCE, WALL_THICKNESS, Evaluate, Instance, Room,
                     pose_matrix)
from .files import _jsonable, _resolve_factory, generate_rooms, load_room, room_to_json, save_room  # noqa: F401
from .layout import (_add_floor, _box, _build_walls, _footprint, _Layout, _polys_overlap,  # noqa: F401
                     _rect_of_box, _Rect, _seg_point_dist, poly_distance)
from .placement import (_aligned_yaw, _choose_classes, _dress_instances, _Placer, _resolve,  # noqa: F401
                        _yaw_facing, check_room_args)
from .sensing import _add_outliers, _choose_poses, _combine, _shade, _visibility  # noqa: F401


def make_room(seed: int, evaluate: Evaluate, classes="furniture", n_instances: int | None = None,
              n_sensors: int | None = None, sensor: str = "kinect", registry: Registry | None = None,
              max_points: int | None = None, margin: float = MARGIN) -> Room:
    """One furnished room, scanned. See the module docstring.

    classes: "furniture" (chairs + tables), "robot" (the robot among clutter), "all", a
    group, or comma-separated class names. n_instances: 1-10 (default random: 2-10 for
    furniture, 1 robot). n_sensors: 1-5 (default random). sensor: "kinect" or "laser".
    max_points: cap on the cloud (default 2M; the cloud is thinned uniformly to it).
    """
    cls_list = check_room_args(classes, n_instances, n_sensors, sensor, max_points, registry)
    spec = classes if isinstance(classes, str) else ",".join(classes)
    sens = scanner.get_sensor(sensor)
    max_points = int(max_points or MAX_POINTS)
    rng = np.random.default_rng(int(seed))
    robot_room = all(c.group == "robot" for c in cls_list)
    if n_instances is None:
        n_instances = 1 if robot_room else int(rng.integers(2, MAX_INSTANCES + 1))
    requested = {"n_instances": n_instances, "n_sensors": n_sensors}
    fixed_sensors = n_sensors is not None
    if n_sensors is None:
        n_sensors = int(rng.integers(1, MAX_SENSORS + 1))
    n_instances, n_sensors = int(n_instances), int(n_sensors)

    # ---- layout: retried in a larger room when the pieces do not fit
    scale = 1.0
    for attempt in range(8):
        area = (rng.uniform(16.0, 30.0) if robot_room else 7.0 + n_instances * rng.uniform(1.8, 2.8)) * scale
        aspect = rng.uniform(1.0, 1.7)
        W = max(3.2, np.sqrt(area * aspect))
        D = max(3.0, area / W)
        if rng.random() < 0.5:
            W, D = D, W
        H = rng.uniform(2.4, 3.0)
        n_walls = int(rng.choice([2, 3, 4], p=[0.2, 0.3, 0.5]))
        start = int(rng.integers(4))
        walls = [_SIDES[(start + k) % 4] for k in range(n_walls)]
        L = _Layout(rng, W, D, H, walls)
        wall_rgb = np.array([0.88, 0.87, 0.84]) * rng.uniform(0.92, 1.04) + rng.normal(0, 0.015, 3)
        _build_walls(L, np.clip(wall_rgb, 0, 1))
        if robot_room or rng.random() < 0.85:
            _add_shelf(L)
        if rng.random() < (0.7 if robot_room else 0.35):
            _add_cabinet(L)
        P = _Placer(L, evaluate, margin)
        picks = _choose_classes(rng, cls_list, n_instances)
        ok = True
        # tables first (the chairs gather round them), then everything else
        order = sorted(range(len(picks)), key=lambda k: 0 if picks[k].group == "tables" else 1)
        for k in order:
            c = picks[k]
            placed = False
            if c.group == "chairs":
                tables = [p for p in P.placed if p["cls"].group == "tables"]
                if tables and rng.random() < 0.7:
                    t = tables[int(rng.integers(len(tables)))]
                    placed = P.at_table(c, t)
                if not placed:
                    placed = P.free_standing(c, near_wall=0.4)
            else:
                placed = P.free_standing(c, central=robot_room)
            if placed:
                P.placed[-1]["index"] = len(P.placed) - 1
            else:
                ok = False
                break
        if ok:
            break
        scale *= 1.2
    else:
        raise ScanToCADError(f"Could not place {n_instances} objects in a room (seed {seed})")
    n_stacks = int(rng.integers(2, 6) if robot_room else rng.integers(1, 5))
    for _ in range(n_stacks):
        _add_box_stack(L)

    x0, x1, y0, y1, floor_kind = _add_floor(L, rng, W, D, walls)
    instances = _dress_instances(L, P.placed, rng)

    V, F, part_of_face = _combine(L.parts)
    face_label = np.array([p["label"] for p in L.parts], dtype=np.int32)[part_of_face]

    # ---- sensors and the scan
    poses = _choose_poses(L, rng, P.placed, V, F, face_label, n_sensors, sens,
                          None if fixed_sensors else MAX_SENSORS)
    n_sensors = len(poses)
    pts, sinfo = scanner.scan_mesh(V, F, poses, sens, rng, max_points=max_points, outliers=False)
    prim = sinfo["primitive_ids"]
    sidx = sinfo["sensor_index"].astype(np.int64)
    pts, prim, sidx = _add_outliers(pts, prim, sidx, poses, sens.outlier_fraction, rng)
    if len(pts) > max_points:
        keep = np.sort(rng.choice(len(pts), size=max_points, replace=False))
        pts, prim, sidx = pts[keep], prim[keep], sidx[keep]
    labels = np.where(prim >= 0, face_label[np.maximum(prim, 0)], -1).astype(np.int32)
    colors = _shade(pts, prim, sidx, poses, V, F, part_of_face, L.parts, rng)
    counts = np.bincount(labels[labels >= 0], minlength=len(instances))
    for i, inst in enumerate(instances):
        inst.n_points = int(counts[i])

    info = {
        "classes": [c.name for c in cls_list], "model": spec,
        "room": {"size": [float(W), float(D)], "wall_height": float(H), "floor": [float(x0), float(x1), float(y0), float(y1)],
                 "floor_kind": floor_kind, "open_sides": [s for s in _SIDES if s not in walls]},
        "walls": L.wall_info, "doors": L.doors, "clutter": L.clutter,
        "footprints": [p["rect"].to_json() for p in P.placed],
        "sensor": sens.name, "n_sensors": n_sensors,
        "points_per_sensor": np.bincount(sidx, minlength=n_sensors).astype(int).tolist(),
        "n_outliers": int((prim < 0).sum()),
        "n_instances": len(instances),
        # make_room's arguments (None = drawn from the seed): make_room(seed, evaluate, **settings) again
        "settings": {"classes": spec, **requested, "sensor": sens.name,
                     "max_points": max_points, "margin": float(margin)},
        "layout_attempts": attempt + 1,
    }
    return Room(pts.astype(np.float32), colors, labels, instances, poses, int(seed), info)


def instance_mesh(room: Room, i: int, evaluate: Evaluate) -> tuple[np.ndarray, np.ndarray]:
    """Re-evaluate instance i and place it in the room frame -> (V, F)."""
    inst = room.instances[i]
    V, F = evaluate(inst.class_name, inst.params)
    return inst.transform(V), np.asarray(F)


__all__: Sequence[str] = ["Instance", "Room", "make_room", "save_room", "load_room", "generate_rooms",
                          "instance_mesh", "check_room_args", "pose_matrix", "poly_distance", "FORMAT"]
