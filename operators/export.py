"""Batch outputs of a reconstruction: the .glb of the fitted objects and a preview render."""
from __future__ import annotations

import json
import math
import os
from typing import Sequence

import bpy
import numpy as np
from mathutils import Matrix

from ..addon import io_scan
from ..addon.io_scan import glb
from ..addon.errors import ScanToCADError
from . import bridge


#: Custom properties held as JSON text on the objects (scene.apply_reconstruction) that the .glb's
#: extras carry as JSON objects: Blender's exporter writes a dict-valued ID property as one.
JSON_EXTRAS = ("s2c_params", "s2c_network_params")


def _json_properties_as_dicts(objects, saved: dict) -> None:
    """Turn the JSON_EXTRAS text properties of `objects` into dicts, each text kept in
    `saved` {(name, key): text} first, to put back (_restore_json_properties)."""
    for o in objects:
        for key in JSON_EXTRAS:
            text = o.get(key)
            if not isinstance(text, str):
                continue
            try:
                value = json.loads(text)
            except ValueError:
                raise ScanToCADError(f"'{o.name}': its property {key} is not valid JSON; "
                                     "run Reconstruct Scene again.") from None
            if isinstance(value, dict):
                saved[(o.name, key)] = text
                o[key] = value


def _restore_json_properties(saved: dict) -> None:
    for (name, key), text in saved.items():
        o = bpy.data.objects.get(name)
        if o is not None:
            o[key] = text


def _offset_matrix(scan) -> tuple[Matrix, np.ndarray]:
    """(world -> the scan's local coordinates (its placement undone), the scan's offset (3,)
    float64): the file's coordinates are local + offset. The offset stays out of the matrix,
    which Blender keeps in float32 (5e6 m there is 0.5 m apart)."""
    off = np.array([float(v) for v in scan.get("s2c_offset", (0.0, 0.0, 0.0))] if scan is not None else [0.0] * 3,
                   dtype=np.float64)
    inv = scan.matrix_world.inverted() if scan is not None else Matrix.Identity(4)
    return inv, off


def export_glb(path: str, objects: Sequence[bpy.types.Object], scan: bpy.types.Object | None = None,
               context=None) -> str:
    """Write `objects` (the fitted templates) to a binary glTF with modifiers applied
    and their materials, placed in the scan file's original coordinates: meshes and nodes
    in the scan's local coordinates, under a root node that carries the scan's s2c_offset
    in float64 (translation and extras; io_scan.glb). glTF is y-up, the exporter converts.
    Each node's extras are the object's s2c_ properties, the parameters as JSON objects.
    Selection, active object and transforms are restored afterwards."""
    path = io_scan.check_output_path(path, ".glb", "glTF output")
    objects = [o for o in objects if o is not None and o.name in bpy.data.objects]
    if not objects:
        raise ScanToCADError("Nothing to export to glTF: the reconstruction fitted no objects.")
    context = context or bpy.context
    view_layer = context.view_layer
    to_file, offset = _offset_matrix(scan)
    saved = {o.name: o.matrix_world.copy() for o in objects}
    texts: dict = {}
    selected = [o for o in view_layer.objects if o.select_get(view_layer=view_layer)]
    active = view_layer.objects.active
    try:
        for o in view_layer.objects:
            o.select_set(False, view_layer=view_layer)
        for o in objects:
            if view_layer.objects.get(o.name) is None:
                raise ScanToCADError(f"'{o.name}' is not in the view layer; cannot export it.")
            o.matrix_world = to_file @ saved[o.name]
            o.select_set(True, view_layer=view_layer)
        view_layer.objects.active = objects[0]
        view_layer.update()
        _json_properties_as_dicts(objects, texts)
        with context.temp_override(view_layer=view_layer, selected_objects=objects, active_object=objects[0]):
            result = bpy.ops.export_scene.gltf(filepath=path, export_format="GLB", use_selection=True,
                                               export_apply=True, export_materials="EXPORT",
                                               export_yup=True, export_extras=True)
        if "FINISHED" not in result or not os.path.isfile(path):
            raise ScanToCADError(f"Blender's glTF exporter could not write '{path}'.")
        glb.set_root_offset(path, offset)
    except RuntimeError as exc:
        raise ScanToCADError(f"glTF export failed: {exc}") from exc
    finally:
        _restore_json_properties(texts)
        for o in objects:
            if o.name in bpy.data.objects:
                o.matrix_world = saved[o.name]
                o.select_set(False, view_layer=view_layer)
        for o in selected:
            if o.name in bpy.data.objects:
                o.select_set(True, view_layer=view_layer)
        view_layer.objects.active = active
    return path


def _world_bounds(scan, objects, max_points: int = 200000) -> np.ndarray | None:
    """(k, 3) world points that the camera must see: a subsample of the scan and the
    corners of every object's evaluated bounding box."""
    parts = []
    if scan is not None:
        p = bridge.object_points(scan)
        if len(p) > max_points:
            p = p[np.random.default_rng(0).choice(len(p), max_points, replace=False)]
        M = np.array(scan.matrix_world)
        parts.append(p @ M[:3, :3].T + M[:3, 3])
    for o in objects:
        M = np.array(o.matrix_world)
        c = np.array([tuple(v) for v in o.bound_box])
        parts.append(c @ M[:3, :3].T + M[:3, 3])
    parts = [p for p in parts if len(p)]
    return np.concatenate(parts) if parts else None


def frame_camera(points: np.ndarray, up=(0.0, 0.0, 1.0), forward=None, azimuth_deg: float = 30.0,
                 elevation_deg: float = 50.0, fov_deg: float = 50.0, aspect: float = 4 / 3) -> Matrix:
    """Camera-to-world matrix looking down at `points` (k, 3) from `elevation_deg` above
    the horizon, turned `azimuth_deg` from `forward` (the direction the camera looks,
    horizontal), at a distance that fits the robust bounding sphere into the view."""
    up = np.asarray(up, dtype=np.float64)
    up /= np.linalg.norm(up)
    lo, hi = np.percentile(points, 1, axis=0), np.percentile(points, 99, axis=0)
    centre = 0.5 * (lo + hi)
    radius = max(0.5 * float(np.linalg.norm(hi - lo)), 0.1)
    f = np.array([0.0, 1.0, 0.0]) if forward is None else np.asarray(forward, dtype=np.float64)
    f = f - (f @ up) * up
    if np.linalg.norm(f) < 1e-6:
        f = np.cross(up, [1.0, 0.0, 0.0])
    f /= np.linalg.norm(f)
    a = math.radians(azimuth_deg)
    side = np.cross(f, up)
    f = math.cos(a) * f + math.sin(a) * side
    e = math.radians(elevation_deg)
    view = math.cos(e) * f - math.sin(e) * up  # from the eye towards the centre
    half = math.radians(fov_deg) / 2
    if aspect < 1:
        half = math.atan(math.tan(half) * aspect)
    dist = radius / math.sin(half) * 1.02
    eye = centre - dist * view
    z = -view
    x = np.cross(view, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    M = Matrix.Identity(4)
    for r in range(3):
        M[r][0], M[r][1], M[r][2], M[r][3] = x[r], y[r], z[r], eye[r]
    return M


def _scan_up(scan) -> tuple[np.ndarray, np.ndarray | None]:
    """World up and forward of the scan's levelled frame (from a reconstruction), else +Z."""
    rot = scan.get("s2c_up_rotation") if scan is not None else None
    if rot is None or len(rot) != 9:
        return np.array([0.0, 0.0, 1.0]), None
    R = np.array(rot, dtype=np.float64).reshape(3, 3)  # scan -> levelled
    W = np.array(scan.matrix_world)[:3, :3]
    return W @ R.T @ np.array([0.0, 0.0, 1.0]), W @ R.T @ np.array([0.0, 1.0, 0.0])


def render_preview(path: str, scan: bpy.types.Object | None = None,
                   objects: Sequence[bpy.types.Object] = (), context=None,
                   resolution: tuple[int, int] = (960, 720), samples: int = 8,
                   engine: str = "CYCLES") -> str:
    """Render the scan points and the fitted objects to a PNG, headless, with a
    temporary camera framing everything and a temporary sun; the scene's camera,
    world and render settings are restored and the temporary data removed."""
    path = io_scan.check_output_path(path, ".png", "preview image")
    context = context or bpy.context
    scene = context.scene
    objects = [o for o in objects if o is not None and o.name in bpy.data.objects]
    pts = _world_bounds(scan, objects)
    if pts is None:
        raise ScanToCADError("Nothing to render: no scan and no objects.")
    up, forward = _scan_up(scan)
    r = scene.render
    saved = dict(camera=scene.camera, world=scene.world, engine=r.engine, rx=r.resolution_x, ry=r.resolution_y,
                 pct=r.resolution_percentage, filepath=r.filepath, fmt=r.image_settings.file_format,
                 view=scene.view_settings.view_transform, film=r.film_transparent)
    cycles = getattr(scene, "cycles", None)
    if cycles is not None:
        saved.update(samples=cycles.samples, device=cycles.device, denoise=cycles.use_denoising)
    temp = []
    try:
        cam = bpy.data.objects.new(".S2C_preview_camera", bpy.data.cameras.new(".S2C_preview_camera"))
        temp += [cam, cam.data]
        cam.data.angle = math.radians(50.0)
        cam.data.clip_end = 10000.0
        scene.collection.objects.link(cam)
        cam.matrix_world = frame_camera(pts, up, forward, aspect=resolution[0] / resolution[1])
        cam.data.clip_start = 0.01
        sun = bpy.data.objects.new(".S2C_preview_sun", bpy.data.lights.new(".S2C_preview_sun", "SUN"))
        temp += [sun, sun.data]
        sun.data.energy = 3.0
        scene.collection.objects.link(sun)
        sun.matrix_world = frame_camera(pts, up, forward, azimuth_deg=-40.0, elevation_deg=60.0)
        world = bpy.data.worlds.new(".S2C_preview_world")
        temp.append(world)
        world.color = (0.35, 0.35, 0.38)
        if world.node_tree is not None:
            bg = next((n for n in world.node_tree.nodes if n.type == "BACKGROUND"), None)
            if bg is not None:
                bg.inputs["Color"].default_value = (0.35, 0.35, 0.38, 1.0)
                bg.inputs["Strength"].default_value = 0.8
        scene.world = world
        scene.camera = cam
        r.engine = engine
        r.resolution_x, r.resolution_y = int(resolution[0]), int(resolution[1])
        r.resolution_percentage = 100
        r.film_transparent = False
        r.image_settings.file_format = "PNG"
        r.filepath = path
        scene.view_settings.view_transform = "Standard"
        if engine == "CYCLES" and cycles is not None:
            cycles.samples = int(samples)
            cycles.device = "CPU"
            cycles.use_denoising = False
        hidden = [o for o in scene.objects if o.type in ("CAMERA", "LIGHT") and o not in (cam, sun)
                  and not o.hide_render]
        for o in hidden:  # only our camera and sun
            o.hide_render = True
        try:
            result = bpy.ops.render.render(write_still=True)
        finally:
            for o in hidden:
                o.hide_render = False
        if "FINISHED" not in result or not os.path.isfile(path):
            raise ScanToCADError(f"Blender could not render the preview to '{path}'.")
    except RuntimeError as exc:
        raise ScanToCADError(f"Rendering the preview failed: {exc}") from exc
    finally:
        scene.camera, scene.world = saved["camera"], saved["world"]
        r.engine, r.resolution_x, r.resolution_y = saved["engine"], saved["rx"], saved["ry"]
        r.resolution_percentage, r.filepath = saved["pct"], saved["filepath"]
        r.image_settings.file_format, r.film_transparent = saved["fmt"], saved["film"]
        scene.view_settings.view_transform = saved["view"]
        if cycles is not None:
            cycles.samples, cycles.device, cycles.use_denoising = saved["samples"], saved["device"], saved["denoise"]
        objs = [t for t in temp if isinstance(t, bpy.types.Object)]
        rest = [t for t in temp if not isinstance(t, bpy.types.Object)]
        if objs:
            bpy.data.batch_remove(objs)
        if rest:
            bpy.data.batch_remove(rest)
    return path
