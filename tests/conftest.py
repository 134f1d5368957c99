"""Shared test fixtures.

Blender state is reset before every test of a module that uses bpy (imports it,
or is marked ``@pytest.mark.blender``); pure-core tests never load Blender.
"""
from __future__ import annotations

import os
import sys

import pytest

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REALDATA = os.path.join(os.path.dirname(REPO_ROOT), "shared", "realdata")


def pytest_configure(config):
    config.addinivalue_line("markers", "blender: test needs a fresh Blender scene (bpy)")


def _uses_bpy(request) -> bool:
    return "bpy" in vars(request.module) or request.node.get_closest_marker("blender") is not None


@pytest.fixture(autouse=True)
def reset_blender(request):
    """Factory settings with an empty scene before each bpy test."""
    if _uses_bpy(request):
        import bpy

        bpy.ops.wm.read_factory_settings(use_empty=True)
    yield


@pytest.fixture
def realdata_dir() -> str:
    """../shared/realdata, or skip (a fresh clone has no ../shared)."""
    if not os.path.isdir(REALDATA):
        pytest.skip("../shared/realdata is not present")
    return REALDATA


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


@pytest.fixture
def registered_addon():
    """Register the add-on from the repository (as ``scan_to_cad``) for operator tests."""
    import scan_to_cad

    scan_to_cad.register()
    try:
        yield
    finally:
        scan_to_cad.unregister()
