"""Render the contact sheet docs/templates.png: every registry class at its defaults, labelled.

    .venv/bin/python -m tools.render_templates [--out docs/templates.png]
"""
from __future__ import annotations

import argparse
import math
import os
import sys

import bpy

from scan_to_cad.addon.registry import load_registry
from scan_to_cad.operators.templates import instantiate


def build_sheet(cols: int = 4, spacing: float = 2.4):
    reg = load_registry()
    scene = bpy.context.scene
    coll = bpy.data.collections.new("Templates")
    scene.collection.children.link(coll)
    for i, cls in enumerate(reg.classes):
        x, y = (i % cols) * spacing, -(i // cols) * spacing
        obj = instantiate(cls.name, cls.defaults, coll)
        obj.location = (x, y, 0.0)
        obj.rotation_euler = (0.0, 0.0, math.radians(-25))
        curve = bpy.data.curves.new(f"label_{cls.name}", "FONT")
        curve.body = cls.name
        curve.size = 0.22
        curve.align_x = "CENTER"
        label = bpy.data.objects.new(f"label_{cls.name}", curve)
        label.location = (x, y - 1.05, 0.0)
        coll.objects.link(label)
    rows = math.ceil(len(reg.classes) / cols)
    cx, cy = (cols - 1) * spacing / 2, -(rows - 1) * spacing / 2
    cam_data = bpy.data.cameras.new("cam")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = cols * spacing * 1.02
    cam = bpy.data.objects.new("cam", cam_data)
    cam.location = (cx, cy - 7.0, 6.0)
    cam.rotation_euler = (math.radians(50), 0.0, 0.0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    return scene


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join("docs", "templates.png"))
    a = ap.parse_args(argv)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = build_sheet()
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.display.shading.light = "STUDIO"
    scene.display.shading.color_type = "MATERIAL"
    scene.display.shading.show_cavity = True
    scene.render.resolution_x, scene.render.resolution_y = 1600, 1200
    scene.render.film_transparent = False
    scene.render.filepath = os.path.abspath(a.out)
    bpy.ops.render.render(write_still=True)
    print("wrote", a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
