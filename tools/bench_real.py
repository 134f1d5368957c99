"""Real-world benchmark (issue 27, item 4): human-modelled furniture scanned by the
project's own sensors, a real phone-LiDAR scan, and PCL's real frames, each scored against
a ground truth that no template and no training run has seen.

    .venv/bin/python tools/bench_real.py [--half tuning|reporting|all] [--modes kinect1,kinect3,laser,fused]
        [--parts meshes,rooms,clutter,scan,realdata] [--setting NAME=VALUE ...] [--json OUT] [--markdown]
        [--quick] [--furniture-model onnx/furniture.onnx] [--robot-model onnx/robot.onnx]

Data (never copied into the project; the tool exits 0 with a message when ../shared is absent):
- ../shared/realdev/meshes/*.ply (27 chairs, tables, sofas; gt.json: group, subtype, up axis).
  Split ONCE (SPLIT below, printed by every run) into a tuning half and a reporting half:
  per stratum (armchairs = chairs whose subtype says "arm", other chairs, tables, sofas) the
  file names sorted by sha256, alternating tuning / reporting. Tune on the tuning half only;
  the reporting half is the held-out one.
  Each mesh is turned so its `up` axis is +z, given a seeded random yaw, stood on a floor at
  z = 0 (a square floor around it and two walls) and scanned in the modes
    kinect1  one Kinect frame (addon/scanner.scan_mesh, SENSORS["kinect"])
    kinect3  three Kinect views, merged
    laser    one terrestrial laser position (SENSORS["laser"])
    fused    FUSED_VIEWS Kinect depth frames (Kinect-v1 disparity steps) integrated into a TSDF
             volume (scanner.fused_scan), the extracted mesh's vertices as the cloud
  Rooms: ROOM_PIECES meshes of the same half (no sofas) on a floor with walls and clutter
  boxes, kinect3. Clutter: a scene of boxes, a bin and a shelf only (target: nothing fitted),
  in every mode.
- ../shared/realdev/scans/laanlabs_chair_scan.obj: a real phone-LiDAR mesh (y up), its
  vertices as the cloud, reconstructed with up_axis "+y" (the file's known up axis, as the
  importer's up option would give it), scored by its annotated centre.
- ../shared/realdata/*.pcd: PCL's real frames, read with addon/io_scan.read_scan; the ground
  truth (REALDATA_TRUTH) was written by hand from renders of the clouds (see there).

Every cloud goes through scan_to_cad.addon.reconstruct.reconstruct with the project's models
(tools.bench_reconstruct.load_models: every model, as the add-on's default "auto") and the
Blender template evaluator, default ReconstructSettings plus --setting overrides (parsed as
the CLI does).

Score per case: a truth is hit when a fitted object of its group (chairs / tables) stands
within its radius (25 cm for the meshes, horizontally, one-to-one); a sofa is right when what
is fitted on it is a chair or nothing, wrong when a table. Every other fitted object is a false
fit (except in a realdata "ignore" zone: a thing a person cannot name). For each miss the
nearest unidentified cluster's reason and best guess (found and dropped?), or "never
clustered". Everything is seeded: the output is the same on every run.
"""
from __future__ import annotations

import argparse
import copy
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from scan_to_cad.addon import scanner
from scan_to_cad.addon.errors import ScanToCADError
from scan_to_cad.addon.reconstruct import ReconstructSettings, reconstruct
from scan_to_cad.addon.registry import load_registry
from scan_to_cad.tools.bench_reconstruct import cpu_load, load_models, log
from scan_to_cad.tools.results_doc import machine_info

ROOT = os.path.dirname(os.path.dirname(os.path.realpath(__file__)))  # through the scan_to_cad link too
SHARED = os.path.join(os.path.dirname(ROOT), "shared")
REALDEV = os.path.join(SHARED, "realdev")
REALDATA = os.path.join(SHARED, "realdata")
RESULTS_MD = os.path.join(ROOT, "docs", "results.md")
DETAIL_MD = os.path.join(ROOT, "docs", "results_real.md")
MARK_START, MARK_END = "<!-- bench_real -->", "<!-- /bench_real -->"

RADIUS = 0.25            # m, horizontal: a fit counts within this of the truth's centre
MODES = ("kinect1", "kinect3", "laser", "fused")
PARTS = ("meshes", "rooms", "clutter", "scan", "realdata")
FUSED_VIEWS = 12
FUSED_VOXEL = 0.015      # m, TSDF voxel
KINECT_POINTS = 120_000  # points cast per Kinect view (a uniform subset of the 640 x 480 rays)
LASER_POINTS = 300_000
ROOM_PIECES = 3
N_ROOMS = 3
SEED = 27_000            # + a hash of the case name: every case has its own fixed stream

#: The split, made once (see the module docstring) and kept here as the record of which
#: mesh is in which half; split_realdev() recomputes it and the test checks they agree.
SPLIT = {
    "tuning": [
        "aws_BalconyTable_01.ply", "aws_ChairB_01.ply", "aws_ChairD_01.ply", "aws_ReadingDesk_01.ply",
        "aws_Sofa_01.ply", "osrf_cafe_table.ply", "pal_arm_chair.ply", "pal_kitchen_chair.ply",
        "polyhaven_painted_wooden_stool.ply", "polyhaven_wooden_table_02.ply",
        "wpirail_ikea_childrens_table.ply", "wpirail_ikea_step_stool.ply", "wpirail_kitchen_table.ply",
        "wpirail_lazy_chair.ply",
    ],
    "reporting": [
        "aws_ChairA_01.ply", "aws_CoffeeTable_01.ply", "aws_KitchenTable_01.ply", "aws_SofaB_01.ply",
        "khronos3dc_WickerChair.ply", "osrf_table_marble.ply", "pal_stool.ply", "polyhaven_sofa_03.ply",
        "wpirail_coffee_table.ply", "wpirail_ikea_childrens_chair.ply", "wpirail_kitchen_chair.ply",
        "wpirail_lab_table.ply", "wpirail_stool.ply",
    ],
}

#: Hand-written ground truth of ../shared/realdata, in each file's own coordinates (camera
#: frames: x right, y down, z forward; lms400: the laser's frame). Derived by looking at
#: front / top / side renders of each cloud (numpy splats written with open3d, colours from
#: the file, a 10 cm grid), then at renders levelled on the floor plane (open3d RANSAC,
#: the largest plane with nothing below it, `up` below), and by reading each piece's
#: extent from the points in a box around it (centres at half the piece's visible height).
#: "objects": what a person sees and names a chair or a table, with a tolerance radius;
#: "ignore": things a person cannot name from the cloud (a fit there is neither right
#: nor false). Every other fitted object is a false fit (walls, cabinets, the floor).
REALDATA_TRUTH = {
    "office1.pcd": {
        "up": [-0.0734, -0.9973, 0.0088],  # floor plane 1.34 m below the camera
        "objects": [
            {"group": "tables", "label": "desk with a lamp, left (top at 0.72 m, 0.66 x 1.1 m seen)",
             "centre": [-1.43, 0.80, 3.00], "radius": 0.35},
            {"group": "chairs", "label": "dark office chair with a red seat, middle (its base is below the frame)",
             "centre": [-0.68, 0.75, 2.42], "radius": 0.25},
        ],
        "ignore": [
            {"label": "white box with a green top beside the desk, 0.5-0.86 m high (bin? printer? a chair back?)",
             "centre": [-0.98, 0.75, 2.06], "radius": 0.25},
        ],
        "notes": "the tall white cabinet / wall panel at the right (x 0.6-1.3) and the back wall "
                 "(z 5) are not furniture of the project's groups",
    },
    "region_growing_rgb_tutorial.pcd": {
        "up": [0.0655, -0.8439, -0.5326],  # floor plane 0.80 m below the camera, looked at from above
        "objects": [
            {"group": "chairs", "label": "office chair (five-star base, red seat; the back is above the frame)",
             "centre": [-0.27, -0.40, 1.78], "radius": 0.25},
        ],
        "ignore": [
            {"label": "desk-like thing cut by the left edge: a vertical panel to 0.55 m and a dark surface "
                      "at 0.16-0.34 m (not a table top height)",
             "centre": [-0.77, -0.60, 1.90], "radius": 0.55},
        ],
        "notes": "nothing in the frame is higher than 0.55 m above the floor (the camera at 0.8 m looks "
                 "down); the green bottles are clutter",
    },
    "table_scene_lms400_downsampled.pcd": {
        "up": [0.0083, 0.8763, 0.4817],  # floor plane (laser frame)
        "objects": [
            {"group": "tables", "label": "table, top 1.2 x 0.8 m at 0.71 m, objects on it",
             "centre": [-0.16, -0.08, -1.56], "radius": 0.25},
            {"group": "chairs", "label": "chair at the right end of the table, partly seen (seat at 0.45 m, "
                                         "back to 0.85 m)",
             "centre": [0.74, -0.15, -1.68], "radius": 0.25},
        ],
        "ignore": [],
        "notes": "the chair is at the edge of the scan, turned about 30 degrees",
    },
    "table_scene_mug_stereo_textured.pcd": {
        "up": [0.0150, -0.8385, -0.5437],  # the table top's normal; no floor in view
        "objects": [
            {"group": "tables", "label": "table top with a mug, 0.47 x 0.35 m seen, no legs and no floor in view",
             "centre": [0.065, 0.062, 0.874], "radius": 0.40},
        ],
        "ignore": [
            {"label": "dark slatted thing far left behind the table (z 1.9-2.4)",
             "centre": [-0.30, -0.31, 2.07], "radius": 0.35},
        ],
        "notes": "the far textured panel (z 1.9-2.5) is a vertical surface (a wall or a cabinet front)",
    },
}

#: The phone-LiDAR scan's annotated chair (gt.json), y up.
SCAN_FILE = "scans/laanlabs_chair_scan.obj"


# ---------------------------------------------------------------- data
def have_realdev() -> bool:
    return os.path.isfile(os.path.join(REALDEV, "gt.json"))


def load_gt() -> dict:
    """{file base name: gt.json entry} for the meshes, and "scan" for the real scan."""
    with open(os.path.join(REALDEV, "gt.json"), encoding="utf-8") as fh:
        entries = json.load(fh)
    out = {}
    for e in entries:
        out["scan" if e["kind"] != "mesh" else os.path.basename(e["file"])] = e
    return out


def stratum(entry: dict) -> str:
    """armchairs / chairs / tables / sofas."""
    if entry["group"] == "chairs" and is_armchair(entry):
        return "armchairs"
    return entry["group"]


def is_armchair(entry: dict) -> bool:
    return entry.get("group") == "chairs" and "arm" in str(entry.get("subtype", "")).lower()


def split_realdev(gt: dict) -> dict:
    """The split rule (see the module docstring) applied to gt.json -> {"tuning": [...], "reporting": [...]}."""
    by = {}
    for name, e in gt.items():
        if name != "scan":
            by.setdefault(stratum(e), []).append(name)
    out = {"tuning": [], "reporting": []}
    for s in sorted(by):
        names = sorted(by[s], key=lambda n: hashlib.sha256(n.encode()).hexdigest())
        out["tuning"] += names[0::2]
        out["reporting"] += names[1::2]
    return {k: sorted(v) for k, v in out.items()}


def case_rng(*key) -> np.random.Generator:
    h = int.from_bytes(hashlib.sha256("/".join(map(str, key)).encode()).digest()[:8], "little")
    return np.random.default_rng([SEED, h])


#: Rotation taking each axis to +z (proper rotations).
UP_ROTATIONS = {
    "z": np.eye(3),
    "y": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
    "x": np.array([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]]),
}


def load_mesh(path: str) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(path)
    V, F = np.asarray(m.vertices, np.float64), np.asarray(m.triangles, np.int64)
    if len(V) == 0 or len(F) == 0:
        raise ScanToCADError(f"{path}: no triangles")
    return V, F


def upright(V: np.ndarray, up: str, yaw_deg: float = 0.0) -> np.ndarray:
    """Turn `up` to +z, then by yaw about z; the footprint's box centred on the origin and
    the lowest point at z = 0."""
    R = UP_ROTATIONS[up.lstrip("+").lower()]
    a = math.radians(yaw_deg)
    Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    W = V @ (Rz @ R).T
    lo, hi = W.min(axis=0), W.max(axis=0)
    return W - np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), lo[2]])


def quad(a, b, c, d) -> tuple[np.ndarray, np.ndarray]:
    return np.array([a, b, c, d], np.float64), np.array([[0, 1, 2], [0, 2, 3]], np.int64)


def box_mesh(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    m = o3d.geometry.TriangleMesh.create_box(*(hi - lo))
    m.translate(lo)
    return np.asarray(m.vertices, np.float64), np.asarray(m.triangles, np.int64)


def cylinder_mesh(centre, radius, height, open_top=True) -> tuple[np.ndarray, np.ndarray]:
    """A bin: a cylinder wall (and a bottom), open at the top."""
    n = 32
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([np.cos(a) * radius, np.sin(a) * radius], 1)
    V = np.concatenate([np.c_[ring, np.zeros(n)], np.c_[ring, np.full(n, height)], [[0, 0, 0]]])
    V[:, :2] += np.asarray(centre, np.float64)[:2]
    F = []
    for i in range(n):
        j = (i + 1) % n
        F += [[i, j, n + j], [i, n + j, n + i], [2 * n, j, i]]
    return V, np.array(F, np.int64)


def merge(parts) -> tuple[np.ndarray, np.ndarray]:
    Vs, Fs, off = [], [], 0
    for V, F in parts:
        Vs.append(V)
        Fs.append(F + off)
        off += len(V)
    return np.concatenate(Vs), np.concatenate(Fs)


def room_shell(half: float, centre=(0.0, 0.0), walls: bool = True, wall_h: float = 2.5):
    """A square floor at z = 0 (side 2 half) and two walls (at +x and +y)."""
    cx, cy = centre
    x0, x1, y0, y1 = cx - half, cx + half, cy - half, cy + half
    parts = [quad([x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0])]
    if walls:
        parts.append(quad([x1, y0, 0], [x1, y1, 0], [x1, y1, wall_h], [x1, y0, wall_h]))
        parts.append(quad([x0, y1, 0], [x1, y1, 0], [x1, y1, wall_h], [x0, y1, wall_h]))
    return parts


def shelf_mesh(origin, width=0.8, depth=0.32, height=1.6, boards=(0.02, 0.4, 0.8, 1.2, 1.58)):
    """A shelf-like frame: two side panels, boards, a back panel."""
    ox, oy = origin
    t = 0.02
    parts = [box_mesh([ox, oy, 0], [ox + t, oy + depth, height]),
             box_mesh([ox + width - t, oy, 0], [ox + width, oy + depth, height]),
             box_mesh([ox, oy + depth - t, 0], [ox + width, oy + depth, height])]
    for z in boards:
        parts.append(box_mesh([ox, oy, z - t / 2], [ox + width, oy + depth, z + t / 2]))
    return merge(parts)


# ---------------------------------------------------------------- scanning
def footprint_radius(V: np.ndarray) -> float:
    lo, hi = V.min(axis=0), V.max(axis=0)
    return 0.5 * float(np.hypot(hi[0] - lo[0], hi[1] - lo[1]))


def scan_scene(V, F, mode: str, rng: np.random.Generator, target, reach: float, bounds, quick: bool = False):
    """Points of the scene (V, F) seen in `mode`; sensors at `reach`..reach + 0.9 m from
    target (horizontally), looking at it."""
    kin = KINECT_POINTS // (2 if quick else 1)
    dist = (reach, reach + 0.9)
    if mode in ("kinect1", "kinect3"):
        poses = scanner.random_sensor_poses(rng, target, n=1 if mode == "kinect1" else 3, distance=dist,
                                            height=(1.0, 1.8))
        pts, _ = scanner.scan_mesh(V, F, poses, "kinect", rng, max_points=kin * len(poses))
    elif mode == "laser":
        poses = scanner.random_sensor_poses(rng, target, n=1, distance=dist, height=(1.2, 1.7), look_offset=0.0)
        pts, _ = scanner.scan_mesh(V, F, poses, "laser", rng,
                                   max_points=LASER_POINTS // (2 if quick else 1))
    elif mode == "fused":
        n = FUSED_VIEWS // (2 if quick else 1)
        poses = scanner.random_sensor_poses(rng, target, n=n, distance=dist, height=(0.8, 1.9))
        pts, _ = scanner.fused_scan(V, F, poses, "kinect", rng, voxel=FUSED_VOXEL, bounds=bounds)
    else:
        raise ScanToCADError(f"unknown mode {mode!r}; choose from {', '.join(MODES)}")
    return pts


def mesh_case(name: str, entry: dict, mode: str, quick: bool = False):
    """(points, truth list, info) of one realdev mesh, upright on a floor, in `mode`."""
    rng = case_rng(name, mode)
    V, F = load_mesh(os.path.join(REALDEV, "meshes", name))
    yaw = float(case_rng(name, "yaw").uniform(0, 360))
    V = upright(V, entry["up"], yaw)
    r = footprint_radius(V)
    top = float(V[:, 2].max())
    reach = max(1.4, r + 0.9)
    scene = merge([(V, F)] + room_shell(reach + 1.1))
    bounds = (np.array([-r - 0.6, -r - 0.6, -0.1]), np.array([r + 0.6, r + 0.6, top + 0.2]))
    pts = scan_scene(*scene, mode, rng, np.array([0.0, 0.0, 0.5 * top]), reach, bounds, quick)
    truth = [make_truth(name, entry, np.array([0.0, 0.0, 0.5 * top]), r)]
    return pts, truth, {"yaw_deg": round(yaw, 1), "height_m": round(top, 3)}


def make_truth(name, entry, centre, r) -> dict:
    group = entry["group"]
    return {"name": name, "group": group, "subtype": entry.get("subtype", ""),
            "armchair": is_armchair(entry), "centre": np.asarray(centre, np.float64).tolist(),
            "radius": max(RADIUS, r) if group == "sofas" else RADIUS, "up": [0.0, 0.0, 1.0]}


def room_case(index: int, names: list[str], gt: dict, quick: bool = False):
    """ROOM_PIECES meshes placed apart on a 7 x 7 m floor with two walls and two clutter
    boxes, scanned with three Kinect views."""
    rng = case_rng("room", index, *names)
    parts, truths, placed = [], [], []
    for name in names:
        V, F = load_mesh(os.path.join(REALDEV, "meshes", name))
        V = upright(V, gt[name]["up"], float(rng.uniform(0, 360)))
        r = footprint_radius(V)
        for _ in range(200):
            p = rng.uniform(-1.5, 1.5, 2)
            if all(np.linalg.norm(p - q) > r + rq + 0.35 for q, rq in placed):
                break
        placed.append((p, r))
        V = V + np.array([p[0], p[1], 0.0])
        parts.append((V, F))
        truths.append(make_truth(name, gt[name], [p[0], p[1], 0.5 * V[:, 2].max()], r))
    for _ in range(2):
        s = rng.uniform([0.25, 0.25, 0.2], [0.5, 0.5, 0.6])
        for _ in range(200):
            p = rng.uniform(-2.0, 2.0, 2)
            if all(np.linalg.norm(p - q) > 0.5 * np.hypot(s[0], s[1]) + rq + 0.3 for q, rq in placed):
                break
        placed.append((p, 0.5 * float(np.hypot(s[0], s[1]))))
        parts.append(box_mesh([p[0] - s[0] / 2, p[1] - s[1] / 2, 0], [p[0] + s[0] / 2, p[1] + s[1] / 2, s[2]]))
    V, F = merge(parts + room_shell(3.2))
    bounds = (np.array([-2.6, -2.6, -0.1]), np.array([2.6, 2.6, 2.0]))
    pts = scan_scene(V, F, "kinect3", rng, np.array([0.0, 0.0, 0.4]), 2.3, bounds, quick)
    return pts, truths, {"pieces": names}


def clutter_case(mode: str, quick: bool = False):
    """Boxes, a bin and a shelf on a floor with two walls: nothing here is a chair or a table."""
    rng = case_rng("clutter", mode)
    parts = [box_mesh([-0.9, -0.6, 0], [-0.5, -0.2, 0.35]),      # a moving box
             box_mesh([0.4, 0.5, 0], [0.9, 0.8, 0.45]),          # a low crate
             box_mesh([0.5, -0.9, 0], [0.7, -0.7, 0.25]),        # a small box
             cylinder_mesh([-0.2, 0.6], 0.17, 0.45),             # a bin
             shelf_mesh((-1.4, 0.9))]                            # a shelf against the +y side
    V, F = merge(parts + room_shell(2.6))
    bounds = (np.array([-1.7, -1.3, -0.1]), np.array([1.2, 1.5, 1.8]))
    return scan_scene(V, F, mode, rng, np.array([0.0, 0.0, 0.4]), 1.6, bounds, quick), [], {}


def scan_case():
    """The phone-LiDAR mesh's vertices and its annotated chair (y up)."""
    gt = load_gt()["scan"]
    V, _F = load_mesh(os.path.join(REALDEV, SCAN_FILE))
    o = gt["objects"][0]
    truth = [{"name": "laanlabs_chair_scan", "group": o["group"], "subtype": o["label"], "armchair": True,
              "centre": o["centre"], "radius": RADIUS, "up": [0.0, 1.0, 0.0]}]
    return V, truth, {"up_axis": "+y"}


def realdata_case(name: str):
    from scan_to_cad.addon.io_scan import read_scan

    t = REALDATA_TRUTH[name]
    scan = read_scan(os.path.join(REALDATA, name))
    up = np.asarray(t["up"], np.float64)
    up /= np.linalg.norm(up)
    truth = [{"name": f"{name}:{i}", "group": o["group"], "subtype": o["label"], "armchair": False,
              "centre": o["centre"], "radius": o["radius"], "up": up.tolist()} for i, o in enumerate(t["objects"])]
    ignore = [{"centre": z["centre"], "radius": z["radius"], "label": z["label"], "up": up.tolist()}
              for z in t["ignore"]]
    return scan.points, truth, ignore


# ---------------------------------------------------------------- scoring
def horizontal(v: np.ndarray, up: np.ndarray) -> float:
    v = np.asarray(v, np.float64)
    return float(np.linalg.norm(v - (v @ up) * up))


def group_of(cls: str | None, registry) -> str | None:
    if not cls:
        return None
    try:
        return registry.get(cls).group
    except Exception:  # noqa: BLE001 - an unknown class name: no group
        return None


def score(res, truths: list[dict], registry, ignore: list[dict] = ()) -> dict:
    """Score one result against its truths (see the module docstring).

    res: a ReconstructResult (or anything with .objects (class_name, group, position) and
    .unidentified (center, reason, best_class, best_confidence, fit_share, n_points, size))."""
    from scipy.optimize import linear_sum_assignment

    objs = list(res.objects)
    pieces = [t for t in truths if t["group"] != "sofas"]
    sofas = [t for t in truths if t["group"] == "sofas"]
    pos = [np.asarray(o.position, np.float64) for o in objs]
    status = {t["name"]: {"status": "miss", "group": t["group"], "armchair": t["armchair"],
                          "subtype": t.get("subtype", "")} for t in truths}
    used = set()
    if objs and pieces:
        D = np.full((len(objs), len(pieces)), 1e6)
        for i, p in enumerate(pos):
            for j, t in enumerate(pieces):
                up = np.asarray(t["up"], np.float64)
                d = horizontal(p - np.asarray(t["centre"]), up)
                if d < t["radius"]:
                    D[i, j] = d + (0.0 if objs[i].group == t["group"] else 100.0)
        r, c = linear_sum_assignment(D)
        for i, j in zip(r, c):
            if D[i, j] < 1e5:
                t = pieces[j]
                used.add(int(i))
                st = status[t["name"]]
                st.update(status="hit" if objs[i].group == t["group"] else "wrong group",
                          fitted=objs[i].class_name, dist_cm=round(100 * (D[i, j] % 100.0), 1),
                          fit=getattr(objs[i], "fit", "close"))
    for t in sofas:
        up = np.asarray(t["up"], np.float64)
        on = [i for i, p in enumerate(pos) if horizontal(p - np.asarray(t["centre"]), up) < t["radius"]]
        used.update(on)
        groups = [objs[i].group for i in on]
        st = status[t["name"]]
        st["fitted"] = [objs[i].class_name for i in on]
        st["status"] = "wrong: table" if "tables" in groups else ("approximate chair" if groups else "nothing")
    false_fits, ignored = [], []
    for i, o in enumerate(objs):
        if i in used:
            continue
        zone = next((z for z in ignore if horizontal(pos[i] - np.asarray(z["centre"]),
                                                    np.asarray(z["up"], np.float64)) < z["radius"]), None)
        entry = {"class": o.class_name, "group": o.group, "position": np.round(pos[i], 2).tolist(),
                 "fit": getattr(o, "fit", "close")}
        (ignored if zone is not None else false_fits).append(entry)
    # why each missed (or wrongly named) piece was not fitted
    for t in pieces:
        st = status[t["name"]]
        if st["status"] == "hit":
            continue
        st["why"] = {"kind": "wrong group", "fitted": st.get("fitted")} if st["status"] == "wrong group" \
            else miss_reason(res, t, registry, pos, objs)
    return {"truth": status, "false_fits": false_fits, "ignored": ignored,
            "n_objects": len(objs), "n_unidentified": len(list(res.unidentified))}


def miss_reason(res, t: dict, registry, pos, objs) -> dict:
    up = np.asarray(t["up"], np.float64)
    c = np.asarray(t["centre"], np.float64)
    st_group = t["group"]
    same = [(horizontal(p - c, up), o.class_name) for p, o in zip(pos, objs) if o.group == st_group]
    near_fit = min(same) if same else None
    clusters = []
    for u in res.unidentified:
        d = horizontal(np.asarray(u.center, np.float64) - c, up)
        if d < t["radius"] + 0.25:
            clusters.append((d, u))
    clusters.sort(key=lambda x: x[0])
    out = {}
    if clusters:
        d, u = clusters[0]
        g = group_of(u.best_class, registry)
        share = getattr(u, "fit_share", float("nan"))
        out.update(kind=u.reason or "unidentified", best_guess=u.best_class,
                   guess_group_right=g == st_group, confidence=round(float(u.best_confidence), 2),
                   fit_share=None if not math.isfinite(share) else round(float(share), 2),
                   n_points=int(u.n_points), size=[round(float(v), 2) for v in np.asarray(u.size)],
                   dist_cm=round(100 * d, 1), n_clusters_near=len(clusters))
        p_furniture = float(getattr(u, "furniture_probability", float("nan")))
        if math.isfinite(p_furniture):  # the gate's answer where it was asked
            out["p_furniture"] = round(p_furniture, 3)
    elif near_fit is not None and near_fit[0] < 1.0:
        out.update(kind="fitted off-centre", fitted=near_fit[1], dist_cm=round(100 * near_fit[0], 1))
    else:
        out.update(kind="never clustered", dropped=dict(getattr(res, "dropped", {}) or {}))
    if near_fit is not None and near_fit[0] < 1.0 and "fitted" not in out:
        out["nearest_same_group_fit_cm"] = round(100 * near_fit[0], 1)
    return out


# ---------------------------------------------------------------- running
@dataclass
class Runner:
    ev: object
    models: dict
    registry: object
    settings: ReconstructSettings
    quick: bool = False
    cases: list = field(default_factory=list)

    def run(self, kind: str, name: str, half: str, mode: str, points, truths, info=None, ignore=(),
            settings=None, scan_s: float = 0.0) -> dict:
        row = {"kind": kind, "name": name, "half": half, "mode": mode, "info": info or {},
               "points": int(len(points)), "scan_s": round(scan_s, 2)}
        try:
            res = reconstruct(np.asarray(points, np.float64), self.models, self.ev, settings or self.settings,
                              registry=self.registry)
            row.update(score(res, truths, self.registry, ignore))
            row["time_s"] = round(res.timings["total"], 2)
            row["floor_found"] = bool(res.floor_found)
            row["objects"] = [{"class": o.class_name, "group": o.group, "position": np.round(o.position, 2).tolist(),
                               "fitness": round(float(o.fitness), 3), "fit": getattr(o, "fit", "close")}
                              for o in res.objects]
            row["messages"] = list(res.messages)
        except ScanToCADError as exc:
            row.update(error=str(exc), truth={t["name"]: {"status": "miss", "group": t["group"],
                                                          "armchair": t["armchair"], "why": {"kind": "error"}}
                                              for t in truths}, false_fits=[])
        self.cases.append(row)
        log("  " + one_line(row))
        return row


def one_line(row: dict) -> str:
    bits = []
    for name, st in row.get("truth", {}).items():
        why = st.get("why") or {}
        extra = ""
        if why:
            extra = f" [{why.get('kind')}" + (f", guess {why.get('best_guess')}" if why.get("best_guess") else "") \
                + (f", {why['fit_share']:.0%} within 5 cm" if why.get("fit_share") is not None else "") + "]"
        bits.append(f"{name.split(':')[-1]} {st['status']}" + (f" ({st.get('fitted')})" if st.get("fitted") else "") + extra)
    ff = row.get("false_fits", [])
    return (f"{row['kind']:8s} {row['mode']:8s} {row['name'][:34]:34s} {row['points']:>7d} pts "
            f"{row.get('time_s', float('nan')):5.1f} s | " + "; ".join(bits)
            + (f" | false fits: {', '.join(f['class'] for f in ff)}" if ff else "")
            + (f" | ERROR {row['error']}" if "error" in row else ""))


def timed(fn, *a, **kw):
    t0 = time.perf_counter()
    out = fn(*a, **kw)
    return out, time.perf_counter() - t0


# ---------------------------------------------------------------- summary
def tally(rows, pred) -> tuple[int, int]:
    n = k = 0
    for r in rows:
        for st in r.get("truth", {}).values():
            if pred(st):
                n += 1
                k += st["status"] == "hit"
    return k, n


def summarise(cases: list[dict]) -> dict:
    out = {}
    for key in sorted({(c["half"], c["kind"], c["mode"]) for c in cases}):
        rows = [c for c in cases if (c["half"], c["kind"], c["mode"]) == key]
        s = {"cases": len(rows)}
        s["hits"], s["total"] = tally(rows, lambda st: st["group"] != "sofas")
        s["approximate_hits"] = sum(st["status"] == "hit" and st.get("fit") == "approximate"
                                    for r in rows for st in r.get("truth", {}).values())
        s["armchairs"] = tally(rows, lambda st: st["armchair"])
        s["chairs_no_arms"] = tally(rows, lambda st: st["group"] == "chairs" and not st["armchair"])
        s["tables"] = tally(rows, lambda st: st["group"] == "tables")
        sofa = [st for r in rows for st in r.get("truth", {}).values() if st["group"] == "sofas"]
        s["sofas_ok"] = sum(not st["status"].startswith("wrong") for st in sofa)
        s["sofas"] = len(sofa)
        s["sofa_outcomes"] = [st["status"] for st in sofa]
        s["false_fits"] = sum(len(r.get("false_fits", [])) for r in rows)
        s["wrong_group"] = sum(st["status"] == "wrong group" for r in rows for st in r.get("truth", {}).values())
        why = {}
        for r in rows:
            for st in r.get("truth", {}).values():
                if st["status"] != "hit" and st["group"] != "sofas":
                    k = "wrong group" if st["status"] == "wrong group" else (st.get("why") or {}).get("kind", "?")
                    why[k] = why.get(k, 0) + 1
        s["miss_reasons"] = why
        s["time_s"] = round(sum(r.get("time_s", 0.0) for r in rows), 1)
        out["/".join(key)] = s
    return out


def frac(k_n) -> str:
    k, n = k_n
    return f"{k}/{n}" if n else "-"


def cell(st: dict) -> str:
    """One truth's outcome in a few words."""
    if st["status"] == "hit":
        return f"hit {st.get('fitted', '')}" + (" (approximate)" if st.get("fit") == "approximate" else "")
    if st["group"] == "sofas":
        return st["status"] + (f" ({', '.join(st.get('fitted') or [])})" if st.get("fitted") else "")
    why = st.get("why") or {}
    if st["status"] == "wrong group":
        return f"**wrong group** {st.get('fitted', '')}"
    kind = why.get("kind", "miss")
    bits = [kind]
    if why.get("best_guess"):
        bits.append(why["best_guess"])
    if why.get("fit_share") is not None:
        bits.append(f"{why['fit_share']:.0%}")
    return " ".join(bits)


def markdown(summary: dict, cases: list[dict], header: dict) -> str:
    L = ["## Real-world benchmark (tools/bench_real.py, issue 27)", "",
         f"`{header['cmd']}` — run {header['started']} UTC ({header.get('code', '?')}) on {header['machine']}; {header['load_before']} at "
         f"the start, {header['load_after']} at the end; {header['minutes']:.1f} min. Models: {header['models']}. "
         f"Settings: ReconstructSettings defaults{header['overrides']}.", "",
         "Meshes of ../shared/realdev (human-modelled, not the project's templates), upright on a floor with two "
         "walls, scanned with the project's sensors: `kinect1` one Kinect frame, `kinect3` three, `laser` one "
         f"terrestrial laser position, `fused` {FUSED_VIEWS} Kinect depth frames (disparity steps) fused in a TSDF "
         f"volume ({FUSED_VOXEL * 100:.1f} cm voxels), the mesh's vertices as the cloud. Kinect views cast "
         f"{KINECT_POINTS // 1000}k rays each (a uniform subset of 640 x 480), the laser {LASER_POINTS // 1000}k. "
         f"A hit: a fitted object of the right group within {RADIUS * 100:.0f} cm (horizontally) of the piece's "
         "centre; a sofa is right when it gets an approximate chair or nothing. Split: tuning half "
         f"{len(SPLIT['tuning'])} meshes, reporting half {len(SPLIT['reporting'])} (tools/bench_real.SPLIT); "
         "only the tuning half may guide a change.", "",
         "| half | case | mode | hits | armchairs | chairs w/o arms | tables | sofas ok | wrong group | false fits | miss reasons |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
    for key, s in summary.items():
        half, kind, mode = key.split("/")
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(s["miss_reasons"].items(), key=lambda kv: -kv[1])) or "-"
        approx = f" ({s['approximate_hits']} approximate)" if s.get("approximate_hits") else ""
        L.append(f"| {half} | {kind} | {mode} | {frac((s['hits'], s['total']))}{approx} | {frac(s['armchairs'])} | "
                 f"{frac(s['chairs_no_arms'])} | {frac(s['tables'])} | "
                 f"{(str(s['sofas_ok']) + '/' + str(s['sofas'])) if s['sofas'] else '-'} | {s['wrong_group']} | "
                 f"{s['false_fits']} | {reasons} |")
    for half in ("tuning", "reporting"):
        rows = [c for c in cases if c["kind"] == "mesh" and c["half"] == half]
        if not rows:
            continue
        modes = [m for m in MODES if any(c["mode"] == m for c in rows)]
        L += ["", f"Per mesh, {half} half (hit: the class fitted; otherwise why, the best guess and its share of "
                  "points within 5 cm):", "",
              "| mesh | subtype | " + " | ".join(modes) + " |", "|---|---|" + "---|" * len(modes)]
        for name in sorted({c["name"] for c in rows}):
            cells, sub = [], ""
            for m in modes:
                c = next((c for c in rows if c["name"] == name and c["mode"] == m), None)
                st = next(iter((c or {}).get("truth", {}).values()), None)
                if st is None:
                    cells.append("-")
                    continue
                sub = st.get("subtype", "")
                cells.append(cell(st) + (f" +{len(c['false_fits'])} false" if c.get("false_fits") else ""))
            L.append(f"| {name[:-4]} | {sub} | " + " | ".join(cells) + " |")
    rooms = [c for c in cases if c["kind"] == "room"]
    if rooms:
        L += ["", f"Rooms ({ROOM_PIECES} meshes of the half, two clutter boxes, floor and two walls, kinect3):", ""]
        for c in rooms:
            L.append(f"- {c['half']} {c['name']}: " + "; ".join(f"{n[:-4]} {cell(st)}" for n, st in c.get("truth", {}).items())
                     + f"; false fits: {', '.join(f['class'] for f in c.get('false_fits', [])) or 'none'}.")
    clutter = [c for c in cases if c["kind"] == "clutter"]
    if clutter:
        L += ["", "Clutter only (three boxes, a bin, a shelf; target: nothing fitted): " + "; ".join(
            f"{c['mode']} {', '.join(f['class'] for f in c.get('false_fits', [])) or 'nothing fitted'}" for c in clutter)
            + "."]
    real = [c for c in cases if c["kind"] == "realdata"]
    if real:
        L += ["", "Real frames (../shared/realdata; hand ground truth in tools/bench_real.REALDATA_TRUTH):", ""]
        for c in real:
            bits = [f"{st['subtype'].split(',')[0].split('(')[0].strip()}: {cell(st)}"
                    for st in c.get("truth", {}).values()]
            ff = ", ".join(f"{f['class']}" for f in c.get("false_fits", [])) or "none"
            L.append(f"- `{c['name']}` ({c['points']:,} points, {c.get('time_s', float('nan')):.1f} s): "
                     + "; ".join(bits) + f". False fits: {ff}."
                     + (f" In ignore zones: {', '.join(f['class'] for f in c['ignored'])}." if c.get("ignored") else "")
                     + (f" Error: {c['error']}" if "error" in c else ""))
    scan = [c for c in cases if c["kind"] == "scan"]
    for c in scan:
        st = next(iter(c.get("truth", {}).values()), {})
        L += ["", f"Phone-LiDAR scan `{SCAN_FILE}` (mesh vertices, up_axis +y, {c['points']:,} points): "
                  f"armchair: {cell(st) if st else '-'}"
              + f"; false fits: {', '.join(f['class'] for f in c.get('false_fits', [])) or 'none'}."]
    L += ["", "Targets (issue 27): >= 95% hits per mode on the reporting half, armchairs included; sofas never "
              "a table; no fit on clutter; every realdata chair and table fitted, nothing elsewhere."]
    return "\n".join(L)


def write_markdown(md: str, path: str = RESULTS_MD) -> None:
    """The summary table (md up to its per-mesh tables) replaces the text between MARK_START
    and MARK_END of results.md (appended if missing; nothing else there is touched), and the
    whole of md, the per-mesh, per-room and per-frame detail included, is DETAIL_MD. Both
    written to a temporary file and renamed into place."""
    cut = md.find("\nPer mesh, ")
    summary = md if cut < 0 else md[:cut].rstrip() + (
        f"\n\nPer mesh, per room and per frame: [{os.path.basename(DETAIL_MD)}]({os.path.basename(DETAIL_MD)}).")
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except FileNotFoundError:
        text = ""
    block = f"{MARK_START}\n{summary.rstrip()}\n{MARK_END}"
    i, j = text.find(MARK_START), text.find(MARK_END)
    if i >= 0 and j > i:
        text = text[:i] + block + text[j + len(MARK_END):]
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    for target, body in ((os.path.join(os.path.dirname(path), os.path.basename(DETAIL_MD)),
                          "# Real-world benchmark, in detail\n\n" + md.rstrip() + "\n"), (path, text)):
        with open(target + ".tmp", "w", encoding="utf-8") as fh:
            fh.write(body)
        os.replace(target + ".tmp", target)


# ---------------------------------------------------------------- main
def code_state() -> str:
    """HEAD and the tracked files changed in the working tree (others work in it too)."""
    import subprocess

    try:
        head = subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", ROOT, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.split("\n")
        dirty = [ln[3:] for ln in dirty if ln.strip()]
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"HEAD {head}" + (f" with uncommitted changes in {', '.join(dirty)}" if dirty else "")


def parse_settings(items, ap) -> tuple[ReconstructSettings, dict]:
    settings = ReconstructSettings()
    overrides = {}
    if items:
        from scan_to_cad.operators import jobs  # the CLI's --setting parsing and type checks

        try:
            overrides = jobs.setting_items(items)
            jobs.override_settings(settings, overrides)
            settings.validate()
        except ScanToCADError as exc:
            ap.error(str(exc))
    return settings, overrides


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--half", choices=("tuning", "reporting", "all"), default="tuning")
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--parts", default=",".join(PARTS))
    ap.add_argument("--only", default="", help="comma list of mesh file names (debugging)")
    ap.add_argument("--quick", action="store_true", help="half the rays / views (say so when reporting)")
    ap.add_argument("--setting", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--json", metavar="OUT")
    ap.add_argument("--markdown", action="store_true", help="replace the bench_real section of docs/results.md")
    ap.add_argument("--furniture-model")
    ap.add_argument("--robot-model")
    args = ap.parse_args(argv)
    modes = [m for m in args.modes.split(",") if m]
    parts = [p for p in args.parts.split(",") if p]
    for m in modes:
        if m not in MODES:
            ap.error(f"unknown mode {m}")
    for p in parts:
        if p not in PARTS:
            ap.error(f"unknown part {p}")
    if not have_realdev():
        log(f"bench_real: {REALDEV} is absent (a fresh clone has no ../shared): nothing to measure.")
        return 0
    settings, overrides = parse_settings(args.setting, ap)
    gt = load_gt()
    if split_realdev(gt) != {k: sorted(v) for k, v in SPLIT.items()}:
        log("WARNING: gt.json no longer gives the recorded SPLIT (files added or renamed?): SPLIT is used as recorded")
    started = time.strftime("%Y-%m-%d %H:%M", time.gmtime())
    code = code_state()
    t_start = time.perf_counter()
    load_before = cpu_load()
    cmd = "python tools/bench_real.py " + " ".join(argv if argv is not None else sys.argv[1:])
    log(f"bench_real: {started} UTC, {code}, {machine_info()}, {load_before}")
    for h in ("tuning", "reporting"):
        log(f"split {h} ({len(SPLIT[h])}): {', '.join(SPLIT[h])}")
    registry = load_registry()
    models, paths, notes = load_models(args, registry)
    for n in notes:
        log("note:", n)
    halves = ["tuning", "reporting"] if args.half == "all" else [args.half]
    only = [s for s in args.only.split(",") if s]
    from scan_to_cad.operators.templates import Evaluator

    with Evaluator(registry) as ev:
        run = Runner(ev, models, registry, settings, args.quick)
        for half in halves:
            names = [n for n in SPLIT[half] if not only or n in only]
            if "meshes" in parts:
                for mode in modes:
                    log(f"[{half}] meshes, {mode}")
                    for name in names:
                        (pts, truth, info), dt = timed(mesh_case, name, gt[name], mode, args.quick)
                        run.run("mesh", name, half, mode, pts, truth, info, scan_s=dt)
            if "rooms" in parts:
                log(f"[{half}] rooms, kinect3")
                pieces = [n for n in SPLIT[half] if gt[n]["group"] != "sofas"]
                chairs = [n for n in pieces if gt[n]["group"] == "chairs"]
                tables = [n for n in pieces if gt[n]["group"] == "tables"]
                for k in range(N_ROOMS):
                    sel = [chairs[(2 * k) % len(chairs)], chairs[(2 * k + 1) % len(chairs)], tables[k % len(tables)]]
                    (pts, truth, info), dt = timed(room_case, k, sel[:ROOM_PIECES], gt, args.quick)
                    run.run("room", f"room{k}", half, "kinect3", pts, truth, info, scan_s=dt)
        if "clutter" in parts:
            log("clutter only")
            for mode in modes:
                (pts, truth, info), dt = timed(clutter_case, mode, args.quick)
                run.run("clutter", "clutter", "-", mode, pts, truth, info, scan_s=dt)
        if "scan" in parts:
            log("phone-LiDAR scan")
            (pts, truth, info), dt = timed(scan_case)
            s = copy.deepcopy(settings)
            if "up_axis" not in overrides:
                s.up_axis = "+y"
            run.run("scan", "laanlabs_chair_scan", "-", "phone", pts, truth, info, settings=s, scan_s=dt)
        if "realdata" in parts:
            if os.path.isdir(REALDATA):
                log("realdata")
                for name in REALDATA_TRUTH:
                    (pts, truth, ignore), dt = timed(realdata_case, name)
                    run.run("realdata", name, "-", "real", pts, truth, ignore=ignore, scan_s=dt)
            else:
                log(f"{REALDATA} is absent: realdata skipped")
    summary = summarise(run.cases)
    header = {"cmd": cmd, "started": started, "code": code, "machine": machine_info(), "load_before": load_before,
              "load_after": cpu_load(), "minutes": (time.perf_counter() - t_start) / 60.0,
              "models": ", ".join(f"{k} `{os.path.relpath(os.path.realpath(v), ROOT) if v else '-'}`" for k, v in paths.items()),
              "overrides": (" with " + ", ".join(f"{k}={v}" for k, v in overrides.items())) if overrides else ""}
    md = markdown(summary, run.cases, header)
    log("\n" + md)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"header": header, "split": SPLIT, "summary": summary, "cases": run.cases,
                       "realdata_truth": REALDATA_TRUTH}, fh, indent=1, default=str)
        log(f"wrote {args.json}")
    if args.markdown:
        write_markdown(md)
        log("wrote docs/results.md (section bench_real)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
