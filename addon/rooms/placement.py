"""Furniture placement: the template classes a room draws from (`check_room_args`), the
pieces chosen, their poses (free-standing, against a wall, round a table) and their
materials."""
from __future__ import annotations

import numpy as np

from .. import scanner
from ..errors import ScanToCADError
from ..registry import Registry, TemplateClass, load_registry
from .common import (_FURNITURE_MATERIALS, _LEG_MATERIALS, MATERIALS, MAX_INSTANCES, MAX_POINTS, MAX_SENSORS,
                     WALL_CLEARANCE, Evaluate, Instance, pose_matrix)
from .layout import _footprint, _Layout


def _yaw_facing(direction) -> float:
    """Yaw (deg) that turns a chair's front (-Y) towards `direction` (2,)."""
    return float(np.degrees(np.arctan2(-direction[0], direction[1])))


def _aligned_yaw(rng: np.random.Generator, p_aligned: float = 0.6, jitter: float = 4.0) -> float:
    if rng.random() < p_aligned:
        return float(rng.choice([0.0, 90.0, 180.0, -90.0]) + rng.normal(0.0, jitter))
    return float(rng.uniform(-180.0, 180.0))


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


def _resolve(classes, registry: Registry | None) -> tuple[list[TemplateClass], str, Registry]:
    from ..datagen import resolve_classes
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
