"""The template registry: the single source of truth for classes and parameters.

Everything that needs a class name, a parameter name, its order, range, unit or
kind reads it from here (templates_blend/registry.json by default).
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Iterable, Mapping, Sequence

import numpy as np

from .errors import ScanToCADError

PACKAGE_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_REGISTRY = os.path.join(PACKAGE_ROOT, "templates_blend", "registry.json")

# Which registry groups each shipped model covers.
MODEL_GROUPS = {"furniture": ("chairs", "tables"), "robot": ("robot",)}


@dataclass(frozen=True)
class Param:
    name: str
    min: float
    max: float
    default: float
    unit: str  # "m" or "deg"
    kind: str  # "distance" or "angle"

    def normalise(self, value):
        return (np.asarray(value, dtype=np.float64) - self.min) / (self.max - self.min)

    def denormalise(self, value):
        return self.min + np.asarray(value, dtype=np.float64) * (self.max - self.min)


@dataclass(frozen=True)
class TemplateClass:
    name: str
    group: str
    blend: str
    node_group: str
    yaw_symmetry: int
    params: tuple[Param, ...]
    description: str = ""

    @property
    def param_names(self) -> list[str]:
        return [p.name for p in self.params]

    @property
    def defaults(self) -> np.ndarray:
        return np.array([p.default for p in self.params], dtype=np.float64)

    @property
    def lows(self) -> np.ndarray:
        return np.array([p.min for p in self.params], dtype=np.float64)

    @property
    def highs(self) -> np.ndarray:
        return np.array([p.max for p in self.params], dtype=np.float64)

    def as_vector(self, params) -> np.ndarray:
        """Parameters given as a mapping (by name) or a sequence (registry order) -> (k,) float64.

        Missing names take their default; unknown names are an error."""
        if isinstance(params, Mapping):
            unknown = set(params) - set(self.param_names)
            if unknown:
                raise ScanToCADError(f"{self.name} has no parameter(s) {sorted(unknown)}; "
                                     f"it has {self.param_names}")
            return np.array([float(params.get(p.name, p.default)) for p in self.params])
        vec = np.asarray(params, dtype=np.float64).reshape(-1)
        if vec.shape[0] != len(self.params):
            raise ScanToCADError(f"{self.name} takes {len(self.params)} parameters, got {vec.shape[0]}")
        return vec

    def as_dict(self, params) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.param_names, self.as_vector(params))}

    def clip(self, params) -> np.ndarray:
        return np.clip(self.as_vector(params), self.lows, self.highs)

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """Uniform random parameter values inside the ranges, (k,) float64."""
        return rng.uniform(self.lows, self.highs)

    def to_dict(self) -> dict:
        return {"name": self.name, "group": self.group, "blend": self.blend,
                "node_group": self.node_group, "yaw_symmetry": self.yaw_symmetry,
                "description": self.description,
                "params": [p.__dict__.copy() for p in self.params]}


@dataclass
class Registry:
    version: str
    classes: list[TemplateClass]
    path: str
    by_name: dict[str, TemplateClass] = field(init=False)

    def __post_init__(self):
        self.by_name = {c.name: c for c in self.classes}

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.classes]

    @property
    def groups(self) -> list[str]:
        out: list[str] = []
        for c in self.classes:
            if c.group not in out:
                out.append(c.group)
        return out

    def get(self, name: str) -> TemplateClass:
        try:
            return self.by_name[name]
        except KeyError:
            raise ScanToCADError(f"Unknown template class '{name}'. Known: {', '.join(self.names)}") from None

    def subset(self, model: str | Iterable[str]) -> list[TemplateClass]:
        """Classes covered by a model name ("furniture", "robot") or a list of class names."""
        if isinstance(model, str):
            if model in MODEL_GROUPS:
                groups = MODEL_GROUPS[model]
                return [c for c in self.classes if c.group in groups]
            if model in self.by_name:
                return [self.by_name[model]]
            raise ScanToCADError(f"Unknown model or class '{model}'")
        return [self.get(n) for n in model]

    def blend_path(self, cls: TemplateClass) -> str:
        return os.path.join(os.path.dirname(self.path), cls.blend)

    def fingerprint(self, class_names: Sequence[str]) -> str:
        """sha256 of the canonical JSON of these classes: a model trained on other
        classes, parameters, order or ranges has another fingerprint."""
        blob = json.dumps([self.get(n).to_dict() for n in class_names], sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()


def _parse(data: dict, path: str) -> Registry:
    try:
        classes = []
        for c in data["classes"]:
            params = tuple(Param(p["name"], float(p["min"]), float(p["max"]), float(p["default"]),
                                 p["unit"], p["kind"]) for p in c["params"])
            for p in params:
                if not p.min < p.max or not p.min <= p.default <= p.max:
                    raise ScanToCADError(f"registry {path}: {c['name']}.{p.name} has a bad range")
                if p.unit not in ("m", "deg") or p.kind not in ("distance", "angle"):
                    raise ScanToCADError(f"registry {path}: {c['name']}.{p.name} unit/kind invalid")
            classes.append(TemplateClass(c["name"], c["group"], c["blend"], c["node_group"],
                                         int(c.get("yaw_symmetry", 1)), params, c.get("description", "")))
    except (KeyError, TypeError, ValueError) as exc:
        raise ScanToCADError(f"Template registry {path} is malformed: {exc!r}") from exc
    names = [c.name for c in classes]
    if len(set(names)) != len(names):
        raise ScanToCADError(f"Template registry {path} lists a class twice")
    return Registry(str(data.get("version", "1")), classes, path)


@lru_cache(maxsize=8)
def _load_cached(path: str, mtime: float) -> Registry:
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except (OSError, json.JSONDecodeError) as exc:
        raise ScanToCADError(f"Cannot read the template registry {path}: {exc}") from exc
    return _parse(data, path)


def load_registry(path: str | None = None) -> Registry:
    """Read the registry (cached until the file changes)."""
    path = os.path.abspath(path or os.environ.get("SCAN_TO_CAD_REGISTRY") or DEFAULT_REGISTRY)
    try:
        mtime = os.path.getmtime(path)
    except OSError as exc:
        raise ScanToCADError(f"Template registry not found: {path}") from exc
    return _load_cached(path, mtime)
