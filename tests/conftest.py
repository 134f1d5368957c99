"""Shared test fixtures and markers (the shared plain helpers: helpers.py).

Blender state is reset before every test of a module that uses bpy (imports it,
or is marked ``@pytest.mark.blender``); pure-core tests never load Blender.
"""
from __future__ import annotations

import os

import pytest

from helpers import REALDATA

#: The acceptance tests that take more than about 20 s on the 2-core test machine; the
#: whole suite (./scripts/test.sh) runs them, `-m "not slow"` leaves them out.
SLOW = "slow: acceptance test of more than ~20 s (deselect with -m 'not slow')"


def pytest_configure(config):
    config.addinivalue_line("markers", "blender: test needs a fresh Blender scene (bpy)")
    config.addinivalue_line("markers", SLOW)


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


@pytest.fixture
def registered_addon():
    """Register the add-on from the repository (as ``scan_to_cad``) for operator tests."""
    import scan_to_cad

    scan_to_cad.register()
    try:
        yield
    finally:
        scan_to_cad.unregister()
