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
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from . import scanner
from .errors import Cancel, Cancelled, Progress, ScanToCADError
from .registry import Registry, TemplateClass, load_registry

Evaluate = Callable[[str, np.ndarray], tuple[np.ndarray, np.ndarray]]

FORMAT = "scan_to_cad.room/1"
MANIFEST_FORMAT = "scan_to_cad.rooms/1"
ROOM_SEED_MIN = 100000
MARGIN = 0.3            # m, minimum gap between the footprints of any two pieces
WALL_CLEARANCE = 0.12   # m, between a free-standing piece and a wall
WALL_THICKNESS = 0.12
MIN_POINTS = 100_000
MAX_POINTS = 2_000_000
MAX_INSTANCES = 10
MAX_SENSORS = 5
_VIS_SAMPLES = 32       # surface samples per instance used to choose sensor poses
_CANDIDATES = 20        # candidate poses tried per sensor

# Base colours (linear-ish sRGB in 0..1) of the materials furniture and clutter are made of.
MATERIALS = {
    "oak": (0.70, 0.53, 0.34), "walnut": (0.40, 0.26, 0.16), "beech": (0.80, 0.65, 0.46),
    "white": (0.86, 0.86, 0.83), "black": (0.14, 0.14, 0.15), "steel": (0.58, 0.59, 0.61),
    "red": (0.70, 0.14, 0.12), "blue": (0.16, 0.28, 0.55), "green": (0.25, 0.45, 0.28),
    "grey_fabric": (0.42, 0.43, 0.45), "cardboard": (0.62, 0.47, 0.31),
    "robot_orange": (0.93, 0.42, 0.06), "robot_base": (0.22, 0.22, 0.24),
}
_FURNITURE_MATERIALS = ("oak", "walnut", "beech", "white", "black", "steel", "red", "blue",
                        "green", "grey_fabric")
_LEG_MATERIALS = ("steel", "black", "same")
_SIDES = ("south", "east", "north", "west")  # -y, +x, +y, -x


# --------------------------------------------------------------------------- data

@dataclass
class Instance:
    """One template instance in a room (ground truth)."""
    class_name: str
    group: str
    params: np.ndarray              # (k,) float64, raw units, registry order
    position: np.ndarray            # (3,) float64, (x, y, 0): where the template origin is
    yaw_deg: float
    n_points: int = 0               # scan points labelled with this instance

    @property
    def matrix(self) -> np.ndarray:
        """4x4 template -> room transform."""
        return pose_matrix(self.position, self.yaw_deg)

    def transform(self, V) -> np.ndarray:
        """Template-space vertices (n,3) -> room frame."""
        M = self.matrix
        return np.asarray(V, dtype=np.float64) @ M[:3, :3].T + M[:3, 3]


@dataclass
class Room:
    """A scanned synthetic room with per-point instance labels."""
    points: np.ndarray              # (N,3) float32, room frame, z up, floor z = 0
    colors: np.ndarray              # (N,3) uint8
    labels: np.ndarray              # (N,) int32: -1 floor/walls/clutter/outliers, i = instances[i]
    instances: list[Instance]
    sensor_poses: np.ndarray        # (s,4,4) float64 camera-to-world (OpenCV axes)
    seed: int
    info: dict = field(default_factory=dict)  # walls, clutter, room size, settings, classes

    @property
    def classes(self) -> list[str]:
        """The class vocabulary the room's instances were drawn from (registry order)."""
        return list(self.info.get("classes", []))

    @property
    def n_points(self) -> int:
        return int(len(self.points))

    def instance_indices(self, i: int) -> np.ndarray:
        return np.flatnonzero(self.labels == i)


def pose_matrix(position, yaw_deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    M = np.eye(4)
    M[:2, :2] = [[c, -s], [s, c]]
    M[:3, 3] = np.asarray(position, dtype=np.float64)
    return M


# --------------------------------------------------------------------------- geometry helpers

@dataclass
class _Rect:
    """An oriented footprint rectangle on the floor."""
    center: np.ndarray  # (2,)
    half: np.ndarray    # (2,)
    yaw: float          # radians

    @property
    def corners(self) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        R = np.array([[c, -s], [s, c]])
        hx, hy = self.half
        loc = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        return loc @ R.T + self.center

    def to_json(self) -> dict:
        return {"center": [float(v) for v in self.center], "half_size": [float(v) for v in self.half],
                "yaw_deg": float(np.degrees(self.yaw))}


def _seg_point_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distances from points p (n,2) to the segments a->b (m,2) -> (n,m)."""
    ab = b - a
    ap = p[:, None, :] - a[None, :, :]
    t = np.clip(np.einsum("nmk,mk->nm", ap, ab) / np.maximum(np.einsum("mk,mk->m", ab, ab), 1e-12), 0, 1)
    d = ap - t[..., None] * ab[None]
    return np.linalg.norm(d, axis=-1)


def _polys_overlap(A: np.ndarray, B: np.ndarray) -> bool:
    """Separating-axis test of two convex polygons (k,2), (m,2)."""
    for P in (A, B):
        edges = np.roll(P, -1, axis=0) - P
        normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        pa, pb = A @ normals.T, B @ normals.T
        if np.any((pa.max(axis=0) < pb.min(axis=0)) | (pb.max(axis=0) < pa.min(axis=0))):
            return False
    return True


def poly_distance(A: np.ndarray, B: np.ndarray) -> float:
    """Distance between two convex polygons (0 when they overlap)."""
    if _polys_overlap(A, B):
        return 0.0
    d1 = _seg_point_dist(A, B, np.roll(B, -1, axis=0)).min()
    d2 = _seg_point_dist(B, A, np.roll(A, -1, axis=0)).min()
    return float(min(d1, d2))


def _box(center, size, yaw_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A closed box mesh: centre (x, y, z of its centre), size (sx, sy, sz), yaw about Z."""
    sx, sy, sz = (0.5 * float(v) for v in size)
    V = np.array([[-sx, -sy, -sz], [sx, -sy, -sz], [sx, sy, -sz], [-sx, sy, -sz],
                  [-sx, -sy, sz], [sx, -sy, sz], [sx, sy, sz], [-sx, sy, sz]])
    F = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                  [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])
    M = pose_matrix(center, yaw_deg)
    return V @ M[:3, :3].T + M[:3, 3], F


def _rect_of_box(center, size, yaw_deg: float) -> _Rect:
    return _Rect(np.asarray(center[:2], dtype=np.float64), 0.5 * np.asarray(size[:2], dtype=np.float64),
                 float(np.radians(yaw_deg)))


def _footprint(V: np.ndarray, position, yaw_deg: float) -> _Rect:
    """Oriented footprint of a template mesh (template-space xy bounding box, placed)."""
    lo, hi = V[:, :2].min(axis=0), V[:, :2].max(axis=0)
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    mid = 0.5 * (lo + hi)
    center = np.asarray(position[:2], dtype=np.float64) + np.array([c * mid[0] - s * mid[1], s * mid[0] + c * mid[1]])
    return _Rect(center, 0.5 * (hi - lo), float(np.radians(yaw_deg)))


# --------------------------------------------------------------------------- layout

class _Layout:
    """The room being built: extents, walls, footprints, mesh parts."""

    def __init__(self, rng: np.random.Generator, W: float, D: float, H: float, walls: list[str]):
        self.rng, self.W, self.D, self.H = rng, W, D, H
        self.walls = walls
        self.rects: list[tuple[_Rect, str]] = []   # occupied footprints, with what they are
        self.parts: list[dict] = []                # {"V", "F", "label", "kind", "material", ...}
        self.clutter: list[dict] = []
        self.wall_info: list[dict] = []
        self.doors: list[dict] = []

    # -- occupancy
    def inside(self, rect: _Rect, clearance: float = WALL_CLEARANCE) -> bool:
        c = rect.corners
        return bool(np.all(np.abs(c[:, 0]) <= 0.5 * self.W - clearance)
                    and np.all(np.abs(c[:, 1]) <= 0.5 * self.D - clearance))

    def free(self, rect: _Rect, margin: float = MARGIN, ignore: Sequence[int] = ()) -> bool:
        A = rect.corners
        for k, (other, _what) in enumerate(self.rects):
            if k in ignore:
                continue
            # cheap bounding-circle rejection first
            if np.linalg.norm(rect.center - other.center) > np.linalg.norm(rect.half) + np.linalg.norm(other.half) + margin:
                continue
            if poly_distance(A, other.corners) < margin:
                return False
        return True

    def point_clear(self, xy, clearance: float) -> bool:
        """True when xy is at least `clearance` from every occupied footprint."""
        p = np.asarray(xy, dtype=np.float64)
        for other, _what in self.rects:
            c, s = np.cos(other.yaw), np.sin(other.yaw)
            d = p - other.center
            loc = np.abs(np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]]))
            if np.linalg.norm(np.maximum(loc - other.half, 0.0)) < clearance:
                return False
        return True

    def add_part(self, V, F, label: int, kind: str, material, **extra) -> None:
        self.parts.append({"V": np.asarray(V, np.float64), "F": np.asarray(F, np.int64), "label": int(label),
                           "kind": kind, "material": np.asarray(material, np.float64), **extra})

    # -- walls
    def wall_frame(self, side: str):
        """(inner face midpoint (2,), inward normal (2,), tangent (2,), length) of a wall."""
        W, D = self.W, self.D
        return {"south": (np.array([0.0, -D / 2]), np.array([0.0, 1.0]), np.array([1.0, 0.0]), W),
                "north": (np.array([0.0, D / 2]), np.array([0.0, -1.0]), np.array([-1.0, 0.0]), W),
                "east": (np.array([W / 2, 0.0]), np.array([-1.0, 0.0]), np.array([0.0, 1.0]), D),
                "west": (np.array([-W / 2, 0.0]), np.array([1.0, 0.0]), np.array([0.0, -1.0]), D)}[side]


def _yaw_facing(direction) -> float:
    """Yaw (deg) that turns a chair's front (-Y) towards `direction` (2,)."""
    return float(np.degrees(np.arctan2(-direction[0], direction[1])))


def _aligned_yaw(rng: np.random.Generator, p_aligned: float = 0.6, jitter: float = 4.0) -> float:
    if rng.random() < p_aligned:
        return float(rng.choice([0.0, 90.0, 180.0, -90.0]) + rng.normal(0.0, jitter))
    return float(rng.uniform(-180.0, 180.0))


def _build_walls(L: _Layout, wall_rgb) -> None:
    rng, t, H = L.rng, WALL_THICKNESS, L.H
    door_side = None
    long_walls = [s for s in L.walls if L.wall_frame(s)[3] > 2.6]
    if long_walls and rng.random() < 0.6:
        door_side = long_walls[int(rng.integers(len(long_walls)))]
    for side in L.walls:
        mid, n, tan, length = L.wall_frame(side)
        full = length + 2 * t  # runs past the corners so adjacent walls close
        center2 = mid - n * (t / 2)
        yaw = float(np.degrees(np.arctan2(tan[1], tan[0])))
        segments = []
        if side == door_side:
            dw, dh = rng.uniform(0.8, 1.0), rng.uniform(2.0, min(2.15, H - 0.2))
            u = rng.uniform(-0.5 * length + 0.4 + dw / 2, 0.5 * length - 0.4 - dw / 2)
            a, b = -full / 2, full / 2
            for lo, hi, z0, z1 in ((a, u - dw / 2, 0.0, H), (u + dw / 2, b, 0.0, H), (u - dw / 2, u + dw / 2, dh, H)):
                c2 = center2 + tan * (0.5 * (lo + hi))
                segments.append(([c2[0], c2[1], 0.5 * (z0 + z1)], [hi - lo, t, z1 - z0]))
            door_c = mid + tan * u
            L.doors.append({"side": side, "center": [float(door_c[0]), float(door_c[1])],
                            "width": float(dw), "height": float(dh)})
            # keep the doorway clear: nothing stands in its swing
            L.rects.append((_Rect(door_c + n * 0.45, np.array([0.5 * dw + 0.1, 0.45]) if abs(n[1]) > 0.5
                                  else np.array([0.45, 0.5 * dw + 0.1]), 0.0), "doorway"))
        else:
            segments.append(([center2[0], center2[1], H / 2], [full, t, H]))
        for c, s in segments:
            V, F = _box(c, s, yaw)
            L.add_part(V, F, -1, "wall", wall_rgb)
        L.wall_info.append({"side": side, "segments": [{"center": [float(v) for v in c], "size": [float(v) for v in s],
                                                         "yaw_deg": yaw} for c, s in segments]})


def _against_wall(L: _Layout, width: float, depth: float, gap: float = 0.02, tries: int = 40):
    """A footprint of (width along the wall, depth) against a random wall -> (rect, yaw_deg, n) or None."""
    rng = L.rng
    for _ in range(tries):
        side = L.walls[int(rng.integers(len(L.walls)))]
        mid, n, tan, length = L.wall_frame(side)
        if width > length - 0.4:
            continue
        u = rng.uniform(-0.5 * length + 0.5 * width + 0.05, 0.5 * length - 0.5 * width - 0.05)
        c = mid + tan * u + n * (gap + depth / 2)
        yaw = float(np.degrees(np.arctan2(tan[1], tan[0])))
        rect = _Rect(c, np.array([width / 2, depth / 2]), np.radians(yaw))
        if L.inside(rect, clearance=0.0) and L.free(rect):
            return rect, yaw, n
    return None


def _add_shelf(L: _Layout) -> bool:
    rng = L.rng
    width, depth, height = rng.uniform(0.6, 1.6), rng.uniform(0.28, 0.45), rng.uniform(1.2, min(2.1, L.H - 0.2))
    got = _against_wall(L, width, depth)
    if got is None:
        return False
    rect, yaw, _n = got
    mat = MATERIALS[str(rng.choice(["white", "oak", "walnut", "steel", "black"]))]
    th = 0.02
    c3 = np.array([rect.center[0], rect.center[1], 0.0])
    R = pose_matrix(c3, yaw)

    def local_box(cx, cy, cz, sx, sy, sz, material=mat, kind="shelf"):
        c = R[:3, :3] @ np.array([cx, cy, cz]) + c3
        V, F = _box(c, (sx, sy, sz), yaw)
        L.add_part(V, F, -1, kind, material)

    # local frame (pose_matrix(yaw)): +x along the wall, +y the wall's inward normal
    back = -(depth / 2 - th / 2)
    hw = width / 2
    local_box(-hw + th / 2, 0, height / 2, th, depth, height)
    local_box(hw - th / 2, 0, height / 2, th, depth, height)
    local_box(0, back, height / 2, width - 2 * th, th, height)
    n_boards = int(rng.integers(3, 6))
    levels = np.linspace(0.06, height - th / 2, n_boards + 1)
    for z in levels:
        local_box(0, 0, z, width - 2 * th, depth, th)
    books = 0
    for z0, z1 in zip(levels[:-1], levels[1:]):
        x = -hw + th + rng.uniform(0.0, 0.1)
        while x < hw - th - 0.05 and rng.random() < 0.93:
            bw = rng.uniform(0.02, 0.08) if rng.random() < 0.8 else rng.uniform(0.1, 0.25)
            if x + bw > hw - th:
                break
            bh = min(rng.uniform(0.15, 0.32), z1 - z0 - th - 0.01)
            bd = rng.uniform(0.6, 0.95) * (depth - th)
            if bh > 0.05 and rng.random() < 0.8:
                col = MATERIALS[str(rng.choice(_FURNITURE_MATERIALS))]
                local_box(x + bw / 2, -depth / 2 + th + bd / 2, z0 + th / 2 + bh / 2, bw, bd, bh,
                          material=col, kind="books")
                books += 1
            x += bw + rng.uniform(0.0, 0.02)
            if rng.random() < 0.06:
                x += rng.uniform(0.1, 0.3)  # a gap in the row
    L.rects.append((rect, "shelf"))
    L.clutter.append({"kind": "shelf", **rect.to_json(), "height": float(height), "boards": n_boards + 1,
                      "books": books})
    return True


def _add_cabinet(L: _Layout) -> bool:
    rng = L.rng
    width, depth, height = rng.uniform(0.4, 1.2), rng.uniform(0.4, 0.6), rng.uniform(0.7, 1.3)
    got = _against_wall(L, width, depth)
    if got is None:
        return False
    rect, yaw, _n = got
    mat = MATERIALS[str(rng.choice(["white", "steel", "oak", "grey_fabric"]))]
    V, F = _box([rect.center[0], rect.center[1], 0.05 + height / 2], [width, depth, height], yaw)
    L.add_part(V, F, -1, "cabinet", mat)
    V, F = _box([rect.center[0], rect.center[1], 0.025], [width - 0.04, depth - 0.06, 0.05], yaw)
    L.add_part(V, F, -1, "cabinet", MATERIALS["black"])
    L.rects.append((rect, "cabinet"))
    L.clutter.append({"kind": "cabinet", **rect.to_json(), "height": float(height + 0.05)})
    return True


def _add_box_stack(L: _Layout) -> bool:
    """1-3 boxes stacked on the floor, near a wall or a corner (or anywhere, sometimes)."""
    rng = L.rng
    sx, sy, sz = rng.uniform(0.25, 0.65), rng.uniform(0.25, 0.55), rng.uniform(0.2, 0.5)
    for _ in range(40):
        if rng.random() < 0.75:
            side = L.walls[int(rng.integers(len(L.walls)))]
            mid, n, tan, length = L.wall_frame(side)
            u = rng.uniform(-0.5 * length + 0.4, 0.5 * length - 0.4)
            c = mid + tan * u + n * (WALL_CLEARANCE + 0.5 * max(sx, sy) + rng.uniform(0.0, 0.3))
            yaw = float(np.degrees(np.arctan2(tan[1], tan[0])) + rng.normal(0, 8))
        else:
            c = rng.uniform([-L.W / 2, -L.D / 2], [L.W / 2, L.D / 2])
            yaw = float(rng.uniform(-180, 180))
        rect = _Rect(c, np.array([sx / 2, sy / 2]), np.radians(yaw))
        if L.inside(rect) and L.free(rect):
            break
    else:
        return False
    kind = str(rng.choice(["cardboard", "cardboard", "crate"]))
    boxes, z = [], 0.0
    n = int(rng.choice([1, 1, 2, 2, 3]))
    bx, by, bz = sx, sy, sz
    for k in range(n):
        if kind == "cardboard":
            col = np.clip(np.asarray(MATERIALS["cardboard"]) * rng.uniform(0.85, 1.15), 0, 1)
        else:
            col = MATERIALS[str(rng.choice(["blue", "red", "green", "black", "grey_fabric"]))]
        off = rng.uniform(-1, 1, 2) * 0.5 * (np.array([sx, sy]) - np.array([bx, by]))
        cs, sn = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
        cxy = c + np.array([cs * off[0] - sn * off[1], sn * off[0] + cs * off[1]])
        byaw = yaw + (rng.normal(0, 5) if k else 0.0)
        V, F = _box([cxy[0], cxy[1], z + bz / 2], [bx, by, bz], byaw)
        L.add_part(V, F, -1, "box", col)
        boxes.append({"center": [float(cxy[0]), float(cxy[1]), float(z + bz / 2)],
                      "size": [float(bx), float(by), float(bz)], "yaw_deg": float(byaw), "kind": kind})
        z += bz
        bx, by, bz = bx * rng.uniform(0.6, 0.95), by * rng.uniform(0.6, 0.95), rng.uniform(0.15, 0.45)
        if byaw != yaw:  # a turned box must stay inside the base footprint
            bx, by = bx * 0.9, by * 0.9
    L.rects.append((rect, "boxes"))
    L.clutter.append({"kind": "boxes", **rect.to_json(), "boxes": boxes})
    return True


# --------------------------------------------------------------------------- furniture placement

class _Placer:
    def __init__(self, L: _Layout, evaluate: Evaluate, margin: float):
        self.L, self.evaluate, self.margin = L, evaluate, margin
        self.placed: list[dict] = []   # {"cls", "params", "V", "F", "position", "yaw", "rect", "role"}

    def mesh(self, cls: TemplateClass, params: np.ndarray):
        V, F = self.evaluate(cls.name, params)
        return np.asarray(V, np.float64), np.asarray(F, np.int64)

    def _accept(self, cls, params, V, F, position, yaw, role, extra=None) -> bool:
        yaw = float((yaw + 180.0) % 360.0 - 180.0)
        rect = _footprint(V, position, yaw)
        if not (self.L.inside(rect) and self.L.free(rect, self.margin)):
            return False
        self.L.rects.append((rect, "instance"))
        self.placed.append({"cls": cls, "params": params, "V": V, "F": F,
                            "position": np.array([position[0], position[1], 0.0]), "yaw": float(yaw),
                            "rect": rect, "role": role, **(extra or {})})
        return True

    def free_standing(self, cls: TemplateClass, tries: int = 60, near_wall: float = 0.0,
                      central: bool = False) -> bool:
        L, rng = self.L, self.L.rng
        params = cls.sample(rng)
        V, F = self.mesh(cls, params)
        for _ in range(tries):
            if central:
                pos = rng.normal(0.0, 1.0, 2) * np.array([L.W, L.D]) * 0.15
            else:
                pos = rng.uniform([-L.W / 2, -L.D / 2], [L.W / 2, L.D / 2])
            if cls.group == "chairs" and rng.random() < near_wall:
                # against a wall, facing into the room
                side = L.walls[int(rng.integers(len(L.walls)))]
                mid, n, tan, length = L.wall_frame(side)
                back = float(V[:, 1].max())
                pos = mid + tan * rng.uniform(-0.45, 0.45) * length + n * (WALL_CLEARANCE + back + rng.uniform(0.02, 0.2))
                yaw = _yaw_facing(n) + rng.normal(0, 6)
            elif cls.group == "chairs":
                yaw = float(rng.uniform(-180, 180))
            else:
                yaw = _aligned_yaw(rng)
            if self._accept(cls, params, V, F, pos, yaw, "free"):
                return True
        return False

    def at_table(self, cls: TemplateClass, table: dict, tries: int = 24) -> bool:
        rng = self.L.rng
        params = cls.sample(rng)
        V, F = self.mesh(cls, params)
        rect = table["rect"]
        c, s = np.cos(rect.yaw), np.sin(rect.yaw)
        ax = [np.array([c, s]), np.array([-s, c])]  # table frame axes in the room
        front = -float(V[:, 1].min())               # chair origin -> front edge
        half_w = 0.5 * float(V[:, 0].max() - V[:, 0].min())
        for _ in range(tries):
            k = int(rng.integers(4))
            n = ax[k % 2] * (1 if k < 2 else -1)
            tan = ax[(k + 1) % 2]
            h_n, h_t = rect.half[k % 2], rect.half[(k + 1) % 2]
            along = rng.uniform(-1, 1) * max(h_t - half_w, 0.0)
            gap = self.margin + 0.01 + rng.uniform(0.0, 0.25)
            pos = rect.center + n * (h_n + gap + front) + tan * along
            yaw = _yaw_facing(-n) + rng.normal(0, 7)
            if self._accept(cls, params, V, F, pos, yaw, "at_table", {"table": table["index"]}):
                return True
        return False


def _choose_classes(rng, classes: list[TemplateClass], n: int) -> list[TemplateClass]:
    tables = [c for c in classes if c.group == "tables"]
    chairs = [c for c in classes if c.group == "chairs"]
    others = [c for c in classes if c.group not in ("tables", "chairs")]
    if tables and chairs and not others and n >= 2:
        n_tables = int(np.clip(rng.binomial(n, 0.35), 1, max(1, n // 2)))
        picks = [tables[int(rng.integers(len(tables)))] for _ in range(n_tables)]
        picks += [chairs[int(rng.integers(len(chairs)))] for _ in range(n - n_tables)]
        return picks
    return [classes[int(rng.integers(len(classes)))] for _ in range(n)]


# --------------------------------------------------------------------------- scanning

def _combine(parts: list[dict]):
    Vs, Fs, part_of_face, off = [], [], [], 0
    for k, p in enumerate(parts):
        Vs.append(p["V"])
        Fs.append(p["F"] + off)
        part_of_face.append(np.full(len(p["F"]), k, dtype=np.int32))
        off += len(p["V"])
    return np.concatenate(Vs), np.concatenate(Fs), np.concatenate(part_of_face)


def _visibility(scene, eye: np.ndarray, samples: np.ndarray, owner: np.ndarray, face_label: np.ndarray,
                pose: np.ndarray, sensor: scanner.Sensor) -> np.ndarray:
    """Per sample point (n,3): seen from `pose` (in the field of view, in range, not occluded)."""
    import open3d as o3d
    d = samples - eye
    dist = np.linalg.norm(d, axis=1)
    d /= dist[:, None]
    rays = np.concatenate([np.broadcast_to(eye, d.shape), d], axis=1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays), nthreads=1)
    t = hit["t_hit"].numpy()
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    ok = np.isfinite(t) & (np.abs(t - dist) < 0.03)
    ok &= face_label[np.where(prim < len(face_label), prim, 0)] == owner
    ok &= (dist >= sensor.min_range) & (dist <= sensor.max_range)
    cam = (samples - eye) @ pose[:3, :3]
    if sensor.kind == "pinhole":
        z = cam[:, 2]
        f = sensor.focal
        with np.errstate(divide="ignore", invalid="ignore"):
            u = cam[:, 0] / z * f + 0.5 * sensor.width
            v = cam[:, 1] / z * f + 0.5 * sensor.height
        ok &= (z > 0.1) & (u >= 0) & (u < sensor.width) & (v >= 0) & (v < sensor.height)
    else:
        el = np.degrees(np.arctan2(-cam[:, 1], np.hypot(cam[:, 0], cam[:, 2])))
        ok &= (el >= sensor.el_min_deg) & (el <= sensor.el_max_deg)
    return ok


def _choose_poses(L: _Layout, rng, placed: list[dict], V, F, face_label, n_sensors: int,
                  sensor: scanner.Sensor, n_max: int | None = None) -> np.ndarray:
    """Sensor poses inside the room that see as much of the instances as they can.

    n_sensors poses, then (up to n_max) more while some instance is still unseen
    (less than 10% of its visibility samples seen), as an operator scans until done."""
    n_max = n_sensors if n_max is None else max(n_max, n_sensors)
    import open3d as o3d
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    samples, owner = [], []
    for i, p in enumerate(placed):
        Vw = p["V"] @ pose_matrix(p["position"], p["yaw"])[:3, :3].T + p["position"]
        samples.append(scanner.sample_surface(Vw, p["F"], _VIS_SAMPLES, rng))
        owner.append(np.full(_VIS_SAMPLES, i))
    samples = np.concatenate(samples)
    owner = np.concatenate(owner)
    centers = np.array([s.mean(axis=0) for s in np.split(samples, len(placed))])
    coverage = np.zeros(len(samples), dtype=bool)
    poses = []
    for k in range(n_max):
        if k >= n_sensors and all(coverage[owner == i].mean() >= 0.1 for i in range(len(placed))):
            break
        best, best_score = None, -1.0
        seen_frac = np.array([coverage[owner == i].mean() for i in range(len(placed))])
        weight = np.where(seen_frac < 0.3, 3.0, 1.0)
        for _c in range(_CANDIDATES):
            for _t in range(50):
                xy = rng.uniform([-L.W / 2 + 0.35, -L.D / 2 + 0.35], [L.W / 2 - 0.35, L.D / 2 - 0.35])
                if sensor.kind == "pinhole" and rng.random() < 0.7:
                    # a depth camera mostly stands back near a wall to take in the room
                    # (half the time in a corner, which takes in the most)
                    band = rng.uniform(0.35, 1.2, 2)
                    sx, sy = rng.choice([-1.0, 1.0], 2)
                    corner = rng.random() < 0.5
                    if corner or rng.random() < 0.5:
                        xy[0] = sx * (L.W / 2 - band[0])
                    if corner or xy[0] != sx * (L.W / 2 - band[0]):
                        xy[1] = sy * (L.D / 2 - band[1])
                if L.point_clear(xy, 0.35):
                    break
            else:
                continue
            z = rng.uniform(0.8, 2.0) if sensor.kind == "pinhole" else rng.uniform(0.9, 1.8)
            eye = np.array([xy[0], xy[1], z])
            if sensor.kind == "pinhole":
                wsel = weight / weight.sum()
                focus = centers[int(rng.choice(len(placed), p=wsel))] if rng.random() < 0.5 else \
                    (centers * wsel[:, None]).sum(axis=0)
                target = np.array([focus[0], focus[1], 0.0]) + np.array([*rng.normal(0, 0.3, 2), rng.uniform(0.2, 0.6)])
                if np.linalg.norm(target[:2] - eye[:2]) < 0.8:
                    continue
            else:
                target = np.array([0.0, 0.0, z]) if np.linalg.norm(xy) > 0.3 else np.array([1.0, 0.0, z])
            pose = scanner.look_at(eye, target)
            vis = _visibility(scene, eye, samples, owner, face_label, pose, sensor)
            frac = np.array([vis[owner == i].mean() for i in range(len(placed))])
            new = np.array([(vis & ~coverage)[owner == i].mean() for i in range(len(placed))])
            # seeing every instance at all counts most, then what is new, then what is seen
            gain = 0.5 * (frac >= 0.1) + new + 0.25 * frac
            score = float((weight * gain).sum())
            if score > best_score:
                best, best_score, best_vis = pose, score, vis
        if best is None:
            raise ScanToCADError("No free place for a sensor in the room")
        poses.append(best)
        coverage |= best_vis
    return np.stack(poses)


def _add_outliers(pts, prim, sidx, poses, fraction: float, rng):
    """Room-scale outliers (scanner.scan_mesh's own scatter the whole bounding box, which
    for a room is its whole volume): half flying pixels on the rays between the sensor and
    the surface (mostly close to the surface, as at depth edges), half points scattered a
    few centimetres off the surfaces. Each stays with its sensor's points (sensor order)."""
    n_out = int(round(fraction * len(pts)))
    if n_out == 0 or len(pts) == 0:
        return pts, prim, sidx
    pick = np.sort(rng.integers(0, len(pts), n_out))
    eye = poses[sidx[pick], :3, 3]
    n_fly = n_out // 2
    frac = 1.0 - rng.beta(1.0, 4.0, n_fly) * 0.7  # 0.3..1 of the range, most near 1
    fly = eye[:n_fly] + (pts[pick[:n_fly]] - eye[:n_fly]) * frac[:, None]
    near = pts[pick[n_fly:]] + rng.normal(0.0, 0.04, (n_out - n_fly, 3))
    out = np.concatenate([fly, near])
    # insert them after their own sensor's points so the cloud stays in sensor order
    order = np.argsort(np.concatenate([sidx, sidx[pick]]), kind="stable")
    pts = np.concatenate([pts, out])[order]
    prim = np.concatenate([prim, np.full(n_out, -1, dtype=prim.dtype)])[order]
    sidx = np.concatenate([sidx, sidx[pick]])[order]
    return pts, prim, sidx


def _shade(points, prim, sensor_index, poses, V, F, part_of_face, parts, rng):
    """Per-point colours: the part's material (a second one below a split height for
    furniture legs and the robot's base; a floor texture), Lambert-like shading towards
    the sensor, and noise. Outliers get a washed-out grey (mixed pixels)."""
    n = len(points)
    hit = np.flatnonzero(prim >= 0)
    ph = prim[hit]
    # per-face quantities (few faces), gathered per point
    fa, fb, fc = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    fn = np.cross(fb - fa, fc - fa)
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
    mats = np.array([p["material"] for p in parts], np.float32)
    mats2 = np.array([p.get("material2", p["material"]) for p in parts], np.float32)
    split = np.array([p.get("split_z", -1.0) for p in parts], np.float32)
    part = part_of_face[ph]
    P = points[hit].astype(np.float32)
    base = mats[part]
    low = np.flatnonzero(P[:, 2] < split[part])
    base[low] = mats2[part[low]]
    fl_part = [k for k, p in enumerate(parts) if p["kind"] == "floor"]
    if fl_part:
        fp = parts[fl_part[0]]
        fl = np.flatnonzero(part == fl_part[0])
        xy = P[fl, :2]
        if fp["texture"] == "tiles":
            s = np.float32(fp["tile"])
            fr = np.abs((xy / s + 0.5) % 1.0 - 0.5) * s  # distance to the nearest grout line
            tile_id = np.floor(xy / s)
            m = 1.0 + 0.04 * np.sin(tile_id[:, 0] * 12.9898 + tile_id[:, 1] * 78.233)
            m[(fr < 0.004).any(axis=1)] *= 0.6
        else:  # concrete: low-frequency mottling
            m = 1.0 + 0.05 * np.sin(xy[:, 0] * 3.1 + 1.3) * np.sin(xy[:, 1] * 2.7 + 0.4) \
                + 0.03 * np.sin(xy[:, 0] * 11.0 + xy[:, 1] * 7.0)
        base[fl] *= m[:, None].astype(np.float32)
    ray = P - poses[sensor_index[hit], :3, 3].astype(np.float32)
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
    cosang = np.abs(np.einsum("ij,ij->i", fn[ph].astype(np.float32), ray))
    shade = (0.5 + 0.5 * cosang) * (1.0 + 0.03 * rng.standard_normal(len(ph), dtype=np.float32))
    rgb = np.empty((n, 3), np.float32)
    rgb[hit] = base * shade[:, None]
    miss = np.flatnonzero(prim < 0)
    rgb[miss] = rng.uniform(0.3, 0.75, (len(miss), 1)).astype(np.float32)
    rgb += rng.standard_normal((n, 3), dtype=np.float32) * np.float32(4.0 / 255.0)
    return np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)


# --------------------------------------------------------------------------- the room

def _resolve(classes, registry: Registry | None) -> tuple[list[TemplateClass], str, Registry]:
    from .datagen import resolve_classes
    reg = registry or load_registry()
    spec = classes if isinstance(classes, str) else ",".join(classes)
    cls = resolve_classes(classes, reg)
    if not cls:
        raise ScanToCADError(f"No template classes match '{spec}'")
    return cls, spec, reg


def check_room_args(classes="furniture", n_instances=None, n_sensors=None, sensor="kinect",
                    max_points=None, registry: Registry | None = None) -> list[TemplateClass]:
    """Validate make_room's arguments (ScanToCADError with one message); -> the classes."""
    cls, _spec, _reg = _resolve(classes, registry)
    if n_instances is not None and not (1 <= int(n_instances) <= MAX_INSTANCES):
        raise ScanToCADError(f"A room holds 1 to {MAX_INSTANCES} objects, not {n_instances}")
    if n_sensors is not None and not (1 <= int(n_sensors) <= MAX_SENSORS):
        raise ScanToCADError(f"A room is scanned from 1 to {MAX_SENSORS} sensor positions, not {n_sensors}")
    scanner.get_sensor(sensor)
    if max_points is not None and not (10_000 <= int(max_points) <= MAX_POINTS):
        raise ScanToCADError(f"max points must be between 10000 and {MAX_POINTS}, not {max_points}")
    return cls


def _add_floor(L: _Layout, rng: np.random.Generator, W: float, D: float, walls) -> tuple:
    """The floor, first of the room's parts, extending past the open sides
    -> (x0, x1, y0, y1, floor kind)."""
    ext = {s: (0.0 if s in walls else float(rng.uniform(0.8, 2.0))) for s in _SIDES}
    x0, x1 = -W / 2 - (WALL_THICKNESS if "west" in walls else ext["west"]), W / 2 + (WALL_THICKNESS if "east" in walls else ext["east"])
    y0, y1 = -D / 2 - (WALL_THICKNESS if "south" in walls else ext["south"]), D / 2 + (WALL_THICKNESS if "north" in walls else ext["north"])
    floor_kind = str(rng.choice(["concrete", "tiles"]))
    grey = rng.uniform(0.45, 0.62)
    floor_rgb = np.clip(np.array([grey, grey, grey]) + rng.normal(0, 0.015, 3), 0, 1)
    Vf = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
    L.parts.insert(0, {"V": Vf, "F": np.array([[0, 1, 2], [0, 2, 3]]), "label": -1, "kind": "floor",
                       "material": floor_rgb, "texture": floor_kind, "tile": float(rng.uniform(0.3, 0.6))})
    return x0, x1, y0, y1, floor_kind


def _dress_instances(L: _Layout, placed: list[dict], rng: np.random.Generator) -> list[Instance]:
    """The placed pieces' meshes in the room with their materials (chairs at a table mostly
    take the table's) -> their Instances."""
    instances: list[Instance] = []
    table_mats: dict[int, tuple] = {}
    for i, p in enumerate(placed):
        c = p["cls"]
        M = pose_matrix(p["position"], p["yaw"])
        Vw = p["V"] @ M[:3, :3].T + M[:3, 3]
        zmax = float(p["V"][:, 2].max())
        if c.group == "robot":
            main, legs, split = MATERIALS["robot_orange"], MATERIALS["robot_base"], 0.18
        else:
            if p["role"] == "at_table" and p["table"] in table_mats and rng.random() < 0.8:
                main, legs = table_mats[p["table"]]
            else:
                main = MATERIALS[str(rng.choice(_FURNITURE_MATERIALS))]
                lm = str(rng.choice(_LEG_MATERIALS))
                legs = main if lm == "same" else MATERIALS[lm]
                if p["role"] == "at_table":
                    table_mats[p["table"]] = (main, legs)
            split = 0.88 * zmax if c.group == "tables" else 0.8 * min(0.5, zmax)
        main = np.clip(np.asarray(main) * rng.uniform(0.9, 1.1), 0, 1)
        L.add_part(Vw, p["F"], i, "instance", main, material2=np.asarray(legs), split_z=split)
        instances.append(Instance(c.name, c.group, np.asarray(p["params"], np.float64).copy(),
                                  np.array([p["position"][0], p["position"][1], 0.0]), float(p["yaw"])))
    return instances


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


# --------------------------------------------------------------------------- files

def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    return obj


def room_to_json(room: Room, labels_file: str, registry: Registry | None = None) -> dict:
    reg = registry or load_registry()
    insts = []
    for inst in room.instances:
        names = reg.get(inst.class_name).param_names if inst.class_name in reg.by_name else \
            [f"p{k}" for k in range(len(inst.params))]
        insts.append({"class": inst.class_name, "group": inst.group,
                      "params": {n: float(v) for n, v in zip(names, inst.params)},
                      "position": [float(v) for v in inst.position], "yaw_deg": float(inst.yaw_deg),
                      "n_points": int(inst.n_points)})
    return {"format": FORMAT, "seed": int(room.seed), "classes": room.classes, "n_points": room.n_points,
            "instances": insts, "labels_file": labels_file,
            "sensor_poses": _jsonable(np.asarray(room.sensor_poses, np.float64)),
            "info": _jsonable(room.info)}


def save_room(room: Room, path_without_ext: str, registry: Registry | None = None) -> tuple[str, str]:
    """Write <path>.ply (binary LE, x y z float + red green blue uchar), <path>.labels.npy
    (int32 per point, PLY order) and <path>.json (ground truth) -> (ply_path, json_path)."""
    from .io_scan import write_ply
    base = os.fspath(path_without_ext)
    if base.lower().endswith((".ply", ".json")):
        base = os.path.splitext(base)[0]
    folder = os.path.dirname(os.path.abspath(base))
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as exc:
        raise ScanToCADError(f"Cannot create the output folder {folder}: {exc}") from exc
    ply, js, lab = base + ".ply", base + ".json", base + ".labels.npy"
    try:
        write_ply(ply, np.asarray(room.points, np.float32), np.asarray(room.colors, np.float64) / 255.0)
        with open(lab, "wb") as fh:
            np.save(fh, np.ascontiguousarray(room.labels, dtype="<i4"), allow_pickle=False)
        with open(js, "w", encoding="utf-8") as fh:
            json.dump(room_to_json(room, os.path.basename(lab), registry), fh, indent=1)
            fh.write("\n")
    except OSError as exc:
        raise ScanToCADError(f"Cannot write the room files {base}.*: {exc}") from exc
    return ply, js


def load_room(json_path: str, registry: Registry | None = None) -> Room:
    """Read a room written by save_room (JSON + PLY + labels) back."""
    from .io_scan import read_scan
    json_path = os.fspath(json_path)
    try:
        with open(json_path, encoding="utf-8") as fh:
            meta = json.load(fh)
    except (OSError, json.JSONDecodeError) as exc:
        raise ScanToCADError(f"Cannot read the room file {json_path}: {exc}") from exc
    if meta.get("format") != FORMAT:
        raise ScanToCADError(f"{json_path} is not a room file (format {meta.get('format')!r}, expected {FORMAT})")
    folder = os.path.dirname(json_path)
    base = os.path.splitext(json_path)[0]
    scan = read_scan(base + ".ply")
    try:
        labels = np.load(os.path.join(folder, meta["labels_file"]), allow_pickle=False).astype(np.int32)
    except (OSError, ValueError, KeyError) as exc:
        raise ScanToCADError(f"Cannot read the labels of {json_path}: {exc}") from exc
    if len(labels) != scan.n_points:
        raise ScanToCADError(f"{json_path}: {len(labels)} labels for {scan.n_points} points")
    reg = registry
    if reg is None:
        try:
            reg = load_registry()
        except ScanToCADError:
            reg = None
    instances = []
    for d in meta["instances"]:
        if reg is not None and d["class"] in reg.by_name:
            params = reg.get(d["class"]).as_vector(d["params"])
        else:
            params = np.array(list(d["params"].values()), dtype=np.float64)
        instances.append(Instance(d["class"], d["group"], params, np.array(d["position"], np.float64),
                                  float(d["yaw_deg"]), int(d["n_points"])))
    colors = np.zeros((scan.n_points, 3), np.uint8) if scan.colors is None else \
        np.round(scan.colors * 255.0).astype(np.uint8)
    points = (scan.points + scan.offset).astype(np.float32)
    info = dict(meta.get("info", {}))
    info.setdefault("classes", meta.get("classes", []))
    return Room(points, colors, labels, instances, np.array(meta.get("sensor_poses", np.empty((0, 4, 4))), np.float64),
                int(meta["seed"]), info)


def _resolve_factory(factory):
    from .datagen import _resolve_factory as rf
    return rf(factory)


def generate_rooms(count: int, out_dir: str, seed: int = ROOM_SEED_MIN, *, evaluate_factory,
                   progress: Progress | None = None, cancel: Cancel | None = None,
                   **make_room_kwargs) -> list[str]:
    """`count` rooms with seeds seed, seed+1, ... as out_dir/room_<seed>.{ply,json,labels.npy},
    plus out_dir/rooms.json listing them -> the JSON paths. `evaluate_factory()` (or its
    "module:attr" name) gives the evaluate the rooms are built with (the caller's: the CLI
    passes operators.templates.Evaluator)."""
    count = int(count)
    if count < 1:
        raise ScanToCADError(f"count must be at least 1, not {count}")
    if int(seed) < 0:
        raise ScanToCADError(f"seed must be non-negative, not {seed}")
    kw = {k: make_room_kwargs.get(k) for k in ("n_instances", "n_sensors", "max_points")}
    check_room_args(make_room_kwargs.get("classes", "furniture"), sensor=make_room_kwargs.get("sensor", "kinect"),
                    registry=make_room_kwargs.get("registry"), **kw)
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as exc:
        raise ScanToCADError(f"Cannot create the output folder {out_dir}: {exc}") from exc
    evaluate = _resolve_factory(evaluate_factory)()
    paths = []
    try:
        for k in range(count):
            if cancel is not None and cancel():
                raise Cancelled()
            s = int(seed) + k
            if progress:
                progress(k / count, f"Room {k + 1}/{count} (seed {s})")
            room = make_room(s, evaluate, **make_room_kwargs)
            _ply, js = save_room(room, os.path.join(out_dir, f"room_{s}"), make_room_kwargs.get("registry"))
            paths.append(js)
    finally:
        close = getattr(evaluate, "close", None)
        if callable(close):
            close()
    settings = {k: v for k, v in make_room_kwargs.items() if k != "registry"}
    with open(os.path.join(out_dir, "rooms.json"), "w", encoding="utf-8") as fh:
        json.dump({"format": MANIFEST_FORMAT, "seed": int(seed), "count": count, "settings": _jsonable(settings),
                   "rooms": [os.path.basename(p) for p in paths]}, fh, indent=1)
    if progress:
        progress(1.0, f"{count} room(s) written to {out_dir}")
    return paths


__all__: Sequence[str] = ["Instance", "Room", "make_room", "save_room", "load_room", "generate_rooms",
                          "instance_mesh", "check_room_args", "pose_matrix", "poly_distance", "FORMAT"]
