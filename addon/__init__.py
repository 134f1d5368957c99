"""Pure-Python core of Scan to CAD. Nothing in this package imports bpy."""
