"""Helpers shared by the test modules (plain functions; the fixtures are in conftest.py):
paths, the scene snapshot, box-built stand-in templates and scans of them, the tiny
ONNX fixture and its metadata, the template evaluator for the bpy-free generators."""
from __future__ import annotations

import math
import os
import shutil

import numpy as np

# The core is imported inside the helpers: conftest.py imports this module, and a test
# session must not load open3d or bpy before the tests that need them do.

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REALDATA = os.path.join(os.path.dirname(REPO_ROOT), "shared", "realdata")


def scene_snapshot() -> dict:
    """Names of everything an import could add, to check a failed import left no trace."""
    import bpy

    return {
        "objects": sorted(o.name for o in bpy.data.objects),
        "meshes": sorted(m.name for m in bpy.data.meshes),
        "pointclouds": sorted(p.name for p in bpy.data.pointclouds),
        "materials": sorted(m.name for m in bpy.data.materials),
        "node_groups": sorted(g.name for g in bpy.data.node_groups),
        "collections": sorted(c.name for c in bpy.data.collections),
        "scene_objects": sorted(o.name for o in bpy.context.scene.objects),
    }


def evaluate_factory():
    """operators.templates.Evaluator (imports bpy), the evaluate_factory of
    addon.datagen.generate_dataset and addon.rooms.generate_rooms in this process."""
    from scan_to_cad.operators.templates import Evaluator

    return Evaluator


# ---------------------------------------------------------------- stand-in templates
def box(x0, x1, y0, y1, z0, z1):
    """An open3d box mesh spanning [x0, x1] x [y0, y1] x [z0, z1]."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_box(x1 - x0, y1 - y0, z1 - z0)
    m.translate((x0, y0, z0))
    return m


def mesh(parts) -> tuple[np.ndarray, np.ndarray]:
    """(V (n,3) float64, F (m,3) int32) of open3d meshes joined."""
    import open3d as o3d

    out = o3d.geometry.TriangleMesh()
    for p in parts:
        out += p
    return np.asarray(out.vertices, dtype=np.float64), np.asarray(out.triangles, dtype=np.int32)


def standin_evaluate(class_name: str, params) -> tuple[np.ndarray, np.ndarray]:
    """Box-built stand-ins for three registry classes, in template space (z = 0 floor,
    footprint centred on the origin, chair front towards -Y). Every parameter
    moves the geometry as its name says."""
    from scan_to_cad.addon.errors import ScanToCADError
    from scan_to_cad.addon.registry import load_registry

    tc = load_registry().get(class_name)
    p = tc.as_dict(params)
    if class_name == "Table_3":
        top, half, h, leg = p["upLength"] / 2, p["downLength"] / 2, p["legHigh"], p["legDia"]
        parts = [box(-top, top, -top, top, h - 0.03, h)]
        for sx in (-1, 1):
            for sy in (-1, 1):
                cx, cy = sx * (half - leg / 2), sy * (half - leg / 2)
                parts.append(box(cx - leg / 2, cx + leg / 2, cy - leg / 2, cy + leg / 2, 0, h - 0.03))
        return mesh(parts)
    if class_name == "Chair_2":
        w, l, hb, hf, rail = p["width"] / 2, p["seat_length"] / 2, p["backlegs_high"], \
            p["frontLegs_high"], p["sideRails_length"] / 2
        g = 0.04
        parts = [box(-w, w, -l, l, hf - 0.03, hf),
                 box(-w, -w + g, -l, -l + g, 0, hf - 0.03), box(w - g, w, -l, -l + g, 0, hf - 0.03),
                 box(-w, -w + g, l - g, l, 0, hb), box(w - g, w, l - g, l, 0, hb),
                 box(-w + g, w - g, l - 0.02, l, hf + 0.2, hb),
                 box(-w, -w + g, -rail, rail, 0.15, 0.19), box(w - g, w, -rail, rail, 0.15, 0.19)]
        return mesh(parts)
    if class_name == "Chair_1":  # a stool-like chair with a low back
        w, h, r = p["p_seat"] / 2, p["leg_high"], p["u_shape_dia"]
        parts = [box(-w, w, -w, w, h - 0.03, h), box(-w, w, w - 0.02, w, h + 0.1, h + 0.3)]
        for sx in (-1, 1):
            for sy in (-1, 1):
                cx, cy = sx * (w - r), sy * (w - r)
                parts.append(box(cx - r, cx + r, cy - r, cy + r, 0, h - 0.03))
        return mesh(parts)
    raise ScanToCADError(f"no stand-in for {class_name}")


def scan_mesh(V, F, pose, n_per_m2=6000, noise=0.002, seed=0) -> np.ndarray:
    """Surface samples of a mesh placed by pose (yaw, tx, ty) with Gaussian noise: (n, 3)."""
    from scan_to_cad.addon.fitting import pose_matrix, sample_surface

    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum()
    pts, _ = sample_surface(V, F, int(area * n_per_m2), seed)
    M = pose_matrix(*pose)
    pts = pts @ M[:3, :3].T + M[:3, 3]
    return pts + np.random.default_rng(seed).normal(0, noise, pts.shape)


def yaw_error_deg(a_rad: float, b_rad: float, symmetry: int) -> float:
    period = 2 * math.pi / symmetry if symmetry > 0 else 2 * math.pi
    d = (a_rad - b_rad) % period
    return math.degrees(min(d, period - d))


# ---------------------------------------------------------------- the tiny ONNX model
FIXTURE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "tiny_furniture.onnx")


def metadata(names: list[str]) -> dict:
    """The metadata JSON of the tiny fixture model for these classes (docs/DESIGN.md, Models)."""
    from scan_to_cad.addon.preprocess import resolve_settings
    from scan_to_cad.addon.registry import load_registry

    reg = load_registry()
    classes = [reg.get(n) for n in names]
    slices, start = {}, 0
    for c in classes:
        slices[c.name] = [start, start + len(c.params)]
        start += len(c.params)
    return {"classes": names, "input": "voxels", "param_slices": slices,
            "param_names": {c.name: c.param_names for c in classes},
            "ranges": {c.name: [[p.min, p.max] for p in c.params] for c in classes},
            "preprocess": resolve_settings({}), "registry_fingerprint": reg.fingerprint(names)}


def write_tiny_model(path: str) -> None:
    """Copy the fixture: a tiny real ONNX graph with the furniture model's inputs and
    outputs, logits (B, 10) and params (B, 56) (regenerate with
    `.venv-train/bin/python -m training.tests.tiny_onnx`)."""
    shutil.copyfile(FIXTURE, path)


# ---------------------------------------------------------------- the report's schema
REPORT_SCHEMA = os.path.join(REPO_ROOT, "docs", "report.schema.json")


def check_report(report: dict) -> dict:
    """Validate a reconstruction report against docs/report.schema.json (jsonschema, draft
    2020-12, formats checked); raises jsonschema.ValidationError. Returns the report."""
    import json

    import jsonschema

    with open(REPORT_SCHEMA, encoding="utf-8") as f:
        schema = json.load(f)
    validator = jsonschema.Draft202012Validator(schema, format_checker=jsonschema.FormatChecker())
    validator.validate(report)
    return report


def read_report(path) -> dict:
    """A report file read as strict JSON (no NaN/Infinity) and checked against the schema."""
    import json

    def no_constant(name):
        raise ValueError(f"{path}: {name} is not strict JSON")

    with open(path, encoding="utf-8") as f:
        return check_report(json.load(f, parse_constant=no_constant))
