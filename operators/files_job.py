"""Scan file in, output files out: the import and reconstruct jobs of the command line and of
batch mode, with every output checked before the work and all of them replaced together at the
end (addon.outputs), so a failed, cancelled or interrupted run leaves the previous files as they
were."""
from __future__ import annotations

import contextlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field

import bpy

from ..addon.errors import Cancel, Progress, ScanToCADError
from ..addon.outputs import OutputSet

RENDER_SIZE_LIMITS = (16, 16384)  # pixels per side of the preview
RADIUS_LIMITS = (1e-5, 1.0)       # metres: the displayed point radius


@dataclass
class ReconstructFiles:
    """Where one reconstruction writes; None: that output is not wanted."""
    blend: str | None = None
    glb: str | None = None
    report: str | None = None
    render: str | None = None
    deviations: str | None = None  # the scan's points with scalar_deviation / scalar_cluster (.ply)
    render_size: tuple[int, int] = (960, 720)


@dataclass
class FilesResult:
    job: object                      # jobs.ReconstructJob (None for an import)
    scan: object                     # the scan's bpy object
    written: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    timings: dict = field(default_factory=dict)  # seconds: import, write, render


def reset_blender() -> None:
    """Start from an empty scene (factory settings, no user preferences)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)


def check_render_size(size) -> tuple[int, int]:
    lo, hi = RENDER_SIZE_LIMITS
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ScanToCADError(f"The preview size must be two whole numbers, got {size!r}.") from None
    if not (lo <= w <= hi and lo <= h <= hi):
        raise ScanToCADError(f"The preview size must be {lo} to {hi} pixels per side, got {w} x {h}.")
    return w, h


def check_radius(radius) -> float:
    lo, hi = RADIUS_LIMITS
    if not (isinstance(radius, (int, float)) and math.isfinite(radius) and lo <= radius <= hi):
        raise ScanToCADError(f"The point radius must be {lo} to {hi} m, got {radius!r}.")
    return float(radius)


@contextlib.contextmanager
def _quiet_stdout():
    """Blender's own "Saved as <temporary name>" line would name a file the user never sees."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:  # no file descriptor 1 (a GUI Blender on Windows)
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def save_blend(path: str) -> None:
    """Save the open file as `path` (a temporary name of an OutputSet)."""
    with _quiet_stdout():
        result = bpy.ops.wm.save_as_mainfile(filepath=path, check_existing=False)
    if "FINISHED" not in result:
        raise ScanToCADError(f"Blender could not save '{path}'.")


def import_to_blend(scan_path: str, blend: str, radius: float = 0.005, unit: str = "m",
                    keep_scene: bool = False, progress: Progress | None = None) -> FilesResult:
    """Import `scan_path` into an empty scene (or the open one with keep_scene) and save `blend`."""
    from . import jobs

    radius = check_radius(radius)
    with OutputSet(inputs=[scan_path]) as out:
        final = out.add(blend, ".blend", "output")
        if not keep_scene:
            reset_blender()
        t0 = time.perf_counter()
        obj = jobs.import_scan(scan_path, progress=progress, radius=radius, unit=unit)
        res = FilesResult(None, obj, timings={"import": time.perf_counter() - t0})
        save_blend(out.temp(final))
        res.written = out.commit()
    return res


def reconstruct_to_files(scan_path: str, files: ReconstructFiles, settings=None, models=None,
                         model_paths=None, unit: str = "m", radius: float = 0.005,
                         deviation_range: float = 0.05, keep_scene: bool = False,
                         progress: Progress | None = None, cancel: Cancel | None = None) -> FilesResult:
    """Import `scan_path`, reconstruct it and write the wanted `files` (.blend, .glb of the
    fitted objects, JSON report, preview .png). Everything that can be checked is checked
    before the scan is read; the outputs are replaced together at the end or not at all."""
    from ..addon.reconstruct.settings import ReconstructSettings
    from . import jobs, properties

    settings = settings or ReconstructSettings()
    settings.validate()
    radius = check_radius(radius)
    if not (isinstance(deviation_range, (int, float)) and math.isfinite(deviation_range) and deviation_range > 0):
        raise ScanToCADError(f"The deviation colour range must be a positive distance, got {deviation_range!r}.")
    if files.render:
        render_size = check_render_size(files.render_size)
    if not any((files.blend, files.glb, files.report, files.render, files.deviations)):
        raise ScanToCADError("No output asked for: give a .blend, .glb, report, deviations or preview path.")
    with OutputSet(inputs=[scan_path]) as out:
        blend = out.add(files.blend, ".blend", "output") if files.blend else None
        glb = out.add(files.glb, ".glb", "glTF output") if files.glb else None
        report = out.add(files.report, ".json", "report") if files.report else None
        render = out.add(files.render, ".png", "preview image") if files.render else None
        deviations = out.add(files.deviations, ".ply", "deviations PLY") if files.deviations else None
        models = models if models is not None else jobs.find_models(settings.model, model_paths)
        if not keep_scene:
            reset_blender()
        properties.ensure_properties()  # the results list is saved in the .blend
        t0 = time.perf_counter()
        scan = jobs.import_scan(scan_path, progress=progress, radius=radius, unit=unit)
        t_import = time.perf_counter() - t0
        job = jobs.reconstruct_scene(scan, settings, models=models, progress=progress, cancel=cancel,
                                     deviation_range=deviation_range)
        job.timings["import"] = t_import
        res = FilesResult(job, scan, timings={"import": t_import})
        t0 = time.perf_counter()
        if blend:
            save_blend(out.temp(blend))
        if glb:
            if job.objects:
                from . import export  # the .glb writer: only where one is asked for

                export.export_glb(out.temp(glb), job.objects, scan)
            else:
                older = os.path.lexists(glb)
                out.omit(glb)
                res.warnings.append("no objects were fitted; no .glb written"
                                    + (f" (the older '{glb}' is removed)" if older else ""))
        if report:
            out.write_text(report, json.dumps(jobs.report_dict(job, scan), indent=1, allow_nan=False))
        if deviations:
            from . import export_ops

            export_ops.write_deviations(out.temp(deviations), *export_ops.deviation_table(scan))
        res.timings["write"] = time.perf_counter() - t0
        if render:
            from . import export  # the renderer: only where a preview is asked for

            t0 = time.perf_counter()
            with _quiet_stdout():
                export.render_preview(out.temp(render), scan, job.objects, resolution=render_size)
            res.timings["render"] = time.perf_counter() - t0
        res.written = out.commit()
    return res
