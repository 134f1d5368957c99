"""Scan to CAD: turn a scanned room into editable parametric CAD furniture.

bpy is only imported inside register()/unregister(), so ``scan_to_cad.addon``
(the pure-Python core) can be imported without Blender.
"""


def register() -> None:
    from . import operators

    operators.register()


def unregister() -> None:
    from . import operators

    operators.unregister()
