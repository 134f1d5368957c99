"""What every module of the rooms package shares: the evaluate callable's type, the
constants (formats, seeds, margins, limits, materials, wall sides), the ground-truth
data types (Instance, Room) and the template -> room pose."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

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
