"""The room's layout: the footprint rectangle and the polygon helpers, box meshes,
`_Layout` (extents, walls, occupied footprints, mesh parts), the walls with their
doorway, and the floor."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .common import _SIDES, MARGIN, WALL_CLEARANCE, WALL_THICKNESS, pose_matrix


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
