"""Everything that touches bpy. Each UI module ends with ``CLASSES = [...]`` and may
define ``register_extra()`` / ``unregister_extra()`` (menus, handlers).

Add new UI modules to ``_MODULE_NAMES`` in the order they must register
(parent panels before child panels)."""
from __future__ import annotations

import importlib

import bpy

_MODULE_NAMES = [
    "preferences",
    "import_scan",
    "panels",
    "reconstruct_ops",
    "export_ops",
    "datagen_ops",
]


def _modules():
    return [importlib.import_module(f".{name}", __name__) for name in _MODULE_NAMES]


def register() -> None:
    for module in _modules():
        for cls in getattr(module, "CLASSES", []):
            bpy.utils.register_class(cls)
        extra = getattr(module, "register_extra", None)
        if extra is not None:
            extra()


def unregister() -> None:
    for module in reversed(_modules()):
        extra = getattr(module, "unregister_extra", None)
        if extra is not None:
            extra()
        for cls in reversed(getattr(module, "CLASSES", [])):
            bpy.utils.unregister_class(cls)
